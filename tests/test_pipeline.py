"""The whole pipeline: identification on quantised noisy data, resetting, online == replay."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from camplat_ident import (
    DataError,
    EstimatorOptions,
    FilterOptions,
    OnlineEstimator,
    OptionError,
    RegressionForm,
    ResetOptions,
    RlsOptions,
    kernel,
    replay,
)
from camplat_ident.simulation.closed_loop import (
    BUILTIN_CONFIGS,
    SensorOptions,
    SimulationResult,
    TruePlant,
    paper_reference,
    simulate_closed_loop,
)
from tests.conftest import AXIS, TRUTH_2C

SHORT = Path(__file__).resolve().parent.parent / "sample_logs" / "paper_2c_json.mcap"


def test_identification_with_input_filter_is_accurate(sim_2c: SimulationResult) -> None:
    result = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS)
    J, d, tau_c, tau_u = result.final
    truth = TRUTH_2C
    assert pytest.approx(truth.J_kgm2, rel=0.05) == J
    assert d == pytest.approx(truth.d_nms_per_rad, rel=0.15)
    assert tau_c == pytest.approx(truth.tau_c_nm, rel=0.15)
    assert tau_u == pytest.approx(truth.tau_u_nm, rel=0.15)
    # signs (NOTES 1): tau_c > 0 and tau_u < 0 in the plant come out so
    assert tau_c > 0
    assert tau_u < 0


def test_unfiltered_regression_is_biased(sim_2c: SimulationResult) -> None:
    """NOTES 4: without the input filter quantisation noise biases the equation error."""
    opts = EstimatorOptions(filter=FilterOptions(enabled=False))
    J, d, _tau_c, _ = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS, opts).final
    assert abs(J / TRUTH_2C.J_kgm2 - 1) > 0.5
    assert abs(d / TRUTH_2C.d_nms_per_rad - 1) > 0.5
    # and the bias is from noise: on an ideal encoder without current noise it vanishes
    clean = simulate_closed_loop(
        TruePlant(TRUTH_2C), AXIS, paper_reference(60.0, AXIS.sample_time_s), sensors=IDEAL, seed=3
    )
    J_c = replay(clean.angle_rad, clean.current_a, AXIS, opts).final[0]
    assert J_c == pytest.approx(TRUTH_2C.J_kgm2, rel=0.05)


IDEAL = SensorOptions(counts_per_rev=0, current_noise_a=0.0)


@pytest.fixture(scope="module")
def ideal_2c() -> SimulationResult:
    """The 2c experiment with an ideal encoder and no current noise."""
    return simulate_closed_loop(
        TruePlant(TRUTH_2C), AXIS, paper_reference(60.0, AXIS.sample_time_s), sensors=IDEAL, seed=3
    )


def _errors(sim: SimulationResult, opts: EstimatorOptions) -> np.ndarray:
    final = replay(sim.angle_rad, sim.current_a, AXIS, opts).final
    return np.abs(final / TRUTH_2C.as_array() - 1)


def test_paper_and_aligned_forms_on_the_same_data(
    sim_2c: SimulationResult, ideal_2c: SimulationResult
) -> None:
    """NOTES 4b: both forms run; the aligned one is the more accurate, on clean and noisy data."""
    no_reset = ResetOptions(enabled=False)  # compare the regressions, not the jump detector
    for sim, limit in ((ideal_2c, 0.01), (sim_2c, 0.05)):
        aligned = _errors(sim, EstimatorOptions(reset=no_reset))
        paper = _errors(
            sim, EstimatorOptions(rls=RlsOptions(form=RegressionForm.PAPER), reset=no_reset)
        )
        assert np.all(paper < 0.05), paper
        assert aligned[:2].max() < limit, aligned
        assert aligned[:2].sum() < paper[:2].sum()


def test_held_current_timing_removes_the_half_sample_bias(ideal_2c: SimulationResult) -> None:
    """The simulator holds I_k over [t_k, t_k + T): (I_{k-1} + I_{k-2})/2 is unbiased, I_{k-1}
    is half a sample late (d about 3.5 % low here)."""
    held = _errors(ideal_2c, EstimatorOptions())
    sampled = _errors(ideal_2c, EstimatorOptions(rls=RlsOptions(held_current=False)))
    assert held[0] < 0.005
    assert held[1] < 0.01
    assert sampled[1] > 0.02


def test_decimation_keeps_the_estimate(sim_2c: SimulationResult) -> None:
    opts = EstimatorOptions(filter=FilterOptions(decimation=10))
    result = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS, opts)
    full = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS)
    assert result.counters.n_updates == pytest.approx(full.counters.n_updates / 10, rel=0.01)
    np.testing.assert_allclose(result.final, full.final, rtol=0.03)


@pytest.mark.parametrize(
    ("factor", "detect_within_s"), [(3.0, 0.5), (1.0 / 3.0, 1.5)], ids=["tripled", "third"]
)
def test_resetting_tracks_a_jump_of_the_inertia(factor: float, detect_within_s: float) -> None:
    """J jumps at t = 40 s; with resetting J_hat is within 5 % of the new J within 2.5 s."""
    jumped = dataclasses.replace(TRUTH_2C, J_kgm2=factor * TRUTH_2C.J_kgm2)
    sim = simulate_closed_loop(
        TruePlant(TRUTH_2C),
        AXIS,
        paper_reference(80.0, AXIS.sample_time_s),
        seed=3,
        changes=((40.0, jumped),),
    )
    t = np.arange(sim.angle_rad.size) * AXIS.sample_time_s
    with_reset = replay(sim.angle_rad, sim.current_a, AXIS)
    resets_at = t[np.flatnonzero(np.diff(with_reset.column("resets")) > 0) + 1]
    assert resets_at.size == 1
    assert 40.0 <= resets_at[0] < 40.0 + detect_within_s  # detected after the jump, not before
    J = with_reset.column("J_hat")
    assert np.all(np.abs(J[t >= 42.5] / jumped.J_kgm2 - 1) < 0.05)
    assert np.all(np.abs(J[(t > 20.0) & (t < 40.0)] / TRUTH_2C.J_kgm2 - 1) < 0.05)
    # without resetting the covariance has closed and the estimate lags far behind
    no_reset = replay(
        sim.angle_rad, sim.current_a, AXIS, EstimatorOptions(reset=ResetOptions(enabled=False))
    )
    assert abs(no_reset.column("J_hat")[t >= 42.5][0] / jumped.J_kgm2 - 1) > 0.3


def test_no_false_resets_in_a_long_stationary_run() -> None:
    for label in ("2c", "4c"):
        sim = simulate_closed_loop(
            BUILTIN_CONFIGS[label], AXIS, paper_reference(300.0, AXIS.sample_time_s), seed=2
        )
        assert sim.estimates[-1, kernel.OUT_RESETS] == 0


def test_online_object_equals_replay(sim_2c: SimulationResult) -> None:
    n = 8000
    angle, current = sim_2c.angle_rad[:n].copy(), sim_2c.current_a[:n].copy()
    angle[3000] = np.nan  # the skip path is part of the same step
    batch = replay(angle, current, AXIS)
    online = OnlineEstimator(AXIS)
    J = np.empty(n)
    tau_d = np.empty(n)
    k1 = np.empty(n)
    for k in range(n):
        e = online.step(angle[k], current[k])
        J[k], tau_d[k], k1[k] = e.J_kgm2, e.tau_d_nm, e.k1_a_per_rad
    np.testing.assert_allclose(J, batch.column("J_hat"), rtol=1e-12, atol=0)
    np.testing.assert_allclose(tau_d, batch.column("tau_d_hat"), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(k1, batch.column("k1"), rtol=1e-12, atol=0)
    np.testing.assert_allclose(online.theta, batch.theta, rtol=1e-12)
    assert online.counters == batch.counters


def test_simulated_controller_is_the_online_estimator(sim_2c: SimulationResult) -> None:
    """The simulator's controller, fed the same log, gives the replay's outputs bit for bit."""
    batch = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS)
    np.testing.assert_array_equal(batch.outputs, sim_2c.estimates)


def test_non_finite_samples_are_skipped_and_counted(sim_2c: SimulationResult) -> None:
    angle, current = sim_2c.angle_rad.copy(), sim_2c.current_a.copy()
    bad = np.arange(20_000, 20_500, 7)
    angle[bad] = np.nan
    current[bad + 1] = np.inf
    result = replay(angle, current, AXIS)
    assert result.counters.n_nonfinite == 2 * bad.size
    assert np.all(np.isfinite(result.outputs[:, 5:10]))
    assert np.all(np.isfinite(result.covariance))
    assert np.all(np.isfinite(result.theta))
    clean = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS)
    np.testing.assert_allclose(result.final, clean.final, rtol=0.02)


def test_replay_rejects_bad_arrays_and_options() -> None:
    with pytest.raises(DataError, match="same length"):
        replay(np.zeros(10), np.zeros(9), AXIS)
    with pytest.raises(DataError, match="one-dimensional"):
        replay(np.zeros((10, 2)), np.zeros((10, 2)), AXIS)
    with pytest.raises(DataError, match="empty"):
        replay(np.zeros(0), np.zeros(0), AXIS)
    with pytest.raises(OptionError, match="cutoff_hz"):
        replay(
            np.zeros(10),
            np.zeros(10),
            AXIS,
            EstimatorOptions(filter=FilterOptions(cutoff_hz=600.0)),
        )


def test_stride_keeps_every_nth_row_and_the_last(sim_2c: SimulationResult) -> None:
    full = replay(sim_2c.angle_rad[:1001], sim_2c.current_a[:1001], AXIS)
    strided = replay(sim_2c.angle_rad[:1001], sim_2c.current_a[:1001], AXIS, stride=300)
    np.testing.assert_array_equal(strided.sample_index, [0, 300, 600, 900, 1000])
    np.testing.assert_array_equal(strided.outputs, full.outputs[strided.sample_index])
    df = strided.to_dataframe()
    assert list(df.index) == pytest.approx([0.0, 0.3, 0.6, 0.9, 1.0])
    assert "J_hat" in df.columns


@pytest.mark.parametrize(("stride", "block"), [(1, 64), (300, 64), (7, 1000), (1001, 250)])
def test_blocks_see_every_row_and_change_nothing(
    sim_2c: SimulationResult, stride: int, block: int
) -> None:
    """on_block gets each sample's row once, in order; the kept rows are those of a plain
    replay with the same stride, bit for bit."""
    angle, current = sim_2c.angle_rad[:1001], sim_2c.current_a[:1001]
    full = replay(angle, current, AXIS)
    seen: list[tuple[int, np.ndarray]] = []
    blocked = replay(
        angle,
        current,
        AXIS,
        stride=stride,
        block_size=block,
        on_block=lambda k0, rows: seen.append((k0, rows.copy())),
    )
    assert [k0 for k0, _ in seen] == list(range(0, 1001, block))
    np.testing.assert_array_equal(np.concatenate([r for _, r in seen]), full.outputs)
    plain = replay(angle, current, AXIS, stride=stride)
    np.testing.assert_array_equal(blocked.outputs, plain.outputs)
    np.testing.assert_array_equal(blocked.sample_index, plain.sample_index)
    np.testing.assert_array_equal(blocked.theta, plain.theta)
    np.testing.assert_array_equal(blocked.covariance, plain.covariance)
    assert blocked.counters == plain.counters


def _record_memory_setters(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The _memory setters replaced by recorders, wherever a module holds them."""
    import camplat_ident._memory
    import camplat_ident.pipeline
    import cli.main

    calls: list[str] = []
    for name in ("return_freed_memory", "ordinary_pages"):

        def record(name: str = name) -> bool:
            calls.append(name)
            return True

        for module in (camplat_ident._memory, camplat_ident.pipeline, cli.main):
            monkeypatch.setattr(module, name, record, raising=False)
    return calls


@pytest.mark.slow
def test_analyze_logs_leaves_the_process_settings_alone(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """A library call (a notebook's) does not change the process's malloc threshold or
    numpy's huge-page request, and gives BLAS back its threads (it runs with one); the analyze
    command sets the first two."""
    from threadpoolctl import threadpool_info, threadpool_limits
    from typer.testing import CliRunner

    from camplat_ident.pipeline import analyze_logs
    from cli.main import app

    calls = _record_memory_setters(monkeypatch)
    with threadpool_limits(limits=2, user_api="blas"):  # (the tests' processes run one)
        before = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
        result = analyze_logs([SHORT])
        after = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
    assert result.segments and calls == []
    assert before and after == before
    done = CliRunner().invoke(app, ["analyze", str(SHORT), "-o", str(tmp_path), "--quiet"])
    assert done.exit_code == 0, done.output
    assert sorted(set(calls)) == ["ordinary_pages", "return_freed_memory"]
