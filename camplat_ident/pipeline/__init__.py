"""analyze: from MCAP logs to segment analyses (read -> select -> align -> segment -> assess).

The command line calls :func:`analyze_logs` and then
:func:`camplat_ident.report.outputs.write_outputs`; notebooks call :func:`analyze_logs` and use
the DataFrames of the result. :mod:`.options` holds :class:`AnalyzeOptions`, :mod:`.reading`
one log's way to its pieces; here they are assessed (every second segment in the second
process), grouped into configurations and validated.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from camplat_ident._jit import compiled_here
from camplat_ident._parallel import second_process
from camplat_ident.analysis.assess import FREE_RUN_WINDOW_S, assess_segment, data_options
from camplat_ident.analysis.configurations import agree
from camplat_ident.analysis.configurations import group as group_configurations
from camplat_ident.analysis.fit import (
    benchmark_force_error,
    benchmark_simulation_error,
    compare_windows,
    free_run_fit,
    torque_fit,
    window_starts,
)
from camplat_ident.errors import DataError, OptionError
from camplat_ident.io.mcap_read import expand_logs, read_info, suggest_selectors
from camplat_ident.io.selectors import SelectorError
from camplat_ident.model import AxisConstants, OffsetModel
from camplat_ident.options import EstimatorOptions
from camplat_ident.pipeline.options import AnalyzeOptions
from camplat_ident.pipeline.reading import JOINT_STATE_TYPES, _Piece, _read_log
from camplat_ident.results import (
    AnalysisResult,
    Configuration,
    LogFacts,
    SegmentAnalysis,
    ValidationRow,
    ValidationTrace,
)

if TYPE_CHECKING:
    from concurrent.futures import Executor

    import pandas as pd

__all__ = ["AnalysisResult", "AnalyzeOptions", "analyze_logs", "load_log", "stderr_progress"]


def load_log(path: str | Path, options: AnalyzeOptions | None = None) -> pd.DataFrame:
    """A log's signals as analyze sees them: selected, cleaned, in SI units, on the uniform
    grid, split into segments.

    Returns a DataFrame indexed by ``time_s`` (the log's own time base, s) with the columns
    ``segment`` (its metadata label, or ``segment-N``), ``angle_rad``, ``current_a`` and, when
    the log has one, ``reference_rad``; dropped samples are NaN. ``df.attrs`` holds ``km``
    (N m/A) and ``sample_time_s``.

    Raises
    ------
    CamplatError
        As :func:`analyze_logs`, with a one-line message.
    """
    import pandas as pd

    opts = options or AnalyzeOptions()
    _, pieces, km, T = _read_log(Path(path), opts, lambda _: None)
    frames = []
    for i, piece in enumerate(pieces):
        columns: dict[str, Any] = {
            "segment": piece.label or f"segment-{i + 1}",
            "angle_rad": piece.angle,
            "current_a": piece.current,
        }
        if piece.reference is not None:
            columns["reference_rad"] = piece.reference
        frames.append(pd.DataFrame(columns, index=pd.Index(piece.time_s, name="time_s")))
    df = pd.concat(frames) if frames else pd.DataFrame()
    df.attrs.update(km=km, sample_time_s=T)
    return df


@dataclass(frozen=True)
class _Assessing:
    """The assessment of a log's pieces (:func:`camplat_ident.analysis.assess.assess_segment`):
    a record rather than a closure, so that the second process can take pieces too."""

    log: str
    km: float
    T: float
    options: EstimatorOptions
    max_rows: int | None
    ripple: bool

    def __call__(self, piece: _Piece, executor: Executor | None = None) -> SegmentAnalysis:
        return assess_segment(
            piece.label or "",
            self.log,
            time_s=piece.time_s,
            angle_rad=piece.angle,
            current_a=piece.current,
            reference_rad=piece.reference,
            axis=AxisConstants(self.km, self.T),
            options=self.options,
            truth=piece.truth,
            facts={"dropped_samples": piece.dropped, "jitter_s": piece.jitter_s},
            max_rows=self.max_rows,
            ripple=self.ripple,
            executor=executor,
        )


_LogAnalysis = tuple[LogFacts, list[tuple[str | None, SegmentAnalysis]], float, float]
"""One log's analysis: its facts, its segments (with their metadata labels), km and T."""


def _analyze_one(
    path: Path | str,
    opts: AnalyzeOptions,
    say: Callable[[str], None] | None = None,
    executor: Executor | None = None,
) -> _LogAnalysis:
    """Read and assess one log (a path, or an fsspec URL: read from a local copy, reported
    under the URL); segments carry their metadata label (or None) beside them. ``executor``:
    the second process (:func:`camplat_ident._parallel.second_process`), or None.

    Module-level so that worker processes can run it (``analyze_logs(jobs=N)``, a Dask
    cluster).
    """
    if isinstance(path, str):
        from camplat_ident.io.remote import local_copy

        with local_copy(path) as local:
            facts, segments, km, T = _analyze_one(local, opts, say, executor)
        named = [(label, dataclasses.replace(seg, log=path)) for label, seg in segments]
        return dataclasses.replace(facts, path=path), named, km, T
    report = say or (lambda _: None)
    log_facts, pieces, km, T = _read_log(path, opts, report)
    assessing = _Assessing(str(path), km, T, opts.estimator_options(), opts.max_rows, opts.ripple)

    def told(piece: _Piece) -> _Piece:
        report(
            f"replaying {piece.label or 'a segment'}: {piece.time_s.size} samples at {1 / T:g} Hz"
        )
        return piece

    # several segments: every second one in the second process, each process making its own
    # share alone (the segments are independent; not on a first run, where the other process
    # would compile again what this one compiles); one segment: the second process takes a
    # share of its work. The progress is told here (a caller's callback may keep what it is
    # told)
    if len(pieces) > 1 and executor is not None and not compiled_here():
        pieces = [told(p) for p in pieces]
        there = {i: executor.submit(assessing, p.alone()) for i, p in enumerate(pieces) if i % 2}
        here = {i: assessing(p) for i, p in enumerate(pieces) if i % 2 == 0}
        assessments = [here[i] if i % 2 == 0 else there[i].result() for i in range(len(pieces))]
    else:
        assessments = [assessing(told(p), executor) for p in pieces]

    def assessed(piece: _Piece) -> SegmentAnalysis:
        return assessing(piece, executor)

    pieces, assessments = _unconfirmed_changes_joined(pieces, assessments, assessed, report)
    out = []
    for piece, seg in zip(pieces, assessments, strict=True):
        seg = dataclasses.replace(seg, stamps=piece.stamps, split_reason=piece.split_reason)
        if piece.dropped:
            seg = _with_warning(
                seg,
                f"{piece.dropped} dropped samples (no angle within 1.5 sample times) were skipped",
            )
        out.append((piece.label, seg))
    return log_facts, out, km, T


def _unconfirmed_changes_joined(
    pieces: list[_Piece],
    assessments: list[SegmentAnalysis],
    assessed: Callable[[_Piece], SegmentAnalysis],
    report: Callable[[str], None],
) -> tuple[list[_Piece], list[SegmentAnalysis]]:
    """Neighbours cut at a parameter change whose assessed estimates agree (the
    configurations' test: the difference within its std and the model-error allowance, in
    which the torques the model lacks count) joined again and assessed as one: the change
    detector sees the batch regression without those torques, and a ripple or a friction
    that depends on the position, seen at other angles or speeds, can look like a change."""
    groups: list[list[int]] = []
    for i, piece in enumerate(pieces):
        if groups and piece.split_reason == "change" and piece.origin is not None:
            last = pieces[groups[-1][-1]]
            contiguous = (
                last.origin is not None
                and last.origin[0] is piece.origin[0]
                and last.origin[2] == piece.origin[1]
            )
            if contiguous and all(agree(assessments[j], assessments[i])[0] for j in groups[-1]):
                groups[-1].append(i)
                continue
        groups.append([i])
    if len(groups) == len(pieces):
        return pieces, assessments
    joined_pieces, joined = [], []
    for g in groups:
        first, last = pieces[g[0]], pieces[g[-1]]
        if len(g) == 1 or first.origin is None or last.origin is None:
            joined_pieces.append(first)
            joined.append(assessments[g[0]])
            continue
        parent, a, b = first.origin[0], first.origin[1], last.origin[2]
        piece = parent.part(a, b, first.split_reason)
        report(f"joining {len(g)} segments whose estimates agree: no parameter change")
        seg = _with_warning(
            assessed(piece),
            f"{len(g) - 1} parameter change(s) found by the change detector were not kept: the "
            "segments' estimates agree within their uncertainty and the torques the model lacks",
        )
        joined_pieces.append(piece)
        joined.append(seg)
    return joined_pieces, joined


def _single_threaded_blas() -> None:
    """A worker process's BLAS/OpenMP pools at one thread: each worker is one of ``jobs``
    processes, and their default pools (one thread per core each) oversubscribe the cores:
    ``--jobs 2`` took 0.59x the serial time for 100 short logs, 2.0x with one thread each
    (benchmarks/bench_fleet.py). Dask's workers get the same from distributed's defaults.
    Nor do the workers fork copies for the second core (camplat_ident._parallel)."""
    from threadpoolctl import threadpool_limits

    from camplat_ident._parallel import stay_in_one_process

    threadpool_limits(limits=1)
    stay_in_one_process()


def analyze_logs(
    paths: Sequence[str | Path],
    options: AnalyzeOptions | None = None,
    *,
    progress: Callable[[str], None] | None = None,
    command: str = "",
    validate: Sequence[str | Path] = (),
    jobs: int = 1,
    scheduler: str | None = None,
) -> AnalysisResult:
    """Analyse one or more logs (a folder: its .mcap files; paths or fsspec URLs); with
    ``validate``, score the parameters on other logs. ``jobs`` > 1 analyses several logs in
    parallel processes, ``scheduler`` on a Dask cluster (:mod:`camplat_ident.fleet`: "local"
    or an address); the result is the same as a serial run. It leaves the process's malloc
    and paging settings as they are (a notebook's are its own); the command line sets them
    (:mod:`camplat_ident._memory`) so that freed columns of a long log go back to the system.

    Raises
    ------
    CamplatError
        (LogError, SelectorError, DataError, OptionError) with a one-line message.
    """
    opts = options or AnalyzeOptions()
    say = progress or (lambda _: None)
    if opts.joints:
        return _analyze_joints(paths, opts, say, command, validate, jobs, scheduler)
    logs = expand_logs(paths)
    here = scheduler is None and not (jobs > 1 and len(logs) > 1)
    per_log: list[_LogAnalysis] = []
    if scheduler is not None:
        from camplat_ident.fleet import map_logs

        per_log = map_logs(_analyze_one, logs, opts, scheduler, jobs, say)
    elif not here:
        from concurrent.futures import ProcessPoolExecutor

        say(f"analysing {len(logs)} logs in {min(jobs, len(logs))} processes")
        with ProcessPoolExecutor(
            max_workers=min(jobs, len(logs)), initializer=_single_threaded_blas
        ) as pool:
            per_log = list(pool.map(_analyze_one, logs, [opts] * len(logs)))
    # the second process for the second core: a share of the logs' work analysed here
    with _one_blas_thread(), second_process() as executor:
        if here:
            per_log = [_analyze_one(p, opts, say, executor) for p in logs]
        return _result(per_log, logs, opts, say, command, validate)


def _one_blas_thread() -> contextlib.AbstractContextManager[object]:
    """BLAS at one thread within (restored after): the analysis multiplies tall, thin or
    small matrices, where OpenBLAS's pool of one thread per core only waits on its threads,
    and the second core is the second process's (measured in docs/speed.md)."""
    from threadpoolctl import threadpool_limits

    limits: contextlib.AbstractContextManager[object] = threadpool_limits(1, user_api="blas")
    return limits


def _result(
    per_log: list[_LogAnalysis],
    logs: Sequence[Path | str],
    opts: AnalyzeOptions,
    say: Callable[[str], None],
    command: str,
    validate: Sequence[str | Path],
) -> AnalysisResult:
    """The run's result from its logs' analyses: the segments labelled, grouped into
    configurations and validated."""
    segments: list[SegmentAnalysis] = []
    facts: list[LogFacts] = []
    kms: list[float] = []
    sample_times: list[float] = []
    labelled: list[bool] = []  # the segment's metadata label names its configuration
    for log_facts, pieces, km, T in per_log:
        facts.append(log_facts)
        kms.append(km)
        sample_times.append(T)
        for meta_label, seg in pieces:
            labelled.append(meta_label is not None)
            label = meta_label or f"segment-{len(segments) + 1}"
            segments.append(dataclasses.replace(seg, label=label))
    if not segments:
        msg = "no segment long enough to analyse in " + ", ".join(str(p) for p in logs)
        raise DataError(msg)
    top_warnings = [w for f in facts for w in f.warnings]
    if len({round(k, 12) for k in kms}) > 1:
        top_warnings.append(f"logs disagree on km: {sorted(set(kms))}")
    configs, of_segment = group_configurations(segments, labelled, opts.labels)
    if opts.labels:  # --label names configurations: their segments carry the name
        segments = [
            dataclasses.replace(seg, label=name) if name != seg.label else seg
            for seg, name in zip(segments, of_segment, strict=True)
        ]
    _check_unique_labels(configs, opts.labels)
    for config in configs:
        top_warnings.extend(config.disagreements)
    validation, traces = [], []
    for v in validate:
        rows, windows = _validate(Path(v), opts, segments, say)
        validation.extend(rows)
        traces.extend(windows)
    return AnalysisResult(
        kms[0],
        float(np.median(sample_times)),
        tuple(segments),
        tuple(facts),
        command,
        tuple(top_warnings),
        tuple(validation),
        tuple(traces),
        tuple(configs),
        tuple(of_segment),
    )


def _check_unique_labels(configs: Sequence[Configuration], names: Sequence[str]) -> None:
    """An OptionError where a --label name is also another configuration's label (the log's
    metadata label or an automatic config-N): two configurations of one name would be two
    tables of one name in bounds.toml. Reported, not renamed: the log's own label names its
    configuration, and a --label that repeats it for another one is most likely a mistake
    in their order, which a silent suffix would hide."""
    seen: dict[str, int] = {}
    for g, config in enumerate(configs):
        if config.label not in seen:
            seen[config.label] = g
            continue
        first = seen[config.label]
        renamed, other = (first, g) if first < len(names) else (g, first)
        where = "the log's metadata" if configs[other].labelled else "the automatic grouping"
        msg = (
            f"--label {config.label}: configuration {renamed + 1} is given the name that "
            f"{where} gives configuration {other + 1}; give another name, or --label for "
            "each configuration in order of first appearance"
        )
        raise OptionError(msg)


def _joint_names(path: Path | str) -> tuple[str, list[str]]:
    """The JointState topic of a log and the names of its joints that have both a position
    and an effort."""
    if isinstance(path, str):
        from camplat_ident.io.remote import local_copy

        with local_copy(path) as local:
            return _joint_names(local)
    info = read_info(path)
    topics = [c for c in info.channels if c.schema_name in JOINT_STATE_TYPES and c.count]
    if len(topics) != 1:
        found = ", ".join(c.topic for c in topics) or "none"
        msg = f"{path}: --joint needs one JointState topic; found {found}"
        raise SelectorError(msg)
    topic = topics[0].topic
    fields = suggest_selectors(info, path).get(topic, [])
    prefix = f"{topic}.position["
    names = [f[len(prefix) : -1] for f in fields if f.startswith(prefix) and f.endswith("]")]
    return topic, [n for n in names if f"{topic}.effort[{n}]" in fields]


def _analyze_joints(
    paths: Sequence[str | Path],
    opts: AnalyzeOptions,
    say: Callable[[str], None],
    command: str,
    validate: Sequence[str | Path],
    jobs: int,
    scheduler: str | None,
) -> AnalysisResult:
    """``--joint``: each joint analysed as its own axis (position = angle, effort = current,
    its own km), the results side by side; segments and configurations carry their joint."""
    logs = expand_logs(paths)
    topic, available = _joint_names(logs[0])
    wanted = available if opts.joints == ("all",) else list(opts.joints)
    unknown = [j for j in wanted if j not in available]
    if unknown or not wanted:
        msg = (
            f"{logs[0]}: no joint {', '.join(unknown) or '(none with position and effort)'} in "
            f"{topic}; joints: {', '.join(available) or 'none'}"
        )
        raise SelectorError(msg)
    km_of = dict(opts.joint_km)
    parts = []
    for joint in wanted:
        say(f"joint {joint}")
        one = dataclasses.replace(
            opts,
            joints=(),
            joint_km=(),
            angle=f"{topic}.position[{joint}]",
            current=f"{topic}.effort[{joint}]",
            km=km_of.get(joint, opts.km),
        )
        result = analyze_logs(
            logs,
            one,
            progress=say,
            command=command,
            validate=validate,
            jobs=jobs,
            scheduler=scheduler,
        )
        parts.append(
            dataclasses.replace(
                result,
                segments=tuple(dataclasses.replace(s, joint=joint) for s in result.segments),
                configurations=tuple(
                    dataclasses.replace(c, joint=joint) for c in result.configurations
                ),
            )
        )
    first = parts[0]
    return AnalysisResult(
        first.km,
        first.sample_time_s,
        tuple(s for r in parts for s in r.segments),
        tuple(f for r in parts for f in r.logs),
        command,
        tuple(w for r in parts for w in r.warnings),
        tuple(v for r in parts for v in r.validation),
        tuple(v for r in parts for v in r.validation_windows),
        tuple(c for r in parts for c in r.configurations),
        tuple(c for r in parts for c in r.segment_configuration),
    )


def _validate(
    path: Path, opts: AnalyzeOptions, segments: list[SegmentAnalysis], say: Callable[[str], None]
) -> tuple[list[ValidationRow], list[ValidationTrace]]:
    """Each analysed segment's parameters, the replay's and the batch fit's (``parameters_from``
    "LABEL (batch)"), applied to every piece of a validation log: the rows of
    ``AnalysisResult.validation`` and the compare windows (``validation_windows``)."""
    _, pieces, km, T = _read_log(path, dataclasses.replace(opts, labels=()), say)
    rows: list[ValidationRow] = []
    traces: list[ValidationTrace] = []
    sources = []
    for seg in segments:
        sources.append((seg.label, seg, seg.parameters("replay")))
        if seg.batch is not None:
            sources.append((f"{seg.label} (batch)", seg, seg.parameters("batch")))
    for source, seg, p in sources:
        offset_cos = seg.offset_model != OffsetModel.CONST  # harmonic: cos and sin (p[4])
        for i, piece in enumerate(pieces):
            say(f"validating {seg.label} on {path}")
            gate = data_options(
                opts.estimator_options(), piece.angle, T, piece.current
            ).gate.min_speed_rad_s
            angle, current = piece.angle, piece.current
            torque = torque_fit(
                p, km, angle, current, sample_time_s=T, offset_cos=offset_cos, min_speed=gate
            )
            free = free_run_fit(p, km, angle, current, sample_time_s=T, offset_cos=offset_cos)
            length = round(FREE_RUN_WINDOW_S / T)
            windows = compare_windows(
                p,
                km,
                angle,
                current,
                sample_time_s=T,
                offset_cos=offset_cos,
                starts=window_starts(angle.size, length),
                length=length,
            )
            segment = piece.label or f"segment-{i + 1}"
            traces.append(ValidationTrace(source, str(path), segment, tuple(windows)))
            rows.append(
                ValidationRow(
                    parameters_from=source,
                    log=str(path),
                    segment=segment,
                    t_start_s=float(piece.time_s[0]),
                    t_end_s=float(piece.time_s[-1]),
                    relative_force_error=benchmark_force_error(
                        p, km, angle, current, sample_time_s=T, offset_cos=offset_cos
                    ),
                    relative_torque_error=torque.relative_torque_error,
                    free_run_rms_error=free.free_run_rms_error,
                    simulation_rms_error=benchmark_simulation_error(
                        p, km, angle, current, sample_time_s=T, offset_cos=offset_cos
                    ),
                    compare_fit_percent=tuple(w.fit_percent for w in windows),
                )
            )
    return rows, traces


def _with_warning(seg: SegmentAnalysis, text: str) -> SegmentAnalysis:
    return dataclasses.replace(seg, warnings=(*seg.warnings, text))


def stderr_progress(message: str) -> None:
    """Progress printer for the command line."""
    print(message, file=sys.stderr, flush=True)
