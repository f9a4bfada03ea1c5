"""The fleet engine: logs as fsspec URLs and the per-log work on a Dask cluster give the
serial run's results bit for bit."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")
fsspec = pytest.importorskip("fsspec")

from camplat_ident import fleet  # noqa: E402
from camplat_ident.pipeline import AnalysisResult, AnalyzeOptions, analyze_logs  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SHORT = ROOT / "sample_logs" / "paper_2c_json.mcap"
OPTIONS = AnalyzeOptions(max_rows=2000)


def _logs(tmp_path: Path) -> list[Path]:
    paths = []
    for name in ("a.mcap", "b.mcap"):
        paths.append(tmp_path / name)
        shutil.copy(SHORT, paths[-1])
    return paths


def _same(a: AnalysisResult, b: AnalysisResult) -> None:
    assert len(a.segments) == len(b.segments)
    for x, y in zip(a.segments, b.segments, strict=True):
        assert x.estimate == y.estimate and x.std == y.std and x.bounds == y.bounds
        np.testing.assert_array_equal(x.replay.outputs, y.replay.outputs)
    assert [c.summary_entry()["estimate"] for c in a.configurations] == [
        c.summary_entry()["estimate"] for c in b.configurations
    ]


def test_memory_urls_on_a_cluster_equal_the_serial_run(tmp_path: Path) -> None:
    """A folder URL of fsspec's memory filesystem, read by the workers of an in-process
    cluster (threads: they share the memory filesystem)."""
    from distributed import LocalCluster

    paths = _logs(tmp_path)
    memory = fsspec.filesystem("memory")
    for p in paths:
        memory.pipe(f"/fleet/{p.name}", p.read_bytes())
    serial = analyze_logs(paths, OPTIONS)
    with LocalCluster(
        n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
    ) as cluster:
        remote = analyze_logs(["memory://fleet/"], OPTIONS, scheduler=cluster.scheduler_address)
    _same(serial, remote)
    assert [s.log for s in remote.segments] == ["memory://fleet/a.mcap", "memory://fleet/b.mcap"]
    assert [f.path for f in remote.logs] == ["memory://fleet/a.mcap", "memory://fleet/b.mcap"]
    memory.rm("/fleet", recursive=True)


def test_local_cluster_equals_jobs_and_serial(tmp_path: Path) -> None:
    paths = _logs(tmp_path)
    serial = analyze_logs(paths, OPTIONS)
    _same(serial, analyze_logs(paths, OPTIONS, jobs=2))
    _same(serial, analyze_logs(paths, OPTIONS, jobs=2, scheduler="local"))


def test_unreachable_scheduler_and_missing_url_are_one_line_errors(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from cli.main import app

    monkeypatch.setattr(fleet, "CONNECT_TIMEOUT_S", 1.0)
    runner = CliRunner()
    out = tmp_path / "out"
    bad = runner.invoke(
        app, ["analyze", str(SHORT), "-o", str(out), "--scheduler", "tcp://127.0.0.1:9"]
    )
    assert bad.exit_code == 2, bad.output
    assert bad.output.count("\n") == 1 and "cannot reach the scheduler" in bad.output
    missing = runner.invoke(app, ["analyze", "memory://nowhere/x.mcap", "-o", str(out)])
    assert missing.exit_code == 1 and "memory://nowhere/x.mcap: no such file" in missing.output
    assert not out.exists()
