"""The batch reference estimator alone on a long log: seconds and the memory it adds.

    .venv/bin/python -m benchmarks.bench_batch [--minutes 60] [--repeats 3] [--save FILE]
                                               [--module FILE]

Takes the aligned angle and current of bench_ingest's log (``pipeline.load_log``; the columns
are cached in benchmarks/.cache/ as .npy), then calls ``batch_estimate`` as ``analyze`` does
(the gate's saturation level from ``analysis.data_options``), each repeat in its own process
so that the memory is that call's: the peak resident memory of the process during the call
(VmHWM, reset just before it) and what it adds above the resident memory before it (the two
input columns and the compiled code), and the process's CPU time during the call besides the
wall time (the machine may be shared). ``--save`` writes the estimate of the last run to a JSON
file (every float exactly, as ``float.hex``) to compare two versions bit for bit; ``--module``
times another copy of the batch package (the ``__init__.py`` of a copy of
camplat_ident/estimation/batch/, or the single batch.py it was before) in its place. That the
streamed passes equal their whole-signal formulations (bit for bit; the spectrum within 1e-11
of scipy's) is tests/test_batch.py's test_streamed_columns_equal_the_whole_signal_filtering.
"""

from __future__ import annotations

import argparse
import contextlib
import inspect
import json
import multiprocessing as mp
import statistics
import time
from pathlib import Path
from queue import Empty
from typing import Any

import numpy as np

from benchmarks.bench_ingest import CACHE, _log


def _columns(minutes: float) -> tuple[Path, Path, float, float, bool, float]:
    """Paths of the cached angle and current, T, km, offset_cos, saturation level."""
    from camplat_ident.analysis.assess import data_options
    from camplat_ident.model import OffsetModel
    from camplat_ident.pipeline import AnalyzeOptions, load_log

    stem = CACHE / f"batch_{minutes:g}min"
    meta = stem.with_suffix(".json")
    a_path, c_path = (
        stem.with_name(stem.name + "_angle.npy"),
        stem.with_name(stem.name + "_cur.npy"),
    )
    if not meta.exists():
        opts = AnalyzeOptions()
        df = load_log(_log(minutes), opts)
        seg = df["segment"].iloc[0]
        part = df[df["segment"] == seg]
        angle = part["angle_rad"].to_numpy(np.float64)
        current = part["current_a"].to_numpy(np.float64)
        T = float(df.attrs["sample_time_s"])
        est = data_options(opts.estimator_options(), angle, T, current)
        np.save(a_path, angle)
        np.save(c_path, current)
        meta.write_text(
            json.dumps(
                {
                    "T": T,
                    "km": float(df.attrs["km"]),
                    "offset_cos": est.rls.offset_model == OffsetModel.COS,
                    "saturation": est.gate.saturation_current_a,
                }
            )
        )
    m = json.loads(meta.read_text())
    return a_path, c_path, m["T"], m["km"], m["offset_cos"], m["saturation"]


def _status_mb(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _hexed(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        return [_hexed(v) for v in x.tolist()]
    if isinstance(x, list | tuple):
        return [_hexed(v) for v in x]
    if isinstance(x, float):
        return float.hex(x)
    return x


def _use_module(path: str) -> None:
    """Import ``path`` as camplat_ident.estimation.batch (a package's ``__init__.py`` with its
    own modules beside it)."""
    import importlib.util
    import sys
    from pathlib import Path

    import camplat_ident.estimation

    name = "camplat_ident.estimation.batch"
    where = [str(Path(path).parent)] if Path(path).name == "__init__.py" else None
    spec = importlib.util.spec_from_file_location(name, path, submodule_search_locations=where)
    if spec is None or spec.loader is None:
        raise ImportError(path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    camplat_ident.estimation.batch = module


def _stage(args: tuple[str, str, float, float, bool, float, str], queue: Any) -> None:
    a_path, c_path, T, km, offset_cos, saturation, module = args
    if module:
        _use_module(module)
    from camplat_ident._memory import return_freed_memory
    from camplat_ident._parallel import second_process
    from camplat_ident.estimation.batch import BatchOptions, batch_estimate

    return_freed_memory()  # as the command line does
    angle = np.load(a_path)
    current = np.load(c_path)
    opts = BatchOptions(saturation_current_a=saturation)
    batch_estimate(angle[:20_000], current[:20_000], T, km, offset_cos, opts)  # compile cache
    with second_process() as executor:  # the second process, as analyze gives it
        # (a batch package from before the executor forked its own copy)
        given = "executor" in inspect.signature(batch_estimate).parameters
        more = {"executor": executor} if given else {}
        before = _status_mb("VmRSS")
        with contextlib.suppress(OSError):  # reset VmHWM to the current RSS (Linux >= 4.0)
            Path("/proc/self/clear_refs").write_text("5")
        t0, c0 = time.perf_counter(), time.process_time()
        est = batch_estimate(angle, current, T, km, offset_cos, opts, **more)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    peak = _status_mb("VmHWM")
    result = None
    if est is not None:
        result = {
            name: _hexed(getattr(est, name))
            for name in (
                "p",
                "cov",
                "p_ls",
                "cov_ls",
                "method",
                "cutoff_hz",
                "n_samples",
                "n_fitted",
                "relative_torque_error",
                "torque_rms_error",
                "condition_number",
                "correlation_samples",
                "regressor_rms",
                "rest_speed",
                "held_current",
                "notes",
            )
        }
    queue.put((seconds, before, peak, result, cpu))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=3, help="runs (median)")
    parser.add_argument("--save", type=Path, default=None, help="write the estimate (JSON)")
    parser.add_argument(
        "--module",
        default="",
        help="another batch package's __init__.py (or batch.py) to time in its place",
    )
    args = parser.parse_args()
    a_path, c_path, T, km, offset_cos, saturation = _columns(args.minutes)
    ctx = mp.get_context("spawn")
    runs = []
    for _ in range(args.repeats):
        queue = ctx.Queue()
        proc = ctx.Process(
            target=_stage,
            args=((str(a_path), str(c_path), T, km, offset_cos, saturation, args.module), queue),
        )
        proc.start()
        while True:
            try:
                runs.append(queue.get(timeout=1.0))
                break
            except Empty:
                if not proc.is_alive():
                    raise SystemExit("the benchmark's process failed") from None
        proc.join()
    seconds = [r[0] for r in runs]
    cpu = [r[4] for r in runs]
    print(
        f"batch_estimate, {args.minutes:g} min at {1 / T:g} Hz: "
        + ", ".join(f"{s:.2f}" for s in seconds)
        + f" s; median {statistics.median(seconds):.2f} s (CPU {statistics.median(cpu):.2f} s)"
    )
    before, peak = max(r[1] for r in runs), max(r[2] for r in runs)
    print(
        f"resident before the call {before:.0f} MB, peak during it {peak:.0f} MB "
        f"(+{peak - before:.0f} MB)"
    )
    if args.save is not None:
        args.save.write_text(json.dumps(runs[-1][3], indent=1))


if __name__ == "__main__":
    main()
