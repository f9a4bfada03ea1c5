"""Where a continuous log changes configuration: rest periods and abrupt parameter changes.

On a vehicle the logger never stops. A camera exchange (a new configuration: other J, d,
tau_c, tau_u in ``J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - tau_u*cos(phi)``) shows up in
one gap-free, uniformly sampled piece of log either as a *rest* (axis still, drive off) or,
without a rest, as an abrupt *change* of the parameters while the axis keeps moving.
:func:`find_splits` finds both. Pure numerics on (angle, current) arrays, SI units; the
current enters only as the torque ``km*i`` and every threshold on it is relative to the
current's own noise, so ``current*c`` with ``km/c`` gives the same splits.

The rests (:mod:`.rests`) are found first; each moving stretch between them is then searched
for changes (:mod:`.changes`). O(n) time and memory (about eight float columns of the log at
the peak).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident.analysis.segmentation.changes import _changes, _prepare
from camplat_ident.analysis.segmentation.options import Split, SplitOptions
from camplat_ident.analysis.segmentation.rests import RestThresholds, _find_rests
from camplat_ident.errors import DataError, OptionError
from camplat_ident.estimation.batch import encoder_quantum

FloatArray = NDArray[np.float64]

__all__ = [
    "RestThresholds",
    "Split",
    "SplitOptions",
    "find_splits",
    "rest_thresholds",
    "segment_ranges",
]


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
