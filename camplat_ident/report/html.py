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
from camplat_ident.analysis import BOUNDS_RULE, PARAMS
from camplat_ident.pipeline import AnalysisResult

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


def _when(t_s: float) -> str:
    """A segment time: a UTC date for epoch stamps (after 2001), else seconds of the log."""
    if t_s < 1e9:
        return f"{_num(t_s)} s"
    import datetime as dt

    stamp = dt.datetime.fromtimestamp(t_s, tz=dt.UTC)
    return stamp.isoformat(timespec="milliseconds").replace("+00:00", " UTC")


def _img(png: bytes | None, alt: str) -> str:
    if png is None:
        return ""
    data = base64.b64encode(png).decode()
    return f'<p><img alt="{escape(alt)}" src="data:image/png;base64,{data}"></p>'


def render(result: AnalysisResult, figures: dict[str, bytes | None], linear: bool) -> str:
    """The report page."""
    units = (
        {"J": "kg", "d": "N s/m", "tau_c": "N", "tau_u": "N"}
        if linear
        else {"J": "kg m²", "d": "N m s/rad", "tau_c": "N m", "tau_u": "N m"}
    )
    names = (
        {"J": "M", "d": "Fv", "tau_c": "Fc", "tau_u": "offset"}
        if linear
        else {"J": "J", "d": "d", "tau_c": "τc", "tau_u": "τu"}
    )
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'>",
        "<title>camplat-ident report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>camplat-ident report</h1>",
        f"<p>km = {_num(result.km)} {'N/V' if linear else 'N m/A'}, sample time "
        f"{_num(result.sample_time_s)} s, {len(result.segments)} segment(s), camplat-ident "
        f"{escape(__version__)}.</p>",
    ]
    for w in result.warnings:
        parts.append(f"<p class='warn'>warning: {escape(w)}</p>")
    parts.append("<h2>Logs</h2>")
    for f in result.logs:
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
                    parts.append(
                        f"<li>{escape(name)}.{escape(key)}: <code>{escape(text)}</code></li>"
                    )
            parts.append("</ul>")
        for w in f.warnings:
            parts.append(f"<p class='warn'>warning: {escape(w)}</p>")
    parts.append("<h2>Segments</h2>")
    for seg in result.segments:
        parts.append(
            f"<h3>{escape(seg.label)}</h3><p>{escape(seg.log)}, {_when(seg.t_start_s)} to "
            f"{_when(seg.t_end_s)}, {seg.time_s.size} samples, "
            f"{seg.quality['n_updates']} informative RLS updates, "
            f"{seg.quality['resets']} resets.</p>"
        )
        parts.append(
            "<table><tr><th>parameter</th><th>estimate (replay)</th><th>± std</th>"
            "<th>batch fit</th><th>± std</th>"
            "<th>recommended min</th><th>max</th><th>excited</th><th>converged</th>"
            + ("<th>truth</th>" if seg.truth else "")
            + "</tr>"
        )
        batch: Any = seg.batch.summary() if seg.batch is not None else None
        for name in PARAMS:
            b = seg.bounds[name]
            q = seg.quality[name]
            truth = f"<td class='num'>{_num(seg.truth.get(name))}</td>" if seg.truth else ""
            parts.append(
                f"<tr><td>{escape(names[name])} [{escape(units[name])}]</td>"
                f"<td class='num'>{_num(seg.estimate[name])}</td>"
                f"<td class='num'>{_num(seg.std[name], 2)}</td>"
                f"<td class='num'>{_num(batch['estimate'][name]) if batch else '–'}</td>"
                f"<td class='num'>{_num(batch['std'][name], 2) if batch else '–'}</td>"
                f"<td class='num'>{_num(b[0]) if b else 'not identifiable'}</td>"
                f"<td class='num'>{_num(b[1]) if b else '–'}</td>"
                f"<td>{_num(q['excited'])}</td><td>{_num(q['converged'])}</td>{truth}</tr>"
            )
        parts.append("</table>")
        if batch:
            parts.append(
                f"<p>batch fit ({escape(str(batch['method']))}, the EMPS benchmark's IDIM "
                f"procedure with a {_num(batch['cutoff_hz'], 3)} Hz cut-off from the data): "
                f"relative torque error {_num(batch['relative_torque_error'], 3)}, condition "
                f"number {_num(batch['condition_number'], 3)}, {batch['n_fitted']} samples "
                "fitted.</p>"
            )
        fit = seg.fit
        step_unit = str(fit.get("one_step_error_unit"))
        if linear:
            step_unit = step_unit.replace("rad", "m")
        parts.append(
            "<p>fit: relative torque error "
            f"{_num(fit.get('relative_torque_error'), 3)} "
            f"(RMS {_num(fit.get('torque_rms_error'), 3)} "
            f"{escape(units['tau_c'])}), free-run angle error over {_num(fit.get('window_s'))} s "
            f"windows {_num(fit.get('free_run_rms_error'), 3)} (relative "
            f"{_num(fit.get('free_run_relative_error'), 3)}), one-step RMS error "
            f"{_num(fit.get('one_step_rms_error'), 3)} "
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
        for w in seg.warnings:
            parts.append(f"<p class='warn'>warning: {escape(w)}</p>")
    if result.validation:
        parts.append(
            "<h2>Validation</h2><table><tr><th>parameters of</th><th>applied to</th>"
            "<th>relative force error</th><th>relative torque error</th>"
            "<th>free-run RMS error (1 s windows)</th>"
            "<th>simulation RMS error (whole log)</th></tr>"
        )
        for row in result.validation:
            parts.append(
                f"<tr><td>{escape(str(row['parameters_from']))}</td><td>{escape(str(row['log']))}"
                f" {escape(str(row['segment']))}</td>"
                f"<td class='num'>{_num(100 * row['relative_force_error'], 3)} %</td>"
                f"<td class='num'>{_num(100 * row['relative_torque_error'], 3)} %</td>"
                f"<td class='num'>{_num(row['free_run_rms_error'], 3)}</td>"
                f"<td class='num'>{_num(row.get('simulation_rms_error'), 3)}</td></tr>"
            )
        parts.append(
            "</table><p>Relative force error as the EMPS benchmark computes it "
            "(IDIM-LS procedure: 100 Hz Butterworth, central differences, decimation "
            "by 10); simulation RMS error as the nonlinear benchmark scores it (the model driven "
            "by the logged drive command from the measured state after 20 samples, over the "
            "whole log).</p>"
        )
    parts.append("<h2>Figures</h2>")
    parts.append(_img(figures.get("parameters.png"), "parameter trajectories"))
    for key in sorted(k for k in figures if k.startswith("friction_offset")):
        parts.append(_img(figures[key], "friction and offset torque"))
    parts.append(_img(figures.get("tracking.png"), "tracking"))
    parts.append(_img(figures.get("poles.png"), "closed-loop poles over the bound box"))
    parts.append("<h2>Reproduce</h2>")
    parts.append(f"<pre>{escape(result.command)}</pre>")
    parts.append(f"<p>Recommended bounds, {escape(BOUNDS_RULE)}; see the README.</p></body></html>")
    return "\n".join(parts)
