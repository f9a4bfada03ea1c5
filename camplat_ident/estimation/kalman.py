"""Kalman filter (29)-(33) in the one-step predictor form (NOTES 5).

State x = (phi, phi_d, tau_d, tau_d_dot), input u_bar = I - I_ff (NOTES 6), output y = phi.
A and B of (32) are rebuilt from J_hat and d_hat at every call.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit

FloatArray = NDArray[np.float64]


def discrete_model(
    J: float, d: float, km: float, T: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A, B, C of (32) (forward-difference discretisation (6) of (30)).

    Returns
    -------
    A : (4, 4), B : (4,), C : (4,)
    """
    A = np.array(
        [
            [1.0, T, 0.0, 0.0],
            [0.0, (J - T * d) / J, -T / J, 0.0],
            [0.0, 0.0, 1.0, T],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    B = np.array([0.0, km * T / J, 0.0, 0.0])
    C = np.array([1.0, 0.0, 0.0, 0.0])
    return A, B, C


@jit
def model_entries(J: float, d: float, km: float, T: float) -> tuple[float, float, float]:
    """(A[1,1], A[1,2], B[1]) of (32) for J_hat, d_hat: (1 - T*d/J, -T/J, km*T/J)."""
    return 1.0 - T * d / J, -T / J, km * T / J


# inlined into its callers by numba: it is called every sample, is too large for LLVM to inline,
# and as a separate function it reference-counts its five array arguments on every call
@nb.njit(cache=True, error_model="numpy", inline="always")
def kalman_predict_step(
    x: FloatArray,
    Ps: FloatArray,
    y: float,
    u_bar: float,
    a11: float,
    a12: float,
    b1: float,
    T: float,
    q_diag: FloatArray,
    r: float,
    Ks: FloatArray,
    X: FloatArray,
) -> None:
    """Advance x_k, P_k to x_{k+1}, P_{k+1} with (33), in place.

    K_s = A P C'(C P C' + R)^-1 (stored in ``Ks``), x_{k+1} = (A - K_s C)x_k + B u_k + K_s y_k and
    P_{k+1} = (A - K_s C) P A' + Q. It is computed as a measurement update with the filter gain
    k = P C'/(C P C' + R) followed by a time update (K_s = A k), the measurement update in Joseph
    form (I - kC)P(I - kC)' + k R k' so that P stays symmetric positive definite in floating
    point; the result equals (33) in exact arithmetic.

    Parameters
    ----------
    x : (4,) float64, Ps : (4, 4) float64
        Predicted state and covariance, updated in place.
    y, u_bar : float
        Measured angle (rad) and u_bar = I - I_ff (A).
    a11, a12, b1 : float
        The entries of A and B in (32) that depend on the estimates, from
        :func:`model_entries` (J_hat, d_hat): A[1,1] = 1 - T*d/J, A[1,2] = -T/J, B[1] = km*T/J.
    T : float
        Sample time (s).
    q_diag : (4,) float64
        Diagonal of Q_s.
    r : float
        R_s; ``math.inf`` gives a pure time update (no measurement).
    Ks, X : float64 arrays (4,) and (4, 4): output predictor gain and work space.
    """
    # r = inf makes this a pure prediction (k = 0); r*k*k must then be 0, not inf*0
    s = Ps[0, 0] + r
    r_eff = r if math.isfinite(r) else 0.0
    e = y - x[0] if math.isfinite(r) else 0.0
    inv_s = 1.0 / s
    k0 = Ps[0, 0] * inv_s
    k1 = Ps[1, 0] * inv_s
    k2 = Ps[2, 0] * inv_s
    k3 = Ps[3, 0] * inv_s
    # filtered state
    f0 = x[0] + k0 * e
    f1 = x[1] + k1 * e
    f2 = x[2] + k2 * e
    f3 = x[3] + k3 * e
    # Joseph form: X = (I - k C) P, M = X (I - k C)' + r k k'
    for j in range(4):
        p0j = Ps[0, j]
        X[0, j] = Ps[0, j] - k0 * p0j
        X[1, j] = Ps[1, j] - k1 * p0j
        X[2, j] = Ps[2, j] - k2 * p0j
        X[3, j] = Ps[3, j] - k3 * p0j
    for i in range(4):
        xi0 = X[i, 0]
        ki = Ps[i, 0] * inv_s
        X[i, 0] = xi0 - xi0 * k0 + r_eff * ki * k0
        X[i, 1] = X[i, 1] - xi0 * k1 + r_eff * ki * k1
        X[i, 2] = X[i, 2] - xi0 * k2 + r_eff * ki * k2
        X[i, 3] = X[i, 3] - xi0 * k3 + r_eff * ki * k3
    # Ks = A k
    Ks[0] = k0 + T * k1
    Ks[1] = a11 * k1 + a12 * k2
    Ks[2] = k2 + T * k3
    Ks[3] = k3
    # x_{k+1} = A x_f + B u
    x[0] = f0 + T * f1
    x[1] = a11 * f1 + a12 * f2 + b1 * u_bar
    x[2] = f2 + T * f3
    x[3] = f3
    # P_{k+1} = A M A' + Q; first rows (A M) into Ps, then columns (. A') back into X
    for j in range(4):
        m0 = X[0, j]
        m1 = X[1, j]
        m2 = X[2, j]
        m3 = X[3, j]
        Ps[0, j] = m0 + T * m1
        Ps[1, j] = a11 * m1 + a12 * m2
        Ps[2, j] = m2 + T * m3
        Ps[3, j] = m3
    for i in range(4):
        y0 = Ps[i, 0]
        y1 = Ps[i, 1]
        y2 = Ps[i, 2]
        y3 = Ps[i, 3]
        X[i, 0] = y0 + T * y1
        X[i, 1] = a11 * y1 + a12 * y2
        X[i, 2] = y2 + T * y3
        X[i, 3] = y3
    for i in range(4):
        Ps[i, i] = X[i, i] + q_diag[i]
        for j in range(i + 1, 4):
            v = 0.5 * (X[i, j] + X[j, i])
            Ps[i, j] = v
            Ps[j, i] = v
