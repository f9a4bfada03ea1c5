"""Batch reference estimate of (J, d, tau_c, tau_u): the EMPS benchmark's IDIM-LS for any axis.

The recursive pipeline of the paper is what the platform computes online; this module computes,
from the same segment, the estimate an identification engineer would compute offline, as a
reference beside it (and as the replay's starting point and trust box in ``analyze``):

1. **Cut-off from the data.** The angle's power spectrum (Welch) is compared with its noise
   floor (the median level of the top fifth of the band, never below the encoder's
   quantisation noise q^2/12); the cut-off is the highest frequency at which the smoothed
   spectrum still stands ``snr`` (default 100) times above the floor, clipped to
   [rate/1000, rate/5]. It follows the motion's bandwidth and the sensor, not a fixed 20 Hz.
2. **Zero-phase filtering in parallel.** A Butterworth low-pass (order 4) forward-backward on
   the angle and on the current: for the linear terms of the model the filtered signals obey
   the model exactly, whatever the cut-off (the same filter on both sides).
3. **Central differences** of the filtered angle give velocity and acceleration.
4. **Masks.** Samples at rest (|v| below a threshold from the velocity noise of the filtered
   angle) and within a few filter time constants of rest, of a velocity reversal, of a
   non-finite sample, of a saturated current and of the segment's ends are left out: there
   sgn(v) of the filtered angle is not the filtered sgn(v), and Coulomb friction is set-valued.
5. **Least squares** km*I_f = W p with W = (acc, v, sgn(v), g(phi)), columns scaled to unit RMS
   for the condition number. The covariance is the sandwich (W'W)^-1 (sum_b s_b s_b') (W'W)^-1
   over contiguous blocks b of the fitted samples, s_b = W_b' e_b: the residual's correlation
   (filtered noise, unmodelled ripple) is taken into account without a model of it.
6. **Instrumental variables** (IDIM-IV, optional, default on): the instruments are the same
   regressors computed from the model's own simulation, restarted from the filtered measured
   state every window and driven by the logged current (noise-free angles, so the noise in the
   measured acceleration, which biases plain LS towards a smaller inertia, is uncorrelated with
   them). Iterated from the LS estimate; kept only when it converges and its simulation stays
   physical.

Memory is linear and small: the fit accumulates the normal equations in one compiled pass and
the block scores in a second one, so a long log costs the two filtered columns.

Everything is in the axis's own units: a linear axis (m, N, kg) works the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from camplat_ident._jit import jit
from camplat_ident.errors import OptionError
from camplat_ident.fit import (
    acceleration_at,
    fill_nan,
    filtfilt_bounded,
    free_run_windows,
    velocities,
    velocity_at,
)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

N_P = 4
PSD_SEGMENT = 4096  # samples per Welch segment
PSD_MAX_SAMPLES = 1 << 21  # samples of a long log the spectrum is taken from (evenly spread)
TIMING_SAMPLES = 600_000  # samples on which the current's timing is chosen (the log's head)


@dataclass(frozen=True)
class BatchOptions:
    """Options of :func:`batch_estimate`.

    Attributes
    ----------
    cutoff_hz : float or None
        Low-pass cut-off; None (default) chooses it from the data (module docstring, step 1).
    snr : float
        Spectral signal-to-noise ratio that sets the data-driven cut-off. Default 100.
    order : int
        Butterworth order (applied forward and backward). Default 4.
    reversal_margin_periods : float
        Samples within this many cut-off periods (1/cutoff) of rest or of a reversal are left
        out. Default 1.
    n_blocks : int
        Blocks of the covariance's score sum (at most; each spans at least 5 correlation
        times of the residual). Default 64.
    instrumental : bool
        Refine by instrumental variables (module docstring, step 6). Default True.
    iv_window_s : float or None
        Length of the instrument simulation's windows; None: 50 cut-off periods, within
        [0.1, 2] s.
    iv_iterations : int
        Refinements at most. Default 3.
    saturation_current_a : float
        |current| at or above this is left out (with the margin). Default inf.
    """

    cutoff_hz: float | None = None
    snr: float = 100.0
    order: int = 4
    reversal_margin_periods: float = 1.0
    n_blocks: int = 64
    instrumental: bool = True
    iv_window_s: float | None = None
    iv_iterations: int = 3
    saturation_current_a: float = math.inf

    def __post_init__(self) -> None:
        if self.cutoff_hz is not None and not (
            math.isfinite(self.cutoff_hz) and self.cutoff_hz > 0
        ):
            msg = f"cutoff_hz must be > 0 or None, got {self.cutoff_hz!r}"
            raise OptionError(msg)
        if not (math.isfinite(self.snr) and self.snr > 1.0):
            msg = f"snr must be > 1, got {self.snr!r}"
            raise OptionError(msg)
        if not (1 <= self.order <= 8):
            msg = f"order must be in 1..8, got {self.order!r}"
            raise OptionError(msg)
        if not (math.isfinite(self.reversal_margin_periods) and self.reversal_margin_periods >= 0):
            msg = f"reversal_margin_periods must be >= 0, got {self.reversal_margin_periods!r}"
            raise OptionError(msg)
        if self.n_blocks < 8:
            msg = f"n_blocks must be >= 8, got {self.n_blocks!r}"
            raise OptionError(msg)
        if self.iv_window_s is not None and not (self.iv_window_s > 0):
            msg = f"iv_window_s must be > 0 or None, got {self.iv_window_s!r}"
            raise OptionError(msg)
        if self.iv_iterations < 0:
            msg = f"iv_iterations must be >= 0, got {self.iv_iterations!r}"
            raise OptionError(msg)
        if not (self.saturation_current_a > 0):
            msg = f"saturation_current_a must be > 0, got {self.saturation_current_a!r}"
            raise OptionError(msg)


@dataclass(frozen=True)
class BatchEstimate:
    """Result of :func:`batch_estimate` (p = (J, d, tau_c, tau_u) in the axis's units).

    ``p`` and ``cov`` are the method's estimate and covariance (``method`` "IV" or "LS");
    ``p_ls`` and ``cov_ls`` the plain least-squares ones. ``relative_torque_error`` is
    ||km I_f - W p|| / ||km I_f|| over the fitted samples, ``condition_number`` that of W with
    unit-RMS columns, ``correlation_samples`` the residual's integrated autocorrelation time.
    ``regressor_rms`` and ``torque_rms_error`` describe the fit in torque units.
    """

    p: FloatArray
    cov: FloatArray
    p_ls: FloatArray
    cov_ls: FloatArray
    method: str
    cutoff_hz: float
    n_samples: int
    n_fitted: int
    relative_torque_error: float
    torque_rms_error: float
    condition_number: float
    correlation_samples: float
    regressor_rms: FloatArray
    rest_speed: float
    held_current: bool = True
    notes: tuple[str, ...] = field(default=())

    @property
    def std(self) -> FloatArray:
        """Standard deviations of p."""
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))

    def summary(self) -> dict[str, object]:
        """JSON-ready entry (summary.json ``segments[].batch``)."""
        names = ("J", "d", "tau_c", "tau_u")
        return {
            "method": self.method,
            "estimate": {n: float(v) for n, v in zip(names, self.p, strict=True)},
            "std": {n: float(v) for n, v in zip(names, self.std, strict=True)},
            "estimate_ls": {n: float(v) for n, v in zip(names, self.p_ls, strict=True)},
            "relative_torque_error": self.relative_torque_error,
            "torque_rms_error": self.torque_rms_error,
            "condition_number": self.condition_number,
            "cutoff_hz": self.cutoff_hz,
            "n_fitted": self.n_fitted,
            "n_samples": self.n_samples,
            "correlation_samples": self.correlation_samples,
            "held_current": self.held_current,
            "notes": list(self.notes),
        }


def encoder_quantum(angle: FloatArray) -> float:
    """The encoder step: the typical smallest nonzero change between consecutive samples."""
    finite = np.isfinite(angle)
    steps = np.diff(angle if finite.all() else angle[finite])
    np.abs(steps, out=steps)
    steps = steps[steps > 0]
    if steps.size == 0:
        return 0.0
    small = steps[steps <= np.percentile(steps, 5)]
    return float(np.median(small))


def _spread_segments(x: FloatArray, max_samples: int, seg: int) -> FloatArray:
    """At most ``max_samples`` of x, as whole Welch segments evenly spread over it."""
    if x.size <= max_samples:
        return x
    n_seg = max_samples // seg
    starts = np.linspace(0, x.size - seg, n_seg).astype(np.int64)
    return np.concatenate([x[s : s + seg] for s in starts])


def choose_cutoff(
    angle: FloatArray, sample_time_s: float, snr: float = 100.0, quantum: float | None = None
) -> tuple[float, float]:
    """Data-driven cut-off (Hz) and the angle's noise floor (one-sided PSD, unit^2/Hz).

    See the module docstring, step 1. ``angle`` must be finite.
    """
    fs = 1.0 / sample_time_s
    seg = int(min(PSD_SEGMENT, max(64, angle.size // 8)))
    x = _spread_segments(angle, PSD_MAX_SAMPLES, seg)
    f, pxx = signal.welch(x, fs=fs, nperseg=seg, detrend="linear")
    q = encoder_quantum(angle) if quantum is None else quantum
    floor_q = 2.0 * q * q / 12.0 / fs  # white quantisation noise, one-sided
    top = pxx[f >= 0.8 * f[-1]]
    floor = max(float(np.median(top)) if top.size else 0.0, floor_q)
    lo, hi = fs / 1000.0, fs / 5.0
    if not floor > 0:
        return hi, 0.0
    # geometric mean over a sixth of an octave (f/1.06 .. 1.06 f), so that one line (or a tone
    # of the quantisation of a constant-speed motion) does not decide
    logp = np.log(np.maximum(pxx, 1e-300))
    csum = np.concatenate([[0.0], np.cumsum(logp)])
    lo_i = np.searchsorted(f, f / 1.06, side="left")
    hi_i = np.searchsorted(f, f * 1.06, side="right")
    smooth = np.exp((csum[hi_i] - csum[lo_i]) / np.maximum(hi_i - lo_i, 1))
    # the first frequency, above the spectrum's peak, where it sinks to snr times the floor
    start = int(np.argmax(smooth[1:])) + 1
    below = np.flatnonzero(smooth[start:] < snr * floor)
    f_cut = float(f[start + below[0]]) if below.size else float(f[-1])
    return float(min(max(f_cut, lo), hi)), floor


@jit
def _rest_distance(moving: BoolArray, out: NDArray[np.int32]) -> None:
    """out[k] = samples to the nearest sample that is not ``moving`` (capped at 2^30)."""
    n = moving.shape[0]
    big = 1 << 30
    d = big
    for k in range(n):
        d = 0 if not moving[k] else min(d + 1, big)
        out[k] = d
    d = big
    for k in range(n - 1, -1, -1):
        d = 0 if not moving[k] else min(d + 1, big)
        out[k] = min(out[k], d)


@jit
def _row(phi: FloatArray, sgn: FloatArray, g: FloatArray, k: int, h: float, w: FloatArray) -> None:
    """Regressor row k: acceleration and velocity of ``phi`` (central differences), the
    (filtered) sgn(v) column and the (filtered) offset column (empty ``g``: 1)."""
    w[0] = acceleration_at(phi, k, h)
    w[1] = velocity_at(phi, k, h)
    w[2] = sgn[k]
    w[3] = g[k] if g.shape[0] else 1.0


@jit
def _instrument_row(phi: FloatArray, k: int, h: float, offset_cos: bool, w: FloatArray) -> None:
    """Instrument row k from a simulated angle: its acceleration, velocity, sgn, g."""
    v = velocity_at(phi, k, h)
    w[0] = acceleration_at(phi, k, h)
    w[1] = v
    w[2] = 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)
    w[3] = math.cos(phi[k]) if offset_cos else 1.0


@jit
def _rows(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    inst: FloatArray,
    k: int,
    h: float,
    offset_cos: bool,
    w: FloatArray,
    z: FloatArray,
) -> None:
    """Regressor row k into w and instrument row k into z (z = w without instruments)."""
    _row(phi, sgn, g, k, h, w)
    if inst.shape[0] == 0:
        for i in range(N_P):
            z[i] = w[i]
    else:
        _instrument_row(inst, k, h, offset_cos, z)


@jit
def _normal_equations(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    inst: FloatArray,
    y: FloatArray,
    use: BoolArray,
    h: float,
    offset_cos: bool,
    A: FloatArray,
    b: FloatArray,
    sq: FloatArray,
) -> int:
    """A = Z'W, b = Z'y over the ``use`` samples (Z from ``inst``, W from ``phi``); sq: sums
    of squares of W's columns. Returns the count. ``inst`` of size 0: Z = W (least squares)."""
    w = np.zeros(N_P)
    z = np.zeros(N_P)
    n = 0
    for k in range(phi.shape[0]):
        if not use[k]:
            continue
        _rows(phi, sgn, g, inst, k, h, offset_cos, w, z)
        n += 1
        for i in range(N_P):
            sq[i] += w[i] * w[i]
            b[i] += z[i] * y[k]
            for j in range(N_P):
                A[i, j] += z[i] * w[j]
    return n


@jit
def _scores(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    inst: FloatArray,
    y: FloatArray,
    use: BoolArray,
    h: float,
    offset_cos: bool,
    p: FloatArray,
    block_of: NDArray[np.int64],
    S: FloatArray,
    e_stats: FloatArray,
    lag_sums: FloatArray,
) -> None:
    """Per block b: S[b] = sum Z_k e_k; e_stats = (sum e^2, sum y^2); lag_sums[l] = sum of
    e_k e_{k-l} over fitted samples whose lag-l predecessor is fitted too."""
    w = np.zeros(N_P)
    z = np.zeros(N_P)
    n_lag = lag_sums.shape[0]
    hist = np.zeros(n_lag)  # residuals of the previous samples (ring), NaN when not fitted
    for i in range(n_lag):
        hist[i] = math.nan
    pos = 0
    for k in range(phi.shape[0]):
        if not use[k]:
            e = math.nan
        else:
            _rows(phi, sgn, g, inst, k, h, offset_cos, w, z)
            e = y[k]
            for i in range(N_P):
                e -= w[i] * p[i]
            bk = block_of[k]
            for i in range(N_P):
                S[bk, i] += z[i] * e
            e_stats[0] += e * e
            e_stats[1] += y[k] * y[k]
            for lag in range(n_lag):
                prev = hist[(pos - lag) % n_lag] if lag > 0 else e
                if math.isfinite(prev):
                    lag_sums[lag] += e * prev
        pos = (pos + 1) % n_lag
        hist[pos] = e


def _simulate_windows(
    p: FloatArray,
    km: float,
    T: float,
    offset_cos: bool,
    phi_f: FloatArray,
    current: FloatArray,
    window: int,
    out: FloatArray,
) -> None:
    """The model simulated from the filtered measured state every ``window`` samples, driven
    by the (filtered) current: out[k] is its angle (fit.free_run_windows, the free-run fit's
    simulator: 10 exact substeps per sample)."""
    n = phi_f.shape[0]
    full = n - n % window
    for first, count, length in (
        (0, full // window, window),
        (full, 1 if n > full else 0, n - full),
    ):
        if count == 0:
            continue
        starts = first + length * np.arange(count, dtype=np.int64)
        block = np.empty((count, length))
        free_run_windows(
            p,
            km,
            T,
            offset_cos,
            phi_f[starts],
            velocities(phi_f, starts, T),
            starts,
            length,
            current,
            block,
        )
        out[first : first + count * length] = block.ravel()


def _solve(A: FloatArray, b: FloatArray, scale: FloatArray) -> tuple[FloatArray, float] | None:
    """Solve A p = b with columns scaled by ``scale``; None when singular."""
    As = A / np.outer(scale, scale)
    bs = b / scale
    if not np.all(np.isfinite(As)):
        return None
    sv = np.linalg.svd(As, compute_uv=False)
    if sv[-1] <= 1e-12 * sv[0]:
        return None
    ps = np.linalg.solve(As, bs)
    return ps / scale, float(sv[0] / sv[-1])


def _fit_mask(
    phi_f: FloatArray,
    valid: BoolArray,
    T: float,
    cutoff_hz: float,
    rest_speed: float,
    options: BatchOptions,
) -> BoolArray:
    """Samples that enter the fit (module docstring, step 4)."""
    n = phi_f.size
    v = np.gradient(phi_f, T) if n > 1 else np.zeros(n)
    moving = np.abs(v) > rest_speed
    moving &= valid
    margin = max(3, math.ceil(options.reversal_margin_periods / (cutoff_hz * T)))
    dist = np.empty(n, dtype=np.int32)
    _rest_distance(moving, dist)
    use = dist > margin
    edge = max(5, math.ceil(2.0 / (cutoff_hz * T)))
    use[:edge] = False
    use[n - edge :] = False
    return use


@dataclass(frozen=True)
class _Columns:
    """The filtered signals a fit reads: angle (its differences give acceleration and
    velocity), the filtered sgn(v) and offset columns (``g`` empty: 1) and the torque."""

    phi: FloatArray
    sgn: FloatArray
    g: FloatArray
    y: FloatArray
    offset_cos: bool
    T: float


def _columns(
    phi: FloatArray,
    cur: FloatArray,
    sos: FloatArray,
    km: float,
    offset_cos: bool,
    T: float,
    held_current: bool,
) -> _Columns:
    """Filter in parallel: the angle, sgn(v) of the filtered angle, g(filtered angle) and the
    current all through the same zero-phase low-pass (``phi`` and ``cur`` are overwritten)."""
    if held_current:
        # a current held over [k, k+1) and the central second difference at k: the torque
        # the difference sees is (I_{k-1} + I_k)/2 (exact for the double integrator)
        cur[1:] += cur[:-1]
        cur[1:] *= 0.5
    filtfilt_bounded(sos, phi, out=phi)
    filtfilt_bounded(sos, cur, out=cur)
    sgn = np.sign(np.gradient(phi, T)) if phi.size > 1 else np.zeros(phi.size)
    filtfilt_bounded(sos, sgn, out=sgn)
    g = np.zeros(0)
    if offset_cos:
        g = np.cos(phi)
        filtfilt_bounded(sos, g, out=g)
    cur *= km
    return _Columns(phi, sgn, g, cur, offset_cos, T)


@dataclass(frozen=True)
class _LeastSquares:
    cols: _Columns
    use: BoolArray
    A: FloatArray
    scale: FloatArray
    p: FloatArray
    condition: float
    cov: FloatArray
    rel: float
    rms: float
    tau: float
    held_current: bool


def _least_squares(
    phi_raw: FloatArray,
    cur_raw: FloatArray,
    use_raw: BoolArray,
    sos: FloatArray,
    km: float,
    offset_cos: bool,
    T: float,
    held_current: bool,
    cutoff: float,
    rest: float,
    opts: BatchOptions,
) -> _LeastSquares | None:
    cols = _columns(phi_raw.copy(), cur_raw.copy(), sos, km, offset_cos, T, held_current)
    use = _fit_mask(cols.phi, use_raw, T, cutoff, rest, opts)
    n_use = int(use.sum())
    if n_use < max(50, 10 * N_P):
        return None
    A = np.zeros((N_P, N_P))
    b = np.zeros(N_P)
    sq = np.zeros(N_P)
    _normal_equations(
        cols.phi, cols.sgn, cols.g, _NO_INSTRUMENT, cols.y, use, T, offset_cos, A, b, sq
    )
    scale = np.sqrt(sq / n_use)
    scale[scale <= 0] = 1.0
    solved = _solve(A, b, scale)
    if solved is None:
        return None
    p, cond_a = solved
    cov, rel, rms, tau = _covariance(cols, _NO_INSTRUMENT, use, p, A, opts)
    # cond(W) from cond(W'W)
    return _LeastSquares(
        cols, use, A, scale, p, math.sqrt(cond_a), cov, rel, rms, tau, held_current
    )


def batch_estimate(
    angle: FloatArray,
    current: FloatArray,
    sample_time_s: float,
    km: float,
    offset_cos: bool = True,
    options: BatchOptions | None = None,
    held_current: bool | None = None,
) -> BatchEstimate | None:
    """IDIM-LS (and -IV) estimate of p = (J, d, tau_c, tau_u) from one uniform segment.

    Parameters
    ----------
    angle, current : (n,) float64
        Angle (rad, or m) and current (A) on a uniform grid; NaN marks a missing sample.
    sample_time_s : float
    km : float
        Torque constant (N m/A).
    offset_cos : bool
        g(phi) = cos(phi) (True) or 1 (constant offset).
    held_current : bool or None
        True: the logged current I_k is held over [t_k, t_{k+1}) (a commanded current,
        zero-order hold, as ``RlsOptions.held_current``): the torque the central difference
        at t_k sees is then (I_{k-1} + I_k)/2. False: I_k is the current at t_k. None (default):
        both are fitted and the one that explains more of the torque is kept
        (``BatchEstimate.held_current``).

    Returns
    -------
    BatchEstimate or None
        None when fewer than 50 samples (or fewer than 10 per parameter) can be fitted, or the
        regressor is singular (e.g. motion in one direction only leaves tau_c and a constant
        offset inseparable).
    """
    opts = options or BatchOptions()
    T = float(sample_time_s)
    a = np.asarray(angle, dtype=np.float64)
    c = np.asarray(current, dtype=np.float64)
    n = a.size
    if n < 100 or c.size != n:
        return None
    valid = np.isfinite(a) & np.isfinite(c)
    if valid.sum() < 100:
        return None
    phi = fill_nan(a, copy=True)
    cur = fill_nan(c, copy=True)
    fs = 1.0 / T
    notes: list[str] = []
    cutoff, floor = choose_cutoff(phi, T, opts.snr)
    if opts.cutoff_hz is not None:
        cutoff = min(opts.cutoff_hz, 0.45 * fs)
    sos = signal.butter(opts.order, cutoff, fs=fs, output="sos")
    valid &= np.abs(cur) < opts.saturation_current_a
    # velocity noise of the filtered angle: sqrt(int_0^fc (2 pi f)^2 floor df); rest below 5x
    v_noise = 2.0 * math.pi * math.sqrt(floor * cutoff**3 / 3.0)
    rest = max(5.0 * v_noise, 1e-12)
    if held_current is None:
        # the current's timing: the one that explains more of the torque, judged on at most
        # TIMING_SAMPLES samples (a long log's columns are big: one full fit, not two)
        m = min(n, TIMING_SAMPLES)
        trial = [
            _least_squares(
                phi[:m], cur[:m], valid[:m], sos, km, offset_cos, T, held, cutoff, rest, opts
            )
            for held in (True, False)
        ]
        scored = [(f.rel, f.held_current) for f in trial if f is not None and math.isfinite(f.rel)]
        held_current = min(scored)[1] if scored else True
        del trial
    ls_or_none = _least_squares(
        phi, cur, valid, sos, km, offset_cos, T, held_current, cutoff, rest, opts
    )
    del phi, cur, valid
    if ls_or_none is None:
        return None
    ls = ls_or_none
    p, cov, method, rel, rms = ls.p, ls.cov, "LS", ls.rel, ls.rms
    if opts.instrumental:
        iv = _instrumental(ls.cols, km, ls.use, ls.p, ls.scale, cutoff, opts)
        if iv is not None:
            p_iv, A_iv, inst, use_iv = iv
            cov_iv, rel_iv, rms_iv, _ = _covariance(ls.cols, inst, use_iv, p_iv, A_iv, opts)
            p, cov, method, rel, rms = p_iv, cov_iv, "IV", rel_iv, rms_iv
        else:
            notes.append("instrumental-variable refinement did not converge; least squares kept")
    return BatchEstimate(
        p=p,
        cov=cov,
        p_ls=ls.p,
        cov_ls=ls.cov,
        method=method,
        cutoff_hz=float(cutoff),
        n_samples=n,
        n_fitted=int(ls.use.sum()),
        relative_torque_error=rel,
        torque_rms_error=rms,
        condition_number=ls.condition,
        correlation_samples=ls.tau,
        regressor_rms=ls.scale.copy(),
        rest_speed=rest,
        held_current=ls.held_current,
        notes=tuple(notes),
    )


_NO_INSTRUMENT = np.zeros(0)


def _covariance(
    cols: _Columns,
    inst: FloatArray,
    use: BoolArray,
    p: FloatArray,
    A: FloatArray,
    opts: BatchOptions,
) -> tuple[FloatArray, float, float, float]:
    """Sandwich covariance over blocks; relative torque error, its RMS, correlation time."""
    idx = np.flatnonzero(use)
    n_use = idx.size
    max_lag = 200
    lag_sums = np.zeros(max_lag)
    # first pass with the block count at its maximum; the correlation time then sets blocks
    # of at least 5 correlation times (fewer blocks when the residual is slow)
    tau = 1.0
    for _ in range(2):
        n_blocks = int(max(8, min(opts.n_blocks, n_use // max(1, math.ceil(5 * tau)))))
        block_of = np.zeros(use.size, dtype=np.int64)
        edges = np.linspace(0, n_use, n_blocks + 1).astype(np.int64)
        for bi in range(n_blocks):
            block_of[idx[edges[bi] : edges[bi + 1]]] = bi
        S = np.zeros((n_blocks, N_P))
        e_stats = np.zeros(2)
        lag_sums[:] = 0.0
        _scores(
            cols.phi,
            cols.sgn,
            cols.g,
            inst,
            cols.y,
            use,
            cols.T,
            cols.offset_cos,
            p,
            block_of,
            S,
            e_stats,
            lag_sums,
        )
        rho = lag_sums / lag_sums[0] if lag_sums[0] > 0 else np.zeros(max_lag)
        new_tau = 1.0
        for lag in range(1, max_lag):
            if rho[lag] <= 0:
                break
            new_tau += 2.0 * rho[lag]
        if abs(new_tau - tau) < 0.5 * tau:
            tau = new_tau
            break
        tau = new_tau
    meat = S.T @ S * (n_blocks / max(n_blocks - N_P, 1))
    try:
        A_inv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        A_inv = np.full((N_P, N_P), np.nan)
    cov = A_inv @ meat @ A_inv.T
    rel = math.sqrt(e_stats[0] / e_stats[1]) if e_stats[1] > 0 else math.nan
    rms = math.sqrt(e_stats[0] / n_use)
    return cov, rel, rms, tau


def _instrumental(
    cols: _Columns,
    km: float,
    use: BoolArray,
    p0: FloatArray,
    scale: FloatArray,
    cutoff: float,
    opts: BatchOptions,
) -> tuple[FloatArray, FloatArray, FloatArray, BoolArray] | None:
    """IV iterations from p0: (p, Z'W, instrument angle, samples used), or None when they do
    not settle or the simulation leaves the physical range."""
    if not (np.all(np.isfinite(p0)) and p0[0] > 0):
        return None
    T = cols.T
    window_s = opts.iv_window_s or min(max(50.0 / cutoff, 0.1), 2.0)
    window = max(20, round(window_s / T))
    # the instruments' differences must not straddle a restart of the simulation
    phase = np.arange(cols.phi.size) % window
    use = use & (phase >= 3) & (phase < window - 3)
    del phase
    p = p0.copy()
    sim = np.empty_like(cols.phi)
    A = np.zeros((N_P, N_P))
    current = cols.y / km
    for _ in range(max(1, opts.iv_iterations)):
        _simulate_windows(p, km, T, cols.offset_cos, cols.phi, current, window, sim)
        if not np.all(np.isfinite(sim)):
            return None
        A[:] = 0.0
        b = np.zeros(N_P)
        sq = np.zeros(N_P)
        _normal_equations(
            cols.phi, cols.sgn, cols.g, sim, cols.y, use, T, cols.offset_cos, A, b, sq
        )
        solved = _solve(A, b, scale)
        if solved is None:
            return None
        new, _ = solved
        if not (np.all(np.isfinite(new)) and new[0] > 0):
            return None
        step = np.max(np.abs(new - p) / np.maximum(np.abs(p), 1e-3 * np.abs(p).max()))
        p = new
        if step < 1e-3:
            break
    return p, A, sim, use
