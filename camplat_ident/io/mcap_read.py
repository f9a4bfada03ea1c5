"""Reading MCAP logs: what a log holds, and numeric signals picked by selectors.

Messages are decoded with the mcap library's decoder factories (mcap-ros2-support for ROS 2
CDR, mcap-protobuf-support for protobuf) and json for JSON. Every failure of the file itself is
raised as :class:`LogError` with the file name and what is wrong.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.records import Channel, Schema
from numpy.typing import NDArray

from camplat_ident.errors import CamplatError, DataError
from camplat_ident.io.mcap_scan import ScanReport, scan
from camplat_ident.io.selectors import Selector, SelectorError, resolve

TIME_SOURCES = ("auto", "header", "publish", "log")


class LogError(CamplatError):
    """A log cannot be read (missing, not MCAP, damaged)."""


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of a log."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    count: int
    first_ns: int
    last_ns: int
    median_interval_ns: float = 0.0

    @property
    def rate_hz(self) -> float:
        """Message rate from the median interval (gaps do not lower it); 0 if unknown."""
        return 1e9 / self.median_interval_ns if self.median_interval_ns > 0 else 0.0


@dataclass(frozen=True)
class LogInfo:
    """What a log holds."""

    path: Path
    channels: tuple[ChannelInfo, ...]
    metadata: dict[str, dict[str, str]]
    profile: str
    library: str
    scan: ScanReport = field(default_factory=ScanReport)

    @property
    def start_ns(self) -> int:
        """First log time over all channels."""
        return min((c.first_ns for c in self.channels if c.count), default=0)

    @property
    def end_ns(self) -> int:
        """Last log time over all channels."""
        return max((c.last_ns for c in self.channels if c.count), default=0)

    def channel(self, topic: str) -> ChannelInfo | None:
        """The channel of a topic, if any."""
        return next((c for c in self.channels if c.topic == topic), None)

    def camplat_metadata(self) -> dict[str, Any]:
        """The ``camplat_ident`` metadata: ``truth`` parsed from JSON, other keys as text."""
        record = self.metadata.get("camplat_ident", {})
        out: dict[str, Any] = {}
        for key, value in record.items():
            try:
                out[key] = json.loads(value)
            except ValueError:
                out[key] = value
        return out


@dataclass(frozen=True)
class Signal:
    """A numeric signal taken from a log.

    Attributes
    ----------
    selector : Selector
    time_s : (n,) float64
        Time of each value (s, on the chosen time base) after ``origin_ns``, in message order.
        Relative, because epoch stamps (1.7e9 s) in float64 seconds keep only 0.2 us and bias
        the differences the sample rate is estimated from.
    values : (n,) float64
    time_source : str
        "header", "publish" or "log", the time base actually used.
    origin_ns : int
        The time (ns) that time_s counts from; the same for all signals of one read.
    latency_s : (n,) float64 or None
        Each message's log_time minus its time on the chosen base (s): read for the signal
        asked for as ``latency_of`` only (the results log stamps estimates with it).
    """

    selector: Selector
    time_s: NDArray[np.float64]
    values: NDArray[np.float64]
    time_source: str
    origin_ns: int = 0
    latency_s: NDArray[np.float64] | None = None


def _open(path: Path) -> Any:
    if path.exists() and not path.is_dir():
        _check_readable(path)
    if not path.exists():
        msg = f"{path}: no such file"
        raise LogError(msg)
    if path.is_dir():
        msg = f"{path}: is a directory, not an MCAP file"
        raise LogError(msg)
    if path.stat().st_size == 0:
        msg = f"{path}: empty file, not an MCAP log"
        raise LogError(msg)
    with path.open("rb") as f:
        magic = f.read(8)  # opened once before: errors are reported by _check_readable
    if magic != b"\x89MCAP0\r\n":
        msg = f"{path}: not an MCAP file (no MCAP magic at the start)"
        raise LogError(msg)
    return path.open("rb")


def _check_readable(path: Path) -> None:
    try:
        with path.open("rb") as f:
            f.read(1)
    except OSError as err:
        msg = f"{path}: cannot open ({err.strerror})"
        raise LogError(msg) from err


def _check_time_source(time_source: str) -> None:
    if time_source not in TIME_SOURCES:
        msg = f"--time {time_source!r}: use one of {', '.join(TIME_SOURCES)}"
        raise SelectorError(msg)


def _plans(selectors: list[Selector]) -> dict[str, tuple[Selector, ...]]:
    plans: dict[str, tuple[Selector, ...]] = {}
    for sel in selectors:  # (a selector given twice is read once: read_columns)
        plans[sel.topic] = (*plans.get(sel.topic, ()), sel)
    return plans


def _same_memory(a: NDArray[Any], b: NDArray[Any]) -> bool:
    """Views of the same elements (the columnar reader shares one topic's times)."""
    return bool(
        a.shape == b.shape
        and a.strides == b.strides
        and a.__array_interface__["data"][0] == b.__array_interface__["data"][0]
    )


def _scan_all(
    path: Path,
    plans: dict[str, tuple[Selector, ...]],
    time_source: str = "auto",
    latency_of: Selector | None = None,
    compiled: bool = True,
) -> tuple[LogInfo, dict[Selector, Any]]:
    """One pass over the chunks: the log's facts and the columns of ``plans``; compiled, or
    (no plans) in Python (see io.columnar.read_columns)."""
    from camplat_ident.io.columnar import ChannelStats, read_columns

    report = ScanReport()
    stats = ChannelStats(compiled)
    with _open(path) as f:
        columns, channels = read_columns(
            f, plans, report, stats, time_source, latency_of=latency_of, compiled=compiled
        )
    if report.header is None and not channels:
        msg = f"{path}: cannot read the log ({report.stop_reason or 'no records'})"
        raise LogError(msg)
    infos = []
    for cid, (schema, channel) in sorted(channels.items()):
        count, first, last, median = stats.get(cid)
        infos.append(
            ChannelInfo(
                topic=channel.topic,
                message_encoding=channel.message_encoding,
                schema_name=schema.name if schema else "",
                schema_encoding=schema.encoding if schema else "",
                count=count,
                first_ns=first,
                last_ns=last,
                median_interval_ns=median,
            )
        )
    header = report.header
    info = LogInfo(
        path,
        tuple(infos),
        report.metadata,
        header.profile if header else "",
        header.library if header else "",
        report,
    )
    return info, columns


@dataclass(frozen=True)
class LogScan:
    """One pass over a log: its facts, and the columns of the selectors it was asked for.

    :func:`read_signals` takes it (``scan=``) to extract signals without reading the file
    again, when the selectors it is asked for are among those scanned.
    """

    info: LogInfo
    selectors: tuple[Selector, ...]
    time_source: str
    columns: dict[Selector, Any]
    latency_of: Selector | None = None


def scan_log(
    path: str | Path,
    selectors: list[Selector] | tuple[Selector, ...] = (),
    time_source: str = "auto",
    latency_of: Selector | None = None,
) -> LogScan:
    """The log's facts and, in the same pass, the columns of ``selectors`` (those that exist;
    a guess of the selectors costs nothing when it turns out wrong); ``latency_of``: the
    selector whose messages' log_time - time is kept too (see :class:`Signal`)."""
    _check_time_source(time_source)
    info, columns = _scan_all(Path(path), _plans(list(selectors)), time_source, latency_of)
    return LogScan(info, tuple(selectors), time_source, columns, latency_of)


# logs up to this size are indexed in Python (about 1 s a 50 MB log here): loading numba and
# the compiled indexer costs about as much, and ``info`` on a small log stays fast
PYTHON_INDEX_BYTES = 8 << 20


def read_info(path: str | Path) -> LogInfo:
    """Topics, schemas, message counts, time ranges and metadata of a log (damage tolerated).

    One pass over the chunks' message records (see io.columnar; a log of up to
    PYTHON_INDEX_BYTES in Python, a longer one compiled, with the same results); no message
    is decoded.
    """
    p = Path(path)
    try:
        small = p.stat().st_size <= PYTHON_INDEX_BYTES
    except OSError:  # the compiled pass reports it
        small = False
    return _scan_all(p, {}, compiled=not small)[0]


class _Decoders:
    def __init__(self) -> None:
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        self._factories: list[Any] = [Ros2Factory()]
        self._protobuf_tried = False  # its factory loads when a channel is not ROS 2's
        self._cache: dict[int, Callable[[bytes], Any]] = {}

    def _more_factories(self) -> bool:
        if self._protobuf_tried:
            return False
        self._protobuf_tried = True
        try:
            from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory
        except ImportError:  # pragma: no cover - optional
            return False
        self._factories.append(ProtobufFactory())
        return True

    def decoder(self, schema: Schema | None, channel: Channel) -> Callable[[bytes], Any]:
        if channel.id in self._cache:
            return self._cache[channel.id]
        found: Callable[[bytes], Any] | None = None
        if channel.message_encoding == "json":
            found = json.loads
        else:
            tried = 0
            while found is None and (tried < len(self._factories) or self._more_factories()):
                found = self._factories[tried].decoder_for(channel.message_encoding, schema)
                tried += 1
        if found is None:
            msg = (
                f"topic {channel.topic}: no decoder for message encoding "
                f"{channel.message_encoding!r} (schema {schema.name if schema else 'none'}); "
                "supported: cdr (ROS 2), protobuf, json"
            )
            raise LogError(msg)
        self._cache[channel.id] = found
        return found


def _field(obj: Any, name: str) -> Any:
    return obj[name] if isinstance(obj, dict) else getattr(obj, name, None)


def _stamp_ns(message: Any) -> int | None:
    """header.stamp (ROS 2 sec/nanosec, ROS 1 secs/nsecs) or a protobuf ``timestamp``."""
    header = _field(message, "header") if _has_field(message, "header") else None
    stamp = _field(header, "stamp") if header is not None and _has_field(header, "stamp") else None
    if stamp is None and _has_field(message, "timestamp"):
        stamp = _field(message, "timestamp")
    if stamp is None:
        return None
    for sec_name, ns_name in (("sec", "nanosec"), ("secs", "nsecs"), ("seconds", "nanos")):
        if _has_field(stamp, sec_name):
            return int(_field(stamp, sec_name)) * 1_000_000_000 + int(_field(stamp, ns_name) or 0)
    return None


def _has_field(obj: Any, name: str) -> bool:
    if isinstance(obj, dict):
        return name in obj
    return hasattr(obj, name)


def numeric_paths(message: Any, depth: int = 3) -> list[str]:
    """Selectable numeric fields of a decoded message, as selector paths (for suggestions)."""
    out: list[str] = []

    def names_of(obj: Any) -> list[str] | None:
        for n in ("name", "names", "joint_names", "interface_names"):
            if _has_field(obj, n):
                value = _field(obj, n)
                if isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
                    return list(value)
        return None

    def walk(obj: Any, prefix: str, level: int) -> None:
        if level > depth:
            return
        keys = (
            list(obj.keys())
            if isinstance(obj, dict)
            else [
                k
                for k in getattr(obj, "__slots__", ()) or vars(obj).keys()
                if not k.startswith("_")
            ]
            if hasattr(obj, "__slots__") or hasattr(obj, "__dict__")
            else []
        )
        labels = names_of(obj)
        for key in keys:
            if key in ("header",):
                continue
            value = _field(obj, key)
            path = f"{prefix}.{key}" if prefix else key
            if isinstance(value, bool):
                continue
            if isinstance(value, (int, float)):
                out.append(path)
            elif isinstance(value, (list, tuple)) and value:
                if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
                    if labels and len(labels) == len(value):
                        out.extend(f"{path}[{label}]" for label in labels)
                    else:
                        out.extend(f"{path}[{i}]" for i in range(min(len(value), 4)))
                elif not isinstance(value[0], str):
                    sub_labels = labels if labels and len(labels) == len(value) else None
                    for i, item in enumerate(value[:4]):
                        tag = sub_labels[i] if sub_labels else str(i)
                        walk(item, f"{path}[{tag}]", level + 1)
            elif value is not None and not isinstance(value, (str, bytes)):
                walk(value, path, level + 1)

    walk(message, "", 0)
    return out


def iter_decoded(path: str | Path, topics: list[str]) -> Iterator[tuple[Channel, Any, Any]]:
    """(channel, message record, decoded message) for the given topics, in file order.

    Damaged chunks are skipped and a truncated file ends early (see mcap_scan); a message that
    its decoder cannot read raises LogError.
    """
    p = Path(path)
    decoders = _Decoders()
    with _open(p) as f:
        for schema, channel, message in scan(f, ScanReport(), set(topics)):
            try:
                decoded = decoders.decoder(schema, channel)(message.data)
            except LogError as err:
                msg = f"{p}: {err}"
                raise LogError(msg) from err
            except Exception as err:
                msg = (
                    f"{p}: cannot decode a {channel.topic} message at "
                    f"{message.log_time * 1e-9:.6f} s ({type(err).__name__}: {err})"
                )
                raise LogError(msg[:400]) from err
            yield channel, message, decoded


def read_signals(
    path: str | Path,
    selectors: list[Selector],
    time_source: str = "auto",
    *,
    fast: bool = True,
    info: LogInfo | None = None,
    scan: LogScan | None = None,
    latency_of: Selector | None = None,
) -> list[Signal]:
    """Extract each selector's values and times from a log (and, for ``latency_of``, its
    messages' log_time - time: :class:`Signal`).

    Common layouts (JointState, Float64/32 in CDR) are read by the columnar reader; everything
    else, and any message it cannot parse, by the stock decoders, with the same result.
    ``scan`` (from :func:`scan_log`) saves the pass over the file when it holds the columns.

    Raises
    ------
    SelectorError
        A topic is missing (the message lists the topics) or a field does not exist (the message
        lists the numeric fields of that topic and an example selector).
    LogError
        The file cannot be read.
    """
    _check_time_source(time_source)
    columns = None
    if scan is not None:
        info = scan.info
        if (
            scan.time_source == time_source
            and all(sel in scan.selectors for sel in selectors)
            and scan.latency_of == latency_of
        ):
            columns = scan.columns
    if info is None:  # one pass for the facts and the columns together
        scan = scan_log(path, selectors if fast else [], time_source, latency_of)
        info, columns = scan.info, (scan.columns if fast else None)
    for sel in selectors:
        if info.channel(sel.topic) is None:
            available = ", ".join(c.topic for c in info.channels) or "none"
            fields = [f for fs in suggest_selectors(info, path).values() for f in fs]
            example = f"; e.g. {fields[0]}" if fields else ""
            msg = (
                f"{info.path}: no topic {sel.topic!r} (selector {sel}); topics: "
                f"{available}{example}"
            )
            raise SelectorError(msg)
    if fast:
        signals = _read_fast(Path(path), info, selectors, time_source, columns, latency_of)
        if signals is not None:
            return signals
    return _read_stock(path, info, selectors, time_source, latency_of)


def _read_fast(
    path: Path,
    info: LogInfo,
    selectors: list[Selector],
    time_source: str,
    columns: dict[Selector, Any] | None = None,
    latency_of: Selector | None = None,
) -> list[Signal] | None:
    """The columnar path; None when some selector's layout is not supported."""
    if columns is None:
        columns = _scan_all(path, _plans(selectors), time_source, latency_of)[1]
    if any(columns[sel].unparsed for sel in selectors):
        return None
    out = []
    stamps_ns: list[NDArray[np.int64]] = []
    shared: dict[str, NDArray[np.int64]] = {}
    for sel in selectors:
        col = columns[sel]
        if col.no_header:
            msg = f"{info.path}: {sel.topic} has no header.stamp; use --time publish"
            raise SelectorError(msg)
        src = next(iter(col.sources)) if len(col.sources) == 1 else "mixed"
        t, values = col.take_arrays()
        if values.size == 0:
            msg = f"{info.path}: topic {sel.topic} has no messages"
            raise SelectorError(msg)
        # fields of one topic share their times: keep one array (and let align see that)
        same = shared.get(sel.topic)
        if same is not None and (_same_memory(same, t) or np.array_equal(same, t)):
            t = same
        shared.setdefault(sel.topic, t)
        latency = col.latency.view() if col.latency is not None and sel == latency_of else None
        out.append(Signal(sel, np.zeros(0), values, src, latency_s=latency))
        stamps_ns.append(t)
    return _relative(out, stamps_ns)


def _read_stock(
    path: str | Path,
    info: LogInfo,
    selectors: list[Selector],
    time_source: str,
    latency_of: Selector | None = None,
) -> list[Signal]:
    """Decode every message with the stock decoders and resolve the selectors."""
    topics = sorted({s.topic for s in selectors})
    times: list[list[float]] = [[] for _ in selectors]
    logs: list[list[int]] = [[] for _ in selectors]
    values: list[list[float]] = [[] for _ in selectors]
    sources: list[set[str]] = [set() for _ in selectors]
    for channel, message, decoded in iter_decoded(path, topics):
        stamp = _stamp_ns(decoded)
        for i, sel in enumerate(selectors):
            if sel.topic != channel.topic:
                continue
            try:
                value = resolve(decoded, sel.path)
            except (KeyError, IndexError, AttributeError, TypeError) as err:
                fields = ", ".join(numeric_paths(decoded)) or "none"
                msg = (
                    f"{info.path}: selector {sel} does not match {channel.topic} ({err}); "
                    f"numeric fields there: {fields}; e.g. {channel.topic}.{_first(decoded)}"
                )
                raise SelectorError(msg) from err
            try:
                number = float(value)  # type: ignore[arg-type]
            except (TypeError, ValueError) as err:
                msg = (
                    f"{info.path}: selector {sel} gives {type(value).__name__}, not a number; "
                    f"e.g. {channel.topic}.{_first(decoded)}"
                )
                raise SelectorError(msg) from err
            if time_source == "header" or (time_source == "auto" and stamp is not None):
                if stamp is None:
                    msg = f"{info.path}: {channel.topic} has no header.stamp; use --time publish"
                    raise SelectorError(msg)
                t, src = stamp, "header"
            elif time_source == "publish" or (time_source == "auto" and message.publish_time):
                t, src = message.publish_time, "publish"
            else:
                t, src = message.log_time, "log"
            times[i].append(t)
            if sel == latency_of:
                logs[i].append(message.log_time)
            values[i].append(number)
            sources[i].add(src)
    out = []
    for i, sel in enumerate(selectors):
        if not values[i]:
            msg = f"{info.path}: topic {sel.topic} has no messages"
            raise SelectorError(msg)
        src = sources[i].pop() if len(sources[i]) == 1 else "mixed"
        latency = None
        if sel == latency_of:
            delay = np.asarray(logs[i], dtype=np.int64) - np.asarray(times[i], dtype=np.int64)
            latency = delay.astype(np.float64) * 1e-9
        out.append(
            Signal(
                sel,
                np.zeros(0),
                np.asarray(values[i], dtype=np.float64),
                src,
                latency_s=latency,
            )
        )
    return _relative(out, [np.asarray(t, dtype=np.int64) for t in times])


def _relative(signals: list[Signal], times_ns: list[NDArray[np.int64]]) -> list[Signal]:
    """Put the signals' times (integer ns) on one origin, the earliest time, in seconds.

    Signals whose integer times are one array get one array of seconds.
    """
    from camplat_ident.io.columnar_kernels import seconds_since

    origin = min(int(t.min()) for t in times_ns if t.size)
    seconds: dict[int, NDArray[np.float64]] = {}
    out = []
    for sig, t in zip(signals, times_ns, strict=True):
        if id(t) not in seconds:
            seconds[id(t)] = seconds_since(np.ascontiguousarray(t, dtype=np.int64), origin)
        out.append(dataclasses.replace(sig, time_s=seconds[id(t)], origin_ns=origin))
    return out


def _first(decoded: Any) -> str:
    paths = numeric_paths(decoded)
    return paths[0] if paths else "data"


def suggest_selectors(info: LogInfo, path: str | Path) -> dict[str, list[str]]:
    """Candidate selectors per topic from the first message of each topic.

    Topics whose messages cannot be decoded (unknown encoding, damaged data) get no suggestion
    instead of failing: ``info`` must describe any readable log.
    """
    first = _first_decoded(path, {c.topic for c in info.channels if c.count > 0})
    out: dict[str, list[str]] = {}
    for channel in info.channels:
        if channel.count == 0 or channel.topic not in first:
            continue
        paths = numeric_paths(first[channel.topic])
        if paths:
            out[channel.topic] = [f"{channel.topic}.{p}" for p in paths]
    return out


def _first_decoded(path: str | Path, topics: set[str]) -> dict[str, Any]:
    """The first message of each topic, decoded, in one pass that ends when every topic has
    one (:func:`iter_decoded`'s order and damage handling); a topic whose first message cannot
    be decoded has none."""
    p = Path(path)
    found: dict[str, Any] = {}
    failed: set[str] = set()
    if not topics:
        return found
    try:
        stream = _open(p)
    except LogError:
        return found
    decoders = _Decoders()
    with stream as f:
        for schema, channel, message in scan(f, ScanReport(), topics):
            topic = channel.topic
            if topic in found or topic in failed:
                continue
            try:
                found[topic] = decoders.decoder(schema, channel)(message.data)
            except Exception:  # as iter_decoded's LogError: no suggestion
                failed.add(topic)
            if len(found) + len(failed) == len(topics):
                break
    return found


def guess_selectors(fields: Sequence[str]) -> tuple[str | None, str | None]:
    """The likely angle and current among candidate selectors (:func:`suggest_selectors`): a
    JointState's position and effort, else a field named like an angle (position, angle) and
    one named like a current (effort, current); None where there is none."""

    def first(*names: str) -> str | None:
        return next((f for name in names for f in fields if name in f), None)

    angle = first(".position[") or first("position", "angle")
    current = first(".effort[") or first("effort", "current")
    return angle, (current if current != angle else None)


def expand_logs(paths: Sequence[str | Path]) -> list[Path]:
    """Paths as given, a folder standing for the .mcap files in it (sorted by name). An fsspec
    URL (s3://, memory://, ...; :mod:`camplat_ident.io.remote`) stays a URL (a ``str``), a
    folder URL stands for its .mcap files; ``file://`` is a path."""
    from camplat_ident.io.remote import expand_url, is_url, local_path

    out: list[Path] = []
    for raw in paths:
        if isinstance(raw, str) and is_url(raw):
            local = local_path(raw)
            if local is None:
                out.extend(expand_url(raw))  # type: ignore[arg-type]  # URLs stay strings
                continue
            raw = local
        p = Path(raw)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                msg = f"{p}: folder holds no .mcap file"
                raise DataError(msg)
            out.extend(found)
        else:
            out.append(p)
    return out


def km_from_metadata(info: LogInfo) -> float | None:
    """km from the log's ``camplat_ident`` metadata (``km`` or ``truth.km``), if any."""
    meta = info.camplat_metadata()
    for value in (
        meta.get("km"),
        (meta.get("truth") or {}).get("km") if isinstance(meta.get("truth"), dict) else None,
    ):
        try:
            km = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            continue
        if math.isfinite(km) and km > 0:
            return km
    return None
