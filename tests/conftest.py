"""Shared fixtures, once per session (per xdist worker): a simulated closed-loop log of the
paper's 2c experiment, and the analysis of the sample log that several test files read."""

from __future__ import annotations

from pathlib import Path

import pytest

from camplat_ident import AxisConstants, PlantParams
from camplat_ident.pipeline import AnalyzeOptions, analyze_logs
from camplat_ident.results import AnalysisResult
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


SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "paper_2c_4c.mcap"


@pytest.fixture(scope="session")
def sample_analysis() -> AnalysisResult:
    """analyze_logs of the sample log with the default options, once per session (per xdist
    worker): the tests that only read it share it. Do not mutate it."""
    return analyze_logs([SAMPLE])


@pytest.fixture(scope="session")
def sample_analysis_every_row() -> AnalysisResult:
    """The same with every row of the trajectories kept (max_rows=None), once per session."""
    return analyze_logs([SAMPLE], AnalyzeOptions(max_rows=None))


# The expensive module- and session-scoped fixtures: with pytest-xdist (--dist loadgroup) the
# tests that use one run on one worker, so it is computed once, not once per worker. (pytest-xdist
# 3.8 marks a group by setting item._nodeid, which pytest 9.2's nodeid no longer reads: there the
# groups are ignored and each worker computes the fixture itself, as without the groups.)
_GROUPS = {
    "sample_analysis": "sample_analysis",
    "sample_analysis_every_row": "sample_analysis",
    "sample_report": "sample_report",  # test_analyze
    "emps_report": "emps_report",  # test_emps
    "harmonic_log": "harmonic",  # test_harmonic
    "harmonic_report": "harmonic",
}


def pytest_itemcollected(item: pytest.Item) -> None:
    """Each test of an expensive fixture in its group (before xdist reads the groups)."""
    names = getattr(item, "fixturenames", ())
    group = next((_GROUPS[n] for n in names if n in _GROUPS), None)
    if group is not None and item.get_closest_marker("xdist_group") is None:
        item.add_marker(pytest.mark.xdist_group(group))
