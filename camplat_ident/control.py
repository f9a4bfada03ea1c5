"""Control law (34) with gains (37), omega0 (38), t_s (40), reference (41)-(42) and w1, w2 (47).

Compiled scalar functions for the kernel, plus the closed-loop polynomials (35) and (36) used to
check the design.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit

FloatArray = NDArray[np.float64]


@jit
def sgn_deadband(v: float, deadband: float) -> float:
    """sgn(v), taken as 0 for |v| <= deadband (NOTES 9: sgn(0) is set-valued)."""
    if v > deadband:
        return 1.0
    if v < -deadband:
        return -1.0
    return 0.0


@jit
def controller_gains(
    J: float, d: float, km: float, lam: float, zeta: float
) -> tuple[float, float, float, float, float, float]:
    """Gains of the control law from the estimates.

    t_s = lambda*sqrt(J) (40), omega0 = 4.6/(zeta*t_s) (38), k1 = J*omega0^2/km and
    k2 = (2*zeta*omega0*J - d)/km (37), w1 = k1 and w2 = k2 + d/km (47).

    Returns
    -------
    (k1, k2, w1, w2, omega0, t_s)
        k1 in A/rad, k2 and w2 in A s/rad, w1 in A/rad, omega0 in rad/s, t_s in s.
    """
    t_s = lam * math.sqrt(J)
    omega0 = 4.6 / (zeta * t_s)
    k1 = J * omega0 * omega0 / km
    k2 = (2.0 * zeta * omega0 * J - d) / km
    return k1, k2, k1, k2 + d / km, omega0, t_s


@jit
def control_current(
    ref: float,
    ref_next: float,
    T: float,
    k1: float,
    k2: float,
    w1: float,
    w2: float,
    phi_hat: float,
    phi_d_hat: float,
    tau_d_hat: float,
    tau_c_hat: float,
    tau_u_hat: float,
    tau_v_hat: float,
    offset_cos: bool,
    km: float,
    deadband: float,
    current_limit: float,
) -> float:
    """Control law (34) with the reference (42) in the form of NOTES 7, saturated.

    r_k = w1*phi_ref_k + w2*(phi_ref_{k+1} - phi_ref_k)/T and
    u_k = r_k - k1*phi_hat - k2*phi_d_hat + tau_d_hat/km + tau_c_hat/km*sgn(phi_d_hat)
          + tau_u_hat/km*g(phi_hat) + tau_v_hat/km*sin(phi_hat), clipped to +-current_limit
    (tau_v_hat: the harmonic offset model's sin(phi) term, 0 for the others).
    """
    r = w1 * ref + w2 * (ref_next - ref) / T
    g = math.cos(phi_hat) if offset_cos else 1.0
    tau = tau_d_hat + tau_c_hat * sgn_deadband(phi_d_hat, deadband) + tau_u_hat * g
    if tau_v_hat != 0.0:
        tau += tau_v_hat * math.sin(phi_hat)
    u = r - k1 * phi_hat - k2 * phi_d_hat + tau / km
    return min(max(u, -current_limit), current_limit)


def closed_loop_polynomial(
    J: float, d: float, km: float, k1: float, k2: float, T: float
) -> FloatArray:
    """Coefficients (1, c1, c0) of the closed-loop characteristic polynomial (35)."""
    return np.array(
        [
            1.0,
            (T * d + km * T * k2 - 2.0 * J) / J,
            (J - T * d - km * T * k2 + km * T * T * k1) / J,
        ]
    )


def desired_polynomial(omega0: float, zeta: float, T: float) -> FloatArray:
    """Coefficients (1, c1, c0) of the desired characteristic polynomial (36)."""
    return np.array(
        [
            1.0,
            2.0 * (zeta * omega0 * T - 1.0),
            omega0 * omega0 * T * T - 2.0 * zeta * omega0 * T + 1.0,
        ]
    )
