"""Records of results: a segment's analysis, a camera configuration, the facts of a log and
the whole result of ``analyze``.

These records are what the pipeline returns and what the report and the outputs read. They
import only the numerics and their records (model, online, estimation, stability, align),
never io, report, pipeline or the command line, so every layer above the numerics can use
them. Their old homes (``camplat_ident.analysis.assess.SegmentAnalysis``,
``camplat_ident.analysis.configurations.Configuration``, ``camplat_ident.pipeline.AnalysisResult``
and ``LogFacts``) still import them from here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from camplat_ident.analysis.align import SampleStamps
from camplat_ident.errors import OptionError
from camplat_ident.estimation.batch import BatchEstimate
from camplat_ident.model import AxisConstants, OffsetModel, linear_state_space
from camplat_ident.online import ReplayResult
from camplat_ident.stability import Certificate

if TYPE_CHECKING:
    import pandas as pd

    from camplat_ident.io.mcap_read import LogInfo  # an annotation only: no import of io

FloatArray = NDArray[np.float64]
Bounds = dict[str, tuple[float, float] | None]


@dataclass(frozen=True)
class SegmentAnalysis:
    """The analysis of one segment of a log.

    :mod:`camplat_ident.analysis.assess` has the bounds rule.
    """

    label: str
    log: str
    axis: AxisConstants
    offset_model: OffsetModel
    time_s: FloatArray
    angle_rad: FloatArray
    current_a: FloatArray
    reference_rad: FloatArray | None
    replay: ReplayResult
    estimate: dict[str, float]
    std: dict[str, float]
    bounds: dict[str, tuple[float, float] | None]
    fit: dict[str, Any]
    quality: dict[str, Any]
    warnings: tuple[str, ...]
    truth: dict[str, float] | None = None
    facts: dict[str, Any] = field(default_factory=dict)
    friction: dict[str, Any] = field(default_factory=dict)  # see friction_points
    batch: BatchEstimate | None = None  # the batch reference estimate (None: none possible)
    certificate: Certificate | None = None  # the stability check of the recommended bounds
    stamps: SampleStamps | None = None  # the samples' exact stamps and log times (ns)
    # the head of the segment replayed from the default initial guess, as the online object
    # starts on the platform (Fig. 2's convergence; the reported replay starts warm)
    cold_start: ReplayResult | None = None
    # MATLAB's compare and resid: free-run windows simulated with the online estimate at their
    # start (fit.compare_windows) and the torque residual's autocorrelation
    compare: tuple[dict[str, Any], ...] = ()
    residual: dict[str, Any] | None = None
    joint: str = ""  # the joint of a several-joint analysis (--joint), else ""
    split_reason: str = "start"  # why the segment begins: start, gap, metadata, rest, change

    @property
    def t_start_s(self) -> float:
        """First sample time."""
        return float(self.time_s[0])

    @property
    def t_end_s(self) -> float:
        """Last sample time."""
        return float(self.time_s[-1])

    def summary_entry(self) -> dict[str, Any]:
        """This segment's entry of summary.json."""
        return {
            "label": self.label,
            "log": self.log,
            "t_start_s": self.t_start_s,
            "t_end_s": self.t_end_s,
            "split_reason": self.split_reason,
            "n_samples": int(self.time_s.size),
            "estimate": dict(self.estimate),
            "std": dict(self.std),
            "bounds": {k: (list(v) if v is not None else None) for k, v in self.bounds.items()},
            "fit": dict(self.fit),
            "quality": dict(self.quality),
            "warnings": list(self.warnings),
            **({"truth": dict(self.truth)} if self.truth else {}),
            **({"facts": dict(self.facts)} if self.facts else {}),
            "batch": self.batch.summary() if self.batch is not None else None,
            "certificate": self.certificate.summary() if self.certificate is not None else None,
            **({"joint": self.joint} if self.joint else {}),
        }

    def parameters(self, which: str = "replay") -> FloatArray:
        """(J, d, tau_c, tau_u[, tau_v]): the replayed estimate or (``which="batch"``) the
        batch fit's."""
        if which == "batch":
            if self.batch is None:
                msg = f"segment {self.label}: no batch estimate (too few moving samples)"
                raise OptionError(msg)
            return self.batch.p.copy()
        if which != "replay":
            msg = f"which must be 'replay' or 'batch', got {which!r}"
            raise OptionError(msg)
        return np.array([self.estimate[name] for name in self.offset_model.names])

    def to_control(self, which: str = "replay") -> Any:
        """The identified linear part as a python-control ``StateSpace`` (x = (phi, phi_d),
        input the current in A, output phi; :func:`camplat_ident.model.linear_state_space`);
        ``control.ss2tf`` of it is km/(J s^2 + d s). Needs ``pip install
        'camplat-ident[control]'``. Friction and unbalance are not in it (a torque
        disturbance: -tau_c sgn(phi_d) - tau_u g(phi))."""
        try:
            import control
        except ImportError as err:
            msg = "python-control is not installed: pip install 'camplat-ident[control]'"
            raise OptionError(msg) from err
        p = self.parameters(which)
        return control.ss(*linear_state_space(p[0], p[1], self.axis.km_nm_per_a))

    def to_dataframe(self) -> pd.DataFrame:
        """Per-sample trajectories (time_s index) of this segment."""
        df = self.replay.to_dataframe()
        df.index = df.index + self.t_start_s
        df.insert(0, "segment", self.label)
        return df


@dataclass(frozen=True)
class Member:
    """One segment of a configuration: its log and time range (s, the log's time base)."""

    log: str
    t_start_s: float
    t_end_s: float
    segment: str  # the segment's label


@dataclass(frozen=True)
class Configuration:
    """A camera configuration: its member segments and their combined estimate."""

    label: str
    members: tuple[Member, ...]
    estimate: dict[str, float]
    std: dict[str, float]
    bounds: Bounds
    sample_time_s: float
    disagreements: tuple[str, ...] = ()
    certificate: Certificate | None = None
    labelled: bool = True  # grouped by a label (metadata, --label), not by consistency
    index: tuple[int, ...] = field(default=())  # positions of the members in the run
    joint: str = ""  # the joint of a several-joint analysis (--joint), else ""

    @property
    def table(self) -> str:
        """Its table name in bounds.toml: the label, or JOINT.LABEL for a joint."""
        return f"{self.joint}.{self.label}" if self.joint else self.label

    def summary_entry(self) -> dict[str, Any]:
        """This configuration's entry of summary.json ``configurations[]``."""
        return {
            "label": self.label,
            "grouped_by": "label" if self.labelled else "consistency",
            "members": [
                {"log": m.log, "t_start_s": m.t_start_s, "t_end_s": m.t_end_s, "segment": m.segment}
                for m in self.members
            ],
            "estimate": dict(self.estimate),
            "std": dict(self.std),
            "bounds": {k: (list(v) if v is not None else None) for k, v in self.bounds.items()},
            "sample_time_s": self.sample_time_s,
            "disagreements": list(self.disagreements),
            "certificate": self.certificate.summary() if self.certificate is not None else None,
            **({"joint": self.joint} if self.joint else {}),
        }


@dataclass(frozen=True)
class LogFacts:
    """What was found in one log, for the report."""

    path: str
    info: LogInfo
    angle: str
    current: str
    reference: str | None
    time_source: str
    sample_time_s: float
    n_messages: dict[str, int]
    counts: dict[str, int]
    gaps: list[tuple[float, float]]
    jitter_s: float
    warnings: list[str]
    integrity: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class AnalysisResult:
    """All segments of all logs analysed, with the facts of each log."""

    km: float
    sample_time_s: float
    segments: tuple[SegmentAnalysis, ...]
    logs: tuple[LogFacts, ...]
    command: str = ""
    warnings: tuple[str, ...] = field(default=())
    validation: tuple[dict[str, Any], ...] = field(default=())
    # per validation row: the free-run windows of fit.compare_windows (validation.png)
    validation_windows: tuple[dict[str, Any], ...] = field(default=())
    configurations: tuple[Configuration, ...] = field(default=())  # see configurations.py
    segment_configuration: tuple[str, ...] = field(default=())  # each segment's configuration

    def summary(self) -> dict[str, Any]:
        """The content of summary.json."""
        return {
            "km": self.km,
            "sample_time_s": self.sample_time_s,
            "segments": [
                {**s.summary_entry(), "configuration": c}
                for s, c in zip(
                    self.segments,
                    self.segment_configuration or [s.label for s in self.segments],
                    strict=True,
                )
            ],
            "configurations": [c.summary_entry() for c in self.configurations],
            "logs": [
                {
                    "log": f.path,
                    "angle": f.angle,
                    "current": f.current,
                    "reference": f.reference,
                    "time_source": f.time_source,
                    "sample_time_s": f.sample_time_s,
                    "counts": f.counts,
                    "gaps": [list(g) for g in f.gaps],
                    "jitter_s": f.jitter_s,
                    "integrity": f.integrity,
                    "warnings": f.warnings,
                }
                for f in self.logs
            ],
            "warnings": list(self.warnings),
            "validation": [dict(v) for v in self.validation],
            "command": self.command,
        }

    def to_dataframe(self) -> pd.DataFrame:
        """One row per segment: estimates, std and bounds of J, d, tau_c, tau_u (and tau_v
        when a segment has the harmonic offset model)."""
        import pandas as pd

        rows = []
        for s in self.segments:
            row: dict[str, Any] = {
                "label": s.label,
                "log": s.log,
                "t_start_s": s.t_start_s,
                "t_end_s": s.t_end_s,
                "n_samples": int(s.time_s.size),
            }
            for name in s.offset_model.names:
                row[name] = s.estimate[name]
                row[f"{name}_std"] = s.std[name]
                b = s.bounds[name]
                row[f"{name}_min"] = b[0] if b else math.nan
                row[f"{name}_max"] = b[1] if b else math.nan
            rows.append(row)
        return pd.DataFrame(rows).set_index("label")

    def trajectories(self) -> pd.DataFrame:
        """Per-sample trajectories of all segments (time_s index, a ``segment`` column)."""
        import pandas as pd

        return pd.concat([s.to_dataframe() for s in self.segments])
