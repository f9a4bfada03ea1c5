"""The first analyze after an install (numba compiling everything) against later runs, on the
sample log (issue 13's target: the first run <= 6 s).

    .venv/bin/python -m benchmarks.bench_first_run [--repeats 3]

Each round runs ``camplat-ident analyze sample_logs/paper_2c_4c.mcap`` twice in fresh
processes with ``NUMBA_CACHE_DIR`` pointed at a new empty folder: the first run compiles (as
after an install), the second loads the compiled code. Printed: the medians of the rounds, the
CPU seconds (this process's children: the command and its compile helper), and the ratio of
the first run to the later one measured in the same rounds.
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


def _run(cache: Path, out: Path) -> tuple[float, float]:
    """Wall and CPU seconds of one analyze (CPU: user + system of the waited-for children)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(
        [*CLI, "analyze", str(LOG), "--out", str(out), "--quiet"],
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
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory() as tmp:
            cache, out = Path(tmp) / "numba", Path(tmp) / "report"
            cache.mkdir()
            first.append(_run(cache, out))
            later.append(_run(cache, out))
    f_wall, f_cpu = (statistics.median(x) for x in zip(*first, strict=True))
    l_wall, l_cpu = (statistics.median(x) for x in zip(*later, strict=True))
    print(f"{'sample log, analyze':<28} {'wall s':>8} {'CPU s':>8}  (median of {args.repeats})")
    print(f"{'later run (cache loaded)':<28} {l_wall:>8.2f} {l_cpu:>8.2f}")
    print(
        f"{'first run (compiling)':<28} {f_wall:>8.2f} {f_cpu:>8.2f}  {f_wall / l_wall:.1f}x later"
    )
    verdict = "met" if f_wall <= TARGET_S else "NOT met"
    print(f"first run <= {TARGET_S:g} s: {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
