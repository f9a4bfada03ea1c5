"""Bad input, damaged logs and safe outputs: every case ends in a one-line error or a warning."""

from __future__ import annotations

import dataclasses
import json
import math
import random
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner, Result

from camplat_ident import EstimatorOptions, replay
from camplat_ident.analysis.assess import SATURATION_FRACTION, data_options
from camplat_ident.errors import CamplatError
from camplat_ident.io.mcap_read import read_info
from camplat_ident.pipeline import AnalyzeOptions, analyze_logs
from cli.main import app
from tests import log_factory as lf
from tests.conftest import AXIS

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "sample_logs" / "paper_2c_4c.mcap"
CONFORMANCE = ROOT.parent / "shared" / "datasets" / "mcap-conformance"
runner = CliRunner()


def one_line_error(result: Result, name: str) -> str:
    assert result.exit_code == 1, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)
    lines = result.stderr.strip().splitlines()
    assert len(lines) >= 1
    last = lines[-1]
    assert last.startswith(f"error: {name}"), last
    assert "Traceback" not in result.output
    return last


def js_log(
    path: Path,
    time_s: np.ndarray,
    angle: np.ndarray,
    current: np.ndarray,
    chunk_bytes: int = 1 << 20,
    log_time_ns: np.ndarray | None = None,
) -> None:
    lf.joint_state_log(
        path,
        time_s,
        angle,
        current,
        metadata={"camplat_ident": {"km": "0.1"}},
        chunk_bytes=chunk_bytes,
        log_time_ns=log_time_ns,
    )


@pytest.mark.parametrize("kind", ["missing", "empty", "random", "text", "directory"])
@pytest.mark.parametrize("command", ["info", "analyze"])
def test_unusable_files(tmp_path: Path, kind: str, command: str) -> None:
    path = tmp_path / f"{kind}.mcap"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "random":
        path.write_bytes(random.Random(1).randbytes(5000))
    elif kind == "text":
        path.write_text("time,angle\n0,1\n")
    elif kind == "directory":
        path.mkdir()
    args = [command, str(path)] + (["--out", str(tmp_path / "out")] if command == "analyze" else [])
    line = one_line_error(runner.invoke(app, args), str(path))
    expected = {
        "missing": "no such file",
        "empty": "empty file",
        "random": "not an MCAP",
        "text": "not an MCAP",
        "directory": "directory",
    }[kind]
    assert expected in line
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


@pytest.mark.slow
def test_truncated_log_is_analysed_up_to_the_cut(tmp_path: Path) -> None:
    data = SAMPLE.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.5)])
    out = tmp_path / "out"
    result = runner.invoke(app, ["analyze", str(cut), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    integrity = summary["logs"][0]["integrity"]
    assert integrity["truncated"] is True
    assert 5.0 < integrity["recovered_until_s"] < 30.0
    assert any("truncated" in w and "recovered" in w for w in summary["warnings"])
    assert summary["segments"][0]["label"] == "2c"
    info = runner.invoke(app, ["info", str(cut)])
    assert info.exit_code == 0


def test_damaged_chunk_is_skipped_and_reported(tmp_path: Path) -> None:
    exp = lf.experiment(8.0, seed=2)
    sim = exp.segments[0].sim
    path = tmp_path / "log.mcap"
    js_log(path, sim.time_s, sim.angle_rad, sim.current_a, chunk_bytes=64 * 1024)
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0x10  # one bit flip inside a compressed chunk
    path.write_bytes(bytes(raw))
    info = read_info(path)
    assert len(info.scan.damaged_chunks) == 1
    start, end, _ = info.scan.damaged_chunks[0]
    assert 0 < start < end
    result = analyze_logs([path], AnalyzeOptions())
    facts = result.logs[0]
    assert facts.integrity["damaged_chunks"] == [[start * 1e-9, end * 1e-9]]
    assert any("damaged chunk skipped" in w for w in result.warnings)
    # the missing messages make a gap: both sides are analysed, nothing damaged is used
    assert facts.counts["angle_nonfinite"] == 0
    kept = info.channels[0].count
    assert kept < sim.angle_rad.size


@pytest.mark.parametrize(
    ("selector", "message", "code"),
    [  # a malformed selector is a usage error (2); one the log does not have, a data error (1)
        ("nodot", "no field after the topic", 2),
        ("/js.", "cannot read field", 2),
        ("/js.position[]", "cannot read field", 2),
        ('"/js.position', "unterminated quoted topic", 2),
        ("/js.position[yaw", "cannot read field", 2),
        ("/nope.data", "no topic '/nope'", 1),
        ("/js.position[pitch]", "no entry named 'pitch'", 1),
        ("/js.name[0]", "not a number", 1),
    ],
)
def test_malformed_or_missing_selectors(
    tmp_path: Path, selector: str, message: str, code: int
) -> None:
    exp = lf.experiment(2.0)
    sim = exp.segments[0].sim
    path = tmp_path / "log.mcap"
    js_log(path, sim.time_s, sim.angle_rad, sim.current_a)
    result = runner.invoke(
        app,
        [
            "analyze",
            str(path),
            "--angle",
            selector,
            "--current",
            "/js.effort[yaw]",
            "--out",
            str(tmp_path / "out"),
        ],
    )
    assert result.exit_code == code
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith("error: ") and message in line, line
    assert "e.g. " in line  # what exists, and an example selector
    assert "/js" in line or "TOPIC.FIELD" in line


@pytest.mark.slow
def test_bad_samples_are_counted_and_never_reach_the_summary(tmp_path: Path) -> None:
    exp = lf.experiment(8.0, seed=3)
    sim = exp.segments[0].sim
    t, a, c = sim.time_s.copy(), sim.angle_rad.copy(), sim.current_a.copy()
    a[1000:1010] = np.nan
    c[2000] = np.inf
    t[3000] = t[2999]  # a duplicate stamp
    order = np.arange(t.size)
    order[4000], order[4001] = 4001, 4000  # two messages out of order
    path = tmp_path / "bad.mcap"
    # recorded in this order: the header stamps of two messages run backwards
    js_log(path, t[order], a[order], c[order], log_time_ns=np.arange(t.size) * 1_000_000)
    out = tmp_path / "out"
    result = runner.invoke(app, ["analyze", str(path), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    text = (out / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    summary = json.loads(text)
    counts = summary["logs"][0]["counts"]
    assert counts["angle_nonfinite"] == 10
    assert counts["current_nonfinite"] == 1
    assert counts["angle_duplicate"] == 1
    assert counts["angle_backwards"] == 1
    seg = summary["segments"][0]
    assert seg["estimate"]["J"] == pytest.approx(0.002, rel=0.1)


@pytest.mark.slow
def test_wraparound_stuck_encoder_and_saturation_are_reported(tmp_path: Path) -> None:
    exp = lf.experiment(8.0, seed=4)
    sim = exp.segments[0].sim
    a = sim.angle_rad + 3.0  # near pi: the wrapped encoder jumps by one turn
    wrapped = (a + math.pi) % (2 * math.pi) - math.pi
    path = tmp_path / "wrap.mcap"
    js_log(path, sim.time_s, wrapped, sim.current_a)
    plain = analyze_logs([path], AnalyzeOptions())
    assert any("wraps around" in w for w in plain.warnings)
    path_ref = tmp_path / "unwrapped.mcap"
    js_log(path_ref, sim.time_s, a, sim.current_a)
    ref = analyze_logs([path_ref], AnalyzeOptions())  # never wrapped: the same estimates
    assert not any("wraps around" in w for w in ref.warnings)
    for name in ("J", "d", "tau_c", "tau_u"):
        assert plain.segments[0].estimate[name] == pytest.approx(
            ref.segments[0].estimate[name], rel=1e-6
        )
    assert ref.segments[0].estimate["J"] == pytest.approx(0.002, rel=0.1)
    stuck = sim.angle_rad.copy()
    stuck[4000:5000] = stuck[4000]
    limit = float(np.percentile(np.abs(sim.current_a), 97))  # a drive limit: 3 % saturate
    current = np.clip(sim.current_a, -limit, limit)
    current[4000:5000] = 0.9 * limit
    path2 = tmp_path / "stuck.mcap"
    js_log(path2, sim.time_s, stuck, current)
    result = analyze_logs([path2], AnalyzeOptions())
    text = " ".join(result.warnings)
    assert "stuck encoder" in text
    assert f"saturates at +-{limit:.4g}" in text
    # the gate skips the saturated samples: its threshold sits just below the limit, and the
    # replay gates more samples with it than without it
    opts = data_options(EstimatorOptions(), stuck, AXIS.sample_time_s, current)
    assert opts.gate.saturation_current_a == pytest.approx(SATURATION_FRACTION * limit)
    no_gate = dataclasses.replace(
        opts, gate=dataclasses.replace(opts.gate, saturation_current_a=math.inf)
    )
    gated = replay(stuck, current, AXIS, opts, stride=stuck.size).counters.n_gated
    ungated = replay(stuck, current, AXIS, no_gate, stride=stuck.size).counters.n_gated
    at_limit = int((np.abs(current) >= SATURATION_FRACTION * limit).sum())
    assert gated - ungated >= 0.5 * at_limit


@pytest.mark.slow
@pytest.mark.skipif(not CONFORMANCE.is_dir(), reason="../shared/datasets/mcap-conformance absent")
def test_conformance_files_work_or_fail_in_one_line(tmp_path: Path) -> None:
    files = sorted(CONFORMANCE.rglob("*.mcap"))
    assert len(files) == 416
    outcomes = {"ok": 0, "error": 0}
    for path in files:
        for args in (
            ["info", str(path)],
            ["analyze", str(path), "--out", str(tmp_path / "o"), "--quiet"],
        ):
            result = runner.invoke(app, args)
            assert result.exception is None or isinstance(result.exception, SystemExit), (
                path,
                args[0],
                repr(result.exception),
            )
            if result.exit_code == 0:
                outcomes["ok"] += 1
            else:
                assert result.exit_code == 1, (path, result.output)
                lines = result.stderr.strip().splitlines()
                assert lines and lines[-1].startswith("error: "), (path, result.output)
                outcomes["error"] += 1
    assert outcomes["ok"] >= 416  # info reads every conformance file


@pytest.mark.slow
def test_fuzzed_logs_raise_only_the_projects_errors(tmp_path: Path) -> None:
    exp = lf.experiment(1.5, seed=5)
    sim = exp.segments[0].sim
    base = tmp_path / "base.mcap"
    js_log(base, sim.time_s, sim.angle_rad, sim.current_a, chunk_bytes=8 * 1024)
    data = base.read_bytes()
    rng = random.Random(7)
    outcomes = set()
    for i in range(150):
        raw = bytearray(data)
        kind = i % 3
        if kind == 0:
            for _ in range(rng.randint(1, 8)):
                raw[rng.randrange(len(raw))] = rng.randrange(256)
        elif kind == 1:
            raw = raw[: rng.randrange(8, len(raw))]
        else:
            start = rng.randrange(8, len(raw) - 64)
            raw[start : start + 64] = rng.randbytes(64)
        path = tmp_path / f"f{i}.mcap"
        path.write_bytes(bytes(raw))
        try:
            read_info(path)
            analyze_logs([path], AnalyzeOptions())
            outcomes.add("ok")
        except CamplatError:
            outcomes.add("error")
    assert outcomes == {"ok", "error"}


def test_exit_codes_are_documented() -> None:
    readme = (ROOT / "README.md").read_text()
    assert "0 success, 1 input or data error, 2 usage error" in readme


COUNT = 2 * math.pi / 65536  # one count of a 16-bit encoder


def test_a_stuck_stretch_with_a_dither_and_a_dropout_is_one_stretch() -> None:
    """A 100 Hz encoder stuck from 63.264 to 65.128 s, one count up for 64.216 and 64.226 s
    (the stretch a real joint log reported as 63.264-64.206 and 64.236-65.128 s) and with
    40 ms of lost messages later: one stretch. A crawl of one count every 0.3 s, each level
    under 0.5 s, is none: the stretch spans one count, not one count at a time."""
    from camplat_ident.pipeline.reading import stuck_stretches

    t = np.round(np.arange(6000, 6700) * 0.01, 9)  # 60.00 .. 66.99 s
    angle = 1000 * COUNT + np.sin(t) * 0.3  # moving, then stuck
    stuck = (t >= 63.264 - 1e-9) & (t <= 65.128 + 1e-9)
    angle[stuck] = 1234 * COUNT
    angle[(t > 64.21) & (t < 64.23)] = 1235 * COUNT  # the single-count dither
    keep = ~((t > 64.6) & (t < 64.65))  # the dropout
    t, angle = t[keep], angle[keep]
    found = [(float(t[a]), float(t[b - 1])) for a, b in stuck_stretches(t, angle)]
    assert found == [pytest.approx((63.27, 65.12), abs=1e-9)]  # 63.264 -> the 63.27 sample
    crawl_t = np.arange(1000) * 0.01
    crawl = (np.arange(1000) // 30) * COUNT  # one count up every 30 samples
    assert stuck_stretches(crawl_t, crawl) == []
    crawl[400:460] = crawl[400]  # but 0.6 s on one level is a stretch
    assert [(int(a), int(b)) for a, b in stuck_stretches(crawl_t, crawl)] == [(390, 460)]


@pytest.mark.slow
def test_the_report_lists_a_stuck_encoder_once(tmp_path: Path) -> None:
    """The stuck-encoder warning of a log appears once in report.html, with the log's path
    (the run's copy of the log's warnings is not listed again without it)."""
    import html

    from camplat_ident.report.outputs import write_outputs

    exp = lf.experiment(8.0, seed=4)
    sim = exp.segments[0].sim
    angle = sim.angle_rad.copy()
    current = sim.current_a.copy()
    angle[4000:5000] = angle[4000] + 20 * COUNT  # stuck away from where it was
    angle[4400:4402] += COUNT  # a one-count dither inside the stretch
    current[4000:5000] = 0.9 * float(np.percentile(np.abs(sim.current_a), 97))
    path = tmp_path / "stuck.mcap"
    js_log(path, sim.time_s, angle, current)
    result = analyze_logs([path], AnalyzeOptions())
    stuck = [w for w in result.logs[0].warnings if "stuck encoder" in w]
    t0 = sim.time_s[4000] - sim.time_s[0]
    assert stuck == [
        f"angle does not change from {t0:.3f} to {t0 + 0.999:.3f} s while the "
        "current is large: stuck encoder?"
    ]
    write_outputs(result, tmp_path / "out")
    text = html.unescape((tmp_path / "out" / "report.html").read_text())
    assert text.count("stuck encoder") == 1
    assert text.count(f"{path}: {stuck[0]}") == 1
