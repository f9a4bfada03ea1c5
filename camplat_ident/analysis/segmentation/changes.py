"""Parameter changes without a rest: where the batch regression's parameters jump by a
relevant amount while the axis keeps moving, found by a local scan and confirmed against the
neighbouring segments with a sandwich covariance, so that a camera exchange without a pause
is found and a slow drift or a motion-dependent bias is not.

Method
------
Within each moving stretch (between rests), the project's batch regression (as
:mod:`camplat_ident.estimation.batch` builds it): data-driven cut-off f_c
(:func:`~camplat_ident.estimation.batch.choose_cutoff`), Butterworth zero-phase low-pass
of the angle, of the current (taken as held over [t_k, t_k+1): the torque at k is the mean of
I_{k-1} and I_k), of sgn(v), cos(phi) and sin(phi); central differences for velocity and
acceleration; samples within 1/f_c of rest (|v| below five times the filtered angle's velocity
noise) or of the stretch's ends left out; regressor W = (acc, v, sgn v, cos phi, sin phi),
target km*I, columns scaled to unit RMS. The sin(phi) column is a nuisance, fitted but never
compared (``position_nuisance``): a torque proportional to the position that the model lacks
(an unbalance whose zero is not at phi = 0, a cable's spring) is indistinguishable from
inertia on a slow sine and from friction on a ramp, so without it segments of one
configuration with different motion give different J or d.

* **Normal equations in blocks.** One compiled pass accumulates W'W, W'y, y'y over blocks of
  ``block_s``; prefix sums then give the least-squares fit and RSS of any block range in
  O(1).
* **Candidates: moving-window scan (MOSUM).** At every block boundary b, the relative RSS
  reduction of splitting [b - L, b + L) at b, L = ``min_segment_s`` (the local Chow /
  likelihood-ratio statistic); its maxima, taken greedily from the largest with the rest
  within L suppressed, are the candidates (at least L apart).
* **Confirmation and backward elimination.** Each candidate is tested against the segments up
  to its neighbouring candidates: their estimates p_L, p_R, each with the sandwich covariance
  A^-1 (sum_B s_B s_B') A^-1 m/(m - k) from the scores s_B = W_B'e_B of blocks B of
  ``hac_block_s`` (None: max(1 s, 25/f_c), i.e. at least 50 correlation times 1/(2 f_c) of the
  low-passed residual): residual autocorrelation and heteroscedasticity are accounted for
  without a model of them. A candidate passes when for some parameter j of (J, d, tau_c,
  tau_u)::

      margin_j = (|p_L,j - p_R,j| - r_j ref_j) / sqrt(var p_L,j + var p_R,j)  >=  t_j

  with r = ``rel_change_J`` (15 %) for J and ``rel_change_other`` (30 %) for d, tau_c,
  tau_u; ref_j = min(|p_L,j|, |p_R,j|) (the change relative to the smaller value), but at
  least the value whose torque is ``torque_floor`` (5 %) of the RMS torque (a parameter that
  hardly contributes is judged on the torque scale); t_j is ``z_sigma`` = 5 sigma's one-sided
  tail (2.9e-7) as a Student t quantile with the Satterthwaite degrees of freedom of
  var_L + var_R (each side: its score blocks minus the columns), since a sandwich from ten
  1-s blocks is itself uncertain: 5.0 for long segments, 11 for 10 dof, 32 for 5. The change
  exceeds the relevance threshold by five (t-corrected) standard deviations. Only parameters
  determined on both sides are compared: their variance inflation (diagonal of the side's
  per-sample inverse information over that of the whole stretch) at most ``max_inflation``
  (10, the usual limit): on 10 s of constant-speed ramps, d and tau_c are collinear and their
  estimates are set by the few samples where the model is worst. Nor is anything compared
  when a side has no more score groups than columns (a low cut-off's long groups): its
  sandwich is singular (the scores sum to zero at the side's own estimate; one group gives a
  variance of 0). While some candidate fails, the failing one with the least scan statistic
  is dropped and its neighbours are tested again against their new segments; the survivors
  are refined to the sample (RSS over the two blocks either side, with sample-level prefix
  sums; a change inside a pause, where nothing is fitted, goes to the pause's middle) and
  reported, ``statistic`` the confirming parameter's margin (sigma), ``detail`` the
  estimates and the Wald statistic of the difference.

Why relevance and not significance alone: minutes of 1 kHz data give standard deviations of
0.1 %, so a slow warm-up drift of the friction or a bias of the fit that depends on the motion
would be "significant" and split almost any long log. Why this rather than plain binary
segmentation: for A, B, A or A, B, A, B the best single split of the whole log can compare two
mixtures that look alike and stop; the local scan sees every change against its own
neighbourhood, and the elimination then tests it against the longest segments the
other survivors leave. Why not a CUSUM of block estimates: estimates of few-second blocks are
ill-conditioned where a block moves one way only and heavy-tailed; normal equations add, so
every segment's full-data least-squares fit (and its score blocks) is exact from prefix sums.

Limits: changes closer than ``min_segment_s`` to each other, to a rest or to the ends of a
moving stretch are not found; a change confined to parameters the motion does not excite
(e.g. J on ramps only) is not seen.

"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr, stdtrit

from camplat_ident._jit import jit
from camplat_ident.analysis.segmentation.options import N_COL, N_P, NAMES, Split, SplitOptions
from camplat_ident.estimation.batch import ROW_BLOCK, choose_cutoff, fitted_in, rows_at
from camplat_ident.estimation.iir import butter_sos
from camplat_ident.estimation.signals import filtfilt_bounded, gradient

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


@jit
def _rest_distance(moving: BoolArray, out: NDArray[np.int32]) -> None:
    """out[k] = samples to the nearest sample that is not ``moving``."""
    n = moving.shape[0]
    big = 1 << 30
    d = big
    for k in range(n):
        d = 0 if not moving[k] else min(d + 1, big)
        out[k] = d
    d = big
    for k in range(n - 1, -1, -1):
        d = 0 if not moving[k] else min(d + 1, big)
        out[k] = min(out[k], d)


@jit
def _block_sums(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    y: FloatArray,
    use: BoolArray,
    h: float,
    block: int,
    A: FloatArray,
    c: FloatArray,
    yy: FloatArray,
    cnt: FloatArray,
) -> None:
    """Per block b of ``block`` samples: A[b] = W'W, c[b] = W'y, yy[b] = y'y, cnt[b] = rows,
    over the ``use`` samples."""
    n = phi.shape[0]
    W = np.zeros((ROW_BLOCK, N_COL))
    ks = np.empty(ROW_BLOCK, dtype=np.int64)
    rs = np.empty(ROW_BLOCK, dtype=np.int64)
    zero: int = np.int64(0)  # type: ignore[assignment]  # not a literal: one compile
    for k0 in range(0, n, ROW_BLOCK):
        m = fitted_in(use, k0, min(k0 + ROW_BLOCK, n), zero, ks, rs)
        rows_at(phi, sgn, g, gs, ks, ks, m, h, W)  # the columns are the stretch's samples
        for row in range(m):
            k = ks[row]
            b = k // block
            yk = y[k]
            for i in range(N_COL):
                c[b, i] += W[row, i] * yk
                for j in range(N_COL):
                    A[b, i, j] += W[row, i] * W[row, j]
            yy[b] += yk * yk
            cnt[b] += 1.0


@jit
def _window_rows(
    phi: FloatArray,
    sgn: FloatArray,
    g: FloatArray,
    gs: FloatArray,
    y: FloatArray,
    use: BoolArray,
    h: float,
    k0: int,
    X: FloatArray,
    yv: FloatArray,
) -> None:
    """Rows k0 .. k0 + len(yv) of W and y (zero where not ``use``)."""
    n = yv.shape[0]
    ks = np.empty(n, dtype=np.int64)
    rs = np.empty(n, dtype=np.int64)
    W = np.zeros((n, N_COL))
    zero: int = np.int64(0)  # type: ignore[assignment]  # not a literal: one compile
    m = fitted_in(use, k0, k0 + n, zero, ks, rs)
    rows_at(phi, sgn, g, gs, ks, ks, m, h, W)
    X[:, :] = 0.0
    yv[:] = 0.0
    for row in range(m):
        X[ks[row] - k0, :] = W[row, :]
        yv[ks[row] - k0] = y[ks[row]]


@dataclass(frozen=True)
class _Stretch:
    """The filtered columns of one moving stretch and its block sums (scaled columns)."""

    start: int
    phi: FloatArray
    sgn: FloatArray
    g: FloatArray
    gs: FloatArray
    y: FloatArray
    use: BoolArray
    h: float
    block: int
    scale: FloatArray
    Acum: FloatArray  # (m+1, 4, 4) prefix sums
    ccum: FloatArray  # (m+1, 4)
    yycum: FloatArray  # (m+1,)
    ncum: FloatArray  # (m+1,)
    y_rms: float
    cutoff_hz: float
    hac_blocks: int

    @property
    def n_blocks(self) -> int:
        return int(self.yycum.size - 1)


def _prepare(
    angle: FloatArray, torque: FloatArray, start: int, T: float, q: float, opts: SplitOptions
) -> _Stretch | None:
    """Filter one moving stretch and accumulate its block sums (None: too short to split)."""
    fs = 1.0 / T
    if angle.size < 2 * opts.min_segment_s * fs or angle.size < 100:
        return None
    phi = angle.copy()
    y = torque.copy()
    if opts.held_current:
        y[1:] += y[:-1]
        y[1:] *= 0.5
    cutoff, floor = choose_cutoff(phi, T, opts.snr, quantum=q)
    if opts.cutoff_hz is not None:
        cutoff = min(opts.cutoff_hz, 0.45 * fs)
    sos = butter_sos(4, cutoff, fs)
    filtfilt_bounded(sos, phi, out=phi)
    filtfilt_bounded(sos, y, out=y)
    v = gradient(phi, T)
    sgn = np.sign(v)
    filtfilt_bounded(sos, sgn, out=sgn)
    g = np.cos(phi)
    filtfilt_bounded(sos, g, out=g)
    gs = np.sin(phi)
    filtfilt_bounded(sos, gs, out=gs)
    # rest below five times the filtered angle's velocity noise, as in the batch estimate
    v_noise = 2.0 * math.pi * math.sqrt(floor * cutoff**3 / 3.0)
    moving = np.abs(v) > max(5.0 * v_noise, 1e-12)
    del v
    dist = np.empty(phi.size, dtype=np.int32)
    _rest_distance(moving, dist)
    use = dist > max(3, math.ceil(1.0 / (cutoff * T)))
    del dist, moving
    edge = max(5, math.ceil(2.0 / (cutoff * T)))
    use[:edge] = False
    use[phi.size - edge :] = False
    block = max(1, round(opts.block_s * fs))
    m = -(-phi.size // block)
    A = np.zeros((m, N_COL, N_COL))
    c = np.zeros((m, N_COL))
    yy = np.zeros(m)
    cnt = np.zeros(m)
    _block_sums(phi, sgn, g, gs, y, use, T, block, A, c, yy, cnt)
    n_use = float(cnt.sum())
    if n_use < 10 * N_COL:
        return None
    ncol = N_COL if opts.position_nuisance else N_P
    A = np.ascontiguousarray(A[:, :ncol, :ncol])
    c = np.ascontiguousarray(c[:, :ncol])
    scale = np.sqrt(np.diagonal(A.sum(axis=0)) / n_use)
    scale[~(scale > 0)] = 1.0
    A /= np.outer(scale, scale)[None]
    c /= scale[None]
    hac_s = opts.hac_block_s if opts.hac_block_s is not None else max(1.0, 25.0 / cutoff)
    zero = np.zeros(1)
    return _Stretch(
        start=start,
        phi=phi,
        sgn=sgn,
        g=g,
        gs=gs,
        y=y,
        use=use,
        h=T,
        block=block,
        scale=scale,
        Acum=np.concatenate([np.zeros((1, ncol, ncol)), np.cumsum(A, axis=0)]),
        ccum=np.concatenate([np.zeros((1, ncol)), np.cumsum(c, axis=0)]),
        yycum=np.concatenate([zero, np.cumsum(yy)]),
        ncum=np.concatenate([zero, np.cumsum(cnt)]),
        y_rms=math.sqrt(float(yy.sum()) / n_use),
        cutoff_hz=float(cutoff),
        hac_blocks=max(1, round(hac_s / (block * T))),
    )


def _solve_many(A: FloatArray, c: FloatArray) -> FloatArray:
    """Solve stacks of (scaled, symmetric) normal equations, with a 1e-10 relative ridge
    against an exactly singular side."""
    tr = np.trace(A, axis1=-2, axis2=-1)
    ridge = (1e-10 * np.maximum(tr, 1e-300))[..., None, None] * np.eye(A.shape[-1])
    return np.asarray(np.linalg.solve(A + ridge, c[..., None])[..., 0], dtype=np.float64)


def _rss(st: _Stretch, i: IntArray, j: IntArray) -> FloatArray:
    """Residual sums of squares of the least-squares fits over blocks [i, j)."""
    A = st.Acum[j] - st.Acum[i]
    c = st.ccum[j] - st.ccum[i]
    p = _solve_many(A, c)
    return np.asarray(st.yycum[j] - st.yycum[i] - np.einsum("...i,...i->...", c, p))


def _candidates(st: _Stretch, mb: int, min_rows: float) -> list[tuple[int, float]]:
    """Candidate block boundaries: the moving-window (MOSUM) scan. At every boundary b the
    relative RSS reduction of splitting [b - mb, b + mb) at b; candidates are its maxima,
    taken greedily from the largest with the others within mb of a taken one suppressed (so
    they are at least mb apart); boundaries with fewer than ``min_rows`` fitted samples on a
    side are skipped. Returns (boundary, statistic) in boundary order."""
    m = st.n_blocks
    if m < 2 * mb:
        return []
    b = np.arange(mb, m - mb + 1)
    lo = np.maximum(b - mb, 0)
    hi = np.minimum(b + mb, m)
    ok = (st.ncum[b] - st.ncum[lo] >= min_rows) & (st.ncum[hi] - st.ncum[b] >= min_rows)
    b, lo, hi = b[ok], lo[ok], hi[ok]
    if not b.size:
        return []
    whole = _rss(st, lo, hi)
    stat = (whole - _rss(st, lo, b) - _rss(st, b, hi)) / np.maximum(whole, 1e-300)
    blocked = np.zeros(m + 1, dtype=bool)
    out: list[tuple[int, float]] = []
    for i in np.argsort(-stat, kind="stable"):
        bi = int(b[i])
        if blocked[bi]:
            continue
        out.append((bi, float(stat[i])))
        blocked[max(0, bi - mb + 1) : bi + mb] = True
    return sorted(out)


def _refine(st: _Stretch, s: int, b: int, e: int) -> int:
    """The sample (relative to the stretch) that minimises RSS(left) + RSS(right) within the
    two blocks either side of boundary b (the middle of a run of equal minima)."""
    lo_b, hi_b = max(s, b - 2), min(e, b + 2)
    k0 = lo_b * st.block
    k1 = min(hi_b * st.block, st.phi.size)
    X = np.empty((k1 - k0, N_COL))
    yv = np.empty(k1 - k0)
    _window_rows(st.phi, st.sgn, st.g, st.gs, st.y, st.use, st.h, k0, X, yv)
    ncol = st.scale.size
    X = X[:, :ncol] / st.scale[None]
    z = np.zeros((1, ncol))
    cA = np.concatenate([np.zeros((1, ncol, ncol)), np.cumsum(X[:, :, None] * X[:, None], 0)])
    cc = np.concatenate([z, np.cumsum(X * yv[:, None], axis=0)])
    cy = np.concatenate([[0.0], np.cumsum(yv * yv)])
    AL = (st.Acum[lo_b] - st.Acum[s])[None] + cA
    cL = (st.ccum[lo_b] - st.ccum[s])[None] + cc
    yL = (st.yycum[lo_b] - st.yycum[s]) + cy
    AR = (st.Acum[e] - st.Acum[hi_b])[None] + (cA[-1][None] - cA)
    cR = (st.ccum[e] - st.ccum[hi_b])[None] + (cc[-1][None] - cc)
    yR = (st.yycum[e] - st.yycum[hi_b]) + (cy[-1] - cy)
    rss = yL - np.einsum("ki,ki->k", cL, _solve_many(AL, cL))
    rss += yR - np.einsum("ki,ki->k", cR, _solve_many(AR, cR))
    # samples that are not fitted (a pause) leave the RSS unchanged: a change inside a pause
    # is placed in its middle
    best = int(np.argmin(rss))
    lo, hi = best, best
    while lo > 0 and rss[lo - 1] == rss[best]:
        lo -= 1
    while hi + 1 < rss.size and rss[hi + 1] == rss[best]:
        hi += 1
    return int(k0 + (lo + hi + 1) // 2)


def _inflation(st: _Stretch, s: int, e: int) -> FloatArray:
    """Variance inflation of each parameter over blocks [s, e): the diagonal of the inverse
    per-sample information there over that of the whole stretch (1: excited as well as the
    stretch on average; large: the parameter is barely determined, e.g. d and tau_c on
    constant-speed ramps only)."""
    n = st.ncum[e] - st.ncum[s]
    A = (st.Acum[e] - st.Acum[s]) / max(n, 1.0)
    ref = np.diagonal(np.linalg.pinv(st.Acum[-1] / st.ncum[-1]))
    return np.asarray(np.diagonal(np.linalg.pinv(A)) / ref, dtype=np.float64)


def _side(st: _Stretch, s: int, e: int) -> tuple[FloatArray, FloatArray, int]:
    """Scaled estimate over blocks [s, e) and its sandwich covariance from the scores of
    consecutive groups of ``hac_blocks`` blocks (the last one absorbs a short remainder)."""
    A = st.Acum[e] - st.Acum[s]
    p = _solve_many(A, st.ccum[e] - st.ccum[s])
    edges = np.arange(s, e, st.hac_blocks)
    if edges.size > 1 and e - edges[-1] < st.hac_blocks // 2:
        edges = edges[:-1]
    bounds = np.append(edges, e)
    AG = st.Acum[bounds[1:]] - st.Acum[bounds[:-1]]
    cG = st.ccum[bounds[1:]] - st.ccum[bounds[:-1]]
    S = cG - AG @ p
    mg = S.shape[0]
    meat = S.T @ S * (mg / max(mg - p.size, 1))
    A_inv = np.linalg.pinv(A)
    return p, A_inv @ meat @ A_inv.T, mg


@dataclass(frozen=True)
class _Test:
    p_left: FloatArray
    p_right: FloatArray
    std: FloatArray  # of the difference
    margin: FloatArray  # (|difference| - relevance) / std; -inf where not determined
    needed: FloatArray  # the margin that passes: z_sigma's tail as Student t (dof below)
    dof: FloatArray
    wald: float
    blocks: tuple[int, int]

    @property
    def confirming(self) -> int:
        """The parameter with the largest margin relative to what it needs."""
        return int(np.argmax(self.margin / self.needed))

    @property
    def passed(self) -> bool:
        return bool(np.any(self.margin >= self.needed))


def _test(st: _Stretch, s: int, b: int, e: int, opts: SplitOptions) -> _Test:
    """The confirmation test of a split at block b of [s, e) (module docstring)."""
    pl, cov_l, ml = _side(st, s, b)
    pr, cov_r, mr = _side(st, b, e)
    k = slice(0, N_P)  # the model's parameters; sin(phi)'s is a nuisance
    diff = (pl - pr)[k]
    cov = (cov_l + cov_r)[k, k]
    # degrees of freedom of var_L + var_R (Satterthwaite; each side m - columns)
    v_l, v_r = np.diagonal(cov_l)[k], np.diagonal(cov_r)[k]
    f_l, f_r = max(ml - pl.size, 1), max(mr - pr.size, 1)
    dof = (v_l + v_r) ** 2 / np.maximum(v_l**2 / f_l + v_r**2 / f_r, 1e-300)
    dof = np.clip(np.nan_to_num(dof, nan=1.0), 1.0, None)
    needed = -stdtrit(dof, ndtr(-opts.z_sigma))
    wald = float(diff @ np.linalg.pinv(cov) @ diff)
    sc = st.scale[k]
    p_left, p_right = pl[k] / sc, pr[k] / sc
    std = np.sqrt(np.clip(np.diagonal(cov), 0.0, None)) / sc
    ref = np.minimum(np.abs(p_left), np.abs(p_right))
    ref = np.maximum(ref, opts.torque_floor * st.y_rms / sc)
    rel = np.array([opts.rel_change_J] + [opts.rel_change_other] * (N_P - 1))
    margin = (np.abs(p_left - p_right) - rel * ref) / np.maximum(std, 1e-300)
    inflation = np.maximum(_inflation(st, s, b), _inflation(st, b, e))[k]
    determined = inflation <= opts.max_inflation
    # a side with no more score groups than columns has a singular sandwich (its scores sum
    # to zero at its own estimate: one group gives a variance of 0), so nothing is tested
    if min(ml - pl.size, mr - pr.size) < 1:
        determined[:] = False
    margin[~determined] = -math.inf
    return _Test(p_left, p_right, std, margin, needed, dof, wald, (ml, mr))


def _changes(st: _Stretch, opts: SplitOptions) -> list[Split]:
    """Change points of one moving stretch (module docstring): candidates
    from the moving-window scan, then backward elimination: each candidate is tested against
    the segments up to its neighbours; of those that fail, the one with the least local
    evidence (scan statistic) is dropped, until all pass."""
    mb = max(2, round(opts.min_segment_s / opts.block_s))
    min_rows = 0.25 * opts.min_segment_s / st.h  # each side fits a quarter of its samples
    found = _candidates(st, mb, min_rows)
    cand = [b for b, _ in found]
    evidence = [v for _, v in found]
    tests: list[_Test | None] = [None] * len(cand)
    while cand:
        bounds = [0, *cand, st.n_blocks]
        for i, t in enumerate(tests):
            if t is None:
                tests[i] = _test(st, bounds[i], bounds[i + 1], bounds[i + 2], opts)
        failing = [i for i, t in enumerate(tests) if t is None or not t.passed]
        if not failing:
            break
        worst = min(failing, key=lambda i: evidence[i])
        del cand[worst], tests[worst], evidence[worst]
        for i in (worst - 1, worst):  # the neighbours' segments changed
            if 0 <= i < len(tests):
                tests[i] = None
    out: list[Split] = []
    bounds = [0, *cand, st.n_blocks]
    for i, t in enumerate(tests):
        assert t is not None
        s, b, e = bounds[i], bounds[i + 1], bounds[i + 2]
        k = _refine(st, s, b, e)
        j = t.confirming
        pl, pr = t.p_left, t.p_right
        ratio = pr[j] / pl[j] if pl[j] != 0 else math.inf
        detail = (
            f"{NAMES[j]} {pl[j]:.4g} -> {pr[j]:.4g} (x{ratio:.3g}), "
            f"{t.margin[j]:.1f} sigma beyond the relevance threshold (needed "
            f"{t.needed[j]:.1f}: {opts.z_sigma:g} sigma as Student t, {t.dof[j]:.0f} dof); "
            f"Wald {t.wald:.3g} ({t.blocks[0]}+{t.blocks[1]} score blocks); "
            + ", ".join(f"{nm} {a:.4g}->{c:.4g}" for nm, a, c in zip(NAMES, pl, pr, strict=True))
        )
        out.append(Split(st.start + k, "change", None, float(t.margin[j]), detail))
    return out
