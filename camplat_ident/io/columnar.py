"""Columnar ingest: numeric fields of common message layouts as numpy arrays, chunk by chunk.

The stock path decodes every message into Python objects (about 55 k messages/s for a ROS 2
JointState here). This reader decompresses one chunk at a time (CRC checked), indexes its
message records with one compiled pass, and gathers the selected fields with compiled CDR
parsers, so memory stays bounded by a chunk plus the output columns.

Supported (everything else falls back to the stock decoders with the same result):

- ``sensor_msgs/msg/JointState`` in CDR: ``position``, ``velocity``, ``effort`` indexed by an
  integer or a joint name, with header.stamp; frame ids and name lists may vary per message;
- ``std_msgs/msg/Float64`` and ``Float32`` in CDR: ``data`` (no header).
"""

from __future__ import annotations

import io
import os
import struct
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, BinaryIO

import lz4.frame
import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Header, Message, Metadata, Schema
from numpy.typing import NDArray

from camplat_ident.io.crc import crc32
from camplat_ident.io.mcap_scan import _READ_ERRORS, ScanReport
from camplat_ident.io.selectors import Selector

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
JOINT_STATE_NAMES = ("sensor_msgs/msg/JointState", "sensor_msgs/JointState")
FLOAT_NAMES = {
    "std_msgs/msg/Float64": 8,
    "std_msgs/Float64": 8,
    "std_msgs/msg/Float32": 4,
    "std_msgs/Float32": 4,
}
_ARRAYS = {"position": 0, "velocity": 1, "effort": 2}


# MCAP opcodes as plain ints (the compiled record indexer compares bytes with them)
_OP_HEADER = int(Opcode.HEADER)
_OP_FOOTER = int(Opcode.FOOTER)
_OP_SCHEMA = int(Opcode.SCHEMA)
_OP_CHANNEL = int(Opcode.CHANNEL)
_OP_MESSAGE = int(Opcode.MESSAGE)
_OP_CHUNK = int(Opcode.CHUNK)
_OP_METADATA = int(Opcode.METADATA)
# a Message record's body: channel_id u16, sequence u32, log_time u64, publish_time u64, data
_MSG_LOG_TIME, _MSG_PUBLISH_TIME, _MSG_DATA = 6, 14, 22
# a record's opcode and length, a Message's channel id, log and publish time (the 64-bit
# fields as int64, as the compiled indexer reads them)
_RECORD_HEAD = struct.Struct("<Bq")
_MESSAGE_HEAD = struct.Struct("<H4xqq")


@dataclass(frozen=True)
class Plan:
    """How to read one selector fast: the kind of layout and its parameters."""

    kind: str  # "joint_state" or "float"
    array: int = 0  # JointState array: 0 position, 1 velocity, 2 effort
    index: int = -1  # integer index, or -1 to look up ``name``
    name: bytes = b""
    width: int = 8  # float width for "float"


def plan_for(selector: Selector, schema: Schema | None, channel: Channel) -> Plan | None:
    """A fast plan for a selector on a channel, or None if the layout is not supported."""
    if channel.message_encoding != "cdr" or schema is None or schema.encoding != "ros2msg":
        return None
    path = selector.path
    if schema.name in JOINT_STATE_NAMES and len(path) == 1 and path[0].field in _ARRAYS:
        if len(path[0].indices) != 1:
            return None
        idx = path[0].indices[0]
        if isinstance(idx, int):
            return Plan("joint_state", _ARRAYS[path[0].field], idx) if idx >= 0 else None
        return Plan("joint_state", _ARRAYS[path[0].field], -1, idx.encode())
    if schema.name in FLOAT_NAMES and len(path) == 1 and path[0].field == "data":
        if path[0].indices:
            return None
        return Plan("float", width=FLOAT_NAMES[schema.name])
    return None


def _index_records_python(
    buf: NDArray[np.uint8],
    channel_id: IntArray,
    log_time: IntArray,
    publish_time: IntArray,
    start: IntArray,
    length: IntArray,
    definitions: IntArray,
) -> int:
    """:func:`columnar_kernels.index_records` in Python, with the same results: for the few
    chunks of a small log, where loading the compiled code costs more than the whole pass."""
    data = memoryview(buf)  # type: ignore[arg-type]
    n = buf.shape[0]
    capacity = channel_id.shape[0]
    pos = 0
    found: list[tuple[int, int, int, int, int]] = []
    definitions[0] = 0
    while pos + 9 <= n:
        op, rec_len = _RECORD_HEAD.unpack_from(data, pos)
        body = pos + 9
        if rec_len < 0 or body + rec_len > n:
            return -1
        if op == _OP_MESSAGE and rec_len >= _MSG_DATA:
            if len(found) >= capacity:
                return -2
            cid, log_ns, publish_ns = _MESSAGE_HEAD.unpack_from(data, body)
            found.append((cid, log_ns, publish_ns, body + _MSG_DATA, rec_len - _MSG_DATA))
        elif op in (_OP_SCHEMA, _OP_CHANNEL):
            definitions[0] += 1
        pos = body + rec_len
    if found:
        rows = np.array(found, dtype=np.int64).T
        for out, row in zip((channel_id, log_time, publish_time, start, length), rows, strict=True):
            out[: row.size] = row
    return len(found)


_WANTED = {
    _OP_HEADER: Header,
    _OP_SCHEMA: Schema,
    _OP_CHANNEL: Channel,
    _OP_MESSAGE: Message,
    _OP_CHUNK: Chunk,
    _OP_METADATA: Metadata,
}


def iter_top_records(stream: BinaryIO) -> Iterator[object]:
    """Top-level records of an MCAP file, parsed with mcap's record classes.

    Like ``StreamReader(emit_chunks=True).records`` but index, statistics and summary records
    are skipped unparsed: the library reads every MessageIndex entry in Python, which costs
    more than everything else in a long log. Yields a Footer-marker string at the footer.
    Raises EOFError at a cut and ValueError on bytes that are not records.
    """
    magic = stream.read(8)
    if magic != b"\x89MCAP0\r\n":
        msg = "no MCAP magic"
        raise ValueError(msg)
    while True:
        head = stream.read(9)
        if len(head) < 9:
            msg = "file ends inside a record header"
            raise EOFError(msg)
        op = head[0]
        length = int.from_bytes(head[1:], "little")
        if length > (1 << 33):
            msg = f"record length {length} is not plausible"
            raise ValueError(msg)
        cls: Any = _WANTED.get(op)
        if op == _OP_FOOTER:
            stream.read(length)
            yield "footer"
            return
        if cls is None:
            stream.seek(length, 1)
            continue
        body = stream.read(length)
        if len(body) < length:
            msg = "file ends inside a record"
            raise EOFError(msg)
        if cls is Chunk:
            yield _chunk(body)
            continue
        data = ReadDataStream(io.BytesIO(body))
        yield cls.read(data, length) if cls is Message else cls.read(data)


_CHUNK_HEAD = struct.Struct("<QQQII")  # start and end time, uncompressed size and CRC, len


def _chunk(body: bytes) -> Chunk:
    """A Chunk record as mcap's ``Chunk.read`` makes it, but its compressed records a view of
    ``body``, not a copy (the copies were a second pass over a long log's whole file); a
    record whose lengths do not fit is left to ``Chunk.read`` (its errors, its results)."""
    head = _CHUNK_HEAD.size
    if len(body) >= head:
        start, end, size, crc, name_length = _CHUNK_HEAD.unpack_from(body)
        records_at = head + name_length + 8
        if len(body) >= records_at:
            (records_length,) = struct.unpack_from("<Q", body, head + name_length)
            if records_at + records_length <= len(body):
                records: Any = memoryview(body)[records_at : records_at + records_length]
                return Chunk(
                    compression=str(body[head : head + name_length], "utf-8"),
                    data=records,  # a bytes-like view: what the decompressors take
                    message_end_time=end,
                    message_start_time=start,
                    uncompressed_crc=crc,
                    uncompressed_size=size,
                )
    chunk: Chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    return chunk


def _open_chunk(chunk: Chunk) -> bytes | Exception:
    """The chunk's records, decompressed and CRC-checked, or what went wrong."""
    try:
        data = _decompress(chunk)
        if chunk.uncompressed_crc and crc32(data) != chunk.uncompressed_crc:
            return ValueError("CRC mismatch")
    except Exception as err:  # any failure marks the chunk as damaged
        return err
    return data


def _with_chunks_opened(
    records: Iterator[object], workers: int
) -> Iterator[tuple[object, bytes | Exception | None]]:
    """The records in order, each Chunk with :func:`_open_chunk` of it (None for the others).

    With workers > 0 the chunks are opened up to 2 * workers + 1 records ahead in threads
    (zstandard, lz4 and crc32 release the GIL), so decompression overlaps the parsing. An
    error of ``records`` (a cut file) is raised after the records before it are delivered.
    """
    if workers <= 0:
        for record in records:
            yield record, _open_chunk(record) if isinstance(record, Chunk) else None
        return
    with ThreadPoolExecutor(workers) as pool:
        pending: deque[tuple[object, Future[bytes | Exception] | None]] = deque()
        failure: BaseException | None = None
        try:
            for record in records:
                job = pool.submit(_open_chunk, record) if isinstance(record, Chunk) else None
                pending.append((record, job))
                while len(pending) > 2 * workers + 1:
                    first, done = pending.popleft()
                    yield first, done.result() if done else None
        except _READ_ERRORS as err:
            failure = err
        while pending:
            first, done = pending.popleft()
            yield first, done.result() if done else None
        if failure is not None:
            raise failure


def _decompress(chunk: Chunk) -> bytes:
    if chunk.compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(
            chunk.data, max_output_size=chunk.uncompressed_size
        )
    if chunk.compression == "lz4":
        return bytes(lz4.frame.decompress(chunk.data))
    if chunk.compression == "":
        return bytes(chunk.data)
    msg = f"unsupported compression {chunk.compression!r}"
    raise ValueError(msg)


class Growing:
    """A 1-D array that is appended to: capacity doubles, so each part is copied O(1) times.

    One large buffer rather than a list of per-chunk pieces: the pieces (a few kB each) would
    fill the C heap, which keeps their memory after they are freed; a large buffer is mapped
    on its own and returned to the system when dropped, and its unused tail is never touched.
    ``growth`` (see :meth:`extend`) lets a long log's column grow once to its projected
    size instead of doubling a dozen times: each doubling copied the column into fresh pages,
    0.9 s of a one-hour log's 2.7 s pass.
    """

    def __init__(self, dtype: type) -> None:
        self.data: NDArray[Any] = np.empty(1 << 16, dtype=dtype)
        self.size = 0

    def extend(self, part: NDArray[Any], growth: float = 2.0) -> None:
        """Append ``part``; when full, the capacity becomes at least ``growth`` times the new
        size (and at least double): the size it is expected to reach, an overestimate costing
        address space only."""
        end = self.size + part.size
        if end > self.data.size:
            capacity = max(end, 2 * self.data.size, int(growth * end))
            bigger = np.empty(capacity, dtype=self.data.dtype)
            bigger[: self.size] = self.data[: self.size]
            self.data = bigger
        self.data[self.size : end] = part
        self.size = end

    def view(self) -> NDArray[Any]:
        """The values so far (a view of the buffer)."""
        return self.data[: self.size]


@dataclass
class Column:
    """What the columnar reader gathered for one selector.

    ``times_ns`` are already on the chosen time base (see :func:`read_columns`), so a
    selector costs two 8-byte columns however many time fields its messages carry; a field of
    the same messages as another selector's (position and effort of one JointState topic)
    shares that column's times (``leader``) for as long as they are the same, and costs one.
    """

    times_ns: Growing = field(default_factory=lambda: Growing(np.int64))
    values: Growing = field(default_factory=lambda: Growing(np.float64))
    sources: set[str] = field(default_factory=set)  # time bases used: header, publish, log
    # log_time - time (s) of each message, kept for one selector only (``latency_of``): the
    # results log stamps each estimate with its source message's log_time
    latency: Growing | None = None
    unparsed: int = 0  # messages this reader cannot parse: the stock decoders read the log
    no_header: bool = False  # time source "header" asked for, and a message has no stamp
    leader: Column | None = None

    def add(
        self,
        times_ns: IntArray,
        values: FloatArray,
        leader_times: IntArray | None = None,
        growth: float = 2.0,
    ) -> None:
        """Append one chunk's messages; ``leader_times``: what the leader got in this chunk;
        ``growth``: see :meth:`Growing.extend`."""
        if self.leader is not None and not (
            times_ns is leader_times
            and self.leader.times_size() - times_ns.size == self.values.size
        ):
            own = Growing(np.int64)
            own.extend(self.leader.times_view()[: self.values.size], growth)
            self.times_ns, self.leader = own, None
        if self.leader is None:
            self.times_ns.extend(times_ns, growth)
        self.values.extend(values, growth)

    def add_latency(self, times_ns: IntArray, log_ns: IntArray, growth: float = 2.0) -> None:
        """Record log_time - time of the messages just added (if this column keeps them)."""
        if self.latency is not None:
            self.latency.extend((log_ns - times_ns).astype(np.float64) * 1e-9, growth)

    def times_size(self) -> int:
        return self.values.size if self.leader is not None else self.times_ns.size

    def times_view(self) -> IntArray:
        if self.leader is not None:
            return self.leader.times_view()[: self.values.size]
        return self.times_ns.view()

    def take_arrays(self) -> tuple[IntArray, FloatArray]:
        """The whole column (times, values), as views of the column's buffers."""
        return self.times_view(), self.values.view()


# at most this factor at once: a column that the log's first part alone holds must not
# reserve the address space of the whole file's projection
MAX_GROWTH = 16.0
RESERVOIR = 8192  # intervals kept per channel for its median interval
# rows of ChannelStats.ints: message count, first and last log time, the previous message's
# log time, intervals skipped since the last kept one, intervals kept, the keeping step
_COUNT, _FIRST, _LAST, _PREV, _SKIP, _KEPT, _STEP = range(7)


class ChannelStats:
    """Per-channel message count, first and last log time and median interval, without keeping
    the log times.

    The positive intervals between consecutive messages of a channel (in log-time order within
    a chunk, in file order across chunks) go into a reservoir of RESERVOIR that keeps every
    step-th one, the step doubling (and every other kept one dropped) when it fills, so it
    samples the whole log evenly; the median is exact for channels of up to RESERVOIR + 1
    messages.
    """

    def __init__(self, compiled: bool = True) -> None:
        self.compiled = compiled  # False: counted in Python (:func:`accumulate`, no numba)
        self.slot_of = np.full(65536, -1, dtype=np.int64)
        self.n_slots = 0
        self.ints = np.zeros((7, 0), dtype=np.int64)
        self.res = np.zeros((0, RESERVOIR), dtype=np.int64)

    def add_channel(self, channel_id: int) -> None:
        """Count the messages of this channel from now on."""
        if self.slot_of[channel_id] >= 0:
            return
        if self.n_slots == self.ints.shape[1]:
            capacity = max(8, 2 * self.n_slots)
            ints = np.zeros((7, capacity), dtype=np.int64)
            ints[_STEP] = 1
            ints[:, : self.n_slots] = self.ints
            res = np.zeros((capacity, RESERVOIR), dtype=np.int64)
            res[: self.n_slots] = self.res
            self.ints, self.res = ints, res
        self.slot_of[channel_id] = self.n_slots
        self.n_slots += 1

    def add(self, cid: IntArray, log_time: IntArray) -> None:
        """Account for a batch of messages (channel ids and log times, in time order)."""
        if self.compiled:
            from camplat_ident.io.columnar_kernels import _accumulate

            _accumulate(cid, log_time, self.slot_of, self.ints, self.res)
        else:
            accumulate(cid, log_time, self.slot_of, self.ints, self.res)

    def get(self, channel_id: int) -> tuple[int, int, int, float]:
        """(count, first_ns, last_ns, median_interval_ns); zeros for an unseen channel."""
        s = int(self.slot_of[channel_id])
        if s < 0 or self.ints[_COUNT, s] == 0:
            return 0, 0, 0, 0.0
        kept = self.res[s, : self.ints[_KEPT, s]]
        median = float(np.median(kept)) if kept.size else 0.0
        return (
            int(self.ints[_COUNT, s]),
            int(self.ints[_FIRST, s]),
            int(self.ints[_LAST, s]),
            median,
        )


def accumulate(
    cid: IntArray,
    log_time: IntArray,
    slot_of: IntArray,
    ints: NDArray[np.int64],
    res: NDArray[np.int64],
) -> None:
    """ChannelStats' counts, first and last times and reservoir of intervals, for a batch of
    messages. Plain Python here (the few messages of a small log's ``info``); compiled in
    io.columnar_kernels, from this source."""
    size = res.shape[1]
    for m in range(cid.shape[0]):
        s = slot_of[cid[m]]
        if s < 0:
            continue  # messages of unknown channels are not counted
        t = log_time[m]
        if ints[_COUNT, s] == 0:
            ints[_FIRST, s] = t
            ints[_LAST, s] = t
        else:
            ints[_FIRST, s] = min(ints[_FIRST, s], t)
            ints[_LAST, s] = max(ints[_LAST, s], t)
            dt = t - ints[_PREV, s]
            if dt > 0:
                ints[_SKIP, s] += 1
                if ints[_SKIP, s] >= ints[_STEP, s]:
                    ints[_SKIP, s] = 0
                    if ints[_KEPT, s] == size:  # full: keep every other one, double the step
                        half = size // 2
                        for i in range(half):
                            res[s, i] = res[s, 2 * i + 1]
                        ints[_KEPT, s] = half
                        ints[_STEP, s] *= 2
                    res[s, ints[_KEPT, s]] = dt
                    ints[_KEPT, s] += 1
        ints[_COUNT, s] += 1
        ints[_PREV, s] = t


class _ColumnReader:
    """The state of one :func:`read_columns` pass: the channels seen, each planned channel's
    selectors and their columns, and the loose (unchunked) messages waiting for a batch."""

    def __init__(
        self,
        plans: dict[str, tuple[Selector, ...]],
        report: ScanReport,
        stats: ChannelStats | None,
        time_source: str,
        latency_of: Selector | None,
        select_channel: Any,
        parse_joint_states: Any,
    ) -> None:
        self.plans = plans
        self.report = report
        self.stats = stats
        self.time_source = time_source
        self.select_channel = select_channel
        self.parse_joint_states = parse_joint_states
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, tuple[Schema | None, Channel]] = {}
        self.plan_of: dict[int, list[tuple[Selector, Plan | None]]] = {}
        self.columns = {sel: Column() for sels in plans.values() for sel in sels}
        if latency_of in self.columns:
            self.columns[latency_of].latency = Growing(np.float64)
        self.loose: list[Message] = []
        # how much larger than now the columns are expected to grow (Growing.extend): the
        # file's size over the part read so far, with a margin
        self.growth = 2.0

    def register(self, channel: Channel) -> None:
        """A channel record: its schema, its counter, and the plans of its selectors."""
        schema = self.schemas.get(channel.schema_id)
        self.channels[channel.id] = (schema, channel)
        if self.stats is not None:
            self.stats.add_channel(channel.id)
        if channel.topic in self.plans:
            unique = dict.fromkeys(self.plans[channel.topic])  # a selector given twice: once
            targets = [(sel, plan_for(sel, schema, channel)) for sel in unique]
            self.plan_of[channel.id] = targets
            parsed = [self.columns[sel] for sel, plan in targets if plan is not None]
            for col in parsed[1:]:  # share the first one's times while they agree
                first = parsed[0]
                fresh = col.values.size == 0 and first.values.size == 0
                if fresh and col.leader is None and first is not col and first.leader is None:
                    col.leader = first

    def times_of(
        self, col: Column, stamp: IntArray | None, logs: IntArray, pubs: IntArray
    ) -> IntArray:
        """The messages' times on the time source (see :func:`read_columns`)."""
        time_source = self.time_source
        if time_source == "log" or (time_source == "header" and stamp is None):
            col.sources.add("log")
            col.no_header |= time_source == "header"
            return logs
        if time_source == "publish":
            col.sources.add("publish")
            return pubs
        if stamp is not None:
            col.sources.add("header")
            return stamp
        set_ = pubs != 0
        col.sources.update(
            ("publish",) if set_.all() else ("log",) if not set_.any() else ("publish", "log")
        )
        return np.where(set_, pubs, logs)

    def take(
        self,
        buf: NDArray[np.uint8],
        cid: IntArray,
        lt: IntArray,
        pt: IntArray,
        st: IntArray,
        ln: IntArray,
    ) -> None:
        """A batch of indexed messages (a chunk's, or the loose ones): counted, and the
        planned channels' fields appended to their columns."""
        stats = self.stats
        if stats is not None and cid.size:
            if (lt[1:] < lt[:-1]).any():  # intervals in time order (a chunk is a short window)
                by_time = np.argsort(lt, kind="stable")
                stats.add(cid[by_time], lt[by_time])
            else:
                stats.add(cid, lt)
        picked = np.empty((4, cid.size), dtype=np.int64)
        for channel_id, targets in self.plan_of.items():
            m = self.select_channel(channel_id, cid, st, ln, lt, pt, picked)
            if m == 0:
                continue
            s, n, logs, pubs = (row[:m].copy() for row in picked)
            self._take_channel(buf, targets, s, n, logs, pubs)

    def _take_channel(
        self,
        buf: NDArray[np.uint8],
        targets: list[tuple[Selector, Plan | None]],
        s: IntArray,
        n: IntArray,
        logs: IntArray,
        pubs: IntArray,
    ) -> None:
        """One channel's messages of a batch (starts ``s``, lengths ``n``) into its columns."""
        parsed: dict[tuple[int, bytes], tuple[Any, ...]] = {}
        given: dict[int, IntArray] = {}  # id(column) -> the times it got in this batch
        for sel, plan in targets:
            col = self.columns[sel]
            if plan is None:
                col.unparsed += int(s.size)
                continue
            if col.unparsed:  # read by the stock decoders anyway
                continue
            if plan.kind == "float":
                dtype = "<f8" if plan.width == 8 else "<f4"
                good = n >= 4 + plan.width
                vals = np.full(s.size, np.nan)
                if good.any():
                    idx = s[good][:, None] + 4 + np.arange(plan.width)
                    vals[good] = buf[idx].copy().view(dtype).astype(np.float64).ravel()
                t = self.times_of(col, None, logs, pubs)
                col.add(t, vals, given.get(id(col.leader)), self.growth)
                col.add_latency(t, logs, self.growth)
                given[id(col)] = t
                continue
            key = (plan.index, plan.name)
            if key not in parsed:  # position, velocity, effort in one parse
                stamp = np.zeros(s.size, dtype=np.int64)
                vals = np.empty((s.size, 3))
                present = np.zeros((s.size, 3), dtype=np.bool_)
                okay = np.zeros(s.size, dtype=np.bool_)
                self.parse_joint_states(
                    buf,
                    s,
                    n,
                    plan.index,
                    np.frombuffer(plan.name, dtype=np.uint8),
                    stamp,
                    vals,
                    present,
                    okay,
                )
                parsed[key] = (stamp, vals, present, okay)
            stamp, vals, present, okay = parsed[key]
            good = okay & present[:, plan.array]
            if good.all():
                t = self.times_of(col, stamp, logs, pubs)
                col.add(t, vals[:, plan.array], given.get(id(col.leader)), self.growth)
                col.add_latency(t, logs, self.growth)
                given[id(col)] = t
                continue
            col.unparsed += int((~good).sum())
            t = self.times_of(col, stamp[good], logs[good], pubs[good])
            col.add(t, vals[good, plan.array], given.get(id(col.leader)), self.growth)
            col.add_latency(t, logs[good], self.growth)
            given[id(col)] = t

    def flush_loose(self) -> None:
        """The loose messages gathered so far, taken as one batch."""
        loose = self.loose
        if not loose:
            return
        data = b"".join(m.data for m in loose)
        lens = np.array([len(m.data) for m in loose], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(lens)[:-1]]).astype(np.int64)
        cid = np.array([m.channel_id for m in loose], dtype=np.int64)
        lt = np.array([m.log_time for m in loose], dtype=np.int64)
        pt = np.array([m.publish_time for m in loose], dtype=np.int64)
        report = self.report
        report.messages += len(loose)
        report.last_log_time_ns = max(int(lt.max()), report.last_log_time_ns or 0)
        self.take(np.frombuffer(data, dtype=np.uint8), cid, lt, pt, starts, lens)
        loose.clear()

    def chunk(self, record: Chunk, opened: object, index_records: Any) -> None:
        """A chunk: its records indexed (its inner schemas and channels registered) and
        taken; a chunk that did not decompress or index is reported as damaged."""
        report = self.report
        if not isinstance(opened, bytes):
            reason = type(opened).__name__
            report.damaged_chunks.append(
                (record.message_start_time, record.message_end_time, reason)
            )
            return
        data = opened
        buf = np.frombuffer(data, dtype=np.uint8)
        cap = max(1, len(data) // 31 + 1)
        arrays = np.empty((5, cap), dtype=np.int64)
        definitions = np.zeros(1, dtype=np.int64)
        cid, lt, pt, st, ln = arrays
        count = index_records(buf, cid, lt, pt, st, ln, definitions)
        if count < 0:
            report.damaged_chunks.append(
                (record.message_start_time, record.message_end_time, "bad record")
            )
            return
        if definitions[0]:
            _register_inner(buf, self.schemas, self.register)
        cid, lt, pt, st, ln = (a[:count] for a in arrays)  # views
        report.messages += count
        if count:
            report.last_log_time_ns = max(int(lt.max()), report.last_log_time_ns or 0)
        self.take(buf, cid, lt, pt, st, ln)


def read_columns(
    stream: BinaryIO,
    plans: dict[str, tuple[Selector, ...]],
    report: ScanReport,
    stats: ChannelStats | None = None,
    time_source: str = "auto",
    workers: int | None = None,
    latency_of: Selector | None = None,
    compiled: bool = True,
) -> tuple[dict[Selector, Column], dict[int, tuple[Schema | None, Channel]]]:
    """One pass over the file: gather the fields of the selectors whose layout is supported.

    ``plans`` maps a topic to its selectors. Returns per selector its columns (messages whose
    layout is not supported are counted in ``unparsed``; the caller reads those selectors with
    the stock decoders) and the channels.
    Times are taken on ``time_source``: "header" (header.stamp), "publish", "log", or "auto"
    (header.stamp where the layout has one, else the publish time where it is set, else the
    log time). With ``stats`` given, every channel's messages are counted there; the header
    and metadata go into ``report``. Chunks are decompressed and CRC-checked ahead in
    ``workers`` threads (default: one when there are two cores or more). The column of
    ``latency_of`` also keeps each message's log_time - time (``Column.latency``, s).
    ``compiled=False`` (no plans only): the records are indexed and counted in Python, with
    the same results and without loading numba, which costs more than a small log's whole
    pass (``info``).
    """
    index_records: Any = _index_records_python
    parse_joint_states: Any = None
    select_channel: Any = None
    if compiled:
        from camplat_ident.io.columnar_kernels import (
            index_records,
            parse_joint_states,
            select_channel,
        )
    elif plans:
        msg = "the columns are read by the compiled reader only"
        raise ValueError(msg)
    if workers is None:
        # a reading thread only where this process may use a second CPU (its affinity)
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else 1
        workers = 1 if cpus > 1 else 0
    reader = _ColumnReader(
        plans, report, stats, time_source, latency_of, select_channel, parse_joint_states
    )
    file_size = _size_of(stream)
    try:
        for record, opened in _with_chunks_opened(iter_top_records(stream), workers):
            if isinstance(record, Schema):
                reader.schemas[record.id] = record
            elif isinstance(record, Header):
                report.header = record
            elif isinstance(record, Metadata):
                report.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Channel):
                reader.register(record)
            elif isinstance(record, Message):
                reader.loose.append(record)
                if len(reader.loose) >= 65536:
                    reader.flush_loose()
            elif isinstance(record, Chunk):
                reader.flush_loose()
                if file_size:  # read ahead by a few chunks: the margin covers that
                    projected = 1.25 * file_size / max(stream.tell(), 1)
                    reader.growth = min(MAX_GROWTH, max(2.0, projected))
                reader.chunk(record, opened, index_records)
            elif record == "footer":
                report.complete = True
        reader.flush_loose()
    except _READ_ERRORS as err:
        reader.flush_loose()
        if not report.complete:
            report.stop_reason = str(err) or type(err).__name__
    return reader.columns, reader.channels


def _size_of(stream: BinaryIO) -> int:
    """The size of the file behind ``stream``, or 0 when it has none (a pipe, a buffer)."""
    try:
        return os.fstat(stream.fileno()).st_size
    except (OSError, AttributeError, io.UnsupportedOperation):
        return 0


def _register_inner(buf: NDArray[np.uint8], schemas: dict[int, Schema], register: object) -> None:
    """Schema and Channel records inside a chunk (rare: most writers put them outside)."""
    data = buf.tobytes()
    pos = 0
    n = len(data)
    while pos + 9 <= n:
        op = data[pos]
        length = int.from_bytes(data[pos + 1 : pos + 9], "little")
        body = pos + 9
        if op in (_OP_SCHEMA, _OP_CHANNEL):
            stream = ReadDataStream(io.BytesIO(data[body : body + length]))
            if op == _OP_SCHEMA:
                schema = Schema.read(stream)
                schemas[schema.id] = schema
            else:
                register(Channel.read(stream))  # type: ignore[operator]
        pos = body + length


def __getattr__(name: str) -> object:
    """The compiled functions under their old names here (``columnar.seconds_since``), loaded
    from io.columnar_kernels (and numba with them) when first used."""
    if name in ("index_records", "seconds_since", "select_channel", "parse_joint_states"):
        from camplat_ident.io import columnar_kernels

        return getattr(columnar_kernels, name)
    msg = f"module {__name__!r} has no attribute {name!r}"
    raise AttributeError(msg)
