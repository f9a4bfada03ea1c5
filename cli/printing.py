"""What the commands print and write beside the library's outputs: analyze's table and
warnings, its history rows and model export, info's listing. Apart from the typer app
(:mod:`cli.main`), which parses the options and maps the library's errors to exit codes.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

if TYPE_CHECKING:
    from camplat_ident.results import AnalysisResult


def _joint_of(selector: str) -> str:
    """The joint a selector names (``/js.position[yaw]`` -> yaw), else ""."""
    import re

    found = re.search(r"\[([^\]]*[^\]0-9][^\]]*)\]$", selector)
    return found.group(1).strip("'\"") if found else ""


def append_history(path: Path, result: AnalysisResult) -> list[str]:
    """Append the run's rows to the fleet history; its friction-wear warnings for the joints
    and labels of this run."""
    import json

    from camplat_ident import __version__
    from camplat_ident.history import append, read, rows_from_summary, wear_warnings
    from camplat_ident.report.outputs import summary_json

    summary = json.loads(summary_json(result))
    starts = {f.path: f.info.start_ns for f in result.logs}
    joints = {_joint_of(f.angle) for f in result.logs}
    joint = joints.pop() if len(joints) == 1 else ""
    rows = rows_from_summary(summary, tool_version=__version__, log_start_ns=starts, joint=joint)
    append(path, rows)
    frame = read(path, joint=joint or None)
    return wear_warnings(frame[frame["label"].isin({row.label for row in rows})])


def write_model(path: Path, result: AnalysisResult) -> None:
    """analyze --export: the model document, written under a temporary name and renamed."""
    import json

    from camplat_ident.report.outputs import model_document
    from camplat_ident.report.staging import OutputError

    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(json.dumps(model_document(result), indent=1), encoding="utf-8")
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        msg = f"{path}: cannot write the model ({err.strerror})"
        raise OutputError(msg) from err


def warnings_of(result: AnalysisResult) -> list[str]:
    """Every warning of a run once: the logs', then each segment's with its label."""
    out = list(dict.fromkeys(result.warnings))
    for seg in result.segments:
        out.extend(f"{seg.label}: {w}" for w in seg.warnings)
    return out


def summary_lines(result: AnalysisResult) -> list[str]:
    """The terminal's table: per segment each parameter with its unit, the replayed estimate,
    its std, the batch reference and the recommended bounds (or why there are none)."""
    from camplat_ident.model import OffsetModel, parameter_units

    lines = []
    for seg in result.segments:
        units = parameter_units(
            seg.offset_model == OffsetModel.CONST, seg.offset_model == OffsetModel.HARMONIC
        )
        batch = (
            dict(zip(seg.offset_model.names, seg.parameters("batch").tolist(), strict=True))
            if seg.batch is not None
            else {}
        )
        name = f"{seg.joint} {seg.label}" if seg.joint else seg.label
        lines.append(
            f"{name} ({seg.log}, {seg.t_end_s - seg.t_start_s:.3f} s, {seg.time_s.size} samples):"
        )
        lines.append(
            f"  {'parameter':<20} {'estimate':>12} {'std':>10} {'batch':>12}  recommended bounds"
        )
        for name, unit in units.items():
            b = seg.bounds[name]
            ref = batch.get(name)
            lines.append(
                f"  {name + ' [' + unit + ']':<20} {seg.estimate[name]:>12.5g} "
                f"{seg.std[name]:>10.2g} {'-' if ref is None else format(ref, '.5g'):>12}  "
                + (f"[{b[0]:.5g}, {b[1]:.5g}]" if b else "not identifiable")
            )
    linear = bool(result.segments) and result.segments[0].offset_model == OffsetModel.CONST
    for row in result.validation:
        sim = row.simulation_rms_error
        sim_text = (
            ""
            if not math.isfinite(sim)
            else f", free-run simulation RMS error {1000 * sim:.2f} mm"
            if linear
            else f", free-run simulation RMS error {sim:.4g} rad"
        )
        lines.append(
            f"validation: {row.parameters_from} applied to {row.log} ({row.segment}): "
            f"relative force error {100 * row.relative_force_error:.2f} %{sim_text}"
        )
    return lines


def utc(ns: int) -> str | None:
    """An epoch time stamp as a UTC date; None for times that count from a log's start."""
    if ns < 10**18:  # before 2001-09-09: not an epoch stamp
        return None
    import datetime as dt

    stamp = dt.datetime.fromtimestamp(ns // 10**9, tz=dt.UTC).replace(
        microsecond=ns // 1000 % 10**6
    )
    return stamp.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def print_info(doc: dict[str, Any]) -> None:
    typer.echo(f"{doc['log']}: profile {doc['profile'] or '-'}, library {doc['library'] or '-'}")
    start = doc["start_utc"] or f"{doc['start_ns'] * 1e-9:.6f} s"
    typer.echo(f"start {start}, duration {doc['duration_s']:.3f} s")
    typer.echo(f"{'topic':<32} {'type':<34} {'encoding':<9} {'messages':>9} {'rate Hz':>9}")
    for c in doc["channels"]:
        typer.echo(
            f"{c['topic']:<32} {c['schema']:<34} {c['encoding']:<9} {c['messages']:>9} "
            f"{c['rate_hz']:>9.1f}"
        )
    for name, values in doc["metadata"].items():
        for key, value in values.items():
            text = value if len(value) <= 200 else value[:200] + "..."
            typer.echo(f"metadata {name}.{key}: {text}")
    typer.echo("km: " + (f"{doc['km']:g} N m/A (metadata)" if doc["km"] else "not in the log"))
    typer.echo("numeric fields (selectors):")
    for f in doc["selectors"]:
        typer.echo(f"  {f}")
    if doc["suggested"]:
        typer.echo(f"suggested: {doc['suggested']}")
