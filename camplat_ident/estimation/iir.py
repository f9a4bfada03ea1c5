"""Low-pass IIR filters in second-order sections: the Butterworth and Chebyshev I designs and
the transposed direct form II recursion, as ``scipy.signal``'s butter, cheby1, sosfilt and
sosfilt_zi compute them.

The designs are the textbook analog prototype (Butterworth's poles on the unit circle,
Chebyshev's on an ellipse), pre-warped and mapped by the bilinear transform; each conjugate
pair of poles gets the double zero at z = -1, a real pole (odd order) the single one, the
sections run from the poles farthest from the unit circle to the nearest, and the gain sits in
the first. The analysis does not import ``scipy.signal``, whose import costs every analysing
process time and memory (docs/speed.md); tests/test_iir.py compares every function with
scipy's.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit

FloatArray = NDArray[np.float64]


def _lowpass_sos(poles: NDArray[np.complex128], gain: float, wn: float) -> FloatArray:
    """Sections of the digital low-pass whose analog prototype (cut-off 1 rad/s) has
    ``poles`` and gain ``gain``, at the normalised cut-off ``wn`` (1: Nyquist)."""
    if not 0.0 < wn < 1.0:
        msg = f"the cut-off must lie strictly between 0 and the Nyquist frequency, got {wn!r}"
        raise ValueError(msg)
    warped = 4.0 * math.tan(math.pi * wn / 2.0)  # the analog cut-off, pre-warped (fs = 2)
    p = warped * poles
    k = gain * warped**p.size
    z_digital = (4.0 + p) / (4.0 - p)  # the bilinear transform at fs = 2
    k *= float(np.real(1.0 / np.prod(4.0 - p)))
    pairs = sorted(
        (q for q in z_digital if q.imag > 0.0), key=lambda q: abs(1.0 - abs(q)), reverse=True
    )
    real = [float(q.real) for q in z_digital if q.imag == 0.0]
    # a pair q, q* with the double zero: (1 + 2/z + 1/z^2) / (1 - 2 Re q / z + |q|^2 / z^2)
    sections = [
        [1.0, 2.0, 1.0, 1.0, -2.0 * q.real, q.real * q.real + q.imag * q.imag] for q in pairs
    ]
    if real:  # odd order: one real pole with one zero at -1, placed as its distance says
        section = [1.0, 1.0, 0.0, 1.0, -real[0], 0.0]
        at = sum(abs(1.0 - abs(q)) > abs(1.0 - abs(real[0])) for q in pairs)
        sections.insert(at, section)
    sos = np.array(sections, dtype=np.float64)
    sos[0, :3] *= k
    return sos


def butter_sos(order: int, cutoff_hz: float, fs: float) -> FloatArray:
    """The Butterworth low-pass of ``order`` at ``cutoff_hz`` for the sample rate ``fs``:
    ``scipy.signal.butter(order, cutoff_hz, fs=fs, output="sos")``'s sections for an even
    order, its filter (the zeros paired otherwise) for an odd one."""
    if order < 1:
        msg = f"the filter order must be at least 1, got {order!r}"
        raise ValueError(msg)
    m = np.arange(-order + 1, order, 2)
    poles = -np.exp(1j * np.pi * m / (2 * order))
    return _lowpass_sos(poles, 1.0, 2.0 * cutoff_hz / fs)


def cheby1_sos(order: int, ripple_db: float, wn: float) -> FloatArray:
    """``scipy.signal.cheby1(order, ripple_db, wn, output="sos")``: the Chebyshev type I
    low-pass with ``ripple_db`` of pass-band ripple at the normalised cut-off ``wn``."""
    eps = math.sqrt(10.0 ** (0.1 * ripple_db) - 1.0)
    mu = math.asinh(1.0 / eps) / order
    theta = np.pi * np.arange(-order + 1, order, 2) / (2 * order)
    poles = -np.sinh(mu + 1j * theta)
    gain = float(np.real(np.prod(-poles)))
    if order % 2 == 0:  # the pass band's ripple below 1 at DC
        gain /= math.sqrt(1.0 + eps * eps)
    return _lowpass_sos(poles, gain, wn)


def sosfilt_zi(sos: FloatArray) -> FloatArray:
    """The sections' states in steady state for a unit constant input
    (``scipy.signal.sosfilt_zi``): each section's, times the gain of those before it."""
    zi = np.empty((sos.shape[0], 2))
    scale = 1.0
    for s in range(sos.shape[0]):
        b, a = sos[s, :3], sos[s, 3:]
        # (I - A') zi = b[1:] - a[1:] b0, A the companion matrix of a
        system = np.array([[1.0 + a[1], -1.0], [a[2], 1.0]])
        zi[s] = scale * np.linalg.solve(system, b[1:] - a[1:] * b[0])
        scale *= b.sum() / a.sum()
    return zi


_IDENTITY = np.array([[1.0, 0.0, 0.0, 1.0, 0.0, 0.0]])  # a section that passes its input


@jit
def _sosfilt(sos: FloatArray, x: FloatArray, z: FloatArray, y: FloatArray) -> None:
    """y = the sections (an even number) applied to x in transposed direct form II, the state
    z carried: scipy's operations in scipy's order, two sections at a time over the signal
    with their states in locals (a state kept in memory makes every sample wait for the
    store of the one before, docs/speed.md)."""
    src = x
    for s in range(0, sos.shape[0], 2):
        b0, b1, b2, a1, a2 = sos[s, 0], sos[s, 1], sos[s, 2], sos[s, 4], sos[s, 5]
        c0, c1, c2, d1, d2 = (
            sos[s + 1, 0],
            sos[s + 1, 1],
            sos[s + 1, 2],
            sos[s + 1, 4],
            sos[s + 1, 5],
        )
        z0, z1, w0, w1 = z[s, 0], z[s, 1], z[s + 1, 0], z[s + 1, 1]
        for k in range(src.shape[0]):
            v = src[k]
            mid = b0 * v + z0
            z0 = b1 * v - a1 * mid + z1
            z1 = b2 * v - a2 * mid
            out = c0 * mid + w0
            w0 = c1 * mid - d1 * out + w1
            w1 = c2 * mid - d2 * out
            y[k] = out
        z[s, 0], z[s, 1], z[s + 1, 0], z[s + 1, 1] = z0, z1, w0, w1
        src = y


def sosfilt(
    sos: FloatArray, x: FloatArray, zi: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """``scipy.signal.sosfilt(sos, x, zi=zi)`` for a 1-D ``x``: the filtered signal and the
    final state (zero initial state without ``zi``); the same numbers."""
    n = sos.shape[0]
    sos = np.ascontiguousarray(sos, dtype=np.float64)
    z = np.zeros((n, 2)) if zi is None else np.array(zi, dtype=np.float64)
    if n % 2:  # the last section paired with the identity (its output exactly its input)
        sos = np.vstack((sos, _IDENTITY))
        z = np.vstack((z, np.zeros((1, 2))))
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.empty_like(x)
    _sosfilt(sos, x, z, y)
    return y, z[:n]


def hann(n: int) -> FloatArray:
    """``scipy.signal.get_window("hann", n)``: the periodic Hann window (Welch's)."""
    return np.asarray((0.5 + 0.5 * np.cos(np.linspace(-np.pi, np.pi, n + 1)))[:-1])
