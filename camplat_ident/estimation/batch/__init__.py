"""Batch reference estimate of (J, d, tau_c, tau_u): the EMPS benchmark's IDIM-LS for any axis.

With the harmonic offset model (``harmonic=True``) p is (J, d, tau_c, tau_u, tau_v) and W has
a fifth column, sin(phi) filtered as cos(phi) is. The recursive pipeline of the paper is what
the platform computes online; this package computes, from the same segment, the estimate an
identification engineer would compute offline, as a reference beside it (and as the replay's
starting point and trust box in ``analyze``). Everything is in the axis's own units: a linear
axis (m, N, kg) works the same way. How each rule was chosen, with its figures: docs/accuracy.md
and docs/speed.md, "Batch reference: how its rules were chosen".

1. **Cut-off from the data** (:mod:`.spectrum`). The angle's power spectrum (Welch) against its
   noise floor (the median level of the top fifth of the band, never below the encoder's
   quantisation noise q^2/12): the cut-off is the highest frequency at which the spectrum,
   smoothed over a sixth of an octave (at least 9 bins), still stands ``snr`` (100) times above
   the floor, clipped to [rate/1000, rate/5]. It follows the motion's bandwidth and the
   sensor, not a fixed 20 Hz.
2. **Zero-phase filtering** (:mod:`.columns`): a Butterworth low-pass (order 4) forward and
   backward on the angle and on the current; for the linear terms of the model the filtered
   signals obey the model exactly, whatever the cut-off (the same filter on both sides).
3. **Central differences** of the filtered angle give velocity and acceleration. The sign of
   the velocity in the Coulomb column comes from the angle through a low-pass whose impulse
   response is positive (two first-order sections forward and backward, corner at
   ``sign_bandwidth`` times the cut-off): its velocity has the sign of the motion wherever the
   motion is monotone over the kernel's few ms. The Butterworth's velocity rings before and
   after every start and reversal (its kernel has negative lobes), and its wrong signs,
   filtered, reached the fitted samples.
4. **Masks** (:mod:`.columns`). Samples at rest (|v| below a threshold from the velocity noise
   of the filtered angle) and within a few filter time constants of rest, of a reversal, of a
   non-finite sample, of a saturated current and of the segment's ends are left out: there
   sgn(v) of the filtered angle is not the filtered sgn(v), and Coulomb friction is set-valued.
   Where the saturated samples' margins leave too few to fit, they are fitted (with a note): a
   current clipped at its limit is what the drive was asked for. So with samples missing one
   at a time (lost messages): where their margins leave too few, they are interpolated and
   fitted (with a note); where they would leave out more than ``gap_margin_share`` of the
   samples (a slow motion's low cut-off has long margins), the fit with them interpolated is
   taken where its covariance's determinant is the smaller (the current of a chattering axis
   cannot be interpolated: its interpolated samples add more residual than information).
   **Unseen reversals** (``unseen_reversals``): a stiff controller on a coarse encoder makes
   the current chatter (a limit cycle), and the axis reverses between the encoder's counts
   while the filtered angle's speed keeps one sign. Above the cut-off J dv/dt ~ km I, so the
   speed the filtered angle does not see at k is at most km u_k / J, u_k the largest
   |x - LP x| within a reversal margin of k (x the integral of the current about its mean, LP
   the fit's low-pass). Samples whose filtered speed is not above that are left out and the
   fit is made again with the new J (at most ``UNSEEN_ITERATIONS`` times, until the mask no
   longer changes or J moves by at most ``UNSEEN_TOLERANCE`` of itself; a J <= 0 is never
   taken); the delay's fit does the same in amperes. Friction and the current's noise only
   make u larger (more left out); where no sample is left out the fit is the same to the bit.
5. **Least squares** (:mod:`.least_squares`) km*I_f = W p with W = (acc, v, sgn(v), g(phi)),
   columns scaled to unit RMS for the condition number; the covariance is the sandwich
   (W'W)^-1 (sum_b s_b s_b') (W'W)^-1 over contiguous blocks b of the fitted samples,
   s_b = W_b' e_b: the residual's correlation is taken into account without a model of it.
   **The current's timing** is a delay: the torque the central differences at t_k see is the
   current delta samples earlier, (1 - delta) I_k + delta I_{k-1} (0: sampled at the instant;
   0.5: held over [t_k, t_{k+1}), a commanded current). Linear in delta, it is fitted in
   closed form, clipped to [0, 1], by least squares of the filtered current in amperes (so km
   cannot change it) on (W, its backward difference). The fit uses the nearer of 0 and 0.5
   (``timing`` "nearest", default: the fitted delta scatters with the model error at
   reversals and rests, and rounding it costs less) or delta itself ("fitted").
6. **Instrumental variables** (IDIM-IV, :mod:`.iv`, default on): the instruments are the same
   regressors computed from the model's own simulation, restarted from the filtered measured
   state every window and driven by the logged current: noise-free, so uncorrelated with the
   noise of the measured acceleration, which biases least squares towards a smaller inertia
   (a long log: every k-th window). Iterated from the LS estimate (at most ``iv_iterations``,
   fewer once a step moves no parameter by 1e-3); kept only when its solves succeed, its
   simulation stays physical, its model simulates the windows at most
   ``iv_max_simulation_ratio`` times worse than the LS estimate's (a model that simulates the
   log worse does not describe the data better) and no parameter's std exceeds
   ``iv_max_std_ratio`` times its LS std (beyond it the instruments hardly correlate with a
   combination of the regressors: weak instruments).
7. **Position ripple** (:mod:`.position_ripple`, ``ripple``): the plain fit's residual is
   searched for a torque a sin(n phi) + b cos(n phi) (cogging, a gear's or bearing's ripple;
   :mod:`camplat_ident.estimation.ripple`). One that explains at least ``ripple_min_share`` of
   the residual, passes its F test and is not mostly in the span of W (a half-period candidate
   can stand for model error) is fitted with W; its torque, filtered as the torque is, is
   taken off and steps 5-6 fit the rest. It is kept only when the model so fitted simulates
   the instruments' windows better than the fit without it.
8. **The cut-off checked by simulation** (:mod:`.selection`, ``cutoff_factors``, without a
   given ``cutoff_hz``). The spectral cut-off is where the motion sinks into the sensor's
   noise; on a coarse encoder that is low, close to the closed loop's own bandwidth, and there
   sgn(v) and the rests' margins are far from the filtered model. So the fit is also made at
   1.5, 2, 3, 4 and 6 times it (at most rate/5) and each model is simulated as the validation
   of an identification is: driven by the logged current (timed as its fit timed it),
   restarted every ``SELECTION_PERIODS`` periods of the spectral cut-off from the angle
   through a zero-phase low-pass and its velocity, with Coulomb friction that sticks, against
   the logged angle. A higher cut-off replaces the spectral one only when its model's RMS
   angle error is ``selection_margin`` times smaller, or the spectral one's model is not
   physical: the errors are not monotone in the cut-off and the least of five is compared with
   one, so the margin keeps the spectral cut-off where the others are about as good. The
   criterion does not depend on the cut-off and reads the quantity the model is for; the
   torque residual cannot judge it, each cut-off's being that of differently filtered signals.
   A log longer than ``SELECTION_WINDOWS`` windows (or ``SELECTION_SAMPLES`` samples) is
   compared on its head (in the caller's second process, when it gives an executor, while
   this process fits the whole log; here those it has not begun), and fitted whole at the
   cut-off chosen, taken only when that fit is physical too.
9. **Confounders**: the regression with the columns of torques the model lacks
   (:mod:`camplat_ident.estimation.confounders`) on a subsample of the fitted rows.

A long log costs two columns of its length, the filtered angle and torque, and two bytes a
sample for the masks and the velocity's signs: sgn(v) and g are filtered block by block and
kept at the fitted samples only, the spectrum is averaged a few segments at a time, the normal
equations and the block scores are compiled passes (:mod:`.kernels`), the instruments are
simulated only in the windows they are used in. Where more than ``FIT_SAMPLES`` samples would
enter the fit, those of one block of ``FIT_BLOCK`` in each run of k do (k the least that leaves
at most so many; the block's place in each run varied so that a motion repeating every k
blocks is not seen at one phase; a note says so). The filtering is the whole log's, and beyond
a few hundred thousand samples the estimate's spread is far below its model error.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from camplat_ident.estimation.batch.columns import (
    _delay,
    _fill_gaps,
    _filter_angle,
    _filter_torque,
    _Fit,
    _hold,
    _margins,
    _thinned,
    _unseen_speed,
    _valid_samples,
    motion_signs,
    sign_filter,
)
from camplat_ident.estimation.batch.iv import (
    _checked,
    _instrumental_step,
    _instruments,
    _simulation_error,
)
from camplat_ident.estimation.batch.kernels import ROW_BLOCK, _iv_windows, fitted_in, rows_at
from camplat_ident.estimation.batch.least_squares import (
    _NO_INSTRUMENTS,
    _covariance,
    _current_timing,
    _Instruments,
    _least_squares,
    _sample_rows,
    _without_unseen_reversals,
    fit_delay,
)
from camplat_ident.estimation.batch.options import (
    CHECK_SAMPLES,
    FIT_BLOCK,
    FIT_SAMPLES,
    IV_SAMPLES,
    MIN_FITTED,
    MIN_SELECTION_WINDOW,
    N_P,
    PSD_MAX_SAMPLES,
    PSD_SEGMENT,
    RIPPLE_CHECK_SAMPLES,
    SELECTION_PERIODS,
    SELECTION_SAMPLES,
    SELECTION_STATE,
    SELECTION_WINDOWS,
    SMOOTH_BINS,
    TIMING_SAMPLES,
    TIMINGS,
    UNSEEN_ITERATIONS,
    UNSEEN_TOLERANCE,
    BatchEstimate,
    BatchOptions,
    BoolArray,
    FloatArray,
)
from camplat_ident.estimation.batch.position_ripple import _ripple_step
from camplat_ident.estimation.batch.selection import (
    _selected_cutoff,
    _SelectionPlan,
    _SimulationCheck,
    _Trial,
    head_trial,
    is_physical,
)
from camplat_ident.estimation.batch.spectrum import (
    _spectral_cutoff,
    _welch,
    choose_cutoff,
    encoder_quantum,
)
from camplat_ident.estimation.confounders import candidate_columns, confounders
from camplat_ident.estimation.iir import butter_sos

if TYPE_CHECKING:
    from concurrent.futures import Executor, Future

# the names of the single module this package was, the private ones those the tests read
__all__ = [
    "CHECK_SAMPLES",
    "FIT_BLOCK",
    "FIT_SAMPLES",
    "IV_SAMPLES",
    "MIN_FITTED",
    "MIN_SELECTION_WINDOW",
    "N_P",
    "PSD_MAX_SAMPLES",
    "PSD_SEGMENT",
    "RIPPLE_CHECK_SAMPLES",
    "ROW_BLOCK",
    "SELECTION_PERIODS",
    "SELECTION_SAMPLES",
    "SELECTION_STATE",
    "SELECTION_WINDOWS",
    "SMOOTH_BINS",
    "TIMINGS",
    "TIMING_SAMPLES",
    "UNSEEN_ITERATIONS",
    "UNSEEN_TOLERANCE",
    "BatchEstimate",
    "BatchOptions",
    "BoolArray",
    "FloatArray",
    "_Instruments",
    "_SelectionPlan",
    "_SimulationCheck",
    "_checked",
    "_delay",
    "_fill_gaps",
    "_filter_angle",
    "_hold",
    "_instruments",
    "_iv_windows",
    "_margins",
    "_simulation_error",
    "_thinned",
    "_unseen_speed",
    "_welch",
    "batch_estimate",
    "choose_cutoff",
    "encoder_quantum",
    "fit_delay",
    "fitted_in",
    "is_physical",
    "motion_signs",
    "rows_at",
    "sign_filter",
]


def batch_estimate(
    angle: FloatArray,
    current: FloatArray,
    sample_time_s: float,
    km: float,
    offset_cos: bool = True,
    options: BatchOptions | None = None,
    held_current: bool | None = None,
    *,
    harmonic: bool = False,
    quantum: float | None = None,
    current_delay: float | None = None,
    executor: Executor | None = None,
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
        at t_k sees is then (I_{k-1} + I_k)/2 (a delay of 0.5 samples). False: I_k is the
        current at t_k (delay 0). None (default): the delay is fitted (package docstring, after
        step 5; ``BatchOptions.timing``, ``BatchEstimate.current_delay``).
    harmonic : bool
        The harmonic offset model: tau_u*cos(phi) + tau_v*sin(phi) (``offset_cos`` is then
        taken as True), p = (J, d, tau_c, tau_u, tau_v).
    quantum : float or None
        ``encoder_quantum(angle)`` where the caller has it (used when no angle sample is
        missing: the gap-filled angle's quantum is the angle's then).
    current_delay : float or None
        The current's delay in samples (>= 0, linearly interpolated); given, it overrides
        ``held_current`` and nothing is fitted.
    executor : concurrent.futures.Executor or None
        The caller's second process: a long log's cut-off trials on its head (step 8) are
        made there, one job each, while this process fits the whole log, and here those not
        begun by then. None: all here, after it (the same estimate, to the bit).

    Returns
    -------
    BatchEstimate or None
        None when fewer than 50 samples (or fewer than 10 per parameter) can be fitted, or the
        regressor is singular (e.g. motion in one direction only leaves tau_c and a constant
        offset inseparable). When that is so only because of the samples at or above
        ``BatchOptions.saturation_current_a`` and their margins, the fit is made with them
        (a note says so): a current clipped at its limit is what the drive was asked for.
        When it is so because of the margins around samples missing one at a time (lost
        messages), the fit is made with those linearly interpolated (a note says so); so
        too where those margins would leave out more than ``gap_margin_share`` of the samples
        and the interpolated fit is the more precise (the smaller covariance determinant).
    """
    opts = options or BatchOptions()
    fitted = _Fitting(
        float(sample_time_s), km, offset_cos, held_current, harmonic, quantum, current_delay
    )
    if opts.cutoff_hz is not None:
        return fitted(angle, current, opts)
    # the trials on a long log's head need only the spectral cut-off: the second process
    # makes them, one job a cut-off, while this one fits the whole log, and this one then
    # makes those not yet begun (_SelectionPlan.cutoffs); a log of at most SELECTION_WINDOWS
    # of the shortest windows is compared whole, here
    jobs: list[Future[_Trial]] = []
    f0 = math.nan
    cutoffs: tuple[float, ...] = ()
    if executor is not None and np.asarray(angle).size > SELECTION_WINDOWS * MIN_SELECTION_WINDOW:
        a = np.asarray(angle, dtype=np.float64)
        f0 = _spectral_cutoff(a, sample_time_s, opts, quantum, np.empty(a.size))[0]
        head_plan = _SelectionPlan.of(f0, angle, current, sample_time_s, opts)
        if head_plan.higher and not head_plan.whole:
            head = (*head_plan.head(), head_plan.check(km, offset_cos or harmonic))
            cutoffs = head_plan.cutoffs
            jobs = [executor.submit(head_trial, *head, fitted, opts, f) for f in cutoffs]
    result = fitted(angle, current, opts)
    if result is None:
        for job in jobs:
            job.cancel()
        return None
    plan = _SelectionPlan.of(result.cutoff_hz, angle, current, sample_time_s, opts)
    there: list[_Trial] | None = None  # the head's trials, made here or in the second process
    # all are made here where the whole log's cut-off is another (its fit was of gap-filled
    # samples)
    if jobs and f0 == result.cutoff_hz and not plan.whole:
        made = {i: head_trial(*head, fitted, opts, cutoffs[i]) for i in _taken(jobs)}
        there = [made[i] if i in made else job.result() for i, job in enumerate(jobs)]
    else:
        for job in jobs:
            job.cancel()
    return _selected_cutoff(result, plan, fitted, km, offset_cos or harmonic, opts, there)


def _taken(jobs: list[Future[_Trial]]) -> list[int]:
    """The jobs not yet begun, cancelled, the last first: this process makes them."""
    return [i for i in range(len(jobs) - 1, -1, -1) if jobs[i].cancel()]


@dataclass(frozen=True)
class _Fitting:
    """The fit of one segment at the options given (:func:`_batch_estimate`), made again with
    the saturated samples, and then with the samples missing one at a time interpolated,
    where it cannot be made without them or (when more precise) their margins would leave
    out most samples; a record rather than a closure, so that it goes to a second process
    with the head's trials."""

    sample_time_s: float
    km: float
    offset_cos: bool
    held_current: bool | None
    harmonic: bool
    quantum: float | None
    current_delay: float | None

    def _estimate(self, a: FloatArray, c: FloatArray, o: BatchOptions) -> BatchEstimate | None:
        return _batch_estimate(
            a,
            c,
            self.sample_time_s,
            self.km,
            self.offset_cos,
            self.held_current,
            self.harmonic,
            self.quantum,
            self.current_delay,
            o,
        )

    def __call__(self, a: FloatArray, c: FloatArray, o: BatchOptions) -> BatchEstimate | None:
        result = _with_saturated(self._estimate, a, c, o)
        share = 0.0
        if result is not None:
            margin = _margins(result.cutoff_hz, self.sample_time_s, o)[0]
            share = _share_near_single_gaps(a, c, margin)
            if share <= o.gap_margin_share:
                return result
        filled = _single_gaps_filled(a, c)
        if filled is None:
            return result
        refit = _with_saturated(self._estimate, filled[0], filled[1], o)
        if refit is None or (result is not None and not _more_precise(refit, result)):
            return result  # a chattering current, interpolated, costs more than it adds
        why = (
            "too few samples to fit"
            if result is None
            else f"{share:.0%} of the samples would be left out"
        )
        note = (
            f"{why} with margins around the {filled[2]} samples missing one at a time (lost "
            "messages); fitted with them linearly interpolated"
        )
        return replace(refit, notes=(*refit.notes, note))


def _with_saturated(
    estimate: Callable[[FloatArray, FloatArray, BatchOptions], BatchEstimate | None],
    angle: FloatArray,
    current: FloatArray,
    opts: BatchOptions,
) -> BatchEstimate | None:
    """``estimate(angle, current, opts)``, or, when that is None only because of the
    saturated samples and their margins, the fit with them (and a note)."""
    result = estimate(angle, current, opts)
    if result is not None or not math.isfinite(opts.saturation_current_a):
        return result
    c = np.asarray(current, dtype=np.float64)
    if not np.any(np.abs(c[np.isfinite(c)]) >= opts.saturation_current_a):
        return None
    result = estimate(angle, current, replace(opts, saturation_current_a=math.inf))
    if result is None:
        return None
    note = (
        f"too few samples to fit without those with |current| >= "
        f"{opts.saturation_current_a:.4g} A (saturated) and their margins; fitted with them"
    )
    return replace(result, notes=(*result.notes, note))


def _more_precise(a: BatchEstimate, b: BatchEstimate) -> bool:
    """Whether fit ``a``'s covariance has the smaller determinant (the volume of its
    confidence ellipsoid) than ``b``'s; a singular or non-finite one is never smaller."""
    sign_a, logdet_a = np.linalg.slogdet(a.cov)
    sign_b, logdet_b = np.linalg.slogdet(b.cov)
    if not (sign_a > 0 and math.isfinite(logdet_a)):
        return False
    return not (sign_b > 0 and math.isfinite(logdet_b)) or logdet_a < logdet_b


def _single_gaps(angle: FloatArray, current: FloatArray) -> tuple[BoolArray, BoolArray]:
    """The incomplete samples (non-finite in either column) and, of them, those missing one at
    a time (between two complete samples)."""
    bad = ~(np.isfinite(angle) & np.isfinite(current))
    single = np.zeros_like(bad)
    single[1:-1] = bad[1:-1] & ~bad[:-2] & ~bad[2:]
    return bad, single


def _share_near_single_gaps(angle: FloatArray, current: FloatArray, margin: int) -> float:
    """The share of the complete samples within ``margin`` samples of a sample missing one at
    a time: what the masks' margins around such gaps leave out at most."""
    bad, single = _single_gaps(angle, current)
    if not single.any():
        return 0.0
    # samples k with a single gap in [k - margin, k + margin]: a running count of gaps
    count = np.concatenate(([0], np.cumsum(single, dtype=np.int32)))
    k = np.arange(bad.size, dtype=np.int32)
    near = count[np.minimum(k + margin + 1, bad.size)] - count[np.maximum(k - margin, 0)] > 0
    near &= ~bad
    return float(np.count_nonzero(near)) / max(bad.size - int(np.count_nonzero(bad)), 1)


def _single_gaps_filled(
    angle: FloatArray, current: FloatArray
) -> tuple[FloatArray, FloatArray, int] | None:
    """Copies of ``angle`` and ``current`` in which each sample missing (non-finite in either)
    between two complete samples has its missing values the mean of its neighbours', and the
    count of them; None when there is none."""
    a = np.array(angle, dtype=np.float64)
    c = np.array(current, dtype=np.float64)
    k = np.flatnonzero(_single_gaps(a, c)[1])
    if not k.size:
        return None
    ka = k[~np.isfinite(a[k])]
    kc = k[~np.isfinite(c[k])]
    a[ka] = 0.5 * (a[ka - 1] + a[ka + 1])
    c[kc] = 0.5 * (c[kc - 1] + c[kc + 1])
    return a, c, int(k.size)


def _batch_estimate(
    angle: FloatArray,
    current: FloatArray,
    sample_time_s: float,
    km: float,
    offset_cos: bool,
    held_current: bool | None,
    harmonic: bool,
    quantum: float | None,
    current_delay: float | None,
    opts: BatchOptions,
) -> BatchEstimate | None:
    """:func:`batch_estimate` with the options given: steps 1-7 and 9 of the package
    docstring at one cut-off (step 8 is :func:`batch_estimate`'s)."""
    offset_cos = offset_cos or harmonic
    T = float(sample_time_s)
    a = np.asarray(angle, dtype=np.float64)
    c = np.asarray(current, dtype=np.float64)
    n = a.size
    if n < 100 or c.size != n:
        return None
    valid = np.empty(n, dtype=np.bool_)
    if _valid_samples(a, c, opts.saturation_current_a, valid) < 100:
        return None
    phi = np.empty(n)
    cur = np.empty(n)  # first the quantum's and the sign filter's scratch
    fs = 1.0 / T
    notes: list[str] = []
    # 1. the cut-off from the spectrum (phi: the gap-filled angle), or the caller's
    cutoff, floor = _spectral_cutoff(a, T, opts, quantum, phi, cur)
    if opts.cutoff_hz is not None:
        cutoff = min(opts.cutoff_hz, 0.45 * fs)
    # 2. the zero-phase low-pass; 3. the velocity's signs through the sign filter
    sos = butter_sos(opts.order, cutoff, fs)
    motion = motion_signs(phi, sign_filter(cutoff, T, opts.sign_bandwidth), T, scratch=cur)
    # 4. the bound on the speed unseen between the encoder's counts, and the rest speed:
    # velocity noise of the filtered angle, sqrt(int_0^fc (2 pi f)^2 floor df); rest below 5x
    _fill_gaps(c, cur)
    unseen = (
        _unseen_speed(cur, sos, T, _margins(cutoff, T, opts)[0]) if opts.unseen_reversals else None
    )
    v_noise = 2.0 * math.pi * math.sqrt(floor * cutoff**3 / 3.0)
    rest = max(5.0 * v_noise, 1e-12)
    # 5. the current's timing (on the log's head, in amperes)
    delay, fitted = _current_timing(
        phi,
        valid,
        cur,
        sos,
        motion,
        unseen,
        T,
        cutoff,
        rest,
        offset_cos,
        harmonic,
        opts,
        held_current,
        current_delay,
    )
    # 2-4 on the whole log: the filtered angle, the masks (a long log thinned), the columns
    angle_fit = _filter_angle(phi, valid, sos, offset_cos, T, cutoff, rest, opts, motion, harmonic)
    del valid, motion
    if angle_fit is None:
        return None
    phi_f, use, n_use, sgn, g, gs, (n_usable, every) = angle_fit
    del angle_fit, phi
    if every > 1:
        notes.append(
            f"{n_use} of the {n_usable} samples that could enter the fit kept: one block in "
            f"each {every} of {FIT_BLOCK} of them in their order, spread over the log "
            f"(BatchOptions.fit_samples = {opts.fit_samples})"
        )
    fit = _Fit(
        phi_f,
        _filter_torque(cur, sos, km, delay),
        use,
        n_use,
        sgn,
        g,
        offset_cos,
        T,
        gs,
        harmonic,
    )
    del cur, phi_f, use, sgn, g, gs  # the fit holds them (the unseen reversals' refit may not)
    # 5. least squares; 4. refitted without the unseen reversals
    ls = _least_squares(fit)
    if ls is None:
        return None
    n_seen = fit.n_use
    if unseen is not None:
        fit, ls = _without_unseen_reversals(fit, ls, unseen, km)
    del unseen
    unseen_count = n_seen - fit.n_use
    if unseen_count:
        notes.append(
            f"{unseen_count} samples left out where the current's torque above the cut-off can "
            "reverse the motion unseen by the filtered angle (chatter, a limit cycle: the "
            "sign of the velocity is not known there)"
        )
    # 7. a position ripple in the residual, fitted with W (fit.y then without its torque)
    ripple = None
    if opts.ripple:
        ripple, ls, note = _ripple_step(fit, ls, km, sos, cutoff, opts)
        if note is not None:
            notes.append(note)
    # 5. the sandwich covariance
    cov_ls, rel, rms, tau = _covariance(fit, _NO_INSTRUMENTS, fit.n_use, ls.p, ls.A, opts)
    p, cov, method = ls.p, cov_ls, "LS"
    # 6. instrumental variables
    sim_ratio = math.nan
    if opts.instrumental:
        iv, sim_ratio, note = _instrumental_step(fit, km, ls, cov_ls, cutoff, opts)
        if note is not None:
            notes.append(note)
        if iv is not None:
            p, cov, rel, rms = iv
            method = "IV"
    # 9. the torques the model lacks (confounders), on a subsample of the fitted rows
    idx, W = _sample_rows(fit)
    shapes, Z = candidate_columns(
        W, fit.phi[idx], fit.y[idx], fit.y[np.maximum(idx - 1, 0)], offset_cos, harmonic
    )
    candidates = confounders(W, fit.y[idx], cov, shapes, Z)
    del W, Z
    return BatchEstimate(
        p=p,
        cov=cov,
        p_ls=ls.p,
        cov_ls=cov_ls,
        method=method,
        cutoff_hz=float(cutoff),
        n_samples=n,
        n_fitted=fit.n_use,
        relative_torque_error=rel,
        torque_rms_error=rms,
        condition_number=ls.condition,
        correlation_samples=tau,
        regressor_rms=ls.scale.copy(),
        rest_speed=rest,
        notes=tuple(notes),
        current_delay=delay,
        current_delay_fitted=fitted,
        iv_simulation_ratio=sim_ratio,
        positive_share=float(np.count_nonzero(fit.sgn > 0)) / max(fit.n_use, 1),
        ripple=ripple,
        unseen_reversal_samples=unseen_count,
        confounders=candidates,
    )
