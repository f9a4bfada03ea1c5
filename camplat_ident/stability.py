"""A stability certificate for a box of plant-parameter bounds (paper sec. VI).

The projection keeps the estimates inside the bounds that ``analyze`` recommends, but the
estimates need not converge (sec. VII): the controller may run with any estimate in the box
while the true plant is anywhere in it. This module checks the linear part of the closed loop
for every such pair.

Linear closed loop (friction and unbalance off, the feedforward with them): the true plant
J v' = km u - d v, phi' = v, discretised exactly for a current held over each sample; the
Kalman predictor (33) built from the estimate, A_hat, B_hat of (32) and the steady-state
predictor gain K_s of its Riccati equation with the options' Q_s, R_s; the control law (34)
u = r - k1 phi_hat - k2 phi_d_hat + tau_d_hat/km with k1, k2 from (37), (38), (40) and the
estimate. State z = (phi, phi_d, x_hat) (6 states):

    z' = [[A_p, -B_p K_c], [K_s C_p, A_hat - B_hat K_c - K_s C]] z + [B_p; B_hat] r

km cancels out of it (k1, k2 scale with 1/km, the plant's gain with km, Q_s of the disturbance
with km^2), so the certificate depends on the box of J and d, the sample time and the tuning
(lambda, zeta, Q_s, R_s) only; tau_c and tau_u do not enter the linear part.

Certified: the worst spectral radius over the box is below 1 and keeps at least half of the
decay rate the design has at its own worst point (ln rho_worst <= 0.5 ln rho_nominal, rho_nominal
the largest spectral radius with the estimate equal to the plant over the box): a mismatch
inside the box may slow the loop down to twice the design's slowest settling, not more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from camplat_ident.options import ControlOptions, KalmanOptions

FloatArray = NDArray[np.float64]

DECAY_MARGIN = 0.5  # the worst case keeps this share of the design's decay rate
RAMP_RAD_S = math.radians(5.0)  # the ramp of the steady-state error (sec. VII: 5 deg/s)


@dataclass(frozen=True)
class Certificate:
    """The check of one box (units: J kg m^2, d N m s/rad, T s)."""

    label: str
    J_kgm2: tuple[float, float]
    d_nms_per_rad: tuple[float, float]
    sample_time_s: float
    points: int  # (plant, estimate) pairs checked
    worst_spectral_radius: float
    nominal_spectral_radius: float
    worst_damping_ratio: float
    worst_settling_time_s: float
    nominal_settling_time_s: float  # t_s = lambda sqrt(J) of the design, at the box's largest J
    worst_plant: tuple[float, float]  # (J, d) of the true plant at the worst pair
    worst_estimate: tuple[float, float]  # (J_hat, d_hat) the controller believed there
    ramp_error_rad: float  # steady-state error of a 5 deg/s ramp at the worst pair
    certified: bool
    reason: str
    poles: NDArray[np.complex128] = field(default_factory=lambda: np.zeros(0, complex), repr=False)

    def summary(self) -> dict[str, object]:
        """JSON-ready entry (without the poles; non-finite numbers as None)."""

        def clean(v: object) -> object:
            if isinstance(v, float) and not math.isfinite(v):
                return None
            if isinstance(v, tuple):
                return [clean(x) for x in v]
            return v

        return {k: clean(v) for k, v in self.__dict__.items() if k != "poles"}


def plant_matrices(J: float, d: float, km: float, T: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation of J v' = km u - d v, phi' = v: (A_p, B_p)."""
    if d * T / J < 1e-9:
        a, b = 1.0, T / J
        phi_v, phi_u = T, T * T / (2 * J)
    else:
        lam = d / J
        e = math.exp(-lam * T)
        a = e
        b = (1 - e) / d
        phi_v = (1 - e) / lam
        phi_u = (T - phi_v) / d
    return np.array([[1.0, phi_v], [0.0, a]]), np.array([km * phi_u, km * b])


def observer_matrices(J: float, d: float, km: float, T: float) -> tuple[FloatArray, FloatArray]:
    """A_hat, B_hat of (32) for the estimate (the Kalman model of the kernel)."""
    A = np.array(
        [
            [1.0, T, 0.0, 0.0],
            [0.0, 1.0 - T * d / J, -T / J, 0.0],
            [0.0, 0.0, 1.0, T],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )
    return A, np.array([0.0, km * T / J, 0.0, 0.0])


def predictor_gain(A: FloatArray, Q: FloatArray, r: float) -> FloatArray:
    """Steady-state predictor gain K_s = A P C'(C P C' + R)^-1 with P from the DARE."""
    from scipy.linalg import solve_discrete_are

    C = np.array([[1.0, 0.0, 0.0, 0.0]])
    P = solve_discrete_are(A.T, C.T, Q, np.array([[r]]))
    return np.asarray(A @ P @ C.T / (C @ P @ C.T + r)).ravel()


def closed_loop(
    plant: tuple[float, float],
    estimate: tuple[float, float],
    km: float,
    T: float,
    control: ControlOptions,
    kalman: KalmanOptions,
    exact_plant: bool = True,
) -> tuple[FloatArray, FloatArray]:
    """The 6-state closed loop (M, B_r) of the module docstring for one (plant, estimate).
    ``exact_plant`` False takes the plant as the forward-difference model (32) itself, the
    paper's design model (then the poles are those of (54): the roots of (36) and the
    observer's)."""
    if exact_plant:
        A_p, B_p = plant_matrices(plant[0], plant[1], km, T)
    else:
        A_m, B_m = observer_matrices(plant[0], plant[1], km, T)
        A_p, B_p = A_m[:2, :2].copy(), B_m[:2].copy()
    M = _loops(A_p[None], B_p[None], [estimate], km, T, control, kalman)[0, 0]
    return M, np.concatenate([B_p, observer_matrices(estimate[0], estimate[1], km, T)[1]])


def _pole_measures(
    M: FloatArray, T: float
) -> tuple[FloatArray, FloatArray, NDArray[np.complex128]]:
    """Of a stack of closed loops M[..., 6, 6]: (spectral radii, smallest damping ratio of
    each one's poles, the poles [..., 6])."""
    z = np.linalg.eigvals(M).astype(np.complex128)
    rho = np.max(np.abs(z), axis=-1)
    s = np.log(z) / T
    mag = np.abs(s)
    zeta = np.where(mag > 0, -s.real / np.where(mag > 0, mag, 1.0), 1.0)
    return rho, np.min(zeta, axis=-1), z


def ramp_error(
    plant: tuple[float, float],
    estimate: tuple[float, float],
    km: float,
    T: float,
    control: ControlOptions,
    kalman: KalmanOptions,
    seconds: float,
) -> float:
    """Tracking error phi_ref - phi after ``seconds`` of a 5 deg/s ramp (r of (42), NOTES 7)."""
    from camplat_ident.control import controller_gains

    M, B = closed_loop(plant, estimate, km, T, control, kalman)
    _, _, w1, w2, _, _ = controller_gains(
        estimate[0], estimate[1], km, control.lambda_s_per_sqrt_kgm2, control.zeta
    )
    z = np.zeros(6)
    n = max(1, round(seconds / T))
    for k in range(n):
        ref = RAMP_RAD_S * k * T
        z = M @ z + B * (w1 * ref + w2 * RAMP_RAD_S)
        if not abs(z[0]) <= 1e12:  # diverged (a non-finite state reaches the angle in steps)
            return math.inf
    return float(RAMP_RAD_S * n * T - z[0]) if np.all(np.isfinite(z)) else math.inf


def _loops(
    A_p: FloatArray,
    B_p: FloatArray,
    estimates: list[tuple[float, float]],
    km: float,
    T: float,
    control: ControlOptions,
    kalman: KalmanOptions,
) -> FloatArray:
    """The closed loops M of every estimate (first index) with every plant (second; its
    matrices stacked, A_p [P, 2, 2] and B_p [P, 2]), stacked [E, P, 6, 6] so that one call
    finds all their poles."""
    from camplat_ident.control import controller_gains

    Q = np.diag(kalman.q_diag(km, control.current_limit_a))
    M = np.zeros((len(estimates), A_p.shape[0], 6, 6))
    M[:, :, :2, :2] = A_p
    for i, est in enumerate(estimates):
        A_h, B_h = observer_matrices(est[0], est[1], km, T)
        K_s = predictor_gain(A_h, Q, kalman.r_angle_rad2)
        k1, k2, *_ = controller_gains(
            est[0], est[1], km, control.lambda_s_per_sqrt_kgm2, control.zeta
        )
        K_c = np.array([k1, k2, -1.0 / km, 0.0])
        M[i, :, :2, 2:] = -(B_p[:, :, None] * K_c)
        M[i, :, 2:, 0] = K_s
        M[i, :, 2:, 2:] = A_h - np.outer(B_h, K_c) - np.outer(K_s, [1.0, 0.0, 0.0, 0.0])
    return M


def certify(
    label: str,
    J_kgm2: tuple[float, float],
    d_nms_per_rad: tuple[float, float],
    sample_time_s: float,
    *,
    km: float = 1.0,
    control: ControlOptions | None = None,
    kalman: KalmanOptions | None = None,
    grid: int = 7,
) -> Certificate:
    """Check every (plant, estimate) pair of a ``grid`` x ``grid`` lattice of the (J, d) box
    (J log-spaced, corners included) against each other: grid^4 closed loops, whose poles
    one stacked eigenvalue call finds."""
    ctl = control or ControlOptions()
    kal = kalman or KalmanOptions()
    T = float(sample_time_s)
    J_lo, J_hi = (float(v) for v in J_kgm2)
    d_lo, d_hi = (float(v) for v in d_nms_per_rad)
    Js = np.unique(np.geomspace(J_lo, J_hi, grid)) if J_hi > J_lo else np.array([J_lo])
    ds = np.unique(np.linspace(d_lo, d_hi, grid)) if d_hi > d_lo else np.array([d_lo])
    points = [(float(J), float(d)) for J in Js for d in ds]
    plants = [plant_matrices(J, d, km, T) for J, d in points]
    A_p, B_p = np.array([A for A, _ in plants]), np.array([B for _, B in plants])
    rho, zeta, z = _pole_measures(_loops(A_p, B_p, points, km, T, ctl, kal), T)
    rho = np.where(np.isfinite(rho), rho, np.inf)
    worst_index = np.unravel_index(int(np.argmax(rho)), rho.shape)  # the first of the largest
    worst = (float(rho[worst_index]), points[worst_index[1]], points[worst_index[0]])
    nominal = max(0.0, float(np.max(np.diagonal(rho))))  # the estimate equal to the plant
    worst_zeta = float(np.min(zeta[~np.isnan(zeta)], initial=math.inf))
    rho_w, plant_w, est_w = worst
    t_s = ctl.lambda_s_per_sqrt_kgm2 * math.sqrt(J_hi)
    settle = -4.6 * T / math.log(rho_w) if 0 < rho_w < 1 else math.inf
    ramp = (
        ramp_error(plant_w, est_w, km, T, ctl, kal, seconds=10 * max(t_s, settle))
        if rho_w < 1 and math.isfinite(settle)
        else math.inf
    )
    where = (
        f"the plant at J={plant_w[0]:.4g}, d={plant_w[1]:.4g} and the controller believing "
        f"J={est_w[0]:.4g}, d={est_w[1]:.4g}"
    )
    if not rho_w < 1:
        ok, reason = False, f"unstable: spectral radius {rho_w:.6f} with {where}"
    elif math.log(rho_w) > DECAY_MARGIN * math.log(nominal):
        ok, reason = (
            False,
            (
                f"too little margin: spectral radius {rho_w:.6f} against the design's "
                f"{nominal:.6f} (settling {settle:.3g} s) with {where}"
            ),
        )
    else:
        ok, reason = True, f"worst spectral radius {rho_w:.6f} (design {nominal:.6f})"
    return Certificate(
        label=label,
        J_kgm2=(J_lo, J_hi),
        d_nms_per_rad=(d_lo, d_hi),
        sample_time_s=T,
        points=len(points) ** 2,
        worst_spectral_radius=rho_w,
        nominal_spectral_radius=nominal,
        worst_damping_ratio=worst_zeta,
        worst_settling_time_s=settle,
        nominal_settling_time_s=t_s,
        worst_plant=plant_w,
        worst_estimate=est_w,
        ramp_error_rad=ramp,
        certified=ok,
        reason=reason,
        poles=z.reshape(-1),
    )
