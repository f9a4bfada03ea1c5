"""Shared fixtures: one simulated closed-loop log of the paper's 2c experiment per session."""

from __future__ import annotations

import pytest

from camplat_ident import AxisConstants, PlantParams
from camplat_ident.simulation.closed_loop import (
    BUILTIN_KM_NM_PER_A,
    SimulationResult,
    TruePlant,
    paper_reference,
    simulate_closed_loop,
)

AXIS = AxisConstants(km_nm_per_a=BUILTIN_KM_NM_PER_A, sample_time_s=1e-3)
TRUTH_2C = PlantParams(J_kgm2=2.0e-3, d_nms_per_rad=1.0e-2, tau_c_nm=1.0e-2, tau_u_nm=-1.0e-2)


@pytest.fixture(scope="session")
def sim_2c() -> SimulationResult:
    """60 s closed loop, 16-bit encoder, 3 mA current noise, plant substepped at 10 kHz."""
    return simulate_closed_loop(
        TruePlant(TRUTH_2C), AXIS, paper_reference(60.0, AXIS.sample_time_s), seed=3
    )
