"""camplat_ident.analysis.segmentation on the independent continuous-log generator.

benchmarks/continuous_logs.py shares no code with camplat_ident; its simulated angle and
current (1 kHz, uniformly sampled) go straight into find_splits. Seeds 0-4 only (the ones the
thresholds were looked at on); phases are shortened to 25 s to keep the file fast.

The expectations are the generator's own samples: where it switches the drive off and on (a
rest) or swaps the plant's parameters (a change), not the module's formulas. Tolerances:
a rest's ends follow the drive's switching "to a few samples" (module docstring, rest 2):
REST_SAMPLES; a change is refined to the sample within the two 0.25 s blocks either side
of the scan's block boundary, so a change found only to its block would be up to half a
block (125 samples) off: CHANGE_SAMPLES, a fifth of a block, checks the refinement (seeds
0-4 are 0-27 samples off). Speed is measured in benchmarks/, not here.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from benchmarks.continuous_logs import (
    ContinuousCase,
    Phase,
    draw_configs,
    no_change,
    simulate,
    swap_with_rest,
    swap_without_rest,
    three_logs,
    truth,
)
from camplat_ident.analysis.segmentation import (
    Split,
    SplitOptions,
    find_splits,
    rest_thresholds,
    segment_ranges,
)
from camplat_ident.analysis.segmentation.rests import _still_mask
from camplat_ident.errors import DataError, OptionError

PHASE_S = 25.0
REST_S = 5.0
BLOCK = round(SplitOptions().block_s * 1000.0)  # samples of a block at 1 kHz
REST_SAMPLES = 5
CHANGE_SAMPLES = BLOCK // 5
Sim = dict[str, NDArray[Any]]


def _splits(case: ContinuousCase, sim: Sim, **kw: Any) -> list[Split]:
    return find_splits(sim["angle"], sim["current_a"], 1.0 / case.rate_hz, case.km, **kw)


def _phase(case: ContinuousCase, kind: str, nth: int = 0) -> dict[str, Any]:
    return [p for p in truth(case) if p["kind"] == kind][nth]


@pytest.fixture(scope="module", params=[0, 1])
def with_rest(request: pytest.FixtureRequest) -> tuple[ContinuousCase, Sim]:
    case = swap_with_rest(request.param, phase_s=PHASE_S, rest_s=REST_S)
    return case, simulate(case)


@pytest.fixture(scope="module", params=[0, 1])
def without_rest(request: pytest.FixtureRequest) -> tuple[ContinuousCase, Sim]:
    case = swap_without_rest(request.param, phase_s=PHASE_S)
    return case, simulate(case)


# ---- the generator's cases ----------------------------------------------------------------


def test_swap_with_rest_is_one_rest_split(with_rest: tuple[ContinuousCase, Sim]) -> None:
    case, sim = with_rest
    splits = _splits(case, sim)
    rest = _phase(case, "rest")
    assert len(splits) == 1, splits
    (s,) = splits
    assert s.reason == "rest" and s.rest is not None
    a, b = s.rest
    assert case.rate_hz == 1000.0
    assert abs(a - rest["k_start"]) <= REST_SAMPLES, (s, rest)  # the drive switched off
    assert abs(b - rest["k_end"]) <= REST_SAMPLES, (s, rest)  # ... and on again
    assert s.index == b and s.statistic >= 1.0
    assert segment_ranges(case.n_samples, splits) == [(0, a), (b, case.n_samples)]


def test_swap_without_rest_is_one_change(without_rest: tuple[ContinuousCase, Sim]) -> None:
    case, sim = without_rest
    splits = _splits(case, sim)
    k_swap = _phase(case, "move", 1)["k_start"]
    assert len(splits) == 1, splits
    (s,) = splits
    assert s.reason == "change" and s.rest is None
    assert abs(s.index - k_swap) <= CHANGE_SAMPLES, (s, k_swap)
    assert s.statistic >= SplitOptions().z_sigma


@pytest.mark.parametrize("seed", [0, 2])
def test_no_change_for_five_minutes_is_not_split(seed: int) -> None:
    case = no_change(seed, minutes=5.0)
    assert _splits(case, simulate(case)) == []


@pytest.mark.slow
def test_no_change_for_thirty_minutes_is_not_split() -> None:
    """The long log the false-split rate is about (1.8 M samples); its time is
    benchmarks/' business."""
    case = no_change(4, minutes=30.0)
    assert _splits(case, simulate(case)) == []


def test_three_logs() -> None:
    only_a, only_b, both = three_logs(3, phase_s=PHASE_S, rest_s=REST_S)
    assert _splits(only_a, simulate(only_a)) == []
    assert _splits(only_b, simulate(only_b)) == []
    splits = _splits(both, simulate(both))
    assert [s.reason for s in splits] == ["rest"]
    rest = _phase(both, "rest")
    assert splits[0].rest is not None
    assert abs(splits[0].rest[0] - rest["k_start"]) <= REST_SAMPLES
    assert abs(splits[0].rest[1] - rest["k_end"]) <= REST_SAMPLES


def test_back_and_forth_without_rest_gives_both_changes() -> None:
    """A, B, A: binary segmentation's hard case (the two outer parts look alike)."""
    a, b, fields = draw_configs(2)
    phases = (a.move(PHASE_S), b.move(PHASE_S), a.move(PHASE_S))
    case = ContinuousCase("aba", phases, 2, log_index=7, max_hold_s=0.25, **fields)
    splits = _splits(case, simulate(case))
    swaps = [p["k_start"] for p in truth(case)[1:]]
    assert [s.reason for s in splits] == ["change", "change"], splits
    assert all(abs(s.index - k) <= CHANGE_SAMPLES for s, k in zip(splits, swaps, strict=True))


def test_slow_warm_up_drift_is_not_a_change() -> None:
    """d falling by 30 % and tau_c by 20 % over minutes (steps of 1 % every 20 s under the
    running controller): statistically clear, below the relevance thresholds."""
    a, _, fields = draw_configs(0)
    phases = []
    for i in range(15):
        f = math.exp(-(i + 0.5) * 20.0 / 120.0)  # 2-minute time constant
        phases.append(
            Phase(20.0, "move", a.J, a.d * (1 + 0.3 * f), a.tau_c * (1 + 0.2 * f), a.tau_u, "A")
        )
    case = ContinuousCase("drift", tuple(phases), 0, log_index=3, **fields)
    assert _splits(case, simulate(case)) == []


# ---- scale invariance ---------------------------------------------------------------------


@pytest.mark.parametrize("c", [1000.0, 1.0 / 3.0])
def test_current_scale_does_not_change_the_splits(
    with_rest: tuple[ContinuousCase, Sim], without_rest: tuple[ContinuousCase, Sim], c: float
) -> None:
    """current*c with km/c (mA, or another sensor gain) gives the same splits."""
    for case, sim in (with_rest, without_rest):
        T = 1.0 / case.rate_hz
        ref = find_splits(sim["angle"], sim["current_a"], T, case.km)
        scaled = find_splits(sim["angle"], sim["current_a"] * c, T, case.km / c)
        assert [(s.index, s.reason, s.rest) for s in scaled] == [
            (s.index, s.reason, s.rest) for s in ref
        ]
        for s, r in zip(scaled, ref, strict=True):
            assert s.statistic == pytest.approx(r.statistic, rel=1e-6)


# ---- rests: conventions and the derived thresholds ----------------------------------------


def _quiet(n: int, angle: float, seed: int, sigma: float) -> tuple[Any, Any]:
    rng = np.random.default_rng(seed)
    return np.full(n, angle), rng.normal(0.0, sigma, n)


def test_leading_and_trailing_rests_are_trimmed() -> None:
    only_a, _, _ = three_logs(1, phase_s=PHASE_S)
    sim = simulate(only_a)
    m = 3000  # 3 s of brake and drive off before and after
    a0, c0 = _quiet(m, float(sim["angle"][0]), 1, only_a.current_noise_a)
    a1, c1 = _quiet(m, float(sim["angle"][-1]), 2, only_a.current_noise_a)
    angle = np.concatenate([a0, sim["angle"], a1])
    current = np.concatenate([c0, sim["current_a"], c1])
    n = angle.size
    splits = find_splits(angle, current, 1e-3, only_a.km)
    assert [s.reason for s in splits] == ["rest", "rest"], splits
    lead, trail = splits
    assert lead.rest is not None and trail.rest is not None
    assert lead.rest[0] == 0 and abs(lead.rest[1] - m) <= 100 and lead.index == lead.rest[1]
    assert trail.rest[1] == n and abs(trail.rest[0] - (n - m)) <= 100
    assert trail.index == trail.rest[0]
    assert "leading" in lead.detail and "trailing" in trail.detail
    assert segment_ranges(n, splits) == [(lead.rest[1], trail.rest[0])]


def test_still_axis_with_the_drive_on_is_a_rest_when_long(
    with_rest: tuple[ContinuousCase, Sim],
) -> None:
    """Brake on but the drive left on (a holding current): found by its length alone."""
    case, sim = with_rest
    rest = _phase(case, "rest")
    k0, k1 = rest["k_start"], rest["k_end"]
    current = sim["current_a"].copy()
    current[k0:k1] += 0.1  # 100 mA held: far from zero relative to the noise
    th = rest_thresholds(sim["angle"], current, 1e-3, case.km)
    assert th.t_long_s < REST_S
    splits = find_splits(sim["angle"], current, 1e-3, case.km)
    assert [s.reason for s in splits] == ["rest"], splits
    assert splits[0].rest is not None
    a, b = splits[0].rest
    # the whole still run, found here by the rule of the module docstring (rest 1) written
    # again as a brute-force window: it ends exactly where the angle leaves the still band
    # after the drive starts; it starts no earlier than that rule's run (the flatness cut can
    # only shorten a run: a creep of the settling hold is cut off) and no later than the
    # brake's engaging
    run = [r for r in _still_runs(sim["angle"], case.encoder_step) if r[0] < k1 and r[1] > k0]
    assert len(run) == 1, run
    assert run[0][0] <= a <= k0 and abs(b - run[0][1]) <= 2, (a, b, run)
    assert "still" in splits[0].detail


def _still_runs(
    angle: NDArray[Any], q: float, w: int = 50, quanta: float = 2.0
) -> list[tuple[int, int]]:
    """[start, end) of the runs of still samples by the module docstring's rule 1, brute
    force: a sample is still when some window of w samples holding it spans <= quanta q."""
    win = sliding_window_view(angle, w)
    ok = np.flatnonzero(win.max(axis=1) - win.min(axis=1) <= quanta * q * (1 + 1e-9))
    still = np.zeros(angle.size + 1, dtype=np.int64)
    np.add.at(still, ok, 1)
    np.add.at(still, ok + w, -1)
    edges = np.diff(np.concatenate([[0], (np.cumsum(still)[:-1] > 0).astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def test_rest_thresholds_come_from_the_log(with_rest: tuple[ContinuousCase, Sim]) -> None:
    """Against the generator: its encoder step (exactly), its current noise as torque (the
    MAD of ~5000 drive-off samples has a standard error of about 1.6 %: 5 %), and the longest
    pause of the motion no longer than the longest still run outside the rest found by the
    brute-force rule (the flatness cut only shortens runs) nor than the generator's longest
    hold; with it below the floor's half, the documented defaults T_rest = 1.5 s and
    T_long = 3 s."""
    case, sim = with_rest
    th = rest_thresholds(sim["angle"], sim["current_a"], 1e-3, case.km)
    assert th.quantum_rad == pytest.approx(case.encoder_step, rel=1e-9)
    assert th.torque_noise_nm == pytest.approx(case.km * case.current_noise_a, rel=0.05)
    rest = _phase(case, "rest")
    runs = _still_runs(sim["angle"], case.encoder_step)
    outside = [b - a for a, b in runs if b <= rest["k_start"] or a >= rest["k_end"]]
    assert 0.0 < th.pause_s <= min(max(outside) / 1000.0, case.max_hold_s)
    assert 2 * th.pause_s < 1.5
    assert th.t_rest_s == 1.5 and th.t_long_s == 3.0


def test_a_rest_shorter_than_the_threshold_is_not_a_rest() -> None:
    case = swap_with_rest(3, phase_s=PHASE_S, rest_s=1.0)
    splits = _splits(case, simulate(case))
    # no rest; the swap behind it is then found as a change, placed in the middle of the
    # pause where nothing is fitted (module docstring): the 1 s drive-off stretch's middle
    assert [s.reason for s in splits] == ["change"], splits
    rest = _phase(case, "rest")
    assert abs(splits[0].index - (rest["k_start"] + rest["k_end"]) // 2) <= CHANGE_SAMPLES


# ---- pieces -------------------------------------------------------------------------------


def test_still_mask_matches_brute_force() -> None:
    rng = np.random.default_rng(0)
    steps = rng.choice([-1.0, 0.0, 0.0, 0.0, 1.0], size=3000) * (rng.random(3000) < 0.3)
    angle = np.cumsum(steps) * 1e-4
    angle[1000:1400] = angle[1000]
    tol, min_len = 2e-4 * (1 + 1e-9), 25
    got = _still_mask(angle, tol, min_len)
    want = np.zeros(angle.size, dtype=bool)
    for i in range(angle.size):
        lo, hi = angle[i], angle[i]
        for j in range(i, angle.size):
            lo, hi = min(lo, angle[j]), max(hi, angle[j])
            if hi - lo > tol:
                break
            if j - i + 1 >= min_len:
                want[i : j + 1] = True
    assert np.array_equal(got, want)
    assert got[1000:1400].all()


def test_segment_ranges() -> None:
    splits = [
        Split(100, "rest", (0, 100), 2.0, "leading"),
        Split(500, "change", None, 50.0, ""),
        Split(800, "rest", (700, 800), 3.0, ""),
        Split(900, "rest", (900, 1000), 2.0, "trailing"),
    ]
    assert segment_ranges(1000, splits) == [(100, 500), (500, 700), (800, 900)]
    assert segment_ranges(10, []) == [(0, 10)]


def test_bad_input_is_refused() -> None:
    angle = np.zeros(1000)
    current = np.zeros(1000)
    with pytest.raises(DataError):
        find_splits(angle, current[:-1], 1e-3, 0.1)
    bad = current.copy()
    bad[5] = math.nan
    with pytest.raises(DataError):
        find_splits(angle, bad, 1e-3, 0.1)
    with pytest.raises(OptionError):
        find_splits(angle, current, 0.0, 0.1)
    with pytest.raises(OptionError):
        SplitOptions(z_sigma=0.0)
    with pytest.raises(OptionError):
        SplitOptions(pause_margin=0.5)


def test_a_log_without_motion_is_one_trimmed_rest() -> None:
    rng = np.random.default_rng(1)
    angle = np.full(5000, 0.3)
    splits = find_splits(angle, rng.normal(0.0, 3e-3, 5000), 1e-3, 0.1)
    assert len(splits) == 1 and splits[0].rest == (0, 5000)
    assert segment_ranges(5000, splits) == []


def test_a_slow_chirp_of_a_coarse_encoder_is_one_segment() -> None:
    """Sweep seed 168 (the independent generator, benchmarks/axis_sweep.py): a 0.04-0.22 Hz
    chirp of 92 s on a 12-bit encoder at 100 Hz, driven all along by a current that
    saw-tooths by 5 A at every encoder count (a quantisation limit cycle). Window by window
    its slow phases are still (2 quanta in 50 ms) and the sawtooth's mean is within the
    inflated "noise" of zero: 17 s (330 quanta of motion) were a leading rest and two more
    rests followed. With those rests gone, its 0.78 Hz cut-off gives score groups of 32 s, one
    per 10 s side, whose sandwich variance is 0: three changes at 10^6 sigma. The truth is one
    configuration without a rest."""
    from benchmarks import axis_sweep

    case = axis_sweep.draw_case(168)
    sim = axis_sweep.simulate_case(case)
    q = case.encoder_step
    angle = np.round(sim["true_angle"] / q) * q
    noise = np.random.default_rng(0).normal(0.0, case.current_noise_a, angle.size)
    assert find_splits(angle, sim["true_current_a"] + noise, 1.0 / case.rate_hz, case.km) == []


def test_flat_runs_cut_a_creep_and_keep_a_dither() -> None:
    """A run is cut where its level (the mean over w samples within the run) leaves a band of
    tol; a dither within it stays whole."""
    from camplat_ident.analysis.segmentation.rests import _flat_runs

    creep = np.arange(10.0)  # one unit a sample: pieces of two samples in a band of 1
    s, e = _flat_runs(creep, np.array([0]), np.array([10]), 1.0, 1)
    assert s.tolist() == [0, 2, 4, 6, 8] and e.tolist() == [2, 4, 6, 8, 10]
    dither = np.tile([0.0, 1.0], 50)
    s, e = _flat_runs(dither, np.array([0, 60]), np.array([40, 100]), 1.0, 4)
    assert s.tolist() == [0, 60] and e.tolist() == [40, 100]


def test_a_rest_after_an_abrupt_stop_is_found() -> None:
    """A 1 rad/s ramp into a 2 s hold with the drive off, then out again (12-bit, 1 kHz): the
    still run's flatness is judged on the angle within the run, so the motion beside it does
    not cut slivers off its ends that the drive-off stretch would be clipped to (a review
    found the rest lost when the 50 ms mean reached across the run's ends)."""
    fs = 1000.0
    q = 2 * np.pi / 4096
    t = np.arange(6000) / fs
    phi = np.where(t < 2.0, t, np.where(t < 4.0, 2.0, 2.0 - (t - 4.0)))
    angle = np.round(phi / q) * q
    rng = np.random.default_rng(3)
    current = np.where((t >= 2.0) & (t < 4.0), 0.0, 1.0) + rng.normal(0.0, 0.01, t.size)
    splits = find_splits(angle, current, 1.0 / fs, 0.1)
    rests = [s for s in splits if s.reason == "rest"]
    assert len(rests) == 1
    a, b = rests[0].rest
    assert abs(a / fs - 2.0) < 0.05 and abs(b / fs - 4.0) < 0.05
