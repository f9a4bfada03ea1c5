"""RLS (12) against regularised batch least squares; covariance modification; projection."""

from __future__ import annotations

from dataclasses import replace

import numba as nb
import numpy as np
import pytest
from numpy.typing import NDArray

from camplat_ident import (
    BoundsOptions,
    ControlOptions,
    EstimatorOptions,
    FilterOptions,
    GateOptions,
    RegressionForm,
    ResetOptions,
    RlsOptions,
    replay,
)
from camplat_ident.errors import OptionError
from camplat_ident.estimation.rls import (
    covariance_modification,
    project,
    rls_update,
    theta_bounds_from_p_bounds,
)
from camplat_ident.model import theta_from_params
from camplat_ident.simulation.closed_loop import SimulationResult
from tests.conftest import AXIS


def regression_matrix(
    form: RegressionForm,
    held: bool,
    angle: NDArray[np.float64],
    current: NDArray[np.float64],
    v_hat: NDArray[np.float64],
    T: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rows (9)/(NOTES 3, 4b) written out from their definitions, for k = 2..n-1."""
    k = np.arange(2, angle.size)
    sgn = -np.sign(v_hat[k])
    if form is RegressionForm.PAPER:
        Y = angle[k]
        Phi = np.column_stack(
            [-angle[k - 1], -angle[k - 2], current[k - 2], sgn, -np.cos(angle[k - 2])]
        )
    elif form is RegressionForm.REDUCED:
        Y = (angle[k] - 2 * angle[k - 1] + angle[k - 2]) / T**2
        Phi = np.column_stack(
            [-(angle[k - 1] - angle[k - 2]) / T, current[k - 2], sgn, -np.cos(angle[k - 2])]
        )
    else:
        Y = (angle[k] - 2 * angle[k - 1] + angle[k - 2]) / T**2
        Phi = np.column_stack(
            [
                -(angle[k] - angle[k - 2]) / (2 * T),
                0.5 * (current[k - 1] + current[k - 2]) if held else current[k - 1],
                sgn,
                -np.cos(angle[k - 1]),
            ]
        )
    return Phi, Y


def prior_std(form: RegressionForm, p0: float, m: int) -> np.ndarray:
    """The std of the RLS's prior P0 = p0*S on theta, S = I but 1/I_max^2 on the current's
    entry (km/J; km T^2/J in the paper's form), I_max the default current limit (2 A): the
    current measured in current limits (RlsOptions.p0)."""
    w = np.ones(m)
    w[2 if form is RegressionForm.PAPER else 1] = 1.0 / ControlOptions().current_limit_a ** 2
    return np.sqrt(p0 * w)


def plain_options(form: RegressionForm, p0: float, held: bool = True) -> EstimatorOptions:
    """Q = 0, no reset, no projection, no filter, no gate: plain RLS (12)."""
    return EstimatorOptions(
        rls=RlsOptions(form=form, p0=p0, q=0.0, held_current=held),
        reset=ResetOptions(enabled=False),
        bounds=BoundsOptions(enabled=False),
        filter=FilterOptions(enabled=False),
        gate=GateOptions(enabled=False),
    )


# Sequential RLS carries the prior theta0/p0 only to about eps*p0*|phi|^2 relative precision
# (the textbook update as much as the Joseph form: 1e-8 at p0 = 1e8 on this data), so p0 stays
# at or below 1e6 (1e5 for the aligned form) here, where the prior is still resolved.
@pytest.mark.parametrize(
    ("form", "p0", "held"),
    [
        (RegressionForm.PAPER, 1e2, True),
        (RegressionForm.PAPER, 1e6, True),
        (RegressionForm.REDUCED, 1e4, True),
        (RegressionForm.ALIGNED, 1e2, True),
        (RegressionForm.ALIGNED, 1e5, True),
        (RegressionForm.ALIGNED, 1e4, False),
    ],
)
def test_rls_equals_regularised_least_squares(
    sim_2c: SimulationResult, form: RegressionForm, p0: float, held: bool
) -> None:
    n = 20000
    angle, current = sim_2c.angle_rad[:n], sim_2c.current_a[:n]
    opts = plain_options(form, p0, held)
    result = replay(angle, current, AXIS, opts)
    v_hat = result.column("phi_dot_hat")
    Phi, Y = regression_matrix(form, held, angle, current, v_hat, AXIS.sample_time_s)
    theta0 = theta_from_params(opts.rls.initial, AXIS, form)
    m = form.n_theta
    sd = prior_std(form, p0, m)
    A = np.vstack([Phi, np.diag(1.0 / sd)])
    b = np.concatenate([Y, theta0 / sd])
    expected = np.linalg.lstsq(A, b, rcond=None)[0]
    assert result.counters.n_updates == n - 2
    rel = np.linalg.norm(result.theta - expected) / np.linalg.norm(expected)
    assert rel < 1e-9


def test_rls_with_a_diagonal_p0_equals_least_squares_with_that_prior(
    sim_2c: SimulationResult,
) -> None:
    """RlsOptions.p0_diag: theta = argmin |Y - Phi theta|^2 + (theta - theta0)' P0^-1 (...)
    with P0 = diag(p0_diag), here analyze's unit-information prior diag(1/mean(phi_i^2))."""
    n = 20000
    form = RegressionForm.ALIGNED
    angle, current = sim_2c.angle_rad[:n], sim_2c.current_a[:n]
    base = plain_options(form, 1e4)
    v_hat = replay(angle, current, AXIS, base).column("phi_dot_hat")
    Phi, Y = regression_matrix(form, True, angle, current, v_hat, AXIS.sample_time_s)
    p0_diag = 1.0 / np.mean(Phi**2, axis=0)
    opts = replace(base, rls=replace(base.rls, p0_diag=tuple(p0_diag)))
    result = replay(angle, current, AXIS, opts)
    # the Kalman model follows the estimates, so the sgn column is this replay's own
    v_hat = result.column("phi_dot_hat")
    Phi, Y = regression_matrix(form, True, angle, current, v_hat, AXIS.sample_time_s)
    theta0 = theta_from_params(opts.rls.initial, AXIS, form)
    A = np.vstack([Phi, np.diag(1.0 / np.sqrt(p0_diag))])
    b = np.concatenate([Y, theta0 / np.sqrt(p0_diag)])
    expected = np.linalg.lstsq(A, b, rcond=None)[0]
    assert result.counters.n_updates == n - 2
    rel = np.linalg.norm(result.theta - expected) / np.linalg.norm(expected)
    assert rel < 1e-9
    with pytest.raises(OptionError, match="p0_diag"):
        replay(angle, current, AXIS, replace(opts, rls=replace(opts.rls, p0_diag=(1.0,) * 3)))
    with pytest.raises(OptionError, match="p0_diag"):
        RlsOptions(p0_diag=(1.0, -1.0, 1.0, 1.0))


@nb.njit(cache=True)
def _poorly_exciting_run(
    noise: NDArray[np.float64], q: float, trace_max: float
) -> tuple[float, float, float, float]:
    """RLS + modification on rows that nearly repeat one direction; track P's worst case."""
    n = 4
    theta = np.zeros(n)
    P = np.eye(n) * 10.0
    g = np.zeros(n)
    X = np.zeros((n, n))
    row = np.zeros(n)
    min_eig = np.inf
    max_asym = 0.0
    max_trace = 0.0
    for k in range(noise.shape[0]):
        row[0] = 1.0 + 1e-6 * noise[k, 0]
        row[1] = 0.5 + 1e-6 * noise[k, 1]
        row[2] = 1e-7 * noise[k, 2]
        row[3] = -1.0
        rls_update(theta, P, row, 0.3 + 1e-3 * noise[k, 3], n, g, X)
        covariance_modification(P, n, q, trace_max, np.ones(n))
        tr = P[0, 0] + P[1, 1] + P[2, 2] + P[3, 3]
        max_trace = max(max_trace, tr)
        for i in range(n):
            for j in range(n):
                max_asym = max(max_asym, abs(P[i, j] - P[j, i]))
        if k % 1000 == 0:
            min_eig = min(min_eig, np.linalg.eigvalsh(P)[0])
    return min_eig, max_asym, max_trace, np.linalg.eigvalsh(P)[0]


@pytest.mark.slow
def test_covariance_stays_spd_and_bounded_over_1e6_poorly_exciting_steps() -> None:
    q, trace_max = 1e-4, 50.0
    min_eig, max_asym, max_trace, final_min = _poorly_exciting_run(
        np.random.default_rng(7).standard_normal((1_000_000, 4)), q, trace_max
    )
    assert min_eig > 0.0
    assert final_min > 0.0
    assert max_asym == 0.0  # made exactly symmetric every step
    assert max_trace <= trace_max + 4 * q  # within one Q step of the threshold
    assert max_trace > trace_max - 1.0  # the threshold, not something else, is what binds


def _random_spd(rng: np.random.Generator, n: int) -> NDArray[np.float64]:
    G = rng.normal(size=(n, n))
    return G @ G.T + 0.1 * np.eye(n)


def test_projection_is_idempotent_and_inside_bounds() -> None:
    rng = np.random.default_rng(5)
    work = (np.zeros(5, np.int64), np.zeros(5), np.zeros((5, 5)), np.zeros(5))
    differs_from_clip = 0
    for _ in range(500):
        n = int(rng.integers(4, 6))
        P = _random_spd(rng, n)
        lo = rng.uniform(-1, 0, n)
        hi = lo + rng.uniform(0.1, 1, n)
        theta = rng.uniform(-2, 2, n)
        start = theta.copy()
        active = project(theta, P, lo, hi, n, *work)
        assert np.all(theta >= lo)
        assert np.all(theta <= hi)
        # (18): the step lies in the span of P's columns of the components on their bounds
        # (the P^-1-metric projection), which a plain clip, moving only those, does not
        on_bound = np.flatnonzero(np.isclose(theta, lo) | np.isclose(theta, hi))
        step = theta - start
        if on_bound.size and np.any(step):
            z = np.linalg.lstsq(P[:, on_bound], step, rcond=None)[0]
            np.testing.assert_allclose(P[:, on_bound] @ z, step, atol=1e-9)
            differs_from_clip += not np.allclose(theta, np.clip(start, lo, hi))
        again = theta.copy()
        assert project(again, P, lo, hi, n, *work) == 0
        np.testing.assert_array_equal(again, theta)
        assert active <= n
    assert differs_from_clip > 150  # with correlated P it is no clip (a clip would give 0)


def test_projection_single_violation_is_eq_18() -> None:
    # one violated component: theta' = theta + P e_i (e_i' P e_i)^-1 (theta_c - theta_i)
    rng = np.random.default_rng(9)
    n = 4
    P = _random_spd(rng, n)
    lo, hi = np.full(n, -10.0), np.full(n, 10.0)
    theta = np.array([0.5, 12.0, -0.3, 0.1])
    expected = theta + P[:, 1] / P[1, 1] * (10.0 - theta[1])
    work = (np.zeros(5, np.int64), np.zeros(5), np.zeros((5, 5)), np.zeros(5))
    assert np.all((expected >= lo) & (expected <= hi))  # so (18) alone is the projection
    assert project(theta, P, lo, hi, n, *work) == 1
    np.testing.assert_allclose(theta, expected, rtol=1e-13)


def test_theta_bounds_cover_all_corners_and_collapse() -> None:
    b = BoundsOptions(
        J_kgm2=(1e-3, 4e-3), d_nms_per_rad=(0.0, 0.05), tau_c_nm=(0.0, 0.02), tau_u_nm=(-0.02, 0.02)
    )
    rows = np.array(b.as_rows())
    args = (np.zeros(4), np.zeros(4), np.zeros(4), np.zeros(5))
    for form in RegressionForm:
        n = form.n_theta
        lo, hi = np.zeros(5), np.zeros(5)
        inside = np.array([2e-3, 0.01, 0.01, 0.0])
        theta_bounds_from_p_bounds(
            int(form),
            AXIS.km_nm_per_a,
            AXIS.sample_time_s,
            n,
            inside,
            rows[:, 0],
            rows[:, 1],
            lo,
            hi,
            *args,
        )
        rng = np.random.default_rng(0)
        from camplat_ident import PlantParams

        for _ in range(300):
            p = PlantParams(*(float(rng.uniform(lo_j, hi_j)) for lo_j, hi_j in rows))
            th = theta_from_params(p, AXIS, form)
            assert np.all(th >= lo[:n] - 1e-15)
            assert np.all(th <= hi[:n] + 1e-15)
        # (22): J_hat above J_max collapses J to J_max -> the km/J bound is a single value
        above = np.array([1.0, 0.01, 0.01, 0.0])
        theta_bounds_from_p_bounds(
            int(form),
            AXIS.km_nm_per_a,
            AXIS.sample_time_s,
            n,
            above,
            rows[:, 0],
            rows[:, 1],
            lo,
            hi,
            *args,
        )
        gain = 2 if form is RegressionForm.PAPER else 1
        assert lo[gain] == hi[gain]


def test_projected_estimates_never_leave_bounds(sim_2c: SimulationResult) -> None:
    tight = BoundsOptions(
        J_kgm2=(2.5e-3, 4e-3),
        d_nms_per_rad=(0.0, 0.005),
        tau_c_nm=(0.0, 0.02),
        tau_u_nm=(-0.005, 0.005),
    )
    result = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS, EstimatorOptions(bounds=tight))
    rows = np.array(tight.as_rows())
    lo, hi = np.zeros(5), np.zeros(5)
    theta_bounds_from_p_bounds(
        int(RegressionForm.ALIGNED),
        AXIS.km_nm_per_a,
        AXIS.sample_time_s,
        4,
        np.array([3e-3, 0.001, 0.01, 0.0]),
        rows[:, 0],
        rows[:, 1],
        lo,
        hi,
        np.zeros(4),
        np.zeros(4),
        np.zeros(4),
        np.zeros(5),
    )
    theta = result.outputs[:, :4]
    tol = 1e-12 * np.maximum(np.abs(lo[:4]), np.abs(hi[:4]))
    assert np.all(theta >= lo[:4] - tol)
    assert np.all(theta <= hi[:4] + tol)
    J = result.column("J_hat")
    assert np.all((J >= 2.5e-3 * (1 - 1e-12)) & (J <= 4e-3 * (1 + 1e-12)))
    # the truth (J = 2e-3, tau_u = -0.01) lies outside: the bounds must have been active
    assert J.min() == pytest.approx(2.5e-3, rel=1e-9)


def test_projection_without_active_bound_equals_plain_rls(sim_2c: SimulationResult) -> None:
    wide = BoundsOptions(
        J_kgm2=(1e-4, 1.0),
        d_nms_per_rad=(-10.0, 10.0),
        tau_c_nm=(-10.0, 10.0),
        tau_u_nm=(-10.0, 10.0),
    )
    base = EstimatorOptions()
    on = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS, EstimatorOptions(bounds=wide))
    off = replay(
        sim_2c.angle_rad,
        sim_2c.current_a,
        AXIS,
        EstimatorOptions(
            bounds=BoundsOptions(
                enabled=False,
                J_kgm2=wide.J_kgm2,
                d_nms_per_rad=wide.d_nms_per_rad,
                tau_c_nm=wide.tau_c_nm,
                tau_u_nm=wide.tau_u_nm,
            )
        ),
    )
    assert base.bounds.enabled
    np.testing.assert_array_equal(on.outputs, off.outputs)
    # and the same run with default bounds differs (they are active at the start)
    default = replay(sim_2c.angle_rad, sim_2c.current_a, AXIS, base)
    assert not np.array_equal(default.outputs, on.outputs)


@pytest.mark.parametrize("sign_check", [False, True])
def test_restarted_filter_feeds_rls_only_rows_since_the_last_gated_sample(
    sim_2c: SimulationResult, sign_check: bool
) -> None:
    """GateOptions.restart_filter: the filter's state is zeroed after every row that holds a
    gated sample (its own and the two after it), so each offered row is the filter run from
    zero over valid rows only; with sign_check a row whose displacement phi_k - phi_{k-2}
    contradicts sgn(v_hat) while v_hat claims more than the smallest angle step seen is
    gated too. RLS without Q, reset and projection then equals regularised least squares on
    those rows."""
    from scipy import signal

    from camplat_ident.estimation.prefilter import design_lowpass

    n, p0, min_speed = 20000, 1e4, 0.05
    T = AXIS.sample_time_s
    angle, current = sim_2c.angle_rad[:n], sim_2c.current_a[:n]
    gate = GateOptions(
        min_speed_rad_s=min_speed, holdoff_s=0.01, restart_filter=True, sign_check=sign_check
    )
    opts = EstimatorOptions(
        rls=RlsOptions(p0=p0, q=0.0),
        reset=ResetOptions(enabled=False),
        bounds=BoundsOptions(enabled=False),
        gate=gate,
    )
    result = replay(angle, current, AXIS, opts)
    v_hat = result.column("phi_dot_hat")
    Phi, Y = regression_matrix(RegressionForm.ALIGNED, True, angle, current, v_hat, T)
    k = np.arange(2, n)
    bad = np.abs(v_hat[k]) < min_speed
    if sign_check:
        step = np.abs(np.diff(angle))[1:]  # |phi_k - phi_{k-1}|, k = 2..n-1
        q_min = np.minimum.accumulate(np.where(step > 0, step, np.inf))
        disp = angle[k] - angle[k - 2]
        bad |= (disp * v_hat[k] <= 0) & (2 * T * np.abs(v_hat[k]) > q_min)
    assert 0 < bad.sum() < bad.size // 2
    since = np.empty(bad.size, dtype=np.int64)
    zero = np.empty(bad.size, dtype=bool)
    c = 0
    for j, b in enumerate(bad):
        zero[j] = b or c < 2
        c = 0 if b else c + 1
        since[j] = c
    sos, _ = design_lowpass(2, 20.0, T)
    rows = np.column_stack([Y, Phi])
    filtered = np.empty_like(rows)
    start = 0
    for stop in [*(np.flatnonzero(zero) + 1), bad.size]:
        if stop > start:
            filtered[start:stop] = signal.sosfilt(sos, rows[start:stop], axis=0)
        start = stop
    offered = since > max(2, round(0.01 / T))
    assert result.counters.n_updates == offered.sum()
    theta0 = theta_from_params(opts.rls.initial, AXIS, RegressionForm.ALIGNED)
    sd = prior_std(RegressionForm.ALIGNED, p0, 4)
    A = np.vstack([filtered[offered, 1:], np.diag(1.0 / sd)])
    b = np.concatenate([filtered[offered, 0], theta0 / sd])
    expected = np.linalg.lstsq(A, b, rcond=None)[0]
    assert np.linalg.norm(result.theta - expected) / np.linalg.norm(expected) < 1e-9


def test_coulomb_step_gates_speeds_within_one_sample_of_coulomb_friction(
    sim_2c: SimulationResult,
) -> None:
    """GateOptions.coulomb_step: a sample whose velocity estimate is within tau_c*T/J of the
    estimates the Kalman model uses (the feedforward deadband's own part) is gated like a
    rest, and the rows of the hold-off after it. With the bounds collapsed onto one point
    those estimates are constant, and the offered rows follow from the velocity column alone;
    tau_c*T/J is above a camera platform's deadband of 0.005 rad/s, so it alone counts."""
    n, holdoff_s = 20000, 0.01
    T = AXIS.sample_time_s
    angle, current = sim_2c.angle_rad[:n], sim_2c.current_a[:n]
    J, d, tau_c, tau_u = 2.2e-3, 1.1e-2, 0.04, -1.0e-2  # tau_c*T/J = 0.018 rad/s
    point = BoundsOptions(
        J_kgm2=(J, J), d_nms_per_rad=(d, d), tau_c_nm=(tau_c, tau_c), tau_u_nm=(tau_u, tau_u)
    )
    gate = GateOptions(min_speed_rad_s=0.0, holdoff_s=holdoff_s, coulomb_step=True)
    opts = EstimatorOptions(bounds=point, gate=gate)
    result = replay(angle, current, AXIS, opts)
    v_hat = result.column("phi_dot_hat")
    step = tau_c * T / J
    assert step > ControlOptions().sign_deadband_rad_s
    bad = np.abs(v_hat[2:]) <= step  # rows start at k = 2
    assert 0 < bad.sum() < bad.size // 4
    since = np.empty(bad.size, dtype=np.int64)
    c = 0
    for j, b in enumerate(bad):
        c = 0 if b else c + 1
        since[j] = c
    offered = since > max(2, round(holdoff_s / T))
    np.testing.assert_array_equal(result.column("updated")[2:] == 1.0, offered)
    assert result.counters.n_updates == offered.sum()
    # and without it the same samples are offered (no rest speed at all)
    off = replay(angle, current, AXIS, replace(opts, gate=replace(gate, coulomb_step=False)))
    assert off.counters.n_updates == n - 2 - max(2, round(holdoff_s / T))
