"""Ingest, replay and end-to-end analyze of a long log: seconds, rates, peak memory, ratios.

    .venv/bin/python -m benchmarks.bench_ingest [--minutes 60] [--repeats 3] [--configs 2c]

Builds a log of the given length at 1 kHz once (cached in benchmarks/.cache/; one segment per
configuration, default 2c alone), then runs
each stage in its own process (so the peak memory is that stage's) and prints seconds,
messages or samples per second and the peak resident memory:

- stock ingest: mcap's stock decoders, message by message (timed on the first minute) of a
  log holding only the JointState topic, and every message of the simulator's four-topic log
  (angle and current into arrays), the baseline of issue 32's targets (the whole analyze
  command at most 0.15x of merely decoding the same file for a 10-minute log, 0.05x for a
  one-hour log);
- fast ingest: ``read_signals`` (one columnar pass, io.columnar) on that JointState log, and on
  the simulator's four-topic log;
- replay: the pipeline over the samples, keeping every stride-th output row as analyze does;
- analyze: the whole command ``camplat-ident analyze LOG --out DIR`` (ingest, replay, report,
  figures), wall time from the start of its process.

Each stage runs ``--repeats`` times (the whole-file stock decoding once); the median time and
the largest peak are printed, with the ratio fast/stock and whether issue 32's targets are met
(a 10-minute log: analyze <= 0.15x stock decoding; a one-hour log: <= 0.05x and a peak of at
most 400 MB).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import statistics
import time
from pathlib import Path
from typing import Any

CACHE = Path(__file__).resolve().parent / ".cache"
ROWS = 100_000  # replay output rows kept, as analysis.MAX_KEPT_ROWS
SELECTORS = ("/camplat/joint_states.position[yaw]", "/camplat/joint_states.effort[yaw]")


def _log(minutes: float, configs: tuple[str, ...] = ("2c",)) -> Path:
    """The simulator's log: one segment per configuration, together ``minutes`` long."""
    from camplat_ident.simulate.experiment import ExperimentOptions, load_config, run_experiment
    from camplat_ident.simulate.log import write_experiment

    CACHE.mkdir(exist_ok=True)
    path = CACHE / f"bench_{'_'.join(configs)}_{minutes:g}min.mcap"
    if not path.exists():
        each_s = 60 * minutes / len(configs)
        exp = run_experiment(
            [load_config(c) for c in configs], ExperimentOptions(duration_s=each_s)
        )
        write_experiment(path, exp)
    return path


def _joint_state_log(minutes: float, configs: tuple[str, ...] = ("2c",)) -> Path:
    """The same samples with only /camplat/joint_states (a driver's joint-state log)."""
    import numpy as np

    from camplat_ident.io.mcap_read import read_signals
    from camplat_ident.io.mcap_write import ChannelData, write_mcap
    from camplat_ident.io.messages import JOINT_STATE, JOINT_STATES_TOPIC, encode_joint_states
    from camplat_ident.io.selectors import parse_selector

    path = CACHE / f"bench_js_{'_'.join(configs)}_{minutes:g}min.mcap"
    if not path.exists():
        log = _log(minutes, configs)
        angle, current = read_signals(log, [parse_selector(s) for s in SELECTORS])
        stamp = np.round(angle.time_s * 1e9).astype(np.int64) + angle.origin_ns
        payloads = encode_joint_states("ros2", stamp, angle.values, current.values)
        write_mcap(
            path,
            [
                ChannelData(
                    JOINT_STATES_TOPIC,
                    "cdr",
                    JOINT_STATE.name,
                    "ros2msg",
                    JOINT_STATE.msgdef.encode(),
                    stamp,
                    stamp,
                    payloads,
                )
            ],
        )
    return path


def _stage(name: str, path: str, queue: Any) -> None:
    from camplat_ident import _memory
    from camplat_ident.io.mcap_read import read_signals
    from camplat_ident.io.selectors import parse_selector

    _memory.return_freed_memory()  # as the command line does
    if hasattr(_memory, "ordinary_pages"):  # (older copies have no such switch)
        _memory.ordinary_pages()
    sels = [parse_selector(s) for s in SELECTORS]
    if name == "fast":  # load the compiled functions from the cache before timing
        read_signals(_log(0.1), sels)
    t0 = time.perf_counter()
    if name in ("stock", "stock-all"):
        from camplat_ident.io.mcap_read import iter_decoded, read_info

        topics = (
            ["/camplat/joint_states"]
            if name == "stock"
            else [c.topic for c in read_info(path).channels]
        )
        limit = 60_000 if name == "stock" else None
        n = 0
        for _, _, _ in iter_decoded(path, topics):
            n += 1
            if n == limit:
                break
        count = n
    elif name == "fast":
        sig = read_signals(path, sels)  # one pass: the log's facts and the columns
        count = sig[0].values.size
    elif name == "replay":
        from camplat_ident import AxisConstants, replay

        sig = read_signals(path, sels)
        count = sig[0].values.size
        t0 = time.perf_counter()  # output rows kept as analyze keeps them
        replay(sig[0].values, sig[1].values, AxisConstants(0.1, 1e-3), stride=-(-count // ROWS))
    else:  # the command itself (its setup included), as a user runs it
        from cli.main import app

        out = Path(path).with_suffix(".report")
        app(["analyze", path, "--out", str(out), "--quiet"], standalone_mode=False)
        summary = json.loads((out / "summary.json").read_text())
        count = sum(int(seg["n_samples"]) for seg in summary["segments"])
    seconds = time.perf_counter() - t0
    queue.put((seconds, count, _peak_mb()))


def _peak_mb() -> float:
    """Peak resident memory of this process (VmHWM; ru_maxrss would include the parent's)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _run(name: str, path: Path) -> tuple[float, int, float]:
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_stage, args=(name, str(path), queue))
    start = time.perf_counter()
    proc.start()
    result = queue.get()
    proc.join()
    if name == "analyze":  # wall time of the whole command, imports and compile cache included
        return (time.perf_counter() - start, result[1], result[2])
    return result  # type: ignore[no-any-return]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=3, help="runs per stage (median)")
    parser.add_argument(
        "--configs", default="2c", help="configurations, one segment each, e.g. 2c,4c"
    )
    args = parser.parse_args()
    configs = tuple(args.configs.split(","))
    t0 = time.perf_counter()
    path = _log(args.minutes, configs)
    print(
        f"log: {path.name}, {path.stat().st_size / 1e6:.0f} MB "
        f"(ready in {time.perf_counter() - t0:.1f} s)"
    )
    js_path = _joint_state_log(args.minutes, configs)
    _run("analyze", _log(0.1))  # load (or compile) every compiled function in a short run
    stages = {
        "stock (JointState log)": ("stock", js_path),
        "fast (JointState log)": ("fast", js_path),
        "fast (4-topic log)": ("fast", path),
        "replay": ("replay", path),
        "analyze (4-topic log)": ("analyze", path),
    }
    stages["stock, every message (4-topic log)"] = ("stock-all", path)
    results = {}
    for name, (stage, log) in stages.items():
        runs = [_run(stage, log) for _ in range(1 if stage == "stock-all" else args.repeats)]
        seconds = statistics.median(r[0] for r in runs)
        results[name] = (seconds, runs[0][1], max(r[2] for r in runs))
    print(f"median of {args.repeats} runs; peak: the largest of them")
    for name, (seconds, count, peak_mb) in results.items():
        unit = "samples" if name.startswith(("replay", "analyze")) else "messages"
        print(
            f"{name:24s}: {seconds:7.2f} s  {count / seconds / 1e6:7.3f} M {unit}/s  "
            f"({count} {unit}), peak {peak_mb:6.0f} MB"
        )
    stock = results["stock (JointState log)"]
    fast = results["fast (JointState log)"]
    ratio = (fast[1] / fast[0]) / (stock[1] / stock[0])
    print(f"ratio fast/stock ingest (JointState): {ratio:.0f}x")
    analyze = results["analyze (4-topic log)"]
    every = results["stock, every message (4-topic log)"]
    share = analyze[0] / every[0]
    limit = 0.15 if args.minutes <= 10 else 0.05
    print(
        f"analyze / stock decoding of the same file: {share:.3f}x (issue 32: <= {limit:g}x "
        f"{'met' if share <= limit else 'NOT met'}); analyze's peak {analyze[2]:.0f} MB "
        f"(<= 400 MB on a one-hour log: {'met' if analyze[2] <= 400 else 'NOT met'})"
    )


if __name__ == "__main__":
    main()
