"""Step 1: the cut-off from the angle's Welch spectrum and its noise floor.

The cut-off is where the smoothed spectrum sinks to ``snr`` times the floor (never below the
encoder's quantisation noise): it follows the motion's bandwidth and the sensor. A long log's
spectrum is taken from whole segments spread over it, a few segments at a time.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.estimation.batch.columns import _fill_gaps
from camplat_ident.estimation.batch.options import (
    PSD_MAX_SAMPLES,
    PSD_SEGMENT,
    SMOOTH_BINS,
    BatchOptions,
    FloatArray,
)
from camplat_ident.estimation.iir import hann


@jit
def _positive_steps(angle: FloatArray, out: FloatArray) -> int:
    """out[:m] = the nonzero |differences| between consecutive finite samples; returns m."""
    m = 0
    have = False
    prev = 0.0
    for k in range(angle.shape[0]):
        x = angle[k]
        if not math.isfinite(x):
            continue
        if have:
            s = abs(x - prev)
            if s > 0:
                out[m] = s
                m += 1
        prev = x
        have = True
    return m


def encoder_quantum(angle: FloatArray, scratch: FloatArray | None = None) -> float:
    """The encoder step: the typical smallest nonzero change between consecutive samples.

    ``scratch``: an array of at least len(angle) - 1 float64 it may overwrite (else one is
    allocated).
    """
    x = np.asarray(angle, dtype=np.float64)
    size = max(x.size - 1, 0)
    steps = np.empty(size) if scratch is None or scratch.size < size else scratch[:size]
    m = _positive_steps(x, steps)
    if m == 0:
        return 0.0
    steps = steps[:m]
    small = steps[steps <= np.percentile(steps, 5, overwrite_input=True)]
    return float(np.median(small))


@jit
def _detrended_frames(
    angle: FloatArray,
    pieces: NDArray[np.int64],
    seg: int,
    hop: int,
    first: int,
    t: FloatArray,
    win: FloatArray,
    out: FloatArray,
) -> None:
    """out[i] = the frame first + i of Welch's segments (start (first + i) * hop of x, x the
    ``pieces`` of ``seg`` samples of ``angle`` end to end, or ``angle`` itself when there are
    none), less its least-squares line (``t`` centred, sum t^2 = 1), times the window."""
    for i in range(out.shape[0]):
        p0 = (first + i) * hop
        row = out[i]
        for j in range(seg):
            p = p0 + j
            row[j] = angle[pieces[p // seg] + p % seg] if pieces.shape[0] else angle[p]
        m = 0.0
        for j in range(seg):
            m += row[j]
        m /= seg
        dm = 0.0  # one refinement: the mean to the last bits
        for j in range(seg):
            dm += row[j] - m
        m += dm / seg
        slope = 0.0
        for j in range(seg):
            slope += t[j] * (row[j] - m)
        for j in range(seg):
            row[j] = (row[j] - m - slope * t[j]) * win[j]


@jit
def _add_power(spec: NDArray[np.complex128], acc: FloatArray) -> None:
    """acc += sum over the rows of |spec|^2."""
    for i in range(spec.shape[0]):
        for j in range(spec.shape[1]):
            s = spec[i, j]
            acc[j] += s.real * s.real + s.imag * s.imag


def _welch(
    angle: FloatArray, fs: float, seg: int, max_samples: int
) -> tuple[FloatArray, FloatArray]:
    """``signal.welch(angle, fs, nperseg=seg, detrend="linear")`` (Hann window, half
    overlap), or for a log longer than ``max_samples``, of whole segments of ``seg`` samples
    evenly spread over it, each its own frame (``noverlap=0`` of them end to end: a frame
    that straddled two pieces would see the jump between them, whose broadband power raises
    the noise floor, and so the rest speed, until slow motion is taken for rest). A few
    segments at a time (scipy holds every segment's spectrum and detrends them one by one);
    the same estimate to rounding."""
    n = angle.size
    if n > max_samples:
        pieces = np.linspace(0, n - seg, max_samples // seg).astype(np.int64)
        total = pieces.size * seg
        noverlap = 0
    else:
        pieces = np.zeros(0, dtype=np.int64)
        total = n
        noverlap = seg // 2
    hop = seg - noverlap
    n_frames = (total - noverlap) // hop
    win = hann(seg)
    t = np.arange(seg, dtype=np.float64)
    t -= 0.5 * (seg - 1)
    t /= math.sqrt(float(t @ t))
    acc = np.zeros(seg // 2 + 1)
    frames = np.empty((max(1, min(n_frames, (1 << 17) // seg)), seg))
    for f0 in range(0, n_frames, frames.shape[0]):
        block = frames[: min(frames.shape[0], n_frames - f0)]
        _detrended_frames(angle, pieces, seg, hop, f0, t, win, block)
        _add_power(np.fft.rfft(block, axis=1), acc)
    pxx = acc / (n_frames * fs * float(win @ win))
    pxx[1 : None if seg % 2 else -1] *= 2.0  # one-sided
    f = np.asarray(np.fft.rfftfreq(seg, 1.0 / fs), dtype=np.float64)
    return f, pxx


def choose_cutoff(
    angle: FloatArray, sample_time_s: float, snr: float = 100.0, quantum: float | None = None
) -> tuple[float, float]:
    """Data-driven cut-off (Hz) and the angle's noise floor (one-sided PSD, unit^2/Hz).

    See the package docstring, step 1. ``angle`` must be finite.
    """
    fs = 1.0 / sample_time_s
    seg = int(min(PSD_SEGMENT, max(64, angle.size // 8)))
    x = np.asarray(angle, dtype=np.float64)
    # shorter than a segment: one segment of the whole signal, as scipy's welch shortens it
    f, pxx = _welch(x, fs, min(seg, x.size), PSD_MAX_SAMPLES)
    q = encoder_quantum(angle) if quantum is None else quantum
    floor_q = 2.0 * q * q / 12.0 / fs  # white quantisation noise, one-sided
    top = pxx[f >= 0.8 * f[-1]]
    floor = max(float(np.median(top)) if top.size else 0.0, floor_q)
    lo, hi = fs / 1000.0, fs / 5.0
    if not floor > 0:
        return hi, 0.0
    # geometric mean over a sixth of an octave (f/1.06 .. 1.06 f), so that one line (or a tone
    # of the quantisation of a constant-speed motion) does not decide, and over at least
    # 2 SMOOTH_BINS + 1 bins: on a short log's coarse grid a sixth of an octave at a few Hz is
    # two bins, and a dip between two lines of a periodic motion's spectrum ended the band
    logp = np.log(np.maximum(pxx, 1e-300))
    csum = np.concatenate([[0.0], np.cumsum(logp)])
    bins = np.arange(f.size)
    lo_i = np.minimum(np.searchsorted(f, f / 1.06, side="left"), np.maximum(bins - SMOOTH_BINS, 0))
    hi_i = np.maximum(
        np.searchsorted(f, f * 1.06, side="right"), np.minimum(bins + SMOOTH_BINS + 1, f.size)
    )
    smooth = np.exp((csum[hi_i] - csum[lo_i]) / np.maximum(hi_i - lo_i, 1))
    # the first frequency, above the spectrum's peak, where it sinks to snr times the floor
    start = int(np.argmax(smooth[1:])) + 1
    below = np.flatnonzero(smooth[start:] < snr * floor)
    f_cut = float(f[start + below[0]]) if below.size else float(f[-1])
    return float(min(max(f_cut, lo), hi)), floor


def _spectral_cutoff(
    angle: FloatArray,
    T: float,
    opts: BatchOptions,
    quantum: float | None,
    phi: FloatArray,
    scratch: FloatArray | None = None,
) -> tuple[float, float]:
    """:func:`choose_cutoff` of the gap-filled ``angle`` (into ``phi``) with the encoder
    quantum given, or the gap-filled angle's own where none is given or a sample is missing:
    the batch fit's spectral cut-off and noise floor (step 1)."""
    _fill_gaps(angle, phi)
    if quantum is None or not np.isfinite(angle).all():
        quantum = encoder_quantum(phi, scratch=scratch)
    return choose_cutoff(phi, T, opts.snr, quantum)
