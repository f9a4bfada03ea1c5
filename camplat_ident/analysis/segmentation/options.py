"""The options of the segmentation and its result, a split: the rules' thresholds in one
frozen record, checked when made (:mod:`.rests` and :mod:`.changes` say what each does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from camplat_ident.errors import OptionError

N_P = 4  # compared parameters: J, d, tau_c, tau_u
N_COL = 5  # regressor columns: theirs and sin(phi) (a nuisance; :mod:`.changes`)
NAMES = ("J", "d", "tau_c", "tau_u")


@dataclass(frozen=True)
class SplitOptions:
    """Options of :func:`~camplat_ident.analysis.segmentation.find_splits` (the rules:
    :mod:`.rests`, :mod:`.changes`).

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
