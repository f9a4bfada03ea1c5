"""Step 7: a torque periodic in the angle, found in the plain fit's residual, fitted with W.

The search and its test are :mod:`camplat_ident.estimation.ripple`'s. Here the ripple's
columns are filtered as the torque is, at a subsample of the fitted rows, and its torque is
taken off the torque only when the model so fitted simulates the instruments' windows better.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from camplat_ident.estimation.batch.columns import _filtfilt_at, _Fit
from camplat_ident.estimation.batch.iv import _checked, _every, _model_error, _simulation_windows
from camplat_ident.estimation.batch.least_squares import (
    _least_squares,
    _LeastSquares,
    _sample_rows,
)
from camplat_ident.estimation.batch.options import RIPPLE_CHECK_SAMPLES, BatchOptions, FloatArray
from camplat_ident.estimation.ripple import Ripple, fit_ripple, search
from camplat_ident.estimation.signals import FILTER_BLOCK, filtfilt_bounded


def _ripple(fit: _Fit, sos: FloatArray, cutoff: float, opts: BatchOptions) -> Ripple | None:
    """The position ripple in the residual of the plain fit (package docstring, step 7), or None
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


def _ripple_step(
    fit: _Fit,
    ls: _LeastSquares,
    km: float,
    sos: FloatArray,
    cutoff: float,
    opts: BatchOptions,
) -> tuple[Ripple | None, _LeastSquares, str | None]:
    """Step 7 after the least-squares fit ``ls``: the ripple fitted (None when none is found
    or its model simulates no better), the least-squares fit then (of ``fit.y`` with the
    ripple's torque taken off, in place) and the note on the ripple found (None when none)."""
    ripple = _ripple(fit, sos, cutoff, opts)
    if ripple is None:
        return None, ls, None
    kept = _with_ripple(fit, ls, ripple, km, sos, cutoff, opts)
    if kept is None:
        note = (
            f"a position ripple sin(n phi), n = {ripple.per_rad:.4g} per rad (or m), explains "
            f"{100 * ripple.residual_share:.0f} % of the residual, but the model with it "
            "simulates the log no better: fitted without it"
        )
        return None, ls, note
    note = (
        f"a position ripple sin(n phi), n = {ripple.per_rad:.4g} per rad (or m), "
        f"{ripple.amplitude:.3g} peak, explains {100 * ripple.residual_share:.0f} % of "
        "the residual: fitted with it (the estimate is that of the torque without it)"
    )
    return ripple, kept, note
