"""The compiled per-sample step of the pipeline, shared by the online object and the replay.

One call of :func:`update` processes one sample (angle phi_k, current I_k):

1. feedforward I_ff (24) from the predicted state x_k and the current estimates;
2. Kalman predictor (33) with u_bar = I_k - I_ff (NOTES 6) -> x_{k+1};
3. regression row of the chosen form (model.py), built from the last three angles, the last
   currents and sgn of the Kalman velocity estimate (NOTES 9);
4. input filter on y and every regressor column, then the gate (axis at rest, saturated current,
   hold-off while the filter still carries such a sample) and decimation;
5. if the row is offered: RLS (12), covariance modification (13)-(14), the reset detector
   (15)-(16) and projection (17)-(23);
6. p_hat = p(theta_hat), then the control gains (37), (38), (40), (47) from p_hat clipped to the
   plant-parameter bounds.

:func:`command` evaluates the control law (34) from the predicted state; it does not change the
state. In a control loop it is called before ``update`` of the same sample (the predictor form
makes x_k available before phi_k is read).

A sample with a non-finite angle or current is counted and not used: the Kalman filter only
predicts (with the last valid u_bar), the regression history and the filter restart, and the
gate holds off as after a rest.

Configuration and state are namedtuples of numpy arrays so that numba compiles one function for
all of them; the ``F_*``, ``I_*``, ``S_*``, ``C_*`` and ``OUT_*`` constants name their slots.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np
from numpy.typing import NDArray

from camplat_ident.control import control_current, controller_gains, sgn_deadband
from camplat_ident.estimation.kalman import kalman_predict_step
from camplat_ident.estimation.prefilter import design_lowpass, sos_init, sos_step
from camplat_ident.estimation.rls import (
    covariance_modification,
    covariance_reset,
    project,
    rls_update,
    theta_bounds_from_p_bounds,
    trace,
)
from camplat_ident.model import AxisConstants, PlantParams, p_from_theta_into, theta_from_params
from camplat_ident.options import EstimatorOptions

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MAX_THETA = 5
N_COLS = MAX_THETA + 1  # y and up to five regressor columns

# float configuration slots
F_T, F_KM, F_P0, F_Q, F_TRACE_MAX, F_K_SIGMA, F_RMS_BETA, F_ALPHA_MIN, F_ALPHA_MAX = range(9)
F_MIN_SPEED, F_I_SAT, F_R, F_LAMBDA, F_ZETA, F_I_LIMIT, F_DEADBAND = range(9, 16)
N_F = 16
# integer configuration slots
I_FORM, I_OFFSET, I_NTHETA, I_RESET_ON, I_N_CONSEC, I_WARMUP, I_HOLDOFF = range(7)
I_PROJ_ON, I_FILTER_ON, I_DECIM, I_GATE_ON, I_GATE_HOLDOFF = range(7, 12)
N_I = 12
# float state slots
S_PHI1, S_PHI2, S_I1, S_I2, S_UBAR, S_RMS2, S_EPS = range(7)
S_K1, S_K2, S_W1, S_W2, S_OMEGA0, S_TS, S_IFF = range(7, 14)
N_SF = 14
# integer state slots
C_N_HIST, C_FILTER_READY, C_SINCE_BAD, C_DECIM, C_N_UPDATES, C_N_RESETS = range(6)
C_N_NONFINITE, C_CONSEC, C_SINCE_RESET, C_STARTED, C_BOUNDS_CODE, C_N_GATED = range(6, 12)
C_N_SAMPLES, C_UPDATED = range(12, 14)
N_SI = 14

OUTPUT_COLUMNS: tuple[str, ...] = (
    "theta_0",
    "theta_1",
    "theta_2",
    "theta_3",
    "theta_4",
    "J_hat",
    "d_hat",
    "tau_c_hat",
    "tau_u_hat",
    "trace_P",
    "error",
    "resets",
    "updated",
    "phi_hat",
    "phi_dot_hat",
    "tau_d_hat",
    "tau_d_dot_hat",
    "k1",
    "k2",
    "w1",
    "w2",
    "current_ff",
    "valid",
)
"""Names of the per-sample output columns of :func:`update` (see :data:`OUT_THETA` etc.)."""

OUT_THETA = 0
OUT_J, OUT_D, OUT_TC, OUT_TU, OUT_TRACE, OUT_EPS, OUT_RESETS, OUT_UPDATED = range(5, 13)
OUT_PHI, OUT_VEL, OUT_TAUD, OUT_TAUDD, OUT_K1, OUT_K2, OUT_W1, OUT_W2 = range(13, 21)
OUT_IFF, OUT_VALID = 21, 22
N_OUT = len(OUTPUT_COLUMNS)


class Config(NamedTuple):
    """Compiled-side configuration (built by :func:`make_config`, read-only by convention)."""

    f: FloatArray  # (N_F,)
    i: IntArray  # (N_I,)
    theta0: FloatArray  # (MAX_THETA,)
    p_min: FloatArray  # (4,)
    p_max: FloatArray  # (4,)
    sos: FloatArray  # (n_sections, 6)
    zi_unit: FloatArray  # (n_sections, 2)
    q_s: FloatArray  # (4,)
    p0_s: FloatArray  # (4,)


class State(NamedTuple):
    """Mutable estimator state and work space (built by :func:`new_state`)."""

    theta: FloatArray  # (MAX_THETA,)
    P: FloatArray  # (MAX_THETA, MAX_THETA)
    x: FloatArray  # (4,) predicted Kalman state x_k
    Ps: FloatArray  # (4, 4)
    Ks: FloatArray  # (4,) last Kalman predictor gain
    zf: FloatArray  # (N_COLS, n_sections, 2) filter states
    p_hat: FloatArray  # (4,) p(theta_hat)
    p_ctrl: FloatArray  # (4,) p_hat clipped to the bounds, used by feedforward and control
    lo: FloatArray  # (MAX_THETA,) theta bounds of the last projection
    hi: FloatArray  # (MAX_THETA,)
    sf: FloatArray  # (N_SF,) float scalars
    si: IntArray  # (N_SI,) integer scalars
    # work space
    raw: FloatArray  # (N_COLS,)
    filt: FloatArray  # (N_COLS,)
    g: FloatArray  # (MAX_THETA,)
    X: FloatArray  # (MAX_THETA, MAX_THETA)
    Xs: FloatArray  # (4, 4)
    eff_min: FloatArray  # (4,)
    eff_max: FloatArray  # (4,)
    p_corner: FloatArray  # (4,)
    th_corner: FloatArray  # (MAX_THETA,)
    active: IntArray  # (MAX_THETA,)
    target: FloatArray  # (MAX_THETA,)
    M: FloatArray  # (MAX_THETA, MAX_THETA)
    z: FloatArray  # (MAX_THETA,)


def make_config(axis: AxisConstants, options: EstimatorOptions) -> Config:
    """Translate the option records into the compiled configuration.

    Raises
    ------
    OptionError
        If the options do not fit the axis (e.g. a filter cut-off above the Nyquist frequency).
    """
    T = axis.sample_time_s
    rls, reset, bounds = options.rls, options.reset, options.bounds
    filt, gate, kal, ctl = options.filter, options.gate, options.kalman, options.control
    f = np.zeros(N_F)
    f[F_T] = T
    f[F_KM] = axis.km_nm_per_a
    f[F_P0] = rls.p0
    f[F_Q] = rls.q
    f[F_TRACE_MAX] = rls.trace_max
    f[F_K_SIGMA] = reset.k_sigma
    f[F_RMS_BETA] = 1.0 / reset.rms_window_updates
    f[F_ALPHA_MIN] = reset.alpha_min
    f[F_ALPHA_MAX] = reset.alpha_max
    f[F_MIN_SPEED] = gate.min_speed_rad_s
    f[F_I_SAT] = gate.saturation_current_a
    f[F_R] = kal.r_angle_rad2
    f[F_LAMBDA] = ctl.lambda_s_per_sqrt_kgm2
    f[F_ZETA] = ctl.zeta
    f[F_I_LIMIT] = ctl.current_limit_a
    f[F_DEADBAND] = ctl.sign_deadband_rad_s
    i = np.zeros(N_I, dtype=np.int64)
    i[I_FORM] = int(rls.form)
    i[I_OFFSET] = int(rls.offset_model)
    i[I_NTHETA] = rls.form.n_theta
    i[I_RESET_ON] = int(reset.enabled)
    i[I_N_CONSEC] = reset.n_consecutive
    i[I_WARMUP] = reset.warmup_updates
    i[I_HOLDOFF] = reset.holdoff_updates
    i[I_PROJ_ON] = int(bounds.enabled)
    i[I_FILTER_ON] = int(filt.enabled)
    i[I_DECIM] = filt.decimation
    i[I_GATE_ON] = int(gate.enabled)
    i[I_GATE_HOLDOFF] = math.ceil(gate.holdoff_s / T - 1e-9)
    rows = np.array(bounds.as_rows())
    initial = rls.initial
    if bounds.enabled:
        # start inside the bounds, so that no estimate is ever outside them
        initial = PlantParams.from_array(np.clip(initial.as_array(), rows[:, 0], rows[:, 1]))
    theta0 = np.full(MAX_THETA, np.nan)
    theta0[: rls.form.n_theta] = theta_from_params(initial, axis, rls.form)
    if filt.enabled:
        sos, zi_unit = design_lowpass(filt.order, filt.cutoff_hz, T)
    else:
        sos, zi_unit = np.zeros((0, 6)), np.zeros((0, 2))
    return Config(
        f=f,
        i=i,
        theta0=theta0,
        p_min=np.ascontiguousarray(rows[:, 0]),
        p_max=np.ascontiguousarray(rows[:, 1]),
        sos=sos,
        zi_unit=zi_unit,
        q_s=np.array(kal.q_diag(), dtype=np.float64),
        p0_s=np.array(kal.p0_diag, dtype=np.float64),
    )


def new_state(cfg: Config) -> State:
    """Initial state: theta0, P0 = p0*I, Kalman not yet started (set on the first valid sample)."""
    n = int(cfg.i[I_NTHETA])
    theta = cfg.theta0.copy()
    P = np.zeros((MAX_THETA, MAX_THETA))
    P[np.arange(n), np.arange(n)] = cfg.f[F_P0]
    st = State(
        theta=theta,
        P=P,
        x=np.zeros(4),
        Ps=np.diag(cfg.p0_s).astype(np.float64),
        Ks=np.zeros(4),
        zf=np.zeros((N_COLS, cfg.sos.shape[0], 2)),
        p_hat=np.zeros(4),
        p_ctrl=np.zeros(4),
        lo=np.full(MAX_THETA, -np.inf),
        hi=np.full(MAX_THETA, np.inf),
        sf=np.zeros(N_SF),
        si=np.zeros(N_SI, dtype=np.int64),
        raw=np.zeros(N_COLS),
        filt=np.zeros(N_COLS),
        g=np.zeros(MAX_THETA),
        X=np.zeros((MAX_THETA, MAX_THETA)),
        Xs=np.zeros((4, 4)),
        eff_min=np.zeros(4),
        eff_max=np.zeros(4),
        p_corner=np.zeros(4),
        th_corner=np.zeros(MAX_THETA),
        active=np.zeros(MAX_THETA, dtype=np.int64),
        target=np.zeros(MAX_THETA),
        M=np.zeros((MAX_THETA, MAX_THETA)),
        z=np.zeros(MAX_THETA),
    )
    st.si[C_BOUNDS_CODE] = -1
    refresh_estimates(cfg, st)
    return st


def copy_state(st: State) -> State:
    """Deep copy of a state (e.g. to branch a replay)."""
    return State(*(a.copy() for a in st))


@nb.njit(cache=True)
def refresh_estimates(cfg: Config, st: State) -> None:
    """p_hat from theta_hat, p_ctrl = p_hat clipped to the bounds, and the control gains."""
    form = cfg.i[I_FORM]
    km = cfg.f[F_KM]
    p_from_theta_into(form, km, cfg.f[F_T], st.theta, st.p_hat)
    for j in range(4):
        v = st.p_hat[j]
        if not math.isfinite(v):
            v = cfg.p_max[j] if j == 0 else 0.5 * (cfg.p_min[j] + cfg.p_max[j])
        st.p_ctrl[j] = min(max(v, cfg.p_min[j]), cfg.p_max[j])
    k1, k2, w1, w2, omega0, t_s = controller_gains(
        st.p_ctrl[0], st.p_ctrl[1], km, cfg.f[F_LAMBDA], cfg.f[F_ZETA]
    )
    st.sf[S_K1] = k1
    st.sf[S_K2] = k2
    st.sf[S_W1] = w1
    st.sf[S_W2] = w2
    st.sf[S_OMEGA0] = omega0
    st.sf[S_TS] = t_s


@nb.njit(cache=True)
def _offset_fn(offset_model: int, phi: float) -> float:
    return math.cos(phi) if offset_model == 0 else 1.0


@nb.njit(cache=True)
def _build_row(cfg: Config, st: State, phi: float, sgn_v: float) -> None:
    """Raw regression (y, row) of the configured form into st.raw[0], st.raw[1:]."""
    T = cfg.f[F_T]
    form = cfg.i[I_FORM]
    om = cfg.i[I_OFFSET]
    phi1 = st.sf[S_PHI1]
    phi2 = st.sf[S_PHI2]
    raw = st.raw
    if form == 0:
        raw[0] = phi
        raw[1] = -phi1
        raw[2] = -phi2
        raw[3] = st.sf[S_I2]
        raw[4] = -sgn_v
        raw[5] = -_offset_fn(om, phi2)
    else:
        raw[0] = (phi - 2.0 * phi1 + phi2) / (T * T)
        if form == 1:
            raw[1] = -(phi1 - phi2) / T
            raw[2] = st.sf[S_I2]
            raw[4] = -_offset_fn(om, phi2)
        else:
            raw[1] = -(phi - phi2) / (2.0 * T)
            raw[2] = st.sf[S_I1]
            raw[4] = -_offset_fn(om, phi1)
        raw[3] = -sgn_v


@nb.njit(cache=True)
def _rls_stage(cfg: Config, st: State) -> None:
    """RLS, covariance modification, reset detector and projection on the row in st.filt."""
    n = cfg.i[I_NTHETA]
    f = cfg.f
    si = st.si
    row = st.filt[1:]
    eps = rls_update(st.theta, st.P, row, st.filt[0], n, st.g, st.X)
    covariance_modification(st.P, n, f[F_Q], f[F_TRACE_MAX])
    si[C_N_UPDATES] += 1
    si[C_SINCE_RESET] += 1
    e2 = eps * eps
    if cfg.i[I_RESET_ON] != 0:
        thr2 = f[F_K_SIGMA] * f[F_K_SIGMA] * st.sf[S_RMS2]
        armed = si[C_N_UPDATES] > cfg.i[I_WARMUP] and si[C_SINCE_RESET] > cfg.i[I_HOLDOFF]
        if armed and e2 > thr2:
            si[C_CONSEC] += 1
        else:
            si[C_CONSEC] = 0
        if si[C_CONSEC] >= cfg.i[I_N_CONSEC]:
            alpha = f[F_ALPHA_MIN] * e2 / thr2 if thr2 > 0.0 else f[F_ALPHA_MAX]
            alpha = min(max(alpha, f[F_ALPHA_MIN]), f[F_ALPHA_MAX])
            covariance_reset(st.P, n, alpha)
            si[C_N_RESETS] += 1
            si[C_CONSEC] = 0
            si[C_SINCE_RESET] = 0
    if si[C_N_UPDATES] == 1:
        st.sf[S_RMS2] = e2
    else:
        st.sf[S_RMS2] += f[F_RMS_BETA] * (e2 - st.sf[S_RMS2])
    st.sf[S_EPS] = eps
    if cfg.i[I_PROJ_ON] != 0:
        p_from_theta_into(cfg.i[I_FORM], f[F_KM], f[F_T], st.theta, st.p_hat)
        code = 0
        scale = 1
        for j in range(4):
            if st.p_hat[j] > cfg.p_max[j]:
                code += scale
            elif st.p_hat[j] < cfg.p_min[j]:
                code += 2 * scale
            scale *= 3
        if code != si[C_BOUNDS_CODE]:
            si[C_BOUNDS_CODE] = theta_bounds_from_p_bounds(
                cfg.i[I_FORM],
                f[F_KM],
                f[F_T],
                n,
                st.p_hat,
                cfg.p_min,
                cfg.p_max,
                st.lo,
                st.hi,
                st.eff_min,
                st.eff_max,
                st.p_corner,
                st.th_corner,
            )
        project(st.theta, st.P, st.lo, st.hi, n, st.active, st.target, st.M, st.z)


@nb.njit(cache=True)
def update(cfg: Config, st: State, angle: float, current: float, out: FloatArray) -> None:
    """Process one sample (angle_rad, current_a); write the outputs of OUTPUT_COLUMNS into out.

    Parameters
    ----------
    cfg : Config
    st : State
        Updated in place.
    angle : float
        Measured angle phi_k (rad).
    current : float
        Measured motor current I_k (A).
    out : (N_OUT,) float64
        Output row (estimates after this sample; the Kalman state recorded is the prediction
        x_k that the controller of this sample used).
    """
    f = cfg.f
    si = st.si
    km = f[F_KM]
    T = f[F_T]
    n = cfg.i[I_NTHETA]
    om = cfg.i[I_OFFSET]
    si[C_N_SAMPLES] += 1
    si[C_UPDATED] = 0
    valid = math.isfinite(angle) and math.isfinite(current)
    if valid and si[C_STARTED] == 0:
        st.x[0] = angle
        st.x[1] = 0.0
        st.x[2] = 0.0
        st.x[3] = 0.0
        si[C_STARTED] = 1
    # record the prediction used by this sample's controller
    out[OUT_PHI] = st.x[0]
    out[OUT_VEL] = st.x[1]
    out[OUT_TAUD] = st.x[2]
    out[OUT_TAUDD] = st.x[3]
    v_hat = st.x[1]
    sgn_ff = sgn_deadband(v_hat, f[F_DEADBAND])
    i_ff = (st.p_ctrl[2] * sgn_ff + st.p_ctrl[3] * _offset_fn(om, st.x[0])) / km
    st.sf[S_IFF] = i_ff
    J_c = st.p_ctrl[0]
    d_c = st.p_ctrl[1]
    if not valid:
        si[C_N_NONFINITE] += 1
        if si[C_STARTED] != 0:
            # pure prediction: with R -> inf the measurement update vanishes
            kalman_predict_step(
                st.x, st.Ps, st.x[0], st.sf[S_UBAR], J_c, d_c, km, T, cfg.q_s, math.inf,
                st.Ks, st.Xs,
            )
        si[C_N_HIST] = 0
        si[C_FILTER_READY] = 0
        si[C_SINCE_BAD] = 0
    else:
        u_bar = current - i_ff
        st.sf[S_UBAR] = u_bar
        kalman_predict_step(
            st.x, st.Ps, angle, u_bar, J_c, d_c, km, T, cfg.q_s, f[F_R], st.Ks, st.Xs
        )
        if si[C_N_HIST] >= 2:
            sgn_v = 1.0 if v_hat > 0.0 else (-1.0 if v_hat < 0.0 else 0.0)
            _build_row(cfg, st, angle, sgn_v)
            if cfg.i[I_FILTER_ON] != 0:
                if si[C_FILTER_READY] == 0:
                    for c in range(n + 1):
                        sos_init(st.zf, c, cfg.zi_unit, st.raw[c])
                    si[C_FILTER_READY] = 1
                for c in range(n + 1):
                    st.filt[c] = sos_step(st.zf, c, cfg.sos, st.raw[c])
            else:
                for c in range(n + 1):
                    st.filt[c] = st.raw[c]
            offer = True
            if cfg.i[I_GATE_ON] != 0:
                bad = abs(v_hat) < f[F_MIN_SPEED] or abs(current) >= f[F_I_SAT]
                if bad:
                    si[C_SINCE_BAD] = 0
                else:
                    si[C_SINCE_BAD] += 1
                offer = si[C_SINCE_BAD] > cfg.i[I_GATE_HOLDOFF]
            if offer:
                si[C_DECIM] += 1
                if si[C_DECIM] >= cfg.i[I_DECIM]:
                    si[C_DECIM] = 0
                    _rls_stage(cfg, st)
                    si[C_UPDATED] = 1
            else:
                si[C_N_GATED] += 1
        st.sf[S_PHI2] = st.sf[S_PHI1]
        st.sf[S_PHI1] = angle
        st.sf[S_I2] = st.sf[S_I1]
        st.sf[S_I1] = current
        si[C_N_HIST] += 1
    if si[C_UPDATED] != 0:
        refresh_estimates(cfg, st)
    for c in range(MAX_THETA):
        out[OUT_THETA + c] = st.theta[c]
    out[OUT_J] = st.p_hat[0]
    out[OUT_D] = st.p_hat[1]
    out[OUT_TC] = st.p_hat[2]
    out[OUT_TU] = st.p_hat[3]
    out[OUT_TRACE] = trace(st.P, n)
    out[OUT_EPS] = st.sf[S_EPS] if si[C_UPDATED] != 0 else math.nan
    out[OUT_RESETS] = si[C_N_RESETS]
    out[OUT_UPDATED] = si[C_UPDATED]
    out[OUT_K1] = st.sf[S_K1]
    out[OUT_K2] = st.sf[S_K2]
    out[OUT_W1] = st.sf[S_W1]
    out[OUT_W2] = st.sf[S_W2]
    out[OUT_IFF] = i_ff
    out[OUT_VALID] = 1.0 if valid else 0.0


@nb.njit(cache=True)
def command(cfg: Config, st: State, ref: float, ref_next: float) -> float:
    """Control law (34) for the current sample from the predicted state x_k (does not mutate).

    Parameters
    ----------
    ref, ref_next : float
        phi_ref_k and phi_ref_{k+1} (rad), NOTES 7.

    Returns
    -------
    float
        Commanded current (A), saturated at the configured limit.
    """
    return control_current(
        ref,
        ref_next,
        cfg.f[F_T],
        st.sf[S_K1],
        st.sf[S_K2],
        st.sf[S_W1],
        st.sf[S_W2],
        st.x[0],
        st.x[1],
        st.x[2],
        st.p_ctrl[2],
        st.p_ctrl[3],
        cfg.i[I_OFFSET] == 0,
        cfg.f[F_KM],
        cfg.f[F_DEADBAND],
        cfg.f[F_I_LIMIT],
    )


@nb.njit(cache=True)
def replay_loop(
    cfg: Config,
    st: State,
    angle: FloatArray,
    current: FloatArray,
    out: FloatArray,
    stride: int,
) -> None:
    """Run :func:`update` over whole arrays; keep every ``stride``-th output row in ``out``.

    ``out`` has shape (ceil(len(angle)/stride), N_OUT); the last sample's row is always kept in
    the last row.
    """
    row = np.empty(N_OUT)
    n = angle.shape[0]
    for k in range(n):
        update(cfg, st, angle[k], current[k], row)
        if k % stride == 0 or k == n - 1:
            r = k // stride if k % stride == 0 else out.shape[0] - 1
            for c in range(N_OUT):
                out[r, c] = row[c]

