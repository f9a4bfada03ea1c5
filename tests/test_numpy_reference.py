"""The compiled kernel against the numpy reference written from the paper's equations alone."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.numpy_pipeline import Settings, numpy_replay
from camplat_ident import BoundsOptions, EstimatorOptions, replay
from camplat_ident.simulate import SimulationResult
from tests.conftest import AXIS

TIGHT = BoundsOptions(
    J_kgm2=(2.5e-3, 4e-3),
    d_nms_per_rad=(0.0, 0.005),
    tau_c_nm=(0.0, 0.02),
    tau_u_nm=(-0.005, 0.005),
)


@pytest.mark.parametrize("bounds", [BoundsOptions(), TIGHT], ids=["default", "projecting"])
def test_kernel_equals_numpy_formulation(sim_2c: SimulationResult, bounds: BoundsOptions) -> None:
    n = 8000
    angle, current = sim_2c.angle_rad[:n], sim_2c.current_a[:n]
    opts = EstimatorOptions(bounds=bounds)
    run = numpy_replay(angle, current, Settings.from_options(AXIS, opts))
    ref = np.column_stack([run.p_hat, run.x_pred[:, 2]])
    fast = replay(angle, current, AXIS, opts)
    got = np.column_stack(
        [fast.column(c) for c in ("J_hat", "d_hat", "tau_c_hat", "tau_u_hat", "tau_d_hat")]
    )
    scale = np.abs(ref).max(axis=0)
    # Joseph vs textbook covariance updates round differently; projection amplifies it to ~1e-9
    assert np.max(np.abs(got - ref) / scale) < 1e-8
