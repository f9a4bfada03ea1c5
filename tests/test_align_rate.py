"""Sample time and grid slots of jittered, lossy, bursty time stamps (issue 11).

Messages are sampled on a uniform clock and stamped with jitter: uniform +-0.4 sample (at
100 Hz: 2-18 ms intervals), delay ramps of up to 0.8 sample (the robot's 2-12 ms intervals),
gaussian jitter up to 0.25 sample RMS, lost messages and bursts (messages held back, then
stamped nearly together); and a delay that wanders, a bounded random walk over +-0.4 sample
(the independent generator's robot logs, benchmarks/axis_sweep.py, and walks made here). All
seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks import axis_sweep
from camplat_ident.analysis.align import Grid, _fit_sample_time, estimate_sample_time, to_grid
from camplat_ident.errors import DataError


@dataclass(frozen=True)
class Stamps:
    """Stamps of the kept messages, in stamp order, and each one's true sample index."""

    time_s: np.ndarray
    index: np.ndarray
    start_s: float
    sample_time_s: float

    def sampled_at(self) -> np.ndarray:
        """The true sample instants of the kept messages."""
        return self.start_s + self.index * self.sample_time_s


def make_stamps(
    seed: int,
    n: int,
    rate_hz: float,
    *,
    uniform: float = 0.0,
    gauss: float = 0.0,
    drop: float = 0.0,
    bursts: float = 0.0,
    ramps: float = 0.0,
    start_s: float = 0.0,
) -> Stamps:
    """n samples at rate_hz from start_s, jitter in samples: ``uniform`` (half width),
    ``gauss`` (RMS), ``ramps`` (per-message chance of a delay ramp 0.2, 0.4, 0.6, 0.8 sample,
    then back on time), ``bursts`` (per-message chance that it and the next 1-5 messages are
    held back and stamped 0.01 sample apart with the last of them; none of them lost: a lost
    message among them could sit anywhere in the burst); ``drop``: fraction lost."""
    rng = np.random.default_rng(seed)
    T = 1.0 / rate_hz
    e = np.zeros(n)
    delivered = np.zeros(n, dtype=bool)  # held back and delivered: never lost
    if uniform:
        e += rng.uniform(-uniform, uniform, n)
    if gauss:
        e += rng.normal(0.0, gauss, n)
    if ramps:
        starts = rng.uniform(size=n) < ramps
        d = 0.0
        for i in range(n):
            d = (d + 0.2 if d < 0.79 else 0.0) if d > 0.0 else (0.2 if starts[i] else 0.0)
            e[i] += d
    if bursts:
        end = 0
        for i in np.flatnonzero(rng.uniform(size=n) < bursts):
            if i < end:  # within the previous burst
                continue
            j = np.arange(i, min(n, i + int(rng.integers(2, 7))))
            e[j] = (j[-1] - j) + 0.01 * np.arange(j.size) + e[j[-1]]
            delivered[j] = True
            end = j[-1] + 1
    keep = np.flatnonzero((rng.uniform(size=n) >= drop) | delivered)
    t = start_s + (keep + e[keep]) * T
    order = np.argsort(t, kind="stable")
    return Stamps(t[order], keep[order], start_s, T)


def walk_stamps(
    seed: int, n: int, rate_hz: float, *, walk: str, step: float = 0.0, drop: float = 0.0
) -> Stamps:
    """n samples at rate_hz, stamped with a delay that is a bounded random walk within +-0.4
    sample: ``walk`` "gauss", steps N(0, step^2) reflected at the bounds; "creep", the robot
    logs' pattern (benchmarks/axis_sweep.py, stamp_model "walk"): 70 % of messages keep the
    delay, 25 % move it later by U(0, 0.2), 5 % earlier by U(0.2, 0.8), clipped to the bounds.
    ``drop``: fraction lost."""
    rng = np.random.default_rng((seed, 7))
    e = np.empty(n)
    cur = rng.uniform(-0.4, 0.4)
    for i in range(n):
        if walk == "gauss":
            cur += rng.normal(0.0, step)
            cur = 0.8 - cur if cur > 0.4 else (-0.8 - cur if cur < -0.4 else cur)
        else:
            u = rng.uniform()
            cur += 0.0 if u < 0.7 else (rng.uniform(0, 0.2) if u < 0.95 else -rng.uniform(0.2, 0.8))
            cur = min(max(cur, -0.4), 0.4)
        e[i] = cur
    keep = np.flatnonzero(rng.uniform(size=n) >= drop)
    T = 1.0 / rate_hz
    return Stamps((keep + e[keep]) * T, keep, 0.0, T)


def true_slot_slope(s: Stamps) -> float:
    """The least-squares slope of stamp over the true sample index: the best any slot
    assignment can do (a slow walk's trend over the log reads as a slope)."""
    k = s.index - s.index.mean()
    return float(np.dot(k, s.time_s - s.time_s.mean()) / np.dot(k, k))


def rel_error(s: Stamps) -> float:
    """|T_fit / T - 1| without the snap to whole Hz."""
    return abs(_fit_sample_time(s.time_s) / s.sample_time_s - 1.0)


SEEDS = range(4)


# --- the sample time --------------------------------------------------------------------------


@pytest.mark.parametrize("drop", [0.0, 0.02, 0.05])
def test_robot_joints_at_100_hz_with_2_to_12_ms_intervals_read_10_ms(drop: float) -> None:
    """The issue: 100 Hz, intervals 2-12 ms, median 10.0 ms; the old estimate read 0.54 %
    long without losses, 2-6 % long with 5 % lost."""
    for seed in SEEDS:
        s = make_stamps(seed, 6000, 100.0, ramps=0.05, drop=drop)
        dt = np.diff(s.time_s)
        assert dt.min() > 0.0019 and np.median(dt) == pytest.approx(0.010)
        if drop == 0.0:
            assert dt.max() < 0.01201
        assert rel_error(s) < 1e-5
        assert estimate_sample_time(s.time_s) == 0.01


@pytest.mark.parametrize("drop", [0.0, 0.02, 0.05])
def test_uniform_jitter_of_0_8_sample_peak_to_peak(drop: float) -> None:
    """+-0.4 sample, independent per message: 2-18 ms at 100 Hz (old: 0.46 % long, 4-6 % with
    5 % lost)."""
    for seed in SEEDS:
        s = make_stamps(seed, 6000, 100.0, uniform=0.4, drop=drop)
        assert rel_error(s) < 1e-4  # 0.01 %; measured < 0.001 %
        assert estimate_sample_time(s.time_s) == 0.01


@pytest.mark.parametrize("rate_hz", [100.0, 500.0, 1000.0, 2000.0])
@pytest.mark.parametrize("sigma", [0.05, 0.15, 0.25])
def test_gaussian_jitter(rate_hz: float, sigma: float) -> None:
    for seed in SEEDS:
        s = make_stamps(seed, 5000, rate_hz, gauss=sigma)
        assert rel_error(s) < 1e-4
        assert estimate_sample_time(s.time_s) == 1.0 / rate_hz


@pytest.mark.parametrize("drop", [0.02, 0.05])
def test_lost_messages_with_gaussian_jitter(drop: float) -> None:
    for seed in SEEDS:
        s = make_stamps(seed, 5000, 1000.0, gauss=0.25, drop=drop)
        assert rel_error(s) < 1e-4
        assert estimate_sample_time(s.time_s) == 1e-3


def test_bursts() -> None:
    """2 % of messages start a burst: 2-6 messages held back, stamped 0.01 sample apart (old:
    1-2 % long)."""
    for seed in SEEDS:
        calm = make_stamps(seed, 5000, 1000.0, bursts=0.02, uniform=0.1)
        wild = make_stamps(seed, 5000, 1000.0, bursts=0.02, uniform=0.4, drop=0.02)
        assert min(np.diff(calm.time_s)) < 0.02e-3  # stamped almost together
        assert rel_error(calm) < 1e-4
        assert rel_error(wild) < 1e-4
        assert estimate_sample_time(wild.time_s) == 1e-3


@pytest.mark.parametrize("seed", range(3))
def test_robot_joint_logs_of_the_independent_generator_read_10_ms(seed: int) -> None:
    """benchmarks/axis_sweep.robot_joint_100hz: 100 Hz, intervals 2.0-12.0 ms (median 10.0),
    the delay a bounded random walk within +-4 ms. The comb fit then global-phase slots read
    0.010060, 0.010214, 0.009986 s (0.6-2 % off); the local phase reads them as the true slots'
    least-squares slope does (measured within 0.0012 %)."""
    idx, st = axis_sweep.make_stamps(axis_sweep.robot_joint_100hz(seed))
    dt = np.diff(st)
    assert dt.min() > 0.0019 and dt.max() < 0.01201 and abs(np.median(dt) - 0.010) < 1e-6
    t = st - st[0]
    T = _fit_sample_time(t)
    assert abs(T / 0.01 - 1.0) < 1e-4
    best = true_slot_slope(Stamps(t, idx, 0.0, 0.01))
    assert abs(T / best - 1.0) < 1e-9  # every message in its own slot
    assert estimate_sample_time(t) == 0.01
    g = to_grid(0.0, float(t[-1]), 0.01, (t, idx * 1.0), (t, idx * 1.0))
    finite = np.isfinite(g.angle)
    assert g.n_dropped == 0 and finite.sum() >= idx.size - 1  # (the last may be past t1)
    np.testing.assert_array_equal(g.angle[finite], idx[0] + np.flatnonzero(finite))


@pytest.mark.slow
def test_the_independent_generators_mixed_stamps_read_their_rate() -> None:
    """benchmarks/axis_sweep.draw_case 0..59: 100-2000 Hz, a tight core of jitter with up to
    15 % of the messages uniform within up to +-0.8 sample, up to 2 % lost in runs of 1-3,
    some with bursts (measured within 0.002 %)."""
    for seed in range(60):
        case = axis_sweep.draw_case(seed)
        _, st = axis_sweep.make_stamps(case)
        assert abs(_fit_sample_time(st - st[0]) * case.rate_hz - 1.0) < 1e-4, seed
        assert estimate_sample_time(st - st[0]) == 1.0 / case.rate_hz


@pytest.mark.parametrize("drop", [0.0, 0.02])
@pytest.mark.parametrize(
    ("walk", "step"),
    [("gauss", 0.05), ("gauss", 0.1), ("creep", 0.0)],
    ids=["slow", "fast", "creep"],
)
def test_a_delay_that_walks_within_0_4_sample(walk: str, step: float, drop: float) -> None:
    """A bounded random walk of the delay over +-0.4 sample, with and without lost messages:
    the messages get their own slots (the fit is the true slots' slope, within one message a
    slot off), so the error is the walk's own trend over the log (here within 0.002 %; the
    comb fit and global-phase slots read up to 2.4 % off), and to_grid puts each message into
    its sample's slot."""
    for seed in SEEDS:
        s = walk_stamps(seed, 6000, 100.0, walk=walk, step=step, drop=drop)
        T = _fit_sample_time(s.time_s)
        assert abs(T / s.sample_time_s - 1.0) < 1e-4
        assert abs(T / true_slot_slope(s) - 1.0) < 1e-6  # one message off a slot: 1e-7
        assert estimate_sample_time(s.time_s) == 0.01
        t0, t1 = float(s.sampled_at()[0]), float(s.sampled_at()[-1])
        index, g = _grid_of(s, t0, t1)
        lost = np.setdiff1d(np.arange(s.index[0], s.index[-1] + 1), s.index) - s.index[0]
        assert np.array_equal(np.flatnonzero(np.isnan(g.angle)), lost)
        finite = np.isfinite(g.angle)
        np.testing.assert_array_equal(index[finite], s.index[0] + np.flatnonzero(finite))


def test_a_rate_of_no_whole_number_of_hz_is_not_snapped() -> None:
    for seed in SEEDS:
        s = make_stamps(seed, 5000, 333.3, uniform=0.4, drop=0.02)
        T = estimate_sample_time(s.time_s)
        assert abs(T * 333.3 - 1.0) < 1e-4
        assert _fit_sample_time(s.time_s) == T


def test_epoch_stamps_and_stamps_from_an_origin_agree() -> None:
    """The pipeline passes seconds from a per-log origin; epoch seconds (1.7e9 s, resolution
    0.24 us) work as well."""
    for seed in SEEDS:
        epoch = make_stamps(seed, 5000, 1000.0, uniform=0.4, start_s=1.7e9)
        local = make_stamps(seed, 5000, 1000.0, uniform=0.4)
        assert rel_error(epoch) < 1e-4
        assert abs(_fit_sample_time(epoch.time_s) / _fit_sample_time(local.time_s) - 1) < 1e-6
        assert estimate_sample_time(epoch.time_s) == 1e-3
        s = make_stamps(seed, 5000, 250.0, gauss=0.2, drop=0.03, start_s=1.7e9)
        assert estimate_sample_time(s.time_s - 1.7e9) == estimate_sample_time(s.time_s) == 4e-3


def test_regular_and_small_inputs() -> None:
    assert estimate_sample_time(np.arange(10_000) * 1e-3) == 1e-3
    assert estimate_sample_time(np.array([0.0, 0.01])) == 0.01
    assert estimate_sample_time(np.array([5.0, 5.0, 5.5, np.nan])) == 0.5
    s = make_stamps(0, 3000, 100.0, uniform=0.4, drop=0.05)
    shuffled = np.random.default_rng(1).permutation(s.time_s)
    assert estimate_sample_time(shuffled) == 0.01  # any order
    with pytest.raises(DataError):
        estimate_sample_time(np.array([1.0, 1.0]))


def test_a_log_with_a_gap_and_a_long_log() -> None:
    s = make_stamps(2, 200_000, 1000.0, uniform=0.4, drop=0.05, bursts=0.01)
    assert rel_error(s) < 1e-6
    gap = np.concatenate([s.time_s[:3000], s.time_s[3000:] + 3600.0])  # an hour's pause
    assert estimate_sample_time(gap) == 1e-3


@settings(max_examples=40, deadline=None)
@given(
    rate_hz=st.floats(20.0, 5000.0),
    gaussian=st.booleans(),
    jitter=st.floats(0.0, 1.0),
    drop=st.floats(0.0, 0.05),
    bursts=st.sampled_from([0.0, 0.01]),
    n=st.integers(1000, 5000),
    seed=st.integers(0, 2**32 - 1),
)
def test_sample_time_property(
    rate_hz: float, gaussian: bool, jitter: float, drop: float, bursts: float, n: int, seed: int
) -> None:
    """Up to 0.8 sample peak to peak (uniform) or 0.25 sample RMS (gaussian), up to 5 % lost,
    bursts: within 0.1 % (the issue's bound) at 1000 messages and more; in fact 0.03 %."""
    kind = {"gauss": 0.25 * jitter} if gaussian else {"uniform": 0.4 * jitter}
    s = make_stamps(seed, n, rate_hz, drop=drop, bursts=bursts, **kind)  # type: ignore[arg-type]
    T = _fit_sample_time(s.time_s)
    assert abs(T * rate_hz - 1.0) < 3e-4
    whole = round(1.0 / T)
    snapped = abs(1.0 / T - whole) < 1e-4 / T
    assert estimate_sample_time(s.time_s) == (1.0 / whole if snapped else T)


# --- grid slots -------------------------------------------------------------------------------


def angle_of(t: np.ndarray) -> np.ndarray:
    """A smooth trajectory (rad): drift plus two sines."""
    return 0.3 * t + np.sin(2 * np.pi * 1.3 * t) + 0.2 * np.sin(2 * np.pi * 7.0 * t + 1.0)


def _grid_of(s: Stamps, t0: float, t1: float) -> tuple[np.ndarray, Grid]:
    """The grid of the messages' angles (the truth at their sample instants) and, as the
    current, their true sample index, with the sample time estimated from the stamps."""
    T = estimate_sample_time(s.time_s)
    g = to_grid(t0, t1, T, (s.time_s, angle_of(s.sampled_at())), (s.time_s, s.index * 1.0))
    return g.current, g


@pytest.mark.parametrize(
    "kind",
    [
        {"uniform": 0.4},
        {"uniform": 0.4, "drop": 0.05},
        {"ramps": 0.05, "drop": 0.05},
        {"uniform": 0.3, "drop": 0.02, "bursts": 0.02},
    ],
    ids=["uniform", "uniform-lost", "ramps-lost", "bursts-lost"],
)
def test_grid_slots_hold_one_message_each_at_its_sample(kind: dict[str, float]) -> None:
    """On a grid through the true sample instants, each slot holds the message sampled there
    (the angle is the truth at the grid times, exactly); the slots of lost messages, and only
    they, are empty. Before, with the first stamp 0.39 sample late, 10-20 % of the messages
    went a slot early and collided with their neighbours."""
    for seed in range(6):
        s = make_stamps(seed, 4000, 100.0, **kind)
        t0, t1 = float(s.sampled_at()[0]), float(s.sampled_at()[-1])
        index, g = _grid_of(s, t0, t1)
        assert g.time_s.size == s.index[-1] - s.index[0] + 1
        lost = np.setdiff1d(np.arange(s.index[0], s.index[-1] + 1), s.index) - s.index[0]
        assert np.array_equal(np.flatnonzero(np.isnan(g.angle)), lost)
        assert g.n_dropped == lost.size
        finite = np.isfinite(g.angle)
        np.testing.assert_array_equal(g.angle[finite], angle_of(g.time_s[finite]))
        np.testing.assert_array_equal(index[finite], s.index[0] + np.flatnonzero(finite))


@pytest.mark.parametrize("seed", range(6))
def test_grid_from_the_first_stamp_as_the_pipeline_makes_it(seed: int) -> None:
    """The pipeline's grid starts at the first stamp, off the sample instants by that stamp's
    jitter: the grid holds the samples unchanged, one per slot, on a clock off the true one by
    a constant under half a sample; so the angle is the truth at the grid times within
    max|angle'| * T/2, and the truth at the grid times plus that constant exactly."""
    s = make_stamps(seed, 4000, 100.0, uniform=0.4, drop=0.03)
    index, g = _grid_of(s, float(s.time_s[0]), float(s.time_s[-1]))
    T = s.sample_time_s
    finite = np.isfinite(g.angle)
    slots = np.flatnonzero(finite)
    first = index[finite] - slots  # true sample index minus slot: one constant
    assert np.all(first == first[0])
    offset = s.start_s + first[0] * T - g.time_s[0]
    assert abs(offset) < 0.5 * T
    np.testing.assert_allclose(
        g.angle[finite], angle_of(g.time_s[finite] + offset), rtol=0, atol=1e-12
    )
    slope = 0.3 + 2 * np.pi * 1.3 + 0.2 * 2 * np.pi * 7.0
    err = np.abs(g.angle[finite] - angle_of(g.time_s[finite]))
    assert err.max() <= slope * abs(offset) + 1e-12
    assert g.n_dropped == int((~finite).sum())


def test_grid_of_gaussian_jitter_keeps_the_slots() -> None:
    """Gaussian jitter of 0.25 sample RMS puts 0.43 % of the messages out of order (stamps
    more than a sample apart from where they belong: no slot assignment can tell); of the
    others, 0.1 % (next to lost messages) go to a neighbouring slot (1 % before the
    settling of the running median's levels, see _settle_lost)."""
    s = make_stamps(3, 20_000, 1000.0, gauss=0.25, drop=0.02)
    index, g = _grid_of(s, float(s.sampled_at()[0]), float(s.sampled_at()[-1]))
    finite = np.isfinite(g.angle)
    right = index[finite] == s.index[0] + np.flatnonzero(finite)
    assert right.mean() > 0.993
    assert abs(g.n_dropped - (s.index[-1] - s.index[0] + 1 - s.index.size)) < 0.005 * s.index.size
