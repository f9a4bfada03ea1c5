"""Position ripple (cogging) in a batch fit's residual: tau_r(phi) = a sin(n phi) + b cos(n phi).

A motor's cogging, a gear's or bearing's once-per-tooth torque, is a torque periodic in the
angle that the axis model (J, d, tau_c, tau_u) has no column for. Where the motion sweeps it
at low speed it is not filtered out, and least squares lets the columns it correlates with take
it (J tens of percent off on a ripple of a few percent of tau_c swept slowly; the measured
cases: docs/accuracy.md, "Where the code's rules came from").

The search, on the fitted samples' residual e of the plain fit and their filtered angle phi
(at most ``ROWS`` of them, evenly spread):

1. **Candidates.** Spatial frequencies n (rad of ripple phase per rad of angle, i.e. periods
   per turn; per m on a linear axis) from half a period over the angle's span (pi/span, at
   least 2 so that it is not the offset model's cos(phi)) to twice the frequency whose ripple
   the motion's RMS speed moves through at the cut-off (2*2*pi*f_c/v_rms): above it the ripple
   is filtered out of the fit. Step: a quarter of the spectral resolution 2*pi/span.
2. **Periodogram.** |sum_k e_k exp(-i n phi_k)|^2 on that grid, from the residual binned on
   the angle (bins of pi/(8 n_max): the binning's attenuation is below 1 %) by one FFT.
3. **Exact test at the peaks.** For the ``PEAKS`` largest local maxima, and refined about the
   best by golden section, the drop of the residual sum of squares when the two columns are
   added to the fit's regressor W (the columns projected off W first, Frisch-Waugh), D(n).
   A frequency whose columns W explains more than half of (``MIN_FREE``: a variance
   inflation above 2) is not a candidate: there the ripple trades against the axis's own
   parameters (a half period over the span, mostly in W's span, moved J by a fifth).
4. **Accepted** when it explains at least ``min_share`` of the residual (D >= min_share * RSS)
   and its F statistic D / ((RSS - D) / N_eff), with N_eff the fitted samples over the
   residual's integrated correlation time, is beyond the chi-square (2 degrees of freedom)
   level of false-alarm probability ``false_alarm`` over the number of candidates tried
   (Bonferroni): F > 2 ln(M / false_alarm). The share guards against the residual's model
   error (on nine of the sweep's ripple-free axes the best candidate explained at most 10 %,
   with F up to 280: their residual is model error, not white noise); the F test against
   short logs of few correlation times (on white noise F stays below the level:
   tests/test_ripple.py).

:func:`fit_ripple` then fits (a, b) with the two columns filtered as the torque is, jointly
with W. Everything in the axis's units: n is invariant to km, (a, b) scale with it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

ROWS = 40_000  # fitted samples at most the search reads (evenly spread)
PEAKS = 12  # periodogram maxima tested exactly
MIN_FREE = 0.5  # share of the ripple columns the axis model must leave unexplained
MAX_CANDIDATES = 1 << 16  # grid points at most (the FFT is 16 times as long)
BLOCK = 1 << 16  # samples per block of a long log's ripple torque


@dataclass(frozen=True)
class Candidate:
    """The search's best frequency (module docstring, steps 1-4).

    ``per_rad`` is n (rad of ripple phase per rad, or per m), ``residual_share`` the share
    of the plain fit's residual sum of squares it explains, ``f_statistic`` and
    ``f_threshold`` the test's (step 4), ``candidates`` the number of frequencies searched,
    ``free_share`` the share of its columns the axis model leaves unexplained,
    ``harmonic_free_share`` the share it leaves with the harmonic offset model's sin(phi) and
    cos(phi) added (below ``MIN_FREE`` the ripple may be an unbalance at a phase the cos or
    const model lacks) and ``span`` the filtered angle's span over the fitted samples (rad,
    or m).
    """

    per_rad: float
    residual_share: float
    f_statistic: float
    f_threshold: float
    candidates: int
    free_share: float
    span: float
    harmonic_free_share: float

    @property
    def periods(self) -> float:
        """Periods of the ripple over the motion's span."""
        return self.per_rad * self.span / (2.0 * math.pi)

    @property
    def like_an_unbalance(self) -> bool:
        """Its columns are mostly those of an unbalance at a phase (sin and cos of phi, with
        the axis model's): with the cos or const offset model it may be the missing term."""
        return self.harmonic_free_share < MIN_FREE


@dataclass(frozen=True, kw_only=True)
class Ripple(Candidate):
    """A fitted candidate: tau_r(phi) = a sin(n phi) + b cos(n phi) = amplitude *
    sin(n phi + phase_rad), a = ``sin_coefficient`` and b = ``cos_coefficient`` (torque
    units)."""

    sin_coefficient: float
    cos_coefficient: float

    @property
    def amplitude(self) -> float:
        """Peak torque of the ripple (N m, or N)."""
        return math.hypot(self.sin_coefficient, self.cos_coefficient)

    @property
    def phase_rad(self) -> float:
        """Phase of amplitude * sin(n phi + phase)."""
        return math.atan2(self.cos_coefficient, self.sin_coefficient)

    def torque(self, phi: FloatArray) -> FloatArray:
        """tau_r at the angles ``phi`` (a new array), block by block: a long log's
        temporaries stay a block long."""
        phi = np.asarray(phi, dtype=np.float64)
        out = np.empty(phi.shape)
        for a in range(0, phi.size, BLOCK):
            x = self.per_rad * phi[a : a + BLOCK]
            out[a : a + BLOCK] = self.sin_coefficient * np.sin(x) + self.cos_coefficient * np.cos(x)
        return out

    def summary(self) -> dict[str, float | int]:
        """JSON-ready entry (summary.json ``segments[].batch.ripple``)."""
        return {
            "per_rad": self.per_rad,
            "amplitude": self.amplitude,
            "phase_rad": self.phase_rad,
            "sin_coefficient": self.sin_coefficient,
            "cos_coefficient": self.cos_coefficient,
            "residual_share": self.residual_share,
            "f_statistic": self.f_statistic,
            "f_threshold": self.f_threshold,
            "candidates": self.candidates,
            "span": self.span,
            "periods_over_span": self.periods,
            "free_share": self.free_share,
            "harmonic_free_share": self.harmonic_free_share,
        }


def compensated_current(
    current_a: FloatArray, angle_rad: FloatArray, ripple: Ripple, km_nm_per_a: float
) -> FloatArray:
    """The current with the ripple's torque taken off, I - tau_r(phi)/km (a new array; NaN
    where either sample is), as a cogging-compensation table on the drive would do."""
    out = ripple.torque(angle_rad)
    out /= -km_nm_per_a
    out += np.asarray(current_a, dtype=np.float64)
    return out


def correlation_time(e: FloatArray, max_lag: int = 500) -> float:
    """Integrated autocorrelation time of ``e`` (samples): 1 + 2 sum of rho up to its first
    non-positive lag."""
    x = e - e.mean()
    n = x.size
    if n < 4 or not np.any(x):
        return 1.0
    spec = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(spec * np.conj(spec))[: min(max_lag, n)]
    rho = ac / ac[0]
    stop = np.flatnonzero(rho[1:] <= 0)
    last = int(stop[0]) + 1 if stop.size else rho.size
    return float(1.0 + 2.0 * rho[1:last].sum())


def _projected(
    W: FloatArray, Wpinv: FloatArray, e: FloatArray, ph: FloatArray, n: float
) -> tuple[float, float]:
    """D(n) of step 3 (e is orthogonal to W): e'Q~ (Q~'Q~)^-1 Q~'e with Q~ = Q - W W^+ Q,
    and the share of the columns' squares W does not explain, |Q~|^2/|Q|^2."""
    Q = np.empty((ph.size, 2))
    np.sin(n * ph, out=Q[:, 0])
    np.cos(n * ph, out=Q[:, 1])
    Qt = Q - W @ (Wpinv @ Q)
    G = Qt.T @ Qt
    free = float(np.trace(G)) / max(float(np.sum(Q * Q)), 1e-300)
    if free < MIN_FREE:
        return 0.0, free
    b = Qt.T @ e
    try:
        return float(b @ np.linalg.solve(G, b)), free
    except np.linalg.LinAlgError:
        return 0.0, free


def _projected_drop(
    W: FloatArray, Wpinv: FloatArray, e: FloatArray, ph: FloatArray, n: float
) -> float:
    return _projected(W, Wpinv, e, ph, n)[0]


def search(
    W: FloatArray,
    e: FloatArray,
    ph: FloatArray,
    speed_rms: float,
    cutoff_hz: float,
    false_alarm: float,
) -> Candidate | None:
    """Steps 1-3 of the module docstring on the rows W (e: the fit's residual, orthogonal to
    W; ph: the filtered angle), their RMS speed; None when no candidate can be searched."""
    span = float(ph.max() - ph.min()) if ph.size else 0.0
    if not (span > 0 and speed_rms > 0 and e.size > 10 * (W.shape[1] + 2)):
        return None
    n_lo = max(2.0, math.pi / span)
    n_hi = 4.0 * math.pi * cutoff_hz / speed_rms
    step = 0.5 * math.pi / span
    n_hi = min(n_hi, n_lo + MAX_CANDIDATES * step)
    if not n_hi > n_lo:
        return None
    # binned residual and its FFT: Z(m step) = sum_j E_j exp(-i m step (phi0 + j delta))
    bins = max(64, math.ceil(span * 8.0 * n_hi / math.pi))
    length = 1 << max(6, math.ceil(math.log2(4 * bins)))
    delta = 2.0 * math.pi / (length * step)  # so that the FFT's grid is step
    phi0 = float(ph.min())
    j = np.minimum(((ph - phi0) / delta).astype(np.int64), length - 1)
    E = np.bincount(j, weights=e, minlength=length)
    power = np.abs(np.fft.fft(E)) ** 2
    m = np.arange(math.ceil(n_lo / step), math.floor(n_hi / step) + 1)
    if m.size == 0:
        return None
    m = m[m < length]
    p = power[m]
    peaks = np.flatnonzero((p >= np.roll(p, 1)) & (p >= np.roll(p, -1)))
    if peaks.size == 0:
        peaks = np.array([int(np.argmax(p))])
    top = peaks[np.argsort(p[peaks])[::-1][:PEAKS]]
    Wpinv = np.asarray(np.linalg.pinv(W), dtype=np.float64)
    drops = [
        (_projected_drop(W, Wpinv, e, ph, float(m[i] * step)), float(m[i] * step)) for i in top
    ]
    best_drop, best_n = max(drops)
    # golden section on D about the best peak, within one grid step
    lo, hi = best_n - step, best_n + step
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = hi - g * (hi - lo), lo + g * (hi - lo)
    fa = _projected_drop(W, Wpinv, e, ph, a)
    fb = _projected_drop(W, Wpinv, e, ph, b)
    for _ in range(24):
        if fa >= fb:
            hi, b, fb = b, a, fa
            a = hi - g * (hi - lo)
            fa = _projected_drop(W, Wpinv, e, ph, a)
        else:
            lo, a, fa = a, b, fb
            b = lo + g * (hi - lo)
            fb = _projected_drop(W, Wpinv, e, ph, b)
    for drop, n in ((fa, a), (fb, b)):
        if drop > best_drop and n_lo <= n <= n_hi:
            best_drop, best_n = drop, n
    rss = float(e @ e)
    if not (rss > 0 and best_drop > 0):
        return None
    n_eff = e.size / correlation_time(e)
    rest = max(rss - best_drop, 1e-300)
    f_stat = best_drop / (rest / max(n_eff - W.shape[1] - 2, 1.0))
    threshold = 2.0 * math.log(max(m.size, 1) / false_alarm)
    free = _projected(W, Wpinv, e, ph, best_n)[1]
    # and beside an unbalance at any phase (the harmonic offset model's sin and cos of phi)
    Wh = np.column_stack([W, np.sin(ph), np.cos(ph)])
    free_h = _projected(Wh, np.asarray(np.linalg.pinv(Wh), dtype=np.float64), e, ph, best_n)[1]
    return Candidate(best_n, best_drop / rss, f_stat, threshold, int(m.size), free, span, free_h)


def fit_ripple(
    W: FloatArray, y: FloatArray, columns: FloatArray, candidate: Candidate
) -> Ripple | None:
    """(a, b) by least squares of y on (W, columns), the two columns sin(n phi) and cos(n phi)
    filtered as y is; None when singular."""
    X = np.hstack([W, columns])
    scale = np.sqrt(np.mean(X * X, axis=0))
    scale[scale <= 0] = 1.0
    coef, _, rank, _ = np.linalg.lstsq(X / scale, y, rcond=None)
    if rank < X.shape[1]:
        return None
    coef = coef / scale
    return Ripple(
        **dataclasses.asdict(candidate),
        sin_coefficient=float(coef[-2]),
        cos_coefficient=float(coef[-1]),
    )
