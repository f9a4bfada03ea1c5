"""Figures and the HTML report (plotting only; the numbers come from the analysis)."""

from __future__ import annotations

from camplat_ident._parallel import Helper, start_helper

EPOCH_AFTER_S = 1e9  # times from here on (2001-09-09) are epoch stamps, earlier ones log time


def utc_text(t_s: float, timespec: str = "milliseconds") -> str:
    """An epoch time (s) as a UTC date, e.g. ``2025-01-11T00:00:00.123 UTC``."""
    import datetime as dt

    stamp = dt.datetime.fromtimestamp(t_s, tz=dt.UTC)
    return stamp.isoformat(timespec=timespec).replace("+00:00", " UTC")


# the figure helper's readying: it takes what CPU this process leaves (its imports leave a
# core idle, the reading of a long log does not); the drawing runs at this process's priority
HELPER_NICENESS = 10


def _ready_to_draw() -> None:
    from camplat_ident.report.outputs import ready_to_draw

    ready_to_draw()


def figure_helper() -> Helper:
    """A copy that draws analyze's figures at the end (``write_outputs(..., helper=)``) and
    gets ready for them now: it imports the analysis, the drawing code and matplotlib and
    loads matplotlib's fonts (seconds of one core) while this process imports the analysis and
    reads the log. So it is started before this process's own imports, which are one core's
    work (this module imports nothing heavy). Its figures are the bytes this process would
    draw (tests/test_parallel.py)."""
    return start_helper(_ready_to_draw, HELPER_NICENESS)
