"""analyze: from MCAP logs to segment analyses (read -> select -> align -> segment -> assess).

The command line calls :func:`analyze_logs` and then
:func:`camplat_ident.report.outputs.write_outputs`; notebooks call :func:`analyze_logs` and use
the DataFrames of the result.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from camplat_ident._jit import compiled_here
from camplat_ident._parallel import second_process
from camplat_ident.analysis.align import (
    clean_signal,
    estimate_sample_time,
    split_at_gaps,
    to_grid,
)
from camplat_ident.analysis.assess import (
    FREE_RUN_WINDOW_S,
    assess_segment,
    data_options,
    saturated_samples,
    saturation_level,
)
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
from camplat_ident.defaults import MAX_KEPT_ROWS
from camplat_ident.errors import DataError, OptionError
from camplat_ident.estimation.signals import fill_nan
from camplat_ident.io.mcap_read import (
    LogInfo,
    Signal,
    expand_logs,
    guess_selectors,
    km_from_metadata,
    read_info,
    read_signals,
    scan_log,
    suggest_selectors,
)
from camplat_ident.io.messages import JOINT_NAME, JOINT_STATES_TOPIC, REFERENCE_TOPIC
from camplat_ident.io.selectors import Selector, SelectorError, parse_selector
from camplat_ident.model import PARAMETER_NAMES, AxisConstants, OffsetModel
from camplat_ident.options import BoundsOptions, EstimatorOptions, RlsOptions
from camplat_ident.results import (
    AnalysisResult,
    Configuration,
    LogFacts,
    SampleStamps,
    SegmentAnalysis,
    ValidationRow,
    ValidationTrace,
)

if TYPE_CHECKING:
    from concurrent.futures import Executor

    import pandas as pd

ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
CURRENT_UNITS = {"A": 1.0, "mA": 1e-3}
JOINT_STATE_TYPES = ("sensor_msgs/msg/JointState", "sensor_msgs/JointState")
SPLIT_MODES = ("auto", "gaps", "none")
MIN_SEGMENT_SAMPLES = 20  # shorter pieces are skipped (with a warning)

# Projection bounds for replaying logs of unknown axes: wide enough for a camera platform as
# for a 100 kg linear axis, so that only nonsense is projected away.
ANALYSIS_BOUNDS = BoundsOptions(
    J_kgm2=(1e-7, 1e4),
    d_nms_per_rad=(-1e4, 1e4),
    tau_c_nm=(0.0, 1e4),
    tau_u_nm=(-1e4, 1e4),
    tau_v_nm=(-1e4, 1e4),
)


@dataclass(frozen=True)
class AnalyzeOptions:
    """Options of ``analyze`` (the command-line options of the same names)."""

    angle: str | None = None
    current: str | None = None
    reference: str | None = None
    angle_unit: str = "rad"
    current_unit: str = "A"
    km: float | None = None
    time_source: str = "auto"
    rate_hz: float | None = None
    labels: tuple[str, ...] = ()
    offset_model: OffsetModel = OffsetModel.COS
    gap_s: float | None = None
    estimator: EstimatorOptions | None = None
    max_rows: int | None = MAX_KEPT_ROWS  # replay rows kept per segment (None: all)
    # several joints of a JointState log (``--joint``): each analysed on its own, with
    # position as the angle and effort as the current; ("all",) for every joint of the log
    joints: tuple[str, ...] = ()
    joint_km: tuple[tuple[str, float], ...] = ()  # (joint, km) pairs: km per joint
    # where segments begin (--split): "auto" also at rests and parameter changes
    # (camplat_ident.analysis.segmentation), "gaps" at message gaps and metadata times only, "none"
    # nowhere (one segment per log; gaps become dropped samples)
    split: str = "auto"
    # the batch fit searches its residual for a position ripple (--no-ripple: not)
    ripple: bool = True

    def __post_init__(self) -> None:
        if self.angle_unit not in ANGLE_UNITS:
            msg = f"--angle-unit {self.angle_unit!r}: use rad or deg"
            raise OptionError(msg)
        if self.current_unit not in CURRENT_UNITS:
            msg = f"--current-unit {self.current_unit!r}: use A or mA"
            raise OptionError(msg)
        if self.km is not None and not (math.isfinite(self.km) and self.km > 0):
            msg = f"--km must be > 0 (N m/A), got {self.km!r}"
            raise OptionError(msg)
        if self.rate_hz is not None and not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            msg = f"--rate must be > 0 Hz, got {self.rate_hz!r}"
            raise OptionError(msg)
        for option, text in (
            ("--angle", self.angle),
            ("--current", self.current),
            ("--reference", self.reference),
        ):
            if text is not None:
                parse_selector(text, option)  # a malformed selector is a usage error, at once
        for joint, value in self.joint_km:
            if not (math.isfinite(value) and value > 0):
                msg = f"--km {joint}={value!r}: km must be > 0 (N m/A)"
                raise OptionError(msg)
        if self.joints and (self.angle or self.current):
            msg = (
                "--joint and --angle/--current exclude each other: --joint takes each "
                "joint's position and effort"
            )
            raise OptionError(msg)
        if self.split not in SPLIT_MODES:
            msg = f"--split {self.split!r}: use one of {', '.join(SPLIT_MODES)}"
            raise OptionError(msg)
        repeated = sorted({name for name in self.labels if self.labels.count(name) > 1})
        if repeated:  # two configurations of one name: two [name] tables in bounds.toml
            msg = (
                f"--label {', '.join(repeated)} given more than once; each --label names one "
                "configuration"
            )
            raise OptionError(msg)
        if self.max_rows is not None and self.max_rows < 2:
            msg = f"max_rows must be >= 2 or None (every row), got {self.max_rows!r}"
            raise OptionError(msg)

    def estimator_options(self) -> EstimatorOptions:
        """The estimator tuning: given, or the defaults with wide bounds and the offset model."""
        if self.estimator is not None:
            return self.estimator
        return EstimatorOptions(
            rls=RlsOptions(offset_model=self.offset_model), bounds=ANALYSIS_BOUNDS
        )


def _joint_state_default(info: LogInfo, path: Path) -> tuple[str, str, str | None] | None:
    """Selectors for the simulator's topics or an unambiguous JointState with position+effort."""
    if info.channel(JOINT_STATES_TOPIC) is not None:
        ref = (
            f"{REFERENCE_TOPIC}.position[{JOINT_NAME}]"
            if info.channel(REFERENCE_TOPIC) is not None
            else None
        )
        return (
            f"{JOINT_STATES_TOPIC}.position[{JOINT_NAME}]",
            f"{JOINT_STATES_TOPIC}.effort[{JOINT_NAME}]",
            ref,
        )
    candidates = [c for c in info.channels if c.schema_name in JOINT_STATE_TYPES and c.count]
    if len(candidates) != 1:
        return None
    topic = candidates[0].topic
    suggestions = suggest_selectors(info, path).get(topic, [])
    positions = [s for s in suggestions if ".position[" in s]
    efforts = [s for s in suggestions if ".effort[" in s]
    if len(positions) == 1 and len(efforts) == 1:
        return positions[0], efforts[0], None
    return None


def _likely_selectors(opts: AnalyzeOptions) -> list[Selector]:
    """The selectors given, and the simulator's for those not given: read in the pass that
    takes the log's facts, so that the usual case reads the file once."""
    texts = [
        opts.angle or f"{JOINT_STATES_TOPIC}.position[{JOINT_NAME}]",
        opts.current or f"{JOINT_STATES_TOPIC}.effort[{JOINT_NAME}]",
        opts.reference or f"{REFERENCE_TOPIC}.position[{JOINT_NAME}]",
    ]
    out = []
    for text in texts:
        try:
            out.append(parse_selector(text))
        except SelectorError:  # reported with its option name once the log is open
            continue
    return out


def _selection_error(info: LogInfo, path: Path, missing: str) -> SelectorError:
    suggestions = suggest_selectors(info, path)
    fields = [s for values in suggestions.values() for s in values]
    listed = ", ".join(fields[:12]) if fields else "no numeric fields"
    angle, current = guess_selectors(fields)
    angle = angle or (fields[0] if fields else "TOPIC.FIELD")
    current = current or next((f for f in fields if f != angle), "TOPIC.FIELD")
    example = f"camplat-ident analyze {path} --angle {angle} --current {current} --out report"
    msg = f"{path}: cannot tell which field is the {missing}; candidates: {listed}; e.g. {example}"
    return SelectorError(msg)


def _metadata_segments(info: LogInfo) -> list[dict[str, Any]]:
    truth = info.camplat_metadata().get("truth")
    if isinstance(truth, dict) and isinstance(truth.get("segments"), list):
        return [s for s in truth["segments"] if isinstance(s, dict)]
    meta_segments = info.camplat_metadata().get("segments")
    if isinstance(meta_segments, list):
        return [s for s in meta_segments if isinstance(s, dict)]
    return []


@dataclass(frozen=True)
class _Piece:
    """A segment's signals on their grid, before the replay."""

    label: str | None
    truth: dict[str, float] | None
    time_s: np.ndarray
    angle: np.ndarray
    current: np.ndarray
    reference: np.ndarray | None
    dropped: int
    jitter_s: float
    stamps: SampleStamps | None = None
    split_reason: str = "start"  # why the piece begins: start, gap, metadata, rest, change
    origin: tuple[_Piece, int, int] | None = None  # the piece it was cut from, and where

    def alone(self) -> _Piece:
        """The piece without the log it was cut from and its stamps: what its assessment
        reads, all that goes to another process."""
        return dataclasses.replace(self, stamps=None, origin=None)

    def part(self, a: int, b: int, reason: str) -> _Piece:
        """Samples [a, b) as a piece of their own."""
        ref = self.reference[a:b] if self.reference is not None else None
        return _Piece(
            self.label,
            self.truth,
            self.time_s[a:b],
            self.angle[a:b],
            self.current[a:b],
            ref,
            int(np.isnan(self.angle[a:b]).sum()),
            self.jitter_s,
            self.stamps.part(a, b) if self.stamps is not None else None,
            reason,
            (self, a, b),
        )


def _split_piece(piece: _Piece, km: float, T: float, warnings: list[str]) -> list[_Piece]:
    """A piece cut at its rests and parameter changes (:mod:`camplat_ident.analysis.segmentation`);
    the rests are dropped."""
    from camplat_ident.analysis.segmentation import find_splits, segment_ranges

    splits = find_splits(fill_nan(piece.angle), fill_nan(piece.current), T, km)
    if not splits:
        return [piece]
    out = []
    for a, b in segment_ranges(piece.angle.size, splits):
        after = [s for s in splits if (s.rest[1] if s.rest else s.index) == a]
        reason = after[0].reason if after and a > 0 else piece.split_reason
        if b - a < MIN_SEGMENT_SAMPLES:
            warnings.append(
                f"skipped a {(b - a) * T:.3f} s piece at {piece.time_s[a]:.3f} s (too short)"
            )
            continue
        out.append(piece.part(a, b, reason))
    if not out:  # at rest throughout: kept whole, for the verdict "not identifiable"
        warnings.append(
            f"the axis rests throughout the {piece.angle.size * T:.3f} s piece at "
            f"{piece.time_s[0]:.3f} s; analysed whole"
        )
        return [piece]
    return out


def _scaled(values: np.ndarray, scale: float) -> np.ndarray:
    """values * scale, without a copy for scale 1 (long logs: each copy is 8 bytes a sample)."""
    return values if scale == 1.0 else values * scale


def unwrap_encoder(angle: np.ndarray) -> tuple[np.ndarray, int]:
    """Undo jumps of one turn (2 pi) between consecutive samples of a wrapping encoder."""
    if angle.size < 2:
        return angle, 0
    turn = 2 * math.pi
    jumps = np.diff(angle)
    np.abs(jumps, out=jumps)
    jumps -= turn
    np.abs(jumps, out=jumps)
    wraps = jumps < 0.1 * turn  # | |jump| - one turn | < 10 % of a turn
    del jumps
    if not wraps.any():
        return angle, 0
    jumps = np.diff(angle)
    correction = np.concatenate(
        [[0.0], -np.cumsum(np.where(wraps, np.round(jumps / turn) * turn, 0.0))]
    )
    return angle + correction, int(wraps.sum())


STUCK_S = 0.5  # an angle that stays within one count this long while the current is large
STUCK_GAP_S = 0.1  # stuck stretches this close (a dropout, a dither) are one stretch


def stuck_stretches(time_s: np.ndarray, angle: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [a, b) of at least STUCK_S where the angle stays at one reading.

    A stuck encoder may dither by one count, or its messages may drop out for a few samples:
    a run of a constant angle (two samples or more) continues in the next run of the same
    reading that begins within STUCK_GAP_S of its end when the samples between are within one
    count of it. A crawl (one count after another, never back) is no stretch.
    """
    from camplat_ident.estimation.batch import encoder_quantum

    # where the angle starts and stops changing (its samples are finite here: a change is
    # angle[k+1] != angle[k]); in bytes, not in 8-byte columns: a long log's signals were
    # this stage's peak of memory
    padded = np.ones(angle.size + 2, dtype=np.bool_)
    np.not_equal(angle[1:], angle[:-1], out=padded[2:-1])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    del padded
    starts, ends = edges[::2] - 1, edges[1::2]  # a run begins a sample before its first match
    if not starts.size:
        return []
    level = angle[starts]
    # the runs of one reading at most STUCK_GAP_S apart, ignoring what lies between: only
    # where they span STUCK_S can a stretch begin (a moving axis has few such runs)
    order = np.lexsort((starts, level))
    joined = (level[order][1:] == level[order][:-1]) & (
        time_s[starts[order][1:]] - time_s[ends[order][:-1] - 1] <= STUCK_GAP_S
    )
    first = np.flatnonzero(np.concatenate([[True], ~joined]))
    last = np.append(first[1:], order.size) - 1
    span = time_s[ends[order][last] - 1] - time_s[starts[order][first]]
    chain = np.repeat(np.arange(first.size), np.diff(np.append(first, order.size)))
    may_begin = np.zeros(starts.size, dtype=np.bool_)
    may_begin[order] = span[chain] >= STUCK_S
    count = 1.5 * encoder_quantum(angle)  # one count, with room for the float's rounding
    out: list[tuple[int, int]] = []
    for i in np.flatnonzero(may_begin).tolist():
        if out and starts[i] < out[-1][1]:
            continue  # within the last stretch
        j = k = i  # the stretch's last run; the run looked at
        while k + 1 < starts.size and time_s[starts[k + 1]] - time_s[ends[j] - 1] <= STUCK_GAP_S:
            k += 1
            if level[k] != level[i]:
                continue  # another reading: part of the gap, or the axis moved on
            between = angle[ends[j] : starts[k]]
            if between.size and np.abs(between - level[i]).max() > count:
                break
            j = k
        a, b = int(starts[i]), int(ends[j])
        if time_s[b - 1] - time_s[a] >= STUCK_S:
            out.append((a, b))
    return out


def signal_warnings(time_s: np.ndarray, angle: np.ndarray, current: np.ndarray) -> list[str]:
    """Stuck encoder (angle within one count for 0.5 s while the current is large) and
    saturation."""
    out = []
    peak = saturation_level(current)
    if peak is not None:
        count = saturated_samples(current, peak)
        out.append(
            f"current saturates at +-{peak:.4g} for {count} samples; these samples "
            "carry no torque information and are skipped"
        )
    if angle.size > 10 and time_s.size == angle.size:
        level = 0.0
        if current.size:
            magnitude = np.abs(current)
            level = np.percentile(magnitude, 90, overwrite_input=True)
            del magnitude
        for a, b in stuck_stretches(time_s, angle):
            if level > 0 and np.median(np.abs(current[a:b])) > 0.5 * level:
                out.append(
                    f"angle does not change from {time_s[a]:.3f} to "
                    f"{time_s[b - 1]:.3f} s while the current is large: stuck encoder?"
                )
    return out


@dataclass(frozen=True)
class _Selection:
    """What analyze reads from a log: the selectors' texts as given or guessed, parsed."""

    angle: str
    current: str
    reference: str | None
    selectors: list[Selector]  # angle, current[, reference]


def _selection(path: Path, opts: AnalyzeOptions, info: LogInfo) -> _Selection:
    """The angle, current and reference fields: the options', else a JointState default."""
    default = (
        _joint_state_default(info, path) if opts.angle is None or opts.current is None else None
    )
    angle_text = opts.angle or (default[0] if default else None)
    current_text = opts.current or (default[1] if default else None)
    if angle_text is None:
        raise _selection_error(info, path, "angle (give --angle)")
    if current_text is None:
        raise _selection_error(info, path, "current (give --current)")
    ref_text = opts.reference or (default[2] if default and opts.angle is None else None)
    selectors: list[Selector] = [
        parse_selector(angle_text, "--angle"),
        parse_selector(current_text, "--current"),
    ]
    if ref_text:
        selectors.append(parse_selector(ref_text, "--reference"))
    return _Selection(angle_text, current_text, ref_text, selectors)


@dataclass(frozen=True)
class _Cleaned:
    """The selected signals cleaned, in SI units, on their own stamps (s from the origin)."""

    angle: tuple[np.ndarray, np.ndarray]  # (time, angle), unwrapped
    current: tuple[np.ndarray, np.ndarray]
    reference: tuple[np.ndarray, np.ndarray] | None
    latency_s: np.ndarray | None  # per angle sample (log time - stamp), cleaned as the angle
    counts: dict[str, int]  # removed samples per signal and kind


def _cleaned(
    path: Path, signals: list[Signal], opts: AnalyzeOptions, log_warnings: list[str]
) -> _Cleaned:
    """Non-finite, duplicate and out-of-order samples cleaned, units applied, the encoder
    unwrapped; what looks wrong (units, wraps, stuck encoder, saturation) is warned of."""
    counts: dict[str, int] = {}
    cleaned = []
    for name, sig in zip(("angle", "current", "reference"), signals, strict=False):
        t, v, removed = clean_signal(sig.time_s, sig.values)
        for what, count in removed.items():
            counts[f"{name}_{what}"] = count
            # out-of-order stamps ("backwards": a message stamped before the one written
            # ahead of it, as a recorder's log_time order gives with jittered header stamps)
            # are sorted, not removed: counted, but no warning
            if count and what != "backwards":
                log_warnings.append(f"{name}: {count} {what} samples removed")
        if t.size < 10:
            msg = f"{path}: {sig.selector} has only {t.size} usable samples"
            raise DataError(msg)
        cleaned.append((t, v))
    latency = signals[0].latency_s  # per angle message, cleaned as the angle was
    if latency is not None and cleaned[0][0] is not signals[0].time_s:
        angle = signals[0]
        latency = clean_signal(angle.time_s, np.where(np.isfinite(angle.values), latency, np.nan))[
            1
        ]
    scale_angle = ANGLE_UNITS[opts.angle_unit]
    scale_current = CURRENT_UNITS[opts.current_unit]
    ta, va = cleaned[0][0], _scaled(cleaned[0][1], scale_angle)
    tc, vc = cleaned[1][0], _scaled(cleaned[1][1], scale_current)
    ref = (cleaned[2][0], _scaled(cleaned[2][1], scale_angle)) if len(cleaned) > 2 else None
    del cleaned
    va, unwrapped = unwrap_encoder(va)
    if unwrapped:
        log_warnings.append(
            f"angle wraps around at {unwrapped} places (jumps of one turn); unwrapped"
        )
    log_warnings.extend(signal_warnings(ta, va, vc))
    span = float(np.ptp(va))
    if opts.angle_unit == "rad" and span > 100.0:
        log_warnings.append(f"angle spans {span:.0f} rad: is it in degrees? use --angle-unit deg")
    if opts.current_unit == "A" and np.abs(vc).max() > 1000.0:
        log_warnings.append(
            f"current reaches {np.abs(vc).max():.0f} A: is it in mA? use --current-unit mA"
        )
    return _Cleaned((ta, va), (tc, vc), ref, latency, counts)


def _pieces(
    signals: _Cleaned,
    *,
    info: LogInfo,
    origin_ns: int,
    T: float,
    km: float,
    opts: AnalyzeOptions,
    log_warnings: list[str],
) -> tuple[list[_Piece], list[tuple[float, float]]]:
    """The signals on the uniform grid, cut at message gaps and metadata segments (and, with
    ``--split auto``, at rests and parameter changes); and the gaps (log times)."""
    ta, va = signals.angle
    origin_s = origin_ns * 1e-9  # signal times count from here (see Signal)
    gap_s = opts.gap_s if opts.gap_s is not None else max(0.2, 50 * T)
    runs = split_at_gaps(ta, gap_s) if opts.split != "none" else [(0, ta.size)]
    gaps = [(origin_s + float(ta[b - 1]), origin_s + float(ta[b])) for (_, b) in runs[:-1]]
    meta_segments = [
        {**s, **{k: float(s[k]) - origin_s for k in ("t_start_s", "t_end_s") if k in s}}
        for s in _metadata_segments(info)
    ]
    pieces: list[_Piece] = []
    for ri, (a, b) in enumerate(runs):
        t0, t1 = float(ta[a]), float(ta[b - 1])
        cuts = sorted(
            {
                float(s["t_start_s"])
                for s in meta_segments
                if "t_start_s" in s and t0 < float(s["t_start_s"]) < t1
            }
        )
        edges = [t0, *(cuts if opts.split != "none" else []), t1 + T]
        for ei, (lo, hi) in enumerate(itertools.pairwise(edges)):
            reason = "metadata" if ei else ("gap" if ri else "start")
            if hi - T - lo < MIN_SEGMENT_SAMPLES * T:
                log_warnings.append(f"skipped a {hi - lo:.3f} s piece at {lo:.3f} s (too short)")
                continue
            meta = next(
                (
                    s
                    for s in meta_segments
                    if float(s.get("t_start_s", -math.inf)) - 0.5 * T
                    <= lo
                    <= float(s.get("t_end_s", math.inf)) + 0.5 * T
                ),
                None,
            )
            label = str(meta["label"]) if meta and "label" in meta else None
            truth = (
                ({k: float(meta[k]) for k in PARAMETER_NAMES if k in meta} or None)
                if meta
                else None
            )
            grid = to_grid(
                lo, hi - T, T, (ta, va), signals.current, signals.reference, signals.latency_s
            )
            piece = _Piece(
                label,
                truth,
                origin_s + grid.time_s,
                grid.angle,
                grid.current,
                grid.reference,
                grid.n_dropped,
                grid.jitter_s,
                SampleStamps(origin_ns + round(lo * 1e9), T, grid.latency_s),
                reason,
            )
            # metadata segments are the log's own word on its configurations: kept whole
            if opts.split == "auto" and label is None:
                pieces.extend(_split_piece(piece, km, T, log_warnings))
            else:
                pieces.append(piece)
    return pieces, gaps


def _read_log(
    path: Path, opts: AnalyzeOptions, say: Callable[[str], None]
) -> tuple[LogFacts, list[_Piece], float, float]:
    """Read, select, clean and grid one log; split it into pieces. Returns facts, pieces, km, T."""
    say(f"reading {path}")
    likely = _likely_selectors(opts)
    scan = scan_log(path, likely, opts.time_source, likely[0] if likely else None)
    info = scan.info
    chosen = _selection(path, opts, info)
    km = opts.km if opts.km is not None else km_from_metadata(info)
    if km is None:
        msg = (
            f"{path}: no torque constant: the log's metadata has no km; give --km "
            "(N m/A, e.g. --km 0.1)"
        )
        raise DataError(msg)
    selectors = chosen.selectors
    signals = read_signals(path, selectors, opts.time_source, scan=scan, latency_of=selectors[0])
    del scan  # its columns are in the signals now
    log_warnings: list[str] = list(info.scan.warnings())
    cleaned = _cleaned(path, signals, opts, log_warnings)
    ta = cleaned.angle[0]
    T = 1.0 / opts.rate_hz if opts.rate_hz else estimate_sample_time(ta)
    origin_ns, time_source = signals[0].origin_ns, signals[0].time_source
    del signals
    pieces, gaps = _pieces(
        cleaned,
        info=info,
        origin_ns=origin_ns,
        T=T,
        km=km,
        opts=opts,
        log_warnings=log_warnings,
    )
    jitter = float(np.mean([p.jitter_s for p in pieces])) if pieces else 0.0
    facts = LogFacts(
        path=str(path),
        info=info,
        angle=chosen.angle,
        current=chosen.current,
        reference=chosen.reference,
        time_source=time_source,
        sample_time_s=T,
        n_messages={c.topic: c.count for c in info.channels},
        counts=cleaned.counts,
        gaps=gaps,
        jitter_s=jitter,
        warnings=log_warnings,
        integrity={
            "truncated": info.scan.truncated,
            "recovered_until_s": (
                info.scan.last_log_time_ns * 1e-9
                if info.scan.last_log_time_ns is not None
                else None
            ),
            "damaged_chunks": [[a * 1e-9, b * 1e-9] for a, b, _ in info.scan.damaged_chunks],
        },
    )
    return facts, pieces, km, T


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
    # the second process for the second core: the logs' work analysed here and the
    # configurations' certificates
    with second_process() as executor:
        if here:
            per_log = [_analyze_one(p, opts, say, executor) for p in logs]
        return _result(per_log, logs, opts, say, command, validate, executor)


def _result(
    per_log: list[_LogAnalysis],
    logs: Sequence[Path | str],
    opts: AnalyzeOptions,
    say: Callable[[str], None],
    command: str,
    validate: Sequence[str | Path],
    executor: Executor | None,
) -> AnalysisResult:
    """The run's result from its logs' analyses: the segments labelled, grouped into
    configurations (their certificates made with ``executor``) and validated."""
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
    configs, of_segment = group_configurations(segments, labelled, opts.labels, executor=executor)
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
