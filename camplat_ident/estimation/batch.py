"""Batch reference estimate of (J, d, tau_c, tau_u): the EMPS benchmark's IDIM-LS for any axis.

With the harmonic offset model (``harmonic=True``) p is (J, d, tau_c, tau_u, tau_v) and W has a
fifth column, sin(phi) filtered as cos(phi) is.

The recursive pipeline of the paper is what the platform computes online; this module computes,
from the same segment, the estimate an identification engineer would compute offline, as a
reference beside it (and as the replay's starting point and trust box in ``analyze``):

1. **Cut-off from the data.** The angle's power spectrum (Welch) is compared with its noise
   floor (the median level of the top fifth of the band, never below the encoder's
   quantisation noise q^2/12); the cut-off is the highest frequency at which the smoothed
   spectrum (a sixth of an octave, at least 9 bins) still stands ``snr`` (default 100) times
   above the floor, clipped to [rate/1000, rate/5]. It follows the motion's bandwidth and the
   sensor, not a fixed 20 Hz.
2. **Zero-phase filtering in parallel.** A Butterworth low-pass (order 4) forward-backward on
   the angle and on the current: for the linear terms of the model the filtered signals obey
   the model exactly, whatever the cut-off (the same filter on both sides).
3. **Central differences** of the filtered angle give velocity and acceleration. The sign of
   the velocity in the Coulomb column comes from the angle through a low-pass whose impulse
   response is positive (two first-order sections forward and backward, corner at
   ``sign_bandwidth`` times the cut-off): its velocity has the sign of the motion wherever the
   motion is monotone over the kernel's few ms. The Butterworth's velocity rings before and
   after every start and reversal (its kernel has negative lobes), and the wrong signs there,
   filtered, reached the fitted samples: on a 14-bit paper-profile axis of the sweep (seed 39)
   least squares with the generator's true angle, current and mask gave J -4.6 % and a delay of
   -0.96 samples with the Butterworth's signs, J +1.6 % and 0.48 with those of the true
   velocity, J +1.9 % and 0.57 with this filter's.
4. **Masks.** Samples at rest (|v| below a threshold from the velocity noise of the filtered
   angle) and within a few filter time constants of rest, of a velocity reversal, of a
   non-finite sample, of a saturated current and of the segment's ends are left out: there
   sgn(v) of the filtered angle is not the filtered sgn(v), and Coulomb friction is set-valued.
   When the saturated samples and their margins leave too few to fit, they are fitted (with a
   note): a current clipped at its limit is what the drive was asked for, so they are left out
   only for caution. Sweep seed 77 (a chirp driven into its current limit 3595 times in 96 s,
   cut-off 1.7 Hz: margins of 586 samples) had no batch fit; with them: J +0.1 %, d -0.1 %.
   So with samples missing one at a time (lost messages): where their margins leave too few,
   they are interpolated and fitted (with a note). Seed 204 (2 % of the messages of a 2 kHz
   chirp lost, cut-off 7.8 Hz: margins of 256 samples around each) had no batch fit; with
   them J +0.3 %, tau_v +3.0 %. Fitted always, they moved seeds 5, 96 and 216 beyond the
   targets (the current of a chattering axis cannot be interpolated), so only then.
   **Unseen reversals** (``BatchOptions.unseen_reversals``, default on). A stiff controller
   on a coarse encoder makes the current chatter (a limit cycle), and the axis reverses
   25-160 times a second between the encoder's counts: the filtered angle's speed keeps one
   sign there and the Coulomb column is wrong on every sample of it. Above the cut-off the torque
   balance is J dv/dt ~ km I, so the speed the filtered angle does not see at k is at most
   km u_k / J, u_k the largest |x - LP x| within a reversal margin of k (x the integral of
   the current about its mean, LP the fit's low-pass). Samples whose filtered speed is not
   above that are left out, and the fit is made again with the new J (at most
   ``UNSEEN_ITERATIONS`` times, until the samples left are the last fit's, the masks being
   nested, or J moved by at most ``UNSEEN_TOLERANCE``, 0.1 %, of itself: on the one-hour log
   the next refit moved J by 3e-7 of itself and cost 0.25 s; a J <= 0 is never taken); the
   delay's fit on the log's head does the same in amperes. Friction and the
   current's noise only make u larger (more left out). On the sweep, 12-bit 1 kHz axes
   reversing 25-160 times a second: seed 208 J -72 -> -0.8 %, tau_c -41 -> -0.2 %; seed 216
   J -82 -> +1.6 %; seed 199 J -28 -> -1.1 %; seed 96 J -18.4 -> -4.4 %; with the
   generator's true velocity's sign held over +-10 samples as the mask instead (an oracle),
   seed 208 gives J -0.6 %. Where no sample is left out the fit is the
   same to the bit (on the sample log, 23 and 25 of about 10 000 fitted samples are left out).
5. **Least squares** km*I_f = W p with W = (acc, v, sgn(v), g(phi)), columns scaled to unit RMS
   for the condition number. The covariance is the sandwich (W'W)^-1 (sum_b s_b s_b') (W'W)^-1
   over contiguous blocks b of the fitted samples, s_b = W_b' e_b: the residual's correlation
   (filtered noise, unmodelled ripple) is taken into account without a model of it.
   **The current's timing** is a fitted delay: the torque the central differences at t_k see
   is the current delta samples earlier, linearly interpolated, (1 - delta) I_k +
   delta I_{k-1} (delta 0: sampled at the instant; 0.5: held over [t_k, t_{k+1}), a commanded
   current; the exact kernel of a held current is the two's average at 0.5). Since the
   interpolation is linear in delta, least squares of the filtered current on (W, its
   backward difference) fits delta in closed form, clipped to [0, 1]; it is fitted on the
   current in amperes, so km cannot change it by a bit. The fit then uses the nearer of
   0 and 0.5 (``BatchOptions.timing`` "nearest", default) or delta itself ("fitted"). The
   fitted delta scatters by +-0.35 sample about the sweep generator's 0.5 (model error at
   reversals and rests, not noise: its sandwich std is 0.001-0.05) and J and d move by up
   to 33 % a sample on friction-dominated axes (seed 40: d), so rounding it costs less:
   "fitted" gives 56 of the 60 sweep axes within the targets, "nearest" 58. On EMPS
   (delta 0.145) "fitted" predicts the validation run slightly better (force error 5.96 %
   instead of 5.98 %, simulation error 7.91 mm instead of 8.00 mm) but moves the estimate
   from the published sampled-timing IDIM-LS (Fv +0.75 % instead of +0.33 %).
6. **Instrumental variables** (IDIM-IV, optional, default on): the instruments are the same
   regressors computed from the model's own simulation, restarted from the filtered measured
   state every window and driven by the logged current (noise-free angles, so the noise in the
   measured acceleration, which biases plain LS towards a smaller inertia, is uncorrelated with
   them; on a log whose windows hold more than ``IV_SAMPLES`` samples, every k-th window:
   the one-hour log's batch fit 5.1 -> 3.1 s, J +0.066 -> +0.055 %, its std doubled from
   0.005 %). Iterated from the LS estimate (at most ``iv_iterations``, fewer once a step moves no
   parameter by 1e-3); kept only when its solves succeed, its simulation stays physical, the
   model it gives simulates the instruments' windows at most ``iv_max_simulation_ratio`` (1.5)
   times worse than the LS estimate's (RMS angle error; on a long log every k-th window, at
   most ``CHECK_SAMPLES`` simulated samples, over the whole log) and no parameter's std exceeds
   ``iv_max_std_ratio`` (5) times its LS std. The IV estimate is the model whose simulation
   makes the instruments; one that simulates the log worse than least squares does not
   describe the data better. On the sweep's seeds 0-99 that ratio is 0.27-1.32 but on seed 96
   (12-bit encoder, random steps about one period of a ripple of 25 per rad long): 2.13, IV J
   +63 %, LS -7.3 %. Beyond the std ratio the instruments hardly correlate with a
   combination of the regressors (weak instruments) and the IV estimate along it is noise.
   On the sweep the std ratio is at most 2.2 but on three axes: 5.3 (seed 0: IV J +4.6 %,
   d -7.1 %; LS +0.6 %, -1.0 %), 6.0 (seed 21) and 89 (seed 5, steps with stiction and an
   unbalance above the Coulomb friction, where sgn(v), cos(phi) and v are nearly collinear on
   the fitted samples: IV J +77 %, LS +3 %).
7. **Position ripple** (``BatchOptions.ripple``, default on): the plain fit's residual is
   searched for a torque periodic in the angle, a sin(n phi) + b cos(n phi) (cogging, a
   gear's or bearing's ripple; :mod:`camplat_ident.estimation.ripple`). One that explains at
   least ``ripple_min_share`` (20 %) of the residual, passes its F test and is not mostly in
   the span of W (its columns' variance inflation at most 2) is fitted with W; its torque,
   filtered as the torque is, is then taken off the torque and everything above (least
   squares, covariance, IV) fits the rest. It is kept only when the model so fitted simulates
   the instruments' windows better than the fit without it. On the sweep's seeds 0-99 it is
   accepted on 31 of the 56 axes with a ripple (n within 1.5 % and the amplitude within 10 %
   on 26) and on none of the 44 without: seed 52 J -4.3 -> +0.4 %, seed 99 +4.2 -> +0.7 %,
   seed 5 +3.0 -> +0.2 %. A half-period candidate can stand for model error: on seed 16 one
   55 % in W's span moved tau_c by -43 % (the span rule excludes it now).
8. **The cut-off checked by simulation** (``BatchOptions.cutoff_factors``, without a given
   ``cutoff_hz``). The spectrum's cut-off (step 1) is where the motion sinks into the
   sensor's noise; on a coarse encoder that is low, close to the closed loop's own bandwidth,
   and there sgn(v) and the rests' margins (a few cut-off periods, step 4) are far from the
   filtered model: on sweep seed 240 (12 bits, 100 Hz steps, cut-off 5.1 Hz) least squares
   with the generator's noise-free angle and current gave J -76 % at 5 Hz, -12 % at 10 Hz,
   +4 % at 40 Hz, and the log's fit J +65 %. So the fit is also made at 1.5, 2, 3, 4 and 6
   times the spectral cut-off (at most rate/5) and each model is simulated as the
   validation of an identification is: driven by the logged current (timed as its fit timed
   it), restarted every ``SELECTION_PERIODS`` (10) periods of the spectral cut-off from the
   angle through a zero-phase low-pass at rate/5 and its velocity, with Coulomb friction
   that sticks (``simulation.plant.plant_step``), against the logged angle. A higher cut-off
   replaces the spectral one only when its model's RMS angle error is at least
   ``selection_margin`` (1.5) times smaller, or the spectral one's model is not physical
   (J <= 0); on a log longer than ``SELECTION_WINDOWS`` (200) windows (or
   ``SELECTION_SAMPLES`` samples) the cut-offs are compared on its head and the whole log is
   fitted at the one chosen, which is taken only when that fit is physical too (the
   one-hour log: 70 000 samples; on sweep seeds 0-219 the same axes within the targets as
   when each compared its whole log, 6 of them at another cut-off). The head's fits are
   made in a forked copy while this process fits the whole log (the one-hour log's batch
   fit of all its samples: 4.0 - 4.1 s, 5.2 - 5.3 s in one process, 3.7 - 3.8 s without
   the check). A shorter log pays five more fits of itself (a 200 000-sample log's batch
   fit 0.59 -> 2.3 s). The errors are not monotone in the cut-off (seed 240: 10 Hz simulates
   worse than 7.6 and 15 Hz, its fit being least squares where the others are IV) and
   the least of five is compared with one, so the margin is what keeps the spectral
   cut-off where the others are about as good: at 1.0 the sweep's seeds 75, 86, 115 and 120
   moved beyond the targets, at 1.5 none; on heads of 1000 - 2000 samples the choice itself
   becomes noisy. The criterion does not depend on the
   cut-off (the raw angle, the same windows and starts for every candidate, the fitted
   ripple of step 7 simulated with its model) and reads the quantity the model is for; the
   torque residual cannot judge it, each cut-off's being that of differently filtered
   signals. On the sweep (seeds 0-259) the batch fit is within the targets on 254 axes
   instead of 246 (seed 240 J +65 -> -1.7 %, 146 J < 0 -> -0.5 %, 234 +39 -> -4.5 %, 185
   +20 -> +0.8 %, and 23, 40, 121, 199), none lost; on the held-out seeds 260-299 on 37
   instead of 36. The sample logs and EMPS keep their spectral cut-offs (the higher ones'
   models simulate them within 2-6 % of the spectral one's error).

A long log costs two columns of its length, the filtered angle and torque, and two bytes a
sample for the masks and the velocity's signs (their smoothed angle goes through the current's
column before the current does): sgn(v) and g are filtered block by block (the forward pass's
state kept at each block's start, so that the values are the whole signal's filtfilt to the
bit) and kept at the fitted samples only; the spectrum is averaged a few segments at a time;
the normal equations and the block scores are compiled passes; the instruments are simulated
only in the windows they are used in, up to their last sample used there. Where more than
``FIT_SAMPLES`` (600 000) samples would enter the fit, those of one block of ``FIT_BLOCK``
(20 000) of them, in their order, in each run of k do (k the least from n / 600 000 up that
leaves at most so many; the block's place in each run varied so that a motion repeating
every k blocks is not seen at one phase; a note says so). The filtering is the whole log's,
so the samples kept are among those the whole fit would use there (the unseen reversals of
step 4 are then left out with the kept fit's J), and beyond a few hundred thousand samples
the estimate's spread is far below its model error and the bounds' 3 % floor (the one-hour
log: 520 000 of 2 579 400 samples kept, J +0.093 % instead of +0.070 % off the truth, std
0.006 % instead of 0.007 %; the batch fit 4.0 - 4.1 -> 2.7 - 3.1 s). No log of the sweep or
EMPS is that long.

Everything is in the axis's own units: a linear axis (m, N, kg) works the same way.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray
from scipy import signal

from camplat_ident._jit import jit
from camplat_ident._parallel import forking, in_child
from camplat_ident.analysis.fit import (
    FILTER_BLOCK,
    acceleration_at,
    filtfilt_bounded,
    free_run_windows,
    velocities,
    velocity_at,
)
from camplat_ident.errors import OptionError
from camplat_ident.estimation.confounders import Confounders, candidate_columns, confounders
from camplat_ident.estimation.ripple import ROWS, Ripple, fit_ripple, search
from camplat_ident.model import PARAMETER_NAMES

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

N_P = 4  # parameters of the cos and const offset models; the harmonic one has a fifth
MIN_FITTED = max(50, 10 * N_P)  # fewer fitted samples: no estimate
PSD_SEGMENT = 4096  # samples per Welch segment
SMOOTH_BINS = 4  # the spectrum's smoothing spans at least this many bins on each side
PSD_MAX_SAMPLES = 1 << 21  # samples of a long log the spectrum is taken from (evenly spread)
TIMING_SAMPLES = 600_000  # samples on which the current's delay is fitted (the log's head)
FIT_SAMPLES = 600_000  # samples at most that enter a fit (BatchOptions.fit_samples) ...
FIT_BLOCK = 20_000  # ... those of every k-th block of this many of them on a longer log
# simulated samples at most on which the IV and LS models' simulation errors are compared
# (every k-th window of the instruments', over the whole log)
CHECK_SAMPLES = 600_000
# simulated samples at most the IV's instruments span (every k-th window of a longer log)
IV_SAMPLES = 1_200_000
# simulated samples at most on which the fits with and without a position ripple are compared
RIPPLE_CHECK_SAMPLES = 200_000
TIMINGS = ("nearest", "fitted")
UNSEEN_ITERATIONS = 3  # refits with the mask of unseen reversals (module docstring, step 4)
UNSEEN_TOLERANCE = 1e-3  # ... until J moves by at most this share of itself
SELECTION_SAMPLES = 240_000  # samples (the log's head) on which the cut-offs are compared
SELECTION_PERIODS = 10.0  # the comparison's windows: this many periods of the spectral cut-off
SELECTION_WINDOWS = 200  # ... and at most this many of them (the log's head)
MIN_SELECTION_WINDOW = 20  # samples, at least, in a window
SELECTION_STATE = 0.2  # the windows' starting state: the angle through a low-pass at this * fs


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
    iv_max_std_ratio : float
        The IV estimate is kept only when no parameter's std is above this many times its LS
        std (module docstring, step 6). Default 5.
    iv_max_simulation_ratio : float
        The IV estimate is kept only when the model it gives simulates the instruments'
        windows at most this many times worse (RMS angle error) than the LS estimate (module
        docstring, step 6). Default 1.5.
    ripple : bool
        Search the residual for a position ripple and, when one is found, fit with it
        (:mod:`camplat_ident.estimation.ripple`; module docstring, step 7). Default True.
    ripple_min_share : float
        The ripple is accepted only when it explains at least this share of the plain fit's
        residual sum of squares. Default 0.2.
    ripple_false_alarm : float
        The ripple test's false-alarm probability over all the frequencies searched.
        Default 1e-3.
    timing : str
        The current's delay the fit uses: "nearest" (default), the nearer of 0 (sampled) and
        0.5 (held) to the fitted delay; "fitted", the fitted delay (module docstring, after
        step 5).
    sign_bandwidth : float
        Corner of the filter sgn(v) is taken through, times the cut-off (module docstring,
        step 3). Default 4.
    unseen_reversals : bool
        Leave out the samples where the current's torque above the cut-off can reverse the
        motion unseen by the filtered angle (module docstring, step 4). Default True.
    cutoff_factors : tuple of float
        The cut-offs, as multiples (> 1) of the spectral one, whose fits are compared with it
        by simulation (module docstring, step 8); empty: the spectral cut-off. Only without
        ``cutoff_hz``. Default (1.5, 2, 3, 4, 6), each at most rate/5.
    selection_margin : float
        A compared cut-off replaces the spectral one only when its model simulates the log
        at least this many times better (RMS angle error). Default 1.5.
    fit_samples : int or None
        Where more samples than this (>= ``FIT_BLOCK``) would enter the fit, those of one
        block of FIT_BLOCK of them in each k do (in their order; k the least from n / this
        up that leaves at most this many; a note says so; module docstring, "A long log").
        None: every sample. Default ``FIT_SAMPLES``.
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
    sign_bandwidth: float = 4.0
    unseen_reversals: bool = True
    iv_max_std_ratio: float = 5.0
    iv_max_simulation_ratio: float = 1.5
    timing: str = "nearest"
    ripple: bool = True
    ripple_min_share: float = 0.2
    ripple_false_alarm: float = 1e-3
    cutoff_factors: tuple[float, ...] = (1.5, 2.0, 3.0, 4.0, 6.0)
    selection_margin: float = 1.5
    fit_samples: int | None = FIT_SAMPLES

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
        if self.timing not in TIMINGS:
            msg = f"timing must be one of {TIMINGS}, got {self.timing!r}"
            raise OptionError(msg)
        if not (self.iv_max_std_ratio >= 1.0):
            msg = f"iv_max_std_ratio must be >= 1, got {self.iv_max_std_ratio!r}"
            raise OptionError(msg)
        if not (self.iv_max_simulation_ratio >= 1.0):
            msg = f"iv_max_simulation_ratio must be >= 1, got {self.iv_max_simulation_ratio!r}"
            raise OptionError(msg)
        if not (math.isfinite(self.sign_bandwidth) and self.sign_bandwidth > 0):
            msg = f"sign_bandwidth must be > 0, got {self.sign_bandwidth!r}"
            raise OptionError(msg)
        if not (0.0 < self.ripple_min_share < 1.0):
            msg = f"ripple_min_share must be in (0, 1), got {self.ripple_min_share!r}"
            raise OptionError(msg)
        if not (0.0 < self.ripple_false_alarm < 1.0):
            msg = f"ripple_false_alarm must be in (0, 1), got {self.ripple_false_alarm!r}"
            raise OptionError(msg)
        if not (self.saturation_current_a > 0):
            msg = f"saturation_current_a must be > 0, got {self.saturation_current_a!r}"
            raise OptionError(msg)
        if not all(math.isfinite(f) and f > 1.0 for f in self.cutoff_factors):
            msg = f"cutoff_factors must all be > 1, got {self.cutoff_factors!r}"
            raise OptionError(msg)
        if not (math.isfinite(self.selection_margin) and self.selection_margin >= 1.0):
            msg = f"selection_margin must be >= 1, got {self.selection_margin!r}"
            raise OptionError(msg)
        if self.fit_samples is not None and not (
            isinstance(self.fit_samples, int)
            and not isinstance(self.fit_samples, bool)
            and self.fit_samples >= FIT_BLOCK
        ):
            msg = f"fit_samples must be an integer >= {FIT_BLOCK} or None, got {self.fit_samples!r}"
            raise OptionError(msg)


@dataclass(frozen=True)
class BatchEstimate:
    """Result of :func:`batch_estimate` (p = (J, d, tau_c, tau_u) in the axis's units).

    ``p`` and ``cov`` are the method's estimate and covariance (``method`` "IV" or "LS");
    ``p_ls`` and ``cov_ls`` the plain least-squares ones. ``relative_torque_error`` is
    ||km I_f - W p|| / ||km I_f|| over the fitted samples, ``condition_number`` that of W with
    unit-RMS columns, ``correlation_samples`` the residual's integrated autocorrelation time.
    ``regressor_rms`` and ``torque_rms_error`` describe the fit in torque units.
    ``current_delay`` is the current's delay (samples) the fit used, ``current_delay_fitted``
    the one fitted (NaN when the caller gave the timing); the property ``held_current``: the
    delay used is 0.5. ``iv_simulation_ratio``: the RMS error of the model's simulation of the
    instruments' windows with the IV estimate over that with the LS estimate (NaN without an
    IV estimate; above ``BatchOptions.iv_max_simulation_ratio`` LS is kept).
    ``positive_share``: the share of the fitted samples moving in the positive direction.
    ``ripple``: the position ripple found and fitted (module docstring, step 7), else None;
    p is then the estimate from the torque with the ripple's filtered torque taken off.
    ``unseen_reversal_samples``: the samples left out because the current's torque above the
    cut-off can reverse the motion there unseen by the filtered angle (module docstring,
    step 4). ``cutoff_spectral_hz``: the cut-off from the spectrum (step 1; NaN when the
    caller gave it), ``cutoff_trials``: (cut-off in Hz, RMS angle error of its model's
    simulation over the log's head, NaN without a physical model) for each cut-off compared
    (step 8), the spectral one first; the spectral one alone with NaN when none was compared
    (no factor, or none at most rate/5). ``confounders``: the regression with the columns of
    torques the model lacks (:mod:`camplat_ident.estimation.confounders`), None when W is
    singular on its rows.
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
    notes: tuple[str, ...] = field(default=())
    current_delay: float = 0.5
    current_delay_fitted: float = math.nan
    iv_simulation_ratio: float = math.nan
    positive_share: float = math.nan
    ripple: Ripple | None = None
    unseen_reversal_samples: int = 0
    cutoff_spectral_hz: float = math.nan
    cutoff_trials: tuple[tuple[float, float], ...] = ()
    confounders: Confounders | None = None

    @property
    def noise_cutoff_hz(self) -> float:
        """The cut-off from the spectrum (step 1), where the motion sinks into the sensor's
        noise: the replay's input filter takes it (its recursive least squares has no
        instruments against the noise a higher one lets in), whatever the fit's own cut-off
        after step 8."""
        return self.cutoff_spectral_hz if math.isfinite(self.cutoff_spectral_hz) else self.cutoff_hz

    @property
    def held_current(self) -> bool:
        """The fit took the current as held over the sample interval (a delay of 0.5)."""
        return self.current_delay == 0.5

    @property
    def std(self) -> FloatArray:
        """Standard deviations of p."""
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))

    def summary(self) -> dict[str, object]:
        """JSON-ready entry (summary.json ``segments[].batch``)."""
        names = PARAMETER_NAMES[: self.p.size]
        return {
            "method": self.method,
            "estimate": {n: float(v) for n, v in zip(names, self.p, strict=True)},
            "std": {n: float(v) for n, v in zip(names, self.std, strict=True)},
            "estimate_ls": {n: float(v) for n, v in zip(names, self.p_ls, strict=True)},
            "relative_torque_error": self.relative_torque_error,
            "torque_rms_error": self.torque_rms_error,
            "condition_number": self.condition_number,
            "cutoff_hz": self.cutoff_hz,
            "cutoff_spectral_hz": _finite_or_none(self.cutoff_spectral_hz),
            "cutoff_trials": [
                {"cutoff_hz": f, "simulation_error": _finite_or_none(e)}
                for f, e in self.cutoff_trials
            ],
            "n_fitted": self.n_fitted,
            "n_samples": self.n_samples,
            "correlation_samples": self.correlation_samples,
            "held_current": self.held_current,
            "current_delay_samples": self.current_delay,
            "current_delay_fitted_samples": _finite_or_none(self.current_delay_fitted),
            "iv_simulation_ratio": _finite_or_none(self.iv_simulation_ratio),
            "ripple": self.ripple.summary() if self.ripple is not None else None,
            "unseen_reversal_samples": self.unseen_reversal_samples,
            "notes": list(self.notes),
        }


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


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
    that straddled two pieces would see the jump between them, whose broadband power raised
    the noise floor and so the rest speed of a one-hour log 70-fold, 0.27 rad/s, and its
    5 deg/s ramps were left out as rests: d +20 %, tau_c -21 %). A few segments at a time
    (scipy holds every segment's spectrum and detrends them one by one); the same estimate to
    rounding."""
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
    win = signal.get_window("hann", seg)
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

    See the module docstring, step 1. ``angle`` must be finite.
    """
    fs = 1.0 / sample_time_s
    seg = int(min(PSD_SEGMENT, max(64, angle.size // 8)))
    x = np.asarray(angle, dtype=np.float64)
    if x.size < seg:  # shorter than a segment: scipy's own (one shortened segment)
        f, pxx = signal.welch(x, fs=fs, nperseg=seg, detrend="linear")
    else:
        f, pxx = _welch(x, fs, seg, PSD_MAX_SAMPLES)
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
    # (sweep seed 106, 29 s of 100 Hz steps: 4.1 Hz instead of 6.9, J +15 % instead of +3.3 %)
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


# --- compiled passes over a long log (each allocates nothing of its length) ---------------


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
def _delay_gram(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    y: FloatArray,
    use: BoolArray,
    h: float,
    G: FloatArray,
) -> None:
    """G = X'X over the ``use`` samples, X = (W, D, y): W the regressor row (G has 2 more
    columns), D = y_k - y_{k-1}. The torque delta samples late, y - delta D, is W p when y is
    W p + delta D: least squares of y on (W, D) fits delta."""
    m = G.shape[0] - 2
    w = np.zeros(m)
    x = np.zeros(m + 2)
    r: int = np.int64(0)  # type: ignore[assignment]  # not a literal 0: see _ls_scores
    for k in range(phi.shape[0]):
        if not use[k]:
            continue
        regressor_row(phi, sgn, g, gs, r, k, h, w)
        r += 1
        for i in range(m):
            x[i] = w[i]
        x[m] = y[k] - y[k - 1] if k > 0 else 0.0
        x[m + 1] = y[k]
        for i in range(m + 2):
            xi = x[i]
            for j in range(m + 2):
                G[i, j] += xi * x[j]


@jit
def _is_moving(phi: FloatArray, valid: BoolArray, k: int, h: float, rest: float) -> bool:
    v = velocity_at(phi, k, h) if phi.shape[0] > 1 else 0.0
    return abs(v) > rest and valid[k]


@jit
def _mask(
    phi: FloatArray, valid: BoolArray, h: float, rest: float, margin: int, edge: int, use: BoolArray
) -> int:
    """use[k]: more than ``margin`` samples from the nearest sample at rest or not valid, and
    ``edge`` samples or more from the ends (module docstring, step 4). Returns the count."""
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
    """The low-pass the velocity's sign is taken through (module docstring, step 3): two
    first-order Butterworth sections at min(bandwidth * cutoff, 0.45 / T), applied forward and
    backward; its impulse response is positive."""
    fs = 1.0 / sample_time_s
    corner = min(bandwidth * cutoff_hz, 0.45 * fs)
    first = signal.butter(1, corner, fs=fs, output="sos")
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


@jit
def regressor_row(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    r: int,
    k: int,
    h: float,
    w: FloatArray,
) -> None:
    """Regressor row of sample k, the r-th fitted one: acceleration and velocity of ``phi``
    (central differences), the filtered sgn(v) and offset columns (empty ``g``: 1), and for
    a 5-entry ``w`` (harmonic offset model) the filtered sin(phi) column ``gs``."""
    w[0] = acceleration_at(phi, k, h)
    w[1] = velocity_at(phi, k, h)
    w[2] = sgn[r]
    w[3] = g[r] if g.shape[0] else 1.0
    if w.shape[0] > N_P:
        w[4] = gs[r]


@jit
def _instrument_row(phi: FloatArray, k: int, h: float, offset_cos: bool, w: FloatArray) -> None:
    """Instrument row k from a simulated angle: its acceleration, velocity, sgn, g (and
    sin(phi) for a 5-entry ``w``, the harmonic offset model)."""
    v = velocity_at(phi, k, h)
    w[0] = acceleration_at(phi, k, h)
    w[1] = v
    w[2] = 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)
    w[3] = math.cos(phi[k]) if offset_cos else 1.0
    if w.shape[0] > N_P:
        w[4] = math.sin(phi[k])


@jit
def _accumulate(
    w: FloatArray, z: FloatArray, y: float, A: FloatArray, b: FloatArray, sq: FloatArray
) -> None:
    m = w.shape[0]
    for i in range(m):
        sq[i] += w[i] * w[i]
        b[i] += z[i] * y
        for j in range(m):
            A[i, j] += z[i] * w[j]


@jit
def _normal_equations(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    y: FloatArray,
    use: BoolArray,
    h: float,
    A: FloatArray,
    b: FloatArray,
    sq: FloatArray,
) -> int:
    """A = W'W, b = W'y over the ``use`` samples; sq: sums of squares of W's columns (as many
    as A has). Returns the count."""
    w = np.zeros(A.shape[0])
    r: int = np.int64(0)  # type: ignore[assignment]  # not a literal 0: see _ls_scores
    for k in range(phi.shape[0]):
        if not use[k]:
            continue
        regressor_row(phi, sgn, g, gs, r, k, h, w)
        r += 1
        _accumulate(w, w, y[k], A, b, sq)
    return r


@jit
def _iv_windows(use: BoolArray, window: int) -> tuple[NDArray[np.int64], int]:
    """Per window of ``window`` samples, the phase of its last sample the instruments are
    used at (``use`` and 3 samples or more from the window's ends), -1 when none; the count
    of such samples."""
    n = use.shape[0]
    last = np.full((n + window - 1) // window, -1, dtype=np.int64)
    count = 0
    for k in range(n):
        ph = k % window
        if use[k] and 3 <= ph < window - 3:
            last[k // window] = ph
            count += 1
    return last, count


@jit
def _iv_normal_equations(
    p: FloatArray,
    km: float,
    h: float,
    offset_cos: bool,
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    y: FloatArray,
    use: BoolArray,
    window: int,
    last: NDArray[np.int64],
    offsets: NDArray[np.int64],
    sims: FloatArray,
    A: FloatArray,
    b: FloatArray,
    sq: FloatArray,
) -> bool:
    """A = Z'W, b = Z'y with the instruments Z from the model simulated (fit.free_run_windows)
    from the filtered measured state at each window's start, driven by the filtered current,
    up to 2 samples past the window's last used sample (the rest does not enter); the
    simulated angles into ``sims`` (window by window from ``offsets``). False (and stopped)
    when a simulated angle is not finite."""
    n = phi.shape[0]
    cur = np.empty(window)
    phi0 = np.empty(1)
    v0 = np.empty(1)
    first = np.zeros(1, dtype=np.int64)
    out = np.empty((1, window))
    ripple = np.zeros(3)  # y is the torque without the ripple's (module docstring, step 7)
    w = np.zeros(A.shape[0])
    z = np.zeros(A.shape[0])
    r: int = np.int64(0)  # type: ignore[assignment]  # not a literal 0: see _ls_scores
    slot = 0
    for wi in range(last.shape[0]):
        start = wi * window
        stop = min(start + window, n)
        if last[wi] < 0:
            for k in range(start, stop):
                r += use[k]
            continue
        length = last[wi] + 3
        for j in range(length):
            cur[j] = y[start + j] / km
        phi0[0] = phi[start]
        v0[0] = velocity_at(phi, start, h)
        free_run_windows(p, km, h, offset_cos, phi0, v0, first, length, cur, out, ripple)
        sim = sims[offsets[slot] : offsets[slot + 1]]
        slot += 1
        for j in range(length):
            s = out[0, j]
            if not math.isfinite(s):
                return False
            sim[j] = s
        for k in range(start, stop):
            if not use[k]:
                continue
            rr = r
            r += 1
            ph = k - start
            if ph < 3 or ph >= window - 3:
                continue
            regressor_row(phi, sgn, g, gs, rr, k, h, w)
            _instrument_row(sim, ph, h, offset_cos, z)
            _accumulate(w, z, y[k], A, b, sq)
    return True


@jit
def _score(
    e: float,
    z: FloatArray,
    y: float,
    bi: int,
    S: FloatArray,
    stats: bool,
    e_stats: FloatArray,
    lag_sums: FloatArray,
    hist: FloatArray,
    fine: BoolArray,
    head: int,
    gap: int,
) -> int:
    """Add the residual e of a fitted sample (score z e to block bi; with ``stats`` e^2, y^2
    and the lag products, see _ls_scores) after ``gap`` samples not fitted. ``hist`` holds
    the last n_lag residuals twice over, newest first from ``head`` (contiguous reads); 0
    (``fine`` False) where the sample was not fitted or its residual not finite. Returns the
    new head."""
    for i in range(S.shape[1]):
        S[bi, i] += z[i] * e
    if not stats:
        return head
    e_stats[0] += e * e
    e_stats[1] += y * y
    n_lag = lag_sums.shape[0]
    if n_lag == 0:
        return head
    if gap >= n_lag:
        hist[:] = 0.0
        fine[:] = False
    else:
        for _ in range(gap):
            head = head - 1 if head > 0 else n_lag - 1
            hist[head] = 0.0
            hist[head + n_lag] = 0.0
            fine[head] = False
            fine[head + n_lag] = False
    lag_sums[0] += e * e
    ok = math.isfinite(e)
    if ok:
        for lag in range(1, n_lag):
            lag_sums[lag] += e * hist[head + lag]
    else:
        for lag in range(1, n_lag):
            if fine[head + lag]:
                lag_sums[lag] += e * hist[head + lag]
    head = head - 1 if head > 0 else n_lag - 1
    hist[head] = e if ok else 0.0
    hist[head + n_lag] = hist[head]
    fine[head] = ok
    fine[head + n_lag] = ok
    return head


@jit
def _ls_scores(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    y: FloatArray,
    use: BoolArray,
    h: float,
    p: FloatArray,
    edges: NDArray[np.int64],
    S: FloatArray,
    stats: bool,
    e_stats: FloatArray,
    lag_sums: FloatArray,
) -> None:
    """Per block b of the fitted samples (ranks edges[b] .. edges[b+1]): S[b] = sum W_k e_k,
    e = y - W p. With ``stats``: e_stats = (sum e^2, sum y^2), lag_sums[0] = sum e_k^2 and
    lag_sums[l] = sum of e_k e_{k-l-1} (l >= 1) over fitted samples whose predecessor is
    fitted too."""
    n_lag = lag_sums.shape[0]
    hist = np.zeros(2 * n_lag)
    fine = np.zeros(2 * n_lag, dtype=np.bool_)
    # np.int64(0), not 0: numba types a constant as a literal and would compile _score
    # (and regressor_row for r) once more for it, besides the int64 of the later calls
    head: int = np.int64(0)  # type: ignore[assignment]
    m = p.shape[0]
    w = np.zeros(m)
    n_blocks = S.shape[0]
    r: int = np.int64(0)  # type: ignore[assignment]  # not a literal 0: see _ls_scores
    bi = 0
    before = -1
    for k in range(phi.shape[0]):
        if not use[k]:
            continue
        regressor_row(phi, sgn, g, gs, r, k, h, w)
        e = y[k]
        for i in range(m):
            e -= w[i] * p[i]
        while bi + 1 < n_blocks and r >= edges[bi + 1]:
            bi += 1
        r += 1
        head = _score(e, w, y[k], bi, S, stats, e_stats, lag_sums, hist, fine, head, k - before - 1)
        before = k


@jit
def _iv_scores(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    y: FloatArray,
    use: BoolArray,
    h: float,
    offset_cos: bool,
    p: FloatArray,
    window: int,
    last: NDArray[np.int64],
    offsets: NDArray[np.int64],
    sims: FloatArray,
    edges: NDArray[np.int64],
    S: FloatArray,
    stats: bool,
    e_stats: FloatArray,
    lag_sums: FloatArray,
) -> None:
    """_ls_scores with the instruments: S[b] = sum Z_k e_k over the samples the instruments
    are used at, Z from the simulated angles ``sims`` (_iv_normal_equations)."""
    n = phi.shape[0]
    n_lag = lag_sums.shape[0]
    hist = np.zeros(2 * n_lag)
    fine = np.zeros(2 * n_lag, dtype=np.bool_)
    head: int = np.int64(0)  # type: ignore[assignment]
    m = p.shape[0]
    w = np.zeros(m)
    z = np.zeros(m)
    n_blocks = S.shape[0]
    r: int = np.int64(0)  # type: ignore[assignment]  # not a literal 0: see _ls_scores
    q = 0
    bi = 0
    slot = 0
    before = -1
    for wi in range(last.shape[0]):
        start = wi * window
        stop = min(start + window, n)
        if last[wi] < 0:
            for k in range(start, stop):
                r += use[k]
            continue
        sim = sims[offsets[slot] : offsets[slot + 1]]
        slot += 1
        for k in range(start, stop):
            if not use[k]:
                continue
            rr = r
            r += 1
            ph = k - start
            if ph < 3 or ph >= window - 3:
                continue
            regressor_row(phi, sgn, g, gs, rr, k, h, w)
            _instrument_row(sim, ph, h, offset_cos, z)
            e = y[k]
            for i in range(m):
                e -= w[i] * p[i]
            while bi + 1 < n_blocks and q >= edges[bi + 1]:
                bi += 1
            q += 1
            head = _score(
                e, z, y[k], bi, S, stats, e_stats, lag_sums, hist, fine, head, k - before - 1
            )
            before = k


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
    zi = signal.sosfilt_zi(sos)
    x = source(0, edge + 1)
    left = 2 * x[0] - x[edge:0:-1]
    _, z = signal.sosfilt(sos, left, zi=zi * left[0])
    starts = np.arange(0, n, FILTER_BLOCK, dtype=np.int64)
    states = []
    for first in starts.tolist():
        states.append(z)
        _, z = signal.sosfilt(sos, source(first, min(first + FILTER_BLOCK, n)), zi=z)
    x = source(n - edge - 1, n)
    right = 2 * x[-1] - x[-2::-1]
    tail, z = signal.sosfilt(sos, right, zi=z)
    _, z = signal.sosfilt(sos, tail[::-1], zi=zi * tail[-1])
    ranks = _ranks(use, starts)
    for i in range(starts.size - 1, -1, -1):
        first = int(starts[i])
        forward, _ = signal.sosfilt(sos, source(first, min(first + FILTER_BLOCK, n)), zi=states[i])
        back, z = signal.sosfilt(sos, forward[::-1], zi=z)
        _gather(use, first, back[::-1], out, int(ranks[i]))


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


def _margins(cutoff_hz: float, T: float, options: BatchOptions) -> tuple[int, int]:
    """Samples left out around rest and at the segment's ends (module docstring, step 4)."""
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
    is the largest speed the filtered angle does not see there (module docstring, step 4)."""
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


def _without_unseen_reversals(
    fit: _Fit, ls: _LeastSquares, unseen: NDArray[np.float32], km: float
) -> tuple[_Fit, _LeastSquares]:
    """The fit without the samples where km * unseen / J, J the fit's inertia, is at least
    the filtered angle's speed (module docstring, step 4): refitted with each new J until the
    samples left are those of the last fit (the masks are nested) or J moved by at most
    ``UNSEEN_TOLERANCE`` of itself, at most ``UNSEEN_ITERATIONS`` times. The columns of the
    samples left are those of ``fit`` (a subset of its samples). The last fit with J > 0 is
    kept where a refit has J <= 0 or too few samples would remain."""
    base = fit
    use = np.empty_like(base.use)
    for _ in range(UNSEEN_ITERATIONS):
        J = float(ls.p[0])
        if not (J > 0.0 and math.isfinite(J)):
            break
        n_use = _seen_reversals(base.phi, base.use, unseen, base.T, km / J, use)
        if n_use == fit.n_use or n_use < MIN_FITTED:
            break
        keep = use[base.use]
        trial = replace(
            base,
            use=use.copy(),
            n_use=n_use,
            sgn=base.sgn[keep],
            g=base.g[keep] if base.g.size else base.g,
            gs=base.gs[keep] if base.gs.size else base.gs,
        )
        trial_ls = _least_squares(trial)
        if trial_ls is None or not (trial_ls.p[0] > 0.0 and math.isfinite(trial_ls.p[0])):
            break
        fit, ls = trial, trial_ls
        if abs(float(ls.p[0]) - J) <= UNSEEN_TOLERANCE * J:
            break
    return fit, ls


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


@dataclass(frozen=True)
class _Instruments:
    """The instruments' simulation (_iv_normal_equations): window length, each window's last
    used phase (-1: none), the simulated angles of the windows used, the count used."""

    window: int
    last: NDArray[np.int64]
    offsets: NDArray[np.int64]
    sims: FloatArray
    n_use: int


_NO_INSTRUMENTS = _Instruments(
    0, np.zeros(0, dtype=np.int64), np.zeros(1, dtype=np.int64), np.zeros(0), 0
)


@dataclass(frozen=True)
class _LeastSquares:
    fit: _Fit
    A: FloatArray
    scale: FloatArray
    p: FloatArray
    condition: float


def _least_squares(fit: _Fit) -> _LeastSquares | None:
    A = np.zeros((fit.n_p, fit.n_p))
    b = np.zeros(fit.n_p)
    sq = np.zeros(fit.n_p)
    _normal_equations(fit.phi, fit.sgn, fit.g, fit.gs, fit.y, fit.use, fit.T, A, b, sq)
    scale = np.sqrt(sq / fit.n_use)
    scale[scale <= 0] = 1.0
    solved = _solve(A, b, scale)
    if solved is None:
        return None
    p, cond_a = solved
    return _LeastSquares(fit, A, scale, p, math.sqrt(cond_a))  # cond(W) from cond(W'W)


def _run_scores(
    fit: _Fit,
    inst: _Instruments,
    p: FloatArray,
    n_blocks: int,
    n_use: int,
    stats: bool,
    e_stats: FloatArray,
    lag_sums: FloatArray,
) -> FloatArray:
    S = np.zeros((n_blocks, fit.n_p))
    edges = np.linspace(0, n_use, n_blocks + 1).astype(np.int64)
    lags = lag_sums if stats else lag_sums[:0]
    if inst.window == 0:
        _ls_scores(
            fit.phi,
            fit.sgn,
            fit.g,
            fit.gs,
            fit.y,
            fit.use,
            fit.T,
            p,
            edges,
            S,
            stats,
            e_stats,
            lags,
        )
    else:
        _iv_scores(
            fit.phi,
            fit.sgn,
            fit.g,
            fit.gs,
            fit.y,
            fit.use,
            fit.T,
            fit.offset_cos,
            p,
            inst.window,
            inst.last,
            inst.offsets,
            inst.sims,
            edges,
            S,
            stats,
            e_stats,
            lags,
        )
    return S


def fit_delay(fit: _Fit) -> float | None:
    """The current's delay in [0, 1] samples that minimises the torque residual with p fitted
    alongside (module docstring, after step 5): least squares of fit.y, taken as sampled, on
    (W, D); when the unconstrained delay is outside [0, 1], the nearer end (the residual is a
    parabola in it). None when the regressor is singular."""
    m = fit.n_p
    G = np.zeros((m + 2, m + 2))
    _delay_gram(fit.phi, fit.sgn, fit.g, fit.gs, fit.y, fit.use, fit.T, G)
    A, b = G[: m + 1, : m + 1], G[: m + 1, m + 1]
    scale = np.sqrt(np.diag(A) / max(fit.n_use, 1))
    scale[scale <= 0] = 1.0
    solved = _solve(A, b, scale)
    if solved is None:
        return None
    delay = float(solved[0][m])
    return min(max(delay, 0.0), 1.0) if math.isfinite(delay) else None


def _relative_error(fit: _Fit, p: FloatArray) -> float:
    """||km I_f - W p|| / ||km I_f|| over the fitted samples."""
    e_stats = np.zeros(2)
    _run_scores(fit, _NO_INSTRUMENTS, p, 1, fit.n_use, True, e_stats, np.zeros(0))
    return math.sqrt(e_stats[0] / e_stats[1]) if e_stats[1] > 0 else math.nan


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
        current at t_k (delay 0). None (default): the delay is fitted (module docstring, after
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

    Returns
    -------
    BatchEstimate or None
        None when fewer than 50 samples (or fewer than 10 per parameter) can be fitted, or the
        regressor is singular (e.g. motion in one direction only leaves tau_c and a constant
        offset inseparable). When that is so only because of the samples at or above
        ``BatchOptions.saturation_current_a`` and their margins, the fit is made with them
        (a note says so): a current clipped at its limit is what the drive was asked for.
        When it is so because of the margins around samples missing one at a time (lost
        messages), the fit is made with those linearly interpolated (a note says so).
    """
    opts = options or BatchOptions()

    def estimate(a: FloatArray, c: FloatArray, o: BatchOptions) -> BatchEstimate | None:
        return _batch_estimate(
            a,
            c,
            sample_time_s,
            km,
            offset_cos,
            held_current,
            harmonic,
            quantum,
            current_delay,
            o,
        )

    def fitted(a: FloatArray, c: FloatArray, o: BatchOptions) -> BatchEstimate | None:
        result = _with_saturated(estimate, a, c, o)
        if result is not None:
            return result
        filled = _single_gaps_filled(a, c)
        if filled is None:
            return None
        result = _with_saturated(estimate, filled[0], filled[1], o)
        if result is None:
            return None
        note = (
            f"too few samples to fit with margins around the {filled[2]} samples missing one "
            "at a time (lost messages); fitted with them linearly interpolated"
        )
        return replace(result, notes=(*result.notes, note))

    if opts.cutoff_hz is not None:
        return fitted(angle, current, opts)
    # the trials on a long log's head need only the spectral cut-off: a forked copy finds it
    # and makes them while this process fits the whole log (_SelectionPlan.cutoffs); a log of
    # at most SELECTION_WINDOWS of the shortest windows is compared whole, here
    elsewhere = None
    if forking() and np.asarray(angle).size > SELECTION_WINDOWS * MIN_SELECTION_WINDOW:

        def trials_there() -> tuple[float, list[_Trial]]:
            a = np.asarray(angle, dtype=np.float64)
            f0 = _spectral_cutoff(a, float(sample_time_s), opts, quantum, np.empty(a.size))[0]
            plan = _SelectionPlan.of(f0, angle, current, sample_time_s, opts)
            if not plan.higher or plan.whole:  # nothing to compare, or all compared here
                return f0, []
            return f0, plan.trials(plan.check(km, offset_cos or harmonic), fitted, opts)

        elsewhere = in_child(trials_there)
    try:
        result = fitted(angle, current, opts)
        if result is None:
            return None
        plan = _SelectionPlan.of(result.cutoff_hz, angle, current, sample_time_s, opts)
        there: list[_Trial] | None = None  # the head's trials, made in the copy
        if elsewhere is not None:
            f0, trials = elsewhere()
            # a whole log's are made here, and all where the copy's cut-off is another (the
            # whole log's fit was of gap-filled samples)
            if f0 == result.cutoff_hz and not plan.whole:
                there = trials
        return _selected_cutoff(result, plan, fitted, km, offset_cos or harmonic, opts, there)
    finally:
        if elsewhere is not None:
            elsewhere.close()


_Trial = tuple[float, "BatchEstimate | None", float]  # a cut-off, its fit, its check's error


@dataclass(frozen=True)
class _SelectionPlan:
    """The cut-offs compared (module docstring, step 8) and the samples they are compared on:
    ``n`` of the log's head (``whole``: all of it)."""

    f0: float
    higher: tuple[float, ...]
    window: int
    n: int
    whole: bool
    angle: FloatArray
    current: FloatArray
    T: float

    @classmethod
    def of(
        cls, f0: float, angle: FloatArray, current: FloatArray, T: float, opts: BatchOptions
    ) -> _SelectionPlan:
        fs = 1.0 / T
        higher = tuple(f0 * m for m in opts.cutoff_factors if f0 * m <= fs / 5.0 * (1.0 + 1e-12))
        window = max(MIN_SELECTION_WINDOW, round(SELECTION_PERIODS / (f0 * T)))
        size = np.asarray(angle).size
        n = min(size, SELECTION_SAMPLES, SELECTION_WINDOWS * window)
        window = _check_window(window, n)
        return cls(f0, higher, window, n, n == size, angle, current, T)

    @property
    def cutoffs(self) -> tuple[float, ...]:
        """The cut-offs the head is fitted at: the spectral one first, unless the head is
        the whole log (its spectral fit is then the log's own), and the higher ones. On a
        long log a forked copy makes these fits while this process fits the whole log; a
        whole log's are made here after its spectral fit (on this 2-core machine, where two
        busy processes each run 1.3-1.4 times slower than one alone, a copy making half of
        them saved nothing up to 45 000 samples, 4 % at 60 000)."""
        return self.higher if self.whole else (self.f0, *self.higher)

    def head(self) -> tuple[FloatArray, FloatArray]:
        return (
            np.asarray(self.angle[: self.n], dtype=np.float64),
            np.asarray(self.current[: self.n], dtype=np.float64),
        )

    def check(self, km: float, offset_cos: bool) -> _SimulationCheck:
        head_a, head_c = self.head()
        return _SimulationCheck.of(head_a, head_c, self.T, km, offset_cos, self.window)

    def trials(
        self,
        check: _SimulationCheck,
        fitted: Callable[[FloatArray, FloatArray, BatchOptions], BatchEstimate | None],
        opts: BatchOptions,
    ) -> list[_Trial]:
        """The head's fits at :attr:`cutoffs`, with their errors."""
        head_a, head_c = self.head()
        out: list[_Trial] = []
        for f in self.cutoffs:
            trial = fitted(head_a, head_c, replace(opts, cutoff_hz=f))
            out.append((f, trial, check.error(trial)))
        return out


def _selected_cutoff(
    spectral: BatchEstimate,
    plan: _SelectionPlan,
    fitted: Callable[[FloatArray, FloatArray, BatchOptions], BatchEstimate | None],
    km: float,
    offset_cos: bool,
    opts: BatchOptions,
    there: list[_Trial] | None,
) -> BatchEstimate:
    """The fit at the spectral cut-off (``spectral``) or, when the model fitted at one of the
    higher cut-offs simulates the log's head at least ``opts.selection_margin`` times better,
    the fit at that one (module docstring, step 8). ``there``: the head's trials made in a
    forked copy (None: they are made here)."""
    f0 = plan.f0
    if not plan.higher:
        return replace(spectral, cutoff_spectral_hz=f0, cutoff_trials=((f0, math.nan),))
    if there is None:
        check = plan.check(km, offset_cos)
        made = plan.trials(check, fitted, opts)
        if plan.whole:  # the spectral fit is the whole log's
            made.insert(0, (f0, spectral, check.error(spectral)))
    else:
        made = there
    trials = [(f, e) for f, _, e in made]
    best, best_error = None, math.inf
    for _, trial, e in made[1:]:
        if e < best_error:
            best, best_error = trial, e
    e0 = trials[0][1]
    # physical or not is the whole log's spectral fit's; the margin needs the head's error
    physical = is_physical(spectral)
    better = math.isfinite(e0) and best_error * opts.selection_margin <= e0
    chosen = spectral
    if best is not None and (better or not physical):
        again = (
            best
            if plan.whole
            else fitted(plan.angle, plan.current, replace(opts, cutoff_hz=best.cutoff_hz))
        )
        if again is not None and is_physical(again):
            note = (
                f"cut-off {again.cutoff_hz:.4g} Hz, {again.cutoff_hz / f0:.3g} times the "
                f"spectrum's {f0:.4g} Hz: its model simulates the log "
                + (
                    f"{e0 / best_error:.3g} times better"
                    if physical
                    else "where the spectral cut-off's model is not physical"
                )
                + f" (RMS angle error {best_error:.3g} over windows of {plan.window} samples)"
            )
            chosen = replace(again, notes=(*again.notes, note))
    return replace(chosen, cutoff_spectral_hz=f0, cutoff_trials=tuple(trials))


def _check_window(window: int, n: int) -> int:
    """The simulation check's windows: ``window`` samples, at most a quarter of ``n``."""
    return min(window, max(n // 4, 2))


def is_physical(est: BatchEstimate | None) -> bool:
    """A finite estimate with J > 0."""
    return est is not None and bool(np.isfinite(est.p).all()) and est.p[0] > 0


@dataclass(frozen=True)
class _SimulationCheck:
    """The log's head (angle with NaN where missing, current gaps filled) and the starting
    states of its windows of ``window`` samples (the angle through a zero-phase low-pass at
    ``SELECTION_STATE`` times the rate, and its central-difference velocity): a model's
    simulation error there (:meth:`error`)."""

    angle: FloatArray
    current: FloatArray
    phi0: FloatArray
    v0: FloatArray
    starts: NDArray[np.int64]
    window: int
    T: float
    km: float
    offset_cos: bool

    @classmethod
    def of(
        cls,
        angle: FloatArray,
        current: FloatArray,
        T: float,
        km: float,
        offset_cos: bool,
        window: int,
    ) -> _SimulationCheck:
        fs = 1.0 / T
        phi = np.empty(angle.size)
        _fill_gaps(angle, phi)
        cur = np.empty(current.size)
        _fill_gaps(current, cur)
        smooth = filtfilt_bounded(signal.butter(4, SELECTION_STATE * fs, fs=fs, output="sos"), phi)
        window = _check_window(window, angle.size)
        starts = np.arange(0, angle.size - window + 1, window, dtype=np.int64)
        v0 = velocities(smooth, starts, T)
        return cls(angle, cur, smooth[starts].copy(), v0, starts, window, T, km, offset_cos)

    def error(self, est: BatchEstimate | None) -> float:
        """RMS of the simulated minus the logged angle over the windows' logged samples, the
        model driven by the logged current as its fit timed it (``current_delay``); NaN
        without an estimate, with J <= 0 or when the simulation leaves the finite range."""
        if est is None or not is_physical(est) or not self.starts.size:
            return math.nan
        # the current held over [t_k, t_k+1): the current at k + 0.5 - delay, interpolated
        shift = 0.5 - est.current_delay
        idx = np.clip(np.arange(self.current.size) + shift, 0.0, self.current.size - 1.0)
        cur = np.interp(idx, np.arange(self.current.size), self.current)
        r = est.ripple
        ripple = (
            np.array([r.sin_coefficient, r.cos_coefficient, r.per_rad])
            if r is not None
            else np.zeros(3)
        )
        out = np.empty((self.starts.size, self.window))
        free_run_windows(
            np.ascontiguousarray(est.p, dtype=np.float64),
            self.km,
            self.T,
            self.offset_cos,
            self.phi0,
            self.v0,
            self.starts,
            self.window,
            cur,
            out,
            ripple,
        )
        e = out - self.angle[self.starts[:, None] + np.arange(self.window)]
        logged = np.isfinite(e)  # NaN where the angle is missing (the simulation checked first)
        if not np.isfinite(out).all() or not logged.any():
            return math.nan
        return float(np.sqrt(np.mean(np.square(e[logged]))))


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


def _single_gaps_filled(
    angle: FloatArray, current: FloatArray
) -> tuple[FloatArray, FloatArray, int] | None:
    """Copies of ``angle`` and ``current`` in which each sample missing (non-finite in either)
    between two complete samples has its missing values the mean of its neighbours', and the
    count of them; None when there is none."""
    a = np.array(angle, dtype=np.float64)
    c = np.array(current, dtype=np.float64)
    bad = ~(np.isfinite(a) & np.isfinite(c))
    single = np.zeros_like(bad)
    single[1:-1] = bad[1:-1] & ~bad[:-2] & ~bad[2:]
    k = np.flatnonzero(single)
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
    """:func:`batch_estimate` with the options given."""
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
    cutoff, floor = _spectral_cutoff(a, T, opts, quantum, phi, cur)
    if opts.cutoff_hz is not None:
        cutoff = min(opts.cutoff_hz, 0.45 * fs)
    sos = signal.butter(opts.order, cutoff, fs=fs, output="sos")
    motion = motion_signs(phi, sign_filter(cutoff, T, opts.sign_bandwidth), T, scratch=cur)
    _fill_gaps(c, cur)
    unseen = (
        _unseen_speed(cur, sos, T, _margins(cutoff, T, opts)[0]) if opts.unseen_reversals else None
    )
    # velocity noise of the filtered angle: sqrt(int_0^fc (2 pi f)^2 floor df); rest below 5x
    v_noise = 2.0 * math.pi * math.sqrt(floor * cutoff**3 / 3.0)
    rest = max(5.0 * v_noise, 1e-12)
    fitted = math.nan
    if current_delay is not None:
        if not (math.isfinite(current_delay) and current_delay >= 0):
            msg = f"current_delay must be >= 0 samples, got {current_delay!r}"
            raise OptionError(msg)
        delay = float(current_delay)
    elif held_current is not None:
        delay = 0.5 if held_current else 0.0
    else:
        # fitted on at most TIMING_SAMPLES samples (the log's head, filtered on its own), on
        # the current in amperes: the same delay, to the bit, whatever km is
        m = min(n, TIMING_SAMPLES)
        head = _filter_angle(
            phi[:m].copy(), valid[:m], sos, offset_cos, T, cutoff, rest, opts, motion[:m], harmonic
        )
        if head is not None:
            y = _filter_torque(cur[:m].copy(), sos, 1.0, 0.0)
            trial = _Fit(
                head[0],
                y,
                head[1],
                head[2],
                head[3],
                head[4],
                offset_cos,
                T,
                head[5],
                harmonic,
            )
            if unseen is not None:  # in amperes: km = 1
                head_ls = _least_squares(trial)
                if head_ls is not None:
                    trial, _ = _without_unseen_reversals(trial, head_ls, unseen[:m], 1.0)
                del head_ls
            found = fit_delay(trial)
            fitted = math.nan if found is None else found
            del y, trial
        del head
        if not math.isfinite(fitted):
            delay = 0.5
        elif opts.timing == "fitted":
            delay = fitted
        else:
            delay = 0.5 if fitted >= 0.25 else 0.0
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
    ripple = _ripple(fit, sos, cutoff, opts) if opts.ripple else None
    if ripple is not None:
        kept = _with_ripple(fit, ls, ripple, km, sos, cutoff, opts)
        if kept is None:
            notes.append(
                f"a position ripple sin(n phi), n = {ripple.per_rad:.4g} per rad (or m), explains "
                f"{100 * ripple.residual_share:.0f} % of the residual, but the model with it "
                "simulates the log no better: fitted without it"
            )
            ripple = None
        else:
            ls = kept
            notes.append(
                f"a position ripple sin(n phi), n = {ripple.per_rad:.4g} per rad (or m), "
                f"{ripple.amplitude:.3g} peak, explains {100 * ripple.residual_share:.0f} % of "
                "the residual: fitted with it (the estimate is that of the torque without it)"
            )
    cov_ls, rel, rms, tau = _covariance(fit, _NO_INSTRUMENTS, fit.n_use, ls.p, ls.A, opts)
    p, cov, method = ls.p, cov_ls, "LS"
    sim_ratio = math.nan
    if opts.instrumental:
        iv = _instrumental(fit, km, ls.p, ls.scale, cutoff, opts)
        if iv is not None:
            p_iv, A_iv, inst, sim_ratio = iv
            cov_iv, rel_iv, rms_iv, _ = _covariance(fit, inst, inst.n_use, p_iv, A_iv, opts)
            ratio = _std_ratio(cov_iv, cov_ls)
            if ratio > opts.iv_max_std_ratio:
                notes.append(
                    f"instrumental variables: a std {ratio:.3g} times the least-squares one "
                    "(weak instruments); least squares kept"
                )
            elif not sim_ratio <= opts.iv_max_simulation_ratio:
                notes.append(
                    f"instrumental variables: the model simulates the log {sim_ratio:.3g} times "
                    "worse than with the least-squares estimate; least squares kept"
                )
            else:
                p, cov, method, rel, rms = p_iv, cov_iv, "IV", rel_iv, rms_iv
        else:
            notes.append("instrumental-variable refinement did not converge; least squares kept")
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


@jit
def _rows_at(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    idx: NDArray[np.int64],
    ranks: NDArray[np.int64],
    h: float,
    W: FloatArray,
) -> None:
    """W[i] = the regressor row (:func:`regressor_row`) of sample idx[i], the ranks[i]-th
    fitted one."""
    w = np.zeros(W.shape[1])
    for i in range(idx.shape[0]):
        regressor_row(phi, sgn, g, gs, ranks[i], idx[i], h, w)
        W[i, :] = w


def _sample_rows(fit: _Fit) -> tuple[NDArray[np.int64], FloatArray]:
    """At most ``ROWS`` fitted samples, evenly spread (every k-th): their indices and
    regressor rows."""
    every = max(1, math.ceil(fit.n_use / ROWS))
    picked = []
    rank = 0
    for a in range(0, fit.use.size, FILTER_BLOCK):
        at = np.flatnonzero(fit.use[a : a + FILTER_BLOCK])
        picked.append(at[(-rank) % every :: every] + a)
        rank += at.size
    idx = np.concatenate(picked)
    ranks = np.arange(0, fit.n_use, every)[: idx.size]
    W = np.empty((idx.size, fit.n_p))
    _rows_at(fit.phi, fit.sgn, fit.g, fit.gs, idx, ranks, fit.T, W)
    return idx, W


def _ripple(fit: _Fit, sos: FloatArray, cutoff: float, opts: BatchOptions) -> Ripple | None:
    """The position ripple in the residual of the plain fit (module docstring, step 7), or None
    when none passes the test."""
    idx, W = _sample_rows(fit)
    y = fit.y[idx]
    # the subsample's own fit, so that its residual is orthogonal to its rows
    coef, *_ = np.linalg.lstsq(W, y, rcond=None)
    e = y - W @ coef
    ph = fit.phi[idx]
    speed = float(np.sqrt(np.mean(W[:, 1] ** 2)))
    found = search(W, e, ph, speed, cutoff, opts.ripple_false_alarm)
    if found is None or found.residual_share < opts.ripple_min_share:
        return None
    if not found.f_statistic > found.f_threshold:
        return None
    at = np.zeros(fit.phi.size, dtype=np.bool_)
    at[idx] = True
    buf = np.empty(FILTER_BLOCK)
    columns = np.empty((idx.size, 2))
    for i, wave in enumerate((np.sin, np.cos)):

        def source(a: int, b: int, wave: Callable[..., FloatArray] = wave) -> FloatArray:
            return wave(found.per_rad * fit.phi[a:b], out=buf[: b - a])

        col = np.empty(idx.size)
        _filtfilt_at(sos, fit.phi.size, source, at, col)
        columns[:, i] = col
    return fit_ripple(W, y, columns, found)


def _with_ripple(
    fit: _Fit,
    ls: _LeastSquares,
    ripple: Ripple,
    km: float,
    sos: FloatArray,
    cutoff: float,
    opts: BatchOptions,
) -> _LeastSquares | None:
    """The least-squares fit of ``fit.y`` with the ripple's torque, filtered as the torque is,
    taken off (in place), when the model it gives simulates the instruments' windows (at most
    ``RIPPLE_CHECK_SAMPLES`` samples of them) better than ``ls`` does without it (module
    docstring, step 7); else None, with the torque added back (``fit.y`` as it was, to
    rounding)."""
    inst = _simulation_windows(fit, cutoff, opts)
    inst = _checked(inst, _every(inst, RIPPLE_CHECK_SAMPLES))
    error = _model_error(fit, km, ls.p, inst)
    torque = ripple.torque(fit.phi)
    torque = filtfilt_bounded(sos, torque, out=torque)
    y = fit.y
    y -= torque
    found = _least_squares(fit)
    if found is not None and error is not None:
        error_with = _model_error(fit, km, found.p, inst)
        if error_with is not None and error_with < error:
            return found
    y += torque
    return None


def _std_ratio(cov: FloatArray, cov_ls: FloatArray) -> float:
    """The largest std of ``cov`` over the same parameter's std of ``cov_ls`` (inf when one
    is not finite)."""
    a, b = np.diag(cov), np.diag(cov_ls)
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and np.all(b > 0)):
        return math.inf
    return float(np.sqrt(np.max(np.clip(a, 0.0, None) / b)))


def _covariance(
    fit: _Fit,
    inst: _Instruments,
    n_use: int,
    p: FloatArray,
    A: FloatArray,
    opts: BatchOptions,
) -> tuple[FloatArray, float, float, float]:
    """Sandwich covariance over blocks; relative torque error, its RMS, correlation time."""
    max_lag = 200
    lag_sums = np.zeros(max_lag)
    e_stats = np.zeros(2)
    # first pass with the block count at its maximum; the correlation time then sets blocks
    # of at least 5 correlation times (fewer blocks when the residual is slow); the residual
    # statistics are those of the first pass, the second recomputes the block scores only
    tau = 1.0
    m = p.size
    S = np.zeros((0, m))
    for _ in range(2):
        n_blocks = int(max(8, min(opts.n_blocks, n_use // max(1, math.ceil(5 * tau)))))
        if n_blocks != S.shape[0]:
            S = _run_scores(fit, inst, p, n_blocks, n_use, S.shape[0] == 0, e_stats, lag_sums)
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
    meat = S.T @ S * (n_blocks / max(n_blocks - m, 1))
    try:
        A_inv = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        A_inv = np.full((m, m), np.nan)
    cov = A_inv @ meat @ A_inv.T
    rel = math.sqrt(e_stats[0] / e_stats[1]) if e_stats[1] > 0 else math.nan
    rms = math.sqrt(e_stats[0] / n_use)
    return cov, rel, rms, tau


def _instrumental(
    fit: _Fit,
    km: float,
    p0: FloatArray,
    scale: FloatArray,
    cutoff: float,
    opts: BatchOptions,
) -> tuple[FloatArray, FloatArray, _Instruments, float] | None:
    """IV iterations from p0 (at most ``opts.iv_iterations``, fewer when a step changes no
    parameter by 1e-3): (p, Z'W, the instruments' simulation, the windows' simulation error
    with p over that with p0), or None when a solve fails or the simulation leaves the physical
    range."""
    if not (np.all(np.isfinite(p0)) and p0[0] > 0):
        return None
    inst = _simulation_windows(fit, cutoff, opts)
    if inst.sims.size > IV_SAMPLES:  # a long log: every k-th window
        inst = _checked(inst, _every(inst, IV_SAMPLES), fit.use)
    p = p0.copy()
    m = fit.n_p
    A = np.zeros((m, m))
    error_start = math.nan
    every = _every(inst, CHECK_SAMPLES)
    for _ in range(max(1, opts.iv_iterations)):
        A[:] = 0.0
        b = np.zeros(m)
        sq = np.zeros(m)
        if not _iv_pass(fit, km, p, inst, A, b, sq):
            return None
        if math.isnan(error_start):
            error_start = _simulation_error(fit.phi, inst, every)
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
    # the result's own simulation of the same windows, into scratch (the covariance uses the
    # last instruments)
    error_end = _model_error(fit, km, p, _checked(inst, every))
    if error_end is None:
        return None
    ratio = error_end / error_start if error_start > 0 else 1.0
    return p, A, inst, ratio


def _instruments(window: int, last: NDArray[np.int64], n_use: int) -> _Instruments:
    """Room for the simulation of the windows whose last used phase ``last`` gives."""
    lengths = last[last >= 0] + 3
    offsets = np.zeros(lengths.size + 1, dtype=np.int64)
    np.cumsum(lengths, out=offsets[1:])
    return _Instruments(window, last, offsets, np.empty(int(offsets[-1])), n_use)


def _simulation_windows(fit: _Fit, cutoff: float, opts: BatchOptions) -> _Instruments:
    """The instruments' windows (``BatchOptions.iv_window_s``): every window with a fitted
    sample 3 or more from its ends, whose differences do not straddle a restart."""
    window_s = opts.iv_window_s or min(max(50.0 / cutoff, 0.1), 2.0)
    window = max(20, round(window_s / fit.T))
    last, n_use = _iv_windows(fit.use, window)
    return _instruments(window, last, n_use)


def _every(inst: _Instruments, samples: int) -> int:
    """Every how many of its windows to read so that at most about ``samples`` simulated
    samples are (the checks' ``CHECK_SAMPLES`` and ``RIPPLE_CHECK_SAMPLES``, the IV's
    ``IV_SAMPLES``)."""
    return max(1, math.ceil(inst.sims.size / samples))


def _checked(inst: _Instruments, every: int, use: BoolArray | None = None) -> _Instruments:
    """Every ``every``-th of the windows ``inst`` simulates, with room of their own; with
    ``use``, the count of the samples their instruments are used at (else 0)."""
    checked = inst.last.copy()
    used = np.flatnonzero(checked >= 0)
    checked[used[np.arange(used.size) % every != 0]] = -1
    n_use = 0
    if use is not None:
        w = inst.window
        for i in np.flatnonzero(checked >= 0).tolist():
            n_use += int(np.count_nonzero(use[i * w + 3 : min((i + 1) * w, use.size + 3) - 3]))
    return _instruments(inst.window, checked, n_use)


def _model_error(fit: _Fit, km: float, p: FloatArray, inst: _Instruments) -> float | None:
    """The simulation error (:func:`_simulation_error`) of the model p over the windows of
    ``inst``, or None when the simulation leaves the physical range."""
    m = fit.n_p
    if not _iv_pass(fit, km, p, inst, np.zeros((m, m)), np.zeros(m), np.zeros(m)):
        return None
    return _simulation_error(fit.phi, inst, 1)


def _iv_pass(
    fit: _Fit,
    km: float,
    p: FloatArray,
    inst: _Instruments,
    A: FloatArray,
    b: FloatArray,
    sq: FloatArray,
) -> bool:
    """One :func:`_iv_normal_equations` pass over ``fit`` with the model p: the instruments'
    simulation into ``inst.sims``, Z'W, Z'y and the squares added into A, b, sq."""
    return bool(
        _iv_normal_equations(
            p,
            km,
            fit.T,
            fit.offset_cos,
            fit.phi,
            fit.sgn,
            fit.g,
            fit.gs,
            fit.y,
            fit.use,
            inst.window,
            inst.last,
            inst.offsets,
            inst.sims,
            A,
            b,
            sq,
        )
    )


def _simulation_error(phi: FloatArray, inst: _Instruments, every: int) -> float:
    """RMS of the instruments' simulated angle minus the filtered angle over the simulated
    samples of every ``every``-th simulated window, relative to the RMS of the angle's change
    from each window's start (nan when no window is simulated)."""
    error = change = 0.0
    slot = -1
    for wi in range(inst.last.shape[0]):
        if inst.last[wi] < 0:
            continue
        slot += 1
        if slot % every:
            continue
        start = wi * inst.window
        length = int(inst.last[wi]) + 3
        measured = phi[start : start + length]
        sim = inst.sims[inst.offsets[slot] : inst.offsets[slot] + length]
        error += float(np.dot(sim - measured, sim - measured))
        change += float(np.dot(measured - measured[0], measured - measured[0]))
    return math.sqrt(error / change) if change > 0 else math.nan
