"""Compiled passes over the fitted samples: regressor rows, normal equations and scores.

Each pass builds a sample's row of W from the filtered columns as it goes (W is never held):
least squares' W'W and W'y, the Gram matrix that fits the current's delay, the instruments'
Z'W and Z'y from the model's simulated windows, and the sandwich covariance's block scores
with the residual's autocorrelation.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.estimation.batch.options import N_P, BoolArray, FloatArray
from camplat_ident.estimation.signals import acceleration_at, free_run_windows, velocity_at

# --- compiled passes over a long log (each allocates nothing of its length) ---------------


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
    ripple = np.zeros(3)  # y is the torque without the ripple's (package docstring, step 7)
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
