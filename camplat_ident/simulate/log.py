"""``camplat-ident simulate``'s log: a simulated experiment as an MCAP log in the project's
layout (see io.messages)."""

from __future__ import annotations

import json
import os

import numpy as np
from numpy.typing import NDArray

from camplat_ident import __version__, kernel
from camplat_ident.io import messages as m
from camplat_ident.io.mcap_write import ChannelData, write_mcap
from camplat_ident.simulate.experiment import (
    Experiment,
    ExperimentOptions,
    load_config,
    run_experiment,
)

METADATA_NAME = "camplat_ident"
LOG_LATENCY_NS = 200_000
"""Nominal delay of log_time after header.stamp (recording latency), 0.2 ms."""


def _concat(parts: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    return np.ascontiguousarray(np.concatenate(parts), dtype=np.float64)


def write_experiment(path: str | os.PathLike[str], exp: Experiment, encoding: str = "ros2") -> None:
    """Write the experiment's topics and the ``camplat_ident`` metadata record to ``path``."""
    if encoding not in ("ros2", "json"):
        msg = f"unknown encoding {encoding!r}; use ros2 or json"
        raise ValueError(msg)
    segs = exp.segments
    T = exp.axis.sample_time_s
    time_s = _concat([s.time_s for s in segs])
    stamp = np.round(time_s * 1e9).astype(np.int64)
    rng = np.random.default_rng(exp.options.seed + 10_000)
    delay = np.full(stamp.size, LOG_LATENCY_NS, dtype=np.int64)
    if exp.options.jitter_s > 0:
        delay += np.round(np.abs(rng.normal(0.0, exp.options.jitter_s * 1e9, stamp.size))).astype(
            np.int64
        )
    log_time = stamp + delay
    ref = _concat([s.sim.reference_rad for s in segs])
    ref_rate = _concat(
        [np.diff(np.append(s.sim.reference_rad, s.sim.reference_rad[-1])) / T for s in segs]
    )
    per_segment = [m.estimate_columns(s.sim.estimates, kernel.OUTPUT_COLUMNS) for s in segs]
    estimates = [_concat(list(cols)) for cols in zip(*per_segment, strict=True)]
    resets = np.concatenate([s.sim.estimates[:, kernel.OUT_RESETS] for s in segs]).astype(np.int64)
    payloads = {
        m.JOINT_STATES_TOPIC: (
            m.JOINT_STATE,
            m.encode_joint_states(
                encoding,
                stamp,
                _concat([s.sim.angle_rad for s in segs]),
                _concat([s.sim.current_a for s in segs]),
            ),
        ),
        m.REFERENCE_TOPIC: (m.JOINT_STATE, m.encode_reference(encoding, stamp, ref, ref_rate)),
        m.ESTIMATES_TOPIC: (m.ESTIMATES, m.encode_estimates(encoding, stamp, estimates, resets)),
        m.TRUTH_TOPIC: (
            m.TRUTH,
            m.encode_truth(
                encoding,
                stamp,
                [
                    _concat([s.sim.true_angle_rad for s in segs]),
                    _concat([s.sim.true_velocity_rad_s for s in segs]),
                    _concat([s.sim.true_disturbance_nm for s in segs]),
                ],
            ),
        ),
    }
    channels = []
    for topic, (mtype, data) in payloads.items():
        if encoding == "ros2":
            schema = mtype.msgdef.encode()
            schema_encoding, message_encoding = "ros2msg", "cdr"
        else:
            schema = json.dumps(m.JSON_SCHEMAS[mtype.name]).encode()
            schema_encoding, message_encoding = "jsonschema", "json"
        channels.append(
            ChannelData(
                topic, message_encoding, mtype.name, schema_encoding, schema, log_time, stamp, data
            )
        )
    write_mcap(
        path,
        channels,
        metadata={
            METADATA_NAME: {"truth": exp.truth_json(), "generator": f"camplat-ident {__version__}"}
        },
        profile="ros2" if encoding == "ros2" else "",
        library=f"camplat-ident {__version__}",
    )


def simulate_briefly() -> None:
    """Simulate 0.1 s of the 2c experiment and write it as a ROS 2 log to a temporary file:
    what ``camplat-ident simulate`` compiles beyond analyze (for ``camplat-ident compile``)."""
    import tempfile
    from pathlib import Path

    exp = run_experiment([load_config("2c")], ExperimentOptions(duration_s=0.1))
    with tempfile.TemporaryDirectory() as tmp:
        write_experiment(Path(tmp) / "brief.mcap", exp)
