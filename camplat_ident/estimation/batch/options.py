"""Options and result of the batch reference fit, and the constants its steps read.

:class:`BatchOptions` checks each option where it is made; :class:`BatchEstimate` is what
``analyze`` reports (summary.json ``segments[].batch``). Steps are those of the package
docstring (:mod:`camplat_ident.estimation.batch`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from camplat_ident.errors import OptionError
from camplat_ident.estimation.confounders import Confounders
from camplat_ident.estimation.ripple import Ripple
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
UNSEEN_ITERATIONS = 3  # refits with the mask of unseen reversals (package docstring, step 4)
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
        Low-pass cut-off; None (default) chooses it from the data (package docstring, step 1).
    snr : float
        Spectral signal-to-noise ratio that sets the data-driven cut-off. Default 100.
    order : int
        Butterworth order (applied forward and backward). Default 4.
    reversal_margin_periods : float
        Samples within this many cut-off periods (1/cutoff) of rest or of a reversal are left
        out. Default 1.
    gap_margin_share : float
        Samples missing one at a time (lost messages) are interpolated and fitted where they
        leave too few to fit, and where the margins around them would leave out more than
        this share of the complete samples (a slow motion's low cut-off has long margins)
        and the fit with them interpolated is the more precise (the smaller covariance
        determinant); 1: only where too few are left. Default 0.5.
    n_blocks : int
        Blocks of the covariance's score sum (at most; each spans at least 5 correlation
        times of the residual). Default 64.
    instrumental : bool
        Refine by instrumental variables (package docstring, step 6). Default True.
    iv_window_s : float or None
        Length of the instrument simulation's windows; None: 50 cut-off periods, within
        [0.1, 2] s.
    iv_iterations : int
        Refinements at most. Default 3.
    saturation_current_a : float
        |current| at or above this is left out (with the margin). Default inf.
    iv_max_std_ratio : float
        The IV estimate is kept only when no parameter's std is above this many times its LS
        std (package docstring, step 6). Default 5.
    iv_max_simulation_ratio : float
        The IV estimate is kept only when the model it gives simulates the instruments'
        windows at most this many times worse (RMS angle error) than the LS estimate (module
        docstring, step 6). Default 1.5.
    ripple : bool
        Search the residual for a position ripple and, when one is found, fit with it
        (:mod:`camplat_ident.estimation.ripple`; package docstring, step 7). Default True.
    ripple_min_share : float
        The ripple is accepted only when it explains at least this share of the plain fit's
        residual sum of squares. Default 0.2.
    ripple_false_alarm : float
        The ripple test's false-alarm probability over all the frequencies searched.
        Default 1e-3.
    timing : str
        The current's delay the fit uses: "nearest" (default), the nearer of 0 (sampled) and
        0.5 (held) to the fitted delay; "fitted", the fitted delay (package docstring, after
        step 5).
    sign_bandwidth : float
        Corner of the filter sgn(v) is taken through, times the cut-off (package docstring,
        step 3). Default 4.
    unseen_reversals : bool
        Leave out the samples where the current's torque above the cut-off can reverse the
        motion unseen by the filtered angle (package docstring, step 4). Default True.
    cutoff_factors : tuple of float
        The cut-offs, as multiples (> 1) of the spectral one, whose fits are compared with it
        by simulation (package docstring, step 8); empty: the spectral cut-off. Only without
        ``cutoff_hz``. Default (1.5, 2, 3, 4, 6), each at most rate/5.
    selection_margin : float
        A compared cut-off replaces the spectral one only when its model simulates the log
        at least this many times better (RMS angle error). Default 1.5.
    fit_samples : int or None
        Where more samples than this (>= ``FIT_BLOCK``) would enter the fit, those of one
        block of FIT_BLOCK of them in each k do (in their order; k the least from n / this
        up that leaves at most this many; a note says so; package docstring, "A long log").
        None: every sample. Default ``FIT_SAMPLES``.
    """

    cutoff_hz: float | None = None
    snr: float = 100.0
    order: int = 4
    reversal_margin_periods: float = 1.0
    gap_margin_share: float = 0.5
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
        if not (0.0 <= self.gap_margin_share <= 1.0):
            msg = f"gap_margin_share must be in [0, 1], got {self.gap_margin_share!r}"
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
    ``ripple``: the position ripple found and fitted (package docstring, step 7), else None;
    p is then the estimate from the torque with the ripple's filtered torque taken off.
    ``unseen_reversal_samples``: the samples left out because the current's torque above the
    cut-off can reverse the motion there unseen by the filtered angle (package docstring,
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
            "residual_std_per_sample": (
                _finite_or_none(math.sqrt(self.confounders.sigma2))
                if self.confounders is not None
                else None
            ),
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
