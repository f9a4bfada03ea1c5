"""The online estimator on 1000 short runs of random axes it was never tuned on: none diverges.

The axes come from the independent generator ``benchmarks/axis_sweep.py`` (its own plant, PID
controller and sensors; seeds 1000.. are not the sweep's). The estimator is configured as an
engineer would from a rough prior: initial parameters off by up to a factor 3 each way,
projection bounds a factor 10 around the truth, and the drive's current limit. Diverged means a
non-finite estimate or a velocity estimate beyond SPEED_FACTOR = 5 times the axis's true peak
speed plus COUNTS = 10 encoder counts per sample. The bound is argued from the runs themselves,
measured before it was set: over the 1000 protected runs the largest ratio of the peak
|phi_dot_hat| to the true peak speed is 4.45 (seed 746, the one run whose filter restarted), the
99.9th percentile 2.38, the median 1.00 (an initial J off by 3 makes the model's acceleration
from the current up to 3 times the true one until the filter corrects it); the counts only
matter on slow coarse axes (a count per sample is the difference velocity's resolution) and no
protected run needs them. Six runs diverge without the trust region and the restart; the four
tested here reach 26-1800 times their peak speed (5x this bound or more), so the check can fail.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from benchmarks import axis_sweep
from camplat_ident import (
    AxisConstants,
    BoundsOptions,
    ControlOptions,
    EstimatorOptions,
    KalmanOptions,
    OffsetModel,
    PlantParams,
    RlsOptions,
    replay,
)

RUNS = 1000
SECONDS = 2.0
SPEED_FACTOR = 5.0
COUNTS = 10.0


def _run(seed: int, protected: bool) -> tuple[bool, int]:
    """(diverged, restarts) of one short run."""
    case = dataclasses.replace(axis_sweep.draw_case(1000 + seed), duration_s=SECONDS)
    sim = axis_sweep.simulate_case(case)
    n = case.n_samples
    angle = np.full(n, np.nan)
    current = np.full(n, np.nan)
    angle[sim["sample_index"]] = sim["angle"]  # the sample slots: lost messages stay NaN
    current[sim["sample_index"]] = sim["current_a"]
    rng = np.random.default_rng(seed)
    truth = np.array([case.J, case.d, case.tau_c, case.tau_u])
    f = np.exp(rng.uniform(-math.log(3.0), math.log(3.0), 4))
    span = 10.0 * np.abs(truth) + 0.1 * case.tau_c
    options = EstimatorOptions(
        rls=RlsOptions(
            offset_model=OffsetModel.CONST if case.offset_model == "const" else OffsetModel.COS,
            initial=PlantParams(*(truth * f)),
        ),
        bounds=BoundsOptions(
            J_kgm2=(case.J / 10, case.J * 10),
            d_nms_per_rad=(-span[1], span[1]),
            tau_c_nm=(0.0, span[2]),
            tau_u_nm=(-span[3], span[3]),
        ),
        control=ControlOptions(current_limit_a=case.current_limit_a),  # the drive's limit
    )
    if not protected:
        options = dataclasses.replace(
            options,
            control=ControlOptions(current_limit_a=case.current_limit_a, trust_rate_per_s=math.inf),
            kalman=KalmanOptions(divergence_ratio=math.inf),
        )
    result = replay(angle, current, AxisConstants(case.km, 1.0 / case.rate_hz), options)
    v_hat = result.column("phi_dot_hat")
    limit = SPEED_FACTOR * float(np.max(np.abs(sim["true_velocity"]))) + COUNTS * (
        case.encoder_step * case.rate_hz
    )
    diverged = not (np.all(np.isfinite(result.final)) and np.nanmax(np.abs(v_hat)) <= limit)
    return diverged, result.counters.n_divergences


@pytest.mark.slow
def test_no_run_of_the_protected_estimator_diverges() -> None:
    diverged = [seed for seed in range(RUNS) if _run(seed, protected=True)[0]]
    assert diverged == []


@pytest.mark.parametrize("seed", [167, 402, 525, 714])
def test_the_same_runs_can_diverge_without_protection(seed: int) -> None:
    """Runs that diverge with the paper's law (estimates used at once, no restart)."""
    assert _run(seed, protected=False)[0]
    assert not _run(seed, protected=True)[0]
