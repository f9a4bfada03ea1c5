"""The design's inputs from what a user gives: typed values, or an earlier analysis.

Typed values override the source's; angles and speeds in degrees are converted to radians
here, so the design itself sees one unit whatever the user typed.
"""

from __future__ import annotations

import math
import shlex
from dataclasses import dataclass
from pathlib import Path

from camplat_ident.design.excite import (
    DesignOptions,
    DesignPlant,
    ExcitationDesign,
    ExcitationLimits,
    SensorNoise,
)
from camplat_ident.design.source import SourceAxis, load_source
from camplat_ident.errors import OptionError
from camplat_ident.model import OFFSET_MODELS, OffsetModel, PlantParams
from camplat_ident.simulation.closed_loop import SensorOptions

SIMULATED = SensorOptions()  # without a source or a value: the simulator's sensors


@dataclass(frozen=True)
class ExciteInputs:
    plant: DesignPlant
    limits: ExcitationLimits
    noise: SensorNoise
    options: DesignOptions
    source: SourceAxis | None

    def simulate_command(self, out: Path, design: ExcitationDesign) -> str:
        """The simulate command that runs the designed experiment on the estimated plant."""
        counts = (
            round(2 * math.pi / self.noise.encoder_quantum_rad)
            if self.noise.encoder_quantum_rad > 0
            else 0
        )
        args = [
            "camplat-ident", "simulate",
            "--config", str(out / "plant.toml"),
            "--reference", str(out / "reference.csv"),
            "--bounds", str(out / "bounds.toml"),
            "--km", f"{self.plant.km_nm_per_a:g}",
            "--current-limit", f"{self.limits.max_current_a:g}",
            "--current-noise", f"{self.noise.torque_noise_nm / self.plant.km_nm_per_a:.6g}",
            "--encoder-counts", str(counts),
            "--rate", f"{self.limits.rate_hz:g}",
            "--out", str(out / "designed.mcap"),
        ]  # fmt: skip
        return shlex.join(args)


def excite_inputs(
    *,
    source: Path | None,
    config: str | None,
    values: dict[str, float | None],
    km: float | None,
    offset_model: str | None,
    angle_range: tuple[float, float],
    angle_unit: str,
    max_speed: float,
    max_current: float,
    duration: float,
    rate: float | None,
    criterion: str,
    current_noise: float | None,
    encoder_counts: int | None,
    margin: float,
    seed: int,
) -> ExciteInputs:
    """The design's records (module docstring); a missing value is a one-line OptionError."""
    src = load_source(source, config) if source is not None else None
    estimate = dict(src.estimate) if src is not None else {}
    box: dict[str, tuple[float, float] | None] = dict(src.bounds) if src is not None else {}
    for name, value in values.items():
        if value is not None:
            estimate[name] = float(value)
    missing = [n for n in ("J", "d", "tau_c", "tau_u") if n not in estimate]
    if missing:
        flags = ", ".join("--" + n.replace("_", "-") for n in missing)
        msg = f"the design needs {flags} (or --from an analysis's summary.json or bounds.toml)"
        raise OptionError(msg)
    if offset_model is not None and offset_model not in OFFSET_MODELS:
        raise OptionError(f"--offset-model {offset_model!r}: use {', '.join(OFFSET_MODELS)}")
    model = (
        OFFSET_MODELS[offset_model]
        if offset_model is not None
        else (src.offset_model if src is not None else OffsetModel.COS)
    )
    if model == OffsetModel.HARMONIC:
        estimate.setdefault("tau_v", 0.0)
    km_value = km if km is not None else (src.km_nm_per_a if src is not None else None)
    if km_value is None:
        raise OptionError("the design needs --km (the source has no torque constant)")
    if rate is None:
        if src is None or src.sample_time_s is None:
            raise OptionError("the design needs --rate (Hz)")
        rate = 1.0 / src.sample_time_s
    if not estimate["J"] > 0:
        raise OptionError(f"--J must be > 0, got {estimate['J']!r}")
    names = model.names
    params = PlantParams(*(estimate.get(n, 0.0) for n in names))
    rows = [box.get(n) for n in names]
    # a withheld parameter or one typed in: the default box about its estimate
    default = DesignPlant(params, km_value, model).bounds()
    plant_box = tuple(
        (min(r[0], estimate[n]), max(r[1], estimate[n]))
        if r is not None and values.get(n) is None
        else default[j]
        for j, (n, r) in enumerate(zip(names, rows, strict=True))
    )
    plant = DesignPlant(params, km_value, model, plant_box)
    to_rad = math.pi / 180.0 if angle_unit == "deg" else 1.0
    limits = ExcitationLimits(
        angle_range[0] * to_rad,
        angle_range[1] * to_rad,
        max_speed * to_rad,
        max_current,
        duration,
        rate,
        margin,
    )
    if current_noise is not None:
        torque_noise = km_value * current_noise
    elif src is not None and src.residual_std_nm is not None:
        torque_noise = src.residual_std_nm
    else:
        torque_noise = km_value * SIMULATED.current_noise_a
    if encoder_counts is not None:
        if encoder_counts < 0:
            raise OptionError(f"--encoder-counts must be >= 0, got {encoder_counts!r}")
        quantum = 2.0 * math.pi / encoder_counts if encoder_counts > 0 else 0.0
    elif src is not None and src.encoder_quantum_rad is not None:
        quantum = src.encoder_quantum_rad
    else:
        quantum = 2.0 * math.pi / SIMULATED.counts_per_rev
    return ExciteInputs(
        plant,
        limits,
        SensorNoise(torque_noise, quantum),
        DesignOptions(criterion=criterion, seed=seed),
        src,
    )
