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


@dataclass(frozen=True)
class TimeStats:
    """Facts about a signal's time stamps."""

    n_messages: int
    n_nonfinite: int
    n_duplicate: int
    n_backwards: int
    n_dropped: int
    jitter_s: float
    sample_time_s: float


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
    """The log's sample time, robust to stamp jitter, lost messages and bursts.

    Model: message k was sampled at t_ref + (phase + s_k) T, s_k an integer slot, and stamped with
    jitter (up to 0.8 sample peak to peak, or ~0.25 sample RMS); some messages are lost (slots
    skipped), some arrive late and are stamped nearly together. T is the least-squares slope of
    stamp over slot; the difficulty is the slots, as a lost message and a wrong T look alike
    locally, and any slot assignment made with a T that drifts half a sample over the messages
    assigned is consistent with that wrong T. So the slots are only assigned where the drift
    stays far below half a sample:

    1. coarse T: median of 10-step intervals (lost messages and jitter shift it by up to a
       few %: this was the old estimate's error, which the slot fit then kept);
    2. comb fit on up to 2048 consecutive messages: the T within 1/1.15..1.15 of the coarse one
       that maximises |sum exp(2 pi i t_k / T)| (phase locking: lost messages do not matter,
       jitter only lowers the peak, to 0.23 of the messages for +-0.4 sample), on a grid of 1/4
       of the peak width, refined by a parabola; the coarse T if the peak is below
       COMB_SIGNIFICANCE times the mean power (a few hundred messages or fewer, or RMS jitter
       beyond ~0.3 sample: the peak may be noise);
    3. slots s_k = round((t_k - t_ref)/T - phase) and the line t(s) by least squares, repeated
       until it stays (:func:`_fit_slots`), on a window growing 4 (8 from 65536 messages on)
       times per round about the comb's until it holds the whole log. The extrapolated drift
       at the new window's ends is ~7 sigma/sqrt(n) samples (sigma the RMS jitter in samples),
       a few hundredths of a sample.

    Measured: within 0.01 % from 1000 messages on (0.0001 % from 100 000) for +-0.4 sample
    uniform jitter, delay ramps of up to 0.8 sample, gaussian jitter of up to 0.25 sample RMS,
    up to 5 % lost and bursts; see tests/test_align_rate.py. A rate within 0.01 % of a whole
    number of Hz is snapped to it. Linear in the log's length (3.6 M stamps: ~0.1 s). Stamps
    in any order; non-finite ones are ignored.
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
    lo, hi = _comb_window(t, T)
    t_ref = float(t[(lo + hi) // 2])
    if hi - lo >= MIN_COMB_MESSAGES:
        T = _comb_peak(t[lo:hi], t_ref, T)
    phase = _circular_phase(t[lo:hi], t_ref, T)
    while True:
        T, phase = _fit_line(t, lo, hi, t_ref, T, phase)
        if hi - lo == t.size:
            break
        n = min(t.size, (hi - lo) * (4 if hi - lo < 65536 else 8))
        lo = min(max(0, (lo + hi) // 2 - n // 2), t.size - n)
        hi = lo + n
        centre = float(t[(lo + hi) // 2])  # the line's phase moved to the new window's centre
        shifted = phase - (centre - t_ref) / T
        phase = shifted - round(shifted)
        t_ref = centre
    if not 0.5 * coarse < T < 2.0 * coarse:  # cannot happen with one message per slot
        T = coarse
    return T


MAX_INTERVALS = 1 << 17  # intervals whose median starts the sample-time fit
COMB_MESSAGES = 2048  # messages of the comb fit (step 2 of estimate_sample_time)
MIN_COMB_MESSAGES = 32  # fewer (a short log): the slot fit starts from the coarse estimate
COMB_RANGE = 1.15  # the comb searches T within coarse/1.15 .. coarse*1.15
COMB_SIGNIFICANCE = 8.0  # a comb peak below 8 times the mean power may be noise: coarse T kept
FIT_ROUNDS = 12  # iterations of the weighted slot fit per window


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


def _comb_window(t: FloatArray, sample_time_s: float) -> tuple[int, int]:
    """[lo, hi): up to COMB_MESSAGES consecutive messages spanning at most 4 times as many samples
    (the comb's cost is messages x span): of the windows in the middle, at 1/4, at 3/4 and at
    the ends of the log, the one of the shortest span, cut at 4 * COMB_MESSAGES samples after its
    first message. The middle one when spans tie: the slot fit grows from it both ways."""
    m = min(COMB_MESSAGES, t.size)
    starts = [min(max(0, t.size * q // 4 - m // 2), t.size - m) for q in (2, 1, 3, 0, 4)]
    lo = min(starts, key=lambda s: float(t[s + m - 1] - t[s]))  # the first of equal spans
    hi = lo + m
    limit = float(t[lo]) + 4 * COMB_MESSAGES * sample_time_s
    if t[hi - 1] > limit:
        hi = max(lo + 1, int(np.searchsorted(t[lo:hi], limit, side="right")) + lo)
    return lo, hi


def _comb_peak(ts: FloatArray, t_ref: float, sample_time_s: float) -> float:
    """The sample time within sample_time_s/COMB_RANGE .. *COMB_RANGE that maximises the comb
    |sum_k exp(2 pi i (ts_k - t_ref) / T)|: a grid of a quarter peak width, then a parabola
    through the best point and its neighbours. sample_time_s itself when the peak is not
    COMB_SIGNIFICANCE times the mean power (jitter near half a sample RMS, few messages)."""
    span = float(ts[-1] - ts[0]) / sample_time_s  # in samples
    dr = 0.25 / max(span, 1.0)  # peak width 1/span in r = coarse T / T
    r_lo = 1.0 / COMB_RANGE
    n_r = int((COMB_RANGE - r_lo) / dr) + 1
    power = np.empty(n_r)
    _comb_power(ts, t_ref, sample_time_s, r_lo, dr, power)
    j = int(np.argmax(power))
    if power[j] < COMB_SIGNIFICANCE * float(np.mean(power)):
        return sample_time_s
    shift = 0.0
    if 0 < j < n_r - 1:
        a, b, c = np.sqrt(power[j - 1 : j + 2])
        curvature = a - 2.0 * b + c
        shift = 0.5 * (a - c) / curvature if curvature < 0 else 0.0
    return sample_time_s / (r_lo + (j + shift) * dr)


@jit
def _comb_power(
    ts: FloatArray, t_ref: float, sample_time_s: float, r_lo: float, dr: float, out: FloatArray
) -> None:
    """out[j] = |sum_k exp(2 pi i r_j x_k)|^2, r_j = r_lo + j dr, x_k = (ts_k - t_ref)/T.

    exp(2 pi i r_j x_k) by recurrence over j (one complex product per term); two partial sums
    so that the products of consecutive messages overlap."""
    m = ts.shape[0]
    zr = np.empty(m)
    zi = np.empty(m)
    wr = np.empty(m)
    wi = np.empty(m)
    for k in range(m):
        x = 2.0 * np.pi * (ts[k] - t_ref) / sample_time_s
        zr[k] = np.cos(r_lo * x)
        zi[k] = np.sin(r_lo * x)
        wr[k] = np.cos(dr * x)
        wi[k] = np.sin(dr * x)
    for j in range(out.shape[0]):
        sr0 = 0.0
        si0 = 0.0
        sr1 = 0.0
        si1 = 0.0
        for k in range(0, m - 1, 2):
            a0 = zr[k]
            b0 = zi[k]
            a1 = zr[k + 1]
            b1 = zi[k + 1]
            sr0 += a0
            si0 += b0
            sr1 += a1
            si1 += b1
            zr[k] = a0 * wr[k] - b0 * wi[k]
            zi[k] = a0 * wi[k] + b0 * wr[k]
            zr[k + 1] = a1 * wr[k + 1] - b1 * wi[k + 1]
            zi[k + 1] = a1 * wi[k + 1] + b1 * wr[k + 1]
        if m % 2:
            a0 = zr[m - 1]
            b0 = zi[m - 1]
            sr0 += a0
            si0 += b0
            zr[m - 1] = a0 * wr[m - 1] - b0 * wi[m - 1]
            zi[m - 1] = a0 * wi[m - 1] + b0 * wr[m - 1]
        s_r = sr0 + sr1
        s_i = si0 + si1
        out[j] = s_r * s_r + s_i * s_i


def _circular_phase(ts: FloatArray, t_ref: float, sample_time_s: float) -> float:
    """The messages' mean phase on the clock t_ref + k*T, in samples within [-0.5, 0.5]."""
    x = 2.0 * np.pi * (ts - t_ref) / sample_time_s
    return float(np.arctan2(np.sin(x).sum(), np.cos(x).sum()) / (2.0 * np.pi))


def _fit_line(
    t: FloatArray, lo: int, hi: int, t_ref: float, sample_time_s: float, phase: float
) -> tuple[float, float]:
    """(T, phase) of the least-squares line through the stamps of t[lo:hi] over their slots,
    with the slots and weights taken again from each new line until it stays (at most
    FIT_ROUNDS rounds): a slot is the integer nearest to (t_k - t_ref)/T - phase."""
    T = sample_time_s
    reach = max(abs(float(t[lo]) - t_ref), abs(float(t[hi - 1]) - t_ref)) / T + 1.0
    for _ in range(FIT_ROUNDS):
        b, a = _fit_slots(t, lo, hi, t_ref, T, phase)
        if not (math.isfinite(b) and abs(b) < 0.5):
            break
        T *= 1.0 + b
        phase = a / (1.0 + b)
        if abs(b) * reach < 1e-3:  # the line moves by far less than a sample at its ends
            break
    return T, phase


@jit
def _fit_slots(
    t: FloatArray, lo: int, hi: int, t_ref: float, sample_time_s: float, phase: float
) -> tuple[float, float]:
    """(b, a): least-squares line r = a + b s of the offsets r_k = x_k - s_k, x_k = (t_k -
    t_ref)/T, over the slots s_k = rint(x_k - phase), k in [lo, hi); so x = a + (1 + b) s, the
    line's sample time is T(1 + b) and its phase a/(1 + b). NaN when the messages share one
    slot. (A stamp rounded to the wrong slot, jitter beyond half a sample, moves the line
    less than its offset would: the fit converges geometrically, by 1 - density of the
    offsets at +-0.5 per round, 0.57 for gaussian jitter of 0.25 sample RMS.)"""
    rate = 1.0 / sample_time_s
    s0 = np.rint((t[(lo + hi) // 2] - t_ref) * rate - phase)  # centre: small sums
    n = hi - lo
    ss = 0.0
    sr = 0.0
    sss = 0.0
    ssr = 0.0
    for k in range(lo, hi):
        x = (t[k] - t_ref) * rate
        s = np.rint(x - phase)
        r = x - s
        s -= s0
        ss += s
        sr += r
        sss += s * s
        ssr += s * r
    ms = ss / n
    mr = sr / n
    var = sss / n - ms * ms
    if not var > 0.0:
        return np.nan, np.nan
    b = (ssr / n - ms * mr) / var
    return b, mr - b * ms - b * s0  # r = mr + b (s - s0 - ms)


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
) -> Grid:
    """Resample onto t0 + k*T within [t0, t1].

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
    return Grid(grid, a, c, r, int(dropped.sum()), jitter)
