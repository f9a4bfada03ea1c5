"""Start-up of the command line against its baseline, ``python -c "import typer"``, measured in
the same run (issue 13's targets: --help, --version and a usage error <= 2.5x; info on a small
log <= 5x).

    .venv/bin/python -m benchmarks.bench_startup [--repeats 7]

Each command runs in a fresh process, the commands in turn (one round is every command once, so
a slow moment of a shared machine falls on all of them); the median of the rounds is printed
with its ratio to the baseline's median, and a command that exits with another code than it
should stops the benchmark (a failing command is fast).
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
# name: (command, target ratio, exit code)
CASES = {
    "python -c 'import typer' (baseline)": ([sys.executable, "-c", "import typer"], None, 0),
    "camplat-ident --help": ([*CLI, "--help"], 2.5, 0),
    "camplat-ident --version": ([*CLI, "--version"], 2.5, 0),
    "camplat-ident analyze x (usage error)": ([*CLI, "analyze", "x"], 2.5, 2),
    "camplat-ident info sample_logs/paper_2c_json.mcap": (
        [*CLI, "info", str(SMALL_LOG)],
        5.0,
        0,
    ),
}


def _seconds(cmd: list[str], code: int) -> float:
    start = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, check=False)
    seconds = time.perf_counter() - start
    if done.returncode != code:
        msg = f"{cmd[3:]} exited with {done.returncode}, not {code}: {done.stderr.decode()}"
        raise SystemExit(msg)
    return seconds


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="rounds (median)")
    args = parser.parse_args(argv)
    times: dict[str, list[float]] = {name: [] for name in CASES}
    for cmd, _, code in CASES.values():
        _seconds(cmd, code)  # warm the file and compile caches
    for _ in range(args.repeats):
        for name, (cmd, _, code) in CASES.items():
            times[name].append(_seconds(cmd, code))
    medians = {name: statistics.median(t) for name, t in times.items()}
    base = next(iter(medians.values()))
    print(f"{'command':<52} {'median s':>9} {'min-max s':>12} {'ratio':>7} target")
    for name, (_, target, _) in CASES.items():
        ratio = medians[name] / base
        verdict = (
            "" if target is None else f"<= {target:g}x: {'met' if ratio <= target else 'NOT met'}"
        )
        spread = f"{min(times[name]):.3f}-{max(times[name]):.3f}"
        print(f"{name:<52} {medians[name]:>9.3f} {spread:>12} {ratio:>6.2f}x {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
