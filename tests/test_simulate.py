"""simulate: the closed loop of sec. VII, and logs that stock MCAP readers decode exactly."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from camplat_ident import kernel
from camplat_ident.errors import DataError, OptionError
from camplat_ident.options import BoundsOptions
from camplat_ident.simulate.experiment import (
    Experiment,
    ExperimentOptions,
    load_bounds,
    load_config,
    reference_profile,
    run_experiment,
)
from camplat_ident.simulate.log import write_experiment
from cli.main import app
from tests.mcap_decode import decode_topics, truth_metadata

runner = CliRunner()


@pytest.fixture(scope="module")
def paper_runs() -> dict[str, Experiment]:
    return {
        label: run_experiment([load_config(label)], ExperimentOptions(duration_s=60.0, seed=0))
        for label in ("2c", "4c")
    }


def _step_responses(exp: Experiment) -> tuple[list[float], list[float]]:
    """Overshoot (fraction of the step) and 2 % settling time of each step after 20 s."""
    sim = exp.segments[0].sim
    t, ref, phi = sim.time_s, sim.reference_rad, sim.true_angle_rad
    overshoot, settle = [], []
    for k in np.flatnonzero(np.abs(np.diff(ref)) > np.deg2rad(10.0)) + 1:
        if t[k] < 20.0:
            continue
        frac = (phi[k : k + 900] - ref[k - 1]) / (ref[k] - ref[k - 1])
        overshoot.append(float(frac.max() - 1.0))
        outside = np.flatnonzero(np.abs(frac - 1.0) > 0.02)
        settle.append((outside[-1] + 1) * exp.axis.sample_time_s)
    return overshoot, settle


def test_steps_settle_without_overshoot_and_4c_is_slower(paper_runs: dict[str, Experiment]) -> None:
    over_2c, settle_2c = _step_responses(paper_runs["2c"])
    over_4c, settle_4c = _step_responses(paper_runs["4c"])
    assert len(over_2c) >= 10
    assert len(over_4c) >= 10
    assert max(over_2c) < 0.05
    assert max(over_4c) < 0.05
    # t_s = lambda*sqrt(J_hat): sqrt(3) slower for three times the inertia
    ratio = np.median(settle_4c) / np.median(settle_2c)
    assert 1.4 < ratio < 2.1


def test_ramps_are_tracked_after_convergence(paper_runs: dict[str, Experiment]) -> None:
    for exp in paper_runs.values():
        sim = exp.segments[0].sim
        t = sim.time_s
        phase = t % 10.0
        # ramp phases after the first minute's convergence, away from the slope reversals and
        # the switch from the square wave
        ramp = ((t // 10.0) % 2 == 1) & (t > 25.0) & (phase > 1.0) & (np.abs(phase - 5.0) > 0.25)
        err = np.rad2deg(sim.reference_rad[ramp] - sim.true_angle_rad[ramp])
        assert np.sqrt(np.mean(err**2)) < 0.2


def test_estimates_converge_to_constants(paper_runs: dict[str, Experiment]) -> None:
    """Over the last 20 s J_hat and d_hat stay within 5 %; tau_c_hat and tau_u_hat shift by
    up to about +-5 % between step and ramp phases (sec. VII: the estimates depend on the kind
    of experiment) and stay within 12 %."""
    for exp in paper_runs.values():
        est = exp.segments[0].sim.estimates
        late = est[40_000:, kernel.OUT_J : kernel.OUT_TU + 1]
        spread = (late.max(axis=0) - late.min(axis=0)) / np.abs(late.mean(axis=0))
        assert np.all(spread < [0.05, 0.05, 0.12, 0.12]), spread
        truth = exp.segments[0].config.plant.params.as_array()
        assert np.all(np.abs(late[-1] / truth - 1) < 0.15)


@pytest.fixture(scope="module")
def two_segment_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Experiment]:
    exp = run_experiment(
        [load_config("2c"), load_config("4c")],
        ExperimentOptions(duration_s=3.0, seed=4, jitter_s=2e-4),
    )
    path = tmp_path_factory.mktemp("logs") / "two.mcap"
    write_experiment(path, exp, "ros2")
    return path, exp


@pytest.mark.parametrize("encoding", ["ros2", "json"])
def test_log_decodes_exactly_with_stock_readers(
    two_segment_log: tuple[Path, Experiment], tmp_path: Path, encoding: str
) -> None:
    path, exp = two_segment_log
    if encoding == "json":
        path = tmp_path / "two.json.mcap"
        write_experiment(path, exp, "json")
    topics = decode_topics(path)
    sims = [s.sim for s in exp.segments]
    times = np.concatenate([s.time_s for s in exp.segments])
    stamps = np.round(times * 1e9).astype(np.int64)
    js = topics["/camplat/joint_states"]
    np.testing.assert_array_equal(js["stamp_ns"], stamps)
    np.testing.assert_array_equal(js["position"], np.concatenate([s.angle_rad for s in sims]))
    np.testing.assert_array_equal(js["effort"], np.concatenate([s.current_a for s in sims]))
    ref = topics["/camplat/reference"]
    np.testing.assert_array_equal(ref["position"], np.concatenate([s.reference_rad for s in sims]))
    est = topics["/camplat/estimates"]
    np.testing.assert_array_equal(
        est["j_hat"], np.concatenate([s.estimates[:, kernel.OUT_J] for s in sims])
    )
    np.testing.assert_array_equal(
        est["resets"], np.concatenate([s.estimates[:, kernel.OUT_RESETS] for s in sims])
    )
    truth = topics["/camplat/truth"]
    np.testing.assert_array_equal(truth["angle"], np.concatenate([s.true_angle_rad for s in sims]))
    # log_time follows the stamp by the recording latency plus jitter
    delay = js["log_time_ns"] - js["stamp_ns"]
    assert delay.min() >= 200_000
    assert delay.max() < 200_000 + 2_000_000
    # the camera exchange: no message for 5 s between the segments
    gap = np.diff(stamps).max() * 1e-9
    assert gap == pytest.approx(5.0 + exp.axis.sample_time_s, abs=1e-9)


def test_truth_metadata(two_segment_log: tuple[Path, Experiment]) -> None:
    path, exp = two_segment_log
    meta = truth_metadata(path)
    assert meta["km"] == exp.axis.km_nm_per_a
    assert meta["sample_time_s"] == exp.axis.sample_time_s
    labels = [s["label"] for s in meta["segments"]]
    assert labels == ["2c", "4c"]
    seg = meta["segments"][1]
    assert seg["t_start_s"] == pytest.approx(exp.segments[1].t_start_s)
    assert seg["J"] == 6e-3
    assert seg["tau_u"] > 0
    assert meta["segments"][0]["tau_u"] < 0


@pytest.mark.slow
def test_kalman_estimates_against_truth_topic(tmp_path: Path) -> None:
    """After the first steps (t > 5 s) the Kalman velocity is within 5 % RMS of the true one and
    tau_d_hat within 2 mN m (median) of what the feedforward (24) leaves of the disturbance."""
    exp = run_experiment([load_config("2c")], ExperimentOptions(duration_s=12.0, seed=5))
    path = tmp_path / "kalman.mcap"
    write_experiment(path, exp)
    topics = decode_topics(path)
    est, truth = topics["/camplat/estimates"], topics["/camplat/truth"]
    settled = est["stamp_ns"] > 5_000_000_000
    v_err = est["phi_dot_hat"][settled] - truth["velocity"][settled]
    assert np.sqrt(np.mean(v_err**2)) < 0.05 * np.sqrt(np.mean(truth["velocity"][settled] ** 2))
    moving = settled & (np.abs(truth["velocity"]) > 0.05)
    ff = est["tau_c_hat"] * np.sign(truth["velocity"]) + est["tau_u_hat"] * np.cos(truth["angle"])
    tau_err = est["tau_d_hat"][moving] - (truth["disturbance_torque"] - ff)[moving]
    assert np.median(np.abs(tau_err)) < 2e-3


def test_same_seed_same_data_other_seed_differs(tmp_path: Path) -> None:
    paths = []
    for i, seed in enumerate((11, 11, 12)):
        exp = run_experiment([load_config("2c")], ExperimentOptions(duration_s=1.0, seed=seed))
        paths.append(tmp_path / f"{i}.mcap")
        write_experiment(paths[-1], exp)
    assert paths[0].read_bytes() == paths[1].read_bytes()
    a, c = decode_topics(paths[0]), decode_topics(paths[2])
    assert not np.array_equal(
        a["/camplat/joint_states"]["effort"], c["/camplat/joint_states"]["effort"]
    )


def test_noise_none_logs_the_true_angle() -> None:
    exp = run_experiment([load_config("2c")], ExperimentOptions(duration_s=2.0, noise=False))
    sim = exp.segments[0].sim
    np.testing.assert_array_equal(sim.angle_rad, sim.true_angle_rad)
    noisy = run_experiment([load_config("2c")], ExperimentOptions(duration_s=2.0)).segments[0].sim
    q = 2 * math.pi / 2**16
    assert not np.array_equal(noisy.angle_rad, noisy.true_angle_rad)
    assert np.abs(noisy.angle_rad - noisy.true_angle_rad).max() <= q / 2 + 1e-15


def test_profiles() -> None:
    T = 1e-3
    square = reference_profile("square", 4.0, T)
    assert set(np.round(np.rad2deg(np.unique(square)), 9)) == {0.0, 15.0}
    ramp = reference_profile("ramp", 10.0, T)
    assert np.rad2deg(np.abs(np.diff(ramp)).max() / T) == pytest.approx(5.0)
    chirp = reference_profile("chirp", 20.0, T)
    assert np.rad2deg(np.abs(chirp).max()) == pytest.approx(10.0, rel=1e-3)
    with pytest.raises(OptionError, match="profile"):
        reference_profile("sine", 1.0, T)


def test_custom_config_and_bounds_reach_the_controller(tmp_path: Path) -> None:
    cfg = tmp_path / "heavy.toml"
    cfg.write_text('label = "3c"\nJ = 0.004\nd = 0.015\ntau_c = 0.01\ntau_u = 0.002\n')
    bounds = tmp_path / "bounds.toml"
    bounds.write_text(
        "[3c]\nJ = [0.0045, 0.005]\nd = [0.0, 0.05]\ntau_c = [0.0, 0.05]\ntau_u = [-0.05, 0.05]\n"
    )
    out = tmp_path / "custom.mcap"
    result = runner.invoke(
        app,
        [
            "simulate",
            "--out",
            str(out),
            "--config",
            str(cfg),
            "--duration",
            "3",
            "--bounds",
            str(bounds),
        ],
    )
    assert result.exit_code == 0, result.output
    meta = truth_metadata(out)
    assert meta["segments"][0]["label"] == "3c"
    assert meta["segments"][0]["J"] == 0.004
    j_hat = decode_topics(out)["/camplat/estimates"]["j_hat"]
    # the true J (0.004) lies below the seeded bounds: projection keeps J_hat inside them
    assert j_hat.min() >= 0.0045 * (1 - 1e-12)
    assert j_hat.max() <= 0.005 * (1 + 1e-12)
    assert load_bounds(bounds)["3c"].J_kgm2 == (0.0045, 0.005)


@pytest.mark.parametrize(
    ("args", "message", "code"),
    [
        (["--config", "missing.toml"], "configuration file not found", 1),
        (["--config", "5c"], "unknown configuration '5c'", 2),
        (["--profile", "sine"], "unknown profile 'sine'", 2),
        (["--duration", "0"], "duration must be > 0", 2),
    ],
)
def test_simulate_errors_are_one_line(
    tmp_path: Path, args: list[str], message: str, code: int
) -> None:
    out = tmp_path / "x.mcap"
    result = runner.invoke(app, ["simulate", "--out", str(out), *args])
    assert result.exit_code == code
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("error: ")
    assert message in lines[0]
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no temporary file left behind


def test_failed_write_keeps_the_previous_log(tmp_path: Path) -> None:
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"previous")
    result = runner.invoke(app, ["simulate", "--out", str(out), "--config", "nope.toml"])
    assert result.exit_code == 1
    assert out.read_bytes() == b"previous"


def test_bad_bounds_file(tmp_path: Path) -> None:
    bad = tmp_path / "b.toml"
    bad.write_text("[2c]\nJ = [2, 1]\n")
    with pytest.raises(DataError, match=r"\[2c\] needs J, d, tau_c, tau_u"):
        load_bounds(bad)
    partial = tmp_path / "p.toml"
    partial.write_text("[2c]\nJ = [0.001, 0.003]\n")  # the others were not identifiable
    bounds = load_bounds(partial)["2c"]
    assert bounds.J_kgm2 == (0.001, 0.003)
    assert bounds.tau_c_nm == BoundsOptions().tau_c_nm


def test_the_closed_loop_does_not_change_with_the_current_unit() -> None:
    """The same axis with its drive's current in units 8 times larger (km x8, the current
    limit and the current's noise /8; a power of two, so the change of unit is exact in
    floating point): the online estimator's prior, drift model and windup limit, and its
    Kalman filter's disturbance noise, are stated in units of the current limit, so the
    loop applies the same torques, follows the same angles and estimates the same
    parameters, to the bit (before, its torques differed by half their RMS and its angles by
    50 encoder counts)."""
    from camplat_ident.model import AxisConstants
    from camplat_ident.options import ControlOptions, EstimatorOptions
    from camplat_ident.simulation.closed_loop import (
        BUILTIN_CONFIGS,
        SensorOptions,
        paper_reference,
        simulate_closed_loop,
    )

    runs = []
    for scale in (1.0, 8.0):
        axis = AxisConstants(km_nm_per_a=0.1 * scale, sample_time_s=1e-3)
        sim = simulate_closed_loop(
            BUILTIN_CONFIGS["2c"],
            axis,
            paper_reference(20.0, 1e-3),
            options=EstimatorOptions(control=ControlOptions(current_limit_a=2.0 / scale)),
            sensors=SensorOptions(current_noise_a=0.003 / scale),
            seed=3,
        )
        runs.append((sim.current_a * axis.km_nm_per_a, sim.angle_rad, sim.estimates))
    (tau_a, phi_a, est_a), (tau_b, phi_b, est_b) = runs
    np.testing.assert_array_equal(tau_b, tau_a)
    np.testing.assert_array_equal(phi_b, phi_a)
    same = ("J_hat", "d_hat", "tau_c_hat", "tau_u_hat", "trace_P", "phi_dot_hat", "tau_d_hat")
    for name in same:
        c = kernel.OUTPUT_COLUMNS.index(name)
        np.testing.assert_array_equal(est_b[:, c], est_a[:, c], err_msg=name)
