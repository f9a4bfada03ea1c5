"""Compiled passes over the fitted samples: regressor rows, normal equations and scores.

Each pass builds the rows of W from the filtered columns as it goes, ROW_BLOCK samples at a
time (W is never held): least squares' W'W and W'y, the Gram matrix that fits the current's
delay, the instruments' Z'W and Z'y from the model's simulated windows, and the sandwich
covariance's block scores with the residual's autocorrelation. The rows, the instruments'
rows and the scores are each made by one compiled function called once per block: a call of
a compiled function with array arguments costs several times a row's arithmetic
(docs/speed.md).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.estimation.batch.options import N_P, BoolArray, FloatArray
from camplat_ident.estimation.signals import acceleration_at, free_run_windows, velocity_at

# --- compiled passes over a long log (each allocates nothing of its length) ---------------


ROW_BLOCK = 256  # samples a pass builds the rows of at a time


@jit
def fitted_in(
    use: BoolArray,
    k0: int,
    k1: int,
    r0: int,
    ks: NDArray[np.int64],
    rs: NDArray[np.int64],
) -> int:
    """The fitted (``use``) samples k0 <= k < k1 into ks and their ranks, from r0, into rs
    (both hold at least k1 - k0); their count."""
    c = 0
    for k in range(k0, k1):
        if use[k]:
            ks[c] = k
            rs[c] = r0 + c
            c += 1
    return c


@jit
def rows_at(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    ks: NDArray[np.int64],
    rs: NDArray[np.int64],
    count: int,
    h: float,
    W: FloatArray,
) -> None:
    """W[i] (i < count) = the regressor row of sample ks[i], the rs[i]-th fitted one:
    acceleration and velocity of ``phi`` (central differences), the filtered sgn(v) and
    offset columns (empty ``g``: 1), and for a 5-column W (harmonic offset model) the
    filtered sin(phi) column ``gs``."""
    five = W.shape[1] > N_P
    for i in range(count):
        k, r = ks[i], rs[i]
        W[i, 0] = acceleration_at(phi, k, h)
        W[i, 1] = velocity_at(phi, k, h)
        W[i, 2] = sgn[r]
        W[i, 3] = g[r] if g.shape[0] else 1.0
        if five:
            W[i, 4] = gs[r]


@jit
def _instrument_rows(
    sim: FloatArray,
    ks: NDArray[np.int64],
    count: int,
    start: int,
    h: float,
    offset_cos: bool,
    Z: FloatArray,
) -> None:
    """Z[i] (i < count) = the instrument row of sample ks[i] from the angle ``sim`` simulated
    from sample ``start`` on: its acceleration, velocity, sgn, g (and sin(phi) for a 5-column
    Z, the harmonic offset model)."""
    five = Z.shape[1] > N_P
    for i in range(count):
        k = ks[i] - start
        v = velocity_at(sim, k, h)
        Z[i, 0] = acceleration_at(sim, k, h)
        Z[i, 1] = v
        Z[i, 2] = 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)
        Z[i, 3] = math.cos(sim[k]) if offset_cos else 1.0
        if five:
            Z[i, 4] = math.sin(sim[k])


@jit
def _accumulate(
    W: FloatArray,
    Z: FloatArray,
    y: FloatArray,
    ks: NDArray[np.int64],
    count: int,
    A: FloatArray,
    b: FloatArray,
    sq: FloatArray,
) -> None:
    """A += Z'W, b += Z'y, sq += the column sums of W^2, over rows i < count (y at ks[i])."""
    m = W.shape[1]
    for r in range(count):
        yk = y[ks[r]]
        for i in range(m):
            sq[i] += W[r, i] * W[r, i]
            b[i] += Z[r, i] * yk
            for j in range(m):
                A[i, j] += Z[r, i] * W[r, j]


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
    n = phi.shape[0]
    W = np.zeros((ROW_BLOCK, A.shape[0]))
    ks = np.empty(ROW_BLOCK, dtype=np.int64)
    rs = np.empty(ROW_BLOCK, dtype=np.int64)
    r: int = np.int64(0)  # type: ignore[assignment]  # typed: see _ls_scores
    for k0 in range(0, n, ROW_BLOCK):
        c = fitted_in(use, k0, min(k0 + ROW_BLOCK, n), r, ks, rs)
        rows_at(phi, sgn, g, gs, ks, rs, c, h, W)
        _accumulate(W, W, y, ks, c, A, b, sq)
        r += c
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
    ripple = np.zeros(3)  # y is the torque without the ripple's (package docstring, step 7)
    W = np.zeros((window, A.shape[0]))
    Z = np.zeros((window, A.shape[0]))
    ks = np.empty(window, dtype=np.int64)
    rs = np.empty(window, dtype=np.int64)
    r: int = np.int64(0)  # type: ignore[assignment]  # typed: see _ls_scores
    slot = 0
    for wi in range(last.shape[0]):
        start = wi * window
        stop = min(start + window, n)
        if last[wi] < 0:
            r += _count(use, start, stop)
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
        c = _instrumented_rows(phi, sgn, g, gs, use, start, stop, window, r, h, W, ks, rs)
        _instrument_rows(sim, ks, c, start, h, offset_cos, Z)
        _accumulate(W, Z, y, ks, c, A, b, sq)
        r += _count(use, start, stop)
    return True


@jit
def _count(use: BoolArray, k0: int, k1: int) -> int:
    c = 0
    for k in range(k0, k1):
        c += use[k]
    return c


@jit
def _instrumented_rows(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    use: BoolArray,
    start: int,
    stop: int,
    window: int,
    r0: int,
    h: float,
    W: FloatArray,
    ks: NDArray[np.int64],
    rs: NDArray[np.int64],
) -> int:
    """The regressor rows of the window's samples the instruments are used at (fitted, 3
    samples or more from the window's ends; the window's first fitted one is the r0-th) into
    W, their samples into ks; their count."""
    lo, hi = start + 3, min(start + window - 3, stop)
    if hi <= lo:
        return 0
    c = fitted_in(use, lo, hi, r0 + _count(use, start, lo), ks, rs)
    rows_at(phi, sgn, g, gs, ks, rs, c, h, W)
    return c


@jit
def _scores(
    W: FloatArray,
    Z: FloatArray,
    p: FloatArray,
    y: FloatArray,
    ks: NDArray[np.int64],
    count: int,
    q0: int,
    edges: NDArray[np.int64],
    S: FloatArray,
    stats: bool,
    e_stats: FloatArray,
    lag_sums: FloatArray,
    hist: FloatArray,
    fine: BoolArray,
    state: NDArray[np.int64],
) -> None:
    """Add the residuals e = y - W p of rows i < count, samples ks[i], the (q0 + i)-th scored
    ones: score Z e to their block (ranks edges[b] .. edges[b+1]); with ``stats`` e^2, y^2
    and the lag products (see _ls_scores). ``hist`` holds the last n_lag residuals twice
    over, newest first from its head (contiguous reads); 0 (``fine`` False) where a sample was
    not fitted or its residual not finite. ``state``: (hist's head, the last sample scored,
    the block), carried from one call to the next."""
    m = p.shape[0]
    n_lag = lag_sums.shape[0]
    n_blocks = S.shape[0]
    head, before, bi = state[0], state[1], state[2]
    for r in range(count):
        k = ks[r]
        e = y[k]
        for i in range(m):
            e -= W[r, i] * p[i]
        while bi + 1 < n_blocks and q0 + r >= edges[bi + 1]:
            bi += 1
        for i in range(S.shape[1]):
            S[bi, i] += Z[r, i] * e
        gap = k - before - 1
        before = k
        if not stats:
            continue
        e_stats[0] += e * e
        e_stats[1] += y[k] * y[k]
        if n_lag == 0:
            continue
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
    state[0], state[1], state[2] = head, before, bi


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
    n = phi.shape[0]
    n_lag = lag_sums.shape[0]
    hist = np.zeros(2 * n_lag)
    fine = np.zeros(2 * n_lag, dtype=np.bool_)
    state = np.array([0, -1, 0], dtype=np.int64)
    W = np.zeros((ROW_BLOCK, p.shape[0]))
    ks = np.empty(ROW_BLOCK, dtype=np.int64)
    rs = np.empty(ROW_BLOCK, dtype=np.int64)
    # np.int64(0), not 0: numba types a constant as a literal and would compile the callees
    # once more for it, besides the int64 of the later calls
    r: int = np.int64(0)  # type: ignore[assignment]
    for k0 in range(0, n, ROW_BLOCK):
        c = fitted_in(use, k0, min(k0 + ROW_BLOCK, n), r, ks, rs)
        rows_at(phi, sgn, g, gs, ks, rs, c, h, W)
        _scores(W, W, p, y, ks, c, r, edges, S, stats, e_stats, lag_sums, hist, fine, state)
        r += c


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
    state = np.array([0, -1, 0], dtype=np.int64)
    W = np.zeros((window, p.shape[0]))
    Z = np.zeros((window, p.shape[0]))
    ks = np.empty(window, dtype=np.int64)
    rs = np.empty(window, dtype=np.int64)
    r: int = np.int64(0)  # type: ignore[assignment]  # typed: see _ls_scores
    q: int = np.int64(0)  # type: ignore[assignment]
    slot = 0
    for wi in range(last.shape[0]):
        start = wi * window
        stop = min(start + window, n)
        if last[wi] >= 0:
            sim = sims[offsets[slot] : offsets[slot + 1]]
            slot += 1
            c = _instrumented_rows(phi, sgn, g, gs, use, start, stop, window, r, h, W, ks, rs)
            _instrument_rows(sim, ks, c, start, h, offset_cos, Z)
            _scores(W, Z, p, y, ks, c, q, edges, S, stats, e_stats, lag_sums, hist, fine, state)
            q += c
        r += _count(use, start, stop)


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
    n = phi.shape[0]
    m = G.shape[0] - 2
    W = np.zeros((ROW_BLOCK, m))
    ks = np.empty(ROW_BLOCK, dtype=np.int64)
    rs = np.empty(ROW_BLOCK, dtype=np.int64)
    x = np.zeros(m + 2)
    r: int = np.int64(0)  # type: ignore[assignment]  # typed: see _ls_scores
    for k0 in range(0, n, ROW_BLOCK):
        c = fitted_in(use, k0, min(k0 + ROW_BLOCK, n), r, ks, rs)
        rows_at(phi, sgn, g, gs, ks, rs, c, h, W)
        r += c
        for row in range(c):
            k = ks[row]
            for i in range(m):
                x[i] = W[row, i]
            x[m] = y[k] - y[k - 1] if k > 0 else 0.0
            x[m + 1] = y[k]
            for i in range(m + 2):
                xi = x[i]
                for j in range(m + 2):
                    G[i, j] += xi * x[j]
