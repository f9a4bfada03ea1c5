"""The experiment design's cost: excite's search for a 60 s experiment, in one process.

    .venv/bin/python -m benchmarks.bench_design [--duration 60] [--repeats 3]

Designs the experiment for the paper's 2c axis (0-25 deg, 1 rad/s, 1 A, 1 kHz) and prints
the median wall time of the whole design (the search, the closed-loop checks and the
prediction), of its search alone, and their ratio against one closed-loop simulation of the
same experiment (the unit the design's cost is counted in: it simulates the closed loop at
least once and evaluates the criterion a few thousand times).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from collections.abc import Callable

from camplat_ident.design.excite import (
    DesignOptions,
    DesignPlant,
    ExcitationLimits,
    SensorNoise,
    design_experiment,
    design_motion,
    predict,
)
from camplat_ident.model import PlantParams


def _median_seconds(fn: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    plant = DesignPlant(PlantParams(2e-3, 1e-2, 1e-2, -1e-2), 0.1)
    limits = ExcitationLimits(0.0, math.radians(25), 1.0, 1.0, args.duration, 1000.0)
    noise = SensorNoise(0.1 * 0.003, 2 * math.pi / 2**16)
    options = DesignOptions()
    design = design_experiment(plant, limits, noise, options)  # compiles, warms caches
    one_sim = _median_seconds(lambda: predict(design.motion, plant, limits, noise, options), 3)
    search = _median_seconds(lambda: design_motion(plant, limits, noise, options), args.repeats)
    whole = _median_seconds(lambda: design_experiment(plant, limits, noise, options), args.repeats)
    print(f"{args.duration:g} s experiment at 1 kHz, median of {args.repeats}:")
    print(f"  whole design        {whole:7.2f} s  ({whole / one_sim:5.1f} x one closed loop)")
    print(f"  search alone        {search:7.2f} s  ({search / one_sim:5.1f} x one closed loop)")
    print(f"  one closed loop     {one_sim:7.2f} s")


if __name__ == "__main__":
    main()
