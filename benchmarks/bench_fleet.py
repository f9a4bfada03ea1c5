"""The fleet engine: many short logs analysed serially, with --jobs 2 and on a local Dask
cluster (--scheduler local, 2 workers), in one process.

    .venv/bin/python -m benchmarks.bench_fleet [--logs 100] [--seconds 10] [--repeats 1]

Writes ``--logs`` logs of ``--seconds`` each (the paper's 2c experiment, a different noise
seed per log) into a temporary folder, then prints the time per log of each engine (median of
the repeats) and its speed-up over the serial run. The cluster's start-up is included: that
is what a user waits for.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from camplat_ident.pipeline import AnalyzeOptions, analyze_logs
from camplat_ident.simulate.experiment import ExperimentOptions, load_config, run_experiment
from camplat_ident.simulate.log import write_experiment


def _median_seconds(run: object, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()  # type: ignore[operator]
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=int, default=100)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    options = AnalyzeOptions(max_rows=2000)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for i in range(args.logs):
            exp = run_experiment(
                [load_config("2c")], ExperimentOptions(duration_s=args.seconds, seed=i)
            )
            write_experiment(folder / f"log{i:03d}.mcap", exp)
        logs = sorted(folder.glob("*.mcap"))
        analyze_logs(logs[:1], options)  # compile / load the kernels once, outside the timing
        engines = {
            "serial": lambda: analyze_logs(logs, options, jobs=1),
            "--jobs 2": lambda: analyze_logs(logs, options, jobs=2),
            "--scheduler local (2 workers)": lambda: analyze_logs(
                logs, options, jobs=2, scheduler="local"
            ),
        }
        seconds = {name: _median_seconds(run, args.repeats) for name, run in engines.items()}
    base = seconds["serial"]
    print(f"{args.logs} logs of {args.seconds:g} s (1 kHz), median of {args.repeats}:")
    for name, s in seconds.items():
        print(f"  {name:<30} {1e3 * s / args.logs:8.1f} ms per log   x{base / s:.2f} vs serial")


if __name__ == "__main__":
    main()
