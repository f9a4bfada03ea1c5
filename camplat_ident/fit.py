"""How well an identified model explains a log: torque residual and free-run simulation.

Both are computed offline on a segment, independently of the recursive estimator:

torque fit
    With the angle low-passed forward-backward (zero phase, the input filter's Butterworth),
    velocity and acceleration from central differences, the model torque
    J*phi_dd + d*phi_d + tau_c*sgn(phi_d) + tau_u*g(phi) is compared with km*I over the samples
    where the axis moves; the relative error ||tau_model - km*I|| / ||km*I|| is the measure
    the EMPS benchmark reports.
free run
    The identified plant (5) with stiction is simulated from the measured state at the start of
    each window (1 s by default) with the logged current, and its angle compared with the
    measured one.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from camplat_ident._jit import jit
from camplat_ident.plant import plant_step

FloatArray = NDArray[np.float64]


def smoothed_derivatives(
    angle: FloatArray, current: FloatArray, sample_time_s: float, cutoff_hz: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Zero-phase filtered angle, velocity, acceleration and current (NaNs bridged)."""
    fs = 1.0 / sample_time_s
    a = _fill_nan(angle)
    c = _fill_nan(current)
    cutoff = min(cutoff_hz, 0.45 * fs)
    sos = signal.butter(4, cutoff, fs=fs, output="sos")
    if a.size > 30:
        a = signal.sosfiltfilt(sos, a)
        c = signal.sosfiltfilt(sos, c)
    v = np.gradient(a, sample_time_s)
    acc = np.gradient(v, sample_time_s)
    return a, v, acc, c


def _fill_nan(x: FloatArray) -> FloatArray:
    x = np.asarray(x, dtype=np.float64).copy()
    bad = ~np.isfinite(x)
    if bad.all():
        return np.zeros_like(x)
    if bad.any():
        idx = np.arange(x.size)
        x[bad] = np.interp(idx[bad], idx[~bad], x[~bad])
    return x


def torque_fit(
    p: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    sample_time_s: float,
    offset_cos: bool,
    min_speed: float,
    cutoff_hz: float = 20.0,
    valid: NDArray[np.bool_] | None = None,
) -> dict[str, Any]:
    """Relative torque error and its RMS (N m) of the model p = (J, d, tau_c, tau_u)."""
    phi, v, acc, cur = smoothed_derivatives(angle, current, sample_time_s, cutoff_hz)
    g = np.cos(phi) if offset_cos else np.ones_like(phi)
    model = p[0] * acc + p[1] * v + p[2] * np.sign(v) + p[3] * g
    measured = km * cur
    use = np.abs(v) > min_speed
    if valid is not None:
        use &= valid
    use[:5] = False
    use[-5:] = False
    if use.sum() < 10:
        return {
            "relative_torque_error": math.nan,
            "torque_rms_error": math.nan,
            "n_samples": 0,
            "regressor_rms": [math.nan] * 4,
        }
    err = model[use] - measured[use]
    return {
        "relative_torque_error": float(np.linalg.norm(err) / np.linalg.norm(measured[use])),
        "torque_rms_error": float(np.sqrt(np.mean(err**2))),
        "n_samples": int(use.sum()),
        # RMS of each regressor (acceleration, velocity, sgn, offset term) where it was fitted
        "regressor_rms": [float(np.sqrt(np.mean(c[use] ** 2))) for c in (acc, v, np.sign(v), g)],
    }


@jit
def _free_run(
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
) -> None:
    substeps = 10
    h = T / substeps
    for w in range(starts.shape[0]):
        phi = phi0[w]
        v = v0[w]
        k0 = starts[w]
        for k in range(length):
            out[w, k] = phi
            u = current[k0 + k]
            for _ in range(substeps):
                phi, v, _tau = plant_step(
                    phi, v, km * u, p[0], p[1], p[2], p[3], offset_cos, 0.0, 1.0, h
                )


def free_run_fit(
    p: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    sample_time_s: float,
    offset_cos: bool,
    window_s: float = 1.0,
    cutoff_hz: float = 20.0,
) -> dict[str, float]:
    """RMS angle error of the identified plant simulated over windows from the measured state."""
    length = round(window_s / sample_time_s)
    n = angle.size
    if n < length + 2 or not np.isfinite(p).all() or p[0] <= 0:
        return {
            "free_run_rms_error": math.nan,
            "free_run_relative_error": math.nan,
            "window_s": window_s,
            "n_windows": 0,
        }
    phi_s, v_s, _, _ = smoothed_derivatives(angle, current, sample_time_s, cutoff_hz)
    cur = _fill_nan(current)
    meas = _fill_nan(angle)
    starts = np.arange(0, n - length, length, dtype=np.int64)
    out = np.empty((starts.size, length))
    _free_run(
        np.ascontiguousarray(p, dtype=np.float64),
        km,
        sample_time_s,
        offset_cos,
        phi_s[starts],
        v_s[starts],
        starts,
        length,
        cur,
        out,
    )
    idx = starts[:, None] + np.arange(length)[None, :]
    err = out - meas[idx]
    excursion = meas[idx] - meas[starts][:, None]
    ok = np.isfinite(angle[idx])
    rms = float(np.sqrt(np.mean(err[ok] ** 2)))
    scale = float(np.sqrt(np.mean(excursion[ok] ** 2)))
    return {
        "free_run_rms_error": rms,
        "free_run_relative_error": rms / scale if scale > 0 else math.nan,
        "window_s": window_s,
        "n_windows": int(starts.size),
    }


def benchmark_force_error(
    p: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    sample_time_s: float,
    offset_cos: bool,
) -> float:
    """Relative force error of the EMPS benchmark's IDIM-LS procedure (Janot et al., 2019).

    Position low-passed by a 4th-order Butterworth at 100 Hz forward-backward, velocity and
    acceleration by central differences, the first 49 samples dropped, every column and the
    force decimated by 10 (Chebyshev I, zero phase, as MATLAB's ``decimate``), then
    ||F - F_model|| / ||F||. Needs a sample rate above 200 Hz.
    """
    fs = 1.0 / sample_time_s
    q = _fill_nan(angle)
    force = km * _fill_nan(current)
    sos = signal.butter(4, min(100.0, 0.45 * fs), fs=fs, output="sos")
    qf = signal.sosfiltfilt(sos, q)
    qd = np.gradient(qf, sample_time_s)
    qdd = np.gradient(qd, sample_time_s)
    cols = [qdd, qd, np.sign(qd), np.cos(qf) if offset_cos else np.ones_like(qf)]
    cols = [c[49:] for c in cols]
    f = force[49:]
    factor = 10 if fs >= 200.0 else 1
    if factor > 1:
        cols = [signal.decimate(c, factor, ftype="iir", zero_phase=True) for c in cols]
        f = signal.decimate(f, factor, ftype="iir", zero_phase=True)
    model = np.column_stack(cols) @ np.asarray(p, dtype=np.float64)
    return float(np.linalg.norm(f - model) / np.linalg.norm(f))
