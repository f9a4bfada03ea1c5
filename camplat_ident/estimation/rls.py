"""RLS (12) in Joseph form, covariance modification (13)-(14), resetting (15), projection (17)-(23).

All functions are numba-compiled scalar loops over caller-owned arrays (no allocation), so the
kernel can call them per sample. ``n`` is the number of regression parameters (4 or 5, one more
with the harmonic offset model); arrays may be larger and only their leading ``n`` entries are
used.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.model import theta_from_p_into

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@jit
def rls_update(
    theta: FloatArray,
    P: FloatArray,
    row: FloatArray,
    y: float,
    n: int,
    g: FloatArray,
    X: FloatArray,
) -> float:
    """One RLS step (12); returns the a-priori error (16).

    The covariance update is written in Joseph form,
    P <- (I - k row')P(I - k row')' + k k' with k = P row/(1 + row'P row), and then made exactly
    symmetric. It equals (12) in exact arithmetic; in floating point it keeps P positive definite
    where the subtractive form P - g g'/s can lose it after many poorly exciting steps. Because
    I - k row' is a rank-one change of I, the cost stays O(n^2).

    Parameters
    ----------
    theta : (>=n,) float64
        Estimate, updated in place.
    P : (>=n, >=n) float64
        Covariance, symmetric positive definite, updated in place.
    row : (>=n,) float64
        Regressor phi_{k-1}.
    y : float
        Output of the regression.
    n : int
        Number of parameters.
    g, X : float64 work arrays of shape (>=n,) and (>=n, >=n).
    """
    eps = y
    denom = 1.0
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += P[i, j] * row[j]
        g[i] = acc
        eps -= row[i] * theta[i]
    for i in range(n):
        denom += row[i] * g[i]
    inv = 1.0 / denom
    for i in range(n):
        theta[i] += g[i] * inv * eps
    # X = (I - k row') P = P - k g'   (row' P = g' since P is symmetric), k = g/denom
    for i in range(n):
        ki = g[i] * inv
        for j in range(n):
            X[i, j] = P[i, j] - ki * g[j]
    # P = X (I - row k') + k k' = X - (X row) k' + k k'
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += X[i, j] * row[j]
        ki = g[i] * inv
        for j in range(n):
            kj = g[j] * inv
            P[i, j] = X[i, j] - acc * kj + ki * kj
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s
    return eps


@jit
def trace(P: FloatArray, n: int, metric: FloatArray) -> float:
    """trace(S^-1 P) of the leading n x n block, S = diag(metric): the trace in the units the
    covariance's tuning constants are in (see :func:`covariance_modification`)."""
    acc = 0.0
    for i in range(n):
        acc += P[i, i] / metric[i]
    return acc


@jit
def covariance_modification(
    P: FloatArray, n: int, q: float, trace_max: float, metric: FloatArray
) -> bool:
    """Covariance modification (13): P <- P + q*S unless trace(S^-1 P) >= trace_max
    (anti-windup), S = diag(metric).

    S is I but for theta's current entry, whose row entry is measured in units of the drive's
    current limit (``RlsOptions``): q and trace_max then mean the same whatever the current's
    unit. After this call trace(S^-1 P) < trace_max + n*q holds whenever it held before the
    RLS step. Returns True when Q was added.
    """
    if q <= 0.0 or trace(P, n, metric) >= trace_max:
        return False
    for i in range(n):
        P[i, i] += q * metric[i]
    return True


@jit
def covariance_reset(P: FloatArray, n: int, alpha: float, metric: FloatArray) -> None:
    """Covariance resetting (15): P <- alpha*S, S = diag(metric) as in
    :func:`covariance_modification`."""
    for i in range(n):
        for j in range(n):
            P[i, j] = 0.0
        P[i, i] = alpha * metric[i]


@jit
def theta_bounds_from_p_bounds(
    form: int,
    km: float,
    T: float,
    n: int,
    p_hat: FloatArray,
    p_min: FloatArray,
    p_max: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    eff_min: FloatArray,
    eff_max: FloatArray,
    p_corner: FloatArray,
    th_corner: FloatArray,
) -> int:
    """theta bounds (23) from plant-parameter bounds (20) after the bound adaptation (22).

    For each p_hat(j) above p_max(j) the bounds of this step collapse to p_max(j); below
    p_min(j), to p_min(j) (NOTES 8). theta(p) of (8) is then evaluated at all 2^4 corners of the
    resulting box (2^5 with the harmonic offset model's tau_v) and ``lo``/``hi`` get the
    componentwise min/max. The number of plant parameters follows from ``form`` and ``n``: the
    paper's form carries 4 in 5 entries of theta, the reduced forms 4 in 4; one more entry is
    tau_v's.

    Returns a code in 0..3^n_p - 1 that identifies the collapsed box (3 states per parameter),
    so a caller can skip the corner evaluation when the code has not changed.
    """
    n_p = n - 1 if form == 0 else n
    code = 0
    scale = 1
    for j in range(n_p):
        eff_min[j] = p_min[j]
        eff_max[j] = p_max[j]
        if p_hat[j] > p_max[j]:
            eff_min[j] = p_max[j]
            code += scale
        elif p_hat[j] < p_min[j]:
            eff_max[j] = p_min[j]
            code += 2 * scale
        scale *= 3
    for i in range(n):
        lo[i] = math.inf
        hi[i] = -math.inf
    for corner in range(1 << n_p):
        for j in range(n_p):
            p_corner[j] = eff_max[j] if (corner >> j) & 1 else eff_min[j]
        theta_from_p_into(form, n_p, km, T, p_corner, th_corner)
        for i in range(n):
            v = th_corner[i]
            lo[i] = min(lo[i], v)
            hi[i] = max(hi[i], v)
    return code


@nb.njit(cache=True, error_model="numpy", inline="always")
def _solve_spd_inplace(M: FloatArray, b: FloatArray, m: int) -> bool:
    """Solve M z = b for a symmetric positive definite m x m block (Cholesky), z into b.

    M is overwritten by its Cholesky factor. Returns False if M is not positive definite.
    """
    for j in range(m):
        s = M[j, j]
        for k in range(j):
            s -= M[j, k] * M[j, k]
        if not s > 0.0:
            return False
        M[j, j] = math.sqrt(s)
        for i in range(j + 1, m):
            s = M[i, j]
            for k in range(j):
                s -= M[i, k] * M[j, k]
            M[i, j] = s / M[j, j]
    for i in range(m):
        s = b[i]
        for k in range(i):
            s -= M[i, k] * b[k]
        b[i] = s / M[i, i]
    for i in range(m - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, m):
            s -= M[k, i] * b[k]
        b[i] = s / M[i, i]
    return True


@jit
def violates(theta: FloatArray, lo: FloatArray, hi: FloatArray, n: int) -> bool:
    """True when some theta(i) lies outside [lo(i), hi(i)] (17): projection has work to do."""
    # an explicit loop: numba compiles no generator expressions
    for i in range(n):  # noqa: SIM110
        if theta[i] > hi[i] or theta[i] < lo[i]:
            return True
    return False


@jit
def project(
    theta: FloatArray,
    P: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    n: int,
    active: IntArray,
    target: FloatArray,
    M: FloatArray,
    z: FloatArray,
) -> int:
    """Parameter projection (18)-(19) onto lo <= theta <= hi in the metric of P^-1.

    S collects the unit vectors e_i of the violated components, theta_c their violated limits
    (19), and theta <- theta + P S (S'P S)^-1 S'(theta_c - theta) (18). Because (18) also moves
    the components outside S, the step is repeated with S grown by every newly violated component
    (components already in S stay on their limits) until none is violated; this takes at most n
    rounds. Components in S are then set exactly on their limits, so a second projection changes
    nothing. If S'P S is numerically singular the violated components are clipped instead.

    Returns the number of components held on a limit (0: no bound active, theta untouched).
    """
    m = 0
    for _ in range(n):
        new = 0
        for i in range(n):
            v = theta[i]
            if v > hi[i] or v < lo[i]:
                inside = False
                for a in range(m):
                    if active[a] == i:
                        inside = True
                if not inside:
                    active[m] = i
                    target[m] = hi[i] if v > hi[i] else lo[i]
                    m += 1
                    new += 1
        if new == 0:
            break
        for a in range(m):
            z[a] = target[a] - theta[active[a]]
            for b in range(m):
                M[a, b] = P[active[a], active[b]]
        if _solve_spd_inplace(M, z, m):
            for i in range(n):
                acc = 0.0
                for a in range(m):
                    acc += P[i, active[a]] * z[a]
                theta[i] += acc
        for a in range(m):
            theta[active[a]] = target[a]
    return m
