"""Records of results: a segment's analysis, a camera configuration, the facts of a log and
the whole result of ``analyze``.

These records are what the analysis computes and the pipeline returns, and all that the
report and the outputs read: the fit measures, the samples' stamps, the configurations and
the bounds rule's text are here, so that rendering never recomputes the analysis. They import
only the numerics whose records they hold (model, online, the batch fit, stability), never
the analysis, io, report, pipeline or the command line (io's LogInfo is an annotation only).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from camplat_ident.errors import OptionError
from camplat_ident.estimation.batch import BatchEstimate
from camplat_ident.model import AxisConstants, OffsetModel, linear_state_space
from camplat_ident.online import ReplayResult
from camplat_ident.stability import Certificate

if TYPE_CHECKING:
    import pandas as pd

    from camplat_ident.io.mcap_read import LogInfo  # an annotation only: no import of io

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Bounds = dict[str, tuple[float, float] | None]

BOUNDS_RULE = (
    "with a batch fit: p_batch +- (4*std_batch + r*|p|), widened by the fit with the columns of "
    "torques the model lacks (their amplitudes with Gaussian priors of std: position torques of "
    "1-12 cycles per turn 0.15 |tau_c|, position-dependent Coulomb 0.075 |tau_c|, Stribeck "
    "0.125 |tau_c|, a constant torque 0.075 |tau_c| + 1.25 % of the peak torque, each family's "
    "total; a current lag 0.25 sample) to 4 of its std about p_batch and about each family's "
    "posterior "
    "mean, and to include p_replay (when they disagree, p_replay +- (4*std_replay + "
    "shift_replay + r*|p_replay|)); withheld, with the confounder named, where that reaches "
    "beyond twice the parameter's size (tau_u: max(|tau_u|, |tau_c|)); without a batch fit: "
    "p_replay +- (4*std_replay + shift_replay + r*|p_replay|); r = max(3 %, 1.25 x relative "
    "torque error)"
)
"""The recommended-bounds rule in one line (bounds.toml, report.html and docs/estimators.md;
:mod:`camplat_ident.analysis.bounds` applies it)."""

FIGURE_POINTS = 4000
"""Points per plotted series: the analysis keeps its figure samples to this many (the cold
start's stride, Fig. 3c's samples) and the figures decimate every series to as many."""


@dataclass(frozen=True)
class TorqueFit:
    """How well a model's torque explains km*I where the axis moves
    (:func:`camplat_ident.analysis.fit.torque_fit`)."""

    relative_torque_error: float  # ||tau_model - km*I|| / ||km*I|| (NaN: under 10 samples)
    torque_rms_error: float  # N m (N for a linear axis)
    n_samples: int  # the moving, finite samples compared
    # RMS of each regressor (acceleration, velocity, sgn, offset terms) where it was fitted
    regressor_rms: tuple[float, ...]


@dataclass(frozen=True)
class FreeRunFit:
    """The identified plant simulated over windows from the measured state, against the
    measured angle (:func:`camplat_ident.analysis.fit.free_run_fit`)."""

    free_run_rms_error: float  # rad (m)
    free_run_relative_error: float  # to the RMS excursion within the windows
    window_s: float
    n_windows: int


@dataclass(frozen=True)
class CompareWindow:
    """One window of MATLAB's ``compare`` (:func:`camplat_ident.analysis.fit.compare_windows`)."""

    start: int  # first sample
    time_s: FloatArray  # from the window's start
    measured: FloatArray  # angle
    simulated: FloatArray  # angle of the free-run simulation
    fit_percent: float  # NRMSE fit, 100 (1 - ||y - y_sim|| / ||y - mean y||)
    torque: FloatArray  # km*I, low-passed
    torque_model: FloatArray  # the model's torque along the measured motion


@dataclass(frozen=True)
class ResidualAutocorrelation:
    """MATLAB's ``resid`` (:func:`camplat_ident.analysis.fit.residual_autocorrelation`)."""

    lag_s: FloatArray
    acf: FloatArray  # autocorrelation of the torque residual, 1 at lag 0
    band: float  # the 99 % band of a white residual, +-band
    n_samples: int  # moving samples it was taken on


@dataclass(frozen=True)
class SampleStamps:
    """The exact times of a segment's samples, in integer ns as the log holds them.

    Sample k's stamp (on the time base the analysis used) is
    ``first_ns + round((start + k)*T*1e9)`` (``start``: where a piece cut out of a longer grid
    begins on it); the log_time of the angle message it came from is that plus
    ``latency_s[k]`` (a sample without its own message, a dropped one, takes the median
    latency).
    """

    first_ns: int
    sample_time_s: float
    latency_s: FloatArray | None = None
    start: int = 0

    def stamp_ns(self, index: IntArray) -> IntArray:
        """Stamps (ns) of the samples ``index``."""
        step = (np.asarray(index, dtype=np.float64) + self.start) * (self.sample_time_s * 1e9)
        return self.first_ns + np.rint(step).astype(np.int64)

    def part(self, a: int, b: int) -> SampleStamps:
        """The stamps of samples [a, b) as a piece of their own."""
        lat = self.latency_s[a:b] if self.latency_s is not None else None
        return SampleStamps(self.first_ns, self.sample_time_s, lat, self.start + a)

    def log_time_ns(self, index: IntArray) -> IntArray:
        """log_time (ns) of the source messages of the samples ``index``."""
        stamp = self.stamp_ns(index)
        if self.latency_s is None:
            return stamp
        lat = self.latency_s[np.asarray(index)]
        bad = ~np.isfinite(lat)
        if bad.any():
            finite = self.latency_s[np.isfinite(self.latency_s)]
            lat = np.where(bad, float(np.median(finite)) if finite.size else 0.0, lat)
        return stamp + np.rint(lat * 1e9).astype(np.int64)


@dataclass(frozen=True)
class SegmentFit:
    """How well the reported estimate explains its segment (summary.json ``segments[].fit``).

    The one-step error is the RLS's, in the regression form's unit; the torque and free-run
    measures are :class:`TorqueFit` and :class:`FreeRunFit` of the estimate on the segment; the
    compare fits are the free-run windows' (each simulated with the online estimate at its
    start); the benchmark's relative force error is the EMPS benchmark's measure.
    """

    one_step_rms_error: float
    one_step_error_unit: str
    relative_torque_error: float
    torque_rms_error: float
    n_samples: int
    regressor_rms: tuple[float, ...]
    free_run_rms_error: float
    free_run_relative_error: float
    window_s: float
    n_windows: int
    compare_fit_percent: tuple[float, ...]
    benchmark_relative_force_error: float

    @classmethod
    def of(
        cls,
        *,
        one_step_rms_error: float,
        one_step_error_unit: str,
        torque: TorqueFit,
        free_run: FreeRunFit,
        compare_fit_percent: tuple[float, ...],
        benchmark_relative_force_error: float,
    ) -> SegmentFit:
        """The record from its parts."""
        return cls(
            one_step_rms_error=one_step_rms_error,
            one_step_error_unit=one_step_error_unit,
            **dataclasses.asdict(torque),
            **dataclasses.asdict(free_run),
            compare_fit_percent=compare_fit_percent,
            benchmark_relative_force_error=benchmark_relative_force_error,
        )

    def summary(self) -> dict[str, Any]:
        """summary.json's entry: the fields in order, NaN as None."""
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in dataclasses.asdict(self).items()
        }


@dataclass(frozen=True)
class ParameterQuality:
    """How far one parameter's estimate can be trusted (``segments[].quality.NAME``)."""

    excited: bool  # identifiable: bounds are recommended
    converged: bool  # moved less than the convergence share in the last quarter
    relative_std: float | None  # the replay's std over |estimate|
    batch_relative_std: float | None  # the batch fit's (None: no batch fit)
    replay_agrees_with_batch: bool | None  # within their uncertainty (None: no batch fit)
    excitation_ratio: float | None  # its torque over the unexplained torque
    # the bounds' model-error part below and above the estimate (the parameter's units), and
    # the torque the model lacks that widens them most (None: noise and the floor decide)
    model_allowance: tuple[float, float] | None = None
    confounder: str | None = None


@dataclass(frozen=True)
class SegmentQuality:
    """The replay's updates and the identifiability of each parameter
    (summary.json ``segments[].quality``: these fields, then one entry per parameter)."""

    n_updates: int  # informative RLS updates
    update_fraction: float  # of the samples
    resets: int
    nonfinite_samples: int
    both_directions: bool  # the axis moved both ways (needed for tau_c, tau_u)
    error_correlation_samples: float  # integrated autocorrelation time of the RLS error
    shift_basis: str  # what the estimate's shift compares (step vs ramp phases, halves)
    model_error_allowance: float  # the bounds rule's relative model error
    information_basis: str  # "batch covariance" or "replay"
    parameters: dict[str, ParameterQuality]  # by name, in the offset model's order

    def summary(self) -> dict[str, Any]:
        """summary.json's entry."""
        fields = (f.name for f in dataclasses.fields(self) if f.name != "parameters")
        out: dict[str, Any] = {name: getattr(self, name) for name in fields}
        out.update({name: dataclasses.asdict(q) for name, q in self.parameters.items()})
        return out


@dataclass(frozen=True)
class FrictionDirection:
    """The samples of one direction driven at constant speed (Fig. 3c)."""

    sign: int  # +1 or -1
    speed: float  # median |v|
    phi: FloatArray
    torque: FloatArray  # km*I


@dataclass(frozen=True)
class FrictionPoints:
    """Fig. 3c's samples: km*I over the angle at constant velocity, per direction."""

    phi_range: tuple[float, float] | None  # of all samples (None: no finite angle)
    directions: tuple[FrictionDirection, ...]
    index: NDArray[np.int64]  # every few of the steady samples (for tau_d_hat)
    phi: FloatArray  # their angle


@dataclass(frozen=True)
class ValidationRow:
    """One row of ``AnalysisResult.validation`` (summary.json ``validation[]``): a segment's
    parameters (the replay's or, ``parameters_from`` "LABEL (batch)", the batch fit's)
    applied to a piece of a --validate log."""

    parameters_from: str
    log: str
    segment: str
    t_start_s: float
    t_end_s: float
    relative_force_error: float  # the EMPS benchmark's
    relative_torque_error: float
    free_run_rms_error: float
    simulation_rms_error: float  # the benchmark's: the whole log simulated after 20 samples
    compare_fit_percent: tuple[float, ...]

    def summary(self) -> dict[str, Any]:
        """summary.json's entry."""
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ValidationTrace:
    """The compare windows of a validation row (validation.png)."""

    parameters_from: str
    log: str
    segment: str
    windows: tuple[CompareWindow, ...]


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
    fit: SegmentFit
    quality: SegmentQuality
    warnings: tuple[str, ...]
    truth: dict[str, float] | None = None
    facts: dict[str, Any] = field(default_factory=dict)
    friction: FrictionPoints | None = None  # Fig. 3c's samples (assess.friction_points)
    batch: BatchEstimate | None = None  # the batch reference estimate (None: none possible)
    certificate: Certificate | None = None  # the stability check of the recommended bounds
    stamps: SampleStamps | None = None  # the samples' exact stamps and log times (ns)
    # the head of the segment replayed from the default initial guess, as the online object
    # starts on the platform (Fig. 2's convergence; the reported replay starts warm)
    cold_start: ReplayResult | None = None
    # MATLAB's compare and resid: free-run windows simulated with the online estimate at their
    # start (fit.compare_windows) and the torque residual's autocorrelation
    compare: tuple[CompareWindow, ...] = ()
    residual: ResidualAutocorrelation | None = None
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
            "fit": self.fit.summary(),
            "quality": self.quality.summary(),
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
    validation: tuple[ValidationRow, ...] = field(default=())
    # per validation row: the free-run windows of fit.compare_windows (validation.png)
    validation_windows: tuple[ValidationTrace, ...] = field(default=())
    configurations: tuple[Configuration, ...] = field(default=())  # what the report renders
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
            "validation": [v.summary() for v in self.validation],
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
