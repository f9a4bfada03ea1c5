"""The fleet history store (issue 12 item 4): rows from summaries, a versioned DuckDB file,
atomic appends, Parquet export, the history figure and the friction-wear warnings."""

from __future__ import annotations

import copy
import json
import math
import subprocess
import sys
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest

duckdb = pytest.importorskip("duckdb")
pd = pytest.importorskip("pandas")

from camplat_ident.history import (  # noqa: E402 (after the importorskip)
    COLUMNS,
    PARAMETERS,
    SCHEMA_VERSION,
    HistoryError,
    HistoryRow,
    append,
    export_parquet,
    plot_history,
    read,
    rows_from_summary,
    wear_warnings,
)

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "reports" / "paper_2c_4c" / "summary.json"
EXAMPLE_LOG = "sample_logs/paper_2c_4c.mcap"
NS = 1_000_000_000
DAY = 86_400 * NS
T0_NS = 1_735_689_600 * NS + 123_456_789  # 2025-01-01 00:00:00.123456789 UTC
WHEN = datetime(2025, 6, 1, 12, 0, 0, tzinfo=UTC)


def example_summary() -> dict[str, Any]:
    """The committed example's summary.json, segments only (its configurations are
    test_configurations_of_the_example's; the other tests count segment rows)."""
    summary: dict[str, Any] = json.loads(EXAMPLE.read_text())
    summary.pop("configurations", None)
    return summary


def test_configurations_of_the_example() -> None:
    summary: dict[str, Any] = json.loads(EXAMPLE.read_text())
    rows = rows_from_summary(summary, tool_version="0.1.0", joint="yaw", analysed_at=WHEN)
    configs = [r for r in rows if r.kind == "configuration"]
    assert [c.label for c in configs] == [c["label"] for c in summary["configurations"]]
    for row, config in zip(configs, summary["configurations"], strict=True):
        assert (row.J, row.J_std) == (config["estimate"]["J"], config["std"]["J"])
        assert [row.J_lo, row.J_hi] == config["bounds"]["J"]
        assert json.loads(row.members or "[]")[0]["log"] == config["members"][0]["log"]


def synthetic_summary(log: str = "fleet/cam7_day1.mcap", tau_c: float = 0.0102) -> dict[str, Any]:
    """The future layout: a configuration with members and joint fields, partial bounds."""
    return {
        "km": 0.1,
        "sample_time_s": 0.001,
        "segments": [
            {
                "label": "2c",
                "joint": "pitch",
                "log": log,
                "t_start_s": 5.0,
                "t_end_s": 25.0,
                "n_samples": 20_000,
                "estimate": {"J": 0.0021, "d": 0.0098, "tau_c": tau_c, "tau_u": -0.0099},
                "std": {"J": 2e-5, "d": 2e-4, "tau_c": 3e-4, "tau_u": 2.5e-4},
                "bounds": {
                    "J": [0.0018, 0.0023],
                    "d": None,
                    "tau_c": [0.0075, 0.0121],
                    "tau_u": None,
                },
                "fit": {"relative_torque_error": 0.1},
                "warnings": ["d: not excited"],
            },
            {
                "label": "4c",
                "log": log,
                "t_start_s": 30.0,
                "t_end_s": 40.0,
                "n_samples": 10_000,
                "estimate": {"J": 0.006, "d": 0.018, "tau_c": 0.011, "tau_u": 0.008},
                "std": {"J": 2e-4, "d": 1e-3, "tau_c": 5e-4, "tau_u": 4e-4},
                "bounds": None,
                "fit": None,
                "certificate": {"certified": False, "reason": "bounds withheld"},
                "warnings": [],
            },
        ],
        "configurations": [
            {
                "label": "2c",
                "joint": "pitch",
                "members": [
                    {"log": log, "t_start_s": 5.0, "t_end_s": 25.0},
                    {"log": "fleet/cam7_other.mcap", "t_start_s": 0.0, "t_end_s": 9.0},
                ],
                "estimate": {"J": 0.00205, "d": 0.0101, "tau_c": 0.0099, "tau_u": -0.01},
                "std": {"J": 1e-5, "d": 1e-4, "tau_c": 2e-4, "tau_u": 2e-4},
                "bounds": {
                    "J": [0.0019, 0.0022],
                    "d": [0.009, 0.011],
                    "tau_c": None,
                    "tau_u": None,
                },
            }
        ],
        "logs": [{"log": log}],
        "warnings": [],
        "validation": [],
        "command": f"camplat-ident analyze {log} --out somewhere",
    }


def _rows_example(start_ns: int | None = T0_NS + 10 * DAY) -> list[HistoryRow]:
    starts = {EXAMPLE_LOG: start_ns} if start_ns is not None else None
    return rows_from_summary(
        example_summary(), tool_version="0.1.0", log_start_ns=starts, joint="yaw", analysed_at=WHEN
    )


def _rows_synthetic(**kwargs: Any) -> list[HistoryRow]:
    log = kwargs.get("log", "fleet/cam7_day1.mcap")
    start = kwargs.pop("start_ns", T0_NS)
    return rows_from_summary(
        synthetic_summary(**kwargs),
        tool_version="0.2.0.dev1",
        log_start_ns={log: start},
        analysed_at=WHEN,
    )


def _expected(row: HistoryRow) -> dict[str, Any]:
    """The values read() should give back for a row."""
    out: dict[str, Any] = {}
    for name in COLUMNS:
        if name in ("id", "analysis_id"):
            continue
        if name == "log_start":
            out[name] = None if row.log_start_ns is None else pd.Timestamp(row.log_start_ns)
        elif name == "analysed_at":
            out[name] = pd.Timestamp(row.analysed_at.astimezone(UTC).replace(tzinfo=None))
        else:
            out[name] = getattr(row, name)
    return out


def _same(a: Any, b: Any) -> bool:
    if a is None or (isinstance(a, float) and math.isnan(a)):
        return b is None or pd.isna(b)
    if isinstance(a, float):
        return isinstance(b, float) and a == b
    return bool(a == b)


def _frame_rows(frame: Any) -> list[dict[str, Any]]:
    return [dict(zip(frame.columns, values, strict=True)) for values in frame.itertuples(False)]


# --------------------------------------------------------------------------- rows_from_summary


def test_rows_from_the_example_summary() -> None:
    rows = _rows_example()
    summary = example_summary()
    assert [r.kind for r in rows] == ["segment", "segment"]
    for row, seg in zip(rows, summary["segments"], strict=True):
        assert row.label == seg["label"] and row.log == EXAMPLE_LOG and row.joint == "yaw"
        assert row.log_start_ns == T0_NS + 10 * DAY
        assert (row.t_start_s, row.t_end_s, row.n_samples) == (
            seg["t_start_s"],
            seg["t_end_s"],
            seg["n_samples"],
        )
        for p in PARAMETERS:
            assert getattr(row, p) == seg["estimate"][p]
            assert getattr(row, f"{p}_std") == seg["std"][p]
            assert [getattr(row, f"{p}_lo"), getattr(row, f"{p}_hi")] == seg["bounds"][p]
        assert row.relative_torque_error == seg["fit"]["relative_torque_error"]
        assert row.certified is seg["certificate"]["certified"]
        assert row.n_warnings == len(seg["warnings"])
        assert row.members is None and row.tool_version == "0.1.0"
    assert rows[0].log_start == datetime(2025, 1, 11, 0, 0, 0, 123456, tzinfo=UTC)


def test_rows_from_the_future_layout() -> None:
    config, seg_2c, seg_4c = _rows_synthetic()
    assert (config.kind, seg_2c.kind, seg_4c.kind) == ("configuration", "segment", "segment")
    assert config.joint == "pitch" and seg_2c.joint == "pitch" and seg_4c.joint == ""
    assert config.log == "fleet/cam7_day1.mcap" and (config.t_start_s, config.t_end_s) == (5, 25)
    assert config.members is not None and len(json.loads(config.members)) == 2
    assert (config.tau_c_lo, config.tau_c_hi, config.d_lo) == (None, None, 0.009)
    assert (seg_2c.d_lo, seg_2c.d_hi, seg_2c.tau_c_lo) == (None, None, 0.0075)
    assert config.certified is None and seg_2c.certified is None and seg_4c.certified is False
    assert seg_4c.relative_torque_error is None and seg_4c.J_lo is None
    assert seg_2c.n_warnings == 1


def test_a_summary_without_segments_is_refused() -> None:
    with pytest.raises(HistoryError, match="segments"):
        rows_from_summary({"km": 0.1}, tool_version="x")
    broken = example_summary()
    broken["segments"][1]["estimate"]["J"] = "heavy"
    with pytest.raises(HistoryError, match=r"segments\[1\]\.estimate\.J"):
        rows_from_summary(broken, tool_version="x")


# --------------------------------------------------------------------------- the database


def test_round_trip(tmp_path: Path) -> None:
    db = tmp_path / "fleet.duckdb"
    example, synthetic = _rows_example(), _rows_synthetic()
    assert append(db, example) == 2
    assert append(db, synthetic) == 3
    frame = read(db)
    assert list(frame.columns) == list(COLUMNS)
    assert len(frame) == 5
    # ordered by log start (the synthetic log is 10 days older), then t_start_s; the
    # configuration and the 2c segment of the synthetic log share t_start_s: append order
    expected = [*synthetic, *example]
    got = _frame_rows(frame)
    for want, have in zip(expected, got, strict=True):
        for name, value in _expected(want).items():
            assert _same(value, have[name]), (name, value, have[name])
    assert frame["id"].is_unique
    assert frame["analysis_id"].nunique() == 2
    assert frame["log_start"].dtype == "datetime64[ns]"
    assert frame["log_start"].iloc[0].value == T0_NS  # nanoseconds survive
    # the selections
    assert list(read(db, joint="pitch")["label"]) == ["2c", "2c"]
    assert list(read(db, label="4c")["joint"]) == ["", "yaw"]
    assert list(read(db, kind="configuration")["kind"]) == ["configuration"]
    assert len(read(db, joint="yaw", label="2c")) == 1
    # a third append of the same analysis adds rows, keeping the earlier ones
    assert append(db, example) == 2
    again = read(db)
    assert len(again) == 7 and list(again["label"].iloc[-4:]) == ["2c", "2c", "4c", "4c"]


def test_rows_without_log_start_come_last(tmp_path: Path) -> None:
    db = tmp_path / "h.duckdb"
    append(db, _rows_example(start_ns=None))
    append(db, _rows_synthetic())
    frame = read(db)
    assert list(frame["log"].iloc[-2:]) == [EXAMPLE_LOG, EXAMPLE_LOG]
    assert frame["log_start"].iloc[-2:].isna().all()


def test_schema_is_versioned(tmp_path: Path) -> None:
    db = tmp_path / "h.duckdb"
    append(db, [])  # creates the schema, no rows
    with duckdb.connect(str(db), read_only=True) as con:
        assert con.execute("SELECT version FROM schema_info").fetchall() == [(SCHEMA_VERSION,)]
        types = con.execute(
            "SELECT column_name, data_type FROM duckdb_columns() WHERE table_name = 'estimates'"
            " ORDER BY column_index"
        ).fetchall()
    assert dict(types) == COLUMNS
    assert len(read(db)) == 0


def test_a_failing_append_leaves_the_history_unchanged(tmp_path: Path) -> None:
    db = tmp_path / "h.duckdb"
    append(db, _rows_example())
    before = read(db)
    good = _rows_synthetic()
    bad = replace(good[1], J="not a number")  # type: ignore[arg-type]
    with pytest.raises(HistoryError, match="nothing was written"):
        append(db, [good[0], bad, good[2]])
    with pytest.raises(HistoryError, match="nothing was written"):
        append(db, [*good, replace(good[0], kind="pan-tilt")])  # the CHECK on kind
    pd.testing.assert_frame_equal(read(db), before)
    # the file still takes appends
    assert append(db, good) == 3
    assert len(read(db)) == len(before) + 3


def test_a_failing_first_append_leaves_no_file(tmp_path: Path) -> None:
    db = tmp_path / "new.duckdb"
    bad = replace(_rows_example()[0], n_samples="many")  # type: ignore[arg-type]
    with pytest.raises(HistoryError):
        append(db, [bad])
    assert not db.exists()


def _racing(monkeypatch: pytest.MonkeyPatch, db: Path, theirs: list[HistoryRow]) -> None:
    """Another process creates the history at ``db`` with ``theirs`` after this append has
    found no file there: at its first connect (DuckDB's), before it opens anything."""
    real = duckdb.connect
    raced = []

    def connect(*args: Any, **kwargs: Any) -> Any:
        if not raced:
            raced.append(True)
            assert not db.exists()  # this append saw no history
            append(db, theirs)  # (its own connects are the real ones)
        return real(*args, **kwargs)

    monkeypatch.setattr(duckdb, "connect", connect)


def test_a_failing_first_append_spares_a_history_another_process_created(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The race on a new history: the other process's file and rows stay when this
    process's append fails; only what this process made is removed."""
    db = tmp_path / "h.duckdb"
    theirs = _rows_synthetic()
    _racing(monkeypatch, db, theirs)
    bad = replace(_rows_example()[0], n_samples="many")  # type: ignore[arg-type]
    with pytest.raises(HistoryError, match="nothing was written"):
        append(db, [bad])
    monkeypatch.undo()
    assert db.exists()
    assert sorted(read(db)["log"]) == sorted(row.log for row in theirs)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.duckdb"]  # no temporary left


def test_a_first_append_that_loses_the_race_appends_to_the_winners_history(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "h.duckdb"
    theirs, ours = _rows_synthetic(), _rows_example()
    _racing(monkeypatch, db, theirs)
    assert append(db, ours) == len(ours)
    monkeypatch.undo()
    assert len(read(db)) == len(theirs) + len(ours)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["h.duckdb"]


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "h.duckdb"
    append(db, _rows_example())
    with duckdb.connect(str(db)) as con:
        con.execute("UPDATE schema_info SET version = 999")
    for action in (
        lambda: read(db),
        lambda: append(db, _rows_synthetic()),
        lambda: export_parquet(db, tmp_path / "x.parquet"),
    ):
        with pytest.raises(HistoryError, match="version 999 is newer") as info:
            action()
        assert isinstance(info.value, ValueError)
        assert "\n" not in str(info.value) and str(db) in str(info.value)
    with duckdb.connect(str(db), read_only=True) as con:  # untouched
        assert con.execute("SELECT count(*) FROM estimates").fetchone() == (2,)


def test_an_unknown_schema_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "other.duckdb"
    with duckdb.connect(str(db)) as con:
        con.execute("CREATE TABLE measurements (x DOUBLE)")
    with pytest.raises(HistoryError, match="unknown schema"):
        append(db, _rows_example())
    with pytest.raises(HistoryError, match="unknown schema"):
        read(db)
    with duckdb.connect(str(db)) as con:
        con.execute("CREATE TABLE schema_info (version INTEGER)")
        con.execute("INSERT INTO schema_info VALUES (0)")
    with pytest.raises(HistoryError, match="unknown history schema version 0"):
        read(db)


@pytest.mark.parametrize("content", [b"", b"kind,label\nsegment,2c\n", b"\x00" * 8192])
def test_a_file_that_is_not_duckdb_is_refused(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "history.duckdb"
    path.write_bytes(content)
    with pytest.raises(HistoryError, match="not a DuckDB database") as info:
        append(path, _rows_example())
    assert "\n" not in str(info.value)
    with pytest.raises(HistoryError, match="not a DuckDB database"):
        read(path)
    assert path.read_bytes() == content


def test_a_missing_history_is_an_error_on_reading(tmp_path: Path) -> None:
    with pytest.raises(HistoryError, match="no such history file"):
        read(tmp_path / "none.duckdb")
    assert not (tmp_path / "none.duckdb").exists()


def _plain(frame: Any) -> Any:
    """Values as Python objects, missing as None (pyarrow reads NULL booleans as pd.NA)."""
    return frame.astype(object).where(frame.notna(), None)


def test_parquet_export_equals_the_table(tmp_path: Path) -> None:
    db, out = tmp_path / "h.duckdb", tmp_path / "h.parquet"
    append(db, _rows_example())
    append(db, _rows_synthetic())
    assert export_parquet(db, out) == 5
    pd.testing.assert_frame_equal(_plain(pd.read_parquet(out)), _plain(read(db)))
    assert [p.name for p in tmp_path.iterdir() if "partial" in p.name] == []
    assert export_parquet(db, out, joint="pitch") == 2
    pd.testing.assert_frame_equal(_plain(pd.read_parquet(out)), _plain(read(db, joint="pitch")))
    empty = tmp_path / "empty.duckdb"
    append(empty, [])
    assert export_parquet(empty, tmp_path / "e.parquet") == 0
    assert list(pd.read_parquet(tmp_path / "e.parquet").columns) == list(COLUMNS)


# --------------------------------------------------------------------------- figure, warnings


def _fleet(tmp_path: Path, tau_c_later: float) -> Any:
    """Three logs a week apart: the first sets the bounds, the later ones give tau_c."""
    db = tmp_path / "fleet.duckdb"
    for week, tau_c in enumerate((0.0102, 0.0105, tau_c_later)):
        log = f"fleet/cam7_week{week}.mcap"
        append(db, _rows_synthetic(log=log, tau_c=tau_c, start_ns=T0_NS + 7 * week * DAY))
    return read(db)


def test_plot_history_writes_a_png(tmp_path: Path) -> None:
    frame = _fleet(tmp_path, 0.0110)
    assert frame["log"].nunique() == 3
    out = tmp_path / "history.png"
    fig = plot_history(frame, out)
    assert len(fig.axes) == 4
    data = out.read_bytes()
    assert len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n" and b"IEND" in data[-16:]
    labels = fig.axes[0].get_legend_handles_labels()[1]
    assert labels == ["pitch 2c (configuration)", "pitch 2c", "4c"]
    with pytest.raises(HistoryError, match="empty"):
        plot_history(frame.iloc[:0], tmp_path / "none.png")


@pytest.mark.slow
def test_plot_history_draws_tau_v_of_the_harmonic_model(tmp_path: Path) -> None:
    frame = _fleet(tmp_path, 0.0110)
    assert len(plot_history(frame, tmp_path / "cos.png").axes) == 4  # no tau_v: 4 panels
    harmonic = frame.copy()
    harmonic["tau_v"] = np.where(harmonic["label"] == "4c", 0.0021, np.nan)
    harmonic["tau_v_std"] = 1e-4
    fig = plot_history(harmonic, tmp_path / "harmonic.png")
    assert len(fig.axes) == 5
    assert fig.axes[4].get_ylabel() == "tau_v [N m]"
    # the data line of each errorbar (its caps are lines too)
    drawn = np.concatenate([c.lines[0].get_ydata() for c in fig.axes[4].containers])
    drawn = drawn[np.isfinite(drawn.astype(float))]
    assert drawn.size == int((harmonic["label"] == "4c").sum())
    assert np.all(drawn == 0.0021)


def test_plot_history_without_log_starts(tmp_path: Path) -> None:
    db = tmp_path / "h.duckdb"
    append(db, _rows_example(start_ns=None))
    fig = plot_history(read(db), tmp_path / "h.png")
    assert "analysis time" in fig.axes[-1].get_xlabel()


def test_wear_warning_when_tau_c_leaves_the_first_bounds(tmp_path: Path) -> None:
    warnings = wear_warnings(_fleet(tmp_path, 0.0150))  # bounds of week 0: [0.0075, 0.0121]
    assert len(warnings) == 1
    (text,) = warnings
    assert text.startswith("pitch 2c: tau_c = 0.015 N m in fleet/cam7_week2.mcap")
    assert "log start 2025-01-15 00:00:00 UTC" in text
    assert "[0.0075, 0.0121] N m" in text and "fleet/cam7_week0.mcap" in text
    assert text.endswith("bearing wear or a loose camera?")


def test_no_wear_warning_within_the_bounds(tmp_path: Path) -> None:
    assert wear_warnings(_fleet(tmp_path, 0.0110)) == []
    (tmp_path / "low").mkdir()
    assert wear_warnings(_fleet(tmp_path / "low", 0.0076)) == []


def test_a_history_in_a_missing_directory_is_refused(tmp_path: Path) -> None:
    with pytest.raises(HistoryError, match="does not exist; create it"):
        append(tmp_path / "no" / "h.duckdb", _rows_example())


def test_wear_warning_for_viscous_friction(tmp_path: Path) -> None:
    db = tmp_path / "h.duckdb"
    later = example_summary()
    later["segments"][0]["estimate"]["d"] = 0.02  # the 2c bounds of d: [0.00857, 0.0124]
    append(db, _rows_example())
    append(
        db,
        rows_from_summary(
            later,
            tool_version="0.1.0",
            log_start_ns={EXAMPLE_LOG: T0_NS + 40 * DAY},
            joint="yaw",
        ),
    )
    (text,) = wear_warnings(read(db))
    assert text.startswith("yaw 2c: d = 0.02 N m s/rad in sample_logs/paper_2c_4c.mcap")
    assert "N m s/rad, the bounds from" in text


def test_wear_warnings_need_the_history_columns() -> None:
    with pytest.raises(HistoryError, match="lacks the columns"):
        wear_warnings(pd.DataFrame({"label": ["2c"]}))


def test_the_frozen_row() -> None:
    row = _rows_example()[0]
    with pytest.raises(AttributeError):
        row.J = 1.0  # type: ignore[misc]
    assert copy.copy(row) == row


def test_importing_the_module_is_light() -> None:
    probe = (
        "import sys, camplat_ident.history\n"
        "print([m for m in ('duckdb', 'pandas', 'matplotlib') if m in sys.modules])"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout + result.stderr


def test_an_empty_duckdb_database_reads_as_an_empty_history(tmp_path: Path) -> None:
    db = tmp_path / "blank.duckdb"
    duckdb.connect(str(db)).close()  # a DuckDB file without tables
    frame = read(db)
    assert len(frame) == 0 and list(frame.columns) == list(COLUMNS)
    assert export_parquet(db, tmp_path / "blank.parquet") == 0
    assert append(db, _rows_example()) == 2  # and the first append creates the schema
    assert len(read(db)) == 2
