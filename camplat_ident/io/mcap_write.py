"""Writing MCAP logs in bulk, atomically.

The mcap library's ``Writer.add_message`` costs a few microseconds of Python per message (about
0.3 M messages/s here), which dominates a long 1 kHz log with four topics. This writer takes
whole channels as numpy arrays, lays out the Message records and per-chunk MessageIndex records
of each chunk with numpy, and uses the mcap library's record classes for every other record
(Header, Schema, Channel, Chunk, ChunkIndex, Metadata, Statistics, SummaryOffset, Footer), so
the file follows the library's own encoding. Chunks are zstd-compressed with CRCs.

The file is written to a temporary name beside the target and renamed into place at the end, so
a failed run never leaves a partial log and never destroys an existing one.
"""

from __future__ import annotations

import itertools
import os
import struct
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.errors import CamplatError
from camplat_ident.io.crc import crc32
from camplat_ident.io.messages import Payloads

MCAP_MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
# a Message record before its payload: opcode u8, record length u64, channel id u16,
# sequence u32, log time u64, publish time u64 (written by _fill_records)
_MESSAGE_HEADER_BYTES = 1 + 8 + 2 + 4 + 8 + 8
_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])


class WriteError(CamplatError):
    """A log could not be written."""


@dataclass(frozen=True)
class ChannelData:
    """One channel of a log, all messages at once.

    Attributes
    ----------
    topic, message_encoding : str
        e.g. "/camplat/joint_states", "cdr" (or "json").
    schema_name, schema_encoding : str
        e.g. "sensor_msgs/msg/JointState", "ros2msg" (or "jsonschema").
    schema_data : bytes
    log_time_ns, publish_time_ns : (n,) int64
        Nanoseconds; messages are written in log_time order across channels.
    payloads : Payloads
    metadata : dict
        Channel metadata.
    """

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    log_time_ns: NDArray[np.int64]
    publish_time_ns: NDArray[np.int64]
    payloads: Payloads
    metadata: dict[str, str] = field(default_factory=dict)


def _record(rec: McapRecord) -> bytes:
    builder = RecordBuilder()
    rec.write(builder)
    return bytes(builder.end())  # type: ignore[no-untyped-call]


@jit
def _put_le(out: NDArray[np.uint8], pos: int, value: int, width: int) -> None:
    for i in range(width):
        out[pos + i] = (value >> (8 * i)) & 0xFF


@jit
def _fill_records(
    out: NDArray[np.uint8],
    order: NDArray[np.int64],
    channel: NDArray[np.int64],
    sequence: NDArray[np.int64],
    log_time: NDArray[np.int64],
    publish_time: NDArray[np.int64],
    starts: NDArray[np.int64],
    lengths: NDArray[np.int64],
    datas: tuple[NDArray[np.uint8], ...],
    rec_start: NDArray[np.int64],
) -> int:
    """Message records of messages ``order`` (in that order) into ``out``; each record's
    offset into rec_start. Payload i is datas[channel[i]][starts[i]:starts[i]+lengths[i]].
    Returns the number of bytes written."""
    # np.int64, not literals: _put_le compiles once, not once per width
    two: int = np.int64(2)  # type: ignore[assignment]
    four: int = np.int64(4)  # type: ignore[assignment]
    eight: int = np.int64(8)  # type: ignore[assignment]
    pos = 0
    for j in range(order.shape[0]):
        i = order[j]
        n = lengths[i]
        rec_start[j] = pos
        out[pos] = 0x05  # Message opcode
        _put_le(out, pos + 1, 22 + n, eight)
        _put_le(out, pos + 9, channel[i], two)
        _put_le(out, pos + 11, sequence[i], four)
        _put_le(out, pos + 15, log_time[i], eight)
        _put_le(out, pos + 23, publish_time[i], eight)
        src = datas[channel[i]]
        s = starts[i]
        body = pos + _MESSAGE_HEADER_BYTES
        for k in range(n):
            out[body + k] = src[s + k]
        pos = body + n
    return pos


def _read_only(data: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """A contiguous read-only view: the compiled filler takes one tuple type whatever the
    payload arrays' flags (a tuple mixing writable and read-only arrays does not compile)."""
    view = np.ascontiguousarray(data, dtype=np.uint8).view()
    view.setflags(write=False)
    return view


def _message_index(
    channel_id: int, log_time: NDArray[np.int64], offsets: NDArray[np.int64]
) -> bytes:
    entries = np.empty(log_time.size, dtype=_INDEX_ENTRY)
    entries["log_time"] = log_time
    entries["offset"] = offsets
    body = entries.tobytes()
    return (
        struct.pack("<BQHI", int(Opcode.MESSAGE_INDEX), 2 + 4 + len(body), channel_id, len(body))
        + body
    )


def _write_stream(
    out: BinaryIO,
    channels: Sequence[ChannelData],
    metadata: dict[str, dict[str, str]],
    profile: str,
    library: str,
    chunk_bytes: int,
) -> None:
    pos = 0

    def put(data: bytes) -> int:
        nonlocal pos
        start = pos
        out.write(data)
        pos += len(data)
        return start

    put(MCAP_MAGIC)
    put(_record(Header(profile=profile, library=library)))
    schemas: list[Schema] = []
    channel_records: list[Channel] = []
    schema_ids: dict[tuple[str, str, bytes], int] = {}
    for ch in channels:
        key = (ch.schema_name, ch.schema_encoding, ch.schema_data)
        if key not in schema_ids:
            schema_ids[key] = len(schema_ids) + 1
            schemas.append(
                Schema(
                    id=schema_ids[key],
                    name=ch.schema_name,
                    encoding=ch.schema_encoding,
                    data=ch.schema_data,
                )
            )
        channel_records.append(
            Channel(
                id=len(channel_records),
                topic=ch.topic,
                message_encoding=ch.message_encoding,
                schema_id=schema_ids[key],
                metadata=dict(ch.metadata),
            )
        )
    for header_rec in (*schemas, *channel_records):
        put(_record(header_rec))
    # metadata before the messages: a log cut short by a crash keeps km, labels and truth
    metadata_indexes = []
    for name, values in metadata.items():
        meta = _record(Metadata(name=name, metadata=values))
        metadata_indexes.append(MetadataIndex(offset=put(meta), length=len(meta), name=name))

    # all messages, merged in log-time order (ties: channel order); the payloads stay where
    # the encoders put them (one array per channel), gathered chunk by chunk
    counts = [ch.payloads.count for ch in channels]
    for ch, count in zip(channels, counts, strict=True):
        if ch.log_time_ns.size != count or ch.publish_time_ns.size != count:
            msg = f"channel {ch.topic}: {count} payloads but {ch.log_time_ns.size} log times"
            raise WriteError(msg)
    datas = tuple(_read_only(ch.payloads.data) for ch in channels)
    channel = np.concatenate([np.full(c, i, dtype=np.int64) for i, c in enumerate(counts)])
    sequence = np.concatenate([np.arange(c, dtype=np.int64) for c in counts])
    log_time = np.concatenate([ch.log_time_ns for ch in channels]).astype(np.int64)
    publish_time = np.concatenate([ch.publish_time_ns for ch in channels]).astype(np.int64)
    starts = np.concatenate([ch.payloads.offsets[:-1] for ch in channels]).astype(np.int64)
    lengths = np.concatenate([np.diff(ch.payloads.offsets) for ch in channels]).astype(np.int64)
    order = np.argsort(log_time, kind="stable")

    size = _MESSAGE_HEADER_BYTES + lengths[order]
    chunk_of = (np.cumsum(size) - size) // chunk_bytes
    bounds = np.flatnonzero(np.diff(chunk_of)) + 1
    del chunk_of
    edges = np.concatenate([[0], bounds, [channel.size]]).astype(np.int64)
    chunk_indexes: list[ChunkIndex] = []
    compressor = zstandard.ZstdCompressor()
    buffer = np.empty(0, dtype=np.uint8)
    for a, b in itertools.pairwise(edges):
        if a == b:
            continue
        sl = slice(int(a), int(b))
        need = int(size[sl].sum())
        if buffer.size < need:
            buffer = np.empty(max(need, 2 * buffer.size), dtype=np.uint8)
        picked = order[sl]
        rec_start = np.empty(picked.size, dtype=np.int64)
        used = _fill_records(
            buffer,
            picked,
            channel,
            sequence,
            log_time,
            publish_time,
            starts,
            lengths,
            datas,
            rec_start,
        )
        records = buffer[:used].data
        chunk_channel, chunk_time = channel[picked], log_time[picked]
        compressed = compressor.compress(records)
        chunk = Chunk(
            compression="zstd",
            data=compressed,
            message_start_time=int(chunk_time.min()),
            message_end_time=int(chunk_time.max()),
            uncompressed_crc=crc32(records),
            uncompressed_size=used,
        )
        chunk_bytes_rec = _record(chunk)
        chunk_start = put(chunk_bytes_rec)
        index_start = pos
        offsets: dict[int, int] = {}
        for cid in np.unique(chunk_channel).tolist():
            mask = chunk_channel == cid
            offsets[int(cid)] = put(_message_index(int(cid), chunk_time[mask], rec_start[mask]))
        chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.message_start_time,
                message_end_time=chunk.message_end_time,
                chunk_start_offset=chunk_start,
                chunk_length=len(chunk_bytes_rec),
                message_index_offsets=offsets,
                message_index_length=pos - index_start,
                compression="zstd",
                compressed_size=len(compressed),
                uncompressed_size=used,
            )
        )
    put(_record(DataEnd(data_section_crc=0)))

    summary_start = pos
    builder = RecordBuilder()
    groups: list[SummaryOffset] = []

    def group(
        opcode: Opcode,
        records: Sequence[Schema | Channel | Statistics | ChunkIndex | MetadataIndex],
    ) -> None:
        start = builder.count
        for rec in records:
            rec.write(builder)
        groups.append(
            SummaryOffset(
                group_opcode=opcode,
                group_start=summary_start + start,
                group_length=builder.count - start,
            )
        )

    stats = Statistics(
        message_count=int(channel.size),
        schema_count=len(schemas),
        channel_count=len(channel_records),
        attachment_count=0,
        metadata_count=len(metadata),
        chunk_count=len(chunk_indexes),
        message_start_time=int(log_time.min()) if log_time.size else 0,
        message_end_time=int(log_time.max()) if log_time.size else 0,
        channel_message_counts=dict(enumerate(counts)),
    )
    group(Opcode.SCHEMA, schemas)
    group(Opcode.CHANNEL, channel_records)
    group(Opcode.STATISTICS, [stats])
    group(Opcode.CHUNK_INDEX, chunk_indexes)
    group(Opcode.METADATA_INDEX, metadata_indexes)
    summary_offset_start = summary_start + builder.count
    for offset in groups:
        offset.write(builder)
    summary = bytes(builder.end())  # type: ignore[no-untyped-call]
    crc = crc32(summary)
    crc = crc32(
        struct.pack("<BQQQ", int(Opcode.FOOTER), 8 + 8 + 4, summary_start, summary_offset_start),
        crc,
    )
    put(summary)
    footer = RecordBuilder()
    Footer(
        summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=crc
    ).write(footer)
    put(bytes(footer.end()))  # type: ignore[no-untyped-call]
    put(MCAP_MAGIC)


def write_mcap(
    path: str | os.PathLike[str],
    channels: Sequence[ChannelData],
    *,
    metadata: dict[str, dict[str, str]] | None = None,
    profile: str = "ros2",
    library: str = "camplat-ident",
    chunk_bytes: int = 1 << 20,
) -> None:
    """Write a complete MCAP file atomically (temporary file, then rename).

    Raises
    ------
    WriteError
        If the target directory does not exist or cannot be written.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        msg = f"{target}: directory {directory} does not exist; create it or choose another --out"
        raise WriteError(msg)
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    except OSError as err:
        msg = f"{target}: cannot write in {directory} ({err.strerror})"
        raise WriteError(msg) from err
    try:
        with os.fdopen(fd, "wb") as out:
            _write_stream(out, channels, metadata or {}, profile, library, chunk_bytes)
            out.flush()
            os.fsync(out.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_name, 0o666 & ~umask)  # mkstemp creates 0600; a log is an ordinary file
        os.replace(tmp_name, target)
    except OSError as err:
        Path(tmp_name).unlink(missing_ok=True)
        msg = f"{target}: writing failed ({err.strerror})"
        raise WriteError(msg) from err
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise
