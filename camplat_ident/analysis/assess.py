"""Assessing one segment: replay, best estimate, uncertainty, recommended bounds, fit, quality.

The phases (:func:`assess_segment`): the estimator's options from the data, the batch
reference fit, the replay (started from the batch fit, else warm-started) with its cold
start, the statistics of the replay's updates, the fit measures (torque residual, free-run
windows, friction points), identifiability and the recommended bounds
(:mod:`camplat_ident.analysis.bounds`) and the bounds' stability certificate.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from camplat_ident import kernel
from camplat_ident.analysis.bounds import (
    ASSESSMENT,
    AssessmentOptions,
    ReplayStatistics,
    identify,
)
from camplat_ident.analysis.fit import (
    benchmark_force_error,
    compare_windows,
    free_run_fit,
    residual_autocorrelation,
    smoothed_signals,
    steady_directions,
    torque_fit,
    window_starts,
)
from camplat_ident.defaults import MAX_KEPT_ROWS
from camplat_ident.errors import OptionError
from camplat_ident.estimation.batch import (
    BatchEstimate,
    BatchOptions,
    batch_estimate,
    encoder_quantum,
    is_physical,
)
from camplat_ident.estimation.prefilter import settling_time_s
from camplat_ident.estimation.ripple import Ripple, compensated_current
from camplat_ident.estimation.signals import ramp_phases, velocities
from camplat_ident.model import (
    AxisConstants,
    OffsetModel,
    PlantParams,
    RegressionForm,
    params_from_theta,
)
from camplat_ident.online import ReplayResult, replay
from camplat_ident.options import MAX_HOLDOFF_S, BoundsOptions, EstimatorOptions
from camplat_ident.results import (
    FIGURE_POINTS,
    CompareWindow,
    FreeRunFit,
    FrictionDirection,
    FrictionPoints,
    ResidualAutocorrelation,
    SegmentAnalysis,
    SegmentFit,
    SegmentQuality,
    TorqueFit,
)
from camplat_ident.stability import Certificate, certify

if TYPE_CHECKING:
    from concurrent.futures import Executor

FloatArray = NDArray[np.float64]
SATURATION_FRACTION = 0.999  # |I| at or above this share of a saturating peak is saturated
FREE_RUN_WINDOW_S = 1.0  # windows of the free-run fit and of validation.png (compare)
WARMUP_SAMPLES = 600_000  # samples of the first (scale-finding) pass of warm_replay
# data_options: what the gate and the Kalman filter take from the data
REST_COUNTS_PER_S = 20.0  # encoder counts per second below which the axis is at rest
REST_SPEED_SHARE = 0.005  # ... or this share of the RMS speed
DISTURBANCE_TIME_S = 0.1  # the disturbance's rate may change by its RMS scale in this time


def _p_jacobian(theta: FloatArray, axis: AxisConstants, options: EstimatorOptions) -> FloatArray:
    """d p / d theta by central differences."""
    form = options.rls.form
    om = options.rls.offset_model
    n = theta.size
    G = np.empty((om.n_params, n))
    for i in range(n):
        h = 1e-6 * max(abs(theta[i]), 1e-9)
        up, down = theta.copy(), theta.copy()
        up[i] += h
        down[i] -= h
        G[:, i] = (
            params_from_theta(up, axis, form, om) - params_from_theta(down, axis, form, om)
        ) / (2 * h)
    return G


def _integrated_autocorrelation(e: FloatArray, max_lag: int = 500) -> float:
    """1 + 2*sum of the autocorrelation of e up to its first non-positive value."""
    e = e[np.isfinite(e)]
    if e.size < 20:
        return 1.0
    e = e - e.mean()
    var = float(np.dot(e, e))
    if var <= 0:
        return 1.0
    tau = 1.0
    for lag in range(1, min(max_lag, e.size // 4)):
        rho = float(np.dot(e[:-lag], e[lag:])) / var
        if rho <= 0:
            break
        tau += 2.0 * rho
    return tau


def saturated_samples(current: FloatArray, peak: float) -> int:
    """How many samples sit at the saturation level ``peak`` (SATURATION_FRACTION of it)."""
    return int((np.abs(current) >= SATURATION_FRACTION * peak).sum())


def saturation_level(current: FloatArray) -> float | None:
    """The current's saturation level, if more than 1 % (and 20) of the samples sit at it
    (at or above SATURATION_FRACTION of the peak)."""
    finite = current[np.isfinite(current)]  # a copy: its magnitude in place
    np.abs(finite, out=finite)
    if finite.size < 20:
        return None
    peak = float(finite.max())
    at_peak = finite >= SATURATION_FRACTION * peak
    if peak > 0 and at_peak.mean() > 0.01 and at_peak.sum() > 20:
        return peak
    return None


def friction_points(
    smoothed: tuple[FloatArray, FloatArray],
    sample_time_s: float,
    km: float,
    p_hat: FloatArray,
    ramp: NDArray[np.bool_] | None = None,
    max_points: int = FIGURE_POINTS,
) -> FrictionPoints:
    """The samples of Fig. 3c: km*I over the angle at constant velocity, per direction.

    ``smoothed``: :func:`camplat_ident.analysis.fit.smoothed_signals`. Constant velocity is
    :func:`camplat_ident.analysis.fit.steady_directions`. Returns ``phi_range`` (of all samples),
    ``index`` and ``phi`` (every few of the steady samples, for tau_d_hat) and, per direction
    (+1, -1) driven at constant speed in 50 samples or more, ``sign``, ``speed`` (median |v|),
    ``phi`` and ``torque`` at up to ``max_points`` of its samples.
    """
    phi, cur = smoothed
    no_ramp = np.zeros(0, dtype=np.bool_)
    dirs = steady_directions(
        phi, sample_time_s, float(p_hat[0]), float(p_hat[2]), no_ramp if ramp is None else ramp
    )
    phi_range = _finite_range(phi)
    directions = []
    for sign in (1, -1):
        idx = np.flatnonzero(dirs == sign)
        if idx.size < 50:  # this direction was not driven at constant speed
            continue
        # the median of 100 000 evenly spread (contiguous: a strided index array would be a
        # second compiled specialisation of velocities, which only long logs needed)
        spread = np.ascontiguousarray(idx[:: max(1, idx.size // 100_000)])
        speed = float(np.median(np.abs(velocities(phi, spread, sample_time_s))))
        idx = idx[:: max(1, idx.size // max_points)]
        directions.append(FrictionDirection(sign, speed, phi[idx], km * cur[idx]))
    idx = np.flatnonzero(dirs)
    idx = idx[:: max(1, idx.size // max_points)]
    return FrictionPoints(phi_range, tuple(directions), idx, phi[idx])


def _peak_current(current: FloatArray) -> float:
    """max |I| over the finite samples (0 when there are none)."""
    span = _finite_range(current)
    return max(abs(span[0]), abs(span[1])) if span is not None else 0.0


def _finite_range(x: FloatArray, block: int = 1 << 20) -> tuple[float, float] | None:
    """(min, max) of the finite values of ``x`` (None: there are none), a block at a time:
    the finite values of a long log's column at once were a copy of it, 29 MB an hour."""
    lo, hi = math.inf, -math.inf
    seen = False
    for a in range(0, x.size, block):
        part = x[a : a + block]
        finite = part[np.isfinite(part)]
        if finite.size:
            seen = True
            lo, hi = min(lo, float(finite.min())), max(hi, float(finite.max()))
    return (lo, hi) if seen else None


def data_options(
    base: EstimatorOptions,
    angle: FloatArray,
    sample_time_s: float,
    current: FloatArray | None = None,
    quantum: float | None = None,
) -> EstimatorOptions:
    """The gate's thresholds and the Kalman filter's noise from the data, in the axis's own
    units (the defaults are a camera platform's: a 16-bit encoder, currents of about 1 A).
    ``quantum``: ``encoder_quantum(angle)`` where the caller has it already.

    - min_speed = max(REST_COUNTS_PER_S encoder counts per second, REST_SPEED_SHARE of the
      RMS speed): below it the axis is taken as at rest or reversing, where Coulomb friction
      is set-valued and the regression's sgn(v) is unreliable. A fixed default in rad/s would
      gate half the motion of a linear axis in m/s, or take stiction rests of a coarse encoder
      for motion.
    - a current that saturates (see :func:`saturation_level`) is gated at 99.9 % of its
      limit.
    - the Kalman filter's disturbance process noise per sample, (I_rms/t)^2 * T/t with
      t = DISTURBANCE_TIME_S: the torque disturbance's rate may change by its whole RMS
      current scale within t, whatever the drive's current and the rate (the default is a
      fixed 1e-2 (A/s)^2 per sample, a hundredth of this for a 1 A drive at 1 kHz: it made
      the Kalman velocity lag on fast axes and fast steps).
    """
    ok = np.isfinite(angle)
    finite = angle if ok.all() else angle[ok]
    del ok
    if finite.size < 3:
        return base
    step = np.diff(finite)
    step *= step  # (in place: a long log's columns are big)
    rms = float(np.sqrt(np.mean(step))) / sample_time_s
    del step
    if quantum is None:
        quantum = encoder_quantum(finite)
    threshold = max(REST_COUNTS_PER_S * quantum, REST_SPEED_SHARE * rms)
    gate = base.gate
    if math.isfinite(threshold) and threshold > 0:
        gate = dataclasses.replace(gate, min_speed_rad_s=threshold)
    kalman = base.kalman
    if current is not None:
        peak = saturation_level(current)
        if peak is not None:
            gate = dataclasses.replace(
                gate,
                saturation_current_a=min(gate.saturation_current_a, SATURATION_FRACTION * peak),
            )
        ok = np.isfinite(current)
        fin = current if ok.all() else current[ok]  # no copy of a whole column
        del ok
        i_rms = float(np.sqrt(np.mean(fin * fin))) if fin.size else 0.0
        if i_rms > 0:
            t = DISTURBANCE_TIME_S
            kalman = dataclasses.replace(
                kalman, q_tau_d_dot_a2_per_s2=(i_rms / t) ** 2 * sample_time_s / t
            )
    return dataclasses.replace(base, gate=gate, kalman=kalman)


def warm_replay(
    angle: FloatArray,
    current: FloatArray,
    axis: AxisConstants,
    options: EstimatorOptions,
    *,
    stride: int = 1,
    on_block: Callable[[int, FloatArray], None] | None = None,
) -> tuple[ReplayResult, EstimatorOptions]:
    """Replay twice: the first pass finds the scale of the axis, the second starts from it.

    The default initial guess suits a camera platform; on a 100 kg linear axis the Kalman model
    would start 10^4 times off and the early samples spoil the estimate. The second replay,
    whose result is reported (kept rows every ``stride``, every row shown to ``on_block``),
    starts from the first one's estimate when that is physical. The first pass reads at most
    WARMUP_SAMPLES samples.
    """
    head = min(angle.size, WARMUP_SAMPLES)  # enough to find the scale; a long log's tail adds
    first = replay(angle[:head], current[:head], axis, options, stride=head)  # final only
    p = first.final
    warm = options
    if np.all(np.isfinite(p)) and p[0] > 0 and first.counters.n_updates >= ASSESSMENT.min_updates:
        bounds = options.bounds.as_rows(p.size)
        clipped = [min(max(float(v), lo), hi) for v, (lo, hi) in zip(p, bounds, strict=True)]
        try:
            initial = PlantParams.from_array(np.array(clipped))
            warm = dataclasses.replace(
                options, rls=dataclasses.replace(options.rls, initial=initial)
            )
        except OptionError:
            pass
    return replay(angle, current, axis, warm, stride=stride, on_block=on_block), warm


def bounds_certificate(
    label: str,
    bounds: dict[str, tuple[float, float] | None],
    sample_time_s: float,
) -> Certificate | None:
    """:func:`camplat_ident.stability.certify` of the recommended J and d bounds, a parameter
    without bounds taking the controller's default range (as ``simulate --bounds`` and
    ``check-bounds`` read a bounds.toml that leaves it out); None when J's range is not
    positive."""
    default = BoundsOptions()
    J = bounds.get("J") or default.J_kgm2
    d = bounds.get("d") or default.d_nms_per_rad
    if not J[0] > 0:
        return None
    return certify(label, J, d, sample_time_s)


def unit_information_p0(batch: BatchEstimate, km_nm_per_a: float) -> tuple[float, ...] | None:
    """P0 = diag(1/E[phi_i^2]) of the reduced regression forms, whose row is (-v, I, -sgn(v),
    -g(phi)[, -sin(phi)]): a prior on theta0 worth one average row's information (diagonal),
    E[phi_i^2] from the batch fit's fitted samples (its v, sgn and g columns' RMS, and the
    current's RMS, the torque's over km). None when one of them is not positive and finite.

    In units of theta^2 per y^2, as the RLS's P (unit weights); the same for any km (theta and
    the row do not depend on it) and any scale of the axis. With N informative rows the prior
    weighs 1/N of the data (the unit-information prior of Kass and Wasserman, 1995).
    """
    r = batch.regressor_rms
    torque = batch.torque_rms_error / max(batch.relative_torque_error, 1e-12)
    rms = np.array([r[1], torque / km_nm_per_a, *r[2:]], dtype=np.float64)
    if not (np.all(np.isfinite(rms)) and np.all(rms > 0)):
        return None
    return tuple(float(v) for v in 1.0 / rms**2)


def batch_start(
    options: EstimatorOptions,
    batch: BatchEstimate,
    assessment: AssessmentOptions,
    sample_time_s: float,
    km_nm_per_a: float,
) -> EstimatorOptions | None:
    """The replay's options when it starts from the batch estimate, or None when that is not
    physical.

    theta0 = theta(p_batch), and the projection bounds (20) are a trust box around p_batch:
    J within a factor trust_j_factor, the others within max(trust_std std, trust_rel |p|,
    trust_torque torque RMS / regressor RMS) (:class:`AssessmentOptions`); Coulomb friction
    stays >= 0 when the batch estimate is positive. (22) and (23) then keep theta inside. The
    input filter's cut-off is the batch fit's (the motion's bandwidth against the sensor's
    noise, instead of a camera platform's 20 Hz), and so is the gate's rest speed, times
    trust_rest, where that is higher than the data's threshold; the current's timing stays
    ``RlsOptions.held_current`` (on EMPS the replay is best with it, although the batch fit
    takes the current as sampled).

    The gate also restarts the input filter after every gated sample
    and checks each row's sign against its own displacement (``GateOptions.restart_filter``,
    ``sign_check``), and its hold-off is the filter's 2 % settling time
    (:func:`camplat_ident.estimation.prefilter.settling_time_s`) instead of a camera
    platform's 50 ms: rows are offered again as soon as the restarted filter runs as in
    steady state. A small-inertia axis's step transients last a few tens of ms; a fixed
    hold-off, or a filter that still carries the residual of a rest or a reversal (many times
    the signal where sgn(v) is set-valued or wrong), left only their biased tails. On the
    tuning seeds of the sweep (benchmarks/bench_accuracy.py) the replay went from 11 to 17
    of 20 axes within the targets.

    The gate also takes the axis as at rest within one sample's Coulomb speed change,
    tau_c_hat*T/J_hat (``GateOptions.coulomb_step``): there the Kalman feedforward's deadband
    leaves the friction out and its velocity chatters across it (a small-inertia axis at
    500 Hz: tau_c*T/J = 2.5 rad/s, the velocity estimate flipping sign while the axis
    decelerates at +2 rad/s), and friction alone can stop the axis within a row.

    The covariance modification (13) is off (``RlsOptions.q`` = 0): its random walk (14) is
    the model of a drifting axis (a camera exchange), whereas the batch fit it starts from,
    and the assessment after it, take the log as one axis with constant parameters. With the
    drift model the replay's estimate was a sliding window over the last rows, and a log
    whose excitation changes over time (a chirp) was judged by its end (docs/accuracy.md,
    "Where the code's rules came from"). For the same reason the reset detector (15)-(16) is
    off: a segment is one axis (segmentation splits a continuous log at parameter changes,
    and the batch fit and the assessment take it as one), so a reset there is a false alarm,
    and after one the q = 0 RLS is least squares of the rows since, with the trust box's pull
    of its first rows (one sample misplaced by its stamp's jitter can fire it and end J at
    the box's edge). The online object and the simulator's controller keep it.

    The initial covariance of the reduced forms is the unit-information prior
    (:func:`unit_information_p0`) instead of p0*I in theta^2 (a camera platform's constant,
    whose weight against one row differs from axis to axis by the units of theta and of the
    row): with p0*I the first few updates, fewer rows than parameters, moved theta far out of
    the trust box, the projection (18) held it on a bound, and with q = 0 the RLS kept that
    projection's pull as if it were data (J -11 % where least squares of the same rows was
    within 1 %).
    """
    a = assessment
    p = batch.p
    if not (np.all(np.isfinite(p)) and p[0] > 0 and np.all(np.isfinite(batch.std))):
        return None
    rows: list[tuple[float, float]] = [(p[0] / a.trust_j_factor, p[0] * a.trust_j_factor)]
    torque = batch.torque_rms_error / max(batch.relative_torque_error, 1e-12)
    for j in range(1, p.size):  # with tau_v (harmonic) as the fifth
        reach = a.trust_torque * torque / batch.regressor_rms[j] if batch.regressor_rms[j] else 0.0
        half = max(a.trust_std * batch.std[j], a.trust_rel * abs(p[j]), reach)
        lo, hi = p[j] - half, p[j] + half
        if j == 2 and p[j] > 0:
            lo = max(lo, 0.0)
        rows.append((float(lo), float(hi)))
    try:
        initial = PlantParams.from_array(p)
        bounds = BoundsOptions(
            enabled=options.bounds.enabled,
            J_kgm2=rows[0],
            d_nms_per_rad=rows[1],
            tau_c_nm=rows[2],
            tau_u_nm=rows[3],
            **({"tau_v_nm": rows[4]} if len(rows) > 4 else {}),
        )
    except OptionError:
        return None
    gate = dataclasses.replace(
        options.gate,
        min_speed_rad_s=max(options.gate.min_speed_rad_s, a.trust_rest * batch.rest_speed),
    )
    if options.filter.enabled:
        try:
            holdoff = settling_time_s(options.filter.order, batch.noise_cutoff_hz, sample_time_s)
        except OptionError:
            return None
        gate = dataclasses.replace(
            gate,
            restart_filter=True,
            sign_check=True,
            coulomb_step=True,
            holdoff_s=min(holdoff, MAX_HOLDOFF_S),
        )
    reduced = options.rls.form in (RegressionForm.REDUCED, RegressionForm.ALIGNED)
    p0_diag = unit_information_p0(batch, km_nm_per_a) if reduced else None
    return dataclasses.replace(
        options,
        rls=dataclasses.replace(options.rls, initial=initial, q=0.0, p0_diag=p0_diag),
        bounds=bounds,
        filter=dataclasses.replace(options.filter, cutoff_hz=batch.noise_cutoff_hz),
        gate=gate,
        reset=dataclasses.replace(options.reset, enabled=False),
    )


class _Updates:
    """The informative updates of a replay, gathered block by block (replay's ``on_block``):
    sample index, p_hat (float32, 16 bytes instead of the 184 of a full output row) and the
    a-priori error, and how many had a positive velocity estimate; and p_hat after each
    sample of ``watch`` (``watched``, NaN until seen). p_hat has ``n_params`` entries (5
    with the harmonic model's tau_v)."""

    def __init__(
        self, n_samples: int, watch: NDArray[np.int64] | None = None, n_params: int = 4
    ) -> None:
        # every reset: (its sample, informative updates before it, p_hat just before it)
        self.resets: list[tuple[int, int, FloatArray]] = []
        self._resets = 0.0
        self._cols: Any = (
            slice(kernel.OUT_J, kernel.OUT_TU + 1)
            if n_params == 4
            else list(kernel.OUT_P_COLUMNS[:n_params])
        )
        self._last_p = np.full(n_params, np.nan)
        self.watch = np.zeros(0, dtype=np.int64) if watch is None else watch
        self.watched = np.full((self.watch.size, n_params), np.nan)
        self.index: NDArray[np.signedinteger[Any]] = np.empty(
            n_samples, dtype=np.int64 if n_samples >= 2**31 else np.int32
        )
        # pages touched only when written
        self.p = np.empty((n_samples, n_params), dtype=np.float32)
        self.eps = np.empty(n_samples, dtype=np.float32)
        self.count = 0
        self.n_positive_velocity = 0

    def __call__(self, k0: int, rows: FloatArray) -> None:
        upd = np.flatnonzero(rows[:, kernel.OUT_UPDATED] == 1.0)
        c, m = self.count, upd.size
        self.index[c : c + m] = upd + k0
        self.p[c : c + m] = rows[upd][:, self._cols]
        self.eps[c : c + m] = rows[upd, kernel.OUT_EPS]
        self.n_positive_velocity += int((rows[upd, kernel.OUT_VEL] > 0).sum())
        self.count += m
        resets = rows[:, kernel.OUT_RESETS]
        if rows.shape[0] and resets[-1] > self._resets:
            for i in np.flatnonzero(np.diff(np.concatenate([[self._resets], resets])) > 0):
                before = rows[i - 1, self._cols] if i else self._last_p
                self.resets.append((k0 + int(i), c + int((upd < i).sum()), before.copy()))
        if rows.shape[0]:
            self._resets = float(resets[-1])
            self._last_p = rows[-1, self._cols].copy()
        if self.watch.size:
            seen = (self.watch >= k0) & (self.watch < k0 + rows.shape[0])
            self.watched[seen] = rows[self.watch[seen] - k0][:, self._cols]


def _replay_statistics(
    updates: _Updates,
    result: ReplayResult,
    *,
    time_s: FloatArray,
    ramp_mask: NDArray[np.bool_] | None,
    axis: AxisConstants,
    options: EstimatorOptions,
    a: AssessmentOptions,
) -> ReplayStatistics:
    """The estimate, its spread and its drift over the replay's converged half."""
    n_p = updates.p.shape[1]
    n_upd = updates.count
    upd_idx: NDArray[np.signedinteger[Any]] = updates.index[:n_upd]
    p_hat = result.final
    # resets in the last quarter of the updates: the estimate after them has not converged
    # again (the convergence check compares with the estimate at three quarters), so the
    # estimate before the first of them is reported
    tail = n_upd - max(a.min_updates, n_upd // 4)
    late = [r for r in updates.resets if r[1] > tail and np.all(np.isfinite(r[2]))]
    warning = None
    if late:
        at, before, p_before = late[0]
        p_hat = np.asarray(p_before, dtype=np.float64)
        warning = (
            f"{len(late)} reset(s) from {time_s[at] - time_s[0]:.3f} s into the segment left "
            f"{n_upd - before} of {n_upd} informative updates after them; the estimate before "
            "them is reported"
        )
    # converged half of the updates (one parameter at a time: a long log's columns are big)
    half = n_upd // 2
    p_conv = updates.p[half:n_upd]  # float32 view
    n_conv = p_conv.shape[0]
    e = updates.eps[half:n_upd].astype(np.float64)
    sigma2 = float(np.mean(e**2)) if e.size else math.nan
    tau_int = _integrated_autocorrelation(e)
    del e
    ramp = ramp_mask[upd_idx[half:]] if ramp_mask is not None else None
    by_phase = (
        ramp is not None and a.phase_share[0] * n_conv < ramp.sum() < a.phase_share[1] * n_conv
    )
    s_traj = np.full(n_p, np.nan)
    shift = np.zeros(n_p)
    shift_basis = "none"
    if n_upd >= 2 * a.min_updates:
        shift_basis = "step vs ramp phases" if by_phase else "halves of the converged part"
    for j in range(n_p):
        col = p_conv[:, j].astype(np.float64)  # a copy: the medians may reorder it
        if n_conv > 1:
            s_traj[j] = col.std()
        if shift_basis == "step vs ramp phases" and ramp is not None:
            parts = (col[ramp], col[~ramp])
        elif shift_basis != "none":
            parts = (col[: n_conv // 2], col[n_conv // 2 :])
        else:
            continue
        shift[j] = abs(
            float(np.median(parts[0], overwrite_input=True))
            - float(np.median(parts[1], overwrite_input=True))
        )
    G = _p_jacobian(result.theta, axis, options)
    cov_p = sigma2 * tau_int * (G @ result.covariance @ G.T)
    return ReplayStatistics(
        p_hat=p_hat,
        late_reset_warning=warning,
        n_updates=n_upd,
        sigma2=sigma2,
        tau_int=tau_int,
        s_cov=np.sqrt(np.clip(np.diag(cov_p), 0.0, None)),
        s_traj=s_traj,
        shift=shift,
        shift_basis=shift_basis,
        p_late=updates.p[int(0.75 * n_upd)].astype(np.float64) if n_upd else None,
        positive_share=updates.n_positive_velocity / n_upd if n_upd else 0.0,
    )


def _fit_measures(
    stats: ReplayStatistics,
    window_p: FloatArray,
    *,
    angle_rad: FloatArray,
    current_a: FloatArray,
    axis: AxisConstants,
    offset_cos: bool,
    cutoff_hz: float,
    gate_rad_s: float,
    form: int,
    ramp_mask: NDArray[np.bool_] | None,
    starts: NDArray[np.int64],
    length: int,
) -> tuple[SegmentFit, FrictionPoints, list[CompareWindow], ResidualAutocorrelation | None]:
    """How well the estimate explains the segment: the torque and free-run fits, Fig. 3c's
    samples, the compare windows (each with the online estimate ``window_p`` at its start)
    and the residual's autocorrelation."""
    p_hat, T, km = stats.p_hat, axis.sample_time_s, axis.km_nm_per_a
    oc, fc = offset_cos, cutoff_hz
    torque, free_run, friction, compare = _smoothed_measures(
        p_hat, window_p, km, angle_rad, current_a,
        T=T, offset_cos=oc, cutoff_hz=fc, gate_rad_s=gate_rad_s, ramp_mask=ramp_mask,
        starts=starts, length=length,
    )  # fmt: skip
    residual, force_error = _unsmoothed_measures(
        p_hat, km, angle_rad, current_a, T, oc, fc, gate_rad_s
    )
    sigma2 = stats.sigma2
    fit = SegmentFit.of(
        one_step_rms_error=math.sqrt(sigma2) if np.isfinite(sigma2) else math.nan,
        one_step_error_unit="rad/s^2" if form != 0 else "rad",
        torque=torque,
        free_run=free_run,
        compare_fit_percent=tuple(w.fit_percent for w in compare),
        benchmark_relative_force_error=force_error,
    )
    return fit, friction, compare, residual


def _unsmoothed_measures(
    p_hat: FloatArray,
    km: float,
    angle_rad: FloatArray,
    current_a: FloatArray,
    T: float,
    offset_cos: bool,
    cutoff_hz: float,
    gate_rad_s: float,
) -> tuple[ResidualAutocorrelation | None, float]:
    """The fit measures that filter the signals their own way: the residual's
    autocorrelation and the EMPS benchmark's relative force error."""
    residual = residual_autocorrelation(
        p_hat, km, angle_rad, current_a,
        sample_time_s=T, offset_cos=offset_cos, cutoff_hz=cutoff_hz, min_speed=gate_rad_s,
    )  # fmt: skip
    force_error = benchmark_force_error(
        p_hat, km, angle_rad, current_a, sample_time_s=T, offset_cos=offset_cos
    )
    return residual, force_error


def _smoothed_measures(
    p_hat: FloatArray,
    window_p: FloatArray,
    km: float,
    angle_rad: FloatArray,
    current_a: FloatArray,
    *,
    T: float,
    offset_cos: bool,
    cutoff_hz: float,
    gate_rad_s: float,
    ramp_mask: NDArray[np.bool_] | None,
    starts: NDArray[np.int64],
    length: int,
) -> tuple[TorqueFit, FreeRunFit, FrictionPoints, list[CompareWindow]]:
    """The fit measures that take the smoothed signals (:func:`smoothed_signals`): the
    torque and free-run fits, Fig. 3c's samples and the compare windows."""
    smoothed = smoothed_signals(angle_rad, current_a, T, cutoff_hz)
    oc, fc = offset_cos, cutoff_hz
    torque = torque_fit(
        p_hat, km, angle_rad, current_a,
        sample_time_s=T, offset_cos=oc, cutoff_hz=fc, min_speed=gate_rad_s, smoothed=smoothed,
    )  # fmt: skip
    free_run = free_run_fit(
        p_hat, km, angle_rad, current_a,
        sample_time_s=T, offset_cos=oc, cutoff_hz=fc, window_s=FREE_RUN_WINDOW_S,
        smoothed=smoothed,
    )  # fmt: skip
    friction = friction_points(smoothed, T, km, p_hat, ramp_mask)
    compare = compare_windows(
        window_p, km, angle_rad, current_a,
        sample_time_s=T, offset_cos=oc, cutoff_hz=fc, starts=starts, length=length,
        smoothed=smoothed,
    )  # fmt: skip
    return torque, free_run, friction, compare


TIED_STD_RATIO = 10.0  # a parameter's std this many times its std with the others known ...
TIED_RELATIVE_STD = 0.025  # ... and a relative std above this (2 std: 5 %, issue 11's J target)


def collinearity_warning(batch: BatchEstimate, names: tuple[str, ...]) -> str | None:
    """A warning when the batch fit's parameters are determined only together: those whose
    std is at least TIED_STD_RATIO times what it would be with the others known (the square
    root of the variance inflation, cov_jj (cov^-1)_jj) and whose relative std is above
    TIED_RELATIVE_STD; None when there are fewer than two or the covariance is singular."""
    cov = np.asarray(batch.cov, dtype=np.float64)
    p = np.asarray(batch.p, dtype=np.float64)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not (np.isfinite(cov).all() and np.all(std > 0) and np.all(p != 0)):
        return None
    try:
        inflation = np.sqrt(np.diag(cov) * np.diag(np.linalg.inv(cov)))
    except np.linalg.LinAlgError:
        return None
    rel = std / np.abs(p)
    tied = np.flatnonzero((inflation >= TIED_STD_RATIO) & (rel > TIED_RELATIVE_STD))
    if tied.size < 2:
        return None
    corr = cov[np.ix_(tied, tied)] / np.outer(std[tied], std[tied])
    r = float(np.max(np.abs(corr - np.diag(np.diag(corr)))))
    listed = ", ".join(f"{names[j]} +-{200 * rel[j]:.2g} %" for j in tied)
    return (
        f"the batch fit determines {', '.join(names[j] for j in tied)} only together "
        f"(correlations up to {r:.4f}; each {float(np.min(inflation[tied])):.3g} or more "
        f"times less certain than with the others known): {listed} (2 std); the bounds are "
        "that wide for it. Excite the axis so that they act differently (other speeds, "
        "accelerations, positions or directions)"
    )


def ripple_warning(ripple: Ripple) -> str:
    """The warning for a ripple whose columns are mostly an unbalance at a phase's."""
    return (
        f"the batch fit found a position ripple sin(n phi), n = {ripple.per_rad:.3g} per rad "
        f"({ripple.periods:.2g} over the motion's span), but it is mostly what an unbalance "
        "at a phase, tau_v*sin(phi), would add: if the axis has one, analyze with "
        "--offset-model harmonic (or --no-ripple to fit without the ripple)"
    )


def assess_segment(
    label: str,
    log: str,
    *,
    time_s: FloatArray,
    angle_rad: FloatArray,
    current_a: FloatArray,
    reference_rad: FloatArray | None,
    axis: AxisConstants,
    options: EstimatorOptions,
    truth: dict[str, float] | None = None,
    facts: dict[str, Any] | None = None,
    max_rows: int | None = MAX_KEPT_ROWS,
    assessment: AssessmentOptions = ASSESSMENT,
    ripple: bool = True,
    executor: Executor | None = None,
) -> SegmentAnalysis:
    """Replay a segment (warm-started, gate from the data) and assess the result.

    The phases: the options from the data, the batch reference fit, the replay (from the
    batch fit, else warm-started) with its cold start, the statistics of its updates
    (:func:`_replay_statistics`), the fit measures (:func:`_fit_measures`), identifiability
    and bounds (:func:`camplat_ident.analysis.bounds.identify`) and the bounds' stability
    certificate.

    ``ripple``: the batch fit searches its residual for a position ripple
    (``BatchOptions.ripple``); the replay and the fit measures then see the current with it
    taken off.

    The statistics use every sample; the replay outputs kept in the result are every
    stride-th row, at most ``max_rows`` (and the last; None: every row), so memory does not
    grow with the log.

    ``executor``: the caller's second process, which takes a share of the batch fit (None:
    all here; the same analysis, to the bit).
    """
    a = assessment
    T = axis.sample_time_s
    # of the finite samples: the gate's, and the batch fit's where no sample is missing
    quantum = encoder_quantum(angle_rad)
    options = data_options(options, angle_rad, T, current_a, quantum)
    n_samples = angle_rad.size
    offset_model = options.rls.offset_model
    names = offset_model.names
    offset_cos = offset_model != OffsetModel.CONST  # the harmonic model has cos(phi) too
    batch = batch_estimate(
        angle_rad,
        current_a,
        T,
        axis.km_nm_per_a,
        offset_cos,
        BatchOptions(saturation_current_a=options.gate.saturation_current_a, ripple=ripple),
        harmonic=offset_model == OffsetModel.HARMONIC,
        quantum=quantum,
        executor=executor,
    )
    unphysical = ""
    if batch is not None and not is_physical(batch):
        # a negative inertia is no reference: not the replay's start, nor the configuration's
        # estimate, nor the bounds' information
        unphysical = (
            "the batch fit's estimate is not physical ("
            + ", ".join(f"{n} = {v:.4g}" for n, v in zip(names, batch.p, strict=True))
            + "): it is not used (no batch reference for this segment; the replay runs "
            "without its start and trust box)"
        )
        batch = None
    # the replay and the fit measures see the current with the batch fit's ripple taken off
    # (a cogging-compensation table); the cold start is the platform's, without it
    current = current_a
    if batch is not None and batch.ripple is not None:
        current = compensated_current(current_a, angle_rad, batch.ripple, axis.km_nm_per_a)
    length = round(FREE_RUN_WINDOW_S / T)
    starts = window_starts(n_samples, length)
    # the compare windows are simulated with the estimate before their first sample
    updates = _Updates(n_samples, np.maximum(starts - 1, 0), len(names))
    stride = 1 if max_rows is None else max(1, math.ceil(n_samples / max(max_rows, 2)))
    head = min(n_samples, WARMUP_SAMPLES)
    cold = replay(
        angle_rad[:head],
        current_a[:head],
        axis,
        options,
        stride=max(1, math.ceil(head / FIGURE_POINTS)),
    )
    started = batch_start(options, batch, a, T, axis.km_nm_per_a) if batch is not None else None
    if started is not None:
        options = started
        result = replay(angle_rad, current, axis, options, stride=stride, on_block=updates)
    else:
        result, options = warm_replay(
            angle_rad, current, axis, options, stride=stride, on_block=updates
        )
    ramp_mask = ramp_phases(reference_rad, T)
    stats = _replay_statistics(
        updates, result, time_s=time_s, ramp_mask=ramp_mask, axis=axis, options=options, a=a
    )
    window_p = updates.watched
    del updates  # the fits below need the memory
    fit, friction, compare, residual = _fit_measures(
        stats,
        window_p,
        angle_rad=angle_rad,
        current_a=current,
        axis=axis,
        offset_cos=offset_cos,
        cutoff_hz=batch.noise_cutoff_hz if batch is not None else options.filter.cutoff_hz,
        gate_rad_s=options.gate.min_speed_rad_s,
        form=options.rls.form,
        ramp_mask=ramp_mask,
        starts=starts,
        length=length,
    )
    # in both directions: the replay's updates or, where there is one, the batch fit's samples
    # (whose information decides identifiability then)
    shares = (stats.positive_share, batch.positive_share if batch is not None else math.nan)
    both_directions = any(a.direction_share[0] < s < a.direction_share[1] for s in shares)
    verdict = identify(
        stats,
        fit,
        batch,
        result,
        names=names,
        p0=np.array(options.rls.p0_diag or (options.rls.p0,)),
        both_directions=both_directions,
        peak_torque=axis.km_nm_per_a * _peak_current(current_a),
        a=a,
    )
    n_upd = stats.n_updates
    warnings = [stats.late_reset_warning] if stats.late_reset_warning else []
    if unphysical:
        warnings.append(unphysical)
    warnings += verdict.warnings
    tied = collinearity_warning(batch, names) if batch is not None else None
    if tied:
        warnings.append(tied)
    found = batch.ripple if batch is not None else None
    if found is not None and found.like_an_unbalance and offset_model != OffsetModel.HARMONIC:
        warnings.append(ripple_warning(found))
    if n_upd < a.min_updates and batch is not None and batch.n_fitted >= a.min_updates:
        warnings.append(
            f"the replay updated on only {n_upd} of {n_samples} samples (axis at rest, "
            "saturated or constant current): its estimate is not trustworthy; the batch fit's "
            f"{batch.n_fitted} samples decide the bounds"
        )
    elif n_upd < a.min_updates:
        warnings.append(
            f"only {n_upd} of {n_samples} samples were informative (axis at rest, saturated "
            "or constant current): estimates are not trustworthy"
        )
    bounds = verdict.bounds
    certificate = bounds_certificate(label, bounds, T)
    if certificate is not None and not certificate.certified:
        warnings.append(
            f"the recommended bounds do not certify a stable controller ({certificate.reason}); "
            "they are flagged, not narrowed: identify again with more excitation or run "
            "check-bounds on narrower bounds"
        )
    return SegmentAnalysis(
        label=label,
        log=log,
        axis=axis,
        offset_model=offset_model,
        time_s=time_s,
        angle_rad=angle_rad,
        current_a=current_a,
        reference_rad=reference_rad,
        replay=result,
        estimate=verdict.estimate,
        std=verdict.std,
        bounds=bounds,
        fit=fit,
        quality=SegmentQuality(
            n_updates=n_upd,
            update_fraction=n_upd / max(n_samples, 1),
            resets=int(result.counters.n_resets),
            nonfinite_samples=int(result.counters.n_nonfinite),
            both_directions=both_directions,
            error_correlation_samples=stats.tau_int,
            shift_basis=stats.shift_basis,
            model_error_allowance=verdict.allowance,
            information_basis="batch covariance" if batch is not None else "replay",
            parameters=verdict.quality,
        ),
        warnings=tuple(warnings),
        truth=truth,
        facts={**(facts or {}), "encoder_quantum": quantum},
        friction=friction,
        batch=batch,
        certificate=certificate,
        cold_start=cold,
        compare=tuple(compare),
        residual=residual,
    )
