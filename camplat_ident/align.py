"""Putting logged signals onto one uniform time grid, and splitting it into segments.

Pure numerics on arrays (no I/O): the pipeline reads the signals, this module aligns them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camplat_ident.errors import DataError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TimeStats:
    """Facts about a signal's time stamps."""

    n_messages: int
    n_nonfinite: int
    n_duplicate: int
    n_backwards: int
    n_dropped: int
    jitter_s: float
    sample_time_s: float


def clean_signal(
    time_s: FloatArray, values: FloatArray
) -> tuple[FloatArray, FloatArray, dict[str, int]]:
    """Sort by time, drop non-finite values and duplicate stamps (keep the first).

    Returns the cleaned (time, values) and counts of what was removed or reordered.
    """
    t = np.asarray(time_s, dtype=np.float64)
    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v) & np.isfinite(t)
    n_nonfinite = int((~finite).sum())
    t, v = t[finite], v[finite]
    n_backwards = int((np.diff(t) < 0).sum())
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    n_duplicate = int((~keep).sum())
    return (
        t[keep],
        v[keep],
        {
            "nonfinite": n_nonfinite,
            "duplicate": n_duplicate,
            "backwards": n_backwards,
        },
    )


def estimate_sample_time(time_s: FloatArray) -> float:
    """The log's sample time: the median interval between consecutive stamps."""
    dt = np.diff(time_s)
    dt = dt[dt > 0]
    if dt.size == 0:
        msg = "cannot estimate the sample rate: fewer than two distinct time stamps"
        raise DataError(msg)
    return float(np.median(dt))


def split_at_gaps(time_s: FloatArray, gap_s: float) -> list[tuple[int, int]]:
    """Index ranges [a, b) of runs without a gap longer than ``gap_s``."""
    if time_s.size == 0:
        return []
    cuts = np.flatnonzero(np.diff(time_s) > gap_s) + 1
    edges = np.concatenate([[0], cuts, [time_s.size]])
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


@dataclass(frozen=True)
class Grid:
    """Signals on a uniform grid t_k = t0 + k*T."""

    time_s: FloatArray
    angle: FloatArray
    current: FloatArray
    reference: FloatArray | None
    n_dropped: int
    jitter_s: float


def to_grid(
    t0: float,
    t1: float,
    sample_time_s: float,
    angle: tuple[FloatArray, FloatArray],
    current: tuple[FloatArray, FloatArray],
    reference: tuple[FloatArray, FloatArray] | None = None,
) -> Grid:
    """Resample onto t0 + k*T within [t0, t1].

    The angle is interpolated linearly; the current and the reference are held (the value of
    the last message at or before the grid time), as a drive holds its current. A grid sample
    with no angle message within 1.5 T is set to NaN (a dropped sample), which the estimator
    counts and skips.
    """
    n = int(np.floor((t1 - t0) / sample_time_s + 1e-9)) + 1
    grid = t0 + np.arange(n) * sample_time_s
    ta, va = angle
    a = np.interp(grid, ta, va)
    idx = np.searchsorted(ta, grid)
    near = np.minimum(
        np.abs(grid - ta[np.clip(idx - 1, 0, ta.size - 1)]),
        np.abs(ta[np.clip(idx, 0, ta.size - 1)] - grid),
    )
    dropped = near > 1.5 * sample_time_s
    a[dropped] = np.nan

    def hold(sig: tuple[FloatArray, FloatArray]) -> FloatArray:
        ts, vs = sig
        j = np.searchsorted(ts, grid + 1e-9 * sample_time_s, side="right") - 1
        out = vs[np.clip(j, 0, vs.size - 1)].astype(np.float64)
        out[j < 0] = vs[0]
        return out

    c = hold(current)
    c[dropped] = np.nan
    r = hold(reference) if reference is not None else None
    in_range = ta[(ta >= t0 - 0.5 * sample_time_s) & (ta <= t1 + 0.5 * sample_time_s)]
    phase = (in_range - t0) / sample_time_s
    jitter = float(np.std((phase - np.round(phase)) * sample_time_s)) if phase.size else 0.0
    return Grid(grid.astype(np.float64), a, c, r, int(dropped.sum()), jitter)
