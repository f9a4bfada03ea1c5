"""The batch reference estimator (IDIM-LS/IV) against oracles: the truth of noise-free and
noisy simulations, numpy's least squares on the same matrix, a Monte Carlo of its covariance,
and exact invariances (km, the unit of the angle)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from camplat_ident.errors import OptionError
from camplat_ident.estimation import batch as bt
from camplat_ident.simulation.experiment import (
    ExperimentOptions,
    SegmentConfig,
    load_config,
    run_experiment,
)

KM = 0.1
T = 1e-3


def _run(config: str, seed: int, seconds: float, noise: bool, profile: str = "paper"):  # type: ignore[no-untyped-def]
    base = load_config(config)
    cfg = SegmentConfig(base.label, dataclasses.replace(base.plant, ripple_nm=0.0))
    exp = run_experiment(
        [cfg], ExperimentOptions(duration_s=seconds, seed=seed, profile=profile, noise=noise)
    )
    sim = exp.segments[0].sim
    return sim.angle_rad, sim.current_a, cfg.plant.params.as_array()


@pytest.mark.parametrize("profile", ["paper", "chirp", "square"])
@pytest.mark.parametrize("config", ["2c", "4c"])
def test_recovers_the_truth_of_a_noise_free_simulation(config: str, profile: str) -> None:
    angle, current, truth = _run(config, 1, 30.0, noise=False, profile=profile)
    est = bt.batch_estimate(angle, current, T, KM, held_current=True)
    assert est is not None
    np.testing.assert_allclose(est.p, truth, rtol=6e-3)
    assert est.relative_torque_error < 0.03


def test_noisy_estimate_lies_within_its_uncertainty() -> None:
    angle, current, truth = _run("2c", 3, 30.0, noise=True)
    est = bt.batch_estimate(angle, current, T, KM)
    assert est is not None
    assert np.all(np.abs(est.p - truth) < 5 * est.std + 0.01 * np.abs(truth))
    assert est.method == "IV"
    assert 1.0 <= est.condition_number < 10.0


def test_least_squares_equals_numpy_on_the_same_matrix() -> None:
    """The compiled normal equations against np.linalg.lstsq of the explicit regressor, built
    here from the whole-signal filtering (held current, zero-phase filtered angle, current,
    sgn(v) and cos(phi); the fit's mask)."""
    from camplat_ident.analysis.fit import filtfilt_bounded

    angle, current, _ = _run("4c", 2, 10.0, noise=True)
    cutoff, floor = bt.choose_cutoff(angle, T)
    sos = signal.butter(4, cutoff, fs=1 / T, output="sos")
    rest = 5 * 2 * np.pi * np.sqrt(floor * cutoff**3 / 3)
    valid = np.ones(angle.size, bool)
    # sgn(v) through the non-ringing sign filter (batch.sign_filter), as the fit takes it
    smooth = filtfilt_bounded(bt.sign_filter(cutoff, T, 4.0), angle)
    motion = np.sign(np.gradient(smooth, T)).astype(np.int8)
    streamed = bt._filter_angle(
        angle.copy(), valid, sos, True, T, cutoff, rest, bt.BatchOptions(), motion
    )
    assert streamed is not None
    phi, use = streamed[0], streamed[1]
    held = current.copy()
    held[1:] = (current[1:] + current[:-1]) * 0.5  # the drive holds I_{k-1} over the interval
    y = KM * filtfilt_bounded(sos, held)
    v = np.gradient(phi, T)
    sgn = filtfilt_bounded(sos, np.sign(np.gradient(smooth, T)))
    g = filtfilt_bounded(sos, np.cos(phi))
    W = np.column_stack([np.gradient(v, T), v, sgn, g])[use]
    expected = np.linalg.lstsq(W, y[use], rcond=None)[0]
    est = bt.batch_estimate(angle, current, T, KM, held_current=True)
    assert est is not None
    np.testing.assert_allclose(est.p_ls, expected, rtol=1e-9)


def test_covariance_matches_the_spread_over_seeds() -> None:
    """Monte Carlo: the predicted std is the spread of the estimates within a factor 2."""
    estimates, stds = [], []
    for seed in range(16):
        angle, current, _ = _run("2c", 100 + seed, 8.0, noise=True)
        est = bt.batch_estimate(angle, current, T, KM, held_current=True)
        assert est is not None
        estimates.append(est.p)
        stds.append(est.std)
    spread = np.std(estimates, axis=0, ddof=1)
    predicted = np.median(stds, axis=0)
    ratio = predicted / spread
    assert np.all((ratio > 0.5) & (ratio < 2.5)), ratio


@pytest.mark.parametrize("factor", [1e-3, 0.37, 10.0, 2.5e4])
def test_km_scales_every_parameter_exactly(factor: float) -> None:
    angle, current, _ = _run("2c", 4, 8.0, noise=True)
    a = bt.batch_estimate(angle, current, T, KM)
    b = bt.batch_estimate(angle, current, T, KM * factor)
    assert a is not None and b is not None
    np.testing.assert_allclose(b.p, a.p * factor, rtol=1e-9)
    np.testing.assert_allclose(b.std, a.std * factor, rtol=1e-6)
    assert b.cutoff_hz == a.cutoff_hz


def test_cutoff_follows_the_data_not_a_fixed_frequency() -> None:
    """A slow chirp gets a lower cut-off than fast steps; both below a fifth of the rate."""
    slow, _, _ = _run("2c", 1, 20.0, noise=True, profile="chirp")
    fast, _, _ = _run("2c", 1, 20.0, noise=True, profile="square")
    f_slow, _ = bt.choose_cutoff(slow, T)
    f_fast, _ = bt.choose_cutoff(fast, T)
    assert f_slow < f_fast <= 200.0


def test_no_acceleration_leaves_the_inertia_undetermined() -> None:
    n = 5000
    angle = np.linspace(0.0, 1.0, n)  # constant speed: no acceleration, one direction
    current = np.full(n, 0.2)
    est = bt.batch_estimate(angle, current, T, KM)
    assert est is None or est.std[0] > 0.5 * abs(est.p[0])
    assert bt.batch_estimate(np.zeros(n), np.zeros(n), T, KM) is None


def test_streamed_columns_equal_the_whole_signal_filtering() -> None:
    """batch_estimate filters sgn(v) and cos(phi) block by block and keeps them at the fitted
    samples only; that equals filtfilt of the whole columns bit for bit (a log of several
    filter blocks), and the streamed Welch spectrum equals scipy's."""
    from camplat_ident.analysis.fit import FILTER_BLOCK, filtfilt_bounded

    exp = run_experiment(
        [load_config("2c")], ExperimentOptions(duration_s=3.5 * FILTER_BLOCK / 1000.0, seed=8)
    )
    sim = exp.segments[0].sim
    angle, current = sim.angle_rad.copy(), sim.current_a.copy()
    T = exp.axis.sample_time_s
    cutoff, floor = bt.choose_cutoff(angle, T)
    sos = signal.butter(4, cutoff, fs=1 / T, output="sos")
    rest = 5.0 * 2.0 * np.pi * np.sqrt(floor * cutoff**3 / 3.0)
    valid = np.isfinite(angle) & np.isfinite(current)
    motion = bt.motion_signs(angle, bt.sign_filter(cutoff, T, 4.0), T)
    streamed = bt._filter_angle(
        angle.copy(), valid, sos, True, T, cutoff, rest, bt.BatchOptions(), motion
    )
    assert streamed is not None
    phi, use, _, sgn, g, _ = streamed
    whole_phi = filtfilt_bounded(sos, angle.copy())
    smooth = filtfilt_bounded(bt.sign_filter(cutoff, T, 4.0), angle.copy())
    whole_sgn = filtfilt_bounded(sos, np.sign(np.gradient(smooth, T)))
    whole_g = filtfilt_bounded(sos, np.cos(whole_phi))
    np.testing.assert_array_equal(phi, whole_phi)
    np.testing.assert_array_equal(sgn, whole_sgn[use])
    np.testing.assert_array_equal(g, whole_g[use])
    seg = int(min(bt.PSD_SEGMENT, max(64, angle.size // 8)))
    f0, p0 = signal.welch(angle, fs=1 / T, nperseg=seg, detrend="linear")
    f1, p1 = bt._welch(angle, 1 / T, seg, bt.PSD_MAX_SAMPLES)
    np.testing.assert_array_equal(f0, f1)
    np.testing.assert_allclose(p1, p0, rtol=1e-11)


def test_weak_instruments_keep_least_squares() -> None:
    """An IV std above iv_max_std_ratio times the LS one keeps the LS estimate, with a note;
    the guard at its loosest (inf) keeps the IV."""
    angle, current, _ = _run("2c", 4, 8.0, noise=True)
    loose = bt.batch_estimate(
        angle, current, T, KM, options=bt.BatchOptions(iv_max_std_ratio=math.inf)
    )
    assert loose is not None and loose.method == "IV"
    ratio = float(np.max(loose.std / np.sqrt(np.diag(loose.cov_ls))))
    tight = bt.batch_estimate(
        angle, current, T, KM, options=bt.BatchOptions(iv_max_std_ratio=max(1.0, 0.5 * ratio))
    )
    assert ratio > 1.0  # (1.04 on this log)
    assert tight is not None and tight.method == "LS"
    np.testing.assert_array_equal(tight.p, tight.p_ls)
    assert any("weak instruments" in n for n in tight.notes)
    with pytest.raises(OptionError):
        bt.BatchOptions(iv_max_std_ratio=0.5)
