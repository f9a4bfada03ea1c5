"""Writing the outputs of ``analyze`` into a directory, atomically.

Every file is first written under a temporary name in the output directory; only when all of
them are complete are they renamed into place. A failed or interrupted run leaves the previous
outputs as they were and no half-written file.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import re
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from camplat_ident import __version__, kernel
from camplat_ident._parallel import Helper, Pending, forking, in_child
from camplat_ident.io import messages as m
from camplat_ident.io.mcap_write import ChannelData, write_mcap
from camplat_ident.model import PARAMETER_NAMES, OffsetModel
from camplat_ident.report.staging import OutputError, Staged
from camplat_ident.results import BOUNDS_RULE, AnalysisResult, SegmentAnalysis, ValidationTrace

MAX_TRAJECTORY_ROWS = 50_000  # CSV formatting costs ~20 us a row: decimate beyond this
RESULTS_TOPIC = "/camplat_ident/estimates"


def _clean(value: Any) -> Any:
    """JSON-safe: NaN and inf become null, numpy scalars plain numbers."""
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (np.floating, float)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def summary_json(result: AnalysisResult) -> str:
    """summary.json text (SI units; no NaN)."""
    return json.dumps(_clean(result.summary()), indent=2, allow_nan=False) + "\n"


def _toml_key(label: str) -> str:
    return label if re.fullmatch(r"[A-Za-z0-9_-]+", label) else json.dumps(label)


def bounds_toml(result: AnalysisResult) -> str:
    """bounds.toml in the form ``simulate --bounds`` reads: one table per configuration (the
    hull of its segments' bounds; :mod:`camplat_ident.analysis.configurations`)."""
    lines = [
        f"# Recommended plant-parameter bounds from camplat-ident {__version__}.",
        "# Made by: " + result.command.replace("\n", " "),
        *textwrap.wrap(
            "Rule: " + BOUNDS_RULE + "; see docs/estimators.md, Recommended bounds.",
            96,
            initial_indent="# ",
            subsequent_indent="#   ",
        ),
        "# Units: J kg m^2, d N m s/rad, tau_c N m, tau_u N m (linear axes: kg, N s/m, N, N).",
        *(
            ["# tau_v N m: the sin(phi) torque of --offset-model harmonic (tau_u the cos(phi))."]
            if any(s.offset_model == OffsetModel.HARMONIC for s in result.segments)
            else []
        ),
        "# Parameters the data did not excite are left out (not identifiable).",
        "# sample_time_s: the log's, for `camplat-ident check-bounds` (the stability check).",
        "",
    ]
    configs = result.configurations
    tables = [c.table for c in configs]
    repeated = sorted({t for t in tables if tables.count(t) > 1})
    if repeated:  # a TOML file may define a table once (analyze_logs keeps labels unique)
        msg = f"bounds.toml: two configurations named {', '.join(repeated)}"
        raise OutputError(msg)
    for config in configs:
        sources = "; ".join(f"{m.log} {m.t_start_s:g}-{m.t_end_s:g} s" for m in config.members)
        lines.append(f"# from {sources}")
        key = _toml_key(config.label)
        lines.append(f"[{_toml_key(config.joint)}.{key}]" if config.joint else f"[{key}]")
        for name in PARAMETER_NAMES:
            b = config.bounds.get(name)
            if b is not None:
                lines.append(f"{name} = [{b[0]!r}, {b[1]!r}]")
        lines.append(f"sample_time_s = {config.sample_time_s!r}")
        lines.append("")
    return "\n".join(lines)


MODEL_LAYOUT = "camplat-ident model 1"
OFFSET_TEXT = {
    OffsetModel.COS: "cos(phi)",
    OffsetModel.CONST: "constant",
    OffsetModel.HARMONIC: "tau_u*cos(phi) + tau_v*sin(phi)",
}
"""The ``offset`` entry of the model export per offset model."""


def model_document(result: AnalysisResult) -> dict[str, Any]:
    """The identified models in the layout of ``analyze --export`` (docs/formats.md, Model export):
    per segment the plant (5) with both estimates, their std, the bounds and the certificate,
    and the linear part as continuous state-space matrices and a transfer function."""
    from camplat_ident.model import linear_state_space

    segments = []
    for seg in result.segments:
        models = {}
        for which in ("replay", "batch"):
            if which == "batch" and seg.batch is None:
                continue
            p = seg.parameters(which)
            A, B, C, D = linear_state_space(p[0], p[1], seg.axis.km_nm_per_a)
            models[which] = {
                "parameters": dict(zip(seg.offset_model.names, map(float, p), strict=True)),
                "state_space": {"A": A.tolist(), "B": B.tolist(), "C": C.tolist(), "D": D.tolist()},
                "transfer_function": {
                    "num": [seg.axis.km_nm_per_a],
                    "den": [float(p[0]), float(p[1]), 0.0],
                },
            }
        segments.append(
            {
                "label": seg.label,
                "log": seg.log,
                "km": seg.axis.km_nm_per_a,
                "sample_time_s": seg.axis.sample_time_s,
                "offset": OFFSET_TEXT[seg.offset_model],
                "std": dict(seg.std),
                "bounds": {k: (list(v) if v else None) for k, v in seg.bounds.items()},
                "certificate": seg.certificate.summary() if seg.certificate else None,
                "models": models,
            }
        )
    return {
        "layout": MODEL_LAYOUT,
        "model": "J*phi_dd = km*I - d*phi_d - tau_c*sgn(phi_d) - tau_u*g(phi)",
        "state": ["phi", "phi_d"],
        "input": "current (A; drive units for linear axes)",
        "output": "phi (rad; m for linear axes)",
        "linear_part": "x' = A x + B I, y = C x: friction and offset act as a torque "
        "disturbance -tau_c*sgn(phi_d) - tau_u*g(phi) (divide by km for its current)",
        "tool": f"camplat-ident {__version__}",
        "segments": segments,
    }


def trajectories_csv(result: AnalysisResult) -> str:
    """Per-sample trajectories (time_s, the kernel's output columns, segment), decimated to at
    most MAX_TRAJECTORY_ROWS rows in all. Numbers are written with numpy, several times faster
    than pandas' per-value float formatting: time_s with 17 significant digits (it reads back
    as the same double: epoch stamps keep their sample spacing), the estimates with 9."""
    total = sum(seg.replay.outputs.shape[0] for seg in result.segments)
    stride = max(1, math.ceil(total / MAX_TRAJECTORY_ROWS))
    columns = result.segments[0].replay.columns if result.segments else ()
    # theta_5 and tau_v_hat only when a segment has the harmonic offset model (they are NaN
    # and 0 otherwise): the file keeps its columns for the others
    if not any(s.offset_model == OffsetModel.HARMONIC for s in result.segments):
        columns = columns[: kernel.OUT_THETA5]
    buf = io.StringIO()
    buf.write(",".join(("time_s", *columns, "segment")) + "\n")
    for seg in result.segments:
        out = seg.replay.outputs[::stride, : len(columns)]
        t = seg.t_start_s + seg.replay.sample_index[::stride] * seg.axis.sample_time_s
        block = io.StringIO()
        fmt = ["%.17g"] + ["%.9g"] * out.shape[1]
        np.savetxt(block, np.column_stack([t, out]), fmt=fmt, delimiter=",")
        label = seg.label.replace('"', '""')
        suffix = f',"{label}"\n' if ("," in label or '"' in label) else f",{label}\n"
        buf.write(block.getvalue().replace("\n", suffix))
    return buf.getvalue()


def _results_channels(result: AnalysisResult) -> list[ChannelData]:
    """The estimates as one channel: header.stamp the sample's own stamp and log_time its
    source angle message's log_time, both in exact integer ns (a log without exact stamps,
    arrays given from Python, falls back to the float seconds)."""
    stamps, logs, cols, resets = [], [], [], []
    for seg in result.segments:
        out = seg.replay.outputs
        index = seg.replay.sample_index
        if seg.stamps is not None:
            stamps.append(seg.stamps.stamp_ns(index))
            logs.append(seg.stamps.log_time_ns(index))
        else:
            t = seg.t_start_s + index * seg.axis.sample_time_s
            stamps.append(np.round(t * 1e9).astype(np.int64))
            logs.append(stamps[-1])
        cols.append(m.estimate_columns(out, seg.replay.columns))
        resets.append(out[:, kernel.OUT_RESETS].astype(np.int64))
    stamp = np.concatenate(stamps)
    columns = [np.ascontiguousarray(np.concatenate(c)) for c in zip(*cols, strict=True)]
    payloads = m.encode_estimates("ros2", stamp, columns, np.concatenate(resets))
    log_time = np.concatenate(logs)
    return [
        ChannelData(
            RESULTS_TOPIC,
            "cdr",
            m.ESTIMATES.name,
            "ros2msg",
            m.ESTIMATES.msgdef.encode(),
            log_time,
            stamp,
            payloads,
        )
    ]


def _makers(
    segments: tuple[SegmentAnalysis, ...],
    validation_windows: tuple[ValidationTrace, ...],
    linear: bool,
) -> dict[str, Callable[[], Any]]:
    """The figures' makers by stem, in the report's order."""
    from camplat_ident.report import figures as fig

    makers: dict[str, Callable[[], Any]] = {
        "parameters": lambda: fig.parameters_figure(segments, linear)
    }
    for i, seg in enumerate(segments):
        makers[f"friction_offset_{i + 1}" if i else "friction_offset"] = functools.partial(
            fig.friction_offset_figure, seg, linear
        )
    makers["tracking"] = lambda: fig.tracking_figure(segments, linear)
    makers["validation"] = lambda: fig.validation_figure(segments, validation_windows, linear)
    makers["poles"] = lambda: fig.poles_figure(segments)
    return makers


def draw_figures(
    segments: tuple[SegmentAnalysis, ...],
    validation_windows: tuple[ValidationTrace, ...],
    linear: bool,
    dpi: int,
    svg: bool,
) -> dict[str, bytes]:
    """Every figure, encoded (:func:`_draw`): the work the figure helper
    (:func:`camplat_ident.report.figure_helper`) is sent. It and a forked copy of it draw
    them between them (:class:`_Drawing`) while the analysing process writes the other
    outputs."""
    drawing = _Drawing(_makers(segments, validation_windows, linear), dpi, svg)
    try:
        return drawing()
    finally:
        drawing.close()


# drawn first, as they take the longest (the validation figure has two axes per free-run
# window; docs/speed.md); then the others in the report's order
_COSTLIEST_FIRST = ("validation", "tracking", "parameters")
_QUEUED = 2048  # figures in the queue at most (2 bytes each, within any pipe's buffer)


class _Drawing:
    """The figures drawn by two processes from one queue, costliest first
    (``_COSTLIEST_FIRST``), each taking the next figure when it is free: a forked copy from
    now on, and this process when it calls this object (after its other work), which then
    gives every figure (:func:`_draw`). The queue is a pipe filled before the fork, a figure's
    place in two bytes: reads of it hand each figure to one process. A figure the copy took
    and did not send (it failed), and any beyond ``_QUEUED``, are drawn here; a copy whose
    parent has gone stops. :meth:`close` when done or not wanted (the copy is reaped)."""

    def __init__(self, makers: dict[str, Callable[[], Any]], dpi: int, svg: bool) -> None:
        order = [stem for stem in _COSTLIEST_FIRST if stem in makers]
        self._order = order + [stem for stem in makers if stem not in order]
        self._makers, self._dpi, self._svg = makers, dpi, svg
        self._owner = os.getpid()
        self._queue = -1
        self._copy: Pending[tuple[dict[str, bytes], list[str]]] = Pending(lambda: ({}, []))
        if not forking():  # one process: no queue, every figure here
            return
        self._queue, filled = os.pipe()
        places = range(min(len(self._order), _QUEUED))
        os.write(filled, b"".join(i.to_bytes(2, "little") for i in places))
        os.close(filled)
        self._copy = in_child(self._take)

    def _take(self) -> tuple[dict[str, bytes], list[str]]:
        drawn: dict[str, bytes] = {}
        taken: list[str] = []
        while self._queue >= 0 and self._owner in (os.getpid(), os.getppid()):
            place = os.read(self._queue, 2)
            if len(place) < 2:  # the queue is empty
                break
            stem = self._order[int.from_bytes(place, "little")]
            taken.append(stem)
            drawn.update(_draw({stem: self._makers[stem]}, self._dpi, self._svg))
        return drawn, taken

    def __call__(self) -> dict[str, bytes]:
        drawn, taken = self._take()
        there, taken_there = self._copy()  # (the copy failed: _take() here, which finds none)
        drawn.update(there)
        done = {*taken, *taken_there}
        left = {stem: self._makers[stem] for stem in self._order if stem not in done}
        if left:
            drawn.update(_draw(left, self._dpi, self._svg))
        return drawn

    def close(self) -> None:
        self._copy.close()
        if self._queue >= 0:
            os.close(self._queue)
            self._queue = -1


def ready_to_draw() -> None:
    """matplotlib and the drawing code imported and matplotlib's fonts loaded: a small figure
    drawn and encoded (seconds, before the first real figure could begin); the figure
    helper's preparation (:func:`camplat_ident.report.figure_helper`)."""
    from camplat_ident.report import figures as fig

    plt = fig._pyplot()
    figure, ax = plt.subplots(figsize=(2, 1), layout="constrained")
    ax.plot([0.0, 1.0], [0.0, 1.0])
    ax.set_ylabel("J [kg m²]")
    figure.suptitle("τ")
    fig.encode(figure, "png", 20)
    fig.close(figure)


def _slim(seg: SegmentAnalysis) -> SegmentAnalysis:
    """The segment without what no figure draws (the current, the stamps): less to send."""
    return dataclasses.replace(seg, current_a=np.zeros(0), stamps=None)


def _draw(makers: dict[str, Callable[[], Any]], dpi: int, svg: bool) -> dict[str, bytes]:
    """Make and encode figures: ``{stem}.png`` (and ``.svg``) for those that exist."""
    from camplat_ident.report import figures as fig

    out: dict[str, bytes] = {}
    for stem, make in makers.items():
        figure = make()
        if figure is None:
            continue
        out[f"{stem}.png"] = fig.encode(figure, "png", dpi)
        if svg:
            out[f"{stem}.svg"] = fig.encode(figure, "svg")
        fig.close(figure)
    return out


def write_outputs(
    result: AnalysisResult,
    out_dir: str | Path,
    progress: Callable[[str], None] | None = None,
    *,
    dpi: int | None = None,
    svg: bool = False,
    helper: Helper | None = None,
) -> list[Path]:
    """Write summary.json, bounds.toml, trajectories.csv, results.mcap, the figures (PNG at
    ``dpi``, default figures.DEFAULT_DPI; with ``svg`` an SVG beside each) and report.html
    into ``out_dir`` (created if missing); returns the paths written. ``helper``
    (:func:`camplat_ident.report.figure_helper`, started earlier) draws every figure while
    this process writes the other outputs; without one, a forked copy draws them meanwhile
    and this process the ones left when it has written the others."""
    from camplat_ident.report import figures as fig
    from camplat_ident.report.html import render

    say = progress or (lambda _: None)
    out = Path(out_dir)
    staged = Staged(out)
    put = staged.put
    linear = all(s.offset_model == OffsetModel.CONST for s in result.segments)
    drawing: Pending[dict[str, bytes]] | _Drawing | None = None

    try:
        makers = _makers(result.segments, result.validation_windows, linear)
        png_dpi = dpi or fig.DEFAULT_DPI
        if helper is not None:  # every figure in the helper, while this process writes
            slim = tuple(_slim(seg) for seg in result.segments)
            drawing = helper.submit(
                functools.partial(
                    draw_figures, slim, result.validation_windows, linear, png_dpi, svg
                )
            )
        else:
            # figures in a second process, while this one writes the other outputs and then
            # draws the figures left
            drawing = _Drawing(makers, png_dpi, svg)
        say("writing outputs")
        summary_text, bounds_text = summary_json(result), bounds_toml(result)
        put("summary.json", summary_text.encode())
        put("bounds.toml", bounds_text.encode())
        put("trajectories.csv", trajectories_csv(result).encode())
        write_mcap(
            staged.path("results.mcap"),
            _results_channels(result),
            library=f"camplat-ident {__version__}",
            metadata={
                "camplat_ident": {
                    "source": ", ".join(f.path for f in result.logs),
                    "tool": f"camplat-ident {__version__}",
                },
                "camplat_ident.summary": {"summary.json": summary_text},
                "camplat_ident.bounds": {"bounds.toml": bounds_text},
            },
        )
        say("drawing figures")
        drawn = drawing()
        figures: dict[str, bytes | None] = {}
        for stem in makers:  # in the report's order
            for name in (f"{stem}.png", f"{stem}.svg"):
                if name in drawn:
                    put(name, drawn[name])
            if f"{stem}.png" in drawn:
                figures[f"{stem}.png"] = drawn[f"{stem}.png"]
        put("report.html", render(result, figures, linear).encode())
        written = staged.commit()
        # figures of an earlier run that this run does not make (no reference, fewer segments)
        # (figures of this tool only: friction_offset*, and the other stems, PNG or SVG)
        for stale in [
            *out.glob("friction_offset*.png"),
            *out.glob("friction_offset*.svg"),
            *(out / f"{name}.png" for name in ("tracking", "poles", "validation")),
            *(out / f"{name}.svg" for name in ("parameters", "tracking", "poles", "validation")),
        ]:
            if stale not in written and stale.exists():
                stale.unlink()
        return written
    except OSError as err:
        msg = f"{out}: writing the outputs failed ({err.strerror}); previous outputs are untouched"
        raise OutputError(msg) from err
    finally:
        if drawing is not None:
            drawing.close()  # (an error before its figures were taken: the copy is reaped)
        staged.discard()
