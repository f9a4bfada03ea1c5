"""import: tables (CSV, Parquet, .mat) into MCAP logs that analyze reads without selectors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from cli.main import app
from tests import log_factory as lf
from tests.mcap_decode import decode_topics

runner = CliRunner()


@pytest.fixture(scope="module")
def table() -> pd.DataFrame:
    sim = lf.experiment(6.0, seed=9).segments[0].sim
    return pd.DataFrame(
        {
            "t_ms": sim.time_s * 1e3,
            "angle_deg": np.rad2deg(sim.angle_rad),
            "i_ma": sim.current_a * 1e3,
            "ref": sim.reference_rad,
        }
    )


def _analyze(log: Path, out: Path) -> dict[str, object]:
    result = runner.invoke(app, ["analyze", str(log), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    return dict(json.loads((out / "summary.json").read_text()))


@pytest.mark.slow
def test_csv_with_time_column_and_units(tmp_path: Path, table: pd.DataFrame) -> None:
    csv = tmp_path / "run.csv"
    table.to_csv(csv, index=False)
    log = tmp_path / "run.mcap"
    result = runner.invoke(
        app,
        [
            "import",
            str(csv),
            "--out",
            str(log),
            "--angle",
            "angle_deg",
            "--current",
            "i_ma",
            "--time",
            "t_ms",
            "--time-unit",
            "0.001",
            "--angle-unit",
            "deg",
            "--current-unit",
            "mA",
            "--km",
            "0.1",
            "--label",
            "bench",
            "--reference",
            "ref",
        ],
    )
    assert result.exit_code == 0, result.output
    js = decode_topics(log)["/camplat/joint_states"]
    np.testing.assert_allclose(js["position"], np.deg2rad(table["angle_deg"]), rtol=1e-15)
    np.testing.assert_allclose(js["effort"], table["i_ma"] * 1e-3, rtol=1e-15)
    summary = _analyze(log, tmp_path / "out")
    seg = summary["segments"][0]  # type: ignore[index]
    assert seg["label"] == "bench"
    assert summary["km"] == 0.1
    assert seg["estimate"]["J"] == pytest.approx(0.002, rel=0.1)


def test_parquet_with_a_rate(tmp_path: Path, table: pd.DataFrame) -> None:
    pq = tmp_path / "run.parquet"
    table.to_parquet(pq)
    log = tmp_path / "run.mcap"
    result = runner.invoke(
        app,
        [
            "import",
            str(pq),
            "--out",
            str(log),
            "--angle",
            "angle_deg",
            "--current",
            "i_ma",
            "--rate",
            "1000",
            "--angle-unit",
            "deg",
            "--current-unit",
            "mA",
            "--km",
            "0.1",
        ],
    )
    assert result.exit_code == 0, result.output
    js = decode_topics(log)["/camplat/joint_states"]
    np.testing.assert_array_equal(js["stamp_ns"], np.arange(len(table)) * 1_000_000)


@pytest.mark.slow
def test_mat_with_km_from_a_variable(tmp_path: Path, table: pd.DataFrame) -> None:
    from scipy.io import savemat

    mat = tmp_path / "run.mat"
    savemat(
        mat,
        {
            "q": np.deg2rad(table["angle_deg"].to_numpy())[:, None],
            "u": (table["i_ma"].to_numpy() * 1e-3)[:, None],
            "t": (table["t_ms"].to_numpy() * 1e-3)[:, None],
            "gain": np.array([[0.1]]),
        },
    )
    log = tmp_path / "run.mcap"
    result = runner.invoke(
        app,
        [
            "import",
            str(mat),
            "--out",
            str(log),
            "--angle",
            "q",
            "--current",
            "u",
            "--time",
            "t",
            "--km",
            "gain",
        ],
    )
    assert result.exit_code == 0, result.output
    summary = _analyze(log, tmp_path / "out")
    assert summary["km"] == 0.1
    assert summary["segments"][0]["label"] == "run"  # type: ignore[index]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--angle", "nope", "--current", "i_ma", "--rate", "1000"], "no column 'nope'"),
        (["--angle", "angle_deg", "--current", "i_ma"], "--time NAME"),
        (
            ["--angle", "angle_deg", "--current", "i_ma", "--rate", "1000", "--km", "x"],
            "neither a number",
        ),
        (
            [
                "--angle",
                "angle_deg",
                "--current",
                "i_ma",
                "--rate",
                "1000",
                "--angle-unit",
                "turns",
            ],
            "--angle-unit",
        ),
    ],
)
def test_import_errors(tmp_path: Path, table: pd.DataFrame, args: list[str], message: str) -> None:
    csv = tmp_path / "run.csv"
    table.to_csv(csv, index=False)
    out = tmp_path / "x.mcap"
    result = runner.invoke(app, ["import", str(csv), "--out", str(out), *args])
    assert result.exit_code == 1
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: ") and message in line
    assert not out.exists()
    assert "angle_deg" in line or message != "no column 'nope'"


def test_unknown_format(tmp_path: Path) -> None:
    bad = tmp_path / "run.xlsx"
    bad.write_bytes(b"x")
    result = runner.invoke(
        app,
        [
            "import",
            str(bad),
            "--out",
            str(tmp_path / "x.mcap"),
            "--angle",
            "a",
            "--current",
            "c",
            "--rate",
            "1",
        ],
    )
    assert result.exit_code == 1
    assert "use .csv, .parquet or .mat" in result.stderr


def test_time_unit_by_name_and_a_warning_for_an_implausible_rate(
    tmp_path: Path, table: pd.DataFrame
) -> None:
    csv = tmp_path / "run.csv"
    table.to_csv(csv, index=False)
    base = ["import", str(csv), "--angle", "angle_deg", "--current", "i_ma", "--time", "t_ms"]
    # milliseconds read as seconds: a 1 Hz log, and a warning that names the unit
    result = runner.invoke(app, [*base, "--out", str(tmp_path / "s.mcap")])
    assert result.exit_code == 0, result.output
    assert "implies a sample rate of 1 Hz" in result.stderr
    assert "--time-unit ms" in result.stderr
    result = runner.invoke(app, [*base, "--time-unit", "ms", "--out", str(tmp_path / "ms.mcap")])
    assert result.exit_code == 0, result.output
    assert "warning" not in result.stderr
    stamps = np.asarray(decode_topics(tmp_path / "ms.mcap")["/camplat/joint_states"]["stamp_ns"])
    assert np.median(np.diff(stamps)) == pytest.approx(1e6, rel=1e-6)
    bad = runner.invoke(app, [*base, "--time-unit", "hours", "--out", str(tmp_path / "h.mcap")])
    assert bad.exit_code == 2
    assert "--time-unit 'hours'" in bad.stderr
