"""Shared fixtures, once per session (per xdist worker): a simulated closed-loop log of the
paper's 2c experiment, and the analysis of the sample log that several test files read; the
scheduling of the tests over xdist's workers."""

from __future__ import annotations

from pathlib import Path

import pytest
from threadpoolctl import threadpool_limits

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


# Files whose tests share an expensive module- or session-scoped fixture: each group runs whole
# on one xdist worker (--dist loadscope, pyproject's addopts), so the fixture is computed once,
# not once per worker; every other test is a scope of its own, spread over the workers.
_SHARED_FIXTURES = {
    "tests/test_analyze.py": "sample analysis",  # sample_analysis, sample_report
    "tests/test_figures.py": "sample analysis",
    "tests/test_emps.py": "emps",  # emps_report
    "tests/test_harmonic.py": "harmonic",  # harmonic_log, harmonic_report
}


def pytest_xdist_make_scheduler(config: pytest.Config, log: object) -> object:
    """pytest-xdist's loadscope scheduling with the scopes above (None: another --dist)."""
    if config.getvalue("dist") != "loadscope":
        return None
    from xdist.scheduler import LoadScopeScheduling

    class SharedFixtures(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            return _SHARED_FIXTURES.get(nodeid.split("::", 1)[0], nodeid)

    return SharedFixtures(config, log)


# One BLAS thread in each test process: the xdist workers already take every core, and
# OpenBLAS's pool of one thread per core in each of them only competes for the same cores.
_ONE_BLAS_THREAD = threadpool_limits(limits=1, user_api="blas")
