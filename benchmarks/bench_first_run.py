"""The first analyze after an install (numba compiling everything) against later runs, on the
sample log (issue 13's target: the first run <= 6 s), and the first analyze after
``camplat-ident compile`` (the quick start's install step).

    .venv/bin/python -m benchmarks.bench_first_run [--repeats 3]

Each round runs, in fresh processes with ``NUMBA_CACHE_DIR`` pointed at a new empty folder,
``camplat-ident analyze sample_logs/paper_2c_4c.mcap`` twice (the first run compiles, as after
an install, the second loads the compiled code), then with another empty folder
``camplat-ident compile`` and the analyze after it. Printed: the medians of the rounds, the
CPU seconds (this process's children: the command and its second process), and the ratios to
the later run measured in the same rounds.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LOG = ROOT / "sample_logs" / "paper_2c_4c.mcap"
CLI = [sys.executable, "-c", "import sys; from cli.main import main; sys.exit(main())"]
TARGET_S = 6.0


def _run(cache: Path, out: Path | None) -> tuple[float, float]:
    """Wall and CPU seconds of one analyze into ``out``, or of ``compile`` (out None); CPU:
    user + system of the waited-for children."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    args = ["compile"] if out is None else ["analyze", str(LOG), "--out", str(out), "--quiet"]
    subprocess.run(
        [*CLI, *args],
        cwd=ROOT,
        env={**os.environ, "NUMBA_CACHE_DIR": str(cache)},
        check=True,
        stdout=subprocess.DEVNULL,
    )
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="rounds (median)")
    args = parser.parse_args(argv)
    first: list[tuple[float, float]] = []
    later: list[tuple[float, float]] = []
    compiled: list[tuple[float, float]] = []
    after: list[tuple[float, float]] = []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            cache, again, out = Path(tmp) / "numba", Path(tmp) / "numba2", Path(tmp) / "report"
            cache.mkdir()
            again.mkdir()
            first.append(_run(cache, out))
            later.append(_run(cache, out))
            compiled.append(_run(again, None))
            after.append(_run(again, out))
    l_wall, l_cpu = _medians(later)
    print(f"{'sample log':<34} {'wall s':>8} {'CPU s':>8}  (median of {args.repeats})")
    print(f"{'later analyze (cache loaded)':<34} {l_wall:>8.2f} {l_cpu:>8.2f}")
    for title, runs in (
        ("first analyze (compiling)", first),
        ("camplat-ident compile", compiled),
        ("first analyze after compile", after),
    ):
        wall, cpu = _medians(runs)
        print(f"{title:<34} {wall:>8.2f} {cpu:>8.2f}  {wall / l_wall:.2f}x later")
    for title, runs in (("first analyze", first), ("first analyze after compile", after)):
        verdict = "met" if _medians(runs)[0] <= TARGET_S else "NOT met"
        print(f"{title} <= {TARGET_S:g} s: {verdict}")
    return 0


def _medians(runs: list[tuple[float, float]]) -> tuple[float, float]:
    wall, cpu = (statistics.median(x) for x in zip(*runs, strict=True))
    return wall, cpu


if __name__ == "__main__":
    sys.exit(main())
