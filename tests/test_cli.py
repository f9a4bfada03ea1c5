"""The command line: version, help, the demo job and its errors."""

from __future__ import annotations

import re

from typer.testing import CliRunner

import camplat_ident
from cli.main import app

runner = CliRunner()


def test_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.stdout.strip() == f"camplat-ident {camplat_ident.__version__}"


def test_help_lists_commands() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    assert "demo" in result.stdout


def test_demo_identifies_the_2c_configuration() -> None:
    result = runner.invoke(app, ["demo", "--duration", "30"])
    assert result.exit_code == 0, result.output
    errors = [float(e) for e in re.findall(r"(-?\d+\.\d)%", result.stdout)]
    assert len(errors) == 4
    assert abs(errors[0]) < 10  # J, with unmodelled bearing ripple in the simulated plant
    assert all(abs(e) < 20 for e in errors)


def test_unknown_configuration_is_a_one_line_error() -> None:
    result = runner.invoke(app, ["demo", "--config", "3c"])
    assert result.exit_code == 2  # an invalid option value is a usage error
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("error: unknown configuration '3c'")


def test_usage_error_exits_2() -> None:
    result = runner.invoke(app, ["demo", "--duration", "-5"])
    assert result.exit_code == 2
