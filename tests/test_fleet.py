"""The fleet engine: logs as fsspec URLs and the per-log work in processes or on a Dask
cluster. The oracle is each log's own simulated truth: two logs of different configurations
(2c: J = 0.002, 4c: J = 0.006 kg m^2), so a result handed to the wrong log, or two logs'
results swapped, fails the truth check of both; each executor must also give the serial
run's results bit for bit."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")
fsspec = pytest.importorskip("fsspec")

from camplat_ident import fleet  # noqa: E402
from camplat_ident.pipeline import AnalysisResult, AnalyzeOptions, analyze_logs  # noqa: E402
from camplat_ident.simulate.experiment import (  # noqa: E402
    ExperimentOptions,
    load_config,
    run_experiment,
)
from camplat_ident.simulate.log import write_experiment  # noqa: E402
from camplat_ident.simulation.closed_loop import BUILTIN_CONFIGS  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SHORT = ROOT / "sample_logs" / "paper_2c_json.mcap"
OPTIONS = AnalyzeOptions(max_rows=2000)
# file name -> configuration: the heavier axis first in name order, so that neither the
# order of the configurations nor that of the file names alone gives the right pairing
LOGS = {"a.mcap": "4c", "b.mcap": "2c"}
SECONDS = 20.0
# the replay's final estimate against the simulation's truth: J within 5 % (the two truths
# are 3x apart, so a swap is off by -67 % or +200 %), the friction and unbalance within 25 %
# (20 s of the paper profile; tests/test_pipeline.py holds 60 s to 15 %)
REL = {"J": 0.05, "d": 0.25, "tau_c": 0.25, "tau_u": 0.25}


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    folder = tmp_path_factory.mktemp("fleet")
    paths = []
    for seed, (name, config) in enumerate(LOGS.items()):
        exp = run_experiment(
            [load_config(config)], ExperimentOptions(duration_s=SECONDS, seed=seed)
        )
        paths.append(folder / name)
        write_experiment(paths[-1], exp)
    return paths


def _truth(config: str) -> dict[str, float]:
    p = BUILTIN_CONFIGS[config].params
    return {"J": p.J_kgm2, "d": p.d_nms_per_rad, "tau_c": p.tau_c_nm, "tau_u": p.tau_u_nm}


def _each_its_own_truth(result: AnalysisResult, names: list[str]) -> None:
    """One segment per log, in the order of the logs, each named by its log and labelled with
    its configuration, and its estimate near its own configuration's truth."""
    assert [s.log for s in result.segments] == names
    assert [f.path for f in result.logs] == names
    for seg, name in zip(result.segments, names, strict=True):
        config = LOGS[name.rsplit("/", 1)[-1]]
        truth = _truth(config)
        assert seg.label == config
        assert seg.truth is not None
        assert {k: seg.truth[k] for k in truth} == pytest.approx(truth, rel=1e-12)
        for k, rel in REL.items():
            assert seg.estimate[k] == pytest.approx(truth[k], rel=rel), (name, k, seg.estimate)
    assert sorted(c.label for c in result.configurations) == sorted(LOGS.values())


def _same(a: AnalysisResult, b: AnalysisResult) -> None:
    assert len(a.segments) == len(b.segments)
    for x, y in zip(a.segments, b.segments, strict=True):
        assert x.label == y.label
        assert x.estimate == y.estimate and x.std == y.std and x.bounds == y.bounds
        np.testing.assert_array_equal(x.replay.outputs, y.replay.outputs)
    assert [c.summary_entry()["estimate"] for c in a.configurations] == [
        c.summary_entry()["estimate"] for c in b.configurations
    ]


@pytest.mark.slow
def test_memory_urls_on_a_cluster_are_each_logs_own_result(logs: list[Path]) -> None:
    """A folder URL of fsspec's memory filesystem, read by the workers of an in-process
    cluster (threads: they share the memory filesystem)."""
    from distributed import LocalCluster

    memory = fsspec.filesystem("memory")
    for p in logs:
        memory.pipe(f"/fleet/{p.name}", p.read_bytes())
    try:
        serial = analyze_logs(logs, OPTIONS)
        _each_its_own_truth(serial, [str(p) for p in logs])
        with LocalCluster(
            n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster:
            remote = analyze_logs(["memory://fleet/"], OPTIONS, scheduler=cluster.scheduler_address)
    finally:
        memory.rm("/fleet", recursive=True)
    _each_its_own_truth(remote, [f"memory://fleet/{p.name}" for p in logs])
    _same(serial, remote)


@pytest.mark.slow
def test_processes_and_a_local_cluster_are_each_logs_own_result(logs: list[Path]) -> None:
    """--jobs 2 (a process pool) and --scheduler local (a Dask cluster of processes)."""
    names = [str(p) for p in logs]
    serial = analyze_logs(logs, OPTIONS)
    _each_its_own_truth(serial, names)
    for kwargs in ({"jobs": 2}, {"jobs": 2, "scheduler": "local"}):
        result = analyze_logs(logs, OPTIONS, **kwargs)  # type: ignore[arg-type]
        _each_its_own_truth(result, names)
        _same(serial, result)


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
