"""Issue 32's three ratios in one run: the analyze command against the stock decoding of the
same file, its marginal cost per sample, and where its fixed cost goes.

    .venv/bin/python -m benchmarks.bench_ratios [--repeats 3] [--no-stages]

On the simulator's 1-, 10- and 60-minute logs (1 kHz, four topics; benchmarks/.cache, as
bench_ingest makes them), each in a fresh process as bench_ingest runs it:

- the whole command ``camplat-ident analyze LOG --out DIR --quiet``, ``--repeats`` times
  (median wall time, the largest peak of the largest process);
- the stock decoding of every message of the 10- and 60-minute files (mcap and
  mcap-ros2-support, angle and current into arrays), once each;
- the ratios analyze / stock (targets: 0.15x for 10 minutes, 0.05x for one hour, whose peak is
  at most 400 MB), and the marginal time per sample from 10 to 60 minutes over that from 1 to
  10 minutes (target: at most 1.2x);
- the stage table of one run of each log (benchmarks/bench_stages.py: in one process, so the
  stages add up to the serial cost; the command itself runs the batch fit's trials, the fit
  measures and the figures beside the rest on the second core).
"""

from __future__ import annotations

import argparse
import statistics

from benchmarks.bench_ingest import _log, _run
from benchmarks.bench_stages import print_table, stage_table

MINUTES = (1.0, 10.0, 60.0)
TARGETS = {10.0: 0.15, 60.0: 0.05}
PEAK_MB = 400.0
MARGINAL = 1.2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="analyze runs per log (median)")
    parser.add_argument("--no-stages", action="store_true", help="skip the stage tables")
    args = parser.parse_args()
    logs = {m: _log(m) for m in MINUTES}
    _run("analyze", _log(0.1))  # numba's cache loaded once, as after an install
    analyze: dict[float, tuple[float, float, float, int, float]] = {}
    for m, path in logs.items():
        runs = [_run("analyze", path) for _ in range(args.repeats)]
        walls = [r[0] for r in runs]
        samples = runs[0][1]
        analyze[m] = (
            statistics.median(walls),
            min(walls),
            max(walls),
            samples,
            max(r[2] for r in runs),
        )
    stock = {m: _run("stock-all", logs[m]) for m in TARGETS}
    print(f"analyze: median (min - max) of {args.repeats} runs, the largest peak")
    for m, (wall, lo, hi, n, peak) in analyze.items():
        print(f"  {m:4g} min  {n:9d} samples  {wall:7.2f} s ({lo:.2f} - {hi:.2f})", end="")
        print(f"  peak {peak:5.0f} MB")
    print("analyze / stock decoding of every message of the same file:")
    for m, limit in TARGETS.items():
        share = analyze[m][0] / stock[m][0]
        verdict = "met" if share <= limit else "NOT met"
        print(f"  {m:4g} min  {analyze[m][0]:7.2f} s / {stock[m][0]:7.2f} s = {share:.3f}x", end="")
        print(f"  (<= {limit:g}x: {verdict})")
    peak = analyze[60.0][4]
    verdict = "met" if peak <= PEAK_MB else "NOT met"
    print(f"  one hour's peak {peak:.0f} MB (<= {PEAK_MB:g} MB: {verdict})")
    (t1, *_, n1, _), (t10, *_, n10, _), (t60, *_, n60, _) = (analyze[m] for m in MINUTES)
    early = (t10 - t1) / (n10 - n1)
    late = (t60 - t10) / (n60 - n10)
    fixed = t1 - early * n1
    ratio = late / early
    print(
        f"marginal time per sample: {1e6 * early:.3f} us (1 -> 10 min), {1e6 * late:.3f} us "
        f"(10 -> 60 min), ratio {ratio:.2f} (<= {MARGINAL:g}: "
        f"{'met' if ratio <= MARGINAL else 'NOT met'}); fixed part {fixed:.2f} s"
    )
    if not args.no_stages:
        for m, path in logs.items():
            stage_table(path)  # the page cache and numba's cache as for the command
            whole, rows = stage_table(path)
            print_table(f"stages of the {m:g}-minute log", whole, rows)


if __name__ == "__main__":
    main()
