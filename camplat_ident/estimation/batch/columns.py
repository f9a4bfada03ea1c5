"""Steps 2-4: the columns a fit reads, without copies of a long log.

The zero-phase filtered angle and torque (the current delayed as the fit times it), the
velocity's signs through the sign filter, the masks (rest, reversals, invalid and saturated
samples, the ends), the thinning of a long log to one block in k, and the bound on the speed
the filtered angle cannot see (unseen reversals). sgn(v), g and sin(phi) are filtered block by
block and kept at the fitted samples only, the whole signal's filtfilt to the bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.estimation.batch.options import (
    FIT_BLOCK,
    MIN_FITTED,
    N_P,
    BatchOptions,
    BoolArray,
    FloatArray,
)
from camplat_ident.estimation.iir import butter_sos, sosfilt, sosfilt_zi
from camplat_ident.estimation.signals import FILTER_BLOCK, filtfilt_bounded, velocity_at


@jit
def _fill_gaps(x: FloatArray, out: FloatArray) -> None:
    """out = fit.fill_nan(x): non-finite samples linearly interpolated between the finite
    neighbours (np.interp's arithmetic), held at the ends; zeros when none is finite."""
    n = x.shape[0]
    prev = -1
    k = 0
    while k < n:
        if math.isfinite(x[k]):
            out[k] = x[k]
            prev = k
            k += 1
            continue
        nxt = k
        while nxt < n and not math.isfinite(x[nxt]):
            nxt += 1
        if prev < 0 or nxt == n:
            held = 0.0 if prev < 0 and nxt == n else (x[nxt] if prev < 0 else x[prev])
            for j in range(k, nxt):
                out[j] = held
        else:
            x0 = float(prev)
            x1 = float(nxt)
            y0 = x[prev]
            y1 = x[nxt]
            slope = (y1 - y0) / (x1 - x0)
            for j in range(k, nxt):
                r = slope * (float(j) - x0) + y0
                if math.isnan(r):
                    r = slope * (float(j) - x1) + y1
                    if math.isnan(r) and y0 == y1:
                        r = y0
                out[j] = r
        k = nxt


@jit
def _valid_samples(
    angle: FloatArray, current: FloatArray, saturation: float, out: BoolArray
) -> int:
    """out[k]: angle and current finite and |current| below ``saturation``. Returns the count
    of samples with both finite (saturated or not)."""
    count = 0
    for k in range(angle.shape[0]):
        c = current[k]
        both = math.isfinite(angle[k]) and math.isfinite(c)
        count += both
        out[k] = both and abs(c) < saturation
    return count


@jit
def _hold(cur: FloatArray) -> None:
    """cur[k] = (cur[k-1] + cur[k]) / 2 for k >= 1, in place."""
    for k in range(cur.shape[0] - 1, 0, -1):
        cur[k] = (cur[k] + cur[k - 1]) * 0.5


@jit
def _delay(cur: FloatArray, delay: float) -> None:
    """cur[k] = the current ``delay`` samples earlier (>= 0), linearly interpolated: with
    delay = m + f (m whole, 0 <= f < 1), (1 - f) cur[k - m] + f cur[k - m - 1], indices
    clipped at 0; in place."""
    m = math.floor(delay)
    f = delay - m
    for k in range(cur.shape[0] - 1, -1, -1):
        a = max(k - m, 0)
        b = max(k - m - 1, 0)
        cur[k] = (1.0 - f) * cur[a] + f * cur[b]


@jit
def _is_moving(phi: FloatArray, valid: BoolArray, k: int, h: float, rest: float) -> bool:
    v = velocity_at(phi, k, h) if phi.shape[0] > 1 else 0.0
    return abs(v) > rest and valid[k]


@jit
def _mask(
    phi: FloatArray, valid: BoolArray, h: float, rest: float, margin: int, edge: int, use: BoolArray
) -> int:
    """use[k]: more than ``margin`` samples from the nearest sample at rest or not valid, and
    ``edge`` samples or more from the ends (package docstring, step 4). Returns the count."""
    n = phi.shape[0]
    big = 1 << 30
    d = big
    for k in range(n):
        d = min(d + 1, big) if _is_moving(phi, valid, k, h, rest) else 0
        use[k] = d > margin
    d = big
    count = 0
    for k in range(n - 1, -1, -1):
        d = min(d + 1, big) if _is_moving(phi, valid, k, h, rest) else 0
        u = use[k] and d > margin and edge <= k < n - edge
        use[k] = u
        count += u
    return count


@jit
def _velocity_signs(phi: FloatArray, h: float, out: NDArray[np.int8]) -> None:
    """out[k] = np.sign(np.gradient(phi, h))[k] (0 where it is not finite)."""
    for k in range(out.shape[0]):
        v = velocity_at(phi, k, h)
        out[k] = 1 if v > 0 else (-1 if v < 0 else 0)


def sign_filter(cutoff_hz: float, sample_time_s: float, bandwidth: float) -> FloatArray:
    """The low-pass the velocity's sign is taken through (package docstring, step 3): two
    first-order Butterworth sections at min(bandwidth * cutoff, 0.45 / T), applied forward and
    backward; its impulse response is positive."""
    fs = 1.0 / sample_time_s
    corner = min(bandwidth * cutoff_hz, 0.45 * fs)
    first = butter_sos(1, corner, fs)
    return np.vstack([first, first])


def motion_signs(
    phi: FloatArray, sos: FloatArray, T: float, scratch: FloatArray | None = None
) -> NDArray[np.int8]:
    """sgn(v) of ``phi`` (finite) through the sign filter ``sos`` (:func:`sign_filter`), one
    byte a sample; ``scratch``: an array of len(phi) float64 it may overwrite."""
    smooth = filtfilt_bounded(sos, phi, out=scratch)
    out = np.empty(phi.size, dtype=np.int8)
    _velocity_signs(smooth, T, out)
    return out


@jit
def _gather(use: BoolArray, a: int, values: FloatArray, out: FloatArray, rank: int) -> None:
    """out[rank + i] = values[j] for the i-th j with use[a + j]."""
    for j in range(values.shape[0]):
        if use[a + j]:
            out[rank] = values[j]
            rank += 1


@jit
def _ranks(use: BoolArray, starts: NDArray[np.int64]) -> NDArray[np.int64]:
    """Number of ``use`` samples before each of ``starts`` (ascending)."""
    out = np.empty(starts.shape[0], dtype=np.int64)
    r = 0
    k = 0
    for i in range(starts.shape[0]):
        while k < starts[i]:
            r += use[k]
            k += 1
        out[i] = r
    return out


def _filtfilt_at(
    sos: FloatArray,
    n: int,
    source: Callable[[int, int], FloatArray],
    use: BoolArray,
    out: FloatArray,
) -> None:
    """out[r] = filtfilt_bounded(sos, x)[k] for the r-th k with use[k], where
    x[a:b] = source(a, b): the same recursion block by block, without x or its filtered
    copy. The forward pass runs twice (its state saved at each block's start), the
    backward pass once from the end."""
    ntaps = 2 * sos.shape[0] + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    edge = 3 * ntaps
    if n <= edge + 1:
        _gather(use, 0, filtfilt_bounded(sos, source(0, n)), out, 0)
        return
    zi = sosfilt_zi(sos)
    x = source(0, edge + 1)
    left = 2 * x[0] - x[edge:0:-1]
    _, z = sosfilt(sos, left, zi=zi * left[0])
    starts = np.arange(0, n, FILTER_BLOCK, dtype=np.int64)
    states = []
    for first in starts.tolist():
        states.append(z)
        _, z = sosfilt(sos, source(first, min(first + FILTER_BLOCK, n)), zi=z)
    x = source(n - edge - 1, n)
    right = 2 * x[-1] - x[-2::-1]
    tail, z = sosfilt(sos, right, zi=z)
    _, z = sosfilt(sos, tail[::-1], zi=zi * tail[-1])
    ranks = _ranks(use, starts)
    for i in range(starts.size - 1, -1, -1):
        first = int(starts[i])
        forward, _ = sosfilt(sos, source(first, min(first + FILTER_BLOCK, n)), zi=states[i])
        back, z = sosfilt(sos, forward[::-1], zi=z)
        _gather(use, first, back[::-1], out, int(ranks[i]))


def _margins(cutoff_hz: float, T: float, options: BatchOptions) -> tuple[int, int]:
    """Samples left out around rest and at the segment's ends (package docstring, step 4)."""
    margin = max(3, math.ceil(options.reversal_margin_periods / (cutoff_hz * T)))
    edge = max(5, math.ceil(2.0 / (cutoff_hz * T)))
    return margin, edge


@dataclass(frozen=True)
class _Fit:
    """What a fit reads: the filtered angle (its differences give acceleration and velocity)
    and torque km*I_f, the samples fitted (``use``) and, at those samples only, in order, the
    filtered sgn(v) and offset columns (``g`` empty: 1; ``gs``, sin(phi), empty unless
    harmonic)."""

    phi: FloatArray
    y: FloatArray
    use: BoolArray
    n_use: int
    sgn: FloatArray
    g: FloatArray
    offset_cos: bool
    T: float
    gs: FloatArray = field(default_factory=lambda: np.zeros(0))
    harmonic: bool = False

    @property
    def n_p(self) -> int:
        """Columns of W: 5 for the harmonic offset model, else 4."""
        return N_P + 1 if self.harmonic else N_P


def _filter_angle(
    phi: FloatArray,
    valid: BoolArray,
    sos: FloatArray,
    offset_cos: bool,
    T: float,
    cutoff: float,
    rest: float,
    opts: BatchOptions,
    motion: NDArray[np.int8],
    harmonic: bool = False,
) -> tuple[FloatArray, BoolArray, int, FloatArray, FloatArray, FloatArray, tuple[int, int]] | None:
    """The angle through the zero-phase low-pass (``phi`` is overwritten), the samples that
    enter the fit and, at those only, in order, sgn(v) (``motion``, :func:`motion_signs`), g
    and (``harmonic``) sin of the filtered angle through the same low-pass, and the count of
    samples that could enter it with the k of the blocks kept (:func:`_thinned`; 1: all):
    (phi_f, use, n_use, sgn, g, gs, (n_usable, k)), or None when too few can be fitted."""
    phi = filtfilt_bounded(sos, phi, out=phi)
    n = phi.size
    margin, edge = _margins(cutoff, T, opts)
    use = np.empty(n, dtype=np.bool_)
    n_usable = n_use = _mask(phi, valid, T, rest, margin, edge, use)
    if n_use < MIN_FITTED:
        return None
    every = 1
    if opts.fit_samples is not None and n_use > opts.fit_samples:
        n_use, every = _thinned(use, n_use, opts.fit_samples)
    buf = np.empty(FILTER_BLOCK)

    def signs(a: int, b: int) -> FloatArray:
        out = buf[: b - a]
        out[:] = motion[a:b]
        return out

    def cosines(a: int, b: int) -> FloatArray:
        return np.cos(phi[a:b], out=buf[: b - a])

    def sines(a: int, b: int) -> FloatArray:
        return np.sin(phi[a:b], out=buf[: b - a])

    sgn = np.empty(n_use)
    _filtfilt_at(sos, n, signs, use, sgn)
    g = np.zeros(0)
    if offset_cos:
        g = np.empty(n_use)
        _filtfilt_at(sos, n, cosines, use, g)
    gs = np.zeros(0)
    if harmonic:
        gs = np.empty(n_use)
        _filtfilt_at(sos, n, sines, use, gs)
    return phi, use, n_use, sgn, g, gs, (n_usable, every)


def _thinned(use: BoolArray, n_use: int, at_most: int) -> tuple[int, int]:
    """``use`` kept at the samples of one block of ``FIT_BLOCK`` in each run of k blocks of
    the ``n_use`` it marks (by their rank among them: where the axis rests does not matter),
    k the least from n_use / at_most (rounded up) on that leaves at most ``at_most``
    (>= FIT_BLOCK); in place. Returns the count left and k. The block's place in run g is
    floor(k frac(g (sqrt 5 - 1)/2)), a sequence that visits the places evenly: a fixed place
    would see a motion repeating every k blocks at one phase only (a test cycle of k *
    FIT_BLOCK samples, say)."""
    n_blocks = -(-n_use // FIT_BLOCK)
    sizes = [min(FIT_BLOCK, n_use - j * FIT_BLOCK) for j in range(n_blocks)]

    def kept_blocks(k: int) -> list[int]:
        places = (g * k + int(k * ((g * _GOLDEN) % 1.0)) for g in range(-(-n_blocks // k)))
        return [j for j in places if j < n_blocks]

    k = -(-n_use // at_most)
    while (kept := sum(sizes[j] for j in kept_blocks(k))) > at_most:  # at last k = n_blocks
        k += 1
    keep = np.zeros(n_blocks, dtype=np.bool_)
    keep[kept_blocks(k)] = True
    rank = 0
    for a in range(0, use.size, FILTER_BLOCK):
        piece = use[a : a + FILTER_BLOCK]
        at = np.flatnonzero(piece)
        piece[at[~keep[(rank + np.arange(at.size)) // FIT_BLOCK]]] = False
        rank += at.size
    return kept, k


_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


def _unseen_speed(cur: FloatArray, sos: FloatArray, T: float, margin: int) -> NDArray[np.float32]:
    """u_k (A s): the largest |x - LP x| within ``margin`` samples of k, where x is the
    integral of the current ``cur`` (gap-filled, amperes) and LP the fit's low-pass; km u_k / J
    is the largest speed the filtered angle does not see there (package docstring, step 4)."""
    from scipy.ndimage import maximum_filter1d

    # about the mean: the integral of a current with a constant part grows with t, and the
    # low-pass's odd padding keeps a linear trend, so only rounding changes (and less of it)
    x = np.cumsum(cur - float(np.mean(cur)))
    x *= T
    x -= filtfilt_bounded(sos, x)
    np.abs(x, out=x)
    # block by block with the window's overlap (the whole signal's maximum filter to the bit;
    # on the whole, scipy's line buffers cost two float64 copies of a long log)
    out = np.empty(x.size, dtype=np.float32)
    for a in range(0, x.size, FILTER_BLOCK):
        b = min(a + FILTER_BLOCK, x.size)
        lo, hi = max(0, a - margin), min(x.size, b + margin)
        out[a:b] = maximum_filter1d(x[lo:hi], 2 * margin + 1)[a - lo : b - lo]
    return out


@jit
def _seen_reversals(
    phi: FloatArray,
    use: BoolArray,
    unseen: NDArray[np.float32],
    h: float,
    scale: float,
    out: BoolArray,
) -> int:
    """out[k] = use[k] and |v_k| > scale * unseen[k], v the central difference of the filtered
    angle ``phi``. Returns the count."""
    count = 0
    for k in range(phi.shape[0]):
        u = use[k] and abs(velocity_at(phi, k, h)) > scale * unseen[k]
        out[k] = u
        count += u
    return count


def _filter_torque(cur: FloatArray, sos: FloatArray, km: float, delay: float) -> FloatArray:
    """km times the current ``delay`` samples late through the same low-pass (``cur`` is
    overwritten)."""
    if delay == 0.5:
        # a current held over [k, k+1) and the central second difference at k: the torque
        # the difference sees is (I_{k-1} + I_k)/2 (exact for the double integrator)
        _hold(cur)
    elif delay != 0.0:
        _delay(cur, delay)
    cur = filtfilt_bounded(sos, cur, out=cur)
    cur *= km
    return cur
