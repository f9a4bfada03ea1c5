"""camplat-ident command line.

Three layers: typer parses arguments; each command calls the library, prints ``error: ...`` on
the project's own errors and returns an exit code (0 success, 1 input or data error, 2 usage
error); the library only raises.
"""

from __future__ import annotations

import sys
from pathlib import Path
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


@app.command()
def simulate(
    out: Annotated[Path, typer.Option("--out", help="MCAP file to write.")],
    config: Annotated[
        list[str] | None,
        typer.Option(
            "--config",
            help="Camera configuration: 2c, 4c or a .toml file; repeat for segments in sequence "
            "with a camera exchange between them.",
        ),
    ] = None,
    duration: Annotated[float, typer.Option(help="Length of each segment (s).")] = 60.0,
    profile: Annotated[
        str, typer.Option(help="Reference profile: paper, square, ramp or chirp.")
    ] = "paper",
    seed: Annotated[int, typer.Option(help="Seed of the sensor noise.")] = 0,
    noise: Annotated[
        str, typer.Option(help="default: 16-bit encoder and 3 mA current noise; none: ideal.")
    ] = "default",
    rate: Annotated[float, typer.Option(help="Control and log rate (Hz).")] = 1000.0,
    bounds: Annotated[
        Path | None,
        typer.Option(help="bounds.toml (as analyze writes it): projection bounds per label."),
    ] = None,
    encoding: Annotated[str, typer.Option(help="Message encoding: ros2 (CDR) or json.")] = "ros2",
    exchange: Annotated[
        float, typer.Option(help="Camera exchange gap between segments (s).")
    ] = 5.0,
    jitter: Annotated[
        float, typer.Option(help="Std of the extra log_time delay after header.stamp (s).")
    ] = 0.0,
) -> None:
    """Write a synthetic log of the paper's closed-loop experiment (sec. VII) as MCAP."""
    from camplat_ident.experiment import ExperimentOptions, load_bounds, load_config, run_experiment
    from camplat_ident.io.simlog import write_experiment

    if noise not in ("default", "none"):
        raise typer.BadParameter(f"{noise!r}: use default or none", param_hint="--noise")
    if encoding not in ("ros2", "json"):
        raise typer.BadParameter(f"{encoding!r}: use ros2 or json", param_hint="--encoding")
    try:
        configs = [load_config(c) for c in (config or ["2c"])]
        options = ExperimentOptions(
            duration_s=duration,
            profile=profile,
            seed=seed,
            noise=noise == "default",
            rate_hz=rate,
            exchange_s=exchange,
            jitter_s=jitter,
            bounds=load_bounds(bounds) if bounds is not None else {},
        )
        experiment = run_experiment(configs, options)
        write_experiment(out, experiment, encoding)
    except CamplatError as err:
        raise _fail(err) from None
    n = sum(s.sim.angle_rad.size for s in experiment.segments)
    labels = ", ".join(s.config.label for s in experiment.segments)
    typer.echo(
        f"wrote {out}: {len(experiment.segments)} segment(s) ({labels}), {n} samples, "
        f"{4 * n} messages, {encoding}"
    )


def main() -> None:
    """Console-script entry point."""
    sys.exit(app())
