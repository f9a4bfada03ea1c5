"""Signal primitives of the offline fits: zero-phase filtering in bounded memory, the
differences of np.gradient (compiled, one sample at a time), NaN bridging, the free-run
simulation of the plant over windows and the reference's ramp phases.

The batch fit (:mod:`camplat_ident.estimation.batch`), the segmentation and the fit measures
(:mod:`camplat_ident.analysis.fit`) take their signals through these same functions, so that
each sees the numbers the others see.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.estimation.iir import sosfilt, sosfilt_zi
from camplat_ident.plant import plant_step

FloatArray = NDArray[np.float64]

FILTER_BLOCK = 1 << 16  # samples per sosfilt call in filtfilt_bounded
NO_RIPPLE = np.zeros(3)  # free_run_windows' ripple (a, b, n) when there is none
RAMP_RATE_RAD_S = (1e-3, 1.0)  # a reference moving between these rates is in a ramp phase;
# faster than the upper one it steps (the paper's experiment: 5 deg/s ramps, 15 deg steps)


def filtfilt_bounded(sos: FloatArray, x: FloatArray, out: FloatArray | None = None) -> FloatArray:
    """``scipy.signal.sosfiltfilt(sos, x)`` (odd padding, default length) in O(block) memory.

    scipy pads the whole signal and keeps three or four copies of it; here both passes run
    block by block with the filter state carried over (sosfilt with ``zi``), into ``out``
    (which may be ``x`` itself). Same recursion, same result (tests/test_fit.py).
    """
    x = np.asarray(x, dtype=np.float64)
    ntaps = 2 * sos.shape[0] + 1 - min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    edge = 3 * ntaps
    if x.ndim != 1 or x.size <= edge:
        msg = f"zero-phase filtering needs a 1-D signal of more than {edge} samples, got {x.shape}"
        raise ValueError(msg)  # (scipy's condition)
    y = np.empty_like(x) if out is None else out
    left = 2 * x[0] - x[edge:0:-1]
    right = 2 * x[-1] - x[-2 : -edge - 2 : -1]
    zi = sosfilt_zi(sos)
    _, z = sosfilt(sos, left, zi=zi * left[0])
    for a in range(0, x.size, FILTER_BLOCK):
        y[a : a + FILTER_BLOCK], z = sosfilt(sos, x[a : a + FILTER_BLOCK], zi=z)
    tail, z = sosfilt(sos, right, zi=z)
    _, z = sosfilt(sos, tail[::-1], zi=zi * tail[-1])
    for b in range(x.size, 0, -FILTER_BLOCK):
        a = max(0, b - FILTER_BLOCK)
        back, z = sosfilt(sos, y[a:b][::-1], zi=z)
        y[a:b] = back[::-1]
    return y


@jit
def velocity_at(phi: FloatArray, k: int, h: float) -> float:
    """np.gradient(phi, h)[k] (central, one-sided at the ends; len(phi) >= 2)."""
    n = phi.shape[0]
    if k == 0:
        return float(phi[1] - phi[0]) / h
    if k == n - 1:
        return float(phi[n - 1] - phi[n - 2]) / h
    return float(phi[k + 1] - phi[k - 1]) / (2.0 * h)


@jit
def acceleration_at(phi: FloatArray, k: int, h: float) -> float:
    """np.gradient(np.gradient(phi, h), h)[k] (len(phi) >= 2)."""
    n = phi.shape[0]
    if k == 0:
        # np.int64, not literals: velocity_at compiles once, not once more per constant
        zero: int = np.int64(0)  # type: ignore[assignment]
        return (velocity_at(phi, zero + 1, h) - velocity_at(phi, zero, h)) / h
    if k == n - 1:
        return (velocity_at(phi, n - 1, h) - velocity_at(phi, n - 2, h)) / h
    return (velocity_at(phi, k + 1, h) - velocity_at(phi, k - 1, h)) / (2.0 * h)


@jit
def velocities(phi: FloatArray, index: NDArray[np.int64], h: float) -> FloatArray:
    """velocity_at for each sample of ``index``."""
    out = np.empty(index.shape[0])
    for i in range(index.shape[0]):
        out[i] = velocity_at(phi, index[i], h)
    return out


def gradient(f: FloatArray, h: float) -> FloatArray:
    """``np.gradient(f, h)`` (central differences, one-sided at the ends), the same numbers
    without its full-length temporary."""
    if f.size < 2:
        return np.gradient(f, h) if f.size else np.empty(0)
    out = np.empty_like(f)
    np.subtract(f[2:], f[:-2], out=out[1:-1])
    out[1:-1] /= 2.0 * h
    out[0] = (f[1] - f[0]) / h
    out[-1] = (f[-1] - f[-2]) / h
    return out


def fill_nan(x: FloatArray, copy: bool = False) -> FloatArray:
    """NaNs interpolated linearly; ``x`` itself when it has none, unless ``copy``."""
    x = np.asarray(x, dtype=np.float64)
    bad = ~np.isfinite(x)
    if not bad.any():
        return x.copy() if copy else x
    x = x.copy()
    if bad.all():
        return np.zeros_like(x)
    idx = np.arange(x.size)
    x[bad] = np.interp(idx[bad], idx[~bad], x[~bad])
    return x


@jit
def free_run_windows(
    p: FloatArray,
    km: float,
    T: float,
    offset_cos: bool,
    phi0: FloatArray,
    v0: FloatArray,
    starts: NDArray[np.int64],
    length: int,
    current: FloatArray,
    out: FloatArray,
    ripple: FloatArray,
) -> None:
    """The plant (5) with stiction (:func:`camplat_ident.plant.plant_step`) simulated from
    (``phi0[w]``, ``v0[w]``) over ``length`` samples from ``starts[w]``, driven by
    ``current``, into ``out[w]``; ``ripple`` = (a, b, n) adds the torque a sin(n phi) +
    b cos(n phi) (:data:`NO_RIPPLE`: none).

    One exact step a sample: the current is held, as the log's is, and the torques that
    depend on the angle (the offset, the ripple) are held at their values at the step's
    predicted midpoint phi + v T/2: second order in T, so closer to the continuous plant than
    substeps held at their starts (docs/accuracy.md)."""
    tau_v = p[4] if p.shape[0] > 4 else 0.0  # the harmonic offset model's sin(phi) term
    # a position ripple a sin(n phi) + b cos(n phi), ripple = (a, b, n); (0, 0, 0): none
    ra, rb, rn = ripple[0], ripple[1], ripple[2]
    rippled = ra != 0.0 or rb != 0.0
    # plant_step's offset off (held above); np.bool_, not a literal: it compiles once
    flat: bool = np.bool_(False)  # type: ignore[assignment]
    for w in range(starts.shape[0]):
        phi = phi0[w]
        v = v0[w]
        k0 = starts[w]
        for k in range(length):
            out[w, k] = phi
            mid = phi + 0.5 * T * v
            held = p[3] * (math.cos(mid) if offset_cos else 1.0)
            if tau_v != 0.0:
                held += tau_v * math.sin(mid)
            if rippled:
                held += ra * math.sin(rn * mid) + rb * math.cos(rn * mid)
            phi, v, _tau = plant_step(
                phi, v, km * current[k0 + k] - held, p[0], p[1], p[2], 0.0, 0.0, flat, 0.0, 1.0, T
            )


def ramp_phases(reference: FloatArray | None, sample_time_s: float) -> NDArray[np.bool_] | None:
    """Ramp-phase mask from the reference: RAMP_RATE_RAD_S[0] < |phi_ref_dot| < [1]."""
    if reference is None or not np.isfinite(reference).any():
        return None
    rate = gradient(reference, sample_time_s)
    np.abs(rate, out=rate)
    low, high = RAMP_RATE_RAD_S
    return (rate > low) & (rate < high)
