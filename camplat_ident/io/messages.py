"""Message types of the project's log layout and their bulk encoders (ROS 2 CDR and JSON).

Topics written by ``camplat-ident simulate`` (and read by ``analyze`` by default):

``/camplat/joint_states`` (sensor_msgs/msg/JointState)
    name ["yaw"], position = measured angle (rad), effort = measured motor current (A),
    header.stamp = sample time. Many drivers put the current in ``effort``.
``/camplat/reference`` (sensor_msgs/msg/JointState)
    position = phi_ref (rad), velocity = phi_ref_dot (rad/s).
``/camplat/estimates`` (camplat_msgs/msg/Estimates, definition below)
    the online estimator after each sample.
``/camplat/truth`` (camplat_msgs/msg/Truth)
    true angle (rad), velocity (rad/s) and disturbance torque (N m) of the simulated plant.

CDR payloads are made in bulk: the mcap-ros2-support serializer encodes one template message
with sentinel values, the byte offsets of the sentinels give the layout, and numpy fills in all
messages at once. JSON payloads follow the same field names (``header.stamp.sec`` etc.).
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camplat_ident.errors import CamplatError

JOINT_STATES_TOPIC = "/camplat/joint_states"
REFERENCE_TOPIC = "/camplat/reference"
ESTIMATES_TOPIC = "/camplat/estimates"
TRUTH_TOPIC = "/camplat/truth"
JOINT_NAME = "yaw"

_SEPARATOR = "=" * 80
_TIME = "int32 sec\nuint32 nanosec\n"
_HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
_DEPENDENCIES = (
    f"{_SEPARATOR}\nMSG: std_msgs/Header\n{_HEADER}"
    f"{_SEPARATOR}\nMSG: builtin_interfaces/Time\n{_TIME}"
)

JOINT_STATE_MSGDEF = (
    "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
    f"float64[] effort\n{_DEPENDENCIES}"
)
ESTIMATES_FIELDS = (
    "j_hat",
    "d_hat",
    "tau_c_hat",
    "tau_u_hat",
    "tau_d_hat",
    "k1",
    "k2",
    "trace_p",
    "phi_dot_hat",
    "tau_v_hat",
)
ESTIMATES_MSGDEF = (
    "# camplat-ident online estimator after one sample (SI units; a linear axis uses m, N, kg)\n"
    "std_msgs/Header header\n"
    "float64 j_hat      # inertia estimate, kg m^2\n"
    "float64 d_hat      # viscous friction estimate, N m s/rad\n"
    "float64 tau_c_hat  # Coulomb friction estimate, N m\n"
    "float64 tau_u_hat  # unbalance/offset torque estimate, N m\n"
    "float64 tau_d_hat  # Kalman disturbance torque estimate, N m\n"
    "float64 k1         # position gain, A/rad\n"
    "float64 k2         # velocity gain, A s/rad\n"
    "float64 trace_p    # trace of the RLS covariance\n"
    "float64 phi_dot_hat  # Kalman velocity estimate, rad/s\n"
    "float64 tau_v_hat  # sin(phi) offset torque estimate, N m (0 unless the offset model is "
    "harmonic)\n"
    "uint32 resets      # covariance resets so far\n"
    f"{_DEPENDENCIES}"
)
TRUTH_FIELDS = ("angle", "velocity", "disturbance_torque")
TRUTH_MSGDEF = (
    "# camplat-ident simulator ground truth\n"
    "std_msgs/Header header\n"
    "float64 angle               # rad\n"
    "float64 velocity            # rad/s\n"
    "float64 disturbance_torque  # friction + offset + ripple, N m, as (5) subtracts it\n"
    f"{_DEPENDENCIES}"
)


ESTIMATES_SOURCE = {
    "j_hat": "J_hat",
    "d_hat": "d_hat",
    "tau_c_hat": "tau_c_hat",
    "tau_u_hat": "tau_u_hat",
    "tau_d_hat": "tau_d_hat",
    "k1": "k1",
    "k2": "k2",
    "trace_p": "trace_P",
    "phi_dot_hat": "phi_dot_hat",
    "tau_v_hat": "tau_v_hat",
}
"""The estimator's output column (camplat_ident.kernel.OUTPUT_COLUMNS) of each Estimates field."""


def estimate_columns(
    outputs: NDArray[np.float64], columns: Sequence[str]
) -> list[NDArray[np.float64]]:
    """The Estimates message fields (ESTIMATES_FIELDS order) from estimator output rows whose
    columns are named ``columns`` (the kernel's OUTPUT_COLUMNS, ReplayResult.columns)."""
    return [
        np.ascontiguousarray(outputs[:, columns.index(ESTIMATES_SOURCE[name])])
        for name in ESTIMATES_FIELDS
    ]


@dataclass(frozen=True)
class MessageType:
    """A message type: its name and ROS 2 definition."""

    name: str
    msgdef: str


JOINT_STATE = MessageType("sensor_msgs/msg/JointState", JOINT_STATE_MSGDEF)
ESTIMATES = MessageType("camplat_msgs/msg/Estimates", ESTIMATES_MSGDEF)
TRUTH = MessageType("camplat_msgs/msg/Truth", TRUTH_MSGDEF)


@dataclass(frozen=True)
class Payloads:
    """Encoded messages of one channel: message i is data[offsets[i]:offsets[i+1]]."""

    data: NDArray[np.uint8]
    offsets: NDArray[np.int64]

    @property
    def count(self) -> int:
        """Number of messages."""
        return int(self.offsets.size - 1)


def _stamp_parts(stamp_ns: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    sec, nanosec = np.divmod(stamp_ns, 1_000_000_000)
    return sec, nanosec


# --------------------------------------------------------------------------------------------
# ROS 2 CDR
# --------------------------------------------------------------------------------------------

_SEC_SENTINEL = 0x5EC0_1234
_NSEC_SENTINEL = 0x0A5E_C567
_UINT_SENTINEL = 0x7E5E_7001


def _float_sentinel(i: int) -> float:
    return float(
        np.frombuffer(struct.pack("<Q", 0x7FF4_CA3F_0000_0000 + 0x1_0001 * (i + 1)), "<f8")[0]
    )


def _encode_one_ros2(mtype: MessageType, message: dict[str, Any]) -> bytes:
    """Encode one message with mcap-ros2-support (the serializer of record)."""
    from mcap.reader import make_reader
    from mcap_ros2.writer import Writer

    buf = io.BytesIO()
    writer = Writer(buf)
    schema = writer.register_msgdef(mtype.name, mtype.msgdef)
    writer.write_message("/template", schema, message, log_time=0, publish_time=0)
    writer.finish()  # type: ignore[no-untyped-call]
    buf.seek(0)
    for _, _, msg in make_reader(buf).iter_messages():
        return bytes(msg.data)
    msg_text = "template message was not written"  # pragma: no cover - library contract
    raise CamplatError(msg_text)


def _find_once(template: bytes, pattern: bytes, what: str) -> int:
    at = template.find(pattern)
    if at < 0 or template.find(pattern, at + 1) >= 0:
        msg = f"cannot locate {what} in the CDR template"  # pragma: no cover - layout contract
        raise CamplatError(msg)
    return at


class _CdrLayout:
    """Where the numeric fields of a fixed-size CDR message lie, found from sentinels."""

    def __init__(self, mtype: MessageType, build: Any, n_float: int, n_uint: int) -> None:
        floats = [_float_sentinel(i) for i in range(n_float)]
        uints = [_UINT_SENTINEL + i for i in range(n_uint)]
        template = _encode_one_ros2(mtype, build(_SEC_SENTINEL, _NSEC_SENTINEL, floats, uints))
        self.template = np.frombuffer(template, dtype=np.uint8)
        self.sec_at = _find_once(template, struct.pack("<i", _SEC_SENTINEL), "header.stamp.sec")
        self.nsec_at = _find_once(template, struct.pack("<I", _NSEC_SENTINEL), "stamp.nanosec")
        self.float_at = [
            _find_once(template, struct.pack("<d", v), f"float field {i}")
            for i, v in enumerate(floats)
        ]
        self.uint_at = [
            _find_once(template, struct.pack("<I", v), f"uint field {i}")
            for i, v in enumerate(uints)
        ]

    def fill(
        self,
        stamp_ns: NDArray[np.int64],
        floats: list[NDArray[np.float64]],
        uints: list[NDArray[np.int64]] | None = None,
    ) -> Payloads:
        n = stamp_ns.size
        size = self.template.size
        out = np.empty((n, size), dtype=np.uint8)
        out[:] = self.template
        sec, nanosec = _stamp_parts(stamp_ns)
        out[:, self.sec_at : self.sec_at + 4] = sec.astype("<i4").view(np.uint8).reshape(n, 4)
        out[:, self.nsec_at : self.nsec_at + 4] = nanosec.astype("<u4").view(np.uint8).reshape(n, 4)
        for at, column in zip(self.float_at, floats, strict=True):
            out[:, at : at + 8] = np.ascontiguousarray(column, "<f8").view(np.uint8).reshape(n, 8)
        for at, counts in zip(self.uint_at, uints or [], strict=True):
            out[:, at : at + 4] = np.ascontiguousarray(counts, "<u4").view(np.uint8).reshape(n, 4)
        return Payloads(out.reshape(-1), np.arange(n + 1, dtype=np.int64) * size)


def _header(sec: int, nanosec: int) -> dict[str, Any]:
    return {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": ""}


def _joint_state_position_effort(sec: int, ns: int, f: list[float], _: list[int]) -> dict[str, Any]:
    return {
        "header": _header(sec, ns),
        "name": [JOINT_NAME],
        "position": [f[0]],
        "velocity": [],
        "effort": [f[1]],
    }


def _joint_state_position_velocity(
    sec: int, ns: int, f: list[float], _: list[int]
) -> dict[str, Any]:
    return {
        "header": _header(sec, ns),
        "name": [JOINT_NAME],
        "position": [f[0]],
        "velocity": [f[1]],
        "effort": [],
    }


def _estimates(sec: int, ns: int, f: list[float], u: list[int]) -> dict[str, Any]:
    message: dict[str, Any] = {"header": _header(sec, ns)}
    message.update(dict(zip(ESTIMATES_FIELDS, f, strict=True)))
    message["resets"] = u[0]
    return message


def _truth(sec: int, ns: int, f: list[float], _: list[int]) -> dict[str, Any]:
    message: dict[str, Any] = {"header": _header(sec, ns)}
    message.update(dict(zip(TRUTH_FIELDS, f, strict=True)))
    return message


_LAYOUTS: dict[str, _CdrLayout] = {}


def _layout(key: str) -> _CdrLayout:
    if key not in _LAYOUTS:
        spec = {
            "joint_states": (JOINT_STATE, _joint_state_position_effort, 2, 0),
            "reference": (JOINT_STATE, _joint_state_position_velocity, 2, 0),
            "estimates": (ESTIMATES, _estimates, len(ESTIMATES_FIELDS), 1),
            "truth": (TRUTH, _truth, len(TRUTH_FIELDS), 0),
        }[key]
        _LAYOUTS[key] = _CdrLayout(*spec)
    return _LAYOUTS[key]


# --------------------------------------------------------------------------------------------
# JSON
# --------------------------------------------------------------------------------------------


def _json_payloads(texts: list[str]) -> Payloads:
    encoded = [t.encode() for t in texts]
    lengths = np.fromiter((len(b) for b in encoded), dtype=np.int64, count=len(encoded))
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    return Payloads(np.frombuffer(b"".join(encoded), dtype=np.uint8), offsets)


def _json_header(sec: int, nanosec: int) -> str:
    return f'"header":{{"stamp":{{"sec":{sec},"nanosec":{nanosec}}},"frame_id":""}}'


def _floats_json(values: NDArray[np.float64]) -> list[str]:
    # repr of a Python float round-trips exactly; json has no nan/inf
    return [json.dumps(v) for v in values.tolist()]


def _joint_state_json(
    stamp_ns: NDArray[np.int64], a: NDArray[np.float64], b: NDArray[np.float64], second: str
) -> Payloads:
    sec, ns = _stamp_parts(stamp_ns)
    first_s, second_s = _floats_json(a), _floats_json(b)
    name = json.dumps([JOINT_NAME])
    if second == "effort":
        tail = [f'"velocity":[],"effort":[{v}]' for v in second_s]
    else:
        tail = [f'"velocity":[{v}],"effort":[]' for v in second_s]
    texts = [
        f'{{{_json_header(s, n)},"name":{name},"position":[{p}],{t}}}'
        for s, n, p, t in zip(sec.tolist(), ns.tolist(), first_s, tail, strict=True)
    ]
    return _json_payloads(texts)


def _flat_json(
    stamp_ns: NDArray[np.int64], fields: tuple[str, ...], columns: list[NDArray[Any]]
) -> Payloads:
    sec, ns = _stamp_parts(stamp_ns)
    as_text = [[json.dumps(v) for v in np.asarray(c).tolist()] for c in columns]
    texts = []
    for k, (s, n) in enumerate(zip(sec.tolist(), ns.tolist(), strict=True)):
        body = ",".join(f'"{f}":{col[k]}' for f, col in zip(fields, as_text, strict=True))
        texts.append(f"{{{_json_header(s, n)},{body}}}")
    return _json_payloads(texts)


def _json_schema(title: str, properties: dict[str, Any]) -> dict[str, Any]:
    header = {
        "type": "object",
        "properties": {
            "stamp": {
                "type": "object",
                "properties": {"sec": {"type": "integer"}, "nanosec": {"type": "integer"}},
            },
            "frame_id": {"type": "string"},
        },
    }
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": {"header": header, **properties},
    }


def _number_array() -> dict[str, Any]:
    return {"type": "array", "items": {"type": "number"}}


JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    JOINT_STATE.name: _json_schema(
        JOINT_STATE.name,
        {
            "name": {"type": "array", "items": {"type": "string"}},
            "position": _number_array(),
            "velocity": _number_array(),
            "effort": _number_array(),
        },
    ),
    ESTIMATES.name: _json_schema(
        ESTIMATES.name,
        {**{f: {"type": "number"} for f in ESTIMATES_FIELDS}, "resets": {"type": "integer"}},
    ),
    TRUTH.name: _json_schema(TRUTH.name, {f: {"type": "number"} for f in TRUTH_FIELDS}),
}


# --------------------------------------------------------------------------------------------
# public encoders
# --------------------------------------------------------------------------------------------


def encode_joint_states(
    encoding: str,
    stamp_ns: NDArray[np.int64],
    angle_rad: NDArray[np.float64],
    current_a: NDArray[np.float64],
) -> Payloads:
    """/camplat/joint_states payloads: position = angle, effort = current."""
    if encoding == "ros2":
        return _layout("joint_states").fill(stamp_ns, [angle_rad, current_a])
    return _joint_state_json(stamp_ns, angle_rad, current_a, "effort")


def encode_reference(
    encoding: str,
    stamp_ns: NDArray[np.int64],
    ref_rad: NDArray[np.float64],
    ref_rate_rad_s: NDArray[np.float64],
) -> Payloads:
    """/camplat/reference payloads: position = phi_ref, velocity = phi_ref_dot."""
    if encoding == "ros2":
        return _layout("reference").fill(stamp_ns, [ref_rad, ref_rate_rad_s])
    return _joint_state_json(stamp_ns, ref_rad, ref_rate_rad_s, "velocity")


def encode_estimates(
    encoding: str,
    stamp_ns: NDArray[np.int64],
    columns: list[NDArray[np.float64]],
    resets: NDArray[np.int64],
) -> Payloads:
    """/camplat/estimates payloads; ``columns`` in the order of ESTIMATES_FIELDS."""
    if encoding == "ros2":
        return _layout("estimates").fill(stamp_ns, columns, [resets])
    return _flat_json(stamp_ns, (*ESTIMATES_FIELDS, "resets"), [*columns, resets])


def encode_truth(
    encoding: str, stamp_ns: NDArray[np.int64], columns: list[NDArray[np.float64]]
) -> Payloads:
    """/camplat/truth payloads; ``columns`` in the order of TRUTH_FIELDS."""
    if encoding == "ros2":
        return _layout("truth").fill(stamp_ns, columns)
    return _flat_json(stamp_ns, TRUTH_FIELDS, columns)
