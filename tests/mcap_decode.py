"""Test helper: decode a log with the stock mcap readers (the oracle for our bulk writer)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def _get(msg: Any, name: str) -> Any:
    return msg[name] if isinstance(msg, dict) else getattr(msg, name)


def decode_topics(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per topic: stamp_ns, log_time_ns and the numeric fields, decoded message by message."""
    out: dict[str, dict[str, list[Any]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        ros2 = DecoderFactory()
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding == "json":
                decoded = json.loads(message.data)
            else:
                decoder = ros2.decoder_for(channel.message_encoding, schema)
                assert decoder is not None
                decoded = decoder(message.data)
            cols = out.setdefault(channel.topic, {})
            stamp = _get(_get(decoded, "header"), "stamp")
            cols.setdefault("stamp_ns", []).append(
                _get(stamp, "sec") * 1_000_000_000 + _get(stamp, "nanosec")
            )
            cols.setdefault("log_time_ns", []).append(message.log_time)
            fields = (
                ["position", "velocity", "effort"]
                if "joint_states" in channel.topic or "reference" in channel.topic
                else [
                    k
                    for k in (decoded.keys() if isinstance(decoded, dict) else decoded.__slots__)
                    if k != "header"
                ]
            )
            for name in fields:
                value = _get(decoded, name)
                if isinstance(value, list):
                    value = value[0] if value else np.nan
                cols.setdefault(name, []).append(value)
    return {t: {k: np.asarray(v) for k, v in cols.items()} for t, cols in out.items()}


def truth_metadata(path: Path) -> dict[str, Any]:
    with path.open("rb") as f:
        for record in make_reader(f).iter_metadata():
            if record.name == "camplat_ident":
                return dict(json.loads(record.metadata["truth"]))
    raise AssertionError("no camplat_ident metadata")
