"""Simulation and MCAP writing speed: a 10-minute 1 kHz log, against the stock writer.

    .venv/bin/python -m benchmarks.bench_simulate [--minutes 10] [--repeats 3]

Prints the time to simulate the closed loop and to write the four topics (2c, paper profile,
ROS 2 CDR) in bulk, samples/s, and the ratio against mcap-ros2-support's
``Writer.write_message`` (one Python call per message) timed on a slice of the same data.
"""

from __future__ import annotations

import argparse
import io
import statistics
import tempfile
import time
from pathlib import Path

from mcap_ros2.writer import Writer

from camplat_ident.io import messages as m
from camplat_ident.simulate.experiment import ExperimentOptions, load_config, run_experiment
from camplat_ident.simulate.log import write_experiment


def _stock_write(exp_slice: dict[str, list[dict[str, object]]]) -> float:
    buf = io.BytesIO()
    writer = Writer(buf)
    schemas = {
        m.JOINT_STATES_TOPIC: writer.register_msgdef(m.JOINT_STATE.name, m.JOINT_STATE.msgdef),
        m.ESTIMATES_TOPIC: writer.register_msgdef(m.ESTIMATES.name, m.ESTIMATES.msgdef),
        m.TRUTH_TOPIC: writer.register_msgdef(m.TRUTH.name, m.TRUTH.msgdef),
    }
    schemas[m.REFERENCE_TOPIC] = schemas[m.JOINT_STATES_TOPIC]
    t0 = time.perf_counter()
    n = len(exp_slice[m.JOINT_STATES_TOPIC])
    for k in range(n):
        for topic, msgs in exp_slice.items():
            writer.write_message(topic, schemas[topic], msgs[k], log_time=k, publish_time=k)
    writer.finish()
    return time.perf_counter() - t0


def _messages(exp: object, n: int) -> dict[str, list[dict[str, object]]]:
    sim = exp.segments[0].sim  # type: ignore[attr-defined]
    header = [
        {"stamp": {"sec": k // 1000, "nanosec": (k % 1000) * 1_000_000}, "frame_id": ""}
        for k in range(n)
    ]
    est = dict.fromkeys(m.ESTIMATES_FIELDS, 0.0)
    return {
        m.JOINT_STATES_TOPIC: [
            {
                "header": header[k],
                "name": ["yaw"],
                "position": [float(sim.angle_rad[k])],
                "velocity": [],
                "effort": [float(sim.current_a[k])],
            }
            for k in range(n)
        ],
        m.REFERENCE_TOPIC: [
            {
                "header": header[k],
                "name": ["yaw"],
                "position": [float(sim.reference_rad[k])],
                "velocity": [0.0],
                "effort": [],
            }
            for k in range(n)
        ],
        m.ESTIMATES_TOPIC: [{"header": header[k], **est, "resets": 0} for k in range(n)],
        m.TRUTH_TOPIC: [
            {
                "header": header[k],
                "angle": float(sim.true_angle_rad[k]),
                "velocity": 0.0,
                "disturbance_torque": 0.0,
            }
            for k in range(n)
        ],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--stock-samples", type=int, default=20_000)
    args = parser.parse_args()
    options = ExperimentOptions(duration_s=60.0 * args.minutes, seed=0)
    run_experiment([load_config("2c")], ExperimentOptions(duration_s=1.0))  # compile first
    sim_times, write_times = [], []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            exp = run_experiment([load_config("2c")], options)
            t1 = time.perf_counter()
            write_experiment(out, exp)
            t2 = time.perf_counter()
            sim_times.append(t1 - t0)
            write_times.append(t2 - t1)
        size_mb = out.stat().st_size / 1e6
    n = exp.segments[0].sim.angle_rad.size
    t_sim, t_write = statistics.median(sim_times), statistics.median(write_times)
    k = args.stock_samples
    t_stock = _stock_write(_messages(exp, k))
    bulk_rate = 4 * n / t_write
    stock_rate = 4 * k / t_stock
    print(f"log: {args.minutes:g} min at 1 kHz, {n} samples, {4 * n} messages, {size_mb:.0f} MB")
    print(f"simulate (closed loop) : {t_sim:7.2f} s  {n / t_sim / 1e6:6.2f} M samples/s")
    print(f"write (bulk, 4 topics) : {t_write:7.2f} s  {bulk_rate / 1e6:6.2f} M messages/s")
    print(
        f"total                  : {t_sim + t_write:7.2f} s  "
        f"{n / (t_sim + t_write) / 1e6:6.2f} M samples/s (median of {args.repeats})"
    )
    print(f"stock Writer.write_message: {stock_rate / 1e6:6.3f} M messages/s ({4 * k} messages)")
    print(f"ratio bulk/stock writing: {bulk_rate / stock_rate:6.0f}x")


if __name__ == "__main__":
    main()
