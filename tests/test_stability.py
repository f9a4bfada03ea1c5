"""The stability certificate (camplat_ident/stability.py) against oracles: the paper's (54)
for a box of one point, the decay of the simulated linear loop, the simulator's closed loop,
and the command's verdicts on the sample log's bounds and on a box far too wide."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from camplat_ident.control import controller_gains
from camplat_ident.model import AxisConstants, PlantParams
from camplat_ident.options import BoundsOptions, ControlOptions, EstimatorOptions, KalmanOptions
from camplat_ident.simulation.closed_loop import SensorOptions, TruePlant, simulate_closed_loop
from camplat_ident.stability import (
    certify,
    closed_loop,
    plant_matrices,
)
from cli.main import app

T, KM = 1e-3, 0.1
CTL, KAL = ControlOptions(), KalmanOptions()
runner = CliRunner()


def _observer_gain(J: float, d: float) -> np.ndarray:
    """K_s of (33) iterated to its fixed point from P_s = I: the paper's filter recursion
    itself, not a DARE solver."""
    A = np.array(
        [[1.0, T, 0, 0], [0, (J - T * d) / J, -T / J, 0], [0, 0, 1.0, T], [0, 0, 0, 1.0]]
    )  # (32)
    C = np.array([1.0, 0, 0, 0])
    Q = np.diag(KAL.q_diag(KM, CTL.current_limit_a))
    P = np.eye(4)
    K = np.zeros(4)
    for _ in range(200_000):
        K_new = A @ P @ C / (C @ P @ C + KAL.r_angle_rad2)
        P = (A - np.outer(K_new, C)) @ P @ A.T + Q
        if np.allclose(K_new, K, rtol=1e-13, atol=0):
            return K_new
        K = K_new
    raise AssertionError("the Riccati recursion did not converge")


def _expected_poles(J: float, d: float) -> np.ndarray:
    """The roots of (54) written out: the controller's (35) with k1, k2 of (37), (38), (40),
    and det(zI - A + K_s C) of (32) expanded by its first column,
    (w + k_a)(z - a) w^2 + k_b T w^2 - k_c T^2 w / J - k_d T^3 / J, w = z - 1,
    a = 1 - T d / J."""
    omega0 = 4.6 / (CTL.zeta * CTL.lambda_s_per_sqrt_kgm2 * math.sqrt(J))
    k1 = J * omega0**2 / KM
    k2 = (2 * CTL.zeta * omega0 * J - d) / KM
    c35 = [1.0, (T * d + KM * T * k2 - 2 * J) / J, (J - T * d - KM * T * k2 + KM * T * T * k1) / J]
    c36 = [1.0, 2 * (CTL.zeta * omega0 * T - 1), omega0**2 * T * T - 2 * CTL.zeta * omega0 * T + 1]
    np.testing.assert_allclose(c35, c36, rtol=0, atol=1e-12)  # (37) places (35) on (36)
    ka, kb, kc, kd = _observer_gain(J, d)
    a = 1 - T * d / J
    w = np.array([1.0, -1.0])
    w2 = np.polymul(w, w)
    observer = np.polymul(np.polymul([1.0, ka - 1.0], [1.0, -a]), w2)
    observer = np.polyadd(observer, kb * T * w2)
    observer = np.polyadd(observer, -kc * T * T / J * w)
    observer = np.polyadd(observer, [-kd * T**3 / J])
    return np.concatenate([np.roots(c35), np.roots(observer)])


@pytest.mark.parametrize(("J", "d"), [(0.002, 0.01), (0.006, 0.018), (0.5, 2.0)])
def test_a_box_of_one_point_has_the_poles_of_54(J: float, d: float) -> None:
    """The oracle is (54) written out here from the paper ((32), (33), (35)-(38), (40)): the
    two controller poles and the four observer poles, K_s from the Riccati recursion of (33)
    run to its fixed point; none of the module's matrices or gains enter the expectation."""
    M, _ = closed_loop((J, d), (J, d), KM, T, CTL, KAL, exact_plant=False)
    got = np.linalg.eigvals(M)
    expected = _expected_poles(J, d)
    assert expected.size == got.size == 6
    for z in expected:  # the observer's poles lie near 1: their distance to it is the scale
        assert np.min(np.abs(got - z)) < 1e-6 * max(1.0, abs(1 - z)), (z, got)
    for z in got:
        assert np.min(np.abs(expected - z)) < 1e-6, (z, expected)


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


def test_the_certificate_is_the_worst_of_its_pairs_closed_loops() -> None:
    """The certificate's stacked poles against each (plant, estimate) pair's :func:`closed_loop`
    one at a time, on a 3 x 3 lattice: the same poles in the same order, and its worst pair,
    design radius and damping ratio are those of the pairs."""
    J, d = (0.0015, 0.0026), (0.005, 0.02)
    cert = certify("x", J, d, T, km=KM, grid=3)
    points = [(Jv, dv) for Jv in np.geomspace(*J, 3) for dv in np.linspace(*d, 3)]
    poles, worst, nominal = [], (0.0, None, None), 0.0
    for est in points:
        for plant in points:
            z = np.linalg.eigvals(closed_loop(plant, est, KM, T, CTL, KAL)[0])
            poles.append(z)
            rho = float(np.max(np.abs(z)))
            nominal = max(nominal, rho) if plant == est else nominal
            worst = max(worst, (rho, plant, est), key=lambda w: w[0])
    np.testing.assert_array_equal(cert.poles, np.concatenate(poles))
    assert cert.points == 81
    assert cert.worst_spectral_radius == worst[0]
    assert (cert.worst_plant, cert.worst_estimate) == (worst[1], worst[2])
    assert cert.nominal_spectral_radius == nominal
    s = np.log(np.concatenate(poles)) / T
    assert cert.worst_damping_ratio == pytest.approx(float(np.min(-s.real / np.abs(s))))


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


@pytest.mark.slow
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


def _pinned(J: float, d: float) -> BoundsOptions:
    """Projection bounds of one point: the controller believes (J, d) throughout."""
    return BoundsOptions(J_kgm2=(J, J), d_nms_per_rad=(d, d), tau_c_nm=(0, 0), tau_u_nm=(0, 0))


def _corners_and_centre(
    J: tuple[float, float], d: tuple[float, float]
) -> list[tuple[float, float]]:
    """The box's four corners and its centre (geometric in J, as the lattice is spaced)."""
    centre = (math.sqrt(J[0] * J[1]), 0.5 * (d[0] + d[1]))
    return [(j, e) for j in J for e in d] + [centre]


BOX_J, BOX_D = (0.0018, 0.0023), (0.0086, 0.0124)


def test_a_certified_box_settles_every_pair_of_its_corners_and_centre() -> None:
    """The certificate's claim checked by the simulator: for the certified box, each of its
    corners and its centre as the true plant against each as the controller's belief
    (pinned), friction off and ideal sensors, a 0.001 rad step settles to 1e-3 of itself
    within 3 of the certificate's worst settling times (e^-13.8 of the worst pole's
    envelope: room for a transient's constant factor)."""
    cert = certify("2c", BOX_J, BOX_D, T)
    assert cert.certified, cert.reason
    settle = cert.worst_settling_time_s
    assert 0 < settle < 1.0
    step_at = 3000  # after the Kalman filter's start-up (its gain from P0 to the DARE's)
    n = step_at + math.ceil(3 * settle / T) + 1
    ref = np.zeros(n + 1)
    ref[step_at:] = 0.001
    for plant in _corners_and_centre(BOX_J, BOX_D):
        for belief in _corners_and_centre(BOX_J, BOX_D):
            sim = simulate_closed_loop(
                TruePlant(PlantParams(plant[0], plant[1], 0.0, 0.0)),
                AxisConstants(KM, T),
                ref,
                options=EstimatorOptions(bounds=_pinned(*belief)),
                sensors=SensorOptions(0, 0.0),
            )
            error = abs(sim.true_angle_rad[-1] - 0.001)
            assert error < 1e-3 * 0.001, (plant, belief, error)


def test_a_certified_box_keeps_its_adaptive_loops_stable_at_its_corners_and_centre() -> None:
    """The nonlinear adaptive loop (Coulomb friction, the default sensors), the controller's
    projection the certified box itself, each corner and the centre of that box as the
    plant: a 0.2 rad step is tracked within 0.01 rad over the last 0.5 s."""
    box = BoundsOptions(J_kgm2=BOX_J, d_nms_per_rad=BOX_D, tau_c_nm=(0.0, 0.02))
    assert certify("2c", box.J_kgm2, box.d_nms_per_rad, T).certified
    ref = np.zeros(4001)
    ref[500:] = 0.2
    for J, d in _corners_and_centre(BOX_J, BOX_D):
        sim = simulate_closed_loop(
            TruePlant(PlantParams(J, d, 0.01, 0.0)),
            AxisConstants(KM, T),
            ref,
            options=EstimatorOptions(bounds=box),
            seed=1,
        )
        assert np.max(np.abs(sim.true_angle_rad[-500:] - 0.2)) < 0.01, (J, d)


def test_a_refused_box_has_a_pair_the_simulator_does_not_settle() -> None:
    """The refused box's own worst pair, as the certificate names it (a corner of the box),
    simulated with the controller pinned to that belief: the step is not tracked."""
    J_box, d_box = (2e-3, 1.0), (0.0, 0.0)
    cert = certify("far", J_box, d_box, T)
    assert not cert.certified
    for pair in (cert.worst_plant, cert.worst_estimate):
        assert pair in _corners_and_centre(J_box, d_box)
    ref = np.zeros(4001)
    ref[500:] = 0.2
    sim = simulate_closed_loop(
        TruePlant(PlantParams(*cert.worst_plant, 0.0, 0.0)),
        AxisConstants(KM, T),
        ref,
        options=EstimatorOptions(bounds=_pinned(*cert.worst_estimate)),
        sensors=SensorOptions(0, 0.0),
    )
    assert not np.all(np.abs(sim.true_angle_rad[-500:] - 0.2) < 0.01)


@pytest.mark.slow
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


@pytest.mark.slow
def test_certified_bounds_round_trip_through_a_ros2_parameter_file(tmp_path: Path) -> None:
    """check-bounds --export writes what simulate --bounds (load_bounds) reads back."""
    from camplat_ident.simulate.experiment import load_bounds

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
