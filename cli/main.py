"""camplat-ident command line.

Three layers: typer parses arguments; each command calls the library, prints ``error: ...`` on
the project's own errors and returns an exit code (0 success, 1 input or data error, 2 usage
error); the library only raises.
"""

from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

import camplat_ident
from camplat_ident._memory import ordinary_pages, return_freed_memory
from camplat_ident._parallel import second_process, usable_cpus
from camplat_ident.defaults import MAX_KEPT_ROWS, OFFSET_MODEL_NAMES
from camplat_ident.errors import CamplatError, OptionError
from cli.coercion import PlainCommand, PlainGroup
from cli.printing import (
    append_history,
    print_info,
    summary_lines,
    utc,
    warnings_of,
    write_model,
)

app = typer.Typer(
    name="camplat-ident",
    cls=PlainGroup,
    help="Identify motorised camera platform axes (J, d, tau_c, tau_u) from logs of angle and "
    "motor current, with the adaptive pipeline of the paper.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    rich_markup_mode=None,  # plain help: rich's formatter alone costs more than typer's import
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


EXIT_USAGE_ERROR = 2


def _at_least(value: float, minimum: float, option: str) -> None:
    """A usage error unless value >= minimum (typer's own ``min=`` would import pydantic)."""
    if not value >= minimum:
        msg = f"{value!r}: must be >= {minimum:g}"
        raise typer.BadParameter(msg, param_hint=option)


def _compile_notice(quiet: bool, ahead: bool = False) -> None:
    """One line on stderr when numba compiles (the first run after an install); with
    ``ahead``, a second process compiles the replay kernel and then part of the rest from then
    on (analyze reads the log, compiles the rest and fits the batch reference meanwhile; see
    camplat_ident._jit.compile_ahead)."""
    if quiet and not ahead:
        return
    from camplat_ident._jit import announce_compiling, compile_ahead

    pid = os.getpid()

    def first_compile(text: str) -> None:
        if not quiet:
            typer.echo(text, err=True)
        if ahead and os.getpid() == pid:  # not in --jobs workers
            compile_ahead()

    announce_compiling(
        first_compile,
        "compiling the numerical kernels: the first run after an install takes 10 - 20 s "
        "longer; later runs load them from numba's cache (camplat-ident compile compiles "
        "them ahead)",
    )


def _fail(err: CamplatError) -> typer.Exit:
    """One line on stderr; exit 2 for an invalid option value, 1 for input or data errors."""
    typer.echo(f"error: {err}", err=True)
    return typer.Exit(EXIT_USAGE_ERROR if isinstance(err, OptionError) else EXIT_DATA_ERROR)


@app.command(cls=PlainCommand)
def demo(
    config: Annotated[
        str, typer.Option(help="Built-in camera configuration to simulate: 2c or 4c.")
    ] = "2c",
    duration: Annotated[
        float, typer.Option(help="Simulated experiment length in seconds (>= 1).")
    ] = 60.0,
    seed: Annotated[int, typer.Option(help="Seed of the sensor noise.")] = 0,
) -> None:
    """Simulate the paper's closed-loop experiment in memory and identify the axis.

    Runs the full pipeline (adaptive controller on a plant with stiction, 16-bit encoder and
    current noise, then a replay of the logged samples) and prints the estimates next to the
    truth.
    """
    _at_least(duration, 1.0, "--duration")
    from camplat_ident.simulate.demo import run_demo

    _compile_notice(False)
    try:
        with second_process() as executor:
            lines = run_demo(config, duration_s=duration, seed=seed, executor=executor)
    except CamplatError as err:
        raise _fail(err) from None
    for line in lines:
        typer.echo(line)


@app.command(cls=PlainCommand)
def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="MCAP file to write.")],
    config: Annotated[
        list[str] | None,
        typer.Option(
            "--config",
            help="Camera configuration: 2c, 4c or a .toml file (J, d, tau_c, tau_u; optional "
            'offset_model = "cos", "const" or "harmonic", with tau_v for harmonic); repeat for '
            "segments in sequence with a camera exchange between them.",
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
    reference: Annotated[
        Path | None,
        typer.Option(
            help="A reference table (excite's reference.csv: time_s, angle_rad) instead of "
            "--profile; its duration replaces --duration, the axis starts at its first angle."
        ),
    ] = None,
    km: Annotated[float, typer.Option(help="Torque constant of the drive (N m/A).")] = 0.1,
    current_limit: Annotated[
        float | None, typer.Option(help="The controller's current limit (A); default 2.")
    ] = None,
    current_noise: Annotated[
        float | None, typer.Option(help="Std of the current's noise (A); default 0.003.")
    ] = None,
    encoder_counts: Annotated[
        int | None, typer.Option(help="Encoder counts per turn; default 65536.")
    ] = None,
) -> None:
    """Write a synthetic log of the paper's closed-loop experiment (sec. VII) as MCAP."""
    from camplat_ident.simulate.experiment import (
        ExperimentOptions,
        load_bounds,
        load_config,
        load_reference_csv,
        run_experiment,
    )
    from camplat_ident.simulate.log import write_experiment

    if noise not in ("default", "none"):
        raise typer.BadParameter(f"{noise!r}: use default or none", param_hint="--noise")
    if encoding not in ("ros2", "json"):
        raise typer.BadParameter(f"{encoding!r}: use ros2 or json", param_hint="--encoding")
    _compile_notice(False)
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
            reference=load_reference_csv(reference) if reference is not None else None,
            km_nm_per_a=km,
            current_limit_a=current_limit,
            current_noise_a=current_noise,
            counts_per_rev=encoder_counts,
        )
        unmatched = sorted(set(options.bounds) - {c.label for c in configs})
        if unmatched:
            typer.echo(
                f"warning: {bounds}: no configuration labelled {', '.join(unmatched)}; "
                f"these bounds are not used (labels: "
                f"{', '.join(c.label for c in configs)})",
                err=True,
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


@app.command(cls=PlainCommand)
def analyze(
    logs: Annotated[
        list[str],
        typer.Argument(
            help="MCAP log(s) or folders of them, in time order; paths or fsspec URLs "
            "(s3://, memory://, ...)."
        ),
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory for the report and outputs.")],
    angle: Annotated[
        str | None, typer.Option(help="Angle selector, e.g. /platform/joint_states.position[yaw]")
    ] = None,
    current: Annotated[
        str | None, typer.Option(help="Current selector, e.g. /motor/current.data")
    ] = None,
    reference: Annotated[str | None, typer.Option(help="Reference angle selector.")] = None,
    angle_unit: Annotated[str, typer.Option(help="rad or deg.")] = "rad",
    current_unit: Annotated[str, typer.Option(help="A or mA.")] = "A",
    km: Annotated[
        list[str] | None,
        typer.Option(
            help="Torque constant (N m/A); default: from the log. With --joint, JOINT=VALUE "
            "per joint (repeatable); a plain value applies to every joint."
        ),
    ] = None,
    joint: Annotated[
        list[str] | None,
        typer.Option(
            "--joint",
            help="Analyse this joint of a JointState log (position = angle, effort = "
            "current; repeatable), or all of them: --joint all.",
        ),
    ] = None,
    time: Annotated[
        str,
        typer.Option(
            "--time", help="Time base: auto (header, publish, log), header, publish or log."
        ),
    ] = "auto",
    rate: Annotated[
        float | None, typer.Option(help="Sample rate (Hz); default: estimated.")
    ] = None,
    label: Annotated[
        list[str] | None,
        typer.Option(
            "--label", help="Configuration names in order of first appearance (repeatable)."
        ),
    ] = None,
    split: Annotated[
        str,
        typer.Option(
            help="Where segments begin: auto (gaps, metadata, rests and parameter changes), "
            "gaps (gaps and metadata only) or none (one segment per log)."
        ),
    ] = "auto",
    offset_model: Annotated[
        str,
        typer.Option(
            help="cos: tau_u*cos(phi) (rotary); const: a constant (linear axes); harmonic: "
            "tau_u*cos(phi) + tau_v*sin(phi) (an unbalance at any phase)."
        ),
    ] = "cos",
    ripple: Annotated[
        bool,
        typer.Option(
            "--ripple/--no-ripple",
            help="Search the batch fit's residual for a position ripple (cogging) and fit "
            "it; the replay then runs on the current with it taken off.",
        ),
    ] = True,
    validate: Annotated[
        list[Path] | None,
        typer.Option(
            "--validate",
            help="Log(s) to apply the identified parameters to "
            "(relative force error, as the EMPS benchmark reports it).",
        ),
    ] = None,
    jobs: Annotated[
        int | None,
        typer.Option("--jobs", help="Processes for several logs (default: the CPUs it may use)."),
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(
            help="Run the per-log work on a Dask cluster: local (--jobs workers) or the "
            "scheduler's address, tcp://host:8786."
        ),
    ] = None,
    max_rows: Annotated[
        int,
        typer.Option(
            "--max-rows",
            help="Estimate rows kept per segment for results.mcap (every n-th sample beyond; "
            "0: all). The statistics always use every sample.",
        ),
    ] = MAX_KEPT_ROWS,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress on stderr.")] = False,
    export: Annotated[
        Path | None, typer.Option(help="Also write the identified models as JSON here.")
    ] = None,
    dpi: Annotated[
        int, typer.Option(help="Resolution of the PNG figures (e.g. 300 for print).")
    ] = 110,
    svg: Annotated[bool, typer.Option("--svg", help="Also write each figure as SVG.")] = False,
    history: Annotated[
        Path | None,
        typer.Option(
            "--history",
            help="Append the results to this DuckDB fleet history (created on first use).",
        ),
    ] = None,
) -> None:
    """Replay logs (or the .mcap files of a folder) through the pipeline and write the report,
    figures, summary and bounds."""
    from camplat_ident.report import figure_helper

    if offset_model not in OFFSET_MODEL_NAMES:  # the options first: a usage error forks nothing
        raise typer.BadParameter(
            f"{offset_model!r}: use {', '.join(OFFSET_MODEL_NAMES)}", param_hint="--offset-model"
        )
    if jobs is not None:
        _at_least(jobs, 1, "--jobs")
    _at_least(max_rows, 0, "--max-rows")
    _at_least(dpi, 20, "--dpi")
    repeated = sorted({name for name in label or () if (label or []).count(name) > 1})
    if repeated:  # each names one configuration: two of one name are two [name] tables
        raise typer.BadParameter(
            f"{', '.join(repeated)} given more than once; each --label names one configuration",
            param_hint="--label",
        )
    plain_km, joint_km = _km_values(km or [], bool(joint))
    command = _analyze_command(
        [*map(str, logs), "--out", str(out), *([] if ripple else ["--no-ripple"])],
        {
            "--angle": angle,
            "--current": current,
            "--reference": reference,
            "--angle-unit": None if angle_unit == "rad" else angle_unit,
            "--current-unit": None if current_unit == "A" else current_unit,
            "--time": None if time == "auto" else time,
            "--rate": None if rate is None else repr(rate),
            "--offset-model": None if offset_model == "cos" else offset_model,
            "--max-rows": None if max_rows == MAX_KEPT_ROWS else str(max_rows),
            "--split": None if split == "auto" else split,
        },
        {
            "--km": list(km or ()),
            "--joint": list(joint or ()),
            "--label": list(label or ()),
            "--validate": [str(v) for v in validate or ()],
        },
    )
    # then the copy that draws the figures at the end: it imports the analysis, the drawing
    # code and matplotlib on the second core while this process imports the analysis on the
    # first, then reads and fits the logs
    helper = figure_helper()
    try:
        from camplat_ident.model import OFFSET_MODELS
        from camplat_ident.pipeline import AnalyzeOptions, analyze_logs, stderr_progress
        from camplat_ident.report.outputs import write_outputs

        progress = None if quiet else stderr_progress
        _compile_notice(quiet, ahead=True)
        return_freed_memory()  # the process's settings: the command's, not the library's
        ordinary_pages()
        options = AnalyzeOptions(
            angle=angle,
            current=current,
            reference=reference,
            angle_unit=angle_unit,
            current_unit=current_unit,
            km=plain_km,
            joints=tuple(joint or ()),
            split=split,
            joint_km=tuple(joint_km.items()),
            time_source=time,
            rate_hz=rate,
            labels=tuple(label or ()),
            offset_model=OFFSET_MODELS[offset_model],
            max_rows=max_rows or None,
            ripple=ripple,
        )
        result = analyze_logs(
            logs,
            options,
            progress=progress,
            command=command,
            validate=validate or (),
            jobs=jobs or usable_cpus(),
            scheduler=scheduler,
        )
        write_outputs(result, out, progress, dpi=dpi, svg=svg, helper=helper)
        if export is not None:
            write_model(export, result)
        wear = append_history(history, result) if history is not None else []
    except CamplatError as err:
        raise _fail(err) from None
    finally:
        helper.close()
    if not quiet:
        for text in [*warnings_of(result), *wear]:
            typer.echo(f"warning: {text}", err=True)
    for line in summary_lines(result):
        typer.echo(line)
    typer.echo(f"wrote {out}/report.html, summary.json, bounds.toml")


def _analyze_command(
    positional: list[str], given: dict[str, str | None], repeated: dict[str, list[str]]
) -> str:
    """The analyze command line as summary.json and the report quote it: the logs and --out,
    the options that differ from their defaults, then each repeated option's values."""
    args = ["camplat-ident", "analyze", *positional]
    for flag, value in given.items():
        if value is not None:
            args += [flag, value]
    for flag, values in repeated.items():
        for value in values:
            args += [flag, value]
    return " ".join(shlex.quote(a) for a in args)


def _km_values(values: list[str], joints: bool) -> tuple[float | None, dict[str, float]]:
    """--km: one plain value (N m/A) and, with --joint, JOINT=VALUE pairs."""
    plain: float | None = None
    per_joint: dict[str, float] = {}
    for text in values:
        name, sep, number = text.rpartition("=")
        try:
            value = float(number)
        except ValueError:
            raise typer.BadParameter(
                f"{text!r}: a number (N m/A) or JOINT=NUMBER", param_hint="--km"
            ) from None
        if sep and not joints:
            raise typer.BadParameter(f"{text!r}: JOINT=VALUE needs --joint", param_hint="--km")
        if sep:
            per_joint[name] = value
        elif plain is not None:
            raise typer.BadParameter("give one plain value", param_hint="--km")
        else:
            plain = value
    return plain, per_joint


@app.command(cls=PlainCommand)
def excite(
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory for the outputs.")],
    angle_range: Annotated[
        tuple[float, float],
        typer.Option(
            metavar="MIN MAX", help="The angle range the motion must stay in (--angle-unit)."
        ),
    ],
    max_speed: Annotated[float, typer.Option(help="Speed limit (--angle-unit per s).")],
    max_current: Annotated[float, typer.Option(help="Current limit (A).")],
    duration: Annotated[float, typer.Option(help="Length of the experiment (s).")] = 60.0,
    rate: Annotated[
        float | None, typer.Option(help="Control and log rate (Hz); default the source's.")
    ] = None,
    from_: Annotated[
        Path | None,
        typer.Option("--from", help="analyze's summary.json or bounds.toml of the axis."),
    ] = None,
    config: Annotated[
        str | None, typer.Option(help="The configuration in --from (when it has several).")
    ] = None,
    J: Annotated[float | None, typer.Option("--J", help="Inertia (kg m^2).")] = None,
    d: Annotated[float | None, typer.Option("--d", help="Viscous friction (N m s/rad).")] = None,
    tau_c: Annotated[float | None, typer.Option("--tau-c", help="Coulomb friction (N m).")] = None,
    tau_u: Annotated[float | None, typer.Option("--tau-u", help="Unbalance (N m).")] = None,
    tau_v: Annotated[
        float | None, typer.Option("--tau-v", help="The harmonic model's sin(phi) torque (N m).")
    ] = None,
    km: Annotated[float | None, typer.Option(help="Torque constant (N m/A).")] = None,
    offset_model: Annotated[
        str | None, typer.Option(help="cos, const (a linear axis) or harmonic.")
    ] = None,
    angle_unit: Annotated[str, typer.Option(help="rad or deg.")] = "rad",
    criterion: Annotated[str, typer.Option(help="d-optimal or condition.")] = "d-optimal",
    current_noise: Annotated[
        float | None,
        typer.Option(help="Std of the current's noise (A); default the source fit's, else 0.003."),
    ] = None,
    encoder_counts: Annotated[
        int | None,
        typer.Option(help="Encoder counts per turn; default the source log's, else 65536."),
    ] = None,
    margin: Annotated[float, typer.Option(help="Share of each limit kept free.")] = 0.1,
    seed: Annotated[int, typer.Option(help="Seed of the search's random starts.")] = 0,
) -> None:
    """Design the experiment that identifies every parameter within the axis's limits."""
    from camplat_ident.design.excite import design_experiment
    from camplat_ident.design.inputs import excite_inputs
    from camplat_ident.report.excite import write_excite

    if angle_unit not in ("rad", "deg"):
        raise typer.BadParameter(f"{angle_unit!r}: use rad or deg", param_hint="--angle-unit")
    _compile_notice(False)
    try:
        inputs = excite_inputs(
            source=from_,
            config=config,
            values={"J": J, "d": d, "tau_c": tau_c, "tau_u": tau_u, "tau_v": tau_v},
            km=km,
            offset_model=offset_model,
            angle_range=angle_range,
            angle_unit=angle_unit,
            max_speed=max_speed,
            max_current=max_current,
            duration=duration,
            rate=rate,
            criterion=criterion,
            current_noise=current_noise,
            encoder_counts=encoder_counts,
            margin=margin,
            seed=seed,
        )
        design = design_experiment(inputs.plant, inputs.limits, inputs.noise, inputs.options)
        command = shlex.join(["camplat-ident", *sys.argv[1:]])
        simulate_cmd = inputs.simulate_command(out, design)
        write_excite(design, out, source=inputs.source, command=command, simulate=simulate_cmd)
    except CamplatError as err:
        raise _fail(err) from None
    pred = design.prediction
    typer.echo(
        f"wrote {out}: {design.motion.repetitions} x {design.motion.period_s:.4g} s, "
        f"{design.motion.harmonics} harmonics; margins "
        f"angle {100 * design.peaks.angle_margin:.0f} %, "
        f"speed {100 * design.peaks.speed_margin:.0f} %, "
        f"current {100 * design.peaks.current_margin:.0f} %"
    )
    for j, name in enumerate(design.plant.offset_model.names):
        p = float(design.plant.p[j])
        bounds = (
            "withheld"
            if pred.withheld[j]
            else (f"[{p - pred.below[j]:.4g}, {p + pred.above[j]:.4g}]")
        )
        typer.echo(f"  {name}: predicted std {pred.std[j]:.3g}, bounds {bounds}")
    typer.echo(f"try it: {simulate_cmd}")


@app.command("import", cls=PlainCommand)
def import_(
    source: Annotated[Path, typer.Argument(help="CSV, Parquet or MATLAB .mat table.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="MCAP file to write.")],
    angle: Annotated[str, typer.Option(help="Column (variable) of the angle or position.")],
    current: Annotated[str, typer.Option(help="Column of the motor current or drive command.")],
    time: Annotated[str | None, typer.Option("--time", help="Column of the time (s).")] = None,
    rate: Annotated[
        float | None, typer.Option(help="Sample rate (Hz) when there is no time column.")
    ] = None,
    reference: Annotated[str | None, typer.Option(help="Column of the reference.")] = None,
    angle_unit: Annotated[str, typer.Option(help="rad, deg, m or mm.")] = "rad",
    current_unit: Annotated[str, typer.Option(help="A, mA or V.")] = "A",
    time_unit: Annotated[
        str, typer.Option(help="Unit of the time column: s, ms, us, ns or seconds per unit.")
    ] = "s",
    km: Annotated[
        str | None, typer.Option(help="Torque constant (N m/A) or the name of a scalar variable.")
    ] = None,
    label: Annotated[
        str | None, typer.Option(help="Label of the run (default: file name).")
    ] = None,
    encoding: Annotated[str, typer.Option(help="ros2 (CDR) or json.")] = "ros2",
) -> None:
    """Turn a CSV, Parquet or .mat table into an MCAP log that analyze reads directly."""
    from camplat_ident.importer import ImportOptions, import_table, time_unit_seconds

    if encoding not in ("ros2", "json"):
        raise typer.BadParameter(f"{encoding!r}: use ros2 or json", param_hint="--encoding")
    try:
        meta = import_table(
            source,
            out,
            ImportOptions(
                angle=angle,
                current=current,
                reference=reference,
                time=time,
                rate_hz=rate,
                angle_unit=angle_unit,
                current_unit=current_unit,
                time_unit_s=time_unit_seconds(time_unit),
                km=km,
                label=label,
                encoding=encoding,
            ),
        )
    except CamplatError as err:
        raise _fail(err) from None
    for text in meta.get("warnings", ()):  # type: ignore[attr-defined]
        typer.echo(f"warning: {text}", err=True)
    seg = meta["segments"][0]  # type: ignore[index]
    typer.echo(
        f"wrote {out}: {seg['label']}, {seg['t_start_s']:g}..{seg['t_end_s']:g} s"
        + (f", km {meta['km']}" if "km" in meta else "")
    )


@app.command(cls=PlainCommand)
def info(
    logs: Annotated[list[Path], typer.Argument(help="MCAP log(s) or folders of them.")],
    json_out: Annotated[
        bool, typer.Option("--json", help="One JSON document (a list, one entry per log).")
    ] = False,
) -> None:
    """Show what a log holds and how to point analyze at it."""
    import json

    from camplat_ident.io.mcap_read import (
        expand_logs,
        guess_selectors,
        km_from_metadata,
        read_info,
        suggest_selectors,
    )

    entries = []
    try:
        for log in expand_logs(logs):
            facts = read_info(log)
            suggestions = suggest_selectors(facts, log)
            entries.append((log, facts, suggestions, km_from_metadata(facts)))
    except CamplatError as err:
        raise _fail(err) from None
    documents = []
    for log, facts, suggestions, km in entries:
        fields = [f for values in suggestions.values() for f in values]
        angle, current = guess_selectors(fields)
        suggested = None
        if angle and current:
            args = ["camplat-ident", "analyze", str(log), "--angle", angle, "--current", current]
            args += [] if km is not None else ["--km", "KM"]
            suggested = " ".join(shlex.quote(a) for a in [*args, "--out", "report"])
        documents.append(
            {
                "log": str(log),
                "profile": facts.profile,
                "library": facts.library,
                "start_ns": facts.start_ns,
                "end_ns": facts.end_ns,
                "start_utc": utc(facts.start_ns),
                "duration_s": (facts.end_ns - facts.start_ns) * 1e-9,
                "channels": [
                    {
                        "topic": c.topic,
                        "schema": c.schema_name,
                        "encoding": c.message_encoding,
                        "messages": c.count,
                        "rate_hz": c.rate_hz,
                    }
                    for c in facts.channels
                ],
                "metadata": facts.metadata,
                "km": km,
                "selectors": fields,
                "suggested": suggested,
            }
        )
    if json_out:
        typer.echo(json.dumps(documents, indent=1))
        return
    for doc in documents:
        print_info(doc)


@app.command("history", cls=PlainCommand)
def history_(
    database: Annotated[Path, typer.Argument(help="DuckDB history (analyze --history).")],
    joint: Annotated[str | None, typer.Option(help="Only this joint.")] = None,
    label: Annotated[str | None, typer.Option(help="Only this label.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="The rows as JSON.")] = False,
    plot: Annotated[
        Path | None, typer.Option(help="Draw each parameter over log time (PNG).")
    ] = None,
    parquet: Annotated[Path | None, typer.Option(help="Export the rows as Parquet.")] = None,
) -> None:
    """List the fleet history: the estimates of every analysed log over time."""
    from camplat_ident.history import export_parquet, plot_history, read, wear_warnings

    try:
        frame = read(database, joint=joint, label=label)
        if plot is not None:
            from camplat_ident.report.figures import close

            close(plot_history(frame, plot))
        if parquet is not None:
            export_parquet(database, parquet, joint=joint, label=label)
    except CamplatError as err:
        raise _fail(err) from None
    if json_out:  # numbers as Python writes them (round-trip exact), times as ISO 8601
        import json

        import pandas as pd

        def plain(value: Any) -> Any:
            if value is None or (not isinstance(value, str) and pd.isna(value)):
                return None  # NULL, NaN, NaT
            if hasattr(value, "isoformat"):
                return value.isoformat()
            return value.item() if hasattr(value, "item") else value

        records = [
            {key: plain(value) for key, value in row.items()}
            for row in frame.astype(object).to_dict(orient="records")
        ]
        typer.echo(json.dumps(records, indent=1))
    else:
        shown = ["kind", "log", "log_start", "joint", "label", "J", "d", "tau_c", "tau_u"]
        if "tau_v" in frame and frame["tau_v"].notna().any():  # --offset-model harmonic
            shown.append("tau_v")
        with_bounds = [c for c in ("certified", "relative_torque_error") if c in frame]
        typer.echo(frame[shown + with_bounds].to_string(index=False) if len(frame) else "empty")
    for text in wear_warnings(frame):
        typer.echo(f"warning: {text}", err=True)


@app.command("check-bounds", cls=PlainCommand)
def check_bounds(
    bounds: Annotated[Path, typer.Argument(help="bounds.toml as analyze writes it.")],
    config: Annotated[
        list[str] | None, typer.Option("--config", help="Check only this label (repeatable).")
    ] = None,
    rate: Annotated[
        float | None,
        typer.Option(help="Sample rate (Hz); default: the file's sample_time_s per label."),
    ] = None,
    json_out: Annotated[bool, typer.Option("--json", help="The certificates as JSON.")] = False,
    export: Annotated[
        Path | None,
        typer.Option(help="Write the certified configurations as a ROS 2 parameter file."),
    ] = None,
    node: Annotated[
        str, typer.Option(help="Node name of the parameter file.")
    ] = "camplat_controller",
) -> None:
    """Certify that the controller is stable for every plant and every estimate in the boxes.

    Exit 0 when every configuration is certified, 1 when one is not (its reason on stderr).
    """
    import json

    if rate is not None:
        _at_least(rate, 1e-9, "--rate")
    from camplat_ident.simulate.experiment import load_bounds_file
    from camplat_ident.stability import certify

    try:
        boxes, sample_times = load_bounds_file(bounds)
        labels = list(config or boxes)
        unknown = [label for label in labels if label not in boxes]
        if unknown:
            msg = f"{bounds}: no configuration {', '.join(unknown)} (has {', '.join(boxes)})"
            raise OptionError(msg)
        results = []
        for label in labels:
            T = 1.0 / rate if rate else sample_times.get(label)
            if T is None:
                msg = f"{bounds}: [{label}] has no sample_time_s; give --rate HZ"
                raise OptionError(msg)
            box = boxes[label]
            results.append(certify(label, box.J_kgm2, box.d_nms_per_rad, float(T)))
    except CamplatError as err:
        raise _fail(err) from None
    if json_out:
        typer.echo(json.dumps([c.summary() for c in results], indent=1))
    else:
        for c in results:
            typer.echo(
                f"{c.label}: {'certified' if c.certified else 'NOT certified'}; {c.reason}; "
                f"worst damping ratio {c.worst_damping_ratio:.3g}, worst settling time "
                f"{c.worst_settling_time_s:.3g} s (design t_s {c.nominal_settling_time_s:.3g} s), "
                f"5 deg/s ramp error {c.ramp_error_rad:.3g} rad; {c.points} pairs checked"
            )
    failed = [c for c in results if not c.certified]
    if export is not None:
        from camplat_ident.io.ros2_params import ros2_params_text

        entries = [(c.label, boxes[c.label], c.sample_time_s, True) for c in results if c.certified]
        tmp = export.with_name(export.name + ".tmp")
        try:
            tmp.write_text(ros2_params_text(entries, node), encoding="utf-8")
            tmp.replace(export)
        except OSError as err:
            tmp.unlink(missing_ok=True)
            typer.echo(f"error: {export}: cannot write ({err.strerror})", err=True)
            raise typer.Exit(EXIT_DATA_ERROR) from None
        typer.echo(f"wrote {export}: {len(entries)} certified configuration(s), node {node}")
    for c in failed:
        typer.echo(f"error: {bounds}: [{c.label}] not certified: {c.reason}", err=True)
    if failed:
        raise typer.Exit(EXIT_DATA_ERROR)


@app.command("compile", cls=PlainCommand)
def compile_() -> None:
    """Compile the numerical kernels of analyze and simulate into numba's cache now.

    Run it once after an install or an upgrade (the quick start does): the first analyze then
    loads the compiled code as later runs do, instead of compiling it (10 - 20 s). Listed are
    the compiles of the sample log, of a log without segment metadata and of one with lost
    messages; a log that needs more compiles only those few functions. Two processes compile,
    one core each. What is in the cache already is loaded, not compiled. The cache is for this
    machine's CPU.
    """
    from camplat_ident._ahead import compile_all
    from camplat_ident.simulate.log import simulate_briefly

    done = compile_all(simulate_briefly)
    for text in done.failed:
        typer.echo(f"warning: not compiled ahead: {text} (it compiles when first needed)", err=True)
    there = (
        "no second process"
        if done.compiles_there is None
        else f"{done.compiles_there} in a second process"
    )
    n = done.compiles_here + (done.compiles_there or 0)
    if n == 0:
        typer.echo(
            f"the numerical kernels of analyze and simulate were in numba's cache already "
            f"(the replay kernel's: {done.cache_folder}); loaded in {done.elapsed_s:.1f} s"
        )
    else:
        typer.echo(
            f"compiled the numerical kernels of analyze and simulate in {done.elapsed_s:.1f} s "
            f"({n} numba compiles, callees and numba's helpers counted: "
            f"{done.compiles_here} in this process, {there}); later runs load them from "
            f"numba's cache (the replay kernel's: {done.cache_folder})"
        )
    if done.failed:
        raise typer.Exit(EXIT_DATA_ERROR)


def main(argv: list[str] | None = None) -> int:
    """Console-script entry point: the commands' exit codes, and every usage error (unknown
    option, missing argument, bad value) as one line ``error: ...`` with exit code 2."""
    return_freed_memory()
    try:
        result = app(args=argv, prog_name="camplat-ident", standalone_mode=False)
    except typer.Exit as done:
        return int(done.exit_code)
    except typer.Abort:
        typer.echo("error: aborted", err=True)
        return EXIT_DATA_ERROR
    except _USAGE_ERROR as err:
        if not (sys.argv[1:] if argv is None else argv):
            return EXIT_USAGE_ERROR  # no arguments: the help was shown
        ctx = getattr(err, "ctx", None)
        where = ctx.command_path if ctx is not None else "camplat-ident"
        message = " ".join(err.format_message().split())  # type: ignore[attr-defined]
        typer.echo(f"error: {where}: {message} (see {where} --help)", err=True)
        return EXIT_USAGE_ERROR
    return result if isinstance(result, int) else 0


# typer raises click's UsageError (unknown option, missing argument, bad value) in
# non-standalone mode; typer exports only its BadParameter subclass, whose base it is
_USAGE_ERROR: type[Exception] = typer.BadParameter.__mro__[1]


def run() -> None:
    """The console script ``camplat-ident``."""
    sys.exit(main())


if __name__ == "__main__":
    run()
