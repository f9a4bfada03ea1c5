"""Step 5: least squares, its sandwich covariance and the current's delay.

W's columns are scaled to unit RMS for the solve. The covariance sums the scores over
contiguous blocks of at least five correlation times of the residual, so that its correlation
(filtered noise, unmodelled torques) counts without a model of it. The delay is fitted in
closed form (the interpolated current is linear in it). The refit without the unseen reversals
(step 4) is here too, being a sequence of fits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from camplat_ident.errors import OptionError
from camplat_ident.estimation.batch.columns import (
    _filter_angle,
    _filter_torque,
    _Fit,
    _seen_reversals,
)
from camplat_ident.estimation.batch.kernels import (
    _delay_gram,
    _iv_scores,
    _ls_scores,
    _normal_equations,
    rows_at,
)
from camplat_ident.estimation.batch.options import (
    MIN_FITTED,
    TIMING_SAMPLES,
    UNSEEN_ITERATIONS,
    UNSEEN_TOLERANCE,
    BatchOptions,
    BoolArray,
    FloatArray,
)
from camplat_ident.estimation.ripple import ROWS
from camplat_ident.estimation.signals import FILTER_BLOCK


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
    alongside (package docstring, after step 5): least squares of fit.y, taken as sampled, on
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


def _without_unseen_reversals(
    fit: _Fit, ls: _LeastSquares, unseen: NDArray[np.float32], km: float
) -> tuple[_Fit, _LeastSquares]:
    """The fit without the samples where km * unseen / J, J the fit's inertia, is at least
    the filtered angle's speed (package docstring, step 4): refitted with each new J until the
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
    rows_at(fit.phi, fit.sgn, fit.g, fit.gs, idx, ranks, idx.size, fit.T, W)
    return idx, W


def _current_timing(
    phi: FloatArray,
    valid: BoolArray,
    cur: FloatArray,
    sos: FloatArray,
    motion: NDArray[np.int8],
    unseen: NDArray[np.float32] | None,
    T: float,
    cutoff: float,
    rest: float,
    offset_cos: bool,
    harmonic: bool,
    opts: BatchOptions,
    held_current: bool | None,
    current_delay: float | None,
) -> tuple[float, float]:
    """The current's delay the fit uses and the one fitted (NaN when the caller gave the
    timing): ``current_delay``, else 0.5 or 0 for a ``held_current`` given, else fitted
    (:func:`fit_delay`) on at most ``TIMING_SAMPLES`` samples of the log's head, filtered on
    its own, in amperes: the same delay, to the bit, whatever km is (package docstring, step
    5). ``phi`` (the gap-filled angle), ``cur`` (the gap-filled current) and ``motion`` are
    read, not changed."""
    fitted = math.nan
    if current_delay is not None:
        if not (math.isfinite(current_delay) and current_delay >= 0):
            msg = f"current_delay must be >= 0 samples, got {current_delay!r}"
            raise OptionError(msg)
        return float(current_delay), fitted
    if held_current is not None:
        return (0.5 if held_current else 0.0), fitted
    m = min(phi.size, TIMING_SAMPLES)
    head = _filter_angle(
        phi[:m].copy(), valid[:m], sos, offset_cos, T, cutoff, rest, opts, motion[:m], harmonic
    )
    if head is not None:
        y = _filter_torque(cur[:m].copy(), sos, 1.0, 0.0)
        trial = _Fit(
            head[0], y, head[1], head[2], head[3], head[4], offset_cos, T, head[5], harmonic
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
        return 0.5, fitted
    if opts.timing == "fitted":
        return fitted, fitted
    return (0.5 if fitted >= 0.25 else 0.0), fitted
