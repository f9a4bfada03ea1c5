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

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.estimation.iir import butter_sos, cheby1_sos
from camplat_ident.estimation.signals import (
    NO_RIPPLE,
    acceleration_at,
    fill_nan,
    filtfilt_bounded,
    free_run_windows,
    gradient,
    velocities,
    velocity_at,
)
from camplat_ident.results import (
    CompareWindow,
    FreeRunFit,
    ResidualAutocorrelation,
    TorqueFit,
)

FloatArray = NDArray[np.float64]


MAX_WINDOWS = 600  # free-run windows per segment, evenly spread


def smoothed_signals(
    angle: FloatArray, current: FloatArray, sample_time_s: float, cutoff_hz: float
) -> tuple[FloatArray, FloatArray]:
    """Zero-phase low-passed angle and current (NaNs bridged): two new arrays.

    Their derivatives are taken where they are needed (:func:`velocity_at`), so that a long
    log costs two columns here rather than four.
    """
    fs = 1.0 / sample_time_s
    a = fill_nan(angle, copy=True)
    c = fill_nan(current, copy=True)
    cutoff = min(cutoff_hz, 0.45 * fs)
    sos = butter_sos(4, cutoff, fs)
    if a.size > 30:
        filtfilt_bounded(sos, a, out=a)
        filtfilt_bounded(sos, c, out=c)
    return a, c


def smoothed_derivatives(
    angle: FloatArray, current: FloatArray, sample_time_s: float, cutoff_hz: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Zero-phase filtered angle, velocity, acceleration and current (NaNs bridged).

    Velocity and acceleration are ``np.gradient`` of the angle and of the velocity; the
    compiled :func:`velocity_at` and :func:`acceleration_at` give the same numbers.
    """
    a, c = smoothed_signals(angle, current, sample_time_s, cutoff_hz)
    v = gradient(a, sample_time_s)
    acc = gradient(v, sample_time_s)
    return a, v, acc, c


@jit
def _torque_sums(
    p: FloatArray,
    km: float,
    h: float,
    phi: FloatArray,
    cur: FloatArray,
    angle: FloatArray,
    current: FloatArray,
    min_speed: float,
    offset_cos: bool,
    sums: FloatArray,
) -> None:
    """Over the samples that move faster than min_speed, with a finite logged angle and
    current, 5 samples or more from the ends: count, sum of squared error, of squared
    measured torque, and of each squared regressor (acceleration, velocity, sgn, offset and,
    when p has tau_v (the harmonic offset model) and ``sums`` an 8th slot, sin(phi))."""
    n = phi.shape[0]
    harmonic = p.shape[0] > 4
    for k in range(5, n - 5):
        v = velocity_at(phi, k, h)
        if not (abs(v) > min_speed and np.isfinite(angle[k]) and np.isfinite(current[k])):
            continue
        acc = acceleration_at(phi, k, h)
        g = math.cos(phi[k]) if offset_cos else 1.0
        sgn = np.sign(v)
        measured = km * cur[k]
        err = p[0] * acc + p[1] * v + p[2] * sgn + p[3] * g - measured
        if harmonic:
            s = math.sin(phi[k])
            err += p[4] * s
            sums[7] += s * s
        sums[0] += 1.0
        sums[1] += err * err
        sums[2] += measured * measured
        sums[3] += acc * acc
        sums[4] += v * v
        sums[5] += sgn * sgn
        sums[6] += g * g


@jit
def steady_directions(
    phi: FloatArray, h: float, J: float, tau_c: float, ramp: NDArray[np.bool_]
) -> NDArray[np.int8]:
    """+1 / -1 where the axis moves at constant velocity in that direction, else 0.

    Constant velocity: |v| > 0.02 and |acc|*|J| < 0.1*|tau_c| (+1e-12), within ``ramp`` if it
    is not empty (the reference's ramp phases).
    """
    n = phi.shape[0]
    out = np.zeros(n, dtype=np.int8)
    if n < 2:
        return out
    limit = 0.1 * abs(tau_c) + 1e-12
    for k in range(n):
        if ramp.shape[0] and not ramp[k]:
            continue
        v = velocity_at(phi, k, h)
        if abs(v) > 0.02 and abs(acceleration_at(phi, k, h)) * abs(J) < limit:
            out[k] = 1 if v > 0 else -1
    return out


@jit
def derivative(phi: FloatArray, h: float, kind: int, start: int) -> FloatArray:
    """From sample ``start`` on: velocity (kind 1), acceleration (2) or sgn(velocity) (3), as
    np.gradient gives them."""
    n = phi.shape[0]
    out = np.empty(max(n - start, 0))
    for k in range(start, n):
        if kind == 2:
            out[k - start] = acceleration_at(phi, k, h)
        else:
            v = velocity_at(phi, k, h)
            out[k - start] = np.sign(v) if kind == 3 else v
    return out


def torque_fit(
    p: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    *,
    sample_time_s: float,
    offset_cos: bool,
    min_speed: float,
    cutoff_hz: float = 20.0,
    smoothed: tuple[FloatArray, FloatArray] | None = None,
) -> TorqueFit:
    """Relative torque error and its RMS (N m) of the model p = (J, d, tau_c, tau_u).

    Over the samples where the axis moves (smoothed speed above ``min_speed``) and the logged
    angle and current are finite. ``smoothed``: :func:`smoothed_signals` of the same signals
    and cutoff, if at hand.
    """
    phi, cur = smoothed or smoothed_signals(angle, current, sample_time_s, cutoff_hz)
    n_p = np.asarray(p).size
    sums = np.zeros(3 + n_p)
    if phi.size >= 2:
        _torque_sums(
            np.asarray(p, dtype=np.float64),
            km,
            sample_time_s,
            phi,
            cur,
            np.asarray(angle, dtype=np.float64),
            np.asarray(current, dtype=np.float64),
            min_speed,
            offset_cos,
            sums,
        )
    n = sums[0]
    if n < 10:
        return TorqueFit(math.nan, math.nan, 0, (math.nan,) * n_p)
    return TorqueFit(
        relative_torque_error=float(math.sqrt(sums[1]) / math.sqrt(sums[2])),
        torque_rms_error=float(math.sqrt(sums[1] / n)),
        n_samples=int(n),
        regressor_rms=tuple(float(math.sqrt(sums[3 + i] / n)) for i in range(n_p)),
    )


def free_run_fit(
    p: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    *,
    sample_time_s: float,
    offset_cos: bool,
    window_s: float = 1.0,
    cutoff_hz: float = 20.0,
    smoothed: tuple[FloatArray, FloatArray] | None = None,
) -> FreeRunFit:
    """RMS angle error of the identified plant simulated over windows from the measured state.

    Windows follow each other from the start; beyond MAX_WINDOWS, that many evenly spread
    ones are simulated. ``smoothed``: :func:`smoothed_signals` (same cutoff), if at hand.
    """
    length = round(window_s / sample_time_s)
    n = angle.size
    if n < length + 2 or not np.isfinite(p).all() or p[0] <= 0:
        return FreeRunFit(math.nan, math.nan, window_s, 0)
    phi_s, _ = smoothed or smoothed_signals(angle, current, sample_time_s, cutoff_hz)
    cur = fill_nan(current)
    meas = fill_nan(angle)
    starts = np.arange(0, n - length, length, dtype=np.int64)
    if starts.size > MAX_WINDOWS:
        starts = starts[np.linspace(0, starts.size - 1, MAX_WINDOWS).round().astype(np.int64)]
    out = np.empty((starts.size, length))
    free_run_windows(
        np.ascontiguousarray(p, dtype=np.float64),
        km,
        sample_time_s,
        offset_cos,
        phi_s[starts],
        velocities(phi_s, starts, sample_time_s),
        starts,
        length,
        cur,
        out,
        NO_RIPPLE,
    )
    idx = starts[:, None] + np.arange(length)[None, :]
    measured = meas[idx]
    err = out - measured
    del out
    excursion = measured - meas[starts][:, None]
    del measured
    ok = np.isfinite(angle[idx])
    del idx
    rms = float(np.sqrt(np.mean(err[ok] ** 2)))
    scale = float(np.sqrt(np.mean(excursion[ok] ** 2)))
    return FreeRunFit(
        free_run_rms_error=rms,
        free_run_relative_error=rms / scale if scale > 0 else math.nan,
        window_s=window_s,
        n_windows=int(starts.size),
    )


BENCHMARK_INIT_SAMPLES = 20  # the nonlinear benchmark's initialisation window (EMPS)


def benchmark_simulation_error(
    p: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    *,
    sample_time_s: float,
    offset_cos: bool,
    init_samples: int = BENCHMARK_INIT_SAMPLES,
) -> float:
    """RMS position error of a free-run simulation over the whole log, as the nonlinear system
    identification benchmark scores EMPS: the model, driven by the logged current (the drive
    command, force = km * vir), simulated from the measured state after ``init_samples``
    samples, against the measured position over the rest of the log (in the angle's unit;
    the benchmark quotes mm). The published IDIM-LS parameters give 8.40 mm on
    DATA_EMPS_PULSES (tests/test_emps.py)."""
    a = fill_nan(np.asarray(angle, dtype=np.float64))
    c = fill_nan(np.asarray(current, dtype=np.float64))
    k0 = max(int(init_samples), 2)
    if a.size <= k0 + 1 or not (np.all(np.isfinite(p)) and p[0] > 0):
        return math.nan
    # one window from sample k0-1, its velocity the backward difference there
    start = np.array([k0 - 1], dtype=np.int64)
    out = np.empty((1, a.size - k0 + 1))
    v0 = np.array([(a[k0 - 1] - a[k0 - 2]) / sample_time_s])
    free_run_windows(
        np.ascontiguousarray(p, dtype=np.float64),
        km,
        sample_time_s,
        offset_cos,
        a[start],
        v0,
        start,
        out.shape[1],
        c,
        out,
        NO_RIPPLE,
    )
    err = out[0, 1:] - a[k0:]
    ok = np.isfinite(np.asarray(angle, dtype=np.float64)[k0:])
    return float(np.sqrt(np.mean(err[ok] ** 2))) if ok.any() else math.nan


def benchmark_force_error(
    p: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    *,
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
    factor = 10 if fs >= 200.0 else 1
    cheby = cheby1_sos(8, 0.05, 0.8 / factor)  # scipy's decimate filter

    def decimated(column: FloatArray) -> FloatArray:
        """scipy.signal.decimate(column, factor, ftype="iir", zero_phase=True), in place."""
        if factor == 1:
            return column
        return filtfilt_bounded(cheby, column, out=column)[::factor].copy()

    sos = butter_sos(4, min(100.0, 0.45 * fs), fs)
    qf = filtfilt_bounded(sos, fill_nan(angle))
    # one full-length column at a time beside qf, decimated as soon as it is made: qdd, qd,
    # sgn(qd) (the np.gradient numbers, from the compiled derivatives), then g(qf) in place
    cols = [decimated(derivative(qf, sample_time_s, kind, 49)) for kind in (2, 1, 3)]
    if np.asarray(p).size > 4:  # the harmonic offset model: cos and sin columns
        cols.append(decimated(np.cos(qf[49:])))
        np.sin(qf, out=qf)
        cols.append(decimated(qf[49:]))
    elif offset_cos:
        np.cos(qf, out=qf)
        cols.append(decimated(qf[49:]))
    else:
        cols.append(decimated(np.ones(qf.size - 49)))
    del qf
    f = decimated(km * fill_nan(current)[49:])
    model = np.column_stack(cols) @ np.asarray(p, dtype=np.float64)
    return float(np.linalg.norm(f - model) / np.linalg.norm(f))


COMPARE_WINDOWS = 3  # free-run windows shown per segment in validation.png
RESIDUAL_MAX_LAG_S = 0.5  # lags of the residual autocorrelation shown
RESIDUAL_SAMPLES = 400_000  # samples (the segment's middle) the autocorrelation is taken on
RESIDUAL_BAND_Z = 2.576  # the 99 % band of a white residual: +-z/sqrt(N)


def window_starts(n: int, length: int, n_windows: int = COMPARE_WINDOWS) -> NDArray[np.int64]:
    """First samples of ``n_windows`` windows of ``length`` samples, each centred in one of
    n_windows equal parts of n samples (none at the very start, where a replay converges)."""
    if n < length + 2 or n_windows < 1:
        return np.zeros(0, dtype=np.int64)
    part = (n - length) / n_windows
    return np.array([round(part * (w + 0.5)) for w in range(n_windows)], dtype=np.int64)


def compare_windows(
    parameters: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    *,
    sample_time_s: float,
    offset_cos: bool,
    starts: NDArray[np.int64],
    length: int,
    cutoff_hz: float = 20.0,
    smoothed: tuple[FloatArray, FloatArray] | None = None,
) -> list[CompareWindow]:
    """MATLAB's ``compare``: the identified plant simulated from the measured state over the
    windows ``starts`` (``length`` samples each), against the measured angle.

    ``parameters`` is (4,), one model, or (len(starts), 4), one per window (the online
    estimate at the window's first sample has seen no sample of the window: a held-out
    prediction). Returns a :class:`CompareWindow` per window whose parameters are finite
    with J > 0. ``smoothed``: :func:`smoothed_signals`.
    """
    if starts.size == 0:
        return []
    phi_s, cur_s = smoothed or smoothed_signals(angle, current, sample_time_s, cutoff_hz)
    cur = fill_nan(current)
    meas = fill_nan(angle)
    table = np.asarray(parameters, dtype=np.float64)
    out: list[CompareWindow] = []
    for w, k0 in enumerate(starts):
        p = np.ascontiguousarray(table if table.ndim == 1 else table[w])
        if not (np.all(np.isfinite(p)) and p[0] > 0):
            continue
        sim = np.empty((1, length))
        one = starts[w : w + 1]
        v0 = velocities(phi_s, one, sample_time_s)
        free_run_windows(
            p, km, sample_time_s, offset_cos, phi_s[one], v0, one, length, cur, sim, NO_RIPPLE
        )
        y = meas[k0 : k0 + length]
        spread = float(np.linalg.norm(y - y.mean()))
        miss = float(np.linalg.norm(y - sim[0]))
        ph = phi_s[k0 : k0 + length]
        v = np.gradient(ph, sample_time_s)
        acc = np.gradient(v, sample_time_s)
        g = np.cos(ph) if offset_cos else np.ones_like(ph)
        model = p[0] * acc + p[1] * v + p[2] * np.sign(v) + p[3] * g
        if p.size > 4:
            model += p[4] * np.sin(ph)
        out.append(
            CompareWindow(
                start=int(k0),
                time_s=np.arange(length, dtype=np.float64) * sample_time_s,
                measured=y.copy(),
                simulated=sim[0],
                fit_percent=100.0 * (1.0 - miss / spread) if spread > 0 else math.nan,
                torque=km * cur_s[k0 : k0 + length],
                torque_model=model,
            )
        )
    return out


def residual_autocorrelation(
    parameters: FloatArray,
    km: float,
    angle: FloatArray,
    current: FloatArray,
    *,
    sample_time_s: float,
    offset_cos: bool,
    min_speed: float,
    cutoff_hz: float = 20.0,
    max_lag_s: float = RESIDUAL_MAX_LAG_S,
    max_samples: int = RESIDUAL_SAMPLES,
) -> ResidualAutocorrelation | None:
    """MATLAB's ``resid``: the autocorrelation of the torque residual km*I - tau_model (the
    torque fit's, samples where the axis moves) at lags 0..max_lag_s, and the 99 % band of a
    white residual, +-2.58/sqrt(N). A residual outside the band at short lags is coloured:
    filtering and unmodelled dynamics; the covariance of the bounds accounts for it.

    Taken on at most ``max_samples`` samples from the middle of the signal; None when fewer
    than 100 moving samples.
    """
    n = angle.size
    if n > max_samples:
        a0 = (n - max_samples) // 2
        angle, current = angle[a0 : a0 + max_samples], current[a0 : a0 + max_samples]
    phi, v, acc, cur = smoothed_derivatives(angle, current, sample_time_s, cutoff_hz)
    p = np.asarray(parameters, dtype=np.float64)
    g = np.cos(phi) if offset_cos else np.ones_like(phi)
    e = km * cur - (p[0] * acc + p[1] * v + p[2] * np.sign(v) + p[3] * g)
    if p.size > 4:  # the harmonic offset model's tau_v*sin(phi)
        e -= p[4] * np.sin(phi)
    moving = (np.abs(v) > min_speed) & np.isfinite(angle) & np.isfinite(current)
    count = int(moving.sum())
    if count < 100:
        return None
    e = np.where(moving, e - e[moving].mean(), 0.0)
    m = moving.astype(np.float64)
    max_lag = max(1, min(round(max_lag_s / sample_time_s), count // 4))
    # all lags at once by FFT: sum_k e_k e_{k+l} over pairs where both samples move
    size = 1 << math.ceil(math.log2(2 * e.size))
    fe, fm = np.fft.rfft(e, size), np.fft.rfft(m, size)
    num = np.fft.irfft(fe * np.conj(fe), size)[: max_lag + 1]
    pairs = np.fft.irfft(fm * np.conj(fm), size)[: max_lag + 1]
    pairs = np.maximum(np.rint(pairs), 1.0)
    acf = (num / pairs) / (num[0] / pairs[0])
    return ResidualAutocorrelation(
        lag_s=np.arange(max_lag + 1, dtype=np.float64) * sample_time_s,
        acf=acf,
        band=RESIDUAL_BAND_Z / math.sqrt(count),
        n_samples=count,
    )
