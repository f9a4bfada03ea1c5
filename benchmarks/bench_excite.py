"""The independent check (oracle) of the experiment design ``camplat_ident.design.excite``.

    .venv/bin/python -m benchmarks.bench_excite [--axes 20] [--mismatch 10] [--first-seed 300]
        [--first-mismatch-seed 1100] [--duration 60] [--no-poor] [--own-loop] [--jobs 1]

The design promises, for an axis it knows, a reference whose log identifies every parameter
within the limits the engineer gives, and a prediction of the batch fit's std. This benchmark
asks it for axes it has never seen and runs its reference through the INDEPENDENT generators
(``benchmarks/axis_sweep.py``, ``benchmarks/mismatch_sweep.py``: their own plant integrator,
PID controller with its reference prefilter, sensors, stamps, drops and MCAP writer), then
analyses each log as a user would (``analyze_logs`` with km and the offset model only).

For each axis (``axis_sweep.draw_case(seed)``) the limits are those an engineer would type
(:func:`limits_for`): the angle range phi0 +- 2 reference amplitudes (rotary: at least +-30
deg), the max speed twice the case's typical speed (the peak speed of its own experiment), its
current limit, 60 s (or the case's duration if longer) at its rate; the noise is km times its
current noise (the current's noise floor :data:`NOISE_FLOOR_SHARE` of the current limit where
the case has none: an engineer cannot type 0) and its encoder step. The design is made from the
TRUE parameters with the design's default box. Targets per axis:

* ``limits``: the design's own closed loop (``d.simulation``, the package's controller, for
  which the reference is made) stays inside the angle range, the speed and the current limit;
  the independent loop's extremes are reported beside it (its PID differs, not a target);
* ``accuracy``: the batch estimate within J 2 %, d, tau_c, tau_u (and tau_v) 5 % (tau_u, tau_v
  relative to max(|tau_u|, |tau_v|, tau_c));
* ``bounds``: bounds given for every parameter, each containing the truth;
* ``std``: each achieved batch std within a factor 1.5 of ``d.prediction.std`` (ratios shown;
  not scored on a noise-free case, whose prediction the typed floor sets).

Reported beside the targets: the reference table's own room in the angle range (a controller
that tracks the reference closely follows it there), the independent loop's extremes and its
rms speed over the intended motion's, the share of samples the batch fit kept and the case's
drops. ``--own-loop`` (a diagnostic) also writes the design's own closed loop (``d.simulation``)
as a log and analyses it: where the prediction misses there too, the prediction is at fault;
where it misses only on the independent loop, the loops differ.

Mismatch cases (``mismatch_sweep.draw_case(seed)``, torques the model lacks; designed from the
base axis's true parameters): ``limits`` as above, ``bounds``: every given bound contains the
(physical) truth and J has bounds of half-width at most 5 % of J; errors and ratios reported.

The poor-source comparison (:func:`poor_source`): the package's built-in 2c platform (J 2e-3,
d 1e-2, tau_c 1e-2, tau_u -1e-2, km 0.1, 1 kHz, 16-bit, 3 mA) in the independent simulator,
its source experiment the paper's profile over +-2 deg (square wave and triangle), 60 s,
within the same limits the design is then given (+-30 deg, 4 rad/s, 2 A): the designed log's
J half-width must be at least 5 times narrower than the source's, and tau_u must get bounds
(the sources over +-1 and +-0.5 deg are shown beside it, not scored).

A refusal (the design's OptionError: infeasible limits) is listed with its message; more than
:data:`MAX_REFUSED_SHARE` of the cases refused fails the run. Seeds: axis_sweep 0-19 and
mismatch 0-39 are the estimator's tuning blocks, mismatch 1000-1099 a held-out block used
elsewhere; the defaults (300 and up, 1100 and up) are held out from both. The logs are cached in
``benchmarks/.cache/excite/`` under a name that changes with the case and the reference; the
design is made every run (its wall time is reported, the median is the design's cost).
Exit status 1 when a target fails.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks import axis_sweep, mismatch_sweep

CACHE = Path(__file__).resolve().parent / ".cache" / "excite"
DURATION_S = 60.0
MIN_HALF_RANGE_RAD = math.radians(30.0)  # rotary: the range at least +-30 deg
RANGE_AMPLITUDES = 2.0  # the range: phi0 +- this many reference amplitudes
SPEED_OVER_TYPICAL = 2.0  # the max speed: this times the case's typical speed
NOISE_FLOOR_SHARE = 1e-3  # the typed current noise of a noise-free case, of the current limit
LIMITS = {"J": 0.02, "d": 0.05, "tau_c": 0.05, "tau_u": 0.05, "tau_v": 0.05}
STD_FACTOR = 1.5
MISMATCH_J_HALF_WIDTH = 0.05
POOR_FACTOR = 5.0
POOR_AMPLITUDES_DEG = (2.0, 1.0, 0.5)  # the source's amplitudes; the target compares the first
PLATFORM_LIMITS = (MIN_HALF_RANGE_RAD, 4.0, 2.0)  # the 2c platform's +-angle, speed, current
MAX_REFUSED_SHARE = 0.1
AXIS_TARGETS = ("limits", "accuracy", "bounds", "std")
MISMATCH_TARGETS = ("limits", "bounds")
Case = axis_sweep.AxisCase | mismatch_sweep.MismatchCase


# --------------------------------------------------------------------------------------------
# what the engineer types
# --------------------------------------------------------------------------------------------


def offset_model_of(case: axis_sweep.AxisCase) -> Any:
    """The package's offset model of an axis_sweep case."""
    from camplat_ident.model import OffsetModel

    return {"const": OffsetModel.CONST, "harmonic": OffsetModel.HARMONIC}.get(
        case.offset_model, OffsetModel.COS
    )


def limits_for(
    case: axis_sweep.AxisCase, duration_s: float = DURATION_S, exact: bool = False
) -> Any:
    """ExcitationLimits an engineer would type for the axis (module docstring); ``exact``:
    ``duration_s`` even where the case's own experiment is longer (the test's short runs)."""
    from camplat_ident.design.excite import ExcitationLimits

    half = RANGE_AMPLITUDES * case.ref_amplitude
    if case.kind == "rotary":
        half = max(half, MIN_HALF_RANGE_RAD)
    return ExcitationLimits(
        angle_min_rad=case.phi0 - half,
        angle_max_rad=case.phi0 + half,
        max_speed_rad_s=SPEED_OVER_TYPICAL * case.typical_speed,
        max_current_a=case.current_limit_a,
        duration_s=duration_s if exact else max(duration_s, case.duration_s),
        rate_hz=case.rate_hz,
    )


def typed_current_noise(case: axis_sweep.AxisCase) -> float:
    """The current noise the engineer types: the case's, or the floor where it has none."""
    if case.current_noise_a > 0:
        return case.current_noise_a
    return NOISE_FLOOR_SHARE * case.current_limit_a


def noise_for(case: axis_sweep.AxisCase) -> Any:
    from camplat_ident.design.excite import SensorNoise

    return SensorNoise(
        torque_noise_nm=case.km * typed_current_noise(case), encoder_quantum_rad=case.encoder_step
    )


def plant_for(case: axis_sweep.AxisCase) -> Any:
    """The design's plant: the axis's true parameters, its km and offset model."""
    from camplat_ident.design.excite import DesignPlant
    from camplat_ident.model import PlantParams

    params = PlantParams(case.J, case.d, case.tau_c, case.tau_u, case.tau_v)
    return DesignPlant(params, case.km, offset_model_of(case))


# --------------------------------------------------------------------------------------------
# one case
# --------------------------------------------------------------------------------------------


@dataclass
class Row:
    """One case's outcome: what was designed, simulated (twice) and analysed."""

    family: str
    seed: int
    label: str
    status: str = "ok"  # ok, refused, skipped, error
    message: str = ""
    design_s: float = math.nan
    duration_s: float = math.nan
    motion: str = ""
    names: tuple[str, ...] = ()
    # the design's own closed loop (d.simulation) and the independent one, as shares of the
    # limits: the angle's room left (of the half range; < 0 outside), speed and current peaks
    design_room: float = math.nan
    design_speed: float = math.nan
    design_current: float = math.nan
    indep_room: float = math.nan
    indep_speed: float = math.nan
    indep_current: float = math.nan
    saturated: float = math.nan  # the independent loop's share of samples at its current limit
    # the rms speed of the independent loop and of the design's own over the intended motion's
    indep_speed_rms: float = math.nan
    design_speed_rms: float = math.nan
    segments: int = 0
    kept: float = math.nan  # n_fitted / n_samples of the batch fit
    method: str = ""
    errors: dict[str, float] = field(default_factory=dict)
    ratios: dict[str, float] = field(default_factory=dict)
    given: dict[str, bool] = field(default_factory=dict)
    contain: dict[str, bool] = field(default_factory=dict)
    half_widths: dict[str, float] = field(default_factory=dict)  # relative, as the errors
    predicted_half_widths: dict[str, float] = field(default_factory=dict)
    checks: dict[str, bool] = field(default_factory=dict)
    effects: tuple[str, ...] = ()
    drop_fraction: float = 0.0
    noise_free: bool = False  # the case has no current noise: the typed floor is the prediction's
    # the reference table's room in the angle range (share of the half range; < 0: it leaves it)
    reference_room: float = math.nan
    # --own-loop: the design's own closed loop (d.simulation) logged and analysed (diagnostic)
    own_errors: dict[str, float] = field(default_factory=dict)
    own_ratios: dict[str, float] = field(default_factory=dict)
    own_kept: float = math.nan

    @property
    def passed(self) -> bool:
        return self.status == "ok" and all(self.checks.values())


def scale_of(name: str, truth: dict[str, float]) -> float:
    """The scale a parameter's error is relative to: tau_u, tau_v the unbalance's."""
    if name in ("tau_u", "tau_v"):
        return max(abs(truth["tau_u"]), abs(truth.get("tau_v", 0.0)), abs(truth["tau_c"]))
    return abs(truth[name])


def _digest(case: Case, time_s: np.ndarray, reference: np.ndarray) -> str:
    h = hashlib.sha256(json.dumps(case.to_json(), sort_keys=True, default=str).encode())
    h.update(np.ascontiguousarray(time_s, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(reference, dtype=np.float64).tobytes())
    return h.hexdigest()[:12]


def log_for(
    case: Case, time_s: np.ndarray, reference: np.ndarray, cache: Path = CACHE, name: str = ""
) -> tuple[Path, dict[str, Any]]:
    """The case's log on the reference table (cached) and its simulation."""
    cache.mkdir(parents=True, exist_ok=True)
    family = "mismatch" if isinstance(case, mismatch_sweep.MismatchCase) else "axis"
    path = cache / f"{name or family}-{case.seed:04d}-{_digest(case, time_s, reference)}.mcap"
    table = (time_s, reference)
    if isinstance(case, mismatch_sweep.MismatchCase):
        if path.exists():
            return path, mismatch_sweep.simulate_with_reference(case, *table)
        tmp = path.with_suffix(".tmp")
        sim = mismatch_sweep.write_mcap(case, tmp, reference=table)
    else:
        if path.exists():
            return path, axis_sweep.simulate_with_reference(case, *table)
        tmp = path.with_suffix(".tmp")
        sim = axis_sweep.write_mcap(case, tmp, reference=table)
    tmp.replace(path)
    return path, sim


def _shares(
    angle: np.ndarray, speed: np.ndarray, current: np.ndarray, limits: Any
) -> tuple[float, float, float]:
    """(the angle's room left as a share of the half range, peak speed / max, peak |i| / max)."""
    half = 0.5 * (limits.angle_max_rad - limits.angle_min_rad)
    room = min(
        float(np.min(angle)) - limits.angle_min_rad, limits.angle_max_rad - float(np.max(angle))
    )
    return (
        room / half,
        float(np.max(np.abs(speed))) / limits.max_speed_rad_s,
        float(np.max(np.abs(current))) / limits.max_current_a,
    )


def analyse_log(path: Path, base: axis_sweep.AxisCase) -> Any:
    """The longest segment of the log's analysis with only km and the offset model given."""
    from camplat_ident.pipeline import AnalyzeOptions, analyze_logs

    result = analyze_logs([path], AnalyzeOptions(km=base.km, offset_model=offset_model_of(base)))
    return result, max(result.segments, key=lambda s: s.time_s.size)


def score(row: Row, seg: Any, truth: dict[str, float], prediction: Any) -> None:
    """Errors, std ratios, bounds and half-widths of the analysed segment into ``row``."""
    names = seg.offset_model.names
    row.names = tuple(names)
    summary = seg.batch.summary() if seg.batch is not None else None
    if summary is not None:
        row.method = str(summary["method"])
        row.kept = float(summary["n_fitted"]) / max(float(summary["n_samples"]), 1.0)
    for j, k in enumerate(names):
        scale = scale_of(k, truth)
        if summary is not None:
            row.errors[k] = (summary["estimate"][k] - truth[k]) / scale
            predicted = float(prediction.std[j]) if prediction is not None else math.nan
            row.ratios[k] = summary["std"][k] / predicted if predicted > 0 else math.nan
        b = seg.bounds[k]
        row.given[k] = b is not None
        if b is not None:
            row.contain[k] = bool(b[0] <= truth[k] <= b[1])
            row.half_widths[k] = (b[1] - b[0]) / 2.0 / scale
        else:
            row.half_widths[k] = math.nan
        if prediction is not None:
            hw = 0.5 * (float(prediction.below[j]) + float(prediction.above[j]))
            row.predicted_half_widths[k] = hw / scale


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def own_loop_log(case: Case, design: Any, cache: Path = CACHE) -> Path:
    """The design's own closed loop (``d.simulation``: the package's simulator and controller)
    written with axis_sweep's MCAP writer, every sample, its stamps exact (a diagnostic: it
    tells a prediction that misses from an independent loop that moves otherwise)."""
    base = case.base if isinstance(case, mismatch_sweep.MismatchCase) else case
    run = axis_sweep.with_reference(base, design.time_s, design.reference_rad)
    cache.mkdir(parents=True, exist_ok=True)
    ps = design.simulation
    path = cache / f"own-{base.seed:04d}-{_digest(run, ps.angle_rad, ps.current_a)}.mcap"
    if not path.exists():
        n = ps.angle_rad.size
        sim = {
            "time_s": np.arange(n) / base.rate_hz,
            "angle": ps.angle_rad,
            "current_a": ps.current_a,
            "sample_index": np.arange(n),
        }
        tmp = path.with_suffix(".tmp")
        axis_sweep.write_mcap(run, tmp, sim)
        tmp.replace(path)
    return path


def run_design(row: Row, item: Case, design: Any, limits: Any, cache: Path, name: str = "") -> Any:
    """The design's two closed loops against the limits, the independent one's log analysed
    and scored into ``row``; returns the analysed segment."""
    base = item.base if isinstance(item, mismatch_sweep.MismatchCase) else item
    m = design.motion
    row.motion = f"H{m.harmonics} {m.period_s:.3g}s x{m.repetitions}"
    sim = design.simulation
    row.design_room, row.design_speed, row.design_current = _shares(
        sim.true_angle_rad, sim.true_velocity_rad_s, sim.current_a, limits
    )
    ref = design.reference_rad
    row.reference_room = _shares(ref, np.zeros(1), np.zeros(1), limits)[0]
    intended = _rms(design.motion.evaluate(design.time_s)[1])
    row.design_speed_rms = _rms(sim.true_velocity_rad_s) / intended
    path, indep = log_for(item, design.time_s, design.reference_rad, cache, name)
    row.indep_room, row.indep_speed, row.indep_current = _shares(
        indep["true_angle"], indep["true_velocity"], indep["true_current_a"], limits
    )
    row.indep_speed_rms = _rms(indep["true_velocity"]) / intended
    row.saturated = float(
        np.mean(np.abs(indep["true_current_a"]) >= base.current_limit_a * (1 - 1e-12))
    )
    row.checks["limits"] = max(row.design_speed, row.design_current) <= 1.0 and row.design_room >= 0
    result, seg = analyse_log(path, base)
    row.segments = len(result.segments)
    score(row, seg, item.truth(), design.prediction)
    return seg


def own_loop_check(row: Row, item: Case, design: Any, cache: Path) -> None:
    """The design's own closed loop's log analysed into ``row.own_*`` (diagnostic)."""
    from camplat_ident.errors import CamplatError

    base = item.base if isinstance(item, mismatch_sweep.MismatchCase) else item
    own = Row(row.family, row.seed, row.label)
    try:
        _, own_seg = analyse_log(own_loop_log(item, design, cache), base)
        score(own, own_seg, item.truth(), design.prediction)
    except CamplatError as err:
        own.message = str(err)
    row.own_errors, row.own_ratios, row.own_kept = own.errors, own.ratios, own.kept


def run_case(
    family: str,
    seed: int,
    duration_s: float = DURATION_S,
    cache: Path = CACHE,
    own_loop: bool = False,
    exact_duration: bool = False,
) -> Row:
    """Design, simulate independently, analyse and check one case (module docstring)."""
    from camplat_ident.design.excite import DesignOptions, design_experiment
    from camplat_ident.errors import CamplatError, OptionError

    item: Case
    if family == "mismatch":
        item = mismatch_sweep.draw_case(seed)
        base = item.base
        effects = tuple(item.effects())
    else:
        item = axis_sweep.draw_case(seed)
        base = item
        effects = ()
    unit = "kg" if base.kind == "linear" else "kgm2"
    label = f"{base.kind} {base.offset_model} {base.rate_hz:g}Hz J={base.J:.3g}{unit}"
    row = Row(family, seed, label, effects=effects, drop_fraction=base.drop_fraction)
    row.noise_free = not base.current_noise_a > 0
    try:
        limits = limits_for(base, duration_s, exact_duration)
        row.duration_s = limits.duration_s
        t0 = time.perf_counter()
        design = design_experiment(plant_for(base), limits, noise_for(base), DesignOptions())
        row.design_s = time.perf_counter() - t0
    except OptionError as err:
        row.status, row.message = "refused", str(err)
        return row
    try:
        run_design(row, item, design, limits, cache)
    except CamplatError as err:
        row.status, row.message = "error", f"analysis: {err}"
        return row
    if family == "mismatch":
        jb = row.half_widths.get("J", math.nan)
        row.checks["bounds"] = all(row.contain.values()) and jb <= MISMATCH_J_HALF_WIDTH
    else:
        row.checks["accuracy"] = bool(row.errors) and all(
            abs(row.errors[k]) <= LIMITS[k] for k in row.names
        )
        row.checks["bounds"] = all(row.given.values()) and all(row.contain.values())
        if not row.noise_free:  # else the typed noise floor, not the case, sets the prediction
            row.checks["std"] = bool(row.ratios) and all(
                1.0 / STD_FACTOR <= r <= STD_FACTOR for r in row.ratios.values()
            )
    if own_loop and family == "axis":  # the own loop has none of the mismatch's effects
        own_loop_check(row, item, design, cache)
    return row


def _run(args: tuple[str, int, float, bool]) -> Row:
    family, seed, duration_s, own_loop = args
    return run_case(family, seed, duration_s, own_loop=own_loop)


# --------------------------------------------------------------------------------------------
# the poor source
# --------------------------------------------------------------------------------------------


@dataclass
class PoorResult:
    """The source experiments' rows (the first is the one the target compares) and the
    designed experiment's."""

    sources: list[Row]
    designed: Row

    @property
    def narrowing(self) -> float:
        return self.sources[0].half_widths["J"] / self.designed.half_widths["J"]

    @property
    def passed(self) -> bool:
        d = self.designed
        return (
            self.narrowing >= POOR_FACTOR
            and d.given.get("tau_u", False)
            and d.checks.get("limits", False)
            and bool(d.contain)
            and all(d.contain.values())
        )


def platform_2c(seed: int = 900, amplitude_rad: float = math.radians(2.0)) -> axis_sweep.AxisCase:
    """The package's built-in 2c platform in the independent simulator, its source experiment
    the paper's profile over +-amplitude (the triangle's slope scaled to stay within it), at
    rest at 0 rad (cos phi = 1), the controller's model exact."""
    J, d = 2e-3, 1e-2
    return axis_sweep.AxisCase(
        seed=seed,
        kind="rotary",
        J=J,
        d=d,
        tau_c=1e-2,
        tau_u=-1e-2,
        offset_model="cos",
        km=0.1,
        rate_hz=1000.0,
        encoder_bits=16,
        current_noise_a=3e-3,
        current_limit_a=PLATFORM_LIMITS[2],
        profile="paper",
        duration_s=DURATION_S,
        phi0=0.0,
        ref_amplitude=amplitude_rad,
        ramp_speed=amplitude_rad / 2.5,
        ctrl_bandwidth_rad_s=60.0,
        ref_bandwidth_rad_s=20.0,
        J_nominal=J,
        d_nominal=d,
        typical_speed=0.5 * PLATFORM_LIMITS[1],
    )


def poor_source(cache: Path = CACHE, own_loop: bool = False) -> PoorResult:
    """The source logs' analyses, then the design within the same limits (module docstring)."""
    from camplat_ident.design.excite import DesignOptions, ExcitationLimits, design_experiment

    half, speed, current = PLATFORM_LIMITS
    limits = ExcitationLimits(-half, half, speed, current, DURATION_S, 1000.0)
    sources = []
    for deg in POOR_AMPLITUDES_DEG:
        case = platform_2c(amplitude_rad=math.radians(deg))
        cache.mkdir(parents=True, exist_ok=True)
        path = cache / f"poor-source-{_digest(case, np.zeros(0), np.zeros(0))}.mcap"
        if not path.exists():
            tmp = path.with_suffix(".tmp")
            axis_sweep.write_mcap(case, tmp)
            tmp.replace(path)
        sim = axis_sweep.simulate_case(case)
        src = Row("poor", case.seed, f"2c paper +-{deg:g}deg (source)")
        src.indep_room, src.indep_speed, src.indep_current = _shares(
            sim["true_angle"], sim["true_velocity"], sim["true_current_a"], limits
        )
        result, seg = analyse_log(path, case)
        src.segments = len(result.segments)
        score(src, seg, case.truth(), None)
        sources.append(src)
    case = platform_2c()
    t0 = time.perf_counter()
    design = design_experiment(plant_for(case), limits, noise_for(case), DesignOptions())
    des = Row("poor", case.seed, "2c designed, same limits", design_s=time.perf_counter() - t0)
    des.duration_s = limits.duration_s
    run_design(des, case, design, limits, cache, name="poor-design")
    if own_loop:
        own_loop_check(des, case, design, cache)
    return PoorResult(sources, des)


# --------------------------------------------------------------------------------------------
# the report
# --------------------------------------------------------------------------------------------


def _pct(x: float, width: int = 6, signed: bool = True) -> str:
    if not math.isfinite(x):
        return f"{'-':>{width}}"
    return f"{100 * x:+{width - 1}.1f}%" if signed else f"{100 * x:{width - 1}.1f}%"


def _ratio(x: float) -> str:
    return f"{x:5.2f}" if math.isfinite(x) else f"{'-':>5}"


def print_row(row: Row) -> None:
    """Two lines per case: the design and its two closed loops; the analysis and the checks."""
    head = f"{row.family[:4]} {row.seed:>5} {row.label:<36}"
    if row.status != "ok":
        print(f"{head} {row.status.upper()}: {row.message}", flush=True)
        return
    if not math.isfinite(row.design_s):  # a source experiment: no design, its own profile
        print(
            f"{head} source experiment (its own profile): room {_pct(row.indep_room, 6, False)} "
            f"speed {_pct(row.indep_speed, 6, False)} current {_pct(row.indep_current, 6, False)}"
            " of the design's limits",
            flush=True,
        )
    else:
        own = (
            f"reference room {_pct(row.reference_room, 6, False)}; own loop: room "
            f"{_pct(row.design_room, 6, False)} speed "
            f"{_pct(row.design_speed, 6, False)} current {_pct(row.design_current, 6, False)}"
        )
        indep = (
            f"independent: room {_pct(row.indep_room, 6, False)} speed "
            f"{_pct(row.indep_speed, 6, False)} current {_pct(row.indep_current, 6, False)} sat "
            f"{_pct(row.saturated, 5, False)}"
        )
        rms = (
            f"rms speed / intended: own {_ratio(row.design_speed_rms)} independent "
            f"{_ratio(row.indep_speed_rms)}"
        )
        print(
            f"{head} design {row.design_s:6.1f} s for {row.duration_s:4.0f} s, {row.motion:<16} "
            f"{own} | {indep} | {rms}",
            flush=True,
        )
    errs = " ".join(f"{k} {_pct(row.errors.get(k, math.nan))}" for k in row.names)
    ratios = " ".join(_ratio(row.ratios.get(k, math.nan)) for k in row.names)
    bounds = f"{sum(row.contain.values())}/{sum(row.given.values())}/{len(row.names)}"
    halves = " ".join(
        f"{_pct(row.half_widths.get(k, math.nan), 6, False)}"
        f"({_pct(row.predicted_half_widths.get(k, math.nan), 5, False).strip()})"
        for k in row.names
    )
    verdict = " ".join(f"{k}:{'ok' if v else 'FAIL'}" for k, v in row.checks.items())
    extra = ""
    withheld = [k for k, g in row.given.items() if not g]
    missed = [k for k, c in row.contain.items() if not c]
    if withheld:
        extra += " withheld " + ",".join(withheld)
    if missed:
        extra += " MISSED " + ",".join(missed)
    if row.reference_room < 0:
        extra += " REFERENCE LEAVES THE RANGE"
    if row.indep_room < 0:
        extra += " INDEPENDENT LOOP LEAVES THE RANGE"
    if row.noise_free and row.family == "axis":
        extra += " (noise-free case: std not a target)"
    if row.effects:
        extra += " [" + " ".join(row.effects) + "]"
    print(
        f"{'':>11}{row.method:<3} kept {_pct(row.kept, 5, False)} drops "
        f"{_pct(row.drop_fraction, 5, False)} segs {row.segments}  err {errs}  std/pred {ratios}"
        f"  bounds {bounds}  +-(pred) {halves}  {verdict}{extra}",
        flush=True,
    )
    if row.own_ratios or row.own_errors:
        errs = " ".join(f"{k} {_pct(row.own_errors.get(k, math.nan))}" for k in row.names)
        ratios = " ".join(_ratio(row.own_ratios.get(k, math.nan)) for k in row.names)
        print(
            f"{'':>11}own loop's log (diagnostic): kept {_pct(row.own_kept, 5, False)}  err {errs}"
            f"  std/pred {ratios}",
            flush=True,
        )


def totals(rows: list[Row], family: str, targets: tuple[str, ...]) -> bool:
    """Print one family's pass counts per target; True when every target passed."""
    group = [r for r in rows if r.family == family]
    if not group:
        return True
    ok = [r for r in group if r.status == "ok"]
    refused = [r for r in group if r.status == "refused"]
    errored = [r for r in group if r.status == "error"]
    parts = [
        f"{t} {sum(r.checks[t] for r in ok if t in r.checks)}/{sum(t in r.checks for r in ok)}"
        for t in targets
    ]
    print(
        f"{family}: {len(group)} cases, designed and analysed {len(ok)}, refused {len(refused)}, "
        f"errors {len(errored)}; passed all targets {sum(r.passed for r in ok)}; "
        + ", ".join(parts)
    )
    if ok:
        ratios = [v for r in ok for v in r.ratios.values() if math.isfinite(v)]
        per_param = {
            k: statistics.median(vals)
            for k in axis_sweep.AxisCase(seed=0).truth()
            if (vals := [r.ratios[k] for r in ok if math.isfinite(r.ratios.get(k, math.nan))])
        }
        if ratios:
            print(
                f"{'':>4}std/pred: median {statistics.median(ratios):.2f}, range "
                f"{min(ratios):.2f} - {max(ratios):.2f}; per parameter "
                + ", ".join(f"{k} {v:.2f}" for k, v in per_param.items())
            )
        jw = [r.half_widths.get("J", math.nan) for r in ok]
        jw = [w for w in jw if math.isfinite(w)]
        missed = sum(not c for r in ok for c in r.contain.values())
        given = sum(sum(r.given.values()) for r in ok)
        print(
            f"{'':>4}bounds given {given} of {sum(len(r.names) for r in ok)}, missing the truth "
            f"{missed}; median J half-width "
            f"{100 * statistics.median(jw) if jw else math.nan:.2f} %"
        )
        outside = [r.seed for r in ok if r.reference_room < 0]
        print(
            f"{'':>4}the reference table leaves the angle range on {len(outside)} "
            f"({', '.join(map(str, outside)) or '-'}); the independent loop on "
            f"{sum(r.indep_room < 0 for r in ok)}"
        )
        if "std" in targets:
            scored = [r for r in ok if "std" in r.checks]
            plain = [r for r in scored if r.drop_fraction == 0]
            print(
                f"{'':>4}std within {STD_FACTOR:g}x: {sum(r.checks['std'] for r in scored)} of "
                f"{len(scored)} (noise-free cases not scored: {len(ok) - len(scored)}); on logs "
                f"without drops {sum(r.checks['std'] for r in plain)} of {len(plain)}"
            )
        own = [v for r in ok for k, v in r.own_ratios.items() if k == "J" and math.isfinite(v)]
        if own:
            print(
                f"{'':>4}own loop's log (diagnostic): J std/pred median "
                f"{statistics.median(own):.2f}, range {min(own):.2f} - {max(own):.2f}"
            )
    for r in refused:
        print(f"{'':>4}refused seed {r.seed}: {r.message}")
    share = len(refused) / len(group)
    if share > MAX_REFUSED_SHARE:
        print(
            f"{'':>4}FAIL: {100 * share:.0f} % refused, more than {100 * MAX_REFUSED_SHARE:.0f} %"
        )
    return share <= MAX_REFUSED_SHARE and not errored and all(r.passed for r in ok)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--axes", type=int, default=20, help="axis_sweep cases (default 20)")
    parser.add_argument("--mismatch", type=int, default=10, help="mismatch cases (default 10)")
    parser.add_argument("--first-seed", type=int, default=300, help="first axis seed (300)")
    parser.add_argument(
        "--first-mismatch-seed", type=int, default=1100, help="first mismatch seed (1100)"
    )
    parser.add_argument(
        "--duration", type=float, default=DURATION_S, help="experiment length (s; default 60)"
    )
    parser.add_argument("--no-poor", action="store_true", help="skip the poor-source comparison")
    parser.add_argument("--jobs", type=int, default=1, help="cases in parallel (default 1)")
    parser.add_argument(
        "--own-loop",
        action="store_true",
        help="also analyse the design's own closed loop as a log (diagnostic, not a target)",
    )
    args = parser.parse_args(argv)
    axes = range(args.first_seed, args.first_seed + args.axes)
    work = [("axis", s, args.duration, args.own_loop) for s in axes]
    work += [
        ("mismatch", s, args.duration, args.own_loop)
        for s in range(args.first_mismatch_seed, args.first_mismatch_seed + args.mismatch)
    ]
    rows: list[Row] = []
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            for row in pool.map(_run, work):
                print_row(row)
                rows.append(row)
    else:
        for item in work:
            row = _run(item)
            print_row(row)
            rows.append(row)
    ok = totals(rows, "axis", AXIS_TARGETS)
    ok = totals(rows, "mismatch", MISMATCH_TARGETS) and ok
    times = [r.design_s for r in rows if math.isfinite(r.design_s)]
    if not args.no_poor:
        poor = poor_source(own_loop=args.own_loop)
        times.append(poor.designed.design_s)
        for src in poor.sources:
            print_row(src)
        print_row(poor.designed)
        designed_j = poor.designed.half_widths["J"]
        for src in poor.sources:
            j = src.half_widths["J"]
            tau_u = "given" if src.given.get("tau_u") else "withheld"
            print(
                f"poor source {src.label}: J half-width {100 * j:.2f} %, tau_u {tau_u}; designed "
                f"{100 * designed_j:.2f} % ({j / designed_j:.1f}x narrower)"
            )
        print(
            f"poor source target ({poor.sources[0].label}): {poor.narrowing:.1f}x narrower (>= "
            f"{POOR_FACTOR:g}x), designed tau_u bounds "
            f"{'given' if poor.designed.given.get('tau_u') else 'withheld'}, within the limits "
            f"{poor.designed.checks.get('limits')}, bounds contain the truth "
            f"{all(poor.designed.contain.values())}: {'ok' if poor.passed else 'FAIL'}"
        )
        ok = ok and poor.passed
    if times:
        sixty = [r.design_s for r in rows if math.isfinite(r.design_s) and r.duration_s == 60.0]
        cost = statistics.median(sixty or times)
        print(
            f"the design's cost for a 60 s experiment: median {cost:.1f} s"
            f"  (all {len(times)} designs: median {statistics.median(times):.1f} s, "
            f"{min(times):.1f} - {max(times):.1f} s)"
        )
    print("all targets met" if ok else "TARGETS FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
