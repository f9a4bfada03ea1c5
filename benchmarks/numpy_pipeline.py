"""The pipeline as a plain numpy per-sample loop, written from the paper's equations alone.

The oracle the compiled kernel (``camplat_ident.kernel``) is tested against
(``tests/test_numpy_reference.py``) and the 1x baseline of ``benchmarks/bench_replay.py``.

It imports nothing from ``camplat_ident``: the regression forms and their theta <-> p maps, the
input filter's design, the RLS with covariance modification, resetting and projection, the
Kalman model and the control gains are derived here again, from the paper (shared spec) and
its reading notes, in their textbook matrix forms, so that an error in the package's own maps,
filter design or Kalman model makes the comparison fail instead of cancelling out. The only
contact with the package is :meth:`Settings.from_options`, which reads the plain numbers out
of an ``EstimatorOptions`` record (field by field, no method of it is called).

What the loop does per sample k, with the equation or note each step comes from:

1. Kalman predictor (33) on the model (30) discretised with the forward differences (6):
   A = I + T*F, B = T*G, C = (1, 0, 0, 0); input u_bar = I_k - I_ff (NOTES 6) with the
   feedforward (24) evaluated on the predicted state x_k. Textbook form, P_s symmetrised.
2. Regression row (NOTES 1 sign convention: -sgn and -g(phi) in the row, so tau_c and tau_u
   keep their physical signs): the paper's (7)-(11) with theta of (8) (NOTES 2), or (5)
   divided by J, theta = (d, km, tau_c, tau_u[, tau_v])/J, on the paper's instants (NOTES 3)
   or centred at k-1 (NOTES 4b). sgn(v) from the Kalman velocity (NOTES 9) or, as an option,
   from the row's own difference.
3. Input filter (sec. IV, [9], NOTES 4): a Butterworth low-pass of the configured order,
   discretised with the bilinear transform with the cut-off prewarped (what the package's
   docs call a Butterworth low-pass designed with scipy.signal.butter), designed here from its
   analog poles and run as unit-DC-gain second-order sections in direct form I, each column
   started in steady state on its first value.
4. The gate of ``GateOptions`` (NOTES 9: at rest, saturated, optionally a speed estimate
   within tau_c*T/J of the current estimates (``coulomb_step``), and a hold-off while the
   filter still carries such a sample), then decimation. Not implemented: the gate's filter
   restart and sign check (``restart_filter``, ``sign_check``; tested against least squares in
   tests/test_rls.py).
5. RLS (12) in the textbook subtractive form from P0 = p0*W, covariance modification
   (13)-(14) Q = q*W while trace(W^-1 P) < trace_max, the reset detector of
   ``ResetOptions`` and resetting (15)-(16) to alpha*W; W is I but 1/I_max^2 on theta's
   current entry (``RlsOptions.p0``, I_max the control's current limit),
   projection (17)-(23) with the bound adaptation (22) (NOTES 8) over all corners and (18)
   repeated with a growing active set as docs/estimators.md describes.
6. p_hat = p(theta_hat); what the Kalman model, the feedforward and the control law use
   (p_ctrl) is p_hat clipped to the bounds and moved by the trust region of
   ``ControlOptions.trust_rate_per_s`` (docs/estimators.md, "What the Kalman model ... use
   (p_ctrl) is guarded"); the gains (37), (38), (40), (47) and the feedforward's sign deadband of
   ``ControlOptions.sign_deadband_rad_s``.

Not implemented: the divergence detector of ``KalmanOptions.divergence_ratio`` (the comparison
holds while it does not fire; the test checks that it did not) and the handling of
non-finite samples (rejected here).
"""

from __future__ import annotations

import contextlib
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

FORMS = ("paper", "reduced", "aligned")
OFFSET_MODELS = ("cos", "const", "harmonic")


@dataclass(frozen=True)
class Settings:
    """Every number the reference uses, as plain numbers (units as in the option records).

    p-vectors are (J, d, tau_c, tau_u) or, for the harmonic offset model, (J, d, tau_c, tau_u,
    tau_v); the Kalman diagonals are in state units (rad, rad/s, N m, N m/s).
    """

    T: float
    km: float
    form: str
    offset_model: str
    p_init: tuple[float, ...]
    p_min: tuple[float, ...]
    p_max: tuple[float, ...]
    p0: float
    q: float
    trace_max: float
    held_current: bool
    sign_from_difference: bool
    reset_enabled: bool
    k_sigma: float
    short_window: float
    long_window: float
    warmup_updates: int
    reset_holdoff_updates: int
    alpha_min: float
    alpha_max: float
    projection: bool
    filter_enabled: bool
    filter_order: int
    cutoff_hz: float
    decimation: int
    gate_enabled: bool
    min_speed: float
    saturation_current: float
    gate_holdoff_s: float
    coulomb_step: bool
    q_s: tuple[float, float, float, float]
    p0_s: tuple[float, float, float, float]
    r_s: float
    lam: float
    zeta: float
    sign_deadband: float
    trust_rate: float
    p0_diag: tuple[float, ...] | None = None  # P0's diagonal instead of p0*W
    current_limit: float = 2.0  # W: I but 1/current_limit^2 on theta's current entry

    @classmethod
    def from_options(cls, axis: Any, options: Any) -> Settings:
        """Read the numbers out of an ``AxisConstants`` and an ``EstimatorOptions`` record.

        Only fields are read; the disturbance entries of the Kalman noise, given there as
        current, are converted to torque here (times km^2), their defaults (None) from the
        current limit I_max: q (I_max/20)^2, P0 (I_max/20)^2 and (I_max/2)^2.
        """
        o = options
        km = float(axis.km_nm_per_a)
        n_p = 5 if o.rls.offset_model.name == "HARMONIC" else 4
        rows = (
            o.bounds.J_kgm2,
            o.bounds.d_nms_per_rad,
            o.bounds.tau_c_nm,
            o.bounds.tau_u_nm,
            o.bounds.tau_v_nm,
        )[:n_p]
        ini = o.rls.initial
        p_init = (ini.J_kgm2, ini.d_nms_per_rad, ini.tau_c_nm, ini.tau_u_nm, ini.tau_v_nm)[:n_p]
        k = o.kalman
        km2 = km * km
        i_max = float(o.control.current_limit_a)
        q_dot = k.q_tau_d_dot_a2_per_s2
        q_dot = (i_max / 20.0) ** 2 if q_dot is None else q_dot
        kp0 = k.p0_diag or (1e-6, 1e-2, (i_max / 20.0) ** 2, (i_max / 2.0) ** 2)
        return cls(
            T=float(axis.sample_time_s),
            km=km,
            form=o.rls.form.name.lower(),
            offset_model=o.rls.offset_model.name.lower(),
            p_init=tuple(float(v) for v in p_init),
            p_min=tuple(float(r[0]) for r in rows),
            p_max=tuple(float(r[1]) for r in rows),
            p0=o.rls.p0,
            q=o.rls.q,
            trace_max=o.rls.trace_max,
            held_current=o.rls.held_current,
            sign_from_difference=o.rls.sign_from_difference,
            reset_enabled=o.reset.enabled,
            k_sigma=o.reset.k_sigma,
            short_window=o.reset.short_window_updates,
            long_window=o.reset.rms_window_updates,
            warmup_updates=o.reset.warmup_updates,
            reset_holdoff_updates=o.reset.holdoff_updates,
            alpha_min=o.reset.alpha_min,
            alpha_max=o.reset.alpha_max,
            projection=o.bounds.enabled,
            filter_enabled=o.filter.enabled,
            filter_order=o.filter.order,
            cutoff_hz=o.filter.cutoff_hz,
            decimation=o.filter.decimation,
            gate_enabled=o.gate.enabled,
            min_speed=o.gate.min_speed_rad_s,
            saturation_current=o.gate.saturation_current_a,
            gate_holdoff_s=o.gate.holdoff_s,
            coulomb_step=o.gate.coulomb_step,
            q_s=(
                k.q_angle_rad2,
                k.q_velocity_rad2_per_s2,
                k.q_tau_d_a2 * km2,
                q_dot * km2,
            ),
            p0_s=(kp0[0], kp0[1], kp0[2] * km2, kp0[3] * km2),
            r_s=k.r_angle_rad2,
            lam=o.control.lambda_s_per_sqrt_kgm2,
            zeta=o.control.zeta,
            sign_deadband=o.control.sign_deadband_rad_s,
            trust_rate=o.control.trust_rate_per_s,
            p0_diag=o.rls.p0_diag,
            current_limit=i_max,
        )

    def __post_init__(self) -> None:
        if self.form not in FORMS or self.offset_model not in OFFSET_MODELS:
            msg = f"unknown form {self.form!r} or offset model {self.offset_model!r}"
            raise ValueError(msg)

    @property
    def n_p(self) -> int:
        """Number of plant parameters."""
        return 5 if self.offset_model == "harmonic" else 4

    @property
    def n_theta(self) -> int:
        """Number of regression parameters: the paper's form carries the 4 (5) in 5 (6)."""
        return self.n_p + 1 if self.form == "paper" else self.n_p


# --------------------------------------------------------------------------------------------
# theta <-> p
# --------------------------------------------------------------------------------------------


def _paper_affine(T: float, n_p: int) -> tuple[FloatArray, FloatArray]:
    """The paper's theta (8) as an affine map of the reduced one, theta = M theta_r + c.

    With theta_r = (d, km, tau_c, tau_u[, tau_v])/J: a1 = T d/J - 2, a2 = 1 - T d/J,
    b2 = T^2 km/J, delta_i = T^2 tau_i/J (NOTES 2).
    """
    M = np.zeros((n_p + 1, n_p))
    M[0, 0] = T
    M[1, 0] = -T
    for j in range(1, n_p):
        M[j + 1, j] = T * T
    c = np.zeros(n_p + 1)
    c[0], c[1] = -2.0, 1.0
    return M, c


class ParameterMap:
    """theta(p) and p(theta) of a regression form.

    (5) divided by J gives the reduced forms' theta_r = (d, km, tau_c, tau_u[, tau_v])/J. The
    paper's theta is the affine image M theta_r + c of it (8); its inverse is taken as the
    least-squares solution theta_r = M^+ (theta - c), which for d/J is the mean of the two
    estimates (a1 + 2)/T and (1 - a2)/T (the projection onto a1 + a2 = -1, NOTES 3).
    """

    def __init__(self, s: Settings) -> None:
        self.km = s.km
        self.paper = s.form == "paper"
        self.M, self.c = _paper_affine(s.T, s.n_p)
        self.M_pinv = np.linalg.pinv(self.M)

    def theta(self, p: FloatArray) -> FloatArray:
        """theta(p) for p = (J, d, tau_c, tau_u[, tau_v])."""
        J = p[0]
        theta_r: FloatArray = np.concatenate(([p[1], self.km], p[2:])) / J
        if self.paper:
            theta: FloatArray = self.M @ theta_r + self.c
            return theta
        return theta_r

    def p(self, theta: FloatArray) -> FloatArray:
        """p(theta), the inverse of :meth:`theta`."""
        theta_r = self.M_pinv @ (theta - self.c) if self.paper else theta
        with np.errstate(divide="ignore"):
            J = self.km / theta_r[1]
        return np.concatenate(([J, theta_r[0] * J], theta_r[2:] * J))


def rls_update(
    theta: FloatArray,
    P: FloatArray,
    phi: FloatArray,
    y: float,
    q: float,
    trace_max: float,
    W: FloatArray,
) -> tuple[FloatArray, FloatArray, float]:
    """RLS (12) with the a-priori error (16), then covariance modification (13)-(14).

    K = P phi/(1 + phi'P phi), theta <- theta + K (y - phi'theta),
    P <- P - P phi phi'P/(1 + phi'P phi), then P <- P + q W unless trace(W^-1 P) >= trace_max
    (windup); W is diagonal. Returns theta, P and the a-priori error.
    """
    eps = float(y - phi @ theta)
    P_phi = P @ phi
    denom = 1.0 + phi @ P_phi
    theta = theta + P_phi / denom * eps
    P = P - np.outer(P_phi, P_phi) / denom
    if q > 0.0 and np.trace(np.linalg.solve(W, P)) < trace_max:
        P = P + q * W
    return theta, P, eps


def theta_box(
    pm: ParameterMap, p_hat: FloatArray, p_min: FloatArray, p_max: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """theta bounds (23) from the plant-parameter bounds (20) after the adaptation (22).

    A parameter above its upper bound collapses both bounds of this step onto it, one below
    its lower bound onto the lower one (NOTES 8); theta is evaluated at every corner of the
    resulting box.
    """
    lo_p = np.where(p_hat > p_max, p_max, p_min)
    hi_p = np.where(p_hat < p_min, p_min, p_max)
    corners = np.array(
        [pm.theta(np.array(c)) for c in itertools.product(*zip(lo_p, hi_p, strict=True))]
    )
    return corners.min(axis=0), corners.max(axis=0)


def project(
    theta: FloatArray, P: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, int]:
    """Projection (18)-(19): theta' = theta + P S (S'P S)^-1 S'(theta_c - theta).

    S holds the unit vectors of the violated components, theta_c their violated limits. (18)
    moves the other components too, so it is repeated with S grown by each newly violated one
    until none is; the components of S are then set on their limits. Returns theta' and the
    size of S.
    """
    n = theta.size
    active: list[int] = []
    target = np.empty(0)
    for _ in range(n):
        new = [i for i in range(n) if (theta[i] > hi[i] or theta[i] < lo[i]) and i not in active]
        if not new:
            break
        active += new
        target = np.clip(theta[active], lo[active], hi[active])
        S = np.eye(n)[:, active]
        theta_c = theta.copy()
        theta_c[active] = target
        # S'P S numerically singular: no step, the limits are still set below
        with contextlib.suppress(np.linalg.LinAlgError):
            theta = theta + P @ S @ np.linalg.solve(S.T @ P @ S, S.T @ (theta_c - theta))
        theta[active] = target
    return theta, len(active)


# --------------------------------------------------------------------------------------------
# input filter
# --------------------------------------------------------------------------------------------


def butterworth_sections(order: int, cutoff_hz: float, T: float) -> list[tuple[FloatArray, ...]]:
    """Digital Butterworth low-pass: bilinear transform with the cut-off prewarped.

    Analog prototype: poles s_k = w_a exp(j pi (2k + n - 1)/(2n)), k = 1..n, with the prewarped
    cut-off w_a = (2/T) tan(pi f_c T); the bilinear map z = (2/T + s)/(2/T - s) takes them to
    the unit disc and the n zeros at infinity to z = -1. Each section (a conjugate pair, or a
    real pole for odd n) is scaled to unit gain at z = 1, so the cascade has the Butterworth's
    unit DC gain.

    Returns
    -------
    list of (b, a)
        b = (b0, b1, b2), a = (1, a1, a2) of H(z) = (b0 + b1 z^-1 + b2 z^-2)/(1 + a1 z^-1 +
        a2 z^-2); a first-order section has b2 = a2 = 0.
    """
    if not 0.0 < cutoff_hz < 0.5 / T:
        msg = f"cutoff_hz must lie in (0, {0.5 / T:g}), got {cutoff_hz!r}"
        raise ValueError(msg)
    w_a = 2.0 / T * math.tan(math.pi * cutoff_hz * T)
    s_poles = [
        w_a * np.exp(1j * math.pi * (2 * k + order - 1) / (2 * order)) for k in range(1, order + 1)
    ]
    z_poles = [(2.0 / T + s) / (2.0 / T - s) for s in s_poles]
    sections: list[tuple[FloatArray, ...]] = []
    for z in z_poles:
        if z.imag > 1e-12 * abs(z):
            a = np.array([1.0, -2.0 * z.real, abs(z) ** 2])
            b = np.array([1.0, 2.0, 1.0])
        elif abs(z.imag) <= 1e-12 * abs(z):
            a = np.array([1.0, -z.real, 0.0])
            b = np.array([1.0, 1.0, 0.0])
        else:
            continue  # the lower half of a conjugate pair, taken with its upper half
        sections.append((b * (a.sum() / b.sum()), a))
    return sections


class InputFilter:
    """The same linear filter on y and every regressor column, direct form I per section."""

    def __init__(self, sections: list[tuple[FloatArray, ...]], n_columns: int) -> None:
        self.sections = sections
        self.x_hist = np.zeros((len(sections), 2, n_columns))  # inputs k-1, k-2
        self.y_hist = np.zeros((len(sections), 2, n_columns))  # outputs k-1, k-2

    def start(self, value: FloatArray) -> None:
        """Steady state for the constant input ``value`` (unit DC gain in every section)."""
        self.x_hist[:] = value
        self.y_hist[:] = value

    def step(self, value: FloatArray) -> FloatArray:
        """Filter one sample of every column."""
        v = value
        for s, (b, a) in enumerate(self.sections):
            xh, yh = self.x_hist[s], self.y_hist[s]
            y = b[0] * v + b[1] * xh[0] + b[2] * xh[1] - a[1] * yh[0] - a[2] * yh[1]
            xh[1], xh[0] = xh[0], v
            yh[1], yh[0] = yh[0], y
            v = y
        return v


# --------------------------------------------------------------------------------------------
# Kalman model and control gains
# --------------------------------------------------------------------------------------------

C_S = np.array([1.0, 0.0, 0.0, 0.0])
"""Output matrix C of (30): the angle is measured."""


def kalman_model(J: float, d: float, km: float, T: float) -> tuple[FloatArray, FloatArray]:
    """A and B of (31)-(32): (30) discretised with the forward differences (6), A = I + T F,
    B = T G, with x = (phi, phi_d, tau_d, tau_d_dot) and tau_d_dd = 0 (28)."""
    F = np.array(
        [
            [0.0, 1.0, 0.0, 0.0],
            [0.0, -d / J, -1.0 / J, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [0.0, 0.0, 0.0, 0.0],
        ]
    )
    G = np.array([0.0, km / J, 0.0, 0.0])
    return np.eye(4) + T * F, T * G


def control_gains(
    J: float, d: float, km: float, lam: float, zeta: float
) -> tuple[float, float, float, float]:
    """(k1, k2, w1, w2): t_s = lam sqrt(J) (40), omega0 = 4.6/(zeta t_s) (38), (37), (47)."""
    omega0 = 4.6 / (zeta * lam * math.sqrt(J))
    k1 = J * omega0**2 / km
    k2 = (2.0 * zeta * omega0 * J - d) / km
    return k1, k2, k1, k2 + d / km


def _sgn(v: float, deadband: float = 0.0) -> float:
    return 1.0 if v > deadband else (-1.0 if v < -deadband else 0.0)


# --------------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReferenceRun:
    """Per-sample trajectories of :func:`numpy_replay` (row k: after sample k).

    theta (n, n_theta), p_hat (n, n_p): the estimates; x_pred (n, 4): the Kalman prediction x_k
    the sample's feedforward used; gains (n, 4): k1, k2, w1, w2; i_ff (n,): the feedforward
    current; trace_P (n,); error (n,): a-priori error (16) of an update, NaN without one;
    updated (n,) bool; resets (n,): resets so far; P: the final covariance; n_gated: rows the
    gate held back; n_projected: updates whose projection moved theta.
    """

    theta: FloatArray
    p_hat: FloatArray
    x_pred: FloatArray
    gains: FloatArray
    i_ff: FloatArray
    trace_P: FloatArray
    error: FloatArray
    updated: NDArray[np.bool_]
    resets: NDArray[np.int64]
    P: FloatArray
    n_gated: int
    n_projected: int

    @property
    def n_updates(self) -> int:
        """Number of RLS updates."""
        return int(self.updated.sum())

    @property
    def n_resets(self) -> int:
        """Number of covariance resets."""
        return int(self.resets[-1]) if self.resets.size else 0


def numpy_replay(angle: FloatArray, current: FloatArray, s: Settings) -> ReferenceRun:
    """Replay (angle phi_k in rad, current I_k in A) through the reference pipeline."""
    angle = np.asarray(angle, dtype=np.float64)
    current = np.asarray(current, dtype=np.float64)
    if angle.shape != current.shape or angle.ndim != 1:
        msg = f"angle and current must be 1-d of one length, got {angle.shape}, {current.shape}"
        raise ValueError(msg)
    if not (np.isfinite(angle).all() and np.isfinite(current).all()):
        msg = "the reference handles finite samples only"
        raise ValueError(msg)
    T, km, n, n_p = s.T, s.km, s.n_theta, s.n_p
    paper, aligned = s.form == "paper", s.form == "aligned"
    harmonic = s.offset_model == "harmonic"

    def g(phi: float) -> float:
        """The offset term's position function: cos(phi), or 1 for a constant offset."""
        return 1.0 if s.offset_model == "const" else math.cos(phi)

    pm = ParameterMap(s)
    p_min, p_max = np.array(s.p_min), np.array(s.p_max)
    p_init = np.array(s.p_init)
    if s.projection:
        p_init = np.clip(p_init, p_min, p_max)  # start inside the bounds
    theta = pm.theta(p_init)
    # the current's entry measured in current limits: theta's third entry in the paper's form
    W = np.eye(n)
    current_entry = 2 if s.form == "paper" else 1
    W[current_entry, current_entry] = 1.0 / s.current_limit**2
    P = s.p0 * W if s.p0_diag is None else np.diag(np.array(s.p0_diag, dtype=float))
    p_hat = pm.p(theta)
    p_ctrl = np.clip(p_hat, p_min, p_max)
    trust = s.trust_rate * T

    def derived(
        pc: FloatArray,
    ) -> tuple[FloatArray, FloatArray, tuple[float, ...], float, float]:
        """What depends on p_ctrl only: A, B, the gains, the speed one sample of Coulomb
        friction changes (tau_c T/J) and the feedforward's sign deadband (at least that)."""
        A, B = kalman_model(pc[0], pc[1], km, T)
        gains = control_gains(pc[0], pc[1], km, s.lam, s.zeta)
        step = abs(pc[2]) * T / pc[0]
        return A, B, gains, step, max(s.sign_deadband, step)

    A, B, gains, coulomb_step, deadband = derived(p_ctrl)
    filt = (
        InputFilter(butterworth_sections(s.filter_order, s.cutoff_hz, T), n + 1)
        if s.filter_enabled
        else None
    )
    filter_started = False
    Q_s, R_s = np.diag(s.q_s), s.r_s
    Ps = np.diag(s.p0_s)
    x = np.array([angle[0], 0.0, 0.0, 0.0]) if angle.size else np.zeros(4)
    gate_holdoff = max(2, math.ceil(s.gate_holdoff_s / T - 1e-9))
    phi1 = phi2 = i1 = i2 = 0.0
    since_bad = decim = n_updates = n_resets = n_gated = n_projected = 0
    short = long = 0.0
    since_reset = 0

    N = angle.size
    out_theta = np.empty((N, n))
    out_p = np.empty((N, n_p))
    out_x = np.empty((N, 4))
    out_gains = np.empty((N, 4))
    out_iff = np.empty(N)
    out_trace = np.empty(N)
    out_err = np.full(N, np.nan)
    out_upd = np.zeros(N, dtype=bool)
    out_resets = np.empty(N, dtype=np.int64)
    for k in range(N):
        phi, cur = float(angle[k]), float(current[k])
        out_x[k] = x
        v_hat = x[1]
        # feedforward (24) on the prediction, Kalman input u_bar (NOTES 6)
        tau_off = p_ctrl[3] * g(x[0]) + (p_ctrl[4] * math.sin(x[0]) if harmonic else 0.0)
        i_ff = (p_ctrl[2] * _sgn(v_hat, deadband) + tau_off) / km
        # Kalman predictor (33)
        K = A @ Ps @ C_S / (C_S @ Ps @ C_S + R_s)
        AKC = A - np.outer(K, C_S)
        x = AKC @ x + B * (cur - i_ff) + K * phi
        Ps = AKC @ Ps @ A.T + Q_s
        Ps = 0.5 * (Ps + Ps.T)
        if k >= 2:
            if s.sign_from_difference:
                sgn_v = _sgn(phi - phi2 if aligned else phi1 - phi2)
            else:
                sgn_v = _sgn(v_hat)
            if paper:  # (7), (9)-(11)
                y, row = phi, [-phi1, -phi2, i2, -sgn_v, -g(phi2)]
                extra = [-math.sin(phi2)]
            elif aligned:  # (5)/J, every term centred at k-1 (NOTES 4b)
                i_c = 0.5 * (i1 + i2) if s.held_current else i1
                y = (phi - 2.0 * phi1 + phi2) / T**2
                row = [-(phi - phi2) / (2.0 * T), i_c, -sgn_v, -g(phi1)]
                extra = [-math.sin(phi1)]
            else:  # (5)/J on the paper's instants (NOTES 3)
                y = (phi - 2.0 * phi1 + phi2) / T**2
                row = [-(phi1 - phi2) / T, i2, -sgn_v, -g(phi2)]
                extra = [-math.sin(phi2)]
            raw = np.array([y, *row, *(extra if harmonic else [])])
            if filt is not None:
                if not filter_started:
                    filt.start(raw)
                    filter_started = True
                raw = filt.step(raw)
            yf, phi_row = raw[0], raw[1:]
            offer = True
            if s.gate_enabled:
                bad = abs(v_hat) < s.min_speed or abs(cur) >= s.saturation_current
                # within one sample's Coulomb speed change (the deadband's own part)
                bad = bad or (s.coulomb_step and abs(v_hat) <= coulomb_step)
                since_bad = 0 if bad else since_bad + 1
                offer = since_bad > gate_holdoff
            if not offer:
                n_gated += 1
            else:
                decim += 1
            if offer and decim >= s.decimation:
                decim = 0
                theta, P, eps = rls_update(theta, P, phi_row, yf, s.q, s.trace_max, W)
                n_updates += 1
                since_reset += 1
                out_upd[k] = True
                out_err[k] = eps
                # reset detector (ResetOptions) and resetting (15)
                e2 = eps * eps
                if n_updates == 1:
                    short = long = e2
                short += (e2 - short) / s.short_window
                threshold = s.k_sigma**2 * long
                if (
                    s.reset_enabled
                    and n_updates > s.warmup_updates
                    and since_reset > s.reset_holdoff_updates
                    and short > threshold
                ):
                    alpha = min(max(s.alpha_min * short / threshold, s.alpha_min), s.alpha_max)
                    P = alpha * W
                    n_resets += 1
                    since_reset = 0
                    short = long
                long += (e2 - long) / s.long_window
                # projection (17)-(23)
                if s.projection:
                    lo, hi = theta_box(pm, pm.p(theta), p_min, p_max)
                    theta, m = project(theta, P, lo, hi)
                    n_projected += int(m > 0)
                # p_hat, p_ctrl (trust region) and what follows from it
                p_hat = pm.p(theta)
                target = np.clip(p_hat, p_min, p_max)
                if not math.isfinite(trust):
                    p_ctrl = target
                elif n_updates > s.warmup_updates:
                    limit = trust * (np.abs(p_ctrl) + np.abs(target))
                    p_ctrl = np.clip(target, p_ctrl - limit, p_ctrl + limit)
                A, B, gains, coulomb_step, deadband = derived(p_ctrl)
        phi2, phi1, i2, i1 = phi1, phi, i1, cur
        out_theta[k] = theta
        out_p[k] = p_hat
        out_gains[k] = gains
        out_iff[k] = i_ff
        out_trace[k] = np.trace(np.linalg.solve(W, P))
        out_resets[k] = n_resets
    return ReferenceRun(
        theta=out_theta,
        p_hat=out_p,
        x_pred=out_x,
        gains=out_gains,
        i_ff=out_iff,
        trace_P=out_trace,
        error=out_err,
        updated=out_upd,
        resets=out_resets,
        P=P,
        n_gated=n_gated,
        n_projected=n_projected,
    )
