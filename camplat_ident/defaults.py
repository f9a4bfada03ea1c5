"""Defaults that the command line shows in its help, in a module that imports nothing heavy
(the command line's --help must not load numba, scipy or matplotlib)."""

from __future__ import annotations

MAX_KEPT_ROWS = 100_000
"""Replay output rows kept per segment (every stride-th sample beyond; the statistics use
every sample): ``analyze --max-rows`` and ``AnalyzeOptions.max_rows``."""

OFFSET_MODEL_NAMES = ("cos", "const", "harmonic")
"""``analyze --offset-model`` and ``simulate``'s choices: the names of ``model.OffsetModel``
in lower case (``model.OFFSET_MODELS``; tests/test_cli.py checks they are
the same), here so that the command line checks them before it imports the analysis."""
