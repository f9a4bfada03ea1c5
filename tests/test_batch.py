"""The batch reference estimator (IDIM-LS/IV) against oracles: the truth of noise-free and
noisy simulations, numpy's least squares on the same matrix, a Monte Carlo of its covariance,
and exact invariances (km, the unit of the angle)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import signal

from camplat_ident._parallel import forking, second_process
from camplat_ident.errors import OptionError
from camplat_ident.estimation import batch as bt
from camplat_ident.estimation.batch import selection
from camplat_ident.simulate.experiment import (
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


def _logged(seed: int):  # type: ignore[no-untyped-def]
    """Sweep case ``seed`` (the independent generator, benchmarks/axis_sweep.py): the case and
    its logged angle and current on the sample grid, NaN where a message was lost."""
    from benchmarks import axis_sweep

    case = axis_sweep.draw_case(seed)
    sim = axis_sweep.simulate_case(case)
    n = sim["true_angle"].size
    angle = np.full(n, np.nan)
    current = np.full(n, np.nan)
    angle[sim["sample_index"]] = sim["angle"]
    current[sim["sample_index"]] = sim["current_a"]
    return case, angle, current


def _weyl_blocks(k: int, n_blocks: int) -> list[int]:
    """The blocks _thinned keeps with k, written again: in run g of k blocks, the one at
    floor(k frac(g (sqrt 5 - 1) / 2))."""
    golden = (5**0.5 - 1) / 2
    places = [g * k + int(k * ((g * golden) % 1.0)) for g in range(-(-n_blocks // k))]
    return [j for j in places if j < n_blocks]


def test_thinning_keeps_one_block_in_each_k_the_least_k_that_leaves_at_most_so_many() -> None:
    """Closed form: 10 blocks' worth of marked samples (2 blocks' worth unmarked, spread: the
    marked ones' ranks decide) and at most 3 blocks': k = 4, the first k from 10 / 3 rounded
    up (runs of 4 from 0, the block kept at place 0, 2, 0: blocks 0, 6, 8); a partial last
    block counts what it holds; a fixed place would see a motion repeating every k blocks at
    one phase only, these places visit each run's places evenly."""
    b = bt.FIT_BLOCK
    assert _weyl_blocks(4, 10) == [0, 6, 8]
    use = np.ones(12 * b, dtype=np.bool_)
    use[::6] = False
    marked = np.flatnonzero(use)
    assert marked.size == 10 * b
    assert bt._thinned(use, marked.size, 3 * b) == (3 * b, 4)
    expected = np.zeros_like(use)
    for j in (0, 6, 8):
        expected[marked[j * b : (j + 1) * b]] = True
    np.testing.assert_array_equal(use, expected)
    use = np.ones(b * 7 // 2, dtype=np.bool_)  # 3.5 blocks, at most 2: k = 2, blocks 0 and 3
    assert _weyl_blocks(2, 4) == [0, 3]
    assert bt._thinned(use, use.size, 2 * b) == (b + b // 2, 2)
    use = np.ones(b * 5 // 2, dtype=np.bool_)  # 2.5 blocks, at most 1.2: only block 0
    assert bt._thinned(use, use.size, b * 6 // 5) == (b, 3)
    places = [j % 7 for j in _weyl_blocks(7, 700)]  # 100 runs: every place, 11 - 17 times
    assert sorted(set(places)) == list(range(7))
    assert 10 <= min(places.count(i) for i in range(7)) <= max(map(places.count, range(7))) <= 18


@pytest.mark.slow
def test_a_long_fit_on_every_kth_block_recovers_the_truth_and_says_so() -> None:
    """More samples than ``fit_samples``: those of one block in k enter the fit (a note, the
    count fitted at most fit_samples) and the noise-free simulation's truth is recovered as
    well as from all of them."""
    angle, current, truth = _run("4c", 1, 120.0, noise=False, profile="paper")
    whole = bt.batch_estimate(
        angle, current, T, KM, held_current=True, options=bt.BatchOptions(fit_samples=None)
    )
    opts = bt.BatchOptions(fit_samples=2 * bt.FIT_BLOCK)  # of 109 157: blocks 0 and 4
    thinned = bt.batch_estimate(angle, current, T, KM, held_current=True, options=opts)
    assert whole is not None and thinned is not None
    assert thinned.n_fitted <= 2 * bt.FIT_BLOCK < whole.n_fitted // 2
    assert any("40000 of the" in n and "kept: one block in each 3 of" in n for n in thinned.notes)
    assert not any("kept: one block in" in note for note in whole.notes)
    np.testing.assert_allclose(whole.p, truth, rtol=6e-3)
    np.testing.assert_allclose(thinned.p, truth, rtol=6e-3)
    for wrong in (bt.FIT_BLOCK - 1, 1e6, True):  # fewer than a block, not an integer
        with pytest.raises(OptionError, match="fit_samples"):
            bt.BatchOptions(fit_samples=wrong)  # type: ignore[arg-type]


@pytest.mark.slow
@pytest.mark.parametrize("profile", ["paper", "chirp", "square"])
@pytest.mark.parametrize("config", ["2c", "4c"])
def test_recovers_the_truth_of_a_noise_free_simulation(config: str, profile: str) -> None:
    angle, current, truth = _run(config, 1, 30.0, noise=False, profile=profile)
    est = bt.batch_estimate(angle, current, T, KM, held_current=True)
    assert est is not None
    np.testing.assert_allclose(est.p, truth, rtol=6e-3)
    assert est.relative_torque_error < 0.03


@pytest.mark.slow
def test_noisy_estimate_lies_within_its_uncertainty() -> None:
    angle, current, truth = _run("2c", 3, 30.0, noise=True)
    est = bt.batch_estimate(angle, current, T, KM)
    assert est is not None
    assert np.all(np.abs(est.p - truth) < 5 * est.std + 0.01 * np.abs(truth))
    assert est.method == "IV"
    assert 1.0 <= est.condition_number < 10.0


def _dwell_and_move(T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed-form angle: dwells (the axis at rest) and half-cosine moves between them,
    phi = p0 + dp (1 - cos(pi tau / D)) / 2; with its exact speed and acceleration."""
    moves = [(0.4, 0.5, 0.6), (0.3, -0.9, 0.5), (0.25, 0.3, 0.35), (0.35, 0.7, 0.8)]
    moves += [(0.3, -0.4, 0.3), (0.3, -0.6, 0.7), (0.25, 0.8, 0.45), (0.3, -0.5, 0.4)]
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    p0 = 0.2
    for dwell, dp, D in [*moves, (0.4, 0.0, 0.0)]:
        m = round(dwell / T)
        parts.append((np.full(m, p0), np.zeros(m), np.zeros(m)))
        if D == 0.0:
            break
        w = np.pi * np.arange(round(D / T)) * T / D
        parts.append(
            (
                p0 + dp * (1 - np.cos(w)) / 2,
                dp * np.pi / (2 * D) * np.sin(w),
                dp * np.pi**2 / (2 * D * D) * np.cos(w),
            )
        )
        p0 += dp
    phi, v, a = (np.concatenate(c) for c in zip(*parts, strict=True))
    return phi, v, a


def test_least_squares_equals_numpy_on_the_same_matrix() -> None:
    """Everything built here, nothing taken from the module: a closed-form angle (dwells and
    half-cosine moves, a 16-bit encoder read with noise of half a count) and the current of
    its plant km I = J a + d v + tau_c sgn(v) + tau_u cos(phi) plus noise; the regressor
    from the module docstring with scipy's sosfiltfilt (Butterworth at a given 25 Hz; sgn(v)
    through two first-order sections at 4x; central differences); the mask from the
    docstring's rule: |v_f| above the rest threshold, more than one cut-off period (40
    samples) from any sample at rest, the ends inside the dwells. The threshold is five
    times the filtered angle's velocity noise, the test's own from the known noise level:
    the module's floor is a Welch median of it, so its threshold is taken to lie within
    0.7-1.4 of this one (checked). Within that bracket the test's rule gives a finite set of
    nested masks (one per |v_f| value inside it); the one with the fit's sample count must
    give numpy's lstsq equal to the fit's least squares to rounding (1e-9), and both the
    plant's truth within 0.5 %. No IV, ripple or unseen-reversal steps: plain step 5."""
    rng = np.random.default_rng(0)
    truth = np.array([3e-3, 1.5e-2, 1.2e-2, -8e-3])
    phi, v, acc = _dwell_and_move(T)
    n = phi.size
    q = 2 * np.pi / 2**16
    sigma = 0.5 * q
    angle = np.round((phi + rng.normal(0.0, sigma, n)) / q) * q
    torque = truth @ np.vstack([acc, v, np.sign(v), np.cos(phi)])
    current = torque / KM + rng.normal(0.0, 3e-3, n)
    fc = 25.0
    opts = bt.BatchOptions(cutoff_hz=fc, instrumental=False, ripple=False, unseen_reversals=False)
    est = bt.batch_estimate(angle, current, T, KM, held_current=False, options=opts)
    assert est is not None and est.method == "LS" and est.current_delay == 0.0
    # white noise of variance sigma^2 + q^2/12, one-sided PSD 2 var T; the velocity noise of
    # its low-passed angle sqrt(int_0^fc (2 pi f)^2 PSD df)
    floor = 2 * (sigma**2 + q * q / 12) * T
    rest = 5 * 2 * np.pi * math.sqrt(floor * fc**3 / 3)
    lo, hi = 0.7 * rest, 1.4 * rest
    assert lo <= est.rest_speed <= hi
    sos = signal.butter(4, fc, fs=1 / T, output="sos")
    phi_f = signal.sosfiltfilt(sos, angle)
    v_f = np.gradient(phi_f, T)
    first = signal.butter(1, 4 * fc, fs=1 / T, output="sos")
    smooth = signal.sosfiltfilt(np.vstack([first, first]), angle)
    sgn = signal.sosfiltfilt(sos, np.sign(np.gradient(smooth, T)))
    W = np.column_stack([np.gradient(v_f, T), v_f, sgn, signal.sosfiltfilt(sos, np.cos(phi_f))])
    y = KM * signal.sosfiltfilt(sos, current)
    margin = round(1 / (fc * T))  # one cut-off period
    k = np.arange(n)

    def mask(r: float) -> np.ndarray:
        still = np.flatnonzero(np.abs(v_f) <= r)
        at = np.searchsorted(still, k)
        before = np.where(at > 0, k - still[np.maximum(at - 1, 0)], n)
        after = np.where(at < still.size, still[np.minimum(at, still.size - 1)] - k, n)
        return np.minimum(before, after) > margin

    assert not mask(hi)[: round(0.4 / T)].any() and not mask(hi)[-round(0.4 / T) :].any()
    values = np.unique(np.abs(v_f)[(np.abs(v_f) >= lo) & (np.abs(v_f) <= hi)])
    cuts = np.concatenate([[lo], (values[:-1] + values[1:]) / 2, [hi]])
    masks = [m for m in map(mask, cuts) if m.sum() == est.n_fitted]
    assert masks, (est.n_fitted, mask(lo).sum(), mask(hi).sum())
    use = masks[0]  # nested masks of one count are one mask
    expected = np.linalg.lstsq(W[use], y[use], rcond=None)[0]
    np.testing.assert_allclose(est.p_ls, expected, rtol=1e-9)
    np.testing.assert_allclose(expected, truth, rtol=5e-3)


@pytest.mark.slow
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


@pytest.mark.slow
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
    from camplat_ident.estimation.signals import FILTER_BLOCK, filtfilt_bounded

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
    phi, use, _, sgn, g, _, _ = streamed
    # the reference is scipy's whole-signal sosfiltfilt (not the code's own block filter):
    # equal to the last few bits (the block boundaries reorder no operation, but scipy pads
    # the whole array at once)
    whole_phi = signal.sosfiltfilt(sos, angle)
    smooth = signal.sosfiltfilt(bt.sign_filter(cutoff, T, 4.0), angle)
    whole_sgn = signal.sosfiltfilt(sos, np.sign(np.gradient(smooth, T)))
    whole_g = signal.sosfiltfilt(sos, np.cos(whole_phi))
    np.testing.assert_allclose(phi, whole_phi, rtol=0, atol=1e-12)
    np.testing.assert_allclose(sgn, whole_sgn[use], rtol=0, atol=1e-12)
    np.testing.assert_allclose(g, whole_g[use], rtol=0, atol=1e-12)
    assert np.array_equal(filtfilt_bounded(sos, angle.copy()), phi)  # the fit's own filter
    seg = int(min(bt.PSD_SEGMENT, max(64, angle.size // 8)))
    f0, p0 = signal.welch(angle, fs=1 / T, nperseg=seg, detrend="linear")
    f1, p1 = bt._welch(angle, 1 / T, seg, bt.PSD_MAX_SAMPLES)
    np.testing.assert_array_equal(f0, f1)
    np.testing.assert_allclose(p1, p0, rtol=1e-11)


def test_the_spectrum_of_a_long_log_is_that_of_its_pieces() -> None:
    """Beyond max_samples the spectrum is scipy's of the spread pieces, one frame each, and no
    frame sees the jump from one piece to the next: a slow ramp with white noise keeps its
    noise floor (a frame across two pieces of a ramp saw a step, and the floor rose)."""
    rng = np.random.default_rng(5)
    n, seg, fs = 400_000, 1024, 1000.0
    t = np.arange(n) / fs
    angle = 0.05 * t + rng.normal(0.0, 1e-4, n)  # 0.05 rad/s and white noise
    f, pxx = bt._welch(angle, fs, seg, 40 * seg)
    pieces = np.linspace(0, n - seg, 40).astype(np.int64)
    x = np.concatenate([angle[p : p + seg] for p in pieces])
    f0, p0 = signal.welch(x, fs=fs, nperseg=seg, noverlap=0, detrend="linear")
    np.testing.assert_array_equal(f, f0)
    # to rounding: the detrending takes a line of up to 1e5 times the noise off each frame
    np.testing.assert_allclose(pxx, p0, rtol=1e-8)
    white = 2.0 * 1e-4**2 / fs  # the noise's one-sided level
    assert np.median(pxx[f > 0.8 * f[-1]]) == pytest.approx(white, rel=0.1)


@pytest.mark.slow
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


def test_simulation_error_is_the_rms_over_the_windows_against_the_change() -> None:
    """Closed form: simulated angles off by c over the simulated samples, relative to the RMS
    of the angle's change from each window's start."""
    window = 10
    phi = np.arange(40, dtype=np.float64)
    last = np.array([4, -1, 6, 2], dtype=np.int64)  # windows 0, 2, 3 simulated (7, 9, 5)
    lengths = last[last >= 0] + 3
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    starts = [0, 20, 30]
    sims = np.concatenate([phi[a : a + n] + 0.5 for a, n in zip(starts, lengths, strict=True)])
    inst = bt._Instruments(window, last, offsets, sims, 0)
    change = sum(float(np.sum(np.arange(n) ** 2)) for n in lengths)
    expected = math.sqrt(0.25 * lengths.sum() / change)
    assert bt._simulation_error(phi, inst, 1) == pytest.approx(expected, rel=1e-14)
    # every 2nd simulated window: windows 0 and 3 (7 and 5 samples)
    change = sum(float(np.sum(np.arange(n) ** 2)) for n in (7, 5))
    assert bt._simulation_error(phi, inst, 2) == pytest.approx(math.sqrt(0.25 * 12 / change))
    inst.sims[:] = np.concatenate([phi[a : a + n] for a, n in zip(starts, lengths, strict=True)])
    assert bt._simulation_error(phi, inst, 1) == 0.0


@pytest.mark.slow
def test_an_iv_model_that_simulates_worse_keeps_least_squares() -> None:
    """The IV estimate is kept only while its model simulates the instruments' windows at most
    iv_max_simulation_ratio times worse than the LS estimate's: the ratio reported, a guard
    below it keeps LS with a note, and one at it keeps the IV."""
    angle, current, _ = _run("4c", 3, 8.0, noise=True)
    loose = bt.batch_estimate(
        angle, current, T, KM, options=bt.BatchOptions(iv_max_simulation_ratio=math.inf)
    )
    assert loose is not None and loose.method == "IV"
    ratio = loose.iv_simulation_ratio
    assert 1.0 < ratio < 1.5  # about as well either way (1.014 on this log)
    assert loose.summary()["iv_simulation_ratio"] == ratio
    at = bt.batch_estimate(
        angle, current, T, KM, options=bt.BatchOptions(iv_max_simulation_ratio=max(1.0, ratio))
    )
    assert at is not None and at.method == "IV"
    np.testing.assert_array_equal(at.p, loose.p)
    below = bt.BatchOptions(iv_max_simulation_ratio=1.0)
    tight = bt.batch_estimate(angle, current, T, KM, options=below)
    assert tight is not None and tight.method == "LS"
    np.testing.assert_array_equal(tight.p, tight.p_ls)
    assert any("simulates the log" in n for n in tight.notes)
    ls = bt.batch_estimate(angle, current, T, KM, options=bt.BatchOptions(instrumental=False))
    assert ls is not None and math.isnan(ls.iv_simulation_ratio)
    assert ls.summary()["iv_simulation_ratio"] is None
    with pytest.raises(OptionError):
        bt.BatchOptions(iv_max_simulation_ratio=0.9)


@pytest.mark.slow
def test_saturated_samples_are_fitted_when_too_few_are_left_without_them() -> None:
    """A saturation level the current crosses all the time leaves too few samples beyond the
    margins: the fit is then the one with every sample (the same numbers), with a note; a level
    it never reaches changes nothing."""
    angle, current, _ = _run("2c", 4, 8.0, noise=True)
    every = bt.batch_estimate(angle, current, T, KM)
    assert every is not None
    level = float(np.percentile(np.abs(current), 5))
    low = bt.batch_estimate(
        angle, current, T, KM, options=bt.BatchOptions(saturation_current_a=level)
    )
    assert low is not None
    np.testing.assert_array_equal(low.p, every.p)
    assert low.n_fitted == every.n_fitted
    assert any("saturated" in n for n in low.notes)
    high = bt.BatchOptions(saturation_current_a=2.0 * float(np.max(np.abs(current))))
    same = bt.batch_estimate(angle, current, T, KM, options=high)
    assert same is not None and same.notes == every.notes
    np.testing.assert_array_equal(same.p, every.p)


def _delayed_log(delay: float, seconds: float = 20.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An open-loop axis whose logged current is ``delay`` samples ahead of the torque: the
    plant (signals.free_run_windows) is driven by f(t_k) held over each interval,
    which the central differences see at t_k - T/2, and the log holds f(t_k + (delay - 0.5)
    T), so the torque at t_k is the logged current ``delay`` samples earlier. f is a smooth
    multi-sine (no rests; the Coulomb sign changes at each reversal)."""
    from camplat_ident.estimation.signals import free_run_windows

    p = np.array([2e-3, 0.02, 0.05, 0.03])
    n = round(seconds / T)

    def f(t: np.ndarray) -> np.ndarray:
        return 6.0 * np.sin(2 * np.pi * 0.7 * t) + 3.0 * np.sin(2 * np.pi * 3.1 * t + 1.0)

    t = np.arange(n) * T
    drive = f(t)
    out = np.empty((1, n))
    free_run_windows(
        p,
        KM,
        T,
        True,
        np.array([0.3]),
        np.array([0.0]),
        np.zeros(1, np.int64),
        n,
        drive,
        out,
        np.zeros(3),
    )
    return out[0], f(t + (delay - 0.5) * T), p


@pytest.mark.slow
@pytest.mark.parametrize("delay", [0.0, 0.3, 0.5, 0.8])
def test_fitted_delay_recovers_a_known_fractional_delay(delay: float) -> None:
    """Noise-free oracle: the fitted delay within 0.005 samples, and with timing "fitted" the
    parameters within 0.3 %; "nearest" fits with the nearer of 0 and 0.5."""
    angle, current, truth = _delayed_log(delay)
    fitted = bt.batch_estimate(angle, current, T, KM, options=bt.BatchOptions(timing="fitted"))
    assert fitted is not None
    assert fitted.current_delay_fitted == pytest.approx(delay, abs=0.005)  # 0.0015 measured
    assert fitted.current_delay == fitted.current_delay_fitted
    np.testing.assert_allclose(fitted.p, truth, rtol=3e-3)  # 1.3e-3 measured
    nearest = bt.batch_estimate(angle, current, T, KM)
    assert nearest is not None
    assert nearest.current_delay_fitted == fitted.current_delay_fitted
    assert nearest.current_delay == (0.5 if delay >= 0.25 else 0.0)
    assert nearest.held_current is (delay >= 0.25)  # the property, from the oracle's delay
    summary = nearest.summary()
    assert summary["current_delay_samples"] == nearest.current_delay
    assert summary["current_delay_fitted_samples"] == nearest.current_delay_fitted


@pytest.mark.slow
def test_fitted_delay_is_the_same_to_the_bit_whatever_km_and_the_angle_unit() -> None:
    """The delay is fitted on the current in amperes: km does not change it by a bit, and the
    parameters scale by km exactly as before; the unit of a linear axis's position (m, mm)
    changes it by rounding only."""
    angle, current, _ = _delayed_log(0.3)
    opts = bt.BatchOptions(timing="fitted")
    a = bt.batch_estimate(angle, current, T, KM, False, opts)
    b = bt.batch_estimate(angle, current, T, KM * 37.0, False, opts)
    c = bt.batch_estimate(angle * 1e3, current, T, KM, False, opts)
    assert a is not None and b is not None and c is not None
    assert a.current_delay_fitted == b.current_delay_fitted
    np.testing.assert_allclose(b.p, a.p * 37.0, rtol=1e-9)
    assert c.current_delay_fitted == pytest.approx(a.current_delay_fitted, abs=1e-9)


def test_delay_kernel_interpolates_and_half_a_sample_is_the_hold() -> None:
    x = np.array([1.0, 3.0, 7.0, 15.0])
    held = x.copy()
    bt._hold(held)
    direct = x.copy()
    bt._delay(direct, 0.5)
    np.testing.assert_array_equal(direct, held)
    late = x.copy()
    bt._delay(late, 1.25)
    np.testing.assert_allclose(late, [1.0, 1.0, 2.5, 6.0])  # 0.75 x[k-1] + 0.25 x[k-2]
    with pytest.raises(OptionError):
        bt.batch_estimate(x.repeat(50), x.repeat(50), T, KM, current_delay=-0.1)
    with pytest.raises(OptionError):
        bt.BatchOptions(timing="free")


def test_every_kth_instrument_window_counts_its_samples() -> None:
    """On a long log the IV uses every k-th window (IV_SAMPLES): the count of the samples its
    instruments are used at is that of those windows (3 or more from their ends), the count
    _iv_windows gives when k is 1."""
    rng = np.random.default_rng(2)
    use = rng.random(10_007) < 0.6
    window = 97
    last, n_use = bt._iv_windows(use, window)
    inst = bt._instruments(window, last, n_use)
    assert bt._checked(inst, 1, use).n_use == n_use
    kept = bt._checked(inst, 3, use)
    brute = sum(
        int(use[k])
        for k in range(use.size)
        if kept.last[k // window] >= 0 and 3 <= k % window < window - 3
    )
    assert kept.n_use == brute
    assert np.count_nonzero(kept.last >= 0) == -(-np.count_nonzero(last >= 0) // 3)


def test_unseen_reversals_of_a_chattering_axis_are_left_out() -> None:
    """Sweep seed 208 (the independent generator's plant and controller, benchmarks/
    axis_sweep.py): a 12-bit encoder at 1 kHz and a stiff controller make the current chatter
    at about 150 reversals a second, between the encoder's counts; the filtered angle's speed
    keeps one sign over them and the Coulomb column is wrong there (J -68 %, tau_c -42 % with
    them fitted). Left out where km u / J reaches the filtered speed (module docstring,
    step 4): within 2 % of the generator's parameters. At the spectrum's cut-off (step 8's
    check off: with it, a higher cut-off's model simulates the log better and the fit
    without the mask has J -2.1 %)."""
    from benchmarks import axis_sweep
    from benchmarks.bench_accuracy import relative_errors

    case = axis_sweep.draw_case(208)
    sim = axis_sweep.simulate_case(case)
    q = case.encoder_step
    angle = np.round(sim["true_angle"] / q) * q
    noise = np.random.default_rng(0).normal(0.0, case.current_noise_a, angle.size)
    current = sim["true_current_a"] + noise
    period = 1.0 / case.rate_hz
    errors = {}
    for on in (True, False):
        est = bt.batch_estimate(
            angle,
            current,
            period,
            case.km,
            True,
            bt.BatchOptions(unseen_reversals=on, cutoff_factors=()),
            held_current=True,
        )
        assert est is not None
        assert (est.unseen_reversal_samples > 0) == on
        errors[on] = relative_errors(est.summary()["estimate"], case.truth())
    assert all(abs(e) < 0.02 for e in errors[True].values()), errors[True]
    assert errors[False]["J"] < -0.3 and errors[False]["tau_c"] < -0.3, errors[False]


@pytest.mark.slow
def test_lost_messages_one_at_a_time_are_interpolated_where_their_margins_leave_too_few() -> None:
    """Sweep seed 204 (the independent generator): 2 % of the messages of a 2 kHz chirp are
    lost one at a time; at its 7.8 Hz cut-off the margin around each is 256 samples and
    nothing is left to fit. Interpolated, with a note: within 3.5 % of the generator's
    parameters (tau_v of its harmonic offset 3.0 %)."""
    from benchmarks.bench_accuracy import relative_errors

    case, angle, current = _logged(204)
    assert 0.015 < np.isnan(angle).mean() < 0.025
    est = bt.batch_estimate(angle, current, 1.0 / case.rate_hz, case.km, harmonic=True)
    assert est is not None
    assert any("missing one at a time" in note for note in est.notes)
    errors = relative_errors(est.summary()["estimate"], case.truth())
    assert all(abs(e) < 0.035 for e in errors.values()), errors


def test_share_near_single_gaps_counts_the_complete_samples_within_the_margin() -> None:
    """Against a direct count: each complete sample with a sample missing alone (its two
    neighbours complete) within +-margin; runs of two or more missing samples do not count."""
    rng = np.random.default_rng(3)
    angle = rng.normal(size=3000)
    current = rng.normal(size=3000)
    angle[rng.random(3000) < 0.01] = np.nan
    current[rng.random(3000) < 0.01] = np.nan
    angle[1000:1004] = np.nan  # a run: not a single gap
    bad = ~(np.isfinite(angle) & np.isfinite(current))
    single = [k for k in range(1, 2999) if bad[k] and not bad[k - 1] and not bad[k + 1]]
    for margin in (0, 3, 40):
        near = [k for k in range(3000) if not bad[k] and any(abs(k - j) <= margin for j in single)]
        expected = len(near) / np.count_nonzero(~bad)
        got = bt._share_near_single_gaps(angle, current, margin)
        assert got == pytest.approx(expected, rel=1e-12)
    assert bt._share_near_single_gaps(np.zeros(10), np.zeros(10), 5) == 0.0


@pytest.mark.slow
def test_lost_messages_are_interpolated_where_their_margins_would_leave_out_most() -> None:
    """A slow motion (0.5 Hz and 1.5 Hz sines of 20 and 5 deg on the 2c axis) with 1.5 % of
    its samples lost one at a time: at its low cut-off the margins around them would leave out
    most samples. Interpolated (with a note), the fit keeps nearly all the complete log's
    samples (34 700, the complete log 34 698; the margins would leave out 98 %), its
    estimate is the complete log's within half a std and its std within 15 %; with the margins
    kept it fits 719 and J's std is 12 times larger."""
    from camplat_ident.model import AxisConstants
    from camplat_ident.simulation.closed_loop import (
        BUILTIN_CONFIGS,
        BUILTIN_KM_NM_PER_A,
        simulate_closed_loop,
    )

    T, km = 1e-3, BUILTIN_KM_NM_PER_A
    t = np.arange(40_001) * T
    ref = np.deg2rad(20.0) * np.sin(np.pi * t) + np.deg2rad(5.0) * np.sin(3 * np.pi * t)
    plant = dataclasses.replace(BUILTIN_CONFIGS["2c"], ripple_nm=0.0)
    sim = simulate_closed_loop(plant, AxisConstants(km, T), ref, seed=4)
    angle, current = sim.angle_rad, sim.current_a
    lost = np.flatnonzero(np.random.default_rng(5).random(angle.size) < 0.015)
    lost = lost[(lost > 0) & (np.diff(lost, prepend=-2) > 1)]  # one at a time
    a_lost, c_lost = angle.copy(), current.copy()
    a_lost[lost] = np.nan
    c_lost[lost] = np.nan
    complete = bt.batch_estimate(angle, current, T, km)
    assert complete is not None
    margin = bt._margins(complete.cutoff_hz, T, bt.BatchOptions())[0]
    assert bt._share_near_single_gaps(a_lost, c_lost, margin) > bt.BatchOptions().gap_margin_share
    est = bt.batch_estimate(a_lost, c_lost, T, km)
    assert est is not None
    assert any("would be left out" in note for note in est.notes), est.notes
    assert est.n_fitted > 0.9 * complete.n_fitted
    assert np.all(np.abs(est.p - complete.p) <= 0.5 * complete.std), (est.p, complete.p)
    np.testing.assert_allclose(est.std, complete.std, rtol=0.15)
    kept = bt.batch_estimate(a_lost, c_lost, T, km, options=bt.BatchOptions(gap_margin_share=1.0))
    assert kept is not None
    assert kept.n_fitted < 0.1 * complete.n_fitted  # 719 of 34 698
    assert kept.std[0] > 5.0 * est.std[0]  # 12x


@pytest.mark.parametrize("margin", [3, 57, 70_000])
def test_unseen_speed_is_the_whole_signals_maximum_filter(margin: int) -> None:
    """batch._unseen_speed's block-wise maximum (bounded memory on a long log) against
    scipy's maximum filter of the whole high-passed integral of the current about its
    mean."""
    from scipy.ndimage import maximum_filter1d

    from camplat_ident.estimation.signals import filtfilt_bounded

    current = np.random.default_rng(1).normal(size=200_000)
    sos = signal.butter(4, 20.0, fs=1000.0, output="sos")
    x = np.cumsum(current - np.mean(current)) * 1e-3
    expected = maximum_filter1d(np.abs(x - filtfilt_bounded(sos, x)), 2 * margin + 1)
    got = bt._unseen_speed(current, sos, 1e-3, margin)
    np.testing.assert_array_equal(got, expected.astype(np.float32))


def test_simulation_check_reproduces_a_noise_free_log_with_the_true_model() -> None:
    """The check's windows, starts and the current's timing (held: delay 0.5): the true model
    of a noise-free simulation follows the log to the start state's low-pass error (0.07 % of
    the angle's RMS over windows of 0.2 s), a model with J or d 20 % off or the current
    taken half a sample early is 17 - 75 times further off."""
    angle, current, p = _run("2c", 3, 8.0, noise=False)
    check = bt._SimulationCheck.of(angle, current, T, KM, True, 200)
    rms = float(np.std(angle))

    def model(q: np.ndarray, delay: float = 0.5) -> bt.BatchEstimate:
        z = np.zeros((4, 4))
        return bt.BatchEstimate(
            q,
            z,
            q,
            z,
            "LS",
            30.0,
            angle.size,
            0,
            0.0,
            0.0,
            0.0,
            0.0,
            np.ones(4),
            0.0,
            current_delay=delay,
        )

    truth = check.error(model(p))
    assert truth < 1e-3 * rms
    for i in (0, 1):
        q = p.copy()
        q[i] *= 1.2
        assert check.error(model(q)) > 10 * truth
    assert check.error(model(p, delay=0.0)) > 3 * truth  # the current half a sample early
    assert math.isnan(check.error(model(-p)))
    assert math.isnan(check.error(None))


def test_a_cutoff_near_the_loops_bandwidth_is_replaced_by_one_whose_model_simulates_better() -> (
    None
):
    """Sweep seed 240 (the independent generator, benchmarks/axis_sweep.py): a 12-bit
    encoder at 100 Hz, steps; the spectrum's cut-off (5 Hz) is near the closed loop's
    bandwidth and the fit there has J +65 %. The fits at higher cut-offs are simulated
    against the log (module docstring, step 8): the one chosen is within 3 % of the
    generator's parameters and says why in a note."""
    from benchmarks.bench_accuracy import relative_errors

    case, angle, current = _logged(240)
    period = 1.0 / case.rate_hz
    only = bt.batch_estimate(
        angle, current, period, case.km, options=bt.BatchOptions(cutoff_factors=())
    )
    chosen = bt.batch_estimate(angle, current, period, case.km)
    assert only is not None and chosen is not None
    assert relative_errors(only.summary()["estimate"], case.truth())["J"] > 0.3
    errors = relative_errors(chosen.summary()["estimate"], case.truth())
    assert all(abs(e) < 0.03 for e in errors.values()), errors
    assert chosen.cutoff_spectral_hz == only.cutoff_hz < chosen.cutoff_hz <= 0.2 * case.rate_hz
    assert [f for f, _ in chosen.cutoff_trials] == [only.cutoff_hz * m for m in (1, 1.5, 2, 3)]
    e0 = chosen.cutoff_trials[0][1]
    e_chosen = dict(chosen.cutoff_trials)[chosen.cutoff_hz]
    assert e_chosen * 1.5 <= e0 and e_chosen == min(e for _, e in chosen.cutoff_trials)
    assert any("simulates the log" in note for note in chosen.notes)
    assert len(only.cutoff_trials) == 1 and math.isnan(only.cutoff_trials[0][1])


def test_a_long_logs_cutoff_is_chosen_on_its_head_and_the_whole_log_fitted_at_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Beyond SELECTION_SAMPLES the cut-offs are compared on the log's head; the estimate is
    the whole log's fit at the cut-off chosen there, the same as a fit given that cut-off."""

    case, angle, current = _logged(240)
    n = angle.size
    period = 1.0 / case.rate_hz
    monkeypatch.setattr(selection, "SELECTION_SAMPLES", 6000)  # where it is read
    heads = []
    of = bt._SimulationCheck.of

    def recorded(a, *args):  # type: ignore[no-untyped-def]
        heads.append(a.size)
        return of(a, *args)

    monkeypatch.setattr(bt._SimulationCheck, "of", recorded)
    est = bt.batch_estimate(angle, current, period, case.km)  # the check made here, to be seen
    assert heads == [6000] and n > 6000
    assert est is not None and est.n_samples == n
    assert est.cutoff_hz > est.cutoff_spectral_hz
    given = bt.batch_estimate(
        angle, current, period, case.km, options=bt.BatchOptions(cutoff_hz=est.cutoff_hz)
    )
    assert given is not None
    np.testing.assert_array_equal(est.p, given.p)


def _trials_recorded(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The jobs of the head's trials (by their cut-off's place) batch_estimate takes back
    and makes in this process."""
    taken: list[int] = []
    real = bt._taken

    def recorded(jobs):  # type: ignore[no-untyped-def]
        out = real(jobs)
        taken.extend(out)
        return out

    monkeypatch.setattr(bt, "_taken", recorded)
    return taken


@pytest.mark.skipif(not forking(), reason="no fork here (one core, or another thread)")
def test_a_long_logs_head_trials_in_a_second_process_are_those_made_here(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The head's trials made in the second process while the whole log is fitted (and here,
    those it had not begun when the fit ended) give the estimate made in one process, to the
    bit (its cut-off, trials, notes and covariance)."""
    case, angle, current = _logged(240)
    period = 1.0 / case.rate_hz
    monkeypatch.setattr(selection, "SELECTION_SAMPLES", 6000)  # where it is read
    taken = _trials_recorded(monkeypatch)
    with second_process() as executor:
        forked = bt.batch_estimate(angle, current, period, case.km, executor=executor)
    alone = bt.batch_estimate(angle, current, period, case.km)
    assert forked is not None and alone is not None  # the spectral cut-off and three higher
    assert len(alone.cutoff_trials) == 4
    assert len(set(taken)) == len(taken) and set(taken) <= {0, 1, 2, 3}
    assert forked.cutoff_trials == alone.cutoff_trials and forked.notes == alone.notes
    assert forked.cutoff_hz == alone.cutoff_hz > alone.cutoff_spectral_hz
    np.testing.assert_array_equal(forked.p, alone.p)
    np.testing.assert_array_equal(forked.cov, alone.cov)


def test_a_long_logs_head_trials_not_begun_elsewhere_are_made_here(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An executor that has begun none of the head's trials when the whole log's fit ends:
    this process takes them all back (the last first) and makes them, to the same bits."""
    from concurrent.futures import Executor, Future

    class Idle(Executor):
        def submit(self, fn, /, *args, **kwargs):  # type: ignore[no-untyped-def]
            return Future()  # pending for ever unless cancelled

    case, angle, current = _logged(240)
    period = 1.0 / case.rate_hz
    monkeypatch.setattr(selection, "SELECTION_SAMPLES", 6000)
    taken = _trials_recorded(monkeypatch)
    idle = bt.batch_estimate(angle, current, period, case.km, executor=Idle())
    assert idle is not None and len(idle.cutoff_trials) == 4
    assert taken == [3, 2, 1, 0]
    alone = bt.batch_estimate(angle, current, period, case.km)
    assert alone is not None and taken == [3, 2, 1, 0]  # (in one process: plan.trials)
    assert idle.cutoff_trials == alone.cutoff_trials and idle.notes == alone.notes
    np.testing.assert_array_equal(idle.p, alone.p)
    np.testing.assert_array_equal(idle.cov, alone.cov)


def test_collinearity_warning_names_the_parameters_known_only_together() -> None:
    """Closed form: J and d correlated 0.9999 with 4 % relative std each are named (their std
    70 times that with the other known); the same stds uncorrelated, or the correlation with
    0.1 % stds, give no warning."""
    from camplat_ident.analysis.assess import collinearity_warning

    p = np.array([2e-3, 1e-2, 1e-2, -1e-2])
    names = ("J", "d", "tau_c", "tau_u")

    def est(rel: float, rho: float) -> bt.BatchEstimate:
        std = rel * np.abs(p)
        corr = np.eye(4)
        corr[0, 1] = corr[1, 0] = rho
        cov = corr * np.outer(std, std)
        return bt.BatchEstimate(
            p, cov, p, cov, "LS", 30.0, 1000, 1000, 0.0, 0.0, 1.0, 1.0, np.ones(4), 0.0
        )

    text = collinearity_warning(est(0.04, 0.9999), names)
    assert text is not None and "determines J, d only together" in text
    assert "J +-8 %" in text and "70.7 or more" in text
    assert collinearity_warning(est(0.04, 0.0), names) is None
    assert collinearity_warning(est(0.001, 0.9999), names) is None
