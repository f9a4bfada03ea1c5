"""The options of ``analyze`` (the command-line options of the same names), checked when made."""

from __future__ import annotations

import math
from dataclasses import dataclass

from camplat_ident.defaults import MAX_KEPT_ROWS
from camplat_ident.errors import OptionError
from camplat_ident.io.selectors import parse_selector
from camplat_ident.model import OffsetModel
from camplat_ident.options import BoundsOptions, EstimatorOptions, RlsOptions

ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
CURRENT_UNITS = {"A": 1.0, "mA": 1e-3}
SPLIT_MODES = ("auto", "gaps", "none")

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
