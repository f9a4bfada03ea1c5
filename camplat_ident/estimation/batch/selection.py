"""Step 8: the cut-off checked by simulation.

The fit is also made at multiples of the spectral cut-off, and each model is simulated as an
identification is validated: driven by the logged current, restarted every few periods from
the smoothed angle, against the logged angle. A higher cut-off replaces the spectral one only
when its model simulates clearly better (or the spectral fit is not physical). A long log is
compared on its head and fitted whole at the cut-off chosen.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from camplat_ident.estimation.batch.columns import _fill_gaps
from camplat_ident.estimation.batch.options import (
    MIN_SELECTION_WINDOW,
    SELECTION_PERIODS,
    SELECTION_SAMPLES,
    SELECTION_STATE,
    SELECTION_WINDOWS,
    BatchEstimate,
    BatchOptions,
    FloatArray,
)
from camplat_ident.estimation.iir import butter_sos
from camplat_ident.estimation.signals import filtfilt_bounded, free_run_windows, velocities

_Trial = tuple[float, "BatchEstimate | None", float]  # a cut-off, its fit, its check's error


@dataclass(frozen=True)
class _SelectionPlan:
    """The cut-offs compared (package docstring, step 8) and the samples they are compared on:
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
        long log the caller's second process makes these fits while this process fits the
        whole log, and this process those not begun when it has; a whole log's are made here
        after its spectral fit (a copy making half of them saves next to nothing where two
        busy processes share two cores: docs/speed.md)."""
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
        return [head_trial(head_a, head_c, check, fitted, opts, f) for f in self.cutoffs]


def head_trial(
    angle: FloatArray,
    current: FloatArray,
    check: _SimulationCheck,
    fitted: Callable[[FloatArray, FloatArray, BatchOptions], BatchEstimate | None],
    opts: BatchOptions,
    cutoff_hz: float,
) -> _Trial:
    """The fit of the log's head at one of the cut-offs compared, checked by simulation (a
    job of the caller's second process, or made here)."""
    trial = fitted(angle, current, replace(opts, cutoff_hz=cutoff_hz))
    return cutoff_hz, trial, check.error(trial)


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
    the fit at that one (package docstring, step 8). ``there``: the head's trials made in a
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
        smooth = filtfilt_bounded(butter_sos(4, SELECTION_STATE * fs, fs), phi)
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
