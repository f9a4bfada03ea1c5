"""The sample logs in sample_logs/: readable by stock MCAP readers and reproducible exactly."""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from tests.mcap_decode import decode_topics, truth_metadata

SAMPLES = Path(__file__).resolve().parent.parent / "sample_logs"
runner = CliRunner()


def _commands() -> list[list[str]]:
    """The simulate commands that sample_logs/README.md gives."""
    lines = (SAMPLES / "README.md").read_text().splitlines()
    prefix = ".venv/bin/camplat-ident "
    return [shlex.split(line.strip())[1:] for line in lines if line.strip().startswith(prefix)]


def _needs_shared(command: list[str]) -> bool:
    return any(arg.startswith("../shared/") for arg in command)


def test_readme_lists_a_command_for_every_sample_log() -> None:
    outs = {Path(cmd[cmd.index("--out") + 1]).name for cmd in _commands()}
    assert outs == {p.name for p in SAMPLES.glob("*.mcap")}
    assert sum(p.stat().st_size for p in SAMPLES.glob("*.mcap")) < 10_000_000


@pytest.mark.slow
@pytest.mark.parametrize("command", _commands(), ids=lambda c: Path(c[c.index("--out") + 1]).name)
def test_sample_log_is_reproduced_by_its_command(command: list[str], tmp_path: Path) -> None:
    name = Path(command[command.index("--out") + 1]).name
    root = SAMPLES.parent
    if _needs_shared(command):
        if not (root.parent / "shared").is_dir():
            pytest.skip("../shared is not present")
        command = [str(root / a) if a.startswith("../shared/") else a for a in command]
    command = list(command)
    command[command.index("--out") + 1] = str(tmp_path / name)
    result = runner.invoke(app, command)
    assert result.exit_code == 0, result.output
    golden, fresh = decode_topics(SAMPLES / name), decode_topics(tmp_path / name)
    assert golden.keys() == fresh.keys()
    for topic in golden:
        for field in golden[topic]:
            np.testing.assert_array_equal(
                fresh[topic][field], golden[topic][field], err_msg=f"{name} {topic}.{field}"
            )
    assert _metadata(SAMPLES / name) == _metadata(tmp_path / name)


def _metadata(path: Path) -> dict[str, dict[str, str]]:
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


@pytest.mark.slow
def test_two_configuration_sample_holds_both_segments() -> None:
    meta = truth_metadata(SAMPLES / "paper_2c_4c.mcap")
    assert [s["label"] for s in meta["segments"]] == ["2c", "4c"]
    topics = decode_topics(SAMPLES / "paper_2c_4c.mcap")
    stamps = topics["/camplat/joint_states"]["stamp_ns"] * 1e-9
    assert stamps.size == 30_000
    seg2 = meta["segments"][1]
    assert np.all((stamps <= meta["segments"][0]["t_end_s"]) | (stamps >= seg2["t_start_s"]))
