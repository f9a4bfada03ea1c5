"""Putting logged signals onto one uniform time grid, and splitting it into segments.

Pure numerics on arrays (no I/O): the pipeline reads the signals, this module aligns them.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from camplat_ident._jit import jit
from camplat_ident.errors import DataError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def clean_signal(
    time_s: FloatArray, values: FloatArray
) -> tuple[FloatArray, FloatArray, dict[str, int]]:
    """Sort by time, drop non-finite values and duplicate stamps (keep the first).

    Returns the cleaned (time, values) and counts of what was removed or reordered.
    """
    t = np.asarray(time_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    clean = {"nonfinite": 0, "duplicate": 0, "backwards": 0}
    if t.size < 2 or (np.isfinite(v).all() and np.isfinite(t).all() and (np.diff(t) > 0).all()):
        return t, v, clean  # the usual case: nothing to remove, no copy
    finite = np.isfinite(v) & np.isfinite(t)
    n_nonfinite = int((~finite).sum())
    t, v = t[finite], v[finite]
    n_backwards = int((np.diff(t) < 0).sum())
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    n_duplicate = int((~keep).sum())
    return (
        t[keep],
        v[keep],
        {
            "nonfinite": n_nonfinite,
            "duplicate": n_duplicate,
            "backwards": n_backwards,
        },
    )


def estimate_sample_time(time_s: FloatArray) -> float:
    """The log's sample time, robust to stamp jitter, a wandering stamp delay, lost messages
    and bursts.

    Model: message k was sampled at t_ref + s_k T, s_k an integer slot, and stamped with a
    delay that is either jitter (up to 0.8 sample peak to peak, or ~0.25 sample RMS) or
    wanders slowly within such a band (a bounded random walk: the robot logs' 2-12 ms
    intervals at 100 Hz); some messages are lost (slots skipped), some arrive late and are
    stamped nearly together. T is the least-squares slope of stamp over slot; the difficulty
    is the slots. One global phase (round (t_k - t_ref)/T - phase) slips a cycle wherever the
    wandering delay and a slightly wrong T together reach half a sample, and a window's fit
    extrapolated to a larger window carries the walk's slope with it. So the slots come from
    the local phase:

    1. coarse T: median of 10-step intervals (lost messages shift it by up to a few %);
    2. band scan (:func:`_scan_sample_time`): the T within 1/1.15..1.15 of the coarse one at
       which the stamps' phases, window by window, leave the emptiest arc (a delay bounded to
       0.8 sample leaves 0.2 free; a wrong T smears the phases over the circle); windows of
       64, then 512, then 4096 consecutive messages, each level searching +-1.5 plateau widths
       about the last, so T ends within ~1e-4. (The coherent comb it replaces locks on
       sidebands of a walking delay: 0.6-2 % off on the robot logs.) The coarse T is returned
       when no arc is clearly emptier than the rest (RMS jitter beyond ~0.35 sample);
    3. slots from the local phase (:func:`_local_slot_fit`): in blocks of 256 (then 1024)
       messages, the rounding boundary of a block is placed from the three blocks about it,
       where consecutive messages are least often put into one slot or two slots apart (order
       tells a delay that jumps back by 0.8 sample from one that creeps on by 0.2, which
       phases alone cannot), or opposite the phases' mean when that is as good (a tight core
       with outliers); the boundary is unwrapped from block to block, so slots step by whole
       samples only where messages are lost, and a wrong T or a wandering delay is followed.
       Then the least-squares slope, pooled over the runs between gaps of 50 samples; again
       with the new T until the line moves by less than 0.001 sample at the log's ends.

    Measured (tests/test_align_rate.py): within 0.001 % for +-0.4 sample uniform jitter,
    delay ramps of up to 0.8 sample, gaussian jitter of up to 0.25 sample RMS, up to 5 % lost
    and bursts at 5000-6000 messages (0.006 % at 1000); 0.002 % on the mixed stamps of
    benchmarks/axis_sweep.py (tight jitter, up to 15 % of the messages within +-0.8 sample,
    runs of lost messages); a bounded random walk of the delay over +-0.4 sample reads as the
    true slots' least-squares slope does (0.0012 % on the robot logs, where the old comb fit
    read 0.6-2 % off), the walk's own trend over the log being the limit. A rate within
    0.01 % of a whole number of Hz is snapped to it. Linear in the log's length (3.6 M
    stamps: ~0.2 s). Stamps in any order; non-finite ones are ignored.
    """
    T = _fit_sample_time(time_s)
    rate = 1.0 / T
    if abs(rate - round(rate)) < 1e-4 * rate and round(rate) > 0:
        return 1.0 / round(rate)
    return T


def _fit_sample_time(time_s: FloatArray) -> float:
    """estimate_sample_time without the snap to whole Hz."""
    finite = np.isfinite(time_s)
    t = np.asarray(time_s if finite.all() else time_s[finite], dtype=np.float64)
    if not _is_sorted(t):
        t = np.sort(t)
    dt = _intervals(t, 1)
    dt = dt[dt > 0]
    if dt.size == 0:
        msg = "cannot estimate the sample rate: fewer than two distinct time stamps"
        raise DataError(msg)
    T = float(np.median(dt))
    if t.size > 20:  # 10-step intervals: ten times less jitter, single lost messages outvoted
        ten = _intervals(t, 10) / 10.0
        T = float(np.median(ten[ten > 0])) if (ten > 0).any() else T
    coarse = T
    if t.size >= MIN_SCAN_MESSAGES:
        scanned = _scan_sample_time(t, T)
        if scanned is None:  # no phase structure to fit: the intervals' median is all there is
            return coarse
        T = scanned
    t_ref = float(t[t.size // 2])
    span = float(t[-1] - t[0])
    for block in SLOT_BLOCKS:
        b = _local_slot_fit(t, t_ref, T, block, SEGMENT_GAP)
        if not (math.isfinite(b) and abs(b) < 0.5):
            break
        T *= 1.0 + b
        if abs(b) * span / T < 1e-3:  # the line moves by far less than a sample at the ends
            break
    if not 0.5 * coarse < T < 2.0 * coarse:  # cannot happen with one message per slot
        T = coarse
    return T


MAX_INTERVALS = 1 << 17  # intervals whose median starts the sample-time fit
MIN_SCAN_MESSAGES = 32  # fewer (a short log): the slot fit starts from the coarse estimate
PHASE_BINS = 64  # phase resolution (per sample) of the band scan and of the slot boundaries
# band scan levels: (messages per window, windows, grid step in plateau widths 1/messages)
SCAN_LEVELS: tuple[tuple[int, int, float], ...] = ((64, 128, 0.25), (512, 16, 0.1), (4096, 2, 0.1))
SCAN_RANGE = 1.15  # the first level searches T within coarse/1.15 .. coarse*1.15
SCAN_REFINE = 1.5  # a level searches +-1.5 of the last level's plateau widths about its T
SCAN_ARC = 8  # width (bins) of the arc whose emptiness the scan maximises (0.125 sample)
SCAN_SIGNIFICANCE = 0.9  # emptiest arc not below 0.9 of its mean over T: no structure, coarse T
SLOT_BLOCKS = (256, 1024, 1024)  # block sizes of the local-phase slot fits, in turn
SEGMENT_GAP = 50.0  # samples without a message that end a run of the slot fit (as the pipeline)
SPLIT_COST = 2  # a pair of messages put into one slot costs twice a skipped slot
BOUNDARY_NOISE = (2.0, 4.0)  # a boundary costing <= best + a sqrt(best) + b is as good as best
MEAN_NOISE = (3.0, 8.0)  # the same for the boundary opposite the phases' mean (preferred)


def _intervals(t: FloatArray, lag: int) -> FloatArray:
    """t[k] - t[k - lag] for at most MAX_INTERVALS k evenly spread over the signal."""
    step = max(1, (t.size - lag) // MAX_INTERVALS)
    k = np.arange(lag, t.size, step)
    return np.asarray(t[k] - t[k - lag], dtype=np.float64)


@jit
def _is_sorted(t: FloatArray) -> bool:
    for k in range(1, t.shape[0]):  # noqa: SIM110
        if t[k] < t[k - 1]:
            return False
    return True


def _scan_sample_time(t: FloatArray, sample_time_s: float) -> float | None:
    """Step 2 of estimate_sample_time: the band scan over SCAN_LEVELS, from the coarse T. None
    when the first level finds no arc clearly emptier than at any T (see SCAN_SIGNIFICANCE).

    At each level, windows of M consecutive messages evenly spread over the log, and for each
    candidate r = T_last / T on a grid of ``step``/M, the summed count of each window's
    emptiest arc of SCAN_ARC bins (:func:`_arc_counts`). Delays bounded to a band narrower
    than a sample leave it empty while the drift over a window, M |r - 1|, stays below the
    free part of the sample: a plateau of width ~1/M about the true T, whose middle (the run
    of counts within noise of the least, smoothed over neighbours) is the level's T."""
    T = sample_time_s
    lo, hi = 1.0 / SCAN_RANGE, SCAN_RANGE
    for level, (m, k, step) in enumerate(SCAN_LEVELS):
        if level and m > 2 * t.size:
            break
        m = min(m, t.size)
        k = max(1, min(k, t.size // m))
        starts = np.unique(np.linspace(0, t.size - m, k).astype(np.int64))
        dr = step / m
        n_r = int((hi - lo) / dr) + 1
        counts = np.empty(n_r)
        _arc_counts(t, starts, m, T, lo, dr, counts)
        smooth = counts.copy()
        smooth[1:-1] = 0.25 * counts[:-2] + 0.5 * counts[1:-1] + 0.25 * counts[2:]
        best = float(smooth.min())
        if level == 0 and best >= SCAN_SIGNIFICANCE * float(counts.mean()):
            return None
        tol = best + 2.0 * math.sqrt(best) + 1.0
        j = int(np.argmin(smooth))
        a, e = j, j
        while a > 0 and smooth[a - 1] <= tol:
            a -= 1
        while e < n_r - 1 and smooth[e + 1] <= tol:
            e += 1
        T /= lo + 0.5 * (a + e) * dr
        lo, hi = 1.0 - SCAN_REFINE / m, 1.0 + SCAN_REFINE / m
    return T


@jit
def _arc_counts(
    t: FloatArray,
    starts: IntArray,
    m: int,
    sample_time_s: float,
    r_lo: float,
    dr: float,
    out: FloatArray,
) -> None:
    """out[j] = sum over the windows t[s:s+m], s in starts, of the fewest of their messages
    in any arc of SCAN_ARC of PHASE_BINS bins of the phase (t - t[s]) r_j / T, r_j = r_lo +
    j dr."""
    nb = PHASE_BINS
    hist = np.zeros(nb, dtype=np.int64)
    x = np.empty(m)
    out[:] = 0.0
    for s in starts:
        for k in range(m):
            x[k] = (t[s + k] - t[s]) / sample_time_s
        for j in range(out.shape[0]):
            r = r_lo + j * dr
            hist[:] = 0
            for k in range(m):
                p = x[k] * r
                b = int((p - math.floor(p)) * nb)
                hist[min(b, nb - 1)] += 1
            c = 0
            for i in range(SCAN_ARC):
                c += hist[i]
            fewest = c
            for i in range(nb):
                c += hist[(i + SCAN_ARC) % nb] - hist[i]
                fewest = min(fewest, c)
            out[j] += fewest


@jit
def _add_on_arc(cost: IntArray, f0: float, length: float, v: int) -> None:
    """cost[i] += v for the boundary bins b_i = (i + 1/2)/PHASE_BINS in the arc (f0, f0 +
    length] (f0 in [0, 1), length < 1), as differences: cost is cumulated later."""
    nb = PHASE_BINS
    i0 = math.ceil(f0 * nb - 0.5)
    i1 = math.floor((f0 + length) * nb - 0.5)
    if i1 < i0:
        return
    if i0 >= nb:
        i0 -= nb
        i1 -= nb
    cost[i0] += v
    if i1 + 1 < nb:
        cost[i1 + 1] -= v
    else:  # wraps around
        cost[0] += v
        cost[i1 + 1 - nb] -= v


@jit
def _block_costs(
    t: FloatArray, lo: int, hi: int, first: int, t_ref: float, rate: float, out: IntArray
) -> None:
    """Costs of the rounding boundaries for the messages t[lo:hi] (and the pair before lo
    unless lo is the run's ``first``), in the differences form of :func:`_add_on_arc`:
    out[:PHASE_BINS] the differences, out[PHASE_BINS] a cost on every bin, out[PHASE_BINS +
    1:] the histogram of the messages' phases.

    With the boundary at b, slots are s = rint(x - b + 1/2), x = (t - t_ref)/T, and a pair of
    consecutive messages with x1 - x0 = q + f (q whole, f in [0, 1)) steps by q + 1 slots
    where b lies in the arc (x0, x0 + f] (mod 1), by q elsewhere. A step of 0 (one slot for
    both) costs SPLIT_COST, a step of q > 1 costs q - 1 (lost messages, or a slot skipped)."""
    nb = PHASE_BINS
    one: int = np.int64(1)  # type: ignore[assignment]  # not a literal: _add_on_arc compiles once
    out[:] = 0
    x0 = (t[lo - 1] - t_ref) * rate if lo > first else 0.0
    for k in range(lo, hi):
        x1 = (t[k] - t_ref) * rate
        f1 = x1 - math.floor(x1)
        out[nb + 1 + min(int(f1 * nb), nb - 1)] += 1
        if k > first:
            d = x1 - x0
            f0 = x0 - math.floor(x0)
            if d < 1.0:
                out[nb] += SPLIT_COST
                _add_on_arc(out, f0, d, -SPLIT_COST)
            else:
                q = math.floor(d)
                out[nb] += int(q) - 1
                _add_on_arc(out, f0, d - q, one)
        x0 = x1


@jit
def _slot_centre(window: IntArray, smooth: FloatArray) -> float:
    """The slots' centre phase (samples, in [-1/2, 1/2)) of a window's boundary costs and
    phase histogram (:func:`_block_costs`, summed over its blocks): the rounding boundary
    opposite the phases' circular mean if it costs within MEAN_NOISE of the least (a tight
    core, jitter about a centre), else the cost-weighted circular mean of the boundaries
    within BOUNDARY_NOISE of the least (a band that order, not phase, tells: a walking delay);
    the phases' mean when every boundary costs the same (regular stamps)."""
    nb = PHASE_BINS
    c = window[nb]
    cost = np.empty(nb)
    for i in range(nb):
        c += window[i]
        cost[i] = c
    cs = 0.0
    sn = 0.0
    for i in range(nb):
        ang = 2.0 * math.pi * (i + 0.5) / nb
        cs += window[nb + 1 + i] * math.cos(ang)
        sn += window[nb + 1 + i] * math.sin(ang)
    mean = math.atan2(sn, cs) / (2.0 * math.pi)
    for i in range(nb):  # smoothed over neighbours (weights 1, 2, 1)
        smooth[i] = cost[(i - 1) % nb] + 2.0 * cost[i] + cost[(i + 1) % nb]
    best = smooth.min()
    if smooth.max() <= best + 1e-9:
        return mean
    opposite = mean + 0.5
    i = math.floor((opposite - math.floor(opposite)) * nb) % nb
    if smooth[i] <= best + MEAN_NOISE[0] * math.sqrt(best) + MEAN_NOISE[1]:
        return mean
    limit = best + BOUNDARY_NOISE[0] * math.sqrt(best) + BOUNDARY_NOISE[1]
    cs = 0.0
    sn = 0.0
    for i in range(nb):
        if smooth[i] <= limit:
            w = limit - smooth[i] + 1e-3
            ang = 2.0 * math.pi * (i + 0.5) / nb
            cs += w * math.cos(ang)
            sn += w * math.sin(ang)
    boundary = math.atan2(sn, cs) / (2.0 * math.pi)
    centre = boundary - 0.5
    return centre - math.floor(centre + 0.5)


@jit
def _local_slot_fit(
    t: FloatArray, t_ref: float, sample_time_s: float, block: int, gap: float
) -> float:
    """b: the least-squares slope of the offsets r = x - s over the slots s (x = (t - t_ref)/T),
    so the sample time is T (1 + b); NaN when there is no spread of slots.

    Runs between intervals longer than ``gap`` samples are fitted with their own intercept.
    In a run, blocks of ``block`` messages get slots s = rint(x - C) with C the slots' centre
    phase from the block and its neighbours (:func:`_slot_centre`), unwrapped from the last
    block's (the nearest branch): the boundary follows a wandering delay and the drift of a
    wrong T, and slots step by whole samples only where messages are lost."""
    n = t.shape[0]
    nb = PHASE_BINS
    rate = 1.0 / sample_time_s
    ring = np.zeros((3, 2 * nb + 1), dtype=np.int64)
    window = np.zeros(2 * nb + 1, dtype=np.int64)
    smooth = np.empty(nb)
    sxy = 0.0
    sxx = 0.0
    a: int = np.int64(0)  # type: ignore[assignment]  # not a literal 0: _block_costs compiles once
    while a < n:
        e = a + 1
        while e < n and (t[e] - t[e - 1]) * rate <= gap:
            e += 1
        n_blocks = (e - a + block - 1) // block
        centre = 0.0
        s0 = 0.0
        m = 0
        ss = 0.0
        sr = 0.0
        sss = 0.0
        ssr = 0.0
        _block_costs(t, a, min(e, a + block), a, t_ref, rate, ring[0])
        for j in range(n_blocks):
            lo = a + j * block
            hi = min(e, lo + block)
            if j + 1 < n_blocks:
                _block_costs(t, hi, min(e, hi + block), a, t_ref, rate, ring[(j + 1) % 3])
            window[:] = 0
            for q in range(max(0, j - 1), min(n_blocks, j + 2)):
                window += ring[q % 3]
            c = _slot_centre(window, smooth)
            d = c - centre
            centre = c if j == 0 else centre + d - math.floor(d + 0.5)
            for k in range(lo, hi):
                x = (t[k] - t_ref) * rate
                s = np.rint(x - centre)
                if m == 0:
                    s0 = s  # slots from the run's first: small sums
                r = x - s
                s -= s0
                m += 1
                ss += s
                sr += r
                sss += s * s
                ssr += s * r
        if m > 1:
            sxy += ssr - ss * sr / m
            sxx += sss - ss * ss / m
        a = e
    if not sxx > 0.0:
        return np.nan
    return sxy / sxx


@jit
def _rounded_slots(
    ts: FloatArray, t0: float, sample_time_s: float, m0: float, out: IntArray
) -> bool:
    """out[k] = k + round(phase offset k - m0); False (out unfinished) once that decreases."""
    prev = -np.inf
    for k in range(ts.shape[0]):
        r = np.rint(((ts[k] - t0) / sample_time_s - k) - m0)
        if r < prev:
            return False
        prev = r
        out[k] = k + int(r)
    return True


@jit
def _residual_std(ts: FloatArray, slot: IntArray, sample_time_s: float) -> float:
    """RMS of the stamps' offsets from their slots, in samples (empty ``slot``: consecutive)."""
    n = ts.shape[0]
    uniform = slot.shape[0] == 0
    mean = 0.0
    for k in range(n):
        mean += (ts[k] - ts[0]) / sample_time_s - (k if uniform else slot[k] - slot[0])
    mean /= n
    var = 0.0
    for k in range(n):
        d = (ts[k] - ts[0]) / sample_time_s - (k if uniform else slot[k] - slot[0]) - mean
        var += d * d
    return math.sqrt(var / n)


def split_at_gaps(time_s: FloatArray, gap_s: float) -> list[tuple[int, int]]:
    """Index ranges [a, b) of runs without a gap longer than ``gap_s``."""
    if time_s.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(time_s) > gap_s) + 1
    edges = np.concatenate([[0], cuts, [time_s.size]])
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


@dataclass(frozen=True)
class Grid:
    """Signals on a uniform grid t_k = t0 + k*T."""

    time_s: FloatArray
    angle: FloatArray
    current: FloatArray
    reference: FloatArray | None
    n_dropped: int
    jitter_s: float
    latency_s: FloatArray | None = None  # the angle messages' log_time - stamp (s), held


def message_slots(ts: FloatArray, t0: float, sample_time_s: float) -> IntArray:
    """Grid slot of each message of a one-message-per-sample signal.

    Message k sits in slot k + round(m_k - m_0), with m_k the running median (31 messages) of
    its phase offset (t_k - t0)/T - k: stamp jitter, even of more than half a sample, averages
    out, while a lost message shifts the median by exactly one. Nearest-slot rounding would put
    two jittered messages into one slot and report the emptied one as dropped. (to_grid puts
    the slots on its grid from the train's phase instead of m_0 and settles the median's
    levels next to lost messages: see :func:`_slots`.)
    """
    pattern = _slot_pattern(ts, t0, sample_time_s)
    if isinstance(pattern, int):
        return np.arange(pattern, pattern + ts.size, dtype=np.int64)
    return pattern


def _slot_pattern(
    ts: FloatArray, t0: float, sample_time_s: float, ref: float | None = None
) -> int | IntArray:
    """message_slots, or the first slot when the slots are consecutive (first + k).

    ``ref``: slot k + round(m_k - ref) instead of k + round(m_k - m_0), the slots on the clock
    t0 + j*T of a message train whose phase is ``ref`` samples after t0 (see :func:`_slots`).
    """
    window = max(min(31, ts.size if ts.size % 2 else ts.size - 1), 1)
    # Shortcut, exact: with m0 the first window's median, round(x - m0) is monotone in x, so
    # it commutes with the median of an odd window; and the running median of a
    # nondecreasing sequence (edges repeated) is the sequence itself. So where the rounded
    # offsets never decrease (no jitter of half a sample), they are the answer; where they
    # are all the same, the slots are consecutive. (The same with any reference in m0's place.)
    half = window // 2
    if ref is None:
        head = (ts[: half + 1] - t0) / sample_time_s - np.arange(min(half + 1, ts.size))
        m0 = float(np.median(np.concatenate([np.full(half, head[0]), head])))
    else:
        m0 = ref
    first = _constant_rounding(ts, t0, sample_time_s, m0)
    if first != _NOT_CONSTANT:
        return int(first)
    out = np.empty(ts.size, dtype=np.int64)
    if _rounded_slots(ts, t0, sample_time_s, m0, out):
        return out
    k = np.arange(ts.size)
    offset = (ts - t0) / sample_time_s - k
    median = ndimage.median_filter(offset, size=window, mode="nearest")
    if ref is None:
        return np.asarray(k + np.round(median - median[0]), dtype=np.int64)
    offset -= ref
    lost: IntArray = np.round(median - ref).astype(np.int64)
    _settle_lost(offset, lost)
    lost += k
    return lost


PHASE_MESSAGES = 1024  # the first messages of a signal whose phase anchors its grid slots
PHASE_STEPS = 64  # candidate phases (per sample) of the rounding boundary


def _train_phase(ts: FloatArray, t0: float, sample_time_s: float, near: float) -> float:
    """Phase (samples after t0, on the clock t0 + j*T) of the message train of the first
    PHASE_MESSAGES stamps: the centre of their jitter's range, in the branch within half a
    sample of ``near``.

    The centre of the range, not the mean: with jitter up to 0.8 sample peak to peak, the
    rounding boundary (phase + 1/2) must lie in the gap the stamps leave, or the messages
    beside it fall into their neighbours' slots. Delays of 0..0.8 sample (mostly 0) have a mean
    near 0.1, which puts the boundary next to the 0.6-0.8 delays. So the phase is the middle
    of the longest run of candidate phases whose nearest-slot rounding puts two consecutive
    messages into one slot (or out of order) least often; the circular mean when the count
    is the same for every phase (regular stamps: no jitter of a sample's size).
    """
    x = (ts[:PHASE_MESSAGES] - t0) / sample_time_s
    cand = (np.arange(PHASE_STEPS) + 0.5) / PHASE_STEPS - 0.5
    slots = np.rint(x[None, :] - cand[:, None])
    collisions = (np.diff(slots, axis=1) <= 0).sum(axis=1).astype(np.float64)
    smooth = (np.roll(collisions, 1) + 2.0 * collisions + np.roll(collisions, -1)) / 4.0
    best = smooth <= smooth.min() + 1e-9
    if x.size < 3 or best.all():
        c, s = float(np.cos(2.0 * np.pi * x).sum()), float(np.sin(2.0 * np.pi * x).sum())
        if math.hypot(c, s) < 1e-6 * x.size:
            return near
        phase = math.atan2(s, c) / (2.0 * np.pi)
    else:  # the longest circular run of best candidates: its middle
        start = int(np.argmin(best))  # a candidate that is not best: runs start after it
        order = np.roll(np.arange(PHASE_STEPS), -start)
        run, longest, end = 0, 0, 0
        for i, j in enumerate(order):
            run = run + 1 if best[j] else 0
            if run > longest:
                longest, end = run, i
        phase = float(cand[order[end - (longest - 1) // 2]])
        if longest % 2 == 0:
            phase -= 0.5 / PHASE_STEPS
    d = phase - near
    return near + d - round(d)


_NOT_CONSTANT = -(2**62)
COLLISION_COST = 2.0  # of a message put into its predecessor's slot (or before it)
HELD_BACK = 0.1  # a message stamped less than this (in samples) before the next waited for it
SETTLE_BAND = 2  # levels of lost messages the stamps may move the running median's estimate by


@jit
def _settle_lost(offset: FloatArray, lost: IntArray) -> None:
    """lost[k] (the messages lost before message k, its slot minus k), from the running
    median's estimate, moved by at most SETTLE_BAND where the stamps tell better: the
    nondecreasing sequence (one message per slot, in order; a decrease costs COLLISION_COST
    per slot) that minimises sum_k min(|offset_k - lost_k|, 1) (the offsets from the train's
    phase) over the messages not held back (a message stamped less than HELD_BACK sample
    before the next one waited for it: its stamp says nothing of its sample time).

    The running median finds the level of lost messages; but next to a lost message it
    takes an extreme of the stamps on one side of it, so a message delayed by most of a
    sample, or a burst of held-back messages (offsets of several samples), moves the step by
    a few messages, and two lost messages close together, by a level. Here a held-back
    message counts for neither level, one delayed by several samples about equally for
    both, and a message keeps the level its stamp is nearest to unless that breaks the
    order. Dynamic programming (Viterbi) over the levels lost[k] +- SETTLE_BAND."""
    n = offset.shape[0]
    if n == 0:
        return
    m = 2 * SETTLE_BAND + 1
    back = np.empty(n * m, dtype=np.int8)  # back[k*m + j]: the state of message k-1 before j
    cost = np.empty(m)
    prev = np.empty(m)
    held = n > 1 and offset[1] - offset[0] < HELD_BACK - 1.0
    for j in range(m):
        data = 0.0 if held else min(abs(offset[0] - (lost[0] - SETTLE_BAND + j)), 1.0)
        prev[j] = data + 1e-9 * abs(j - SETTLE_BAND)
        back[j] = SETTLE_BAND
    floor = prev.min()
    for k in range(1, n):
        held = k + 1 < n and offset[k + 1] - offset[k] < HELD_BACK - 1.0
        step = lost[k] - lost[k - 1]  # state i of k-1 is level j = i - step of k
        low = np.inf  # min of prev over the states at or below level j (no collision)
        at = SETTLE_BAND
        for j in range(m):
            top = j + step
            if step != 0:  # (the running median's level changes: rarely)
                low = np.inf
                for i in range(min(top, m - 1) + 1):
                    if prev[i] < low:
                        low = prev[i]
                        at = i
            elif prev[j] < low:
                low = prev[j]
                at = j
            best = low
            arg = at
            if best > floor + COLLISION_COST:  # a state above may be cheaper, collision and all
                for i in range(max(top + 1, 0), m):
                    c = prev[i] + COLLISION_COST * (i - top)
                    if c < best:
                        best = c
                        arg = i
            level = lost[k] - SETTLE_BAND + j
            data = 0.0 if held else min(abs(offset[k] - level), 1.0)
            cost[j] = best + data + 1e-9 * abs(j - SETTLE_BAND)
            back[k * m + j] = arg
        floor = np.inf
        for j in range(m):
            prev[j] = cost[j]
            floor = min(floor, cost[j])
    j = 0
    for i in range(1, m):
        if prev[i] < prev[j]:
            j = i
    for k in range(n - 1, -1, -1):
        i = back[k * m + j]
        lost[k] += j - SETTLE_BAND
        j = i


@jit
def _constant_rounding(ts: FloatArray, t0: float, sample_time_s: float, m0: float) -> int:
    """round(phase offset k - m0) if it is the same for every k, else _NOT_CONSTANT."""
    r0 = np.rint((ts[0] - t0) / sample_time_s - m0)
    for k in range(1, ts.shape[0]):
        if np.rint(((ts[k] - t0) / sample_time_s - k) - m0) != r0:
            return -(2**62)
    return int(r0)


def _snap(
    grid_t0: float,
    n: int,
    sample_time_s: float,
    ts: FloatArray,
    vs: FloatArray,
    slots: tuple[NDArray[np.bool_] | slice | None, int | IntArray, float] | None = None,
) -> tuple[FloatArray, NDArray[np.bool_], float]:
    """Values of a one-message-per-sample signal put into their grid slots (message_slots).

    The first message of a slot wins; slots without a message are NaN. Returns the values, the
    mask of empty slots and the RMS stamp jitter. ``slots``: :func:`_slots` of ``ts``, when
    another field with the same times has them already.
    """
    inside, slot, jitter = slots or _slots(grid_t0, n, sample_time_s, ts)
    if inside is not None:
        vs = vs[inside]
    if isinstance(slot, int):  # consecutive slots slot, slot + 1, ...
        if slot == 0 and vs.size == n:  # every slot has its message: the values as they are
            return vs, np.zeros(n, dtype=bool), jitter
        slot = np.arange(slot, slot + vs.size, dtype=np.int64)
    out = np.full(n, np.nan)
    if slot.size == 0:
        return out, np.ones(n, dtype=bool), 0.0
    ok = (slot >= 0) & (slot < n)
    if ok.all() and (slot[1:] > slot[:-1]).all():  # one message per slot, some lost
        out[slot] = vs
    else:
        taken, first = np.unique(slot[ok], return_index=True)
        out[taken] = vs[ok][first]
    return out, np.isnan(out), jitter


def _slots(
    grid_t0: float, n: int, sample_time_s: float, ts: FloatArray
) -> tuple[NDArray[np.bool_] | slice | None, int | IntArray, float]:
    """Grid slots of the messages within the grid (their mask or range, None if all are; an
    int: the first of consecutive slots), and the RMS stamp jitter.

    Message k goes to slot k + round(m_k - phase): m_k the running median of the offsets
    (t_k - grid_t0)/T - k, which rises by one after each lost message, ``phase`` the train's
    (:func:`_train_phase`); then, where the rounding is not already nondecreasing, the levels
    next to lost messages are settled by the stamps (:func:`_settle_lost`)."""
    mask = (ts >= grid_t0 - 0.5 * sample_time_s) & (ts <= grid_t0 + (n + 0.5) * sample_time_s)
    inside: NDArray[np.bool_] | slice | None = None
    if not mask.all():
        inside = mask
        idx = np.flatnonzero(mask)
        if idx.size and idx[-1] - idx[0] + 1 == idx.size:  # one run (sorted stamps): a view
            inside = slice(int(idx[0]), int(idx[-1]) + 1)
    within = ts if inside is None else ts[inside]
    if within.size == 0:
        return inside, np.empty(0, dtype=np.int64), 0.0
    # The train's phase from many stamps, not the first one's alone (whose jitter of up to
    # +-0.4 sample put the rounding boundary of every later message next to its stamp: 10-20 %
    # of the messages a slot early or late, colliding, their slots reported as dropped); in
    # the branch of the first message's own offset, so that it keeps its nearest slot where
    # stamps are regular.
    first = (within[0] - grid_t0) / sample_time_s
    ref = _train_phase(within, grid_t0, sample_time_s, first - round(first))
    pattern = _slot_pattern(within, grid_t0, sample_time_s, ref)
    if isinstance(pattern, int):
        jitter = _residual_std(within, np.empty(0, dtype=np.int64), sample_time_s)
        return inside, pattern, jitter * sample_time_s
    return inside, pattern, _residual_std(within, pattern, sample_time_s) * sample_time_s


def _at_grid_rate(ts: FloatArray, sample_time_s: float) -> bool:
    """One message per sample: the median interval is T within 20 % (jittered stamps scatter
    it; a signal at half or double the rate is far outside)."""
    dt = _intervals(ts, 1)
    return dt.size > 0 and abs(float(np.median(dt)) / sample_time_s - 1.0) < 0.2


def to_grid(
    t0: float,
    t1: float,
    sample_time_s: float,
    angle: tuple[FloatArray, FloatArray],
    current: tuple[FloatArray, FloatArray],
    reference: tuple[FloatArray, FloatArray] | None = None,
    latency: FloatArray | None = None,
) -> Grid:
    """Resample onto t0 + k*T within [t0, t1]; ``latency`` (one value per angle message, its
    log_time - stamp) goes onto the grid as the current does (``Grid.latency_s``).

    A signal with one message per sample (its median interval is T) is snapped: each message
    goes to its own slot, unchanged, so stamp jitter does not distort the differences the
    regression takes, and a slot without a message is a dropped sample (NaN, which the
    estimator counts and skips). Slots count messages (:func:`_slots`): message k goes to slot
    k + (messages lost before it), on the train's phase (the middle of its stamps' jitter);
    jitter within half a sample of that phase (0.8 sample peak to peak, or delays of 0-0.8
    sample) never moves a message to a neighbouring slot; beyond it (gaussian tails, bursts)
    the messages keep their order and only those next to a lost message can be ambiguous.
    The grid's times are t0 + k*T; with t0 the first stamp (as the pipeline makes it) they
    are off the true sample times by that stamp's jitter, a constant below half a sample. A
    signal at another rate is resampled: the angle interpolated linearly, the
    current and the reference held (the value of the last message at or before the grid time),
    as a drive holds its current; grid times farther than 1.5 T from any angle message are
    dropped.
    """
    n = int(np.floor((t1 - t0) / sample_time_s + 1e-9)) + 1
    grid = np.arange(n, dtype=np.float64)
    grid *= sample_time_s
    grid += t0  # t0 + k*T, in place
    ta, va = angle
    angle_slots = _slots(t0, n, sample_time_s, ta) if _at_grid_rate(ta, sample_time_s) else None
    if angle_slots is not None:
        a, dropped, jitter = _snap(t0, n, sample_time_s, ta, va, angle_slots)
    else:
        a = np.interp(grid, ta, va)
        idx = np.searchsorted(ta, grid)
        near = np.minimum(
            np.abs(grid - ta[np.clip(idx - 1, 0, ta.size - 1)]),
            np.abs(ta[np.clip(idx, 0, ta.size - 1)] - grid),
        )
        dropped = near > 1.5 * sample_time_s
        a[dropped] = np.nan
        jitter = 0.0

    def resample(sig: tuple[FloatArray, FloatArray]) -> FloatArray:
        ts, vs = sig
        if ts is ta and angle_slots is not None:  # a field of the angle's topic: same slots
            values, _, _ = _snap(t0, n, sample_time_s, ts, vs, angle_slots)
        elif _at_grid_rate(ts, sample_time_s):
            values, _, _ = _snap(t0, n, sample_time_s, ts, vs)
        else:
            values = None
        if values is not None:
            gaps = np.isnan(values)
            if gaps.any() and not gaps.all():  # hold over a lost message of this signal only
                idx = np.where(~gaps, np.arange(n), 0)
                np.maximum.accumulate(idx, out=idx)
                values = values[idx]
            return values
        j = np.searchsorted(ts, grid + 1e-9 * sample_time_s, side="right") - 1
        out = vs[np.clip(j, 0, vs.size - 1)].astype(np.float64)
        out[j < 0] = vs[0]
        return out

    c = resample(current)
    if dropped.any():  # (c may be a view of the caller's array: never written to)
        c = np.where(dropped, np.nan, c)
    r = resample(reference) if reference is not None else None
    lat = resample((ta, latency)) if latency is not None else None
    return Grid(grid, a, c, r, int(dropped.sum()), jitter, lat)
