"""The columnar reader against the stock decoders: same values and times, bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.writer import IndexType

from camplat_ident.io import columnar
from camplat_ident.io.mcap_read import _read_fast, _read_stock, read_info, read_signals
from camplat_ident.io.messages import JOINT_STATE
from camplat_ident.io.selectors import parse_selector
from tests import log_factory as lf

ROOT = Path(__file__).resolve().parent.parent
CONFORMANCE = ROOT.parent / "shared" / "datasets" / "mcap-conformance"


def both(path: Path, texts: list[str], time_source: str = "auto") -> None:
    sels = [parse_selector(t) for t in texts]
    info = read_info(path)
    fast = _read_fast(path, info, sels, time_source, latency_of=sels[0])
    assert fast is not None, "the columnar reader should handle these layouts"
    stock = _read_stock(path, info, sels, time_source, latency_of=sels[0])
    for f, s in zip(fast, stock, strict=True):
        np.testing.assert_array_equal(f.values, s.values)
        np.testing.assert_array_equal(f.time_s, s.time_s)
        assert f.origin_ns == s.origin_ns
        assert f.time_source == s.time_source
    assert fast[0].latency_s is not None and stock[0].latency_s is not None
    np.testing.assert_array_equal(fast[0].latency_s, stock[0].latency_s)


def test_epoch_stamps_to_the_nanosecond(tmp_path: Path) -> None:
    """Odd-nanosecond epoch stamps and a recorder latency: the columnar reader keeps every
    nanosecond (it once rounded stamps through float64, 256 ns at 1.7e18 ns)."""
    n = 5000
    rng = np.random.default_rng(1)
    stamp = 1_765_000_000_123_456_789 + np.arange(n, dtype=np.int64) * 1_000_003
    log_time = stamp + rng.integers(200_000, 3_000_000, n)
    path = tmp_path / "epoch.mcap"
    values = rng.normal(size=n)
    lf.joint_state_log(path, np.zeros(n), values, -values, log_time_ns=log_time, stamp_ns=stamp)
    both(path, ["/js.position[yaw]", "/js.effort[yaw]"])
    sel = parse_selector("/js.position[yaw]")
    (angle,) = read_signals(path, [sel], latency_of=sel)
    assert angle.origin_ns == stamp[0] and angle.latency_s is not None
    got = angle.origin_ns + np.rint(angle.time_s * 1e9).astype(np.int64)
    got_log = got + np.rint(angle.latency_s * 1e9).astype(np.int64)
    order = np.argsort(got)  # messages come in log_time order, not in stamp order
    np.testing.assert_array_equal(got[order], stamp)
    np.testing.assert_array_equal(got_log[order], log_time)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper_2c_4c.mcap", "emps_estimation.mcap"])
@pytest.mark.parametrize("time_source", ["auto", "log", "publish"])
def test_sample_logs(name: str, time_source: str) -> None:
    both(
        ROOT / "sample_logs" / name,
        [
            "/camplat/joint_states.position[yaw]",
            "/camplat/joint_states.effort[0]",
            "/camplat/reference.position[yaw]",
        ],
        time_source,
    )


def _variable_joint_states(path: Path, chunked: bool, indexed: bool) -> None:
    """JointStates whose frame ids and joint lists change from message to message, interleaved
    with Float64 and Float32 topics; written by mcap's stock Writer (chunked or not, indexed or
    not) with payloads from mcap-ros2-support's serializer."""
    from mcap.writer import Writer
    from mcap_ros2._dynamic import serialize_dynamic

    sim = lf.experiment(1.0, seed=8).segments[0].sim
    encode_js = serialize_dynamic(JOINT_STATE.name, JOINT_STATE.msgdef)[JOINT_STATE.name]
    encode_64 = serialize_dynamic("std_msgs/msg/Float64", "float64 data\n")["std_msgs/msg/Float64"]
    encode_32 = serialize_dynamic("std_msgs/msg/Float32", "float32 data\n")["std_msgs/msg/Float32"]
    options = {"chunk_size": 4096, "use_chunking": chunked}
    if not indexed:
        options.update(
            index_types=IndexType.NONE,
            use_summary_offsets=False,
            use_statistics=False,
            repeat_channels=False,
            repeat_schemas=False,
        )
    with path.open("wb") as f:
        w = Writer(f, **options)
        w.start(profile="ros2", library="test")
        ids = {}
        for topic, name, text in (
            ("/js", JOINT_STATE.name, JOINT_STATE.msgdef),
            ("/f64", "std_msgs/msg/Float64", "float64 data\n"),
            ("/f32", "std_msgs/msg/Float32", "float32 data\n"),
        ):
            sid = w.register_schema(name, "ros2msg", text.encode())
            ids[topic] = w.register_channel(topic, "cdr", sid)
        for k in range(sim.angle_rad.size):
            t = int(sim.time_s[k] * 1e9) + 17
            names = ["yaw"] if k % 3 else ["pitch_long_name", "yaw", "x"]
            values = [float(sim.angle_rad[k])] if k % 3 else [0.5, float(sim.angle_rad[k]), 1.0]
            js = encode_js(
                {
                    "header": {
                        "stamp": {"sec": t // 10**9, "nanosec": t % 10**9},
                        "frame_id": "f" * (k % 7),
                    },
                    "name": names,
                    "position": values,
                    "velocity": [] if k % 2 else values,
                    "effort": [float(sim.current_a[k])] * len(names),
                }
            )
            w.add_message(ids["/js"], t + 5, js, t + 3, k)
            w.add_message(ids["/f64"], t + 6, encode_64({"data": float(sim.current_a[k])}), t + 4)
            w.add_message(ids["/f32"], t + 7, encode_32({"data": float(sim.angle_rad[k])}), 0)
        w.finish()


@pytest.mark.parametrize(
    ("chunked", "indexed"),
    [(True, True), (True, False), (False, True)],
    ids=["chunked", "unindexed", "unchunked"],
)
def test_variable_layouts_interleaved_channels(
    tmp_path: Path, chunked: bool, indexed: bool
) -> None:
    path = tmp_path / "var.mcap"
    _variable_joint_states(path, chunked, indexed)
    both(path, ["/js.position[yaw]", "/js.effort[yaw]", "/f64.data", "/f32.data"])
    both(path, ["/js.effort[0]", "/f64.data"], "log")
    both(path, ["/f32.data"], "publish")  # publish_time 0 on every message


def test_unsupported_layout_falls_back(tmp_path: Path) -> None:
    path = tmp_path / "dyn.mcap"
    lf.dynamic_joint_states(path, lf.experiment(1.0))
    sel = [parse_selector("/dynamic_joint_states.interface_values[yaw].values[effort]")]
    assert _read_fast(path, read_info(path), sel, "auto") is None
    assert read_signals(path, sel)[0].values.size == 1000


@pytest.mark.skipif(not CONFORMANCE.is_dir(), reason="../shared/datasets/mcap-conformance absent")
def test_conformance_index_matches_the_stock_reader() -> None:
    """Message counts and log times from the columnar index equal mcap's StreamReader's."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    for path in sorted(CONFORMANCE.rglob("*.mcap")):
        info = read_info(path)
        stock: dict[str, list[int]] = {}
        topics: dict[int, str] = {}
        with path.open("rb") as f:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message) and record.channel_id in topics:
                    stock.setdefault(topics[record.channel_id], []).append(record.log_time)
        ours = {c.topic: c for c in info.channels if c.count}
        assert set(ours) == set(stock), path
        for topic, times in stock.items():
            assert ours[topic].count == len(times), (path, topic)
            assert ours[topic].first_ns == min(times), (path, topic)


def test_index_records_on_a_damaged_buffer() -> None:
    buf = np.frombuffer(bytes([5]) + (10**6).to_bytes(8, "little") + b"xx", dtype=np.uint8)
    cid, lt, pt, st, ln = (np.empty(4, dtype=np.int64) for _ in range(5))
    definitions = np.zeros(1, dtype=np.int64)
    assert columnar.index_records(buf, cid, lt, pt, st, ln, definitions) == -1


@pytest.mark.parametrize("workers", [0, 1, 3])
def test_chunks_opened_in_threads_give_the_same_columns(tmp_path: Path, workers: int) -> None:
    """Decompressing ahead in threads changes nothing, also on a cut and a damaged log."""
    from camplat_ident.io.mcap_scan import ScanReport

    good = ROOT / "sample_logs" / "paper_2c_4c.mcap"
    data = bytearray(good.read_bytes())
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(bytes(data[: len(data) // 2]))
    damaged = tmp_path / "damaged.mcap"
    data[len(data) // 3] ^= 0xFF
    damaged.write_bytes(bytes(data))
    sels = (parse_selector("/camplat/joint_states.position[yaw]"),)
    for path in (good, cut, damaged):
        results = []
        for w in (0, workers):
            report = ScanReport()
            with path.open("rb") as f:
                cols, _ = columnar.read_columns(f, {sels[0].topic: sels}, report, workers=w)
            t, v = cols[sels[0]].take_arrays()
            results.append((t, v, report.damaged_chunks, report.stop_reason, report.messages))
        np.testing.assert_array_equal(results[0][0], results[1][0])
        np.testing.assert_array_equal(results[0][1], results[1][1])
        assert results[0][2:] == results[1][2:]


def test_crc32_is_zlibs() -> None:
    import zlib

    from camplat_ident.io.crc import crc32

    data = np.random.default_rng(0).integers(0, 256, 1 << 20, dtype=np.uint8).tobytes()
    assert crc32(data) == zlib.crc32(data)
    assert crc32(data[:7], 0) == zlib.crc32(data[:7])
    assert crc32(data[5:], crc32(data[:5])) == zlib.crc32(data)  # running, as the writer uses


def test_column_shares_times_only_while_they_agree() -> None:
    """A follower column keeps the leader's times while every chunk gave both the same array,
    and its own copy from the first chunk that did not (or that it missed)."""
    rng = np.random.default_rng(2)
    leader, same, apart, gap = (columnar.Column() for _ in range(4))
    for col in (same, apart, gap):
        col.leader = leader
    expected: dict[int, list[np.ndarray]] = {id(c): [] for c in (leader, same, apart, gap)}
    for k in range(6):
        t = np.sort(rng.integers(0, 10**9, 50))
        v = rng.normal(size=50)
        leader.add(t, v)
        same.add(t, v, t)
        other = t if k < 3 else t.copy()  # equal values, another array: no longer shared
        apart.add(other, v, t)
        if k != 2:  # misses a chunk: must not go on sharing
            gap.add(t, v, t)
        for col in (leader, same, apart):
            expected[id(col)].append(t)
        if k != 2:
            expected[id(gap)].append(t)
    assert same.leader is leader and apart.leader is None and gap.leader is None
    for col in (leader, same, apart, gap):
        times, values = col.take_arrays()
        np.testing.assert_array_equal(times, np.concatenate(expected[id(col)]))
        assert values.size == times.size


def test_seconds_since_is_the_numpy_expression() -> None:
    t = np.random.default_rng(4).integers(1_700_000_000 * 10**9, 1_700_000_100 * 10**9, 10_000)
    origin = int(t.min())
    expected = (t - origin).astype(np.float64) * 1e-9
    np.testing.assert_array_equal(columnar.seconds_since(t, origin), expected)


@pytest.mark.slow
def test_a_selector_given_twice_is_read_once(tmp_path: Path) -> None:
    """The same field as angle and reference (or a repeated selector) reads as the stock
    decoders read it, and analyze runs (it recursed on its own shared times)."""
    from typer.testing import CliRunner

    from cli.main import app

    log = ROOT / "sample_logs" / "paper_2c_4c.mcap"
    both(log, ["/camplat/reference.position[yaw]", "/camplat/reference.position[yaw]"])
    result = CliRunner().invoke(
        app,
        [
            "analyze",
            str(log),
            "--angle",
            "/camplat/reference.position[yaw]",
            "--current",
            "/camplat/joint_states.effort[yaw]",
            "--out",
            str(tmp_path / "out"),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "out" / "summary.json").exists()


def test_median_interval_in_time_order(tmp_path: Path) -> None:
    """Messages logged with pairs swapped (1, 0, 3, 2, ... ms) still show their rate."""
    from mcap.writer import Writer

    path = tmp_path / "swapped.mcap"
    with path.open("wb") as f:
        w = Writer(f, chunk_size=16384)
        w.start(profile="", library="test")
        cid = w.register_channel("/swapped", "json", 0)
        for k in range(4000):
            t = 10**9 + (k ^ 1) * 1_000_000
            w.add_message(cid, t, b"{}", t)
        w.finish()
    info = read_info(path)
    assert info.channel("/swapped").rate_hz == pytest.approx(1000.0)


def test_writer_takes_read_only_and_writable_payloads(tmp_path: Path) -> None:
    from camplat_ident.io.mcap_write import ChannelData, write_mcap
    from camplat_ident.io.messages import Payloads

    stamp = np.arange(10, dtype=np.int64)
    channels = []
    for k, writable in enumerate((True, False)):
        data = np.frombuffer(bytes(range(40)), dtype=np.uint8)
        data = data.copy() if writable else data
        payloads = Payloads(data, np.arange(0, 41, 4, dtype=np.int64))
        channels.append(ChannelData(f"/t{k}", "json", "", "", b"", stamp, stamp, payloads))
    write_mcap(tmp_path / "mixed.mcap", channels)
    info = read_info(tmp_path / "mixed.mcap")
    assert [c.count for c in info.channels] == [10, 10]


@pytest.mark.slow
def test_python_index_gives_the_compiled_facts(tmp_path: Path) -> None:
    """read_info indexes small logs in Python (no numba): the same channels, counts, times,
    median intervals, metadata and damage report as the compiled pass, on whole, cut,
    bit-flipped and overwritten logs, with loose (unchunked) messages too."""
    import random

    from camplat_ident.errors import CamplatError
    from camplat_ident.io.mcap_read import _scan_all

    def facts(path: Path, compiled: bool) -> object:
        try:
            info = _scan_all(path, {}, compiled=compiled)[0]
        except CamplatError as err:
            return str(err)
        return info.channels, info.metadata, info.profile, info.library, vars(info.scan)

    logs = sorted((ROOT / "sample_logs").glob("*.mcap"))
    _variable_joint_states(tmp_path / "loose.mcap", chunked=False, indexed=False)
    logs.append(tmp_path / "loose.mcap")
    data = (ROOT / "sample_logs" / "paper_2c_json.mcap").read_bytes()
    rng = random.Random(3)
    for i in range(30):
        raw = bytearray(data)
        if i % 3 == 0:
            raw[rng.randrange(len(raw))] ^= 1 << rng.randrange(8)
        elif i % 3 == 1:
            raw = raw[: rng.randrange(8, len(raw))]
        else:
            start = rng.randrange(8, len(raw) - 64)
            raw[start : start + 64] = rng.randbytes(64)
        logs.append(tmp_path / f"f{i}.mcap")
        logs[-1].write_bytes(bytes(raw))
    for path in logs:
        assert facts(path, compiled=False) == facts(path, compiled=True), path


def test_python_indexer_is_the_compiled_one() -> None:
    """The two record indexers on a real chunk's records, cut and overwritten anywhere."""
    import random

    from mcap.records import Chunk

    from camplat_ident.io.columnar import (
        _index_records_python,
        _open_chunk,
        iter_top_records,
    )

    with (ROOT / "sample_logs" / "paper_2c_4c.mcap").open("rb") as f:
        chunk = next(r for r in iter_top_records(f) if isinstance(r, Chunk))
    records = _open_chunk(chunk)
    assert isinstance(records, bytes)
    rng = random.Random(5)
    counts = set()
    for i in range(40):
        raw = bytearray(records)
        if i % 2:
            raw = raw[: rng.randrange(len(raw))]
        else:
            start = rng.randrange(len(raw) - 16)
            raw[start : start + 16] = rng.randbytes(16)
        buf = np.frombuffer(bytes(raw), dtype=np.uint8)
        outs = []
        for index in (_index_records_python, columnar.index_records):
            arrays = np.zeros((5, len(raw) // 31 + 1), dtype=np.int64)
            definitions = np.zeros(1, dtype=np.int64)
            count = index(buf, *arrays, definitions)
            outs.append((count, arrays[:, : max(count, 0)].tolist(), definitions.tolist()))
        assert outs[0] == outs[1], i
        counts.add(outs[0][0] < 0)
    assert counts == {True, False}  # damaged and readable buffers both


def test_growing_to_a_projected_size_keeps_the_values() -> None:
    """Growing.extend with a growth factor (the file's projection): the same values as by
    doubling, the capacity at least the factor times the size when it grows."""
    rng = np.random.default_rng(4)
    parts = [rng.normal(size=int(n)) for n in rng.integers(0, 40_000, 30)]
    doubled, projected = columnar.Growing(np.float64), columnar.Growing(np.float64)
    for part in parts:
        doubled.extend(part)
        before = projected.data.size
        projected.extend(part, growth=16.0)
        if projected.data.size != before:
            assert projected.data.size >= 16 * projected.size
    np.testing.assert_array_equal(projected.view(), np.concatenate(parts))
    np.testing.assert_array_equal(doubled.view(), projected.view())


def test_a_chunk_record_is_read_as_mcaps_chunk_read() -> None:
    """_chunk (the records a view of the record) gives Chunk.read's fields, and a record
    whose lengths do not fit is left to Chunk.read (its result or its error)."""
    import io
    import struct

    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk

    records = bytes(range(256)) * 40
    body = (
        struct.pack("<QQQII", 5, 9, 12_345, 0xDEADBEEF, 4)
        + b"zstd"
        + struct.pack("<Q", len(records))
        + records
    )
    ours, theirs = columnar._chunk(body), Chunk.read(ReadDataStream(io.BytesIO(body)))
    assert bytes(ours.data) == theirs.data == records
    for name in ("compression", "message_start_time", "message_end_time"):
        assert getattr(ours, name) == getattr(theirs, name)
    assert (ours.uncompressed_size, ours.uncompressed_crc) == (12_345, 0xDEADBEEF)
    cut = body[:-10]  # the records longer than the record: Chunk.read's shortened data
    assert columnar._chunk(cut).data == Chunk.read(ReadDataStream(io.BytesIO(cut))).data


def test_analyze_keeps_numpy_arrays_in_ordinary_pages() -> None:
    """camplat_ident._memory.ordinary_pages (the analyze command calls it): numpy no longer asks for
    transparent huge pages (whose zeroing and compaction cost a long log's pass 0.5 s)."""
    import subprocess
    import sys

    code = (
        "import numpy as np\nfrom camplat_ident._memory import ordinary_pages\n"
        "print(ordinary_pages(), np._core.multiarray._get_madvise_hugepage())"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["True", "False"]
