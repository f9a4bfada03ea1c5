"""Reading every record of an MCAP file in file order, surviving damage.

The mcap library's ``StreamReader`` reads records sequentially (it needs no summary, so it works
on unindexed and unchunked files and on files cut off by a crash). Chunks are taken whole and
opened with ``breakup_chunk`` with CRC validation on: the library's readers do not check CRCs
by default, and a bit flip inside a zstd chunk then changes payloads without any error. A
chunk that fails (CRC, decompression) is skipped and reported with its time range; a file that
ends early yields what precedes the cut and reports where it stopped.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

# what the record parsers raise on bytes that do not form records
_READ_ERRORS = (
    McapError,
    EOFError,
    struct.error,
    ValueError,
    KeyError,
    IndexError,
    UnicodeDecodeError,
    OverflowError,
    MemoryError,
)


@dataclass
class ScanReport:
    """What a scan found besides messages."""

    header: Header | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    complete: bool = False
    stop_reason: str = ""
    messages: int = 0
    last_log_time_ns: int | None = None
    damaged_chunks: list[tuple[int, int, str]] = field(default_factory=list)

    @property
    def truncated(self) -> bool:
        """The file ended (or became unreadable) before its footer."""
        return not self.complete

    def warnings(self) -> list[str]:
        """Human-readable notes on damage, for summaries and reports."""
        out = []
        for start, end, reason in self.damaged_chunks:
            out.append(
                f"damaged chunk skipped ({reason}): messages from {start * 1e-9:.6f} to "
                f"{end * 1e-9:.6f} s are missing"
            )
        if self.truncated:
            until = (
                f"up to {self.last_log_time_ns * 1e-9:.6f} s"
                if self.last_log_time_ns is not None
                else "no message"
            )
            out.append(
                f"log is truncated or damaged ({self.stop_reason}): recovered "
                f"{self.messages} messages, {until}"
            )
        return out


def scan(
    stream: BinaryIO, report: ScanReport, topics: set[str] | None = None
) -> Iterator[tuple[Schema | None, Channel, Message]]:
    """Yield (schema, channel, message) in file order, for ``topics`` (None: all)."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}

    def handle(record: object) -> Iterator[tuple[Schema | None, Channel, Message]]:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                return
            report.messages += 1
            t = record.log_time
            report.last_log_time_ns = (
                t if report.last_log_time_ns is None else max(report.last_log_time_ns, t)
            )
            if topics is None or channel.topic in topics:
                yield schemas.get(channel.schema_id), channel, record

    reader = StreamReader(stream, emit_chunks=True, record_size_limit=1 << 31)
    try:
        for record in reader.records:
            if isinstance(record, Header):
                report.header = record
            elif isinstance(record, Metadata):
                report.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as err:
                    reason = type(err).__name__
                    report.damaged_chunks.append(
                        (record.message_start_time, record.message_end_time, reason)
                    )
                    continue
                for rec in inner:
                    yield from handle(rec)
            elif isinstance(record, Footer):
                report.complete = True
            else:
                yield from handle(record)
    except _READ_ERRORS as err:
        if report.complete:  # only the closing magic is missing or bad
            return
        report.stop_reason = str(err) or type(err).__name__
