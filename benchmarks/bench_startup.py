"""Start-up of the command line against its baseline, ``python -c "import typer"``, measured in
the same run (issue 13's targets: --help, --version and a usage error <= 2.5x; info on a small
log <= 5x).

    .venv/bin/python -m benchmarks.bench_startup [--repeats 7]

Each command runs in a fresh process; the median of the repeats is printed with its ratio to
the baseline's median.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SMALL_LOG = ROOT / "sample_logs" / "paper_2c_json.mcap"
CLI = [sys.executable, "-c", "import sys; from cli.main import main; sys.exit(main())"]
CASES = {
    "python -c 'import typer' (baseline)": ([sys.executable, "-c", "import typer"], None),
    "camplat-ident --help": ([*CLI, "--help"], 2.5),
    "camplat-ident --version": ([*CLI, "--version"], 2.5),
    "camplat-ident analyze x (usage error)": ([*CLI, "analyze", "x"], 2.5),
    "camplat-ident info sample_logs/paper_2c_json.mcap": ([*CLI, "info", str(SMALL_LOG)], 5.0),
}


def _seconds(cmd: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    medians = {}
    for name, (cmd, _) in CASES.items():
        _seconds(cmd)  # warm the file cache
        medians[name] = statistics.median(_seconds(cmd) for _ in range(args.repeats))
    base = next(iter(medians.values()))
    print(f"{'command':<52} {'median s':>9} {'ratio':>7} target")
    for name, (_, target) in CASES.items():
        ratio = medians[name] / base
        verdict = (
            "" if target is None else f"<= {target:g}x: {'met' if ratio <= target else 'NOT met'}"
        )
        print(f"{name:<52} {medians[name]:>9.3f} {ratio:>6.2f}x {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
