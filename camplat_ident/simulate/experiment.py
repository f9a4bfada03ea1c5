"""The paper's experiment (sec. VII) as a synthetic log: configurations, profiles, segments.

A run is a sequence of segments, one per camera configuration, each simulated in closed loop
with a fresh adaptive controller (the controller is off during a camera exchange), separated by
an exchange gap without messages. Times are seconds from the start of the log.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camplat_ident.errors import DataError, OptionError
from camplat_ident.model import OFFSET_MODELS, AxisConstants, OffsetModel, PlantParams
from camplat_ident.options import BoundsOptions, EstimatorOptions
from camplat_ident.simulation.closed_loop import (
    BUILTIN_CONFIGS,
    BUILTIN_KM_NM_PER_A,
    SensorOptions,
    SimulationResult,
    TruePlant,
    paper_reference,
    simulate_closed_loop,
)

FloatArray = NDArray[np.float64]
PROFILES = ("paper", "square", "ramp", "chirp")


@dataclass(frozen=True)
class SegmentConfig:
    """One camera configuration: its label and the simulated plant."""

    label: str
    plant: TruePlant


def _read_toml(path: Path, what: str) -> dict[str, Any]:
    """A TOML file as a table; a missing or unreadable file is a one-line DataError."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        msg = f"{path}: {what} file not found"
        raise DataError(msg) from err
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        msg = f"{path}: cannot read {what} ({err})"
        raise DataError(msg) from err


def load_config(spec: str) -> SegmentConfig:
    """A built-in configuration (``2c``, ``4c``) or one read from a TOML file.

    The TOML file holds ``label`` (optional, default: the file name), ``J`` (kg m^2), ``d``
    (N m s/rad), ``tau_c`` (N m), ``tau_u`` (N m), and optionally ``ripple`` (N m),
    ``ripple_per_rad``, ``offset_model`` ("cos", "const" or "harmonic") and, with "harmonic",
    ``tau_v`` (N m, the sin(phi) torque; default 0).
    """
    if spec in BUILTIN_CONFIGS:
        return SegmentConfig(spec, BUILTIN_CONFIGS[spec])
    path = Path(spec)
    if path.suffix.lower() != ".toml":
        msg = (
            f"unknown configuration {spec!r}: use a built-in one ({', '.join(BUILTIN_CONFIGS)}) "
            "or a .toml file"
        )
        raise OptionError(msg)
    table = _read_toml(path, "configuration")
    missing = [k for k in ("J", "d", "tau_c", "tau_u") if k not in table]
    if missing:
        msg = (
            f"{spec}: missing {', '.join(missing)}; a configuration needs J, d, tau_c, tau_u "
            '(example: J = 0.004, d = 0.015, tau_c = 0.01, tau_u = -0.005, label = "3c")'
        )
        raise DataError(msg)
    try:
        name = str(table.get("offset_model", "cos"))
        offset = OFFSET_MODELS.get(name)
        if offset is None:
            msg = f"{spec}: offset_model {name!r}: use {', '.join(OFFSET_MODELS)}"
            raise DataError(msg)
        if "tau_v" in table and offset != OffsetModel.HARMONIC:
            msg = f'{spec}: tau_v needs offset_model = "harmonic" (got {name!r})'
            raise DataError(msg)
        params = PlantParams(
            float(table["J"]),
            float(table["d"]),
            float(table["tau_c"]),
            float(table["tau_u"]),
            float(table.get("tau_v", 0.0)),
        )
        plant = TruePlant(
            params,
            offset,
            float(table.get("ripple", 0.0)),
            float(table.get("ripple_per_rad", 20.0)),
        )
    except (TypeError, ValueError, KeyError) as err:
        msg = f"{spec}: invalid configuration value ({err})"
        raise DataError(msg) from err
    return SegmentConfig(str(table.get("label", path.stem)), plant)


def load_bounds_file(
    path: str | Path,
) -> tuple[dict[str, BoundsOptions], dict[str, float]]:
    """Per-label plant-parameter bounds, and the sample times the file gives, from a
    bounds.toml (as ``analyze`` writes it) or a ROS 2 parameter file (.yaml, as
    ``check-bounds --export`` writes it).

    Format: one table per configuration label (``[JOINT.LABEL]`` for several joints: label
    ``JOINT.LABEL``), with ``J``, ``d``, ``tau_c``, ``tau_u`` (and ``tau_v`` for the harmonic
    offset model) as ``[min, max]`` pairs in SI units; a parameter left out keeps the default
    range::

        [2c]
        J = [0.0018, 0.0022]
        d = [0.008, 0.012]
        tau_c = [0.008, 0.012]
        tau_u = [-0.012, -0.008]
    """
    p = Path(path)
    if p.suffix.lower() in (".yaml", ".yml"):  # a ROS 2 parameter file (check-bounds --export)
        from camplat_ident.io.ros2_params import read_ros2_params

        return read_ros2_params(p)
    table = _flatten_joints(_read_toml(p, "bounds"))
    out: dict[str, BoundsOptions] = {}
    times: dict[str, float] = {}
    defaults = BoundsOptions()
    for label, entry in table.items():
        if not isinstance(entry, dict):
            msg = f"{p}: entry {label!r} is not a table; expected [label] with J, d, tau_c, tau_u"
            raise DataError(msg)
        try:
            # a parameter analyze found not identifiable is left out: keep the default range
            out[label] = BoundsOptions(
                J_kgm2=_pair(entry, "J") if "J" in entry else defaults.J_kgm2,
                d_nms_per_rad=_pair(entry, "d") if "d" in entry else defaults.d_nms_per_rad,
                tau_c_nm=_pair(entry, "tau_c") if "tau_c" in entry else defaults.tau_c_nm,
                tau_u_nm=_pair(entry, "tau_u") if "tau_u" in entry else defaults.tau_u_nm,
                tau_v_nm=_pair(entry, "tau_v") if "tau_v" in entry else defaults.tau_v_nm,
            )
        except (KeyError, TypeError, ValueError) as err:
            msg = f"{p}: [{label}] needs J, d, tau_c, tau_u as [min, max] pairs ({err})"
            raise DataError(msg) from err
        t = entry.get("sample_time_s")
        if isinstance(t, int | float) and not isinstance(t, bool) and t > 0:
            times[label] = float(t)
    return out, times


def _flatten_joints(table: dict[str, Any]) -> dict[str, Any]:
    """A several-joint bounds.toml nests ``[JOINT.LABEL]`` tables: their labels are
    ``JOINT.LABEL``."""
    out: dict[str, Any] = {}
    for key, entry in table.items():
        nested = (
            isinstance(entry, dict) and entry and all(isinstance(v, dict) for v in entry.values())
        )
        if nested:
            out.update({f"{key}.{label}": sub for label, sub in entry.items()})
        else:
            out[key] = entry
    return out


def load_bounds(path: str | Path) -> dict[str, BoundsOptions]:
    """Per-label plant-parameter bounds of a bounds file (:func:`load_bounds_file`)."""
    return load_bounds_file(path)[0]


def _pair(entry: dict[str, Any], key: str) -> tuple[float, float]:
    lo, hi = entry[key]
    return float(lo), float(hi)


def reference_profile(name: str, duration_s: float, sample_time_s: float) -> FloatArray:
    """phi_ref at n + 1 samples (rad) for a named profile.

    ``paper``: alternates every 10 s between ``square`` and ``ramp`` (sec. VII);
    ``square``: 15 deg steps between 0 and 15 deg, 2 s cycle;
    ``ramp``: triangular position ramp, +-5 deg/s, 10 s cycle (0..25 deg);
    ``chirp``: 10 deg sine sweeping from 0.1 to 2 Hz over the segment.
    """
    if name == "paper":
        return paper_reference(duration_s, sample_time_s)
    if name not in PROFILES:
        msg = f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}"
        raise OptionError(msg)
    n = round(duration_s / sample_time_s)
    t = np.arange(n + 1) * sample_time_s
    ref: FloatArray
    if name == "square":
        ref = np.where((t % 2.0) < 1.0, 0.0, np.deg2rad(15.0))
    elif name == "ramp":
        phase = t % 10.0
        ref = np.deg2rad(5.0) * np.where(phase < 5.0, phase, 10.0 - phase)
    else:
        f0, f1 = 0.1, 2.0
        rate = (f1 - f0) / max(duration_s, sample_time_s)
        ref = np.deg2rad(10.0) * np.sin(2.0 * np.pi * (f0 * t + 0.5 * rate * t * t))
    return ref


@dataclass(frozen=True, eq=False)
class ReferenceTable:
    """A reference given as a table (``excite``'s reference.csv): times from 0 (s), angles
    (rad or m); interpolated linearly at the simulation's sample instants."""

    time_s: FloatArray
    angle_rad: FloatArray

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1])

    def at(self, rate_hz: float) -> FloatArray:
        """phi_ref at the n + 1 instants k/rate, k = 0..n, n = round(duration*rate)."""
        n = round(self.duration_s * rate_hz)
        return np.interp(np.arange(n + 1) / rate_hz, self.time_s, self.angle_rad)


def load_reference_csv(path: str | Path) -> ReferenceTable:
    """reference.csv with a header naming ``time_s`` and ``angle_rad`` (excite writes it);
    times from 0, increasing, at least 10 rows."""
    p = Path(path)
    try:
        with p.open(encoding="utf-8") as f:
            header = [h.strip() for h in f.readline().split(",")]
            data = np.loadtxt(f, delimiter=",", ndmin=2)
    except FileNotFoundError as err:
        raise DataError(f"{p}: reference file not found") from err
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise DataError(f"{p}: cannot read the reference table ({err})") from err
    if "time_s" not in header or "angle_rad" not in header or data.shape[1] != len(header):
        msg = f"{p}: the reference table needs a header with time_s and angle_rad columns"
        raise DataError(msg)
    t = data[:, header.index("time_s")]
    angle = data[:, header.index("angle_rad")]
    if t.size < 10 or not (np.all(np.isfinite(t)) and np.all(np.isfinite(angle))):
        raise DataError(f"{p}: the reference table needs at least 10 finite rows")
    if abs(t[0]) > 1e-9 or np.any(np.diff(t) <= 0):
        raise DataError(f"{p}: the reference's times must start at 0 and increase")
    return ReferenceTable(t, angle)


@dataclass(frozen=True)
class ExperimentOptions:
    """How to run the experiment.

    Attributes
    ----------
    duration_s : float
        Length of each segment (s).
    profile : str
        Reference profile (see :func:`reference_profile`).
    seed : int
    noise : bool
        Realistic sensors (16-bit encoder, 3 mA current noise) or ideal ones.
    rate_hz : float
        Control and log rate.
    exchange_s : float
        Camera exchange gap between segments (no messages).
    jitter_s : float
        Standard deviation of the extra delay of log_time after header.stamp (s).
    bounds : dict
        Per-label projection bounds for the controller (from ``--bounds``).
    reference : ReferenceTable or None
        A reference table instead of ``profile`` (its duration replaces ``duration_s``; the
        axis starts at rest at its first angle).
    km_nm_per_a : float
        The drive's torque constant. Default 0.1.
    current_limit_a, current_noise_a, counts_per_rev : float, float, int or None
        The controller's current limit and, with ``noise``, the sensors (None: the defaults
        of ControlOptions and SensorOptions).
    """

    duration_s: float = 60.0
    profile: str = "paper"
    seed: int = 0
    noise: bool = True
    rate_hz: float = 1000.0
    exchange_s: float = 5.0
    jitter_s: float = 0.0
    bounds: dict[str, BoundsOptions] = field(default_factory=dict)
    reference: ReferenceTable | None = None
    km_nm_per_a: float = BUILTIN_KM_NM_PER_A
    current_limit_a: float | None = None
    current_noise_a: float | None = None
    counts_per_rev: int | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.km_nm_per_a) and self.km_nm_per_a > 0):
            raise OptionError(f"km must be > 0, got {self.km_nm_per_a!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            msg = f"duration must be > 0 s, got {self.duration_s!r}"
            raise OptionError(msg)
        if not (math.isfinite(self.rate_hz) and 10.0 <= self.rate_hz <= 100_000.0):
            msg = f"rate must be within 10..100000 Hz, got {self.rate_hz!r}"
            raise OptionError(msg)
        if self.profile not in PROFILES:
            msg = f"unknown profile {self.profile!r}; choose one of {', '.join(PROFILES)}"
            raise OptionError(msg)
        if not (math.isfinite(self.exchange_s) and self.exchange_s >= 0):
            msg = f"exchange gap must be >= 0 s, got {self.exchange_s!r}"
            raise OptionError(msg)
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0):
            msg = f"jitter must be >= 0 s, got {self.jitter_s!r}"
            raise OptionError(msg)


@dataclass(frozen=True)
class Segment:
    """A simulated segment placed on the log's time axis."""

    config: SegmentConfig
    t_start_s: float
    sim: SimulationResult

    @property
    def time_s(self) -> FloatArray:
        """Sample times on the log's time axis."""
        return self.t_start_s + self.sim.time_s

    @property
    def t_end_s(self) -> float:
        """Time of the last sample."""
        return float(self.time_s[-1])


@dataclass(frozen=True)
class Experiment:
    """All segments of a run and the axis constants."""

    axis: AxisConstants
    segments: tuple[Segment, ...]
    options: ExperimentOptions

    def truth_json(self) -> str:
        """The ``truth`` entry of the ``camplat_ident`` metadata record."""
        return json.dumps(
            {
                "km": self.axis.km_nm_per_a,
                "sample_time_s": self.axis.sample_time_s,
                "segments": [
                    {
                        "label": s.config.label,
                        "t_start_s": round(s.t_start_s, 9),
                        "t_end_s": round(s.t_end_s, 9),
                        "J": s.config.plant.params.J_kgm2,
                        "d": s.config.plant.params.d_nms_per_rad,
                        "tau_c": s.config.plant.params.tau_c_nm,
                        "tau_u": s.config.plant.params.tau_u_nm,
                        **(
                            {"tau_v": s.config.plant.params.tau_v_nm}
                            if s.config.plant.offset_model == OffsetModel.HARMONIC
                            else {}
                        ),
                        "offset_model": s.config.plant.offset_model.name.lower(),
                        "ripple_nm": s.config.plant.ripple_nm,
                    }
                    for s in self.segments
                ],
                "profile": "table" if self.options.reference is not None else self.options.profile,
                "seed": self.options.seed,
                "noise": "default" if self.options.noise else "none",
            }
        )


def run_experiment(configs: list[SegmentConfig], options: ExperimentOptions) -> Experiment:
    """Simulate the segments in sequence; segment i uses seed ``options.seed + i``."""
    if not configs:
        msg = "no configuration given; use --config 2c (repeatable)"
        raise OptionError(msg)
    axis = AxisConstants(km_nm_per_a=options.km_nm_per_a, sample_time_s=1.0 / options.rate_hz)
    sensors = SensorOptions(0, 0.0)
    if options.noise:
        default = SensorOptions()
        sensors = SensorOptions(
            default.counts_per_rev if options.counts_per_rev is None else options.counts_per_rev,
            default.current_noise_a if options.current_noise_a is None else options.current_noise_a,
        )
    table = options.reference
    if table is not None:
        ref = table.at(options.rate_hz)
    else:
        ref = reference_profile(options.profile, options.duration_s, axis.sample_time_s)
    segments = []
    t0 = 0.0
    for index, config in enumerate(configs):
        bounds = options.bounds.get(config.label)
        opts = EstimatorOptions(bounds=bounds) if bounds is not None else EstimatorOptions()
        if options.current_limit_a is not None:
            control = dataclasses.replace(opts.control, current_limit_a=options.current_limit_a)
            opts = dataclasses.replace(opts, control=control)
        if config.plant.offset_model == OffsetModel.HARMONIC:
            # the controller's estimator models (and compensates) the plant's sin(phi) torque
            opts = dataclasses.replace(
                opts, rls=dataclasses.replace(opts.rls, offset_model=OffsetModel.HARMONIC)
            )
        sim = simulate_closed_loop(
            config.plant,
            axis,
            ref,
            options=opts,
            sensors=sensors,
            seed=options.seed + index,
            initial_angle_rad=float(ref[0]) if table is not None else 0.0,
        )
        segment = Segment(config, t0, sim)
        segments.append(segment)
        t0 = segment.t_end_s + axis.sample_time_s + options.exchange_s
    return Experiment(axis, tuple(segments), options)
