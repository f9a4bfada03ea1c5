"""Defaults that the command line shows in its help, in a module that imports nothing heavy
(the command line's --help must not load numba, scipy or matplotlib)."""

from __future__ import annotations

MAX_KEPT_ROWS = 100_000
"""Replay output rows kept per segment (every stride-th sample beyond; the statistics use
every sample): ``analyze --max-rows`` and ``AnalyzeOptions.max_rows``."""
