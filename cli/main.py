"""camplat-ident command line.

Three layers: typer parses arguments; each command calls the library, prints ``error: ...`` on
the project's own errors and returns an exit code (0 success, 1 input or data error, 2 usage
error); the library only raises.
"""

from __future__ import annotations

import sys
from typing import Annotated

import typer

import camplat_ident
from camplat_ident.errors import CamplatError

app = typer.Typer(
    name="camplat-ident",
    help="Identify motorised camera platform axes (J, d, tau_c, tau_u) from logs of angle and "
    "motor current, with the adaptive pipeline of the paper.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

EXIT_DATA_ERROR = 1


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"camplat-ident {camplat_ident.__version__}")
        raise typer.Exit


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_version_callback,
            is_eager=True,
            help="Show the version and exit.",
        ),
    ] = False,
) -> None:
    """Identify motorised camera platform axes from logs."""


def _fail(err: CamplatError) -> typer.Exit:
    typer.echo(f"error: {err}", err=True)
    return typer.Exit(EXIT_DATA_ERROR)


@app.command()
def demo(
    config: Annotated[
        str, typer.Option(help="Built-in camera configuration to simulate: 2c or 4c.")
    ] = "2c",
    duration: Annotated[
        float, typer.Option(help="Simulated experiment length in seconds.", min=1.0)
    ] = 60.0,
    seed: Annotated[int, typer.Option(help="Seed of the sensor noise.")] = 0,
) -> None:
    """Simulate the paper's closed-loop experiment in memory and identify the axis.

    Runs the full pipeline (adaptive controller on a plant with stiction, 16-bit encoder and
    current noise, then a replay of the logged samples) and prints the estimates next to the
    truth.
    """
    from camplat_ident.demo import run_demo

    try:
        lines = run_demo(config, duration_s=duration, seed=seed)
    except CamplatError as err:
        raise _fail(err) from None
    for line in lines:
        typer.echo(line)


def main() -> None:
    """Console-script entry point."""
    sys.exit(app())
