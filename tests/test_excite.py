"""The experiment design (camplat_ident.design) against oracles: the motion's calculus, the
closed loop's transfer function simulated by scipy, the limits recomputed from the simulated
run, units, and a designed log identified within the predicted precision."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from camplat_ident.design.excite import (
    DesignOptions,
    DesignPlant,
    ExcitationLimits,
    SensorNoise,
    _Search,
    _shapes,
    _static_torque,
    closed_loop_bandwidth,
    design_experiment,
    design_motion,
)
from camplat_ident.design.fourier import FourierMotion, motion_from, rest_basis
from camplat_ident.errors import OptionError
from camplat_ident.model import PlantParams
from camplat_ident.options import ControlOptions
from cli.main import main

PLANT = DesignPlant(PlantParams(2e-3, 1e-2, 1e-2, -1e-2), 0.1)
NOISE = SensorNoise(0.1 * 0.003, 2 * math.pi / 2**16)
FAST = DesignOptions(harmonics=(5,), starts=1, iterations=15)


def _motion(seed: int = 1, h: int = 6) -> FourierMotion:
    rng = np.random.default_rng(seed)
    return motion_from(rng.normal(size=2 * h - 2), rest_basis(h), 2.5, 0.3, 2)


def test_motion_is_at_rest_at_each_period_end_and_its_derivatives_are_consistent() -> None:
    m = _motion()
    ends = np.array([0.0, m.period_s, 2 * m.period_s])
    q, v, acc = m.evaluate(ends)
    np.testing.assert_allclose(q, m.start_rad, atol=1e-12)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    np.testing.assert_allclose(acc, 0.0, atol=1e-11)
    t = np.linspace(0.0, m.duration_s, 200_001)
    q, v, acc = m.evaluate(t)
    h = t[1] - t[0]
    np.testing.assert_allclose(np.gradient(q, h)[1:-1], v[1:-1], atol=1e-6 * np.max(np.abs(v)))
    np.testing.assert_allclose(np.gradient(v, h)[1:-1], acc[1:-1], atol=1e-5 * np.max(np.abs(acc)))


def test_reference_makes_the_ideal_closed_loop_follow_the_motion() -> None:
    # the loop (34) with gains (37) on its own plant: phi = H(s) ref, simulated by scipy
    m = _motion(h=5)
    w0, zeta = 12.0, 1.1
    t = np.linspace(0.0, 10 * m.period_s, 100_001)
    ref = m.reference(t, (w0, zeta))
    loop = signal.lti([2 * zeta * w0, w0 * w0], [1.0, 2 * zeta * w0, w0 * w0])
    q, _, _ = m.evaluate(t)
    # start at the periodic solution's state: the motion's own (q(0), 0) at rest
    _, phi, _ = signal.lsim(loop, ref - m.start_rad, t, X0=None)
    late = t > 5 * m.period_s  # the start's transient (ref(0) is not q(0)) has decayed
    np.testing.assert_allclose(phi[late] + m.start_rad, q[late], atol=1e-4 * np.ptp(q))


@pytest.mark.slow
def test_design_keeps_the_limits_in_the_simulated_closed_loop() -> None:
    limits = ExcitationLimits(-0.2, 0.3, 0.8, 1.0, 20.0, 1000.0)
    d = design_experiment(PLANT, limits, NOISE, FAST)
    sim = d.simulation
    assert limits.angle_min_rad <= sim.true_angle_rad.min()
    assert sim.true_angle_rad.max() <= limits.angle_max_rad
    assert np.max(np.abs(sim.true_velocity_rad_s)) <= limits.max_speed_rad_s
    assert np.max(np.abs(sim.current_a)) <= limits.max_current_a
    # the stated margins are the run's
    assert d.peaks.current_margin == pytest.approx(
        1 - np.max(np.abs(sim.current_a)) / limits.max_current_a
    )
    assert min(d.peaks.angle_margin, d.peaks.speed_margin, d.peaks.current_margin) >= (
        0.5 * limits.margin
    )
    # periodic, a whole number of periods, harmonics below the closed loop's bandwidth
    assert d.motion.duration_s == pytest.approx(limits.duration_s)
    top = d.motion.harmonics / d.motion.period_s
    assert top <= 0.5 * closed_loop_bandwidth(PLANT, ControlOptions()) / (2 * math.pi) + 1e-9
    # the reference starts at the motion's start and ends at rest
    _, v, _ = d.motion.evaluate(np.array([0.0, limits.duration_s]))
    np.testing.assert_allclose(v, 0.0, atol=1e-12)


def test_search_limits_are_the_motions_limits_on_its_grid() -> None:
    # the search's linear maps against the Fourier series itself, and its polytope against
    # the limits recomputed from the motion: at its start point the binding limit is exactly met
    limits = ExcitationLimits(-0.2, 0.3, 0.8, 1.0, 20.0, 1000.0)
    top = 0.5 * closed_loop_bandwidth(PLANT, ControlOptions()) / (2 * math.pi)
    shape = _shapes(limits, top, FAST)[0]
    search = _Search(shape, PLANT, limits, NOISE, FAST, top)
    rng = np.random.default_rng(3)
    u = search.start_point(rng.normal(size=2 * shape.harmonics))
    assert u is not None
    m = search.motion(u)
    q, v, acc = m.evaluate(shape.t)
    z = u[:-1]
    np.testing.assert_allclose(search.Mv @ z, v, atol=1e-12)
    np.testing.assert_allclose(search.Ma @ z, acc, atol=1e-10)
    np.testing.assert_allclose(search.centre + search.half * u[-1] + search.Mq @ z, q, atol=1e-12)
    keep = 1 - limits.margin
    box = PLANT.bounds()
    current = (box[0][1] * np.abs(acc) + box[1][1] * np.abs(v)) / (
        keep * limits.max_current_a * PLANT.km_nm_per_a - _static_torque(PLANT, limits)
    )
    centre = 0.5 * (limits.angle_min_rad + limits.angle_max_rad)
    angle = np.abs(q - centre) / (keep * 0.5 * (limits.angle_max_rad - limits.angle_min_rad))
    speed = np.abs(v) / (keep * limits.max_speed_rad_s)
    reach = max(current.max(), angle.max(), speed.max())
    assert reach == pytest.approx(1.0, rel=1e-12)
    assert float(np.max(search.G @ u)) == pytest.approx(reach, rel=1e-12)


@pytest.mark.parametrize("criterion", ["d-optimal", "condition"])
def test_searched_motion_is_as_large_as_the_limits_allow(criterion: str) -> None:
    # the search's result touches the limits' polytope (G u = 1 at its binding limit): the
    # d-optimal criterion gains from the size, the condition number does not see it and is
    # scaled onto the boundary
    limits = ExcitationLimits(-0.2, 0.3, 0.8, 1.0, 20.0, 1000.0)
    opts = DesignOptions(criterion=criterion, harmonics=(5,), starts=1, iterations=15)
    motion, _, _ = design_motion(PLANT, limits, NOISE, opts)
    top = 0.5 * closed_loop_bandwidth(PLANT, ControlOptions()) / (2 * math.pi)
    search = _Search(_shapes(limits, top, opts)[0], PLANT, limits, NOISE, opts, top)
    x = np.concatenate((motion.a_rad_s, motion.b_rad_s))
    z = search.shape.basis.T @ x / search.speed
    u = np.concatenate((z, [(motion.start_rad - search.centre) / search.half]))
    np.testing.assert_allclose(search.shape.basis @ z * search.speed, x, atol=1e-12)
    assert float(np.max(search.G @ u)) == pytest.approx(1.0, abs=1e-6)


def test_design_does_not_depend_on_digits_below_its_inputs_precision() -> None:
    # an estimate read back from a file, or recomputed after a change far below its
    # precision, gives the same design: motion and prediction bit for bit
    limits = ExcitationLimits(-0.2, 0.3, 0.8, 1.0, 20.0, 1000.0)
    a = design_experiment(PLANT, limits, NOISE, FAST)
    nudged = DesignPlant(PlantParams(2e-3 * (1 + 3e-11), 1e-2, 1e-2 * (1 - 1e-9), -1e-2), 0.1)
    b = design_experiment(
        nudged,
        limits,
        SensorNoise(NOISE.torque_noise_nm * (1 + 1e-10), NOISE.encoder_quantum_rad),
        FAST,
    )
    assert b.motion == a.motion
    np.testing.assert_array_equal(b.reference_rad, a.reference_rad)
    np.testing.assert_array_equal(b.prediction.std, a.prediction.std)
    assert b.plant is nudged  # the design states its inputs as given


@pytest.mark.slow
def test_design_does_not_change_with_the_current_unit() -> None:
    # km x 8 with the current limit / 8 is the same axis in other current units (a power of
    # two: exact in floating point); the design's closed loop states its tuning in current
    # limits, so the predicted logs, and the fits on them, are the same
    limits = ExcitationLimits(-0.2, 0.3, 0.8, 1.0, 20.0, 1000.0)
    a = design_experiment(PLANT, limits, NOISE, FAST)
    scaled = DesignPlant(PLANT.params, 8 * PLANT.km_nm_per_a)
    b = design_experiment(
        scaled, ExcitationLimits(-0.2, 0.3, 0.8, 1.0 / 8, 20.0, 1000.0), NOISE, FAST
    )
    np.testing.assert_allclose(b.motion.a_rad_s, a.motion.a_rad_s, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(b.prediction.std, a.prediction.std, rtol=1e-6)


def test_infeasible_limits_are_option_errors() -> None:
    with pytest.raises(OptionError, match="--max-current"):
        design_experiment(PLANT, ExcitationLimits(0, 0.4, 1, 0.15, 20, 1000), NOISE, FAST)
    with pytest.raises(OptionError, match="--rate"):
        design_experiment(PLANT, ExcitationLimits(0, 0.4, 1, 1, 20, 50), NOISE, FAST)
    with pytest.raises(OptionError, match="empty"):
        ExcitationLimits(0.4, 0.0, 1, 1, 20, 1000)


@pytest.mark.parametrize(
    ("args", "what"),
    [
        (["--max-current", "0.15"], "--max-current"),
        (["--rate", "50"], "--rate"),
        (["--angle-unit", "grad"], "--angle-unit"),
    ],
)
def test_cli_refuses_infeasible_limits_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], what: str
) -> None:
    base = {
        "--J": "2e-3", "--d": "1e-2", "--tau-c": "1e-2", "--tau-u": "-1e-2", "--km": "0.1",
        "--max-speed": "1", "--max-current": "1", "--duration": "20", "--rate": "1000",
    }  # fmt: skip
    for key, value in zip(args[::2], args[1::2], strict=True):
        base[key] = value
    argv = ["excite", "--angle-range", "0", "0.4", "--out", str(tmp_path / "x")]
    argv += [x for kv in base.items() for x in kv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and what in err[0]
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())


@pytest.mark.slow
def test_designed_log_identifies_within_the_predicted_precision(tmp_path: Path) -> None:
    """excite -> simulate --reference -> analyze on the sample platform's 2c axis."""
    out = tmp_path / "design"
    truth = {"J": 2e-3, "d": 1e-2, "tau_c": 1e-2, "tau_u": -1e-2}
    argv = ["excite", "--out", str(out), "--angle-range", "0", "25", "--angle-unit", "deg"]
    argv += ["--max-speed", "57", "--max-current", "1", "--duration", "30", "--rate", "1000"]
    argv += ["--km", "0.1"] + [
        x for k, v in truth.items() for x in ("--" + k.replace("_", "-"), str(v))
    ]
    assert main(argv) == 0
    doc = json.loads((out / "design.json").read_text())
    table = np.loadtxt(out / "reference.csv", delimiter=",", skiprows=1)
    assert table.shape == (30_001, 3) and table[0, 0] == 0.0
    log = tmp_path / "designed.mcap"
    sim = doc["simulate"].split()
    sim[sim.index("--out") + 1] = str(log)
    assert main(sim[1:]) == 0
    assert main(["analyze", str(log), "--out", str(tmp_path / "an")]) == 0
    seg = json.loads((tmp_path / "an" / "summary.json").read_text())["segments"][0]
    for name, value in truth.items():
        size = max(abs(value), truth["tau_c"])
        tol = 0.02 if name == "J" else 0.05
        assert abs(seg["batch"]["estimate"][name] - value) <= tol * size, name
        lo, hi = seg["bounds"][name]
        assert lo <= value <= hi, name
        ratio = seg["batch"]["std"][name] / doc["prediction"][name]["std"]
        assert 1 / 1.5 <= ratio <= 1.5, (name, ratio)


@pytest.mark.slow
def test_design_from_the_sample_report_reads_its_estimates(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parent.parent
    out = tmp_path / "d"
    argv = ["excite", "--from", str(root / "reports/paper_2c_4c/summary.json"), "--config", "4c"]
    argv += ["--angle-range", "-10", "30", "--angle-unit", "deg", "--max-speed", "60"]
    argv += ["--max-current", "1.5", "--duration", "20", "--out", str(out)]
    assert main(argv) == 0
    doc = json.loads((out / "design.json").read_text())
    summary = json.loads((root / "reports/paper_2c_4c/summary.json").read_text())
    conf = next(c for c in summary["configurations"] if c["label"] == "4c")
    assert doc["plant"]["estimate"] == pytest.approx(conf["estimate"])
    assert doc["limits"]["rate_hz"] == pytest.approx(1000.0)
    assert doc["source"]["configuration"] == "4c"
    for name, (lo, hi) in conf["bounds"].items():
        box = doc["plant"]["box"][name]
        assert box[0] <= lo + 1e-15 and hi - 1e-15 <= box[1]
    assert (out / "reference.mcap").stat().st_size > 0
    assert (out / "excite.html").read_text().count("<img") == 3
