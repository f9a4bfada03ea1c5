"""Test helper: logs in layouts other than the simulator's, written with stock writers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer as Ros2Writer

from camplat_ident.simulate.experiment import (
    Experiment,
    ExperimentOptions,
    load_config,
    run_experiment,
)

FLOAT64 = "float64 data\n"
DYNAMIC = (
    "string[] joint_names\ncontrol_msgs/InterfaceValue[] interface_values\n"
    + "=" * 80
    + "\nMSG: control_msgs/InterfaceValue\nstring[] interface_names\nfloat64[] values\n"
)
HEADERLESS_JS = "string[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"


def experiment(seconds: float = 6.0, seed: int = 0, config: str = "2c") -> Experiment:
    return run_experiment([load_config(config)], ExperimentOptions(duration_s=seconds, seed=seed))


def float64_topics(
    path: Path,
    exp: Experiment,
    current_every: int = 1,
    angle_scale: float = 1.0,
    current_scale: float = 1.0,
    angle_topic: str = "/encoder/angle",
    metadata: dict[str, dict[str, str]] | None = None,
) -> None:
    """Angle and current on separate std_msgs/Float64 topics (no header: publish_time)."""
    sim = exp.segments[0].sim
    with path.open("wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("std_msgs/msg/Float64", FLOAT64)
        for k in range(sim.angle_rad.size):
            t = round(sim.time_s[k] * 1e9) + 1_000_000_000
            w.write_message(
                angle_topic,
                schema,
                {"data": float(sim.angle_rad[k]) * angle_scale},
                log_time=t + 300_000,
                publish_time=t,
            )
            if k % current_every == 0:
                w.write_message(
                    "/motor/current",
                    schema,
                    {"data": float(sim.current_a[k]) * current_scale},
                    log_time=t + 300_000,
                    publish_time=t,
                )
        for name, data in (metadata or {}).items():
            w._writer.add_metadata(name, data)
        w.finish()


def two_joint_states(
    path: Path,
    exp: Experiment,
    pitch: tuple[np.ndarray, np.ndarray] | None = None,
    topic: str = "/platform/joint_states",
) -> None:
    """A JointState with two joints ("pitch" first) and a header stamp: yaw is the
    experiment's angle and current, pitch (position, effort) still at 0.1 rad and 0 unless
    given."""
    from camplat_ident.io.messages import JOINT_STATE

    sim = exp.segments[0].sim
    n = sim.angle_rad.size
    pitch_angle, pitch_effort = pitch or (np.full(n, 0.1), np.zeros(n))
    with path.open("wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef(JOINT_STATE.name, JOINT_STATE.msgdef)
        for k in range(n):
            t = round(sim.time_s[k] * 1e9)
            w.write_message(
                topic,
                schema,
                {
                    "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": ""},
                    "name": ["pitch", "yaw"],
                    "position": [float(pitch_angle[k]), float(sim.angle_rad[k])],
                    "velocity": [],
                    "effort": [float(pitch_effort[k]), float(sim.current_a[k])],
                },
                log_time=t,
                publish_time=t,
            )
        w.finish()


def dynamic_joint_states(path: Path, exp: Experiment) -> None:
    """control_msgs/msg/DynamicJointState with position and effort interfaces."""
    sim = exp.segments[0].sim
    with path.open("wb") as f:
        w = Ros2Writer(f)
        schema = w.register_msgdef("control_msgs/msg/DynamicJointState", DYNAMIC)
        for k in range(sim.angle_rad.size):
            t = round(sim.time_s[k] * 1e9) + 5
            w.write_message(
                "/dynamic_joint_states",
                schema,
                {
                    "joint_names": ["yaw"],
                    "interface_values": [
                        {
                            "interface_names": ["position", "effort"],
                            "values": [float(sim.angle_rad[k]), float(sim.current_a[k])],
                        }
                    ],
                },
                log_time=t,
                publish_time=t,
            )
        w.finish()


def json_topics(path: Path, exp: Experiment, topic: str = "/motor/state") -> None:
    """One JSON topic with angle and current fields and a header stamp."""
    sim = exp.segments[0].sim
    with path.open("wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("Motor", "jsonschema", json.dumps({"type": "object"}).encode())
        cid = w.register_channel(topic, "json", sid)
        for k in range(sim.angle_rad.size):
            t = round(sim.time_s[k] * 1e9)
            msg: dict[str, Any] = {
                "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}},
                "angle": float(sim.angle_rad[k]),
                "current": float(sim.current_a[k]),
            }
            w.add_message(cid, t, json.dumps(msg).encode(), t)
        w.finish()


def protobuf_topics(path: Path, exp: Experiment) -> None:
    """A protobuf message with numeric fields, built from a descriptor at run time."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
    from mcap_protobuf.writer import Writer as ProtoWriter

    fdp = descriptor_pb2.FileDescriptorProto(name="motor.proto", package="test")
    msg = fdp.message_type.add(name="MotorSample")
    for number, name in enumerate(("angle", "current"), start=1):
        msg.field.add(
            name=name,
            number=number,
            type=descriptor_pb2.FieldDescriptorProto.TYPE_DOUBLE,
            label=descriptor_pb2.FieldDescriptorProto.LABEL_OPTIONAL,
        )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("test.MotorSample"))
    sim = exp.segments[0].sim
    with path.open("wb") as f:
        w = ProtoWriter(f)
        for k in range(sim.angle_rad.size):
            t = round(sim.time_s[k] * 1e9)
            w.write_message(
                "/motor/pb",
                cls(angle=float(sim.angle_rad[k]), current=float(sim.current_a[k])),
                log_time=t,
                publish_time=t,
            )
        w.finish()


def truth_errors(estimate: dict[str, float], exp: Experiment) -> np.ndarray:
    truth = exp.segments[0].config.plant.params.as_array()
    est = np.array([estimate[k] for k in ("J", "d", "tau_c", "tau_u")])
    return np.abs(est / truth - 1)


def protobuf_joint_states(path: Path, exp: Experiment) -> None:
    """A protobuf JointStates-like message: repeated name, position, effort, and a timestamp."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
    from mcap_protobuf.writer import Writer as ProtoWriter

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(
        name="joints.proto", package="test", dependency=["google/protobuf/timestamp.proto"]
    )
    msg = fdp.message_type.add(name="JointStates")
    msg.field.add(
        name="timestamp",
        number=1,
        type=F.TYPE_MESSAGE,
        label=F.LABEL_OPTIONAL,
        type_name=".google.protobuf.Timestamp",
    )
    msg.field.add(name="name", number=2, type=F.TYPE_STRING, label=F.LABEL_REPEATED)
    msg.field.add(name="position", number=3, type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    msg.field.add(name="effort", number=4, type=F.TYPE_DOUBLE, label=F.LABEL_REPEATED)
    pool = descriptor_pool.DescriptorPool()
    pool.AddSerializedFile(timestamp_pb2.DESCRIPTOR.serialized_pb)
    pool.Add(fdp)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName("test.JointStates"))
    sim = exp.segments[0].sim
    with path.open("wb") as f:
        w = ProtoWriter(f)
        for k in range(sim.angle_rad.size):
            t = round(sim.time_s[k] * 1e9)
            m = cls(
                name=["pitch", "yaw"],
                position=[0.0, float(sim.angle_rad[k])],
                effort=[0.0, float(sim.current_a[k])],
            )
            m.timestamp.seconds, m.timestamp.nanos = t // 10**9, t % 10**9
            w.write_message("/joints_pb", m, log_time=t + 777_000, publish_time=t + 777_000)
        w.finish()


def joint_state_log(
    path: Path,
    time_s: np.ndarray,
    angle: np.ndarray,
    current: np.ndarray,
    *,
    topic: str = "/js",
    metadata: dict[str, dict[str, str]] | None = None,
    chunk_bytes: int = 1 << 20,
    log_time_ns: np.ndarray | None = None,
    stamp_ns: np.ndarray | None = None,
) -> None:
    """A one-topic JointState log (position = angle, effort = current) by the bulk writer;
    header stamps ``stamp_ns`` if given (exact), else ``time_s`` rounded to ns."""
    from camplat_ident.io.mcap_write import ChannelData, write_mcap
    from camplat_ident.io.messages import JOINT_STATE, encode_joint_states

    stamp = np.round(time_s * 1e9).astype(np.int64) if stamp_ns is None else stamp_ns
    log_time = stamp if log_time_ns is None else log_time_ns
    payloads = encode_joint_states("ros2", stamp, angle, current)
    channel = ChannelData(
        topic,
        "cdr",
        JOINT_STATE.name,
        "ros2msg",
        JOINT_STATE.msgdef.encode(),
        log_time,
        stamp,
        payloads,
    )
    write_mcap(path, [channel], metadata=metadata, chunk_bytes=chunk_bytes)
