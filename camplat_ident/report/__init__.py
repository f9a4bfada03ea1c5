"""Figures and the HTML report (plotting only; the numbers come from the analysis)."""

from __future__ import annotations

EPOCH_AFTER_S = 1e9  # times from here on (2001-09-09) are epoch stamps, earlier ones log time


def utc_text(t_s: float, timespec: str = "milliseconds") -> str:
    """An epoch time (s) as a UTC date, e.g. ``2025-01-11T00:00:00.123 UTC``."""
    import datetime as dt

    stamp = dt.datetime.fromtimestamp(t_s, tz=dt.UTC)
    return stamp.isoformat(timespec=timespec).replace("+00:00", " UTC")
