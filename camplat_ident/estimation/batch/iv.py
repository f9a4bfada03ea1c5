"""Step 6: instrumental variables from the model's own simulation.

The instruments are the regressors of the model simulated from the filtered measured state at
each window's start, driven by the logged current: noise-free, so uncorrelated with the
measured acceleration's noise that biases least squares towards a smaller inertia. The
windows' simulation error is also what the IV estimate (and step 7's ripple) is checked by.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident.estimation.batch.columns import _Fit
from camplat_ident.estimation.batch.kernels import _iv_normal_equations, _iv_windows
from camplat_ident.estimation.batch.least_squares import (
    _covariance,
    _Instruments,
    _LeastSquares,
    _solve,
    _std_ratio,
)
from camplat_ident.estimation.batch.options import (
    CHECK_SAMPLES,
    IV_SAMPLES,
    BatchOptions,
    BoolArray,
    FloatArray,
)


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


def _instrumental_step(
    fit: _Fit, km: float, ls: _LeastSquares, cov_ls: FloatArray, cutoff: float, opts: BatchOptions
) -> tuple[tuple[FloatArray, FloatArray, float, float] | None, float, str | None]:
    """Step 6 from the least-squares fit ``ls`` (covariance ``cov_ls``): the IV estimate's
    (p, cov, relative torque error, RMS torque error) when it is kept, else None; the
    simulation ratio (NaN without an IV estimate); the note saying why least squares is kept
    (None when it is not)."""
    iv = _instrumental(fit, km, ls.p, ls.scale, cutoff, opts)
    if iv is None:
        note = "instrumental-variable refinement did not converge; least squares kept"
        return None, math.nan, note
    p_iv, A_iv, inst, sim_ratio = iv
    cov_iv, rel_iv, rms_iv, _ = _covariance(fit, inst, inst.n_use, p_iv, A_iv, opts)
    ratio = _std_ratio(cov_iv, cov_ls)
    if ratio > opts.iv_max_std_ratio:
        note = (
            f"instrumental variables: a std {ratio:.3g} times the least-squares one "
            "(weak instruments); least squares kept"
        )
        return None, sim_ratio, note
    if not sim_ratio <= opts.iv_max_simulation_ratio:
        note = (
            f"instrumental variables: the model simulates the log {sim_ratio:.3g} times "
            "worse than with the least-squares estimate; least squares kept"
        )
        return None, sim_ratio, note
    return (p_iv, cov_iv, rel_iv, rms_iv), sim_ratio, None
