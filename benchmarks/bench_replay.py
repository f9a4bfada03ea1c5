"""Replay speed: the compiled kernel against a plain numpy per-sample loop, in one process.

    .venv/bin/python -m benchmarks.bench_replay [--samples 1000000] [--repeats 5]

Builds a closed-loop log of the paper's 2c experiment (1 kHz), replays it through the full
pipeline (input filter, gate, RLS, covariance modification, resetting, projection, Kalman,
gains) and prints samples/s (median of the repeats) and the ratio against the numpy loop of
benchmarks/numpy_pipeline.py (the reference written from the paper's equations, without the
kernel's divergence detector) timed on a slice of the same log.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from benchmarks.numpy_pipeline import Settings, numpy_replay
from camplat_ident import AxisConstants, EstimatorOptions, replay
from camplat_ident.simulation.closed_loop import (
    BUILTIN_CONFIGS,
    BUILTIN_KM_NM_PER_A,
    paper_reference,
    simulate_closed_loop,
)


def _median_seconds(fn: object, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--numpy-samples", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()

    axis = AxisConstants(km_nm_per_a=BUILTIN_KM_NM_PER_A, sample_time_s=1e-3)
    sim = simulate_closed_loop(
        BUILTIN_CONFIGS["2c"], axis, paper_reference(args.samples * 1e-3, 1e-3), seed=0
    )
    angle, current = sim.angle_rad, sim.current_a
    opts = EstimatorOptions()
    replay(angle[:1000], current[:1000], axis, opts)  # compile (or load the cache) first

    t_kernel = _median_seconds(lambda: replay(angle, current, axis, opts), args.repeats)
    m = args.numpy_samples
    settings = Settings.from_options(axis, opts)
    t_numpy = _median_seconds(
        lambda: numpy_replay(angle[:m], current[:m], settings), max(1, args.repeats // 2)
    )
    result = replay(angle, current, axis, opts)
    kernel_rate = angle.size / t_kernel
    numpy_rate = m / t_numpy
    print(
        f"log: {angle.size} samples (2c, 1 kHz); {result.counters.n_updates} RLS updates, "
        f"{result.counters.n_resets} resets, projection on"
    )
    print(
        f"kernel replay : {t_kernel:8.3f} s  {kernel_rate / 1e6:8.2f} M samples/s "
        f"(median of {args.repeats})"
    )
    print(f"numpy loop    : {t_numpy:8.3f} s  {numpy_rate / 1e6:8.4f} M samples/s ({m} samples)")
    print(f"ratio kernel/numpy: {kernel_rate / numpy_rate:8.0f}x")
    print(f"final estimate (J, d, tau_c, tau_u): {np.array2string(result.final, precision=5)}")


if __name__ == "__main__":
    main()
