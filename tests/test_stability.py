"""The stability certificate (camplat_ident/stability.py) against oracles: the paper's (54)
for a box of one point, the decay of the simulated linear loop, the simulator's closed loop,
and the command's verdicts on the sample log's bounds and on a box far too wide."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from camplat_ident.control import controller_gains, desired_polynomial
from camplat_ident.model import AxisConstants, PlantParams
from camplat_ident.options import BoundsOptions, ControlOptions, EstimatorOptions, KalmanOptions
from camplat_ident.simulation.closed_loop import SensorOptions, TruePlant, simulate_closed_loop
from camplat_ident.stability import (
    certify,
    closed_loop,
    observer_matrices,
    plant_matrices,
    predictor_gain,
)
from cli.main import app

T, KM = 1e-3, 0.1
CTL, KAL = ControlOptions(), KalmanOptions()
runner = CliRunner()


@pytest.mark.parametrize(("J", "d"), [(0.002, 0.01), (0.006, 0.018), (0.5, 2.0)])
def test_a_box_of_one_point_has_the_poles_of_54(J: float, d: float) -> None:
    """det(zI - A + B K_c) det(zI - A + K_s C): the roots of (36) and the observer's poles."""
    M, _ = closed_loop((J, d), (J, d), KM, T, CTL, KAL, exact_plant=False)
    _, _, _, _, omega0, _ = controller_gains(J, d, KM, CTL.lambda_s_per_sqrt_kgm2, CTL.zeta)
    A, _ = observer_matrices(J, d, KM, T)
    K_s = predictor_gain(A, np.diag(KAL.q_diag(KM)), KAL.r_angle_rad2)
    C = np.array([1.0, 0, 0, 0])
    expected = np.concatenate(
        [np.roots(desired_polynomial(omega0, CTL.zeta, T)), np.linalg.eigvals(A - np.outer(K_s, C))]
    )
    got = np.linalg.eigvals(M)
    for z in expected:
        assert np.min(np.abs(got - z)) < 1e-6, (z, got)


def test_plant_discretisation_is_the_exact_solution() -> None:
    """A constant current for one sample: the closed form of J v' = km u - d v."""
    J, d, u = 0.004, 0.02, 0.7
    A, B = plant_matrices(J, d, KM, T)
    lam = d / J
    v_inf = KM * u / d
    v = v_inf * (1 - math.exp(-lam * T))
    phi = v_inf * (T - (1 - math.exp(-lam * T)) / lam)
    np.testing.assert_allclose(A @ np.zeros(2) + B * u, [phi, v], rtol=1e-10)


def test_spectral_radius_is_the_decay_of_the_simulated_loop() -> None:
    """An independent measure: ||z_k||^(1/k) of the loop run from a random state."""
    M, _ = closed_loop((0.002, 0.012), (0.0023, 0.008), KM, T, CTL, KAL)
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    z = np.random.default_rng(1).normal(size=6)
    n = 6000
    norms = []
    for _ in range(n):
        z = M @ z
        norms.append(np.linalg.norm(z))
    rate = (norms[-1] / norms[n // 2]) ** (1 / (n - n // 2))
    assert rate == pytest.approx(rho, abs=2e-4)


def test_linear_loop_is_the_simulators_for_a_small_step() -> None:
    """The simulator (the kernel as controller, friction off, ideal sensors, the estimates
    pinned by a box of one point) against the linear loop, for a 0.001 rad step."""
    J, d = 0.002, 0.01
    point = BoundsOptions(J_kgm2=(J, J), d_nms_per_rad=(d, d), tau_c_nm=(0, 0), tau_u_nm=(0, 0))
    n = 6000
    ref = np.zeros(n + 1)
    ref[3000:] = 0.001  # small: the reference's step term stays below the current limit
    sim = simulate_closed_loop(
        TruePlant(PlantParams(J, d, 0.0, 0.0)),
        AxisConstants(KM, T),
        ref,
        options=EstimatorOptions(bounds=point),
        sensors=SensorOptions(0, 0.0),
    )
    M, B = closed_loop((J, d), (J, d), KM, T, CTL, KAL)
    _, _, w1, w2, _, _ = controller_gains(J, d, KM, CTL.lambda_s_per_sqrt_kgm2, CTL.zeta)
    z = np.zeros(6)
    phi = np.empty(n)
    for k in range(n):
        phi[k] = z[0]
        z = M @ z + B * (w1 * ref[k] + w2 * (ref[k + 1] - ref[k]) / T)
    # after the filter's start-up (its gain converges from P0 to the DARE's) they agree
    np.testing.assert_allclose(sim.true_angle_rad[3000:], phi[3000:], atol=2e-3 * 0.001)


def test_the_sample_logs_bounds_certify_and_a_wide_box_does_not(tmp_path: Path) -> None:
    sample = Path(__file__).resolve().parent.parent / "reports" / "paper_2c_4c" / "bounds.toml"
    result = runner.invoke(app, ["check-bounds", str(sample)])
    assert result.exit_code == 0, result.output
    assert result.stdout.count(": certified;") == 2
    wide = tmp_path / "wide.toml"
    wide.write_text("[wide]\nJ = [1e-5, 1.0]\nd = [0.0, 0.1]\nsample_time_s = 0.001\n")
    result = runner.invoke(app, ["check-bounds", str(wide), "--json"])
    assert result.exit_code == 1
    assert result.stderr.strip().startswith("error: ") and "not certified" in result.stderr
    cert = certify("wide", (1e-5, 1.0), (0.0, 0.1), 1e-3)
    assert not cert.certified and cert.worst_spectral_radius > 1


def test_a_box_that_certifies_keeps_its_simulated_loops_stable() -> None:
    """Monte Carlo of the nonlinear closed loop: plants drawn from the certified box, the
    controller's projection bounds the box: the tracking error stays small; a plant far
    outside a refused box's design (J 1000x below the controller's belief) is not."""
    rng = np.random.default_rng(5)
    box = BoundsOptions(
        J_kgm2=(0.0018, 0.0023), d_nms_per_rad=(0.0086, 0.0124), tau_c_nm=(0.0, 0.02)
    )
    assert certify("2c", box.J_kgm2, box.d_nms_per_rad, T).certified
    ref = np.zeros(4001)
    ref[500:] = 0.2
    for _ in range(3):
        J = rng.uniform(*box.J_kgm2)
        d = rng.uniform(*box.d_nms_per_rad)
        sim = simulate_closed_loop(
            TruePlant(PlantParams(J, d, 0.01, 0.0)),
            AxisConstants(KM, T),
            ref,
            options=EstimatorOptions(bounds=box),
            seed=1,
        )
        assert np.max(np.abs(sim.true_angle_rad[-500:] - 0.2)) < 0.01
    refused = BoundsOptions(J_kgm2=(1.0, 1.0), d_nms_per_rad=(0.0, 0.0))
    assert not certify("far", (2e-3, 1.0), (0.0, 0.0), T).certified
    sim = simulate_closed_loop(
        TruePlant(PlantParams(0.002, 0.0, 0.0, 0.0)),
        AxisConstants(KM, T),
        ref,
        options=EstimatorOptions(bounds=refused),
        sensors=SensorOptions(0, 0.0),
    )
    assert not np.all(np.abs(sim.true_angle_rad[-500:] - 0.2) < 0.01)


def test_analyze_certifies_each_segments_bounds(tmp_path: Path) -> None:
    """summary.json carries the certificate (finite numbers only), the report its line and
    the pole figure; uncertified bounds are flagged by a warning."""
    import json

    sample = Path(__file__).resolve().parent.parent / "sample_logs" / "paper_2c_4c.mcap"
    out = tmp_path / "r"
    result = runner.invoke(app, ["analyze", str(sample), "-o", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    text = (out / "summary.json").read_text()
    assert "Infinity" not in text and "NaN" not in text
    for seg in json.loads(text)["segments"]:
        assert seg["certificate"]["certified"] is True
        assert seg["certificate"]["points"] == 2401
    assert (out / "poles.png").stat().st_size > 1000
    assert (
        "stability of the recommended bounds: <b>certified</b>" in (out / "report.html").read_text()
    )
    from camplat_ident.analysis.assess import bounds_certificate

    wide = bounds_certificate("x", {"J": (1e-5, 1.0), "d": (0.0, 0.1)}, 1e-3)
    assert wide is not None and not wide.certified
    assert wide.summary()["worst_settling_time_s"] is None  # inf is not JSON


def test_certified_bounds_round_trip_through_a_ros2_parameter_file(tmp_path: Path) -> None:
    """check-bounds --export writes what simulate --bounds (load_bounds) reads back."""
    from camplat_ident.simulation.experiment import load_bounds

    sample = Path(__file__).resolve().parent.parent / "reports" / "paper_2c_4c" / "bounds.toml"
    params = tmp_path / "gimbal.yaml"
    result = runner.invoke(
        app, ["check-bounds", str(sample), "--export", str(params), "--node", "gimbal"]
    )
    assert result.exit_code == 0, result.output
    text = params.read_text()
    assert "gimbal:\n  ros__parameters:\n" in text
    assert load_bounds(params) == load_bounds(sample)
    again = runner.invoke(app, ["check-bounds", str(params)])  # its sample times too
    assert again.exit_code == 0, again.output
    assert again.stdout.count(": certified;") == 2
    sim = runner.invoke(
        app,
        ["simulate", "-o", str(tmp_path / "s.mcap"), "--duration", "2", "--bounds", str(params)],
    )
    assert sim.exit_code == 0, sim.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("node:\n  ros__parameters:\n    labels: [a]\n")
    result = runner.invoke(app, ["check-bounds", str(bad)])
    assert result.exit_code == 1 and "not a camplat-ident parameter file" in result.stderr
