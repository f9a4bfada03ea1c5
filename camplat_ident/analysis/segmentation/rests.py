"""Rest periods of a continuous log: where the axis is still and its drive off (or still for
long), the thresholds taken from the log's own pauses and current noise, so that a camera
exchange is found without a fixed duration.

Method
------
1. **Still.** A sample is still when it lies in a window of at least ``min_still_s`` in which
   the angle spans at most ``still_quanta`` encoder quanta (the quantum q from
   :func:`~camplat_ident.estimation.batch.encoder_quantum`; a brake-held axis has a constant
   angle, a position loop holding a stop dithers by a quantum or two). Exact sliding-window
   range with monotone deques: O(n). A still run is also flat as a whole: it is cut where
   the angle's mean over ``min_still_s`` (within the run) leaves a band of ``still_quanta``
   quanta: a slow creep is still window by window (a few quanta in ``min_still_s``), but it
   moves. (A creep that runs into a rest is still taken as part of it.)
2. **Drive off.** The current's noise sigma is measured in the log itself: the median absolute
   first difference of km*i over the still samples / (0.6745 sqrt 2) (white noise: the
   differences' MAD; a held current's constant part cancels), never below the current's own
   quantum/sqrt(12); then once more over the still samples found near zero current (a
   position loop holding a stop adds dither, a drive that is off does not). The drive is
   taken as off where the centred mean of km*i over
   ``current_window_s`` (w samples) is within ``current_z`` sigma/sqrt(w) of zero: a zero-mean
   current, noise only (a 5-sigma band of the mean: about one false exceedance per 10^6
   windows). Drive-off stretches inside a still run that are separated by less than w are
   joined, each end is extended (by at most w/2) over still samples with
   |km*i| <= current_z sigma, and then cut back to where a change in the current's mean
   within the still run puts it (the least-squares split between a held mean and zero, kept
   when that mean stands ``current_z`` sigma/sqrt(m) off zero): a position loop may hold the
   stop before the brake engages with a current too small for the moving mean. The range then
   follows the switching of the drive to a few samples.
3. **Pauses of the motion and the rest threshold.** The still runs that hold no drive-off
   stretch of ``rest_floor_s`` or more are the pauses of the motion (stops, step levels, the
   hold before the brake engages). Their longest one, P, is found without a fixed cap: P starts
   as the longest pause not longer than ``rest_floor_s`` and grows to any longer pause within
   ``pause_margin`` times the current P (pauses form a population without a gap of that factor;
   a rest stands out of it). Then

   * ``T_rest = max(rest_floor_s, pause_margin * P)`` (defaults: max(1.5 s, 2 P)): a drive-off
     still stretch at least this long is a rest;
   * ``T_long = long_still_factor * T_rest`` (default 2 T_rest, 3 s or more): a still run this
     long is a rest whatever the current (brake on with the drive left on, a current offset).

4. **Motion on both sides.** Stretches between rests with less than ``min_motion_s`` of
   non-still samples are added to the rest around them. A rest at the start (end) of the log
   is only trimmed: it is reported as ``Split(reason="rest")`` with ``index`` at its end
   (start), and ``detail`` saying "leading"/"trailing". Every rest's ``rest`` range [a, b) is
   what the caller drops; :func:`~camplat_ident.analysis.segmentation.segment_ranges` gives
   the kept segments.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.analysis.segmentation.options import SplitOptions
from camplat_ident.estimation.batch import encoder_quantum

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

_MAD_TO_STD = 1.0 / 0.6744897501960817


@jit
def _still_mask(angle: FloatArray, tol: float, min_len: int) -> BoolArray:
    """Samples inside a window of >= min_len samples whose angle spans <= tol.

    For every k, the longest window [left, k] within tol (left never decreases) from
    monotone deques of the window's maximum and minimum: O(n).
    """
    n = angle.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    qmax = np.empty(n, dtype=np.int64)
    qmin = np.empty(n, dtype=np.int64)
    hmax = 0
    tmax = 0
    hmin = 0
    tmin = 0
    left = 0
    marked = -1  # last sample marked still
    for k in range(n):
        x = angle[k]
        while tmax > hmax and angle[qmax[tmax - 1]] <= x:
            tmax -= 1
        qmax[tmax] = k
        tmax += 1
        while tmin > hmin and angle[qmin[tmin - 1]] >= x:
            tmin -= 1
        qmin[tmin] = k
        tmin += 1
        while angle[qmax[hmax]] - angle[qmin[hmin]] > tol:
            left += 1
            while qmax[hmax] < left:
                hmax += 1
            while qmin[hmin] < left:
                hmin += 1
        if k - left + 1 >= min_len:
            for j in range(max(left, marked + 1), k + 1):
                out[j] = True
            marked = k
    return out


@jit
def _flat_cuts(
    angle: FloatArray,
    starts: IntArray,
    ends: IntArray,
    tol: float,
    w: int,
    out_s: IntArray,
    out_e: IntArray,
) -> int:
    """The pieces of :func:`_flat_runs` written into out_s, out_e (given empty arrays, only
    counted). Returns the count."""
    m = 0
    write = out_s.shape[0] > 0
    half = w // 2
    for i in range(starts.shape[0]):
        s = starts[i]
        e = ends[i]
        lo_w = s  # the window [lo_w, hi_w) of the level at k, clipped to the run
        hi_w = s
        total = 0.0
        a = s
        lo = 0.0
        hi = 0.0
        for k in range(s, e):
            new_lo = max(s, k - half)
            new_hi = min(e, k - half + w)
            while hi_w < new_hi:
                total += angle[hi_w]
                hi_w += 1
            while lo_w < new_lo:
                total -= angle[lo_w]
                lo_w += 1
            x = total / (hi_w - lo_w)
            if k == a:
                lo = x
                hi = x
            elif max(hi, x) - min(lo, x) > tol:
                if write:
                    out_s[m] = a
                    out_e[m] = k
                m += 1
                a = k
                lo = x
                hi = x
            else:
                lo = min(lo, x)
                hi = max(hi, x)
        if write:
            out_s[m] = a
            out_e[m] = e
        m += 1
    return m


def _flat_runs(
    angle: FloatArray, starts: IntArray, ends: IntArray, tol: float, w: int
) -> tuple[IntArray, IntArray]:
    """The runs [starts[i], ends[i]) cut into pieces over each of which the angle's centred
    mean over ``w`` samples (its window clipped to the run: the motion beside a run does not
    enter) spans at most ``tol``: greedily from each run's start, a piece ends before the
    first sample that would widen its span beyond ``tol``."""
    empty = np.zeros(0, dtype=np.int64)
    m = _flat_cuts(angle, starts, ends, tol, w, empty, empty)
    out_s = np.empty(m, dtype=np.int64)
    out_e = np.empty(m, dtype=np.int64)
    _flat_cuts(angle, starts, ends, tol, w, out_s, out_e)
    return out_s, out_e


def _runs(mask: BoolArray) -> tuple[IntArray, IntArray]:
    """[start, end) of the runs of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def _moving_mean(x: FloatArray, w: int) -> FloatArray:
    """Centred mean over w samples (over what there is at the ends)."""
    n = x.size
    c = np.concatenate([[0.0], np.cumsum(x)])
    half = w // 2
    out = np.empty(n)
    if n >= w:  # k in [half, n - w + half]: the window [k - half, k - half + w)
        np.subtract(c[w:], c[: n + 1 - w], out=out[half : n - w + half + 1])
        out[half : n - w + half + 1] /= w
    for k in (*range(min(half, n)), *range(max(n - w + half + 1, half), n)):
        lo, hi = max(k - half, 0), min(k - half + w, n)
        out[k] = (c[hi] - c[lo]) / (hi - lo)
    return out


@dataclass(frozen=True)
class _Rest:
    a: int
    b: int
    kind: str  # "drive off" or "still"
    ratio: float  # duration over the threshold it passed


@dataclass(frozen=True)
class RestThresholds:
    """What the rest rules derived from one log (SI units): the longest pause of the motion
    ``pause_s``, the thresholds ``t_rest_s`` and ``t_long_s``, the current's noise as torque
    ``torque_noise_nm`` (km*sigma) and the encoder ``quantum_rad``."""

    pause_s: float
    t_rest_s: float
    t_long_s: float
    torque_noise_nm: float
    quantum_rad: float


def _join_close(s: IntArray, e: IntArray, still: BoolArray, gap: int) -> tuple[IntArray, IntArray]:
    """Join runs separated by at most ``gap`` samples that are all still."""
    if s.size < 2:
        return s, e
    csum = np.concatenate([[0], np.cumsum(~still)])
    gaps = s[1:] - e[:-1]
    join = (gaps <= gap) & (csum[s[1:]] - csum[e[:-1]] == 0)
    first = np.concatenate([[True], ~join])
    last = np.concatenate([~join, [True]])
    return s[first], e[last]


def _extend(
    s: IntArray, e: IntArray, still: BoolArray, quiet: BoolArray, reach: int
) -> tuple[IntArray, IntArray]:
    """Extend each run by at most ``reach`` samples over samples both still and quiet."""
    ok = still & quiet
    n = ok.size
    s2, e2 = s.copy(), e.copy()
    for i in range(s.size):
        a, b = int(s[i]), int(e[i])
        lo = max(0, a - reach, int(e[i - 1]) if i else 0)
        while a > lo and ok[a - 1]:
            a -= 1
        hi = min(n, b + reach, int(s[i + 1]) if i + 1 < s.size else n)
        while b < hi and ok[b]:
            b += 1
        s2[i], e2[i] = a, b
    return s2, e2


def _held_part(x: FloatArray, sigma: float, z: float) -> int:
    """Length of the head of x held at a nonzero mean before the rest of it is zero-mean.

    The split m maximises S_m^2/m (S_m the sum of x[:m]): the least-squares fit of a free
    mean over x[:m] and zero after it. Returned when that mean stands z sigma/sqrt(m) off
    zero, else 0 (no holding current to see: the whole of x is quiet)."""
    if x.size == 0:
        return 0
    csum = np.cumsum(x)
    m = np.arange(1, x.size + 1)
    stat = csum * csum / m
    best = int(np.argmax(stat))
    return best + 1 if stat[best] > (z * sigma) ** 2 else 0


def _noise(abs_diff: FloatArray, pairs: BoolArray, floor: float) -> float:
    """White-noise std from the MAD of first differences over ``pairs`` (all of them when
    fewer than 20), at least ``floor``."""
    sel = abs_diff[pairs] if pairs.sum() >= 20 else abs_diff
    mad = float(np.median(sel)) if sel.size else 0.0
    return max(mad * _MAD_TO_STD / math.sqrt(2.0), floor)


def _find_rests(
    angle: FloatArray, torque: FloatArray, fs: float, q: float, opts: SplitOptions
) -> tuple[list[_Rest], RestThresholds]:
    """The rest periods of the log (module docstring, rest periods 1-4)."""
    n = angle.size
    scale = max(float(np.max(np.abs(angle))), 1.0)
    tol = opts.still_quanta * q * (1.0 + 1e-9) + 1e-15 * scale
    min_len = max(2, round(opts.min_still_s * fs))
    still = _still_mask(angle, tol, min_len)
    # a still run is flat as a whole: a slow creep is still window by window (2 quanta in
    # min_still_s) but moves; its runs are cut where the angle's mean over min_still_s
    # (within the run) leaves a band of tol (module docstring, rest periods 1)
    s_st, e_st = _flat_runs(angle, *_runs(still), tol, min_len)
    # the current's noise where the axis is still (drive off, or a held stop)
    dt = np.abs(np.diff(torque))
    floor_sigma = encoder_quantum(torque) / math.sqrt(12.0)
    w = max(3, round(opts.current_window_s * fs))
    sigma = _noise(dt, still[1:] & still[:-1], floor_sigma)
    zero = np.abs(_moving_mean(torque, w)) <= opts.current_z * sigma / math.sqrt(w)
    # again over the still samples whose current is near zero: a position loop holding a stop
    # adds its own dither to the noise, a drive that is off does not
    quiet_pairs = still[1:] & still[:-1] & zero[1:] & zero[:-1]
    if quiet_pairs.sum() >= w:
        sigma = _noise(dt, quiet_pairs, floor_sigma)
        zero = np.abs(_moving_mean(torque, w)) <= opts.current_z * sigma / math.sqrt(w)
    del dt
    s_off, e_off = _runs(still & zero)
    s_off, e_off = _join_close(s_off, e_off, still, w)
    quiet = np.abs(torque) <= opts.current_z * sigma
    s_off, e_off = _extend(s_off, e_off, still, quiet, w // 2)
    # the edges where the drive switches, also from a change in the current's mean within the
    # still run (a position loop may hold the stop before the brake engages with a small
    # current that the moving mean cannot tell from zero)
    run_of = np.searchsorted(s_st, s_off, side="right") - 1
    for i, r in enumerate(run_of):
        a, b = int(s_off[i]), int(e_off[i])
        lo = max(int(s_st[r]), int(e_off[i - 1]) if i and run_of[i - 1] == r else 0)
        hi = min(
            int(e_st[r]), int(s_off[i + 1]) if i + 1 < run_of.size and run_of[i + 1] == r else n
        )
        # both tests must see it quiet: the moving mean misses a small held current, the
        # mean-shift split puts the edge a third into a slow ramp of the current
        s_off[i] = max(a, lo + _held_part(torque[lo:b], sigma, opts.current_z))
        e_off[i] = min(b, hi - _held_part(torque[s_off[i] : hi][::-1], sigma, opts.current_z))
    keep = e_off > s_off
    s_off, e_off, run_of = s_off[keep], e_off[keep], run_of[keep]
    # longest drive-off stretch of each still run
    off_len = np.zeros(s_st.size, dtype=np.int64)
    np.maximum.at(off_len, run_of, e_off - s_off)
    dur = (e_st - s_st) / fs
    floor = opts.rest_floor_s
    pauses = np.sort(dur[off_len / fs < floor])
    P = 0.0
    below = pauses[pauses <= floor]
    if below.size:
        P = float(below[-1])
        while True:
            grow = pauses[(pauses > P) & (pauses <= opts.pause_margin * P)]
            if not grow.size:
                break
            P = float(grow[-1])
    t_rest = max(floor, opts.pause_margin * P)
    t_long = opts.long_still_factor * t_rest
    found: list[_Rest] = []
    long_off = np.zeros(s_st.size, dtype=bool)
    for r, a, b in zip(run_of, s_off, e_off, strict=True):
        if (b - a) / fs >= t_rest:
            found.append(_Rest(int(a), int(b), "drive off", (b - a) / fs / t_rest))
            long_off[r] = True
    for a, b, has_off in zip(s_st, e_st, long_off, strict=True):
        if (b - a) / fs >= t_long and not has_off:
            found.append(_Rest(int(a), int(b), "still", (b - a) / fs / t_long))
    found.sort(key=lambda r: r.a)
    # a stretch between rests (or before the first, after the last) with too little motion
    # belongs to the rest
    min_motion = opts.min_motion_s * fs
    cmove = np.concatenate([[0], np.cumsum(~still)])
    rests: list[_Rest] = []
    for r in found:
        start = rests[-1].b if rests else 0
        if rests and cmove[r.a] - cmove[start] < min_motion:
            m = rests[-1]
            kind = m.kind if m.kind == r.kind else "drive off, still"
            rests[-1] = _Rest(m.a, max(m.b, r.b), kind, max(m.ratio, r.ratio))
        else:
            rests.append(r)
    if rests and cmove[rests[0].a] < min_motion:
        m = rests[0]
        rests[0] = _Rest(0, m.b, m.kind, m.ratio)
    if rests and cmove[n] - cmove[rests[-1].b] < min_motion:
        m = rests[-1]
        rests[-1] = _Rest(m.a, n, m.kind, m.ratio)
    return rests, RestThresholds(P, t_rest, t_long, sigma, q)
