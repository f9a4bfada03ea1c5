"""Where the analyze command's time goes: a stage table of one run, in a fresh process.

    .venv/bin/python -m benchmarks.bench_stages [LOG] [--minutes 10]

Runs ``camplat-ident analyze LOG --out DIR --quiet`` in a fresh process (spawned, so nothing is
imported or loaded beforehand) in one process: the second process and the figure helper off,
so that every stage is timed where it runs and the table adds up to the command's serial cost.
Each stage's own seconds are printed (a stage's time less that of the stages inside it):
imports, reading, segmentation, the batch fit and each of its cut-off trials, the replays, the
assessment, the certificates, the configurations, each figure (drawing and encoding), writing.
Loading compiled code from numba's cache falls in the stage that first calls it. LOG defaults
to the simulator's log of ``--minutes`` minutes (benchmarks/.cache, as bench_ingest makes it).
"""

from __future__ import annotations

import argparse
import functools
import multiprocessing as mp
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

# (module, attribute, stage): the functions timed, where they are defined; a wrapper replaces
# each in every module of the package that holds it (``from x import f`` copies the name)
TIMED = (
    ("camplat_ident.pipeline.reading", "_read_log", "reading"),
    ("camplat_ident.analysis.segmentation", "find_splits", "segmentation"),
    ("camplat_ident.estimation.batch", "batch_estimate", "batch fit"),
    ("camplat_ident.online", "replay", "replay"),
    ("camplat_ident.analysis.assess", "assess_segment", "assessment"),
    ("camplat_ident.stability", "certify", "certificate"),
    ("camplat_ident.analysis.configurations", "group", "configurations"),
    ("camplat_ident.report.outputs", "write_outputs", "writing"),
)
FIGURES = ("parameters", "poles", "friction_offset", "tracking", "validation")


class Stages:
    """Own seconds per stage: a stage's time less that of the timed stages inside it."""

    def __init__(self) -> None:
        self.own: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._inner: list[float] = []

    def timed(self, stage: Callable[..., str], fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn`` timed as the stage ``stage(*args, **kwargs)`` names."""

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            name = stage(*args, **kwargs)
            self._inner.append(0.0)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                took = time.perf_counter() - t0
                inner = self._inner.pop()
                if self._inner:
                    self._inner[-1] += took
                self.own[name] = self.own.get(name, 0.0) + took - inner
                self.calls[name] = self.calls.get(name, 0) + 1

        return wrapper


def _replace_everywhere(original: object, wrapper: object) -> None:
    import sys

    for name, module in list(sys.modules.items()):
        if name.startswith(("camplat_ident", "cli")):
            for attr, value in list(vars(module).items()):
                if value is original:
                    setattr(module, attr, wrapper)


def _instrument(stages: Stages) -> None:
    import importlib

    from camplat_ident.estimation.batch import selection
    from camplat_ident.report import figures

    for module, attr, stage in TIMED:
        original = getattr(importlib.import_module(module), attr)
        _replace_everywhere(original, stages.timed(lambda *a, _s=stage, **k: _s, original))
    current = ["figure"]
    for fig in FIGURES:
        original = getattr(figures, f"{fig}_figure")

        def drawing(*a: Any, _f: str = fig, **k: Any) -> str:
            current[0] = _f
            return f"figure {_f}: draw"

        _replace_everywhere(original, stages.timed(drawing, original))
    encode = figures.encode
    _replace_everywhere(
        encode, stages.timed(lambda *a, **k: f"figure {current[0]}: encode", encode)
    )
    trials = selection._SelectionPlan.trials

    def timed_trials(plan: Any, check: Any, fitted: Any, opts: Any) -> Any:
        def trial(a: Any, c: Any, o: Any) -> Any:
            return fitted(a, c, o)

        each = stages.timed(lambda a, c, o: f"batch fit: trial at {o.cutoff_hz:.3g} Hz", trial)
        return trials(plan, check, each, opts)

    selection._SelectionPlan.trials = timed_trials  # type: ignore[method-assign]


def _child(log: str, queue: Any) -> None:
    # what analyze imports on its way (the command line imports them lazily, as it needs them)
    t0 = time.perf_counter()
    import matplotlib.pyplot  # noqa: F401
    import numba  # noqa: F401

    import camplat_ident.pipeline
    import camplat_ident.report.outputs  # noqa: F401
    from camplat_ident import _parallel
    from cli.main import main

    imports = time.perf_counter() - t0
    stages = Stages()
    _instrument(stages)
    _parallel.stay_in_one_process()
    with tempfile.TemporaryDirectory() as out:
        t1 = time.perf_counter()
        assert main(["analyze", log, "--out", out, "--quiet"]) == 0
        total = time.perf_counter() - t1
    queue.put((imports, total, stages.own, stages.calls))


def stage_table(log: Path) -> tuple[float, list[tuple[str, float, int]]]:
    """One run's (whole command's seconds, [(stage, own seconds, calls)]), in a fresh process."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(str(log), queue))
    proc.start()
    imports, total, own, calls = queue.get()
    proc.join()
    rows = [("imports", imports, 1)]
    rows += [(name, seconds, calls[name]) for name, seconds in own.items()]
    rows.append(
        ("other (the command line, the summary, the streams)", total - sum(own.values()), 1)
    )
    return imports + total, rows


def print_table(title: str, whole: float, rows: list[tuple[str, float, int]]) -> None:
    print(f"{title}: {whole:.2f} s in one process")
    for name, seconds, n in rows:
        times = f" ({n} calls)" if n > 1 else ""
        print(f"  {name:48s} {seconds:7.3f} s {100 * seconds / whole:5.1f} %{times}")


def main() -> None:
    from benchmarks.bench_ingest import _log

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", nargs="?", type=Path)
    parser.add_argument("--minutes", type=float, default=10.0)
    args = parser.parse_args()
    log = args.log or _log(args.minutes)
    stage_table(log)  # numba's cache filled, the files in the page cache
    whole, rows = stage_table(log)
    print_table(str(log.name), whole, rows)


if __name__ == "__main__":
    main()
