"""Kalman filter (33): predictor gain against the DARE, symmetry, and state tracking."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from camplat_ident.estimation.kalman import discrete_model, kalman_predict_step, model_entries
from camplat_ident.simulation.closed_loop import SimulationResult
from tests.conftest import AXIS, TRUTH_2C


def test_recursion_converges_to_dare_predictor_gain() -> None:
    J, d, km, T = 2e-3, 1e-2, 0.1, 1e-3
    q = np.array([0.0, 1e-6, 0.0, 1e-4])
    r = 1e-9
    A, _, C = discrete_model(J, d, km, T)
    Pss = scipy.linalg.solve_discrete_are(A.T, C[:, None], np.diag(q), np.array([[r]]))
    L = A @ Pss @ C / (C @ Pss @ C + r)
    x = np.zeros(4)
    Ps = np.diag([1e-6, 1e-2, 1e-4, 1e-2])
    Ks, X = np.zeros(4), np.zeros((4, 4))
    rng = np.random.default_rng(0)
    for _ in range(5000):
        kalman_predict_step(
            x, Ps, float(rng.normal()), 0.0, *model_entries(J, d, km, T), T, q, r, Ks, X
        )
    assert np.linalg.norm(Ks - L) / np.linalg.norm(L) < 1e-9
    np.testing.assert_allclose(Ps, Pss, rtol=1e-8, atol=1e-20)
    # predictor gain A P C'/(CPC'+R), not the filter gain P C'/(CPC'+R) (NOTES 5)
    filter_gain = Pss @ C / (C @ Pss @ C + r)
    assert np.linalg.norm(Ks - filter_gain) / np.linalg.norm(L) > 1e-3


def test_one_step_equals_eq_33_written_out() -> None:
    J, d, km, T = 6e-3, 2e-2, 0.1, 1e-3
    q = np.array([1e-9, 1e-6, 1e-8, 1e-4])
    r = 1e-9
    A, B, C = discrete_model(J, d, km, T)
    rng = np.random.default_rng(3)
    G = rng.normal(size=(4, 4))
    P = G @ G.T * 1e-4 + np.eye(4) * 1e-6
    x = rng.normal(size=4)
    y, u = 0.3, 0.7
    K = A @ P @ C / (C @ P @ C + r)
    x_next = (A - np.outer(K, C)) @ x + B * u + K * y
    P_next = (A - np.outer(K, C)) @ P @ A.T + np.diag(q)
    xs, Ps, Ks, X = x.copy(), P.copy(), np.zeros(4), np.zeros((4, 4))
    kalman_predict_step(xs, Ps, y, u, *model_entries(J, d, km, T), T, q, r, Ks, X)
    np.testing.assert_allclose(Ks, K, rtol=1e-10)
    np.testing.assert_allclose(xs, x_next, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(Ps, P_next, rtol=1e-8, atol=1e-16)
    np.testing.assert_array_equal(Ps, Ps.T)


def test_velocity_and_disturbance_track_the_truth(sim_2c: SimulationResult) -> None:
    from camplat_ident import kernel

    est = sim_2c.estimates
    steady = slice(10_000, None)  # after the estimates settled
    v_err = est[steady, kernel.OUT_VEL] - sim_2c.true_velocity_rad_s[steady]
    v_rms = float(np.sqrt(np.mean(sim_2c.true_velocity_rad_s[steady] ** 2)))
    assert np.sqrt(np.mean(v_err**2)) < 0.05 * v_rms
    # tau_d is what the feedforward (24) leaves over: true disturbance minus the feedforward
    ff = est[steady, kernel.OUT_IFF] * AXIS.km_nm_per_a
    residual = sim_2c.true_disturbance_nm[steady] - ff
    moving = np.abs(sim_2c.true_velocity_rad_s[steady]) > 0.05  # friction is set-valued at rest
    tau_err = est[steady, kernel.OUT_TAUD][moving] - residual[moving]
    assert np.median(np.abs(tau_err)) < 0.2 * TRUTH_2C.tau_c_nm
