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
    """The log's sample time, robust to stamp jitter and lost messages.

    Starting from the median interval, the messages of a growing window (101, then twice as many
    per round, while the current estimate keeps slot assignment exact) are put
    into slots (:func:`message_slots`) and the sample time is the least-squares slope of stamp
    over slot. A rate within 0.01 % of a whole number of Hz is snapped to it.
    """
    finite = np.isfinite(time_s)
    t = time_s if finite.all() else time_s[finite]
    dt = _intervals(t, 1)
    dt = dt[dt > 0]
    if dt.size == 0:
        msg = "cannot estimate the sample rate: fewer than two distinct time stamps"
        raise DataError(msg)
    T = float(np.median(dt))
    if t.size > 20:  # 10-step intervals: ten times less jitter, single lost messages outvoted
        ten = _intervals(t, 10) / 10.0
        T = float(np.median(ten[ten > 0])) if (ten > 0).any() else T
    n = min(101, t.size)
    while True:
        window = t[:n]
        pattern = _slot_pattern(window, float(window[0]), T)
        slots = np.empty(0, dtype=np.int64) if isinstance(pattern, int) else pattern
        if window.size > 1 and (slots.size == 0 or slots[-1] > slots[0]):
            slope = _slope(slots, window)
            if 0.5 * T < slope < 2.0 * T:
                T = slope
        if n == t.size:
            break
        # slope error ~ 3.5 * jitter / n^1.5, so the drift over the next window, 2 (8 from
        # 10^4 messages on) times longer, stays far below a sample
        n = min(t.size, (2 if n < 10_000 else 8) * n)
    rate = 1.0 / T
    if abs(rate - round(rate)) < 1e-4 * rate and round(rate) > 0:
        return 1.0 / round(rate)
    return T


MAX_INTERVALS = 1 << 17  # intervals whose median starts the sample-time fit


def _intervals(t: FloatArray, lag: int) -> FloatArray:
    """t[k] - t[k - lag] for at most MAX_INTERVALS k evenly spread over the signal."""
    step = max(1, (t.size - lag) // MAX_INTERVALS)
    k = np.arange(lag, t.size, step)
    return np.asarray(t[k] - t[k - lag], dtype=np.float64)


@jit
def _slope(slots: IntArray, t: FloatArray) -> float:
    """Least-squares slope of t over slots (two passes, centred; empty slots: 0, 1, ...)."""
    n = t.shape[0]
    uniform = slots.shape[0] == 0
    mx = 0.0
    my = 0.0
    for k in range(n):
        mx += k if uniform else slots[k]
        my += t[k]
    mx /= n
    my /= n
    sxy = 0.0
    sxx = 0.0
    for k in range(n):
        dx = (k if uniform else slots[k]) - mx
        sxy += dx * (t[k] - my)
        sxx += dx * dx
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


def message_slots(ts: FloatArray, t0: float, sample_time_s: float) -> IntArray:
    """Grid slot of each message of a one-message-per-sample signal.

    Message k sits in slot k + round(m_k - m_0), with m_k the running median (31 messages) of
    its phase offset (t_k - t0)/T - k: stamp jitter, even of more than half a sample, averages
    out, while a lost message shifts the median by exactly one. Nearest-slot rounding would put
    two jittered messages into one slot and report the emptied one as dropped.
    """
    pattern = _slot_pattern(ts, t0, sample_time_s)
    if isinstance(pattern, int):
        return np.arange(pattern, pattern + ts.size, dtype=np.int64)
    return pattern


def _slot_pattern(ts: FloatArray, t0: float, sample_time_s: float) -> int | IntArray:
    """message_slots, or the first slot when the slots are consecutive (first + k)."""
    window = max(min(31, ts.size if ts.size % 2 else ts.size - 1), 1)
    # Shortcut, exact: with m0 the first window's median, round(x - m0) is monotone in x, so
    # it commutes with the median of an odd window; and the running median of a
    # nondecreasing sequence (edges repeated) is the sequence itself. So where the rounded
    # offsets never decrease (no jitter of half a sample), they are the answer; where they
    # are all the same, the slots are consecutive.
    half = window // 2
    head = (ts[: half + 1] - t0) / sample_time_s - np.arange(min(half + 1, ts.size))
    m0 = float(np.median(np.concatenate([np.full(half, head[0]), head])))
    first = _constant_rounding(ts, t0, sample_time_s, m0)
    if first != _NOT_CONSTANT:
        return int(first)
    out = np.empty(ts.size, dtype=np.int64)
    if _rounded_slots(ts, t0, sample_time_s, m0, out):
        return out
    k = np.arange(ts.size)
    offset = (ts - t0) / sample_time_s - k
    median = ndimage.median_filter(offset, size=window, mode="nearest")
    return np.asarray(k + np.round(median - median[0]), dtype=np.int64)


_NOT_CONSTANT = -(2**62)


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
    int: the first of consecutive slots), and the RMS stamp jitter."""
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
    offset = round((within[0] - grid_t0) / sample_time_s)
    pattern = _slot_pattern(within, within[0], sample_time_s)
    if isinstance(pattern, int):
        jitter = _residual_std(within, np.empty(0, dtype=np.int64), sample_time_s)
        return inside, pattern + offset, jitter * sample_time_s
    slot = pattern + offset
    return inside, slot, _residual_std(within, slot, sample_time_s) * sample_time_s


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

    A signal with one message per sample (its median interval is T) is snapped: every message
    goes to its nearest slot, so stamp jitter does not distort the differences the regression
    takes, and a slot without a message is a dropped sample (NaN, which the estimator counts
    and skips). A signal at another rate is resampled: the angle interpolated linearly, the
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
