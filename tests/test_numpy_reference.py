"""The compiled kernel against the numpy reference written from the paper's equations alone.

``benchmarks/numpy_pipeline.py`` imports nothing from the package: its theta <-> p maps, input
filter, RLS, projection, Kalman model and gains are its own. Compared per sample: theta_hat,
p_hat, the Kalman prediction, the gains, the feedforward, trace(P), the a-priori errors, which
samples updated and the reset count; at the end P and the gate's counters. Five configurations
cover the three regression forms, the three offset models, both sign sources, held and sampled
current, filter orders 2 and 3, decimation, the trust region on and off, the saturation gate,
projection where the bound adaptation (22) matters in both directions, the Coulomb step gate
(``GateOptions.coulomb_step``), a diagonal initial covariance (``RlsOptions.p0_diag``), and a
run where a covariance reset and projection both fire.

Tolerance: the kernel and the reference round differently (Joseph against subtractive RLS and
Kalman updates, transposed direct form II against direct form I filter sections, other
operation orders in the maps), and the RLS amplifies round-off by its conditioning (much more
for the paper's 5-parameter form, NOTES 3). The floor is measured, not guessed: the kernel is
run again on the current and on the angle scaled by 1 +- 2^-52 (a change of one unit in the
last place of either input), and the reference must agree with the kernel within
``ROUNDOFF_FACTOR`` times the largest of those four self-deviations, per output column.
Measured when this was written, the reference's deviation was at most 2.2 times that floor,
and the floor 1e-15 .. 3e-8 of a column's scale (its maximum magnitude; the largest for the
paper form's Coulomb and offset entries); the test also requires the floor to stay below
``FLOOR_CAP``, so the tolerance cannot grow unnoticed. With the current's two alone, the floor
depended on the machine: on an AMD EPYC (Zen 3) the reset-and-projection run's theta_1 was
5.85 times it (5.3e-12 of its scale); with the angle's two as well, 1.43 times (there the
largest ratio of any column above ``ABS_FLOOR``).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from benchmarks.numpy_pipeline import (
    ParameterMap,
    ReferenceRun,
    Settings,
    butterworth_sections,
    numpy_replay,
)
from camplat_ident import BoundsOptions, EstimatorOptions, PlantParams, replay
from camplat_ident.model import OffsetModel, RegressionForm
from camplat_ident.online import ReplayResult
from camplat_ident.options import (
    ControlOptions,
    FilterOptions,
    GateOptions,
    ResetOptions,
    RlsOptions,
)
from camplat_ident.simulation.closed_loop import (
    SimulationResult,
    TruePlant,
    paper_reference,
    simulate_closed_loop,
)
from tests.conftest import AXIS, TRUTH_2C

N_SAMPLES = 8000
ROUNDOFF_FACTOR = 5.0
FLOOR_CAP = 1e-7
ABS_FLOOR = 1e-13  # of a column's scale: where a 1-ulp input change leaves a column exact

SATURATION_A = 1.5  # the 2c log's steps reach the 2 A limit: some tens of samples above this
# every bound but tau_v's excludes the truth (2e-3, 1e-2, 1e-2, -1e-2): projection at almost
# every update. With J_hat below J_min the box collapses onto J_min (22), and only then is
# tau_c/J_hat below tau_c_min/J
TIGHT = BoundsOptions(
    J_kgm2=(2.5e-3, 4e-3),
    d_nms_per_rad=(0.0, 0.005),
    tau_c_nm=(0.015, 0.03),
    tau_u_nm=(-0.005, 0.005),
    tau_v_nm=(-0.002, 0.002),
)

CONFIGS = {
    # the defaults (bench_replay's options): aligned form, cos offset, trust region, gate
    "aligned-cos": EstimatorOptions(),
    # the paper's 5(+1)-parameter form with the harmonic offset, projecting almost every update
    "paper-harmonic-projecting": EstimatorOptions(
        rls=RlsOptions(form=RegressionForm.PAPER, offset_model=OffsetModel.HARMONIC),
        bounds=TIGHT,
    ),
    # reduced form, constant offset, sign from the row's difference, odd filter order with
    # decimation, the paper's law without trust region, the saturation gate
    "reduced-const-decimated": EstimatorOptions(
        rls=RlsOptions(
            form=RegressionForm.REDUCED,
            offset_model=OffsetModel.CONST,
            sign_from_difference=True,
        ),
        filter=FilterOptions(order=3, decimation=2),
        gate=GateOptions(saturation_current_a=SATURATION_A),
        control=ControlOptions(trust_rate_per_s=math.inf),
    ),
    # the gate's rest test from the Coulomb speed step tau_c*T/J of the current estimates
    # alone (no fixed rest speed): which rows it gates moves with the estimates
    "aligned-coulomb-step": EstimatorOptions(
        gate=GateOptions(min_speed_rad_s=0.0, coulomb_step=True),
    ),
    # a diagonal P0 (RlsOptions.p0_diag, analyze's unit-information prior) instead of p0*I
    "aligned-p0-diagonal": EstimatorOptions(rls=RlsOptions(p0_diag=(0.05, 4.0, 1.0, 2.0))),
}

# J tripled at 5 s: the reset detector fires (a shorter warm-up and long window than the
# defaults, for an 8 s log). J's upper bound below the new J and tau_c's below the true 0.01:
# projection too, and one that needs the bound adaptation (22): with J_hat above J_max the box
# collapses onto J_max, and only then is tau_c/J_hat above tau_c_max/J
JUMP_OPTIONS = EstimatorOptions(
    rls=RlsOptions(held_current=False),
    reset=ResetOptions(warmup_updates=1000, holdoff_updates=300, rms_window_updates=500),
    bounds=BoundsOptions(J_kgm2=(1e-3, 5e-3), tau_c_nm=(0.0, 0.0075)),
)


@pytest.fixture(scope="module")
def sim_jump() -> SimulationResult:
    """8 s of the 2c experiment with J tripled at t = 5 s."""
    tripled = PlantParams(
        3.0 * TRUTH_2C.J_kgm2, TRUTH_2C.d_nms_per_rad, TRUTH_2C.tau_c_nm, TRUTH_2C.tau_u_nm
    )
    return simulate_closed_loop(
        TruePlant(TRUTH_2C),
        AXIS,
        paper_reference(8.0, AXIS.sample_time_s),
        seed=5,
        changes=((5.0, tripled),),
    )


def _columns(ref: ReferenceRun) -> dict[str, np.ndarray]:
    """The reference's per-sample outputs under the kernel's column names."""
    cols: dict[str, np.ndarray] = {}
    for i in range(ref.theta.shape[1]):
        cols[f"theta_{i}"] = ref.theta[:, i]
    for name, values in zip(
        ("J_hat", "d_hat", "tau_c_hat", "tau_u_hat", "tau_v_hat"), ref.p_hat.T, strict=False
    ):
        cols[name] = values
    for name, values in zip(
        ("phi_hat", "phi_dot_hat", "tau_d_hat", "tau_d_dot_hat"), ref.x_pred.T, strict=True
    ):
        cols[name] = values
    for name, values in zip(("k1", "k2", "w1", "w2"), ref.gains.T, strict=True):
        cols[name] = values
    cols["current_ff"] = ref.i_ff
    cols["trace_P"] = ref.trace_P
    cols["error"] = np.nan_to_num(ref.error)
    return cols


def _deviation(a: np.ndarray, b: np.ndarray, scale: float) -> float:
    return float(np.max(np.abs(a - b)) / scale)


def _compare(
    angle: np.ndarray, current: np.ndarray, opts: EstimatorOptions
) -> tuple[ReferenceRun, ReplayResult]:
    ref = numpy_replay(angle, current, Settings.from_options(AXIS, opts))
    fast = replay(angle, current, AXIS, opts)
    perturbed = [replay(angle, current * (1.0 + e * 2.0**-52), AXIS, opts) for e in (1, -1)]
    perturbed += [replay(angle * (1.0 + e * 2.0**-52), current, AXIS, opts) for e in (1, -1)]

    # the discrete decisions: gate, decimation, updates and resets sample for sample
    c = fast.counters
    assert c.n_divergences == 0  # the reference has no divergence detector
    assert (c.n_updates, c.n_resets, c.n_gated) == (ref.n_updates, ref.n_resets, ref.n_gated)
    np.testing.assert_array_equal(fast.column("updated") == 1.0, ref.updated)
    np.testing.assert_array_equal(fast.column("resets"), ref.resets)

    # the continuous trajectories, against the kernel's own 1-ulp floor
    bad = []
    for name, expected in _columns(ref).items():
        got = np.nan_to_num(fast.column(name))
        scale = float(np.max(np.abs(got)))
        assert scale > 0.0, name
        floor = max(_deviation(np.nan_to_num(p.column(name)), got, scale) for p in perturbed)
        dev = _deviation(expected, got, scale)
        if not (floor < FLOOR_CAP and dev <= max(ROUNDOFF_FACTOR * floor, ABS_FLOOR)):
            bad.append(f"{name}: {dev:.1e} of its scale (1-ulp floor {floor:.1e})")
    assert not bad, "; ".join(bad)
    n = ref.theta.shape[1]
    p_floor = max(np.max(np.abs(p.covariance - fast.covariance)) for p in perturbed)
    assert np.max(np.abs(ref.P - fast.covariance)) <= max(
        ROUNDOFF_FACTOR * p_floor, ABS_FLOOR * np.max(np.abs(fast.covariance))
    )
    assert fast.theta.shape == (n,)
    return ref, fast


@pytest.mark.parametrize("name", list(CONFIGS))
def test_kernel_equals_reference(sim_2c: SimulationResult, name: str) -> None:
    opts = CONFIGS[name]
    angle, current = sim_2c.angle_rad[:N_SAMPLES], sim_2c.current_a[:N_SAMPLES]
    ref, fast = _compare(angle, current, opts)
    if opts.bounds == TIGHT:
        assert ref.n_projected > 100
    if math.isfinite(opts.gate.saturation_current_a):  # the saturation gate held rows back
        ungated = replay(angle, current, AXIS, replace(opts, gate=GateOptions()))
        assert fast.counters.n_gated > ungated.counters.n_gated
    if opts.gate.coulomb_step:  # the Coulomb step gate held rows back
        without = replace(opts, gate=replace(opts.gate, coulomb_step=False))
        assert fast.counters.n_gated > replay(angle, current, AXIS, without).counters.n_gated


def test_kernel_equals_reference_through_reset_and_projection(sim_jump: SimulationResult) -> None:
    angle, current = sim_jump.angle_rad, sim_jump.current_a
    ref, fast = _compare(angle, current, JUMP_OPTIONS)
    # both fired, in both implementations (their counts and trajectories agree above)
    assert ref.n_resets >= 1
    assert ref.n_projected > 0
    off = replace(JUMP_OPTIONS, bounds=replace(JUMP_OPTIONS.bounds, enabled=False))
    unprojected = replay(angle, current, AXIS, off)
    assert np.max(np.abs(unprojected.column("J_hat") - fast.column("J_hat"))) > 1e-4
    assert fast.column("J_hat").max() <= 5e-3 * (1.0 + 1e-9)


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5])
def test_reference_filter_is_the_prewarped_butterworth(order: int) -> None:
    """|H|^2 of the bilinear, prewarped Butterworth: 1/(1 + (tan(wT/2)/tan(pi fc T))^(2n))."""
    T, fc = 1e-3, 20.0
    w = np.linspace(0.0, 0.999 * np.pi / T, 400)
    z = np.exp(-1j * w * T)
    h = np.ones_like(z)
    for b, a in butterworth_sections(order, fc, T):
        h *= (b[0] + b[1] * z + b[2] * z**2) / (a[0] + a[1] * z + a[2] * z**2)
    expected = 1.0 / (1.0 + (np.tan(w * T / 2) / np.tan(np.pi * fc * T)) ** (2 * order))
    np.testing.assert_allclose(np.abs(h) ** 2, expected, rtol=1e-9, atol=1e-14)


@pytest.mark.parametrize("form", list(RegressionForm))
@pytest.mark.parametrize("offset", list(OffsetModel))
def test_reference_maps_are_inverse(form: RegressionForm, offset: OffsetModel) -> None:
    opts = EstimatorOptions(rls=RlsOptions(form=form, offset_model=offset))
    s = Settings.from_options(AXIS, opts)
    pm = ParameterMap(s)
    p = np.array([2e-3, 1e-2, 1e-2, -1e-2, 3e-3])[: s.n_p]
    theta = pm.theta(p)
    assert theta.shape == (s.n_theta,)
    np.testing.assert_allclose(pm.p(theta), p, rtol=1e-12)
    # NOTES 1: a physical tau_c > 0 and the sign of tau_u come out in theta
    i_c = 3 if form is RegressionForm.PAPER else 2
    assert theta[i_c] > 0 and theta[i_c + 1] < 0
