"""The command line: version, help, the demo job and its errors."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

import camplat_ident
from cli.main import app, main

SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "paper_2c_4c.mcap"
SHORT = SAMPLE.with_name("paper_2c_json.mcap")

runner = CliRunner()


def test_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"camplat-ident {camplat_ident.__version__}"


def test_help_lists_commands() -> None:
    result = runner.invoke(app, ["-h"])
    assert result.exit_code == 0
    for command in ("analyze", "simulate", "info", "import", "demo"):
        assert command in result.stdout


COMMANDS = (
    "demo",
    "simulate",
    "excite",
    "analyze",
    "import",
    "info",
    "history",
    "check-bounds",
    "compile",
)
# what click prints for a value, per command: the usage line's arguments and some options
CLICK_STYLE = {
    "analyze": [
        "[OPTIONS] LOGS...",
        "  LOGS...  ",
        "-o, --out PATH ",
        "--label TEXT ",
        "--rate FLOAT ",
        "--jobs INTEGER ",
        "--validate PATH ",
    ],
    "info": ["[OPTIONS] LOGS...", "  LOGS...  "],
    "simulate": ["-o, --out PATH ", "--config TEXT ", "--duration FLOAT ", "--seed INTEGER "],
    "excite": ["-o, --out PATH ", "--angle-range MIN MAX ", "--from PATH ", "--J FLOAT "],
    "import": ["[OPTIONS] SOURCE\n", "--angle TEXT ", "--rate FLOAT "],
    "history": ["[OPTIONS] DATABASE\n", "--joint TEXT ", "--plot PATH "],
    "check-bounds": ["[OPTIONS] BOUNDS\n", "--config TEXT ", "--rate FLOAT ", "--export PATH "],
    "demo": ["--config TEXT ", "--duration FLOAT ", "--seed INTEGER "],
    "compile": ["[OPTIONS]\n"],
}


def test_every_command_lists_click_style_metavars() -> None:
    """--help shows LOGS..., TEXT, PATH, FLOAT, INTEGER as click prints them, not Python's
    type names ({logs}..., <list[str]>, <str>, <path>)."""
    from typer.main import get_command

    assert sorted(get_command(app).commands) == sorted(COMMANDS)  # type: ignore[attr-defined]
    python_names = re.compile(r"<[a-zA-Z_\[\], ]+>|\{[a-z_]+\}|\blist\[|\b(str|Path|float)\b")
    for command in COMMANDS:
        result = runner.invoke(app, [command, "--help"])
        assert result.exit_code == 0, result.output
        text = result.stdout
        assert not python_names.search(text), (command, python_names.search(text))
        for expected in CLICK_STYLE[command]:
            assert expected in text, (command, expected, text)
    top = runner.invoke(app, ["--help"]).stdout
    assert "[OPTIONS] COMMAND [ARGS]..." in top and not python_names.search(top)


@pytest.mark.slow
def test_demo_identifies_the_2c_configuration() -> None:
    result = runner.invoke(app, ["demo", "--duration", "30"])
    assert result.exit_code == 0, result.output
    errors = [float(e) for e in re.findall(r"(-?\d+\.\d)%", result.stdout)]
    assert len(errors) == 8  # replay and batch for each parameter
    assert abs(errors[0]) < 10 and abs(errors[1]) < 10  # J, with unmodelled bearing ripple
    assert all(abs(e) < 20 for e in errors)
    assert "ripple" in result.stdout


def test_unknown_configuration_is_a_one_line_error() -> None:
    result = runner.invoke(app, ["demo", "--config", "3c"])
    assert result.exit_code == 2  # an invalid option value is a usage error
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("error: unknown configuration '3c'")


def test_usage_error_exits_2() -> None:
    result = runner.invoke(app, ["demo", "--duration", "-5"])
    assert result.exit_code == 2


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["analyze", "x.mcap", "--foo"], "No such option: --foo"),
        (["analyze", "x.mcap"], "Missing option '--out'"),
        (["simulate", "-o", "x.mcap", "--noise", "loud"], "'loud': use default or none"),
        (["analyze", "x.mcap", "-o", "r", "--jobs", "0"], "--jobs"),
        (["analyze", str(SAMPLE), "-o", "r", "--angle", "nonsense"], "no field after the topic"),
    ],
)
def test_every_usage_error_is_one_line_with_exit_2(
    argv: list[str], expected: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    argv = [str(tmp_path / a) if a in ("x.mcap", "r") else a for a in argv]
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("error: ") and expected in lines[0]
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_analyze_prints_the_estimates_with_units_and_the_warnings(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["analyze", str(SAMPLE), "-o", str(tmp_path / "r"), "--km", "0.1"]) == 0
    out = capsys.readouterr().out
    assert "J [kg m^2]" in out and "tau_u [N m]" in out and "recommended bounds" in out
    assert out.count("not identifiable") == 0
    short = tmp_path / "short.mcap"  # 3 s of the 2c log: a short segment warns on stderr
    assert main(["analyze", str(SHORT), "-o", str(tmp_path / "s")]) == 0
    captured = capsys.readouterr()
    assert "2c (" in captured.out
    del short


def test_info_on_a_folder_as_json_and_a_suggestion_that_pastes(tmp_path: Path) -> None:
    import dataclasses
    import json
    import shlex

    from benchmarks import axis_sweep

    folder = tmp_path / "bag"
    folder.mkdir()
    case = dataclasses.replace(axis_sweep.draw_case(3), duration_s=2.0)
    axis_sweep.write_mcap(case, folder / "axis.mcap")  # epoch stamps, no km in the log
    result = runner.invoke(app, ["info", str(folder), "--json"])
    assert result.exit_code == 0, result.output
    (doc,) = json.loads(result.stdout)
    assert doc["start_utc"].startswith("20") and doc["start_utc"].endswith("Z")
    assert doc["km"] is None
    args = shlex.split(doc["suggested"])  # quoted: [axis] is no shell glob
    assert args[args.index("--angle") + 1] == "/joint_states.position[axis]"
    assert "--km" in args
    text = runner.invoke(app, ["info", str(SAMPLE)]).stdout
    assert "km: 0.1 N m/A (metadata)" in text


@pytest.mark.slow
def test_history_round_trip_through_the_commands(tmp_path: Path) -> None:
    """analyze --history appends one row per segment; history lists them (JSON), draws the
    trend and exports Parquet; a second run of the same log adds its rows after the first."""
    import json

    import pandas as pd

    db = tmp_path / "fleet.duckdb"
    for run in range(2):
        out = tmp_path / f"out{run}"
        result = runner.invoke(
            app, ["analyze", str(SHORT), "-o", str(out), "--quiet", "--history", str(db)]
        )
        assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out0" / "summary.json").read_text())
    listed = runner.invoke(app, ["history", str(db), "--json"])
    assert listed.exit_code == 0, listed.output
    every = json.loads(listed.stdout)
    rows = [r for r in every if r["kind"] == "segment"]
    configs = [r for r in every if r["kind"] == "configuration"]
    segments = summary["segments"]
    assert len(rows) == 2 * len(segments)
    assert [c["label"] for c in configs] == 2 * [c["label"] for c in summary["configurations"]]
    for row, seg in zip(rows, segments + segments, strict=True):
        assert row["kind"] == "segment" and row["label"] == seg["label"]
        assert row["joint"] == "yaw"
        for name in ("J", "d", "tau_c", "tau_u"):
            assert row[name] == seg["estimate"][name]
            lo, hi = seg["bounds"][name] or (None, None)
            assert (row[f"{name}_lo"], row[f"{name}_hi"]) == (lo, hi)
    png, parquet = tmp_path / "trend.png", tmp_path / "rows.parquet"
    drawn = runner.invoke(
        app,
        [
            "history",
            str(db),
            "--label",
            segments[0]["label"],
            "--plot",
            str(png),
            "--parquet",
            str(parquet),
        ],
    )
    assert drawn.exit_code == 0, drawn.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(pd.read_parquet(parquet)) == 4  # two runs: a segment and its configuration
    not_db = tmp_path / "x.duckdb"
    not_db.write_text("hello")
    bad = runner.invoke(app, ["history", str(not_db)])
    assert bad.exit_code == 1 and "\n" not in bad.output.strip()


def test_plain_coercion_is_typers() -> None:
    """Every parameter that cli.coercion coerces without pydantic gets what typer's own
    coercion gives, for text, existing and missing paths, folders and flags."""
    import typer
    from typer._coercion import build_runtime_param

    from cli.coercion import plain_coercion

    group = typer.main.get_command(app)
    ctx = group.make_context("camplat-ident", ["info", str(SHORT)], resilient_parsing=True)
    texts = ["x", "", str(SHORT), str(SHORT.parent), "no/such/file.mcap", "-"]
    checked = set()
    for command in [group, *group.commands.values()]:  # type: ignore[attr-defined]
        for param in command.get_params(ctx):
            plain = plain_coercion(param)
            if plain is None:
                continue
            typer_own = build_runtime_param(param.type_descriptor)
            many = param.multiple or param.nargs == -1
            values: list[object] = [True, False] if plain.annotation is bool else texts
            for value in [None, *([tuple(values), tuple(values[:1])] if many else values)]:
                assert plain.coerce(value, param, ctx) == typer_own.coerce(value, param, ctx)
                checked.add(plain.annotation)
    assert {str, bool, list[str]} <= checked
    assert any(str(a).endswith("Path]") for a in checked), checked


def test_the_offset_model_names_checked_before_the_imports_are_the_models() -> None:
    """analyze checks --offset-model against defaults.OFFSET_MODEL_NAMES before it forks the
    figure helper and imports the analysis: the same names as the models'."""
    from camplat_ident.defaults import OFFSET_MODEL_NAMES
    from camplat_ident.model import OFFSET_MODELS

    assert tuple(OFFSET_MODELS) == OFFSET_MODEL_NAMES
