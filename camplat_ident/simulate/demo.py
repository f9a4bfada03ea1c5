"""The ``demo`` job: simulate the paper's experiment in memory, replay it, compare to the truth."""

from __future__ import annotations

from typing import TYPE_CHECKING

from camplat_ident.errors import OptionError
from camplat_ident.model import AxisConstants
from camplat_ident.online import replay
from camplat_ident.simulation.closed_loop import (
    BUILTIN_CONFIGS,
    BUILTIN_KM_NM_PER_A,
    paper_reference,
    simulate_closed_loop,
)

if TYPE_CHECKING:
    from concurrent.futures import Executor


def run_demo(
    config: str, *, duration_s: float = 60.0, seed: int = 0, executor: Executor | None = None
) -> list[str]:
    """Simulate ``config`` (a built-in label) in closed loop, replay the log, report lines
    (``executor``: the second process, for the batch fit; None: here)."""
    if config not in BUILTIN_CONFIGS:
        msg = f"unknown configuration {config!r}; built-in ones are {', '.join(BUILTIN_CONFIGS)}"
        raise OptionError(msg)
    plant = BUILTIN_CONFIGS[config]
    axis = AxisConstants(km_nm_per_a=BUILTIN_KM_NM_PER_A, sample_time_s=1e-3)
    sim = simulate_closed_loop(
        plant, axis, paper_reference(duration_s, axis.sample_time_s), seed=seed
    )
    result = replay(sim.angle_rad, sim.current_a, axis)
    from camplat_ident.estimation.batch import batch_estimate

    batch = batch_estimate(
        sim.angle_rad, sim.current_a, axis.sample_time_s, axis.km_nm_per_a, executor=executor
    )
    truth = plant.params.as_array()
    names = ("J (kg m^2)", "d (N m s/rad)", "tau_c (N m)", "tau_u (N m)")
    c = result.counters
    lines = [
        f"configuration {config}: {duration_s:g} s at 1 kHz, 16-bit encoder, "
        f"{c.n_updates} RLS updates, {c.n_gated} gated samples, {c.n_resets} resets",
        f"the plant has a bearing torque ripple of {plant.ripple_nm:g} N m, "
        f"sin({plant.ripple_per_rad:g} phi), that the paper's model leaves out ("
        "docs/accuracy.md has a plant without it); "
        + (
            f"the batch fit found {batch.ripple.amplitude:.2g} N m at "
            f"{batch.ripple.per_rad:.4g} per rad and fitted it"
            if batch is not None and batch.ripple is not None
            else "the batch fit did not find it"
        ),
        f"{'parameter':<16}{'truth':>12}{'replay':>12}{'error':>9}{'batch':>12}{'error':>9}",
    ]
    b = batch.p if batch is not None else [float("nan")] * 4
    for name, true, est, ref in zip(names, truth, result.final, b, strict=True):
        lines.append(
            f"{name:<16}{true:>12.5g}{est:>12.5g}{100 * (est / true - 1):>8.1f}%"
            f"{ref:>12.5g}{100 * (ref / true - 1):>8.1f}%"
        )
    return lines
