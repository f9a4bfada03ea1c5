"""report.html: one self-contained page (figures embedded as data URIs).

Every text that comes from a log (paths, topics, schema names, labels, metadata, warnings) is
HTML-escaped.
"""

from __future__ import annotations

import base64
import math
from html import escape
from typing import Any

from camplat_ident import __version__
from camplat_ident.model import PARAMETER_NAMES
from camplat_ident.report import EPOCH_AFTER_S, utc_text
from camplat_ident.results import BOUNDS_RULE, AnalysisResult, LogFacts, SegmentAnalysis

_CSS = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px}
th{background:#f3f3f3}td.num{text-align:right;font-family:monospace}
.warn{color:#a40}code,pre{background:#f6f6f6;padding:2px 4px}img{max-width:100%}
"""


def _num(x: Any, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{digits}g}"


def _selection(batch: dict[str, Any]) -> str:
    """How the batch fit's cut-off was chosen, when the spectrum's was checked by simulation:
    "; the spectrum's X Hz and higher ones compared by ...: f Hz (error), ..." (else "")."""
    trials = batch.get("cutoff_trials") or []
    if len(trials) < 2:
        return ""
    listed = ", ".join(
        f"{_num(t['cutoff_hz'], 3)} Hz ({_num(t['simulation_error'], 3)})" for t in trials
    )
    return (
        f"; the spectrum's {_num(batch['cutoff_spectral_hz'], 3)} Hz and higher ones compared "
        f"by the RMS angle error of their models' simulation: {escape(listed)}"
    )


def _when(t_s: float) -> str:
    """A segment time: a UTC date for epoch stamps (after 2001), else seconds of the log."""
    return utc_text(t_s) if t_s >= EPOCH_AFTER_S else f"{_num(t_s)} s"


def _img(png: bytes | None, alt: str) -> str:
    if png is None:
        return ""
    data = base64.b64encode(png).decode()
    return f'<p><img alt="{escape(alt)}" src="data:image/png;base64,{data}"></p>'


_NEXT_EXPERIMENT = {
    "J": "steps or a chirp: J shows in the acceleration",
    "d": "ramps at two or more speeds: d shows in how the torque grows with speed",
    "tau_c": "constant-speed motion in both directions: tau_c is the jump between them",
    "tau_u": "motion over a wider angle in both directions: tau_u shows in how the torque "
    "changes with g(phi)",
    "tau_v": "motion over a wider angle in both directions: tau_v shows in how the torque "
    "changes with sin(phi), apart from cos(phi)'s tau_u",
}


def _units_names(linear: bool) -> tuple[dict[str, str], dict[str, str]]:
    if linear:
        return (
            {"J": "kg", "d": "N s/m", "tau_c": "N", "tau_u": "N"},
            {"J": "M", "d": "Fv", "tau_c": "Fc", "tau_u": "offset"},
        )
    return (
        {"J": "kg m²", "d": "N m s/rad", "tau_c": "N m", "tau_u": "N m", "tau_v": "N m"},
        {"J": "J", "d": "d", "tau_c": "τc", "tau_u": "τu", "tau_v": "τv"},
    )


def _all_warnings(result: AnalysisResult) -> list[str]:
    """Every warning once: the run's own, each log's (prefixed with its path), each
    segment's (prefixed with its label). The run's warnings repeat its logs' (the command
    line prints them so): those are listed with their log's path only."""
    seen: dict[str, None] = {}
    of_logs = {w for f in result.logs for w in f.warnings}
    for w in result.warnings:
        if w not in of_logs:
            seen.setdefault(w)
    for f in result.logs:
        for w in f.warnings:
            seen.setdefault(f"{f.path}: {w}")
    for seg in result.segments:
        for w in seg.warnings:
            seen.setdefault(f"{seg.label}: {w}")
    return list(seen)


def _verdict(result: AnalysisResult, linear: bool) -> list[str]:
    """The engineer's summary per configuration: what was identified, how far to trust it,
    what to do next."""
    units, names = _units_names(linear)
    builtin = {"2c", "4c"}
    parts = ["<h2>Verdict</h2>"]
    for config in result.configurations:
        members = [result.segments[i] for i in config.index] or list(result.segments)
        present = [n for n in PARAMETER_NAMES if n in config.bounds]  # tau_v: harmonic
        identified = [n for n in present if config.bounds[n] is not None]
        missing = [n for n in present if config.bounds[n] is None]
        where = "; ".join(
            f"{escape(m.log)}, {_when(m.t_start_s)} to {_when(m.t_end_s)}" for m in config.members
        )
        grouped = (
            "" if config.labelled or len(members) == 1 else " (grouped: their estimates agree)"
        )
        parts.append(
            f"<h3>{escape(config.label)}</h3><p>{len(members)} segment(s){grouped}: {where}. "
            "<b>Identified: "
            + (", ".join(escape(names[n]) for n in identified) or "nothing")
            + "</b>"
            + (
                "; <b>not identifiable: " + ", ".join(escape(names[n]) for n in missing) + "</b>"
                if missing
                else ""
            )
            + ".</p><table><tr><th>parameter</th><th>estimate</th><th>± std</th>"
            "<th>recommended bounds</th></tr>"
        )
        for n in present:
            b = config.bounds[n]
            bounds = f"{_num(b[0])} … {_num(b[1])}" if b else "withheld"
            parts.append(
                f"<tr><td>{escape(names[n])} [{escape(units[n])}]</td>"
                f"<td class='num'>{_num(config.estimate[n])}</td>"
                f"<td class='num'>{_num(config.std[n], 2)}</td><td class='num'>{bounds}</td></tr>"
            )
        parts.append("</table><ul>")
        for seg in members:
            err = seg.fit.relative_torque_error
            allowance = seg.quality.model_error_allowance
            if not math.isfinite(err):
                continue
            parts.append(
                f"<li>How far to trust {escape(seg.label)}: the model leaves "
                f"{_num(100 * err, 2)} % of the RMS torque unexplained (relative torque error "
                f"{_num(err, 3)} while the axis moves: encoder and current noise after "
                "differentiation, and dynamics the model lacks, such as ripple or elasticity). "
                + (
                    f"The bounds therefore add r = {_num(100 * allowance, 2)} % of each "
                    "parameter to 4 std (1.25 times the batch fit's relative torque error"
                    + (
                        f", {_num(seg.batch.relative_torque_error, 3)}"
                        if seg.batch is not None
                        else ""
                    )
                    + ", at least 3 %)"
                    + (
                        ", and cover the torques the model lacks that this motion cannot tell "
                        "from it (position torques, position-dependent and Stribeck friction, "
                        "a constant torque, a current lag; each parameter's widest is named "
                        "in the warnings)"
                        if seg.batch is not None and seg.batch.confounders is not None
                        else ""
                    )
                    + ": the std measures the noise, not how wrong the model's form is."
                    if allowance
                    else ""
                )
                + "</li>"
            )
        for text in config.disagreements:
            parts.append(f"<li class='warn'>{escape(text)}</li>")
        cert = config.certificate
        if cert is not None:
            parts.append(
                "<li>Stability: the controller designed from any estimate in the J, d box "
                + (
                    "keeps every plant of the box stable with margin (<b>certified</b>)"
                    if cert.certified
                    else f"is <b>not certified</b> ({escape(cert.reason)})"
                )
                + ".</li>"
            )
        for n in missing:
            parts.append(
                f"<li>{escape(names[n])}: run another experiment with "
                f"{escape(_NEXT_EXPERIMENT[n])}.</li>"
            )
        if not all(seg.quality.both_directions for seg in members):
            parts.append(
                "<li>The axis moved in one direction only: Coulomb friction and the offset "
                "cannot be told apart; move both ways.</li>"
            )
        label = config.label
        plant = label if label in builtin else "PLANT.toml"
        parts.append(
            "<li>Next: the bounds are in <code>bounds.toml</code> beside this report, table "
            f"<code>[{escape(label)}]</code>. Check them with <code>camplat-ident "
            f"check-bounds bounds.toml --config {escape(label)}</code>; try them in "
            f"closed loop with <code>camplat-ident simulate --out check.mcap --config "
            f"{escape(plant)} --bounds bounds.toml</code>"
            + (f" (a plant file whose label is {escape(label)})" if plant == "PLANT.toml" else "")
            + ".</li></ul>"
        )
    return parts


def _segment_section(
    seg: SegmentAnalysis, units: dict[str, str], names: dict[str, str], linear: bool
) -> list[str]:
    """A segment's results: the replayed and batch estimates with their bounds and quality,
    the batch fit, the fit measures and the bounds' stability certificate."""
    parts: list[str] = []
    parts.append(
        f"<h3>{escape(seg.label)}</h3><p>{escape(seg.log)}, {_when(seg.t_start_s)} to "
        f"{_when(seg.t_end_s)}, {seg.time_s.size} samples, "
        f"{seg.quality.n_updates} informative RLS updates, "
        f"{seg.quality.resets} resets.</p>"
    )
    parts.append(
        "<table><tr><th>parameter</th><th>estimate (replay)</th><th>± std</th>"
        "<th>batch fit</th><th>± std</th>"
        "<th>recommended min</th><th>max</th><th>excited</th><th>converged</th>"
        + ("<th>truth</th>" if seg.truth else "")
        + "</tr>"
    )
    batch: Any = seg.batch.summary() if seg.batch is not None else None
    for name in seg.offset_model.names:
        b = seg.bounds[name]
        q = seg.quality.parameters[name]
        truth = f"<td class='num'>{_num(seg.truth.get(name))}</td>" if seg.truth else ""
        parts.append(
            f"<tr><td>{escape(names[name])} [{escape(units[name])}]</td>"
            f"<td class='num'>{_num(seg.estimate[name])}</td>"
            f"<td class='num'>{_num(seg.std[name], 2)}</td>"
            f"<td class='num'>{_num(batch['estimate'][name]) if batch else '–'}</td>"
            f"<td class='num'>{_num(batch['std'][name], 2) if batch else '–'}</td>"
            f"<td class='num'>{_num(b[0]) if b else 'not identifiable'}</td>"
            f"<td class='num'>{_num(b[1]) if b else '–'}</td>"
            f"<td>{_num(q.excited)}</td><td>{_num(q.converged)}</td>{truth}</tr>"
        )
    parts.append("</table>")
    if batch:
        parts.append(
            f"<p>batch fit ({escape(str(batch['method']))}, the EMPS benchmark's IDIM "
            f"procedure with a {_num(batch['cutoff_hz'], 3)} Hz cut-off from the data"
            f"{_selection(batch)}): relative torque error "
            f"{_num(batch['relative_torque_error'], 3)}, condition number "
            f"{_num(batch['condition_number'], 3)}, {batch['n_fitted']} samples "
            "fitted.</p>"
        )
        ripple = batch["ripple"]
        if ripple:
            parts.append(
                "<p>position ripple (cogging) found in the batch fit's residual and fitted: "
                f"{_num(ripple['amplitude'], 3)} {escape(units['tau_c'])} peak, "
                f"n = {_num(ripple['per_rad'], 4)} "
                f"({'rad of ripple phase per m' if linear else 'periods per turn'}), "
                f"phase {_num(ripple['phase_rad'], 3)} rad (amplitude·sin(n·angle + phase)), "
                f"{_num(ripple['periods_over_span'], 2)} periods over the motion's span; "
                f"it explained {_num(100 * ripple['residual_share'], 2)} % of the residual. "
                "The estimates are of the axis without it: the replay ran on the current with "
                "it taken off, as a cogging-compensation table on the drive would.</p>"
            )
    fit = seg.fit
    step_unit = fit.one_step_error_unit
    if linear:
        step_unit = step_unit.replace("rad", "m")
    parts.append(
        "<p>fit: relative torque error "
        f"{_num(fit.relative_torque_error, 3)} "
        f"(RMS {_num(fit.torque_rms_error, 3)} "
        f"{escape(units['tau_c'])}), free-run angle error over {_num(fit.window_s)} s "
        f"windows {_num(fit.free_run_rms_error, 3)} (relative "
        f"{_num(fit.free_run_relative_error, 3)}), one-step RMS error "
        f"{_num(fit.one_step_rms_error, 3)} "
        f"{escape(step_unit)}.</p>"
    )
    cert = seg.certificate
    if cert is not None:
        parts.append(
            f"<p>stability of the recommended bounds: "
            f"<b>{'certified' if cert.certified else 'NOT certified'}</b>, "
            f"{escape(cert.reason)}; worst damping ratio {_num(cert.worst_damping_ratio, 3)}, "
            f"worst settling time {_num(cert.worst_settling_time_s, 3)} s against the "
            f"design's t_s {_num(cert.nominal_settling_time_s, 3)} s; {cert.points} "
            "(plant, estimate) pairs of the J, d box (camplat-ident check-bounds).</p>"
        )
    return parts


def _validation_section(result: AnalysisResult) -> list[str]:
    """The --validate table: each segment's parameters applied to the validation logs."""
    if not result.validation:
        return []
    parts: list[str] = []
    parts.append(
        "<h2>Validation</h2><table><tr><th>parameters of</th><th>applied to</th>"
        "<th>relative force error</th><th>relative torque error</th>"
        "<th>free-run RMS error (1 s windows)</th>"
        "<th>simulation RMS error (whole log)</th><th>compare fit (1 s windows)</th></tr>"
    )
    for row in result.validation:
        parts.append(
            f"<tr><td>{escape(row.parameters_from)}</td><td>{escape(row.log)}"
            f" {escape(row.segment)}</td>"
            f"<td class='num'>{_num(100 * row.relative_force_error, 3)} %</td>"
            f"<td class='num'>{_num(100 * row.relative_torque_error, 3)} %</td>"
            f"<td class='num'>{_num(row.free_run_rms_error, 3)}</td>"
            f"<td class='num'>{_num(row.simulation_rms_error, 3)}</td>"
            f"<td class='num'>"
            + ", ".join(f"{_num(x, 3)} %" for x in row.compare_fit_percent)
            + "</td></tr>"
        )
    parts.append(
        "</table><p>Relative force error as the EMPS benchmark computes it "
        "(IDIM-LS procedure: 100 Hz Butterworth, central differences, decimation "
        "by 10); simulation RMS error as the nonlinear benchmark scores it (the model driven "
        "by the logged drive command from the measured state after 20 samples, over the "
        "whole log).</p>"
    )
    return parts


def _log_section(f: LogFacts) -> list[str]:
    """A log's facts: duration, rate, time base, selected fields, channels and metadata."""
    parts: list[str] = []
    info = f.info
    duration = (info.end_ns - info.start_ns) * 1e-9
    parts.append(f"<h3>{escape(f.path)}</h3>")
    parts.append(
        f"<p>duration {_num(duration)} s, rate {_num(1 / f.sample_time_s)} Hz, time base "
        f"{escape(f.time_source)}, angle <code>{escape(f.angle)}</code>, current "
        f"<code>{escape(f.current)}</code>"
        + (f", reference <code>{escape(f.reference)}</code>" if f.reference else "")
        + f", jitter {_num(f.jitter_s)} s, gaps: "
        + (", ".join(f"{_num(a)}–{_num(b)} s" for a, b in f.gaps) or "none")
        + f". Profile {escape(info.profile or '–')}, "
        + f"written by {escape(info.library or '–')}.</p>"
    )
    parts.append(
        "<table><tr><th>topic</th><th>type</th><th>encoding</th><th>messages</th>"
        "<th>rate [Hz]</th></tr>"
    )
    for c in info.channels:
        parts.append(
            f"<tr><td>{escape(c.topic)}</td><td>{escape(c.schema_name)}</td>"
            f"<td>{escape(c.message_encoding)}</td><td class='num'>{c.count}</td>"
            f"<td class='num'>{_num(c.rate_hz)}</td></tr>"
        )
    parts.append("</table>")
    if info.metadata:
        parts.append("<p>metadata:</p><ul>")
        for name, values in info.metadata.items():
            for key, value in values.items():
                text = value if len(value) < 400 else value[:400] + "…"
                parts.append(f"<li>{escape(name)}.{escape(key)}: <code>{escape(text)}</code></li>")
        parts.append("</ul>")
    return parts


def render(result: AnalysisResult, figures: dict[str, bytes | None], linear: bool) -> str:
    """The report page: the verdict first, then the warnings (once), the results per
    segment, the figures, the validation, the logs' facts and metadata, the command."""
    units, names = _units_names(linear)
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        "<title>camplat-ident report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>camplat-ident report</h1>",
        f"<p>km = {_num(result.km)} {'N/V' if linear else 'N m/A'}, sample time "
        f"{_num(result.sample_time_s)} s, {len(result.segments)} segment(s), camplat-ident "
        f"{escape(__version__)}.</p>",
        *_verdict(result, linear),
    ]
    warnings = _all_warnings(result)
    if warnings:
        parts.append("<h2>Warnings</h2><ul>")
        parts.extend(f"<li class='warn'>{escape(w)}</li>" for w in warnings)
        parts.append("</ul>")
    parts.append("<h2>Results per segment</h2>")
    for seg in result.segments:
        parts.extend(_segment_section(seg, units, names, linear))
    parts.append("<h2>Figures</h2>")
    parts.append(_img(figures.get("parameters.png"), "parameter trajectories"))
    for key in sorted(k for k in figures if k.startswith("friction_offset")):
        parts.append(_img(figures[key], "friction and offset torque"))
    parts.append(_img(figures.get("tracking.png"), "tracking"))
    parts.append(_img(figures.get("validation.png"), "validation: compare and resid"))
    parts.append(_img(figures.get("poles.png"), "closed-loop poles over the bound box"))
    parts.extend(_validation_section(result))
    parts.append("<h2>Logs: facts and metadata</h2>")
    for f in result.logs:
        parts.extend(_log_section(f))
    parts.append("<h2>Reproduce</h2>")
    parts.append(f"<pre>{escape(result.command)}</pre>")
    parts.append(
        f"<p>Recommended bounds, {escape(BOUNDS_RULE)}; see docs/estimators.md, Recommended "
        "bounds.</p></body></html>"
    )
    return "\n".join(parts)
