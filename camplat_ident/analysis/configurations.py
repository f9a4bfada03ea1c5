"""Camera configurations: the segments of one run (all its logs) that are the same axis.

A configuration is what the controller's bounds are for: the platform with one camera. A run
of several logs, or one continuous log with camera exchanges, holds each configuration in one
or more segments. They are grouped:

1. by label, where a segment has one (the log's metadata);
2. else by the consistency of their estimates: a segment joins the first configuration (in
   order of first appearance) with each of whose members it agrees, and starts the next one
   (``config-1``, ``config-2``, ...) otherwise. Two segments agree when, for every parameter
   both have bounds for, the difference of their estimates (each its batch fit's where it has
   one: the offline reference the bounds are centred on) is within K = 4 standard deviations
   of the difference, sqrt(std_a^2 + std_b^2), plus the larger of their model-error
   allowances on that side (``ParameterQuality.model_allowance``; a replay's: r |p|). The
   same torque the model lacks moves both estimates, so the allowance is not counted twice;
   a camera exchange (a J that changes by more than that) separates them. Testing each
   estimate against the other's box instead split one configuration when both boxes were
   narrow and each estimate sat just outside the other's.

Per configuration: the estimate is the members' estimates weighted by their information
(1/std^2, per parameter), its std 1/sqrt(sum of 1/std^2), taking each member's batch fit where
it has one (the offline reference, whose covariance accounts for the residual's correlation;
a replay can end off after a late reset: issue 11), else its replay; the bounds are the hull of the
members' bounds (each member's bounds hold for its own data, so the configuration's must hold
for all of them); members of a labelled configuration that do not agree are reported, not
silently merged. A configuration's bounds are certified again (``stability.certify``) when
they differ from its one member's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from camplat_ident.analysis.assess import bounds_certificate
from camplat_ident.errors import OptionError
from camplat_ident.model import PARAMETER_NAMES
from camplat_ident.results import Bounds, Configuration, Member, SegmentAnalysis

AGREE_K = 4.0  # standard deviations of the difference (the bounds' K)


def _names(segments: Sequence[SegmentAnalysis]) -> tuple[str, ...]:
    """The parameters all of ``segments`` estimate (tau_v only when all are harmonic)."""
    return PARAMETER_NAMES[: min(len(s.offset_model.names) for s in segments)]


def agree(a: SegmentAnalysis, b: SegmentAnalysis) -> tuple[bool, list[str]]:
    """Whether two segments agree (module docstring: the difference of their estimates
    within K std of the difference plus the larger model-error allowance), and the
    parameters where they do not; False without any parameter that both have bounds for
    (nothing to compare)."""
    pa_all, pb_all = _member_estimate(a), _member_estimate(b)
    compared, differ = 0, []
    for j, name in enumerate(_names((a, b))):
        if a.bounds[name] is None or b.bounds[name] is None:
            continue
        compared += 1
        (pa, sa), (pb, sb) = pa_all[j], pb_all[j]
        # the allowance on the side of a where b lies (and of b where a lies)
        side = 0 if pb < pa else 1
        allowance = max(_allowance(a, name, j)[side], _allowance(b, name, j)[1 - side])
        if not abs(pa - pb) <= AGREE_K * math.hypot(sa, sb) + allowance:
            differ.append(name)
    return compared > 0 and not differ, differ


def _allowance(seg: SegmentAnalysis, name: str, j: int) -> tuple[float, float]:
    """The model-error part of a segment's bounds below and above its estimate."""
    q = seg.quality.parameters.get(name)
    if q is not None and q.model_allowance is not None:
        return q.model_allowance
    r = seg.quality.model_error_allowance * abs(_member_estimate(seg)[j][0])
    return r, r


def _member_estimate(seg: SegmentAnalysis) -> list[tuple[float, float]]:
    """(estimate, std) per parameter: the batch fit's where there is one (the offline reference
    with its block-sandwich covariance), else the replay's."""
    if seg.batch is not None:
        sd = np.sqrt(np.clip(np.diag(seg.batch.cov), 0.0, None))
        return [(float(p), float(s)) for p, s in zip(seg.batch.p, sd, strict=True)]
    return [(seg.estimate[n], seg.std[n]) for n in seg.offset_model.names]


def _combine(members: Sequence[SegmentAnalysis]) -> tuple[dict[str, float], dict[str, float]]:
    estimate, std = {}, {}
    rows = [_member_estimate(s) for s in members]
    for j, name in enumerate(_names(members)):
        pairs = [row[j] for row in rows if math.isfinite(row[j][0]) and math.isfinite(row[j][1])]
        pairs = [(p, sd) for p, sd in pairs if sd > 0]
        if not pairs:
            estimate[name], std[name] = rows[0][j]
            continue
        weights = [1.0 / sd**2 for _, sd in pairs]
        total = sum(weights)
        estimate[name] = sum(w * p for w, (p, _) in zip(weights, pairs, strict=True)) / total
        std[name] = 1.0 / math.sqrt(total)
    return estimate, std


def _hull(members: Sequence[SegmentAnalysis]) -> Bounds:
    out: Bounds = {}
    for name in _names(members):
        known = [b for s in members if (b := s.bounds[name]) is not None]
        out[name] = (min(b[0] for b in known), max(b[1] for b in known)) if known else None
    return out


def _where(seg: SegmentAnalysis) -> str:
    return f"{seg.log} {seg.t_start_s:g}-{seg.t_end_s:g} s"


def _disagreements(label: str, members: Sequence[SegmentAnalysis]) -> list[str]:
    out = []
    for i, a in enumerate(members):
        for b in members[i + 1 :]:
            _, names = agree(a, b)
            if names:
                pa, pb = _member_estimate(a), _member_estimate(b)
                order = _names((a, b))
                values = ", ".join(
                    f"{n} {pa[order.index(n)][0]:.4g} vs {pb[order.index(n)][0]:.4g}" for n in names
                )
                out.append(
                    f"configuration {label}: {_where(a)} and {_where(b)} disagree beyond their "
                    f"uncertainty and model-error allowance (estimates compared: {values}); a "
                    "changed axis, or a mislabelled log?"
                )
    return out


def group(
    segments: Sequence[SegmentAnalysis],
    labelled: Sequence[bool],
    names: Sequence[str] = (),
) -> tuple[list[Configuration], list[str]]:
    """The configurations of a run's segments (in order of first appearance) and, per
    segment, the label of its configuration. ``labelled[i]``: segment i has a label of its own
    (the log's metadata) that names its configuration; ``names`` (``--label``) rename the
    configurations in order of first appearance."""
    groups: list[tuple[str, bool, list[int]]] = []
    by_label: dict[str, int] = {}
    auto = 0
    for i, seg in enumerate(segments):
        if labelled[i]:
            if seg.label not in by_label:
                by_label[seg.label] = len(groups)
                groups.append((seg.label, True, []))
            groups[by_label[seg.label]][2].append(i)
            continue
        home = next(
            (
                g
                for g, (_, named, idx) in enumerate(groups)
                if not named and all(agree(seg, segments[j])[0] for j in idx)
            ),
            None,
        )
        if home is None:
            auto += 1
            name = f"config-{auto}"
            while name in by_label:  # a metadata label of that name: keep them apart
                auto += 1
                name = f"config-{auto}"
            by_label[name] = len(groups)
            groups.append((name, False, [i]))
        else:
            groups[home][2].append(i)
    if len(names) > len(groups):
        msg = f"--label given {len(names)} times but only {len(groups)} configurations found"
        raise OptionError(msg)
    groups = [
        (names[g] if g < len(names) else label, named or g < len(names), idx)
        for g, (label, named, idx) in enumerate(groups)
    ]
    configs = []
    of_segment = [""] * len(segments)
    for g, (label, named, idx) in enumerate(groups):
        members = [segments[i] for i in idx]
        renamed = g < len(names)  # its segments take its name
        for i in idx:
            of_segment[i] = label
        estimate, std = _combine(members)
        bounds = _hull(members)
        T = members[0].axis.sample_time_s
        same = len(members) == 1 and members[0].label == label
        cert = members[0].certificate if same else bounds_certificate(label, bounds, T)
        configs.append(
            Configuration(
                label=label,
                members=tuple(
                    Member(s.log, s.t_start_s, s.t_end_s, label if renamed else s.label)
                    for s in members
                ),
                estimate=estimate,
                std=std,
                bounds=bounds,
                sample_time_s=T,
                disagreements=tuple(_disagreements(label, members)) if named else (),
                certificate=cert,
                labelled=named,
                index=tuple(idx),
            )
        )
    return configs, of_segment
