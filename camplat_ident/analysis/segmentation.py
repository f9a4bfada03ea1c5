"""Where a continuous log changes configuration: rest periods and abrupt parameter changes.

On a vehicle the logger never stops. A camera exchange (a new configuration: other J, d,
tau_c, tau_u in ``J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - tau_u*cos(phi)``) shows up in
one gap-free, uniformly sampled piece of log either as a *rest* (axis still, drive off) or,
without a rest, as an abrupt *change* of the parameters while the axis keeps moving.
:func:`find_splits` finds both. Pure numerics on (angle, current) arrays, SI units; the
current enters only as the torque ``km*i`` and every threshold on it is relative to the
current's own noise, so ``current*c`` with ``km/c`` gives the same splits.

Rest periods
------------
1. **Still.** A sample is still when it lies in a window of at least ``min_still_s`` in which
   the angle spans at most ``still_quanta`` encoder quanta (the quantum q from
   :func:`~camplat_ident.estimation.batch.encoder_quantum`; a brake-held axis has a constant
   angle, a position loop holding a stop dithers by a quantum or two). Exact sliding-window
   range with monotone deques: O(n). A still run is also flat as a whole: it is cut where
   the angle's mean over ``min_still_s`` (within the run) leaves a band of ``still_quanta``
   quanta. A slow creep (3.5 deg/s on a 12-bit encoder at 2 quanta per 50 ms) is still
   window by window, but it moves (a slow chirp of such an axis had 17 s of it, 330 quanta,
   taken as a leading rest). (A creep that runs into a rest is still taken as part of it.)
2. **Drive off.** The current's noise sigma is measured in the log itself: the median absolute
   first difference of km*i over the still samples / (0.6745 sqrt 2) (white noise: the
   differences' MAD; a held current's constant part cancels), never below the current's own
   quantum/sqrt(12); then once more over the still samples found near zero current (a
   position loop holding a stop adds dither, a drive that is off does not). The drive is
   taken as off where the centred mean of km*i over
   ``current_window_s`` (w samples) is within ``current_z`` sigma/sqrt(w) of zero: a zero-mean
   current, noise only (a 5-sigma band of the mean: about one false exceedance per 10^6
   windows). Drive-off stretches inside a still run that are separated by less than w are
   joined, each end is extended (by at most w/2) over still samples with
   |km*i| <= current_z sigma, and then cut back to where a change in the current's mean
   within the still run puts it (the least-squares split between a held mean and zero, kept
   when that mean stands ``current_z`` sigma/sqrt(m) off zero): a position loop may hold the
   stop before the brake engages with a current too small for the moving mean. The range then
   follows the switching of the drive to a few samples.
3. **Pauses of the motion and the rest threshold.** The still runs that hold no drive-off
   stretch of ``rest_floor_s`` or more are the pauses of the motion (stops, step levels, the
   hold before the brake engages). Their longest one, P, is found without a fixed cap: P starts
   as the longest pause not longer than ``rest_floor_s`` and grows to any longer pause within
   ``pause_margin`` times the current P (pauses form a population without a gap of that factor;
   a rest stands out of it). Then

   * ``T_rest = max(rest_floor_s, pause_margin * P)`` (defaults: max(1.5 s, 2 P)): a drive-off
     still stretch at least this long is a rest;
   * ``T_long = long_still_factor * T_rest`` (default 2 T_rest, 3 s or more): a still run this
     long is a rest whatever the current (brake on with the drive left on, a current offset).

4. **Motion on both sides.** Stretches between rests with less than ``min_motion_s`` of
   non-still samples are added to the rest around them. A rest at the start (end) of the log
   is only trimmed: it is reported as ``Split(reason="rest")`` with ``index`` at its end
   (start), and ``detail`` saying "leading"/"trailing". Every rest's ``rest`` range [a, b) is
   what the caller drops; :func:`segment_ranges` gives the kept segments.

Change points without a rest
----------------------------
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
  variance of 0; a 0.78 Hz cut-off's 32 s groups confirmed false changes at 10^6 sigma).
  While some candidate
  fails, the failing one with the least scan statistic is dropped and its neighbours are
  tested again against their new segments; the survivors are refined to the sample (RSS
  over the two blocks either side, with sample-level prefix sums; a change inside a pause,
  where nothing is fitted, goes to the pause's middle) and reported, ``statistic`` the
  confirming parameter's margin (sigma), ``detail`` the estimates and the Wald statistic of
  the difference.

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

Cost: O(n) time and memory (about eight float columns of the log at the peak); a 30-minute
1 kHz log takes about a second, a one-hour one (3.6 M samples) under two.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import signal
from scipy.special import ndtr, stdtrit

from camplat_ident._jit import jit
from camplat_ident.errors import DataError, OptionError
from camplat_ident.estimation.batch import choose_cutoff, encoder_quantum, regressor_row
from camplat_ident.estimation.signals import filtfilt_bounded, gradient

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

N_P = 4  # compared parameters: J, d, tau_c, tau_u
N_COL = 5  # regressor columns: theirs and sin(phi) (a nuisance; module docstring)
NAMES = ("J", "d", "tau_c", "tau_u")
_MAD_TO_STD = 1.0 / 0.6744897501960817


@dataclass(frozen=True)
class SplitOptions:
    """Options of :func:`find_splits` (the rules are in the module docstring).

    Attributes
    ----------
    still_quanta : float
        A still window's angle spans at most this many encoder quanta. Default 2.
    min_still_s : float
        Shortest still window (s). Default 0.05.
    current_window_s : float
        Window of the drive-off test's moving mean of the current (s). Default 0.1.
    current_z : float
        Drive off: |moving mean| <= current_z * sigma / sqrt(window). Default 5.
    rest_floor_s : float
        Shortest rest (s), whatever the pauses of the motion. Default 1.5.
    pause_margin : float
        A rest is this many times longer than the longest pause of the motion; also the
        largest gap factor within the pauses' population. Default 2.
    long_still_factor : float
        A still run of long_still_factor * T_rest is a rest whatever the current. Default 2.
    min_motion_s : float
        A stretch between rests with less motion than this (s) belongs to the rest. Default 1.
    detect_changes : bool
        Search the moving stretches for parameter changes. Default True.
    block_s : float
        Accumulation block of the change scan (s). Default 0.25.
    hac_block_s : float or None
        Score blocks of the covariance (s); None: max(1 s, 25/f_c). Default None.
    min_segment_s : float
        Each side of a change at least this long (s). Default 10.
    z_sigma : float
        Margin of a confirmed change beyond the relevance threshold, in standard
        deviations (its normal tail, converted to Student t for the covariance's degrees of
        freedom). Default 5.
    rel_change_J : float
        Relevant change of J (relative). Default 0.15.
    rel_change_other : float
        Relevant change of d, tau_c, tau_u (relative). Default 0.30.
    torque_floor : float
        The relevance reference of a parameter is at least the value whose torque is this
        fraction of the RMS torque. Default 0.05.
    max_inflation : float
        A parameter is compared only when its variance inflation on both sides (the side's
        per-sample inverse information over the stretch's, diagonal) is at most this.
        Default 10.
    position_nuisance : bool
        Fit sin(phi) as well (not compared): a torque proportional to the position that the
        model lacks (an unbalance not centred on phi = 0, a cable's spring) looks like
        inertia on a slow sine and like friction on a ramp, and would otherwise make
        segments of one configuration differ. Default True.
    snr : float
        Spectral SNR of the data-driven cut-off (as BatchOptions.snr). Default 100.
    cutoff_hz : float or None
        Fixed low-pass cut-off; None chooses it from the data. Default None.
    held_current : bool
        The logged current I_k is held over [t_k, t_k+1) (a commanded current): the torque
        the central difference at k sees is (I_{k-1} + I_k)/2. Default True.
    """

    still_quanta: float = 2.0
    min_still_s: float = 0.05
    current_window_s: float = 0.1
    current_z: float = 5.0
    rest_floor_s: float = 1.5
    pause_margin: float = 2.0
    long_still_factor: float = 2.0
    min_motion_s: float = 1.0
    detect_changes: bool = True
    block_s: float = 0.25
    hac_block_s: float | None = None
    min_segment_s: float = 10.0
    z_sigma: float = 5.0
    rel_change_J: float = 0.15
    rel_change_other: float = 0.30
    torque_floor: float = 0.05
    max_inflation: float = 10.0
    position_nuisance: bool = True
    snr: float = 100.0
    cutoff_hz: float | None = None
    held_current: bool = True

    def __post_init__(self) -> None:
        positive = (
            "still_quanta",
            "min_still_s",
            "current_window_s",
            "current_z",
            "rest_floor_s",
            "block_s",
            "min_segment_s",
            "z_sigma",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise OptionError(f"{name} must be > 0, got {value!r}")
        for name in ("rel_change_J", "rel_change_other", "torque_floor", "min_motion_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise OptionError(f"{name} must be >= 0, got {value!r}")
        for name in ("pause_margin", "long_still_factor", "max_inflation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 1):
                raise OptionError(f"{name} must be >= 1, got {value!r}")
        for name in ("hac_block_s", "cutoff_hz"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise OptionError(f"{name} must be > 0 or None, got {value!r}")
        if self.min_segment_s < 2 * self.block_s:
            raise OptionError("min_segment_s must be at least two blocks (2 * block_s)")
        if not (math.isfinite(self.snr) and self.snr > 1):
            raise OptionError(f"snr must be > 1, got {self.snr!r}")


@dataclass(frozen=True)
class Split:
    """One split of a log.

    ``index``: first sample of the new segment. ``reason``: "rest" or "change". ``rest``:
    sample range [a, b) of the rest period (dropped by the caller), None for a change.
    ``statistic``: for a rest its duration over the threshold it passed (T_rest for a
    drive-off rest, T_long for a still one); for a change the margin, in standard deviations,
    by which the confirming parameter's change exceeds its relevance threshold (it passed the
    t-corrected 5 sigma given in ``detail``). ``detail``: what was found, in words.
    """

    index: int
    reason: str
    rest: tuple[int, int] | None
    statistic: float
    detail: str


def segment_ranges(n_samples: int, splits: list[Split]) -> list[tuple[int, int]]:
    """The [start, end) sample ranges that remain when the log is cut at ``splits`` and their
    rest ranges are dropped (empty ranges left out)."""
    cuts: list[tuple[int, int]] = []  # (start of dropped part, end of dropped part)
    for s in sorted(splits, key=lambda s: s.index):
        cuts.append(s.rest if s.rest is not None else (s.index, s.index))
    out: list[tuple[int, int]] = []
    pos = 0
    for a, b in cuts:
        if a > pos:
            out.append((pos, a))
        pos = max(pos, b)
    if n_samples > pos:
        out.append((pos, n_samples))
    return out


# ------------------------------------------------------------------------------------------
# Rest periods
# ------------------------------------------------------------------------------------------


@jit
def _still_mask(angle: FloatArray, tol: float, min_len: int) -> BoolArray:
    """Samples inside a window of >= min_len samples whose angle spans <= tol.

    For every k, the longest window [left, k] within tol (left never decreases) from
    monotone deques of the window's maximum and minimum: O(n).
    """
    n = angle.shape[0]
    out = np.zeros(n, dtype=np.bool_)
    qmax = np.empty(n, dtype=np.int64)
    qmin = np.empty(n, dtype=np.int64)
    hmax = 0
    tmax = 0
    hmin = 0
    tmin = 0
    left = 0
    marked = -1  # last sample marked still
    for k in range(n):
        x = angle[k]
        while tmax > hmax and angle[qmax[tmax - 1]] <= x:
            tmax -= 1
        qmax[tmax] = k
        tmax += 1
        while tmin > hmin and angle[qmin[tmin - 1]] >= x:
            tmin -= 1
        qmin[tmin] = k
        tmin += 1
        while angle[qmax[hmax]] - angle[qmin[hmin]] > tol:
            left += 1
            while qmax[hmax] < left:
                hmax += 1
            while qmin[hmin] < left:
                hmin += 1
        if k - left + 1 >= min_len:
            for j in range(max(left, marked + 1), k + 1):
                out[j] = True
            marked = k
    return out


@jit
def _flat_cuts(
    angle: FloatArray,
    starts: IntArray,
    ends: IntArray,
    tol: float,
    w: int,
    out_s: IntArray,
    out_e: IntArray,
) -> int:
    """The pieces of :func:`_flat_runs` written into out_s, out_e (given empty arrays, only
    counted). Returns the count."""
    m = 0
    write = out_s.shape[0] > 0
    half = w // 2
    for i in range(starts.shape[0]):
        s = starts[i]
        e = ends[i]
        lo_w = s  # the window [lo_w, hi_w) of the level at k, clipped to the run
        hi_w = s
        total = 0.0
        a = s
        lo = 0.0
        hi = 0.0
        for k in range(s, e):
            new_lo = max(s, k - half)
            new_hi = min(e, k - half + w)
            while hi_w < new_hi:
                total += angle[hi_w]
                hi_w += 1
            while lo_w < new_lo:
                total -= angle[lo_w]
                lo_w += 1
            x = total / (hi_w - lo_w)
            if k == a:
                lo = x
                hi = x
            elif max(hi, x) - min(lo, x) > tol:
                if write:
                    out_s[m] = a
                    out_e[m] = k
                m += 1
                a = k
                lo = x
                hi = x
            else:
                lo = min(lo, x)
                hi = max(hi, x)
        if write:
            out_s[m] = a
            out_e[m] = e
        m += 1
    return m


def _flat_runs(
    angle: FloatArray, starts: IntArray, ends: IntArray, tol: float, w: int
) -> tuple[IntArray, IntArray]:
    """The runs [starts[i], ends[i]) cut into pieces over each of which the angle's centred
    mean over ``w`` samples (its window clipped to the run: the motion beside a run does not
    enter) spans at most ``tol``: greedily from each run's start, a piece ends before the
    first sample that would widen its span beyond ``tol``."""
    empty = np.zeros(0, dtype=np.int64)
    m = _flat_cuts(angle, starts, ends, tol, w, empty, empty)
    out_s = np.empty(m, dtype=np.int64)
    out_e = np.empty(m, dtype=np.int64)
    _flat_cuts(angle, starts, ends, tol, w, out_s, out_e)
    return out_s, out_e


def _runs(mask: BoolArray) -> tuple[IntArray, IntArray]:
    """[start, end) of the runs of True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def _moving_mean(x: FloatArray, w: int) -> FloatArray:
    """Centred mean over w samples (over what there is at the ends)."""
    n = x.size
    c = np.concatenate([[0.0], np.cumsum(x)])
    half = w // 2
    out = np.empty(n)
    if n >= w:  # k in [half, n - w + half]: the window [k - half, k - half + w)
        np.subtract(c[w:], c[: n + 1 - w], out=out[half : n - w + half + 1])
        out[half : n - w + half + 1] /= w
    for k in (*range(min(half, n)), *range(max(n - w + half + 1, half), n)):
        lo, hi = max(k - half, 0), min(k - half + w, n)
        out[k] = (c[hi] - c[lo]) / (hi - lo)
    return out


@dataclass(frozen=True)
class _Rest:
    a: int
    b: int
    kind: str  # "drive off" or "still"
    ratio: float  # duration over the threshold it passed


@dataclass(frozen=True)
class RestThresholds:
    """What the rest rules derived from one log (SI units): the longest pause of the motion
    ``pause_s``, the thresholds ``t_rest_s`` and ``t_long_s``, the current's noise as torque
    ``torque_noise_nm`` (km*sigma) and the encoder ``quantum_rad``."""

    pause_s: float
    t_rest_s: float
    t_long_s: float
    torque_noise_nm: float
    quantum_rad: float


def _join_close(s: IntArray, e: IntArray, still: BoolArray, gap: int) -> tuple[IntArray, IntArray]:
    """Join runs separated by at most ``gap`` samples that are all still."""
    if s.size < 2:
        return s, e
    csum = np.concatenate([[0], np.cumsum(~still)])
    gaps = s[1:] - e[:-1]
    join = (gaps <= gap) & (csum[s[1:]] - csum[e[:-1]] == 0)
    first = np.concatenate([[True], ~join])
    last = np.concatenate([~join, [True]])
    return s[first], e[last]


def _extend(
    s: IntArray, e: IntArray, still: BoolArray, quiet: BoolArray, reach: int
) -> tuple[IntArray, IntArray]:
    """Extend each run by at most ``reach`` samples over samples both still and quiet."""
    ok = still & quiet
    n = ok.size
    s2, e2 = s.copy(), e.copy()
    for i in range(s.size):
        a, b = int(s[i]), int(e[i])
        lo = max(0, a - reach, int(e[i - 1]) if i else 0)
        while a > lo and ok[a - 1]:
            a -= 1
        hi = min(n, b + reach, int(s[i + 1]) if i + 1 < s.size else n)
        while b < hi and ok[b]:
            b += 1
        s2[i], e2[i] = a, b
    return s2, e2


def _held_part(x: FloatArray, sigma: float, z: float) -> int:
    """Length of the head of x held at a nonzero mean before the rest of it is zero-mean.

    The split m maximises S_m^2/m (S_m the sum of x[:m]): the least-squares fit of a free
    mean over x[:m] and zero after it. Returned when that mean stands z sigma/sqrt(m) off
    zero, else 0 (no holding current to see: the whole of x is quiet)."""
    if x.size == 0:
        return 0
    csum = np.cumsum(x)
    m = np.arange(1, x.size + 1)
    stat = csum * csum / m
    best = int(np.argmax(stat))
    return best + 1 if stat[best] > (z * sigma) ** 2 else 0


def _noise(abs_diff: FloatArray, pairs: BoolArray, floor: float) -> float:
    """White-noise std from the MAD of first differences over ``pairs`` (all of them when
    fewer than 20), at least ``floor``."""
    sel = abs_diff[pairs] if pairs.sum() >= 20 else abs_diff
    mad = float(np.median(sel)) if sel.size else 0.0
    return max(mad * _MAD_TO_STD / math.sqrt(2.0), floor)


def _find_rests(
    angle: FloatArray, torque: FloatArray, fs: float, q: float, opts: SplitOptions
) -> tuple[list[_Rest], RestThresholds]:
    """The rest periods of the log (module docstring, rest periods 1-4)."""
    n = angle.size
    scale = max(float(np.max(np.abs(angle))), 1.0)
    tol = opts.still_quanta * q * (1.0 + 1e-9) + 1e-15 * scale
    min_len = max(2, round(opts.min_still_s * fs))
    still = _still_mask(angle, tol, min_len)
    # a still run is flat as a whole: a slow creep is still window by window (2 quanta in
    # min_still_s) but moves; its runs are cut where the angle's mean over min_still_s
    # (within the run) leaves a band of tol (module docstring, rest periods 1)
    s_st, e_st = _flat_runs(angle, *_runs(still), tol, min_len)
    # the current's noise where the axis is still (drive off, or a held stop)
    dt = np.abs(np.diff(torque))
    floor_sigma = encoder_quantum(torque) / math.sqrt(12.0)
    w = max(3, round(opts.current_window_s * fs))
    sigma = _noise(dt, still[1:] & still[:-1], floor_sigma)
    zero = np.abs(_moving_mean(torque, w)) <= opts.current_z * sigma / math.sqrt(w)
    # again over the still samples whose current is near zero: a position loop holding a stop
    # adds its own dither to the noise, a drive that is off does not
    quiet_pairs = still[1:] & still[:-1] & zero[1:] & zero[:-1]
    if quiet_pairs.sum() >= w:
        sigma = _noise(dt, quiet_pairs, floor_sigma)
        zero = np.abs(_moving_mean(torque, w)) <= opts.current_z * sigma / math.sqrt(w)
    del dt
    s_off, e_off = _runs(still & zero)
    s_off, e_off = _join_close(s_off, e_off, still, w)
    quiet = np.abs(torque) <= opts.current_z * sigma
    s_off, e_off = _extend(s_off, e_off, still, quiet, w // 2)
    # the edges where the drive switches, also from a change in the current's mean within the
    # still run (a position loop may hold the stop before the brake engages with a small
    # current that the moving mean cannot tell from zero)
    run_of = np.searchsorted(s_st, s_off, side="right") - 1
    for i, r in enumerate(run_of):
        a, b = int(s_off[i]), int(e_off[i])
        lo = max(int(s_st[r]), int(e_off[i - 1]) if i and run_of[i - 1] == r else 0)
        hi = min(
            int(e_st[r]), int(s_off[i + 1]) if i + 1 < run_of.size and run_of[i + 1] == r else n
        )
        # both tests must see it quiet: the moving mean misses a small held current, the
        # mean-shift split puts the edge a third into a slow ramp of the current
        s_off[i] = max(a, lo + _held_part(torque[lo:b], sigma, opts.current_z))
        e_off[i] = min(b, hi - _held_part(torque[s_off[i] : hi][::-1], sigma, opts.current_z))
    keep = e_off > s_off
    s_off, e_off, run_of = s_off[keep], e_off[keep], run_of[keep]
    # longest drive-off stretch of each still run
    off_len = np.zeros(s_st.size, dtype=np.int64)
    np.maximum.at(off_len, run_of, e_off - s_off)
    dur = (e_st - s_st) / fs
    floor = opts.rest_floor_s
    pauses = np.sort(dur[off_len / fs < floor])
    P = 0.0
    below = pauses[pauses <= floor]
    if below.size:
        P = float(below[-1])
        while True:
            grow = pauses[(pauses > P) & (pauses <= opts.pause_margin * P)]
            if not grow.size:
                break
            P = float(grow[-1])
    t_rest = max(floor, opts.pause_margin * P)
    t_long = opts.long_still_factor * t_rest
    found: list[_Rest] = []
    long_off = np.zeros(s_st.size, dtype=bool)
    for r, a, b in zip(run_of, s_off, e_off, strict=True):
        if (b - a) / fs >= t_rest:
            found.append(_Rest(int(a), int(b), "drive off", (b - a) / fs / t_rest))
            long_off[r] = True
    for a, b, has_off in zip(s_st, e_st, long_off, strict=True):
        if (b - a) / fs >= t_long and not has_off:
            found.append(_Rest(int(a), int(b), "still", (b - a) / fs / t_long))
    found.sort(key=lambda r: r.a)
    # a stretch between rests (or before the first, after the last) with too little motion
    # belongs to the rest
    min_motion = opts.min_motion_s * fs
    cmove = np.concatenate([[0], np.cumsum(~still)])
    rests: list[_Rest] = []
    for r in found:
        start = rests[-1].b if rests else 0
        if rests and cmove[r.a] - cmove[start] < min_motion:
            m = rests[-1]
            kind = m.kind if m.kind == r.kind else "drive off, still"
            rests[-1] = _Rest(m.a, max(m.b, r.b), kind, max(m.ratio, r.ratio))
        else:
            rests.append(r)
    if rests and cmove[rests[0].a] < min_motion:
        m = rests[0]
        rests[0] = _Rest(0, m.b, m.kind, m.ratio)
    if rests and cmove[n] - cmove[rests[-1].b] < min_motion:
        m = rests[-1]
        rests[-1] = _Rest(m.a, n, m.kind, m.ratio)
    return rests, RestThresholds(P, t_rest, t_long, sigma, q)


# ------------------------------------------------------------------------------------------
# Change points
# ------------------------------------------------------------------------------------------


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
    w = np.zeros(N_COL)
    for k in range(phi.shape[0]):
        if not use[k]:
            continue
        b = k // block
        regressor_row(phi, sgn, g, gs, k, k, h, w)
        yk = y[k]
        for i in range(N_COL):
            c[b, i] += w[i] * yk
            for j in range(N_COL):
                A[b, i, j] += w[i] * w[j]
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
    w = np.zeros(N_COL)
    for r in range(yv.shape[0]):
        k = k0 + r
        if not use[k]:
            X[r, :] = 0.0
            yv[r] = 0.0
            continue
        regressor_row(phi, sgn, g, gs, k, k, h, w)
        X[r, :] = w
        yv[r] = y[k]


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
    sos = signal.butter(4, cutoff, fs=fs, output="sos")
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
    """Change points of one moving stretch (module docstring, change points): candidates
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


# ------------------------------------------------------------------------------------------
# Entry point
# ------------------------------------------------------------------------------------------


def rest_thresholds(
    angle_rad: FloatArray,
    current_a: FloatArray,
    sample_time_s: float,
    km_nm_per_a: float,
    *,
    options: SplitOptions | None = None,
) -> RestThresholds:
    """The thresholds the rest rules derive from this log (for reports and tests)."""
    angle, torque, fs, q = _inputs(angle_rad, current_a, sample_time_s, km_nm_per_a)
    return _find_rests(angle, torque, fs, q, options or SplitOptions())[1]


def _inputs(
    angle_rad: FloatArray, current_a: FloatArray, sample_time_s: float, km_nm_per_a: float
) -> tuple[FloatArray, FloatArray, float, float]:
    angle = np.ascontiguousarray(angle_rad, dtype=np.float64)
    torque = np.ascontiguousarray(current_a, dtype=np.float64) * float(km_nm_per_a)
    if angle.ndim != 1 or angle.shape != torque.shape:
        raise DataError("angle and current must be 1-D arrays of one length")
    if angle.size < 2:
        raise DataError("at least two samples are needed")
    if not (np.all(np.isfinite(angle)) and np.all(np.isfinite(torque))):
        raise DataError("angle and current must be finite (one gap-free piece of log)")
    T = float(sample_time_s)
    if not (math.isfinite(T) and T > 0):
        raise OptionError(f"sample_time_s must be > 0, got {sample_time_s!r}")
    km = float(km_nm_per_a)
    if not (math.isfinite(km) and km != 0):
        raise OptionError(f"km_nm_per_a must be finite and nonzero, got {km_nm_per_a!r}")
    q = encoder_quantum(angle)
    if not q > 0:  # a constant angle: a still log, whatever the tolerance
        q = 1e-12 * max(float(np.max(np.abs(angle))), 1.0)
    return angle, torque, 1.0 / T, q


def find_splits(
    angle_rad: FloatArray,
    current_a: FloatArray,
    sample_time_s: float,
    km_nm_per_a: float,
    *,
    options: SplitOptions | None = None,
) -> list[Split]:
    """The splits of one gap-free, uniformly sampled piece of log, in sample order.

    Parameters
    ----------
    angle_rad, current_a : (n,) float
        Encoder angle (rad) and motor current (A), finite, on a uniform grid.
    sample_time_s : float
        Sample period (s).
    km_nm_per_a : float
        Torque constant (N m/A); only km*current enters.
    options : SplitOptions, optional

    Returns
    -------
    list of Split
        Rests (reason "rest", with the range to drop; a leading/trailing rest has its index
        at its end/start and "leading"/"trailing" in ``detail``) and changes (reason
        "change"), sorted by index. :func:`segment_ranges` gives the segments left.
    """
    opts = options or SplitOptions()
    angle, torque, fs, q = _inputs(angle_rad, current_a, sample_time_s, km_nm_per_a)
    n = angle.size
    rests, th = _find_rests(angle, torque, fs, q, opts)
    rule = (
        f"T_rest {th.t_rest_s:.2f} s, T_long {th.t_long_s:.2f} s, longest pause "
        f"{th.pause_s:.2f} s, torque noise {th.torque_noise_nm:.3g} N m"
    )
    splits: list[Split] = []
    moving: list[tuple[int, int]] = []
    pos = 0
    for r in rests:
        what = f"{r.kind}, {(r.b - r.a) / fs:.2f} s; {rule}"
        if r.a == 0:
            splits.append(Split(r.b, "rest", (r.a, r.b), r.ratio, f"leading rest trimmed ({what})"))
        elif r.b == n:
            splits.append(
                Split(r.a, "rest", (r.a, r.b), r.ratio, f"trailing rest trimmed ({what})")
            )
        else:
            splits.append(Split(r.b, "rest", (r.a, r.b), r.ratio, f"rest ({what})"))
        if r.a > pos:
            moving.append((pos, r.a))
        pos = r.b
    if pos < n:
        moving.append((pos, n))
    if opts.detect_changes:
        for a, b in moving:
            st = _prepare(angle[a:b], torque[a:b], a, 1.0 / fs, q, opts)
            if st is not None:
                splits.extend(_changes(st, opts))
    splits.sort(key=lambda s: s.index)
    return splits
