"""One log as analyze takes it: the angle, current and reference fields selected (given, or
a JointState log's), their samples cleaned, in SI units, the encoder unwrapped, what looks
wrong warned of (units, wraps, a stuck encoder, saturation), on the uniform grid and cut into
pieces at message gaps, metadata segments and, with ``--split auto``, rests and parameter
changes. The assessment of the pieces is the package's (:mod:`camplat_ident.pipeline`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from camplat_ident.analysis.align import (
    clean_signal,
    estimate_sample_time,
    split_at_gaps,
    to_grid,
)
from camplat_ident.analysis.assess import (
    saturated_samples,
    saturation_level,
)
from camplat_ident.errors import DataError
from camplat_ident.estimation.signals import fill_nan
from camplat_ident.io.mcap_read import (
    LogInfo,
    Signal,
    guess_selectors,
    km_from_metadata,
    read_signals,
    scan_log,
    suggest_selectors,
)
from camplat_ident.io.messages import JOINT_NAME, JOINT_STATES_TOPIC, REFERENCE_TOPIC
from camplat_ident.io.selectors import Selector, SelectorError, parse_selector
from camplat_ident.model import PARAMETER_NAMES
from camplat_ident.pipeline.options import ANGLE_UNITS, CURRENT_UNITS, AnalyzeOptions
from camplat_ident.results import (
    LogFacts,
    SampleStamps,
)

JOINT_STATE_TYPES = ("sensor_msgs/msg/JointState", "sensor_msgs/JointState")
MIN_SEGMENT_SAMPLES = 20  # shorter pieces are skipped (with a warning)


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
