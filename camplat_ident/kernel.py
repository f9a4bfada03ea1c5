"""The compiled per-sample step of the pipeline, shared by the online object and the replay.

One call of :func:`update` processes one sample (angle phi_k, current I_k):

1. feedforward I_ff (24) from the predicted state x_k and the current estimates;
2. Kalman predictor (33) with u_bar = I_k - I_ff (NOTES 6) -> x_{k+1};
3. regression row of the chosen form (model.py), built from the last three angles, the last
   currents and sgn of the Kalman velocity estimate (NOTES 9);
4. input filter on y and every regressor column, then the gate (axis at rest, saturated current,
   optionally a speed within one sample's Coulomb speed change tau_c*T/J, where the
   feedforward's deadband leaves the friction out, and a row whose displacement contradicts
   sgn(v); hold-off while the filter still carries such a sample, or, optionally, a restart
   of the filter from zero after it) and decimation;
5. if the row is offered: RLS (12), covariance modification (13)-(14), the reset detector
   (15)-(16) and projection (17)-(23);
6. p_hat = p(theta_hat), then the control gains (37), (38), (40), (47) from p_hat clipped to the
   plant-parameter bounds.

:func:`command` evaluates the control law (34) from the predicted state; it does not change the
state. In a control loop it is called before ``update`` of the same sample (the predictor form
makes x_k available before phi_k is read).

A sample with a non-finite angle or current is counted and not used: the Kalman filter only
predicts (with this sample's current if it is finite, else the last valid u_bar), the regression
history and the filter restart, and the gate holds off as after a rest.

Configuration and state are namedtuples of numpy arrays; the ``F_*``, ``I_*``, ``S_*``, ``C_*``
and ``OUT_*`` constants name their scalar slots. The per-sample core (:func:`_step`) takes the
arrays as separate arguments and the loops unpack the namedtuples once, before the loop: numba
reference-counts an array taken out of a tuple, and inside a branchy per-sample body those
increments and decrements (atomic operations) cost more than the arithmetic.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.control import control_current, controller_gains, sgn_deadband
from camplat_ident.errors import OptionError
from camplat_ident.estimation.kalman import kalman_predict_step, model_entries
from camplat_ident.estimation.prefilter import design_lowpass, sos_init, sos_step
from camplat_ident.estimation.rls import (
    covariance_modification,
    covariance_reset,
    project,
    rls_update,
    theta_bounds_from_p_bounds,
    trace,
    violates,
)
from camplat_ident.model import (
    MAX_PARAMS,
    AxisConstants,
    PlantParams,
    RegressionForm,
    p_from_theta_into,
    theta_from_params,
    theta_size,
)
from camplat_ident.options import EstimatorOptions

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MAX_THETA = 6  # the paper's form with the harmonic offset model's sin(phi) column
N_COLS = MAX_THETA + 1  # y and up to six regressor columns

# float configuration slots
F_T, F_KM, F_P0, F_Q, F_TRACE_MAX, F_K_SIGMA, F_RMS_BETA, F_ALPHA_MIN, F_ALPHA_MAX = range(9)
F_MIN_SPEED, F_I_SAT, F_R, F_LAMBDA, F_ZETA, F_I_LIMIT, F_DEADBAND, F_SHORT_BETA = range(9, 17)
F_TRUST_STEP, F_DIVERGE = 17, 18
F_P0_DIAG = 19  # P0's diagonal: slots F_P0_DIAG .. F_P0_DIAG + MAX_THETA - 1
F_METRIC = F_P0_DIAG + MAX_THETA  # the covariance's metric S (rls.covariance_modification)
N_F = F_METRIC + MAX_THETA
# integer configuration slots
I_FORM, I_OFFSET, I_NTHETA, I_RESET_ON, I_WARMUP, I_HOLDOFF = range(6)
I_PROJ_ON, I_FILTER_ON, I_DECIM, I_GATE_ON, I_GATE_HOLDOFF, I_HELD, I_SIGN_DIFF = range(6, 13)
I_NP = 13  # number of plant parameters: 4, or 5 with the harmonic model's tau_v
I_GATE_RESTART, I_SIGN_CHECK = 14, 15  # GateOptions.restart_filter, .sign_check
I_COULOMB_STEP = 16  # GateOptions.coulomb_step
N_I = 17
# float state slots
S_PHI1, S_PHI2, S_I1, S_I2, S_UBAR, S_LONG_E2, S_EPS = range(7)
S_K1, S_K2, S_W1, S_W2 = range(7, 11)  # controller gains (34)-(40)
S_A11, S_A12, S_B1 = range(11, 14)  # Kalman model entries for the current estimates
S_SHORT_E2, S_DEV_SHORT, S_V2_LONG, S_V2_WEIGHT, S_QMIN, S_V2_PEAK, S_DEADBAND = range(14, 21)
S_COULOMB_STEP = 21  # tau_c*T/J of the current estimates (p_ctrl)
N_SF = 22
# integer state slots
C_N_HIST, C_FILTER_READY, C_SINCE_BAD, C_DECIM, C_N_UPDATES, C_N_RESETS = range(6)
C_N_NONFINITE, C_SINCE_RESET, C_STARTED, C_BOUNDS_CODE, C_N_GATED = range(6, 11)
C_N_SAMPLES, C_N_DIVERGED, C_SINCE_RESTART, C_SINCE_START = range(11, 15)
N_SI = 15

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
    "theta_5",
    "tau_v_hat",
)
"""Names of the per-sample output columns of :func:`update` (see :data:`OUT_THETA` etc.).
theta_5 (the paper's form with the harmonic offset model) and tau_v_hat (0 unless harmonic)
come last, so the earlier columns keep their places."""

OUT_THETA = 0
OUT_J, OUT_D, OUT_TC, OUT_TU, OUT_TRACE, OUT_EPS, OUT_RESETS, OUT_UPDATED = range(5, 13)
OUT_PHI, OUT_VEL, OUT_TAUD, OUT_TAUDD, OUT_K1, OUT_K2, OUT_W1, OUT_W2 = range(13, 21)
OUT_IFF, OUT_VALID = 21, 22
OUT_THETA5, OUT_TV = 23, 24
OUT_P_COLUMNS = (OUT_J, OUT_D, OUT_TC, OUT_TU, OUT_TV)
"""The output column of each entry of p = (J, d, tau_c, tau_u, tau_v)."""
N_OUT = len(OUTPUT_COLUMNS)


class Config(NamedTuple):
    """Compiled-side configuration (built by :func:`make_config`, read-only by convention)."""

    f: FloatArray  # (N_F,)
    i: IntArray  # (N_I,)
    theta0: FloatArray  # (MAX_THETA,)
    p_min: FloatArray  # (MAX_PARAMS,)
    p_max: FloatArray  # (MAX_PARAMS,)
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
    p_hat: FloatArray  # (MAX_PARAMS,) p(theta_hat); tau_v 0 unless harmonic
    p_ctrl: FloatArray  # (MAX_PARAMS,) p_hat clipped to the bounds, for feedforward and control
    lo: FloatArray  # (MAX_THETA,) theta bounds of the last projection
    hi: FloatArray  # (MAX_THETA,)
    sf: FloatArray  # (N_SF,) float scalars
    si: IntArray  # (N_SI,) integer scalars
    # work space
    raw: FloatArray  # (N_COLS,) raw y and regressor row
    frow: FloatArray  # (MAX_THETA,) filtered regressor row
    g: FloatArray  # (MAX_THETA,)
    X: FloatArray  # (MAX_THETA, MAX_THETA)
    Xs: FloatArray  # (4, 4)
    eff_min: FloatArray  # (MAX_PARAMS,)
    eff_max: FloatArray  # (MAX_PARAMS,)
    p_corner: FloatArray  # (MAX_PARAMS,)
    th_corner: FloatArray  # (MAX_THETA,)
    active: IntArray  # (MAX_THETA,)
    target: FloatArray  # (MAX_THETA,)
    M: FloatArray  # (MAX_THETA, MAX_THETA)
    z: FloatArray  # (MAX_THETA,)


def rls_metric(form: RegressionForm, n_theta: int, current_scale_a: float) -> FloatArray:
    """The RLS covariance's metric S = diag(s): 1 but for theta's current entry (km/J, or
    km T^2/J in the paper's form), 1/current_scale^2.

    P0 = p0*S, Q = q*S, the reset's alpha*S and trace(S^-1 P) against trace_max (13)-(16) are
    then in theta's units with the current measured in units of the drive's current limit:
    the same tuning does the same whatever unit the current is logged in (km x10 and the
    current /10 give the same estimates)."""
    metric = np.ones(n_theta)
    metric[RegressionForm(form).current_column] = 1.0 / (current_scale_a * current_scale_a)
    return metric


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
    f[F_SHORT_BETA] = 1.0 / reset.short_window_updates
    f[F_ALPHA_MIN] = reset.alpha_min
    f[F_ALPHA_MAX] = reset.alpha_max
    f[F_MIN_SPEED] = gate.min_speed_rad_s
    f[F_I_SAT] = gate.saturation_current_a
    f[F_R] = kal.r_angle_rad2
    f[F_LAMBDA] = ctl.lambda_s_per_sqrt_kgm2
    f[F_ZETA] = ctl.zeta
    f[F_I_LIMIT] = ctl.current_limit_a
    f[F_DEADBAND] = ctl.sign_deadband_rad_s
    f[F_TRUST_STEP] = ctl.trust_rate_per_s * T
    f[F_DIVERGE] = kal.divergence_ratio * kal.divergence_ratio
    i = np.zeros(N_I, dtype=np.int64)
    i[I_FORM] = int(rls.form)
    i[I_OFFSET] = int(rls.offset_model)
    n_theta = theta_size(rls.form, rls.offset_model)
    metric = rls_metric(rls.form, n_theta, ctl.current_limit_a)
    f[F_METRIC : F_METRIC + n_theta] = metric
    if rls.p0_diag is None:
        f[F_P0_DIAG : F_P0_DIAG + n_theta] = rls.p0 * metric
    elif len(rls.p0_diag) == n_theta:
        f[F_P0_DIAG : F_P0_DIAG + n_theta] = rls.p0_diag
    else:
        msg = f"p0_diag has {len(rls.p0_diag)} entries, theta {n_theta}"
        raise OptionError(msg)
    n_p = rls.offset_model.n_params
    i[I_NTHETA] = n_theta
    i[I_NP] = n_p
    i[I_RESET_ON] = int(reset.enabled)
    i[I_WARMUP] = reset.warmup_updates
    i[I_HOLDOFF] = reset.holdoff_updates
    i[I_PROJ_ON] = int(bounds.enabled)
    i[I_FILTER_ON] = int(filt.enabled)
    i[I_DECIM] = filt.decimation
    i[I_GATE_ON] = int(gate.enabled)
    i[I_HELD] = int(rls.held_current)
    i[I_SIGN_DIFF] = int(rls.sign_from_difference)
    # at least 2: a row holds the currents of the two previous samples
    i[I_GATE_HOLDOFF] = max(2, math.ceil(gate.holdoff_s / T - 1e-9))
    i[I_GATE_RESTART] = int(gate.restart_filter)
    i[I_SIGN_CHECK] = int(gate.sign_check)
    i[I_COULOMB_STEP] = int(gate.coulomb_step)
    rows = np.array(bounds.as_rows(MAX_PARAMS))
    initial = rls.initial
    if bounds.enabled:
        # start inside the bounds, so that no estimate is ever outside them
        initial = PlantParams.from_array(
            np.clip(initial.as_array(n_p), rows[:n_p, 0], rows[:n_p, 1])
        )
    theta0 = np.full(MAX_THETA, np.nan)
    theta0[:n_theta] = theta_from_params(initial, axis, rls.form, rls.offset_model)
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
        q_s=np.array(kal.q_diag(axis.km_nm_per_a, ctl.current_limit_a), dtype=np.float64),
        p0_s=np.array(kal.p0_diag_si(axis.km_nm_per_a, ctl.current_limit_a), dtype=np.float64),
    )


def new_state(cfg: Config) -> State:
    """Initial state: theta0, P0 (p0*S or ``RlsOptions.p0_diag``), Kalman not yet started (set
    on the first valid sample)."""
    n = int(cfg.i[I_NTHETA])
    theta = cfg.theta0.copy()
    P = np.zeros((MAX_THETA, MAX_THETA))
    P[np.arange(n), np.arange(n)] = cfg.f[F_P0_DIAG : F_P0_DIAG + n]
    st = State(
        theta=theta,
        P=P,
        x=np.zeros(4),
        Ps=np.diag(cfg.p0_s).astype(np.float64),
        Ks=np.zeros(4),
        zf=np.zeros((N_COLS, cfg.sos.shape[0], 2)),
        p_hat=np.zeros(MAX_PARAMS),
        p_ctrl=np.zeros(MAX_PARAMS),
        lo=np.full(MAX_THETA, -np.inf),
        hi=np.full(MAX_THETA, np.inf),
        sf=np.zeros(N_SF),
        si=np.zeros(N_SI, dtype=np.int64),
        raw=np.zeros(N_COLS),
        frow=np.zeros(MAX_THETA),
        g=np.zeros(MAX_THETA),
        X=np.zeros((MAX_THETA, MAX_THETA)),
        Xs=np.zeros((4, 4)),
        eff_min=np.zeros(MAX_PARAMS),
        eff_max=np.zeros(MAX_PARAMS),
        p_corner=np.zeros(MAX_PARAMS),
        th_corner=np.zeros(MAX_THETA),
        active=np.zeros(MAX_THETA, dtype=np.int64),
        target=np.zeros(MAX_THETA),
        M=np.zeros((MAX_THETA, MAX_THETA)),
        z=np.zeros(MAX_THETA),
    )
    st.si[C_BOUNDS_CODE] = -1
    st.sf[S_V2_WEIGHT] = 1.0
    st.sf[S_QMIN] = math.inf
    _refresh(cfg.f, cfg.i, cfg.p_min, cfg.p_max, st.theta, st.p_hat, st.p_ctrl, st.sf, True, 0)
    return st


@jit
def _refresh(
    f: FloatArray,
    i: IntArray,
    p_min: FloatArray,
    p_max: FloatArray,
    theta: FloatArray,
    p_hat: FloatArray,
    p_ctrl: FloatArray,
    sf: FloatArray,
    restart: bool,
    si_updates: int,
) -> None:
    """p_hat from theta_hat, p_ctrl from p_hat, the gains and A, B of (32).

    p_ctrl, what the Kalman model, the gate's velocity, the feedforward and the control law
    use, is p_hat clipped to the bounds and, unless ``restart``, moved from its previous value
    towards it by at most F_TRUST_STEP * (|previous| + |target|) per update (a trust region:
    a transient of the RLS cannot rebuild the Kalman model from a wild estimate in one step,
    while a sustained change, such as a camera exchange, is followed within a few 1/rate).
    During the first ``warmup_updates`` updates (``ResetOptions``) after a start or a restart
    p_ctrl keeps its initial value: the RLS, from P0, has not yet the information to be
    trusted, and a controller on its early estimates can drive the filter away.
    Everything that depends only on the estimates is computed here, when they change, and not
    in every sample.
    """
    km = f[F_KM]
    p_from_theta_into(i[I_FORM], i[I_NP], km, f[F_T], theta, p_hat)
    step = f[F_TRUST_STEP]
    warmup = i[I_WARMUP]
    for j in range(i[I_NP]):
        v = p_hat[j]
        if not math.isfinite(v):
            v = p_max[j] if j == 0 else 0.5 * (p_min[j] + p_max[j])
        target = min(max(v, p_min[j]), p_max[j])
        if restart or not math.isfinite(step):
            p_ctrl[j] = target
        elif si_updates <= warmup:
            continue  # too few updates to trust the RLS: keep the initial model
        else:
            prev = p_ctrl[j]
            limit = step * (abs(prev) + abs(target))
            p_ctrl[j] = min(max(target, prev - limit), prev + limit)
    k1, k2, w1, w2, _, _ = controller_gains(p_ctrl[0], p_ctrl[1], km, f[F_LAMBDA], f[F_ZETA])
    sf[S_K1] = k1
    sf[S_K2] = k2
    sf[S_W1] = w1
    sf[S_W2] = w2
    a11, a12, b1 = model_entries(p_ctrl[0], p_ctrl[1], km, f[F_T])
    sf[S_A11] = a11
    sf[S_A12] = a12
    sf[S_B1] = b1
    # the sign deadband of the feedforward: at least the speed one sample of Coulomb friction
    # changes (tau_c*T/J), within which the sign of a discrete-time velocity estimate is not
    # known; a feedforward switching inside it makes the Kalman velocity chatter
    sf[S_COULOMB_STEP] = abs(p_ctrl[2]) * f[F_T] / p_ctrl[0]
    sf[S_DEADBAND] = max(f[F_DEADBAND], sf[S_COULOMB_STEP])


@jit
def _offset_fn(offset_model: int, phi: float) -> float:
    """g(phi) of the tau_u term: cos(phi) (COS, HARMONIC) or 1 (CONST)."""
    return 1.0 if offset_model == 1 else math.cos(phi)


@jit
def _offset_torque(offset_model: int, tau_u: float, tau_v: float, phi: float) -> float:
    """The position-dependent torque at phi: tau_u*g(phi), + tau_v*sin(phi) (HARMONIC).
    Scalars, not p's array: an array argument of a per-sample call is reference-counted."""
    tau = tau_u * _offset_fn(offset_model, phi)
    if offset_model == 2:
        tau += tau_v * math.sin(phi)
    return tau


@jit
def _build_row(
    f: FloatArray, i: IntArray, sf: FloatArray, raw: FloatArray, phi: float, sgn_v: float
) -> None:
    """Raw regression (y, row) of the configured form into raw[0], raw[1:]."""
    T = f[F_T]
    form = i[I_FORM]
    om = i[I_OFFSET]
    phi1 = sf[S_PHI1]
    phi2 = sf[S_PHI2]
    if form == 0:
        raw[0] = phi
        raw[1] = -phi1
        raw[2] = -phi2
        raw[3] = sf[S_I2]
        raw[4] = -sgn_v
        raw[5] = -_offset_fn(om, phi2)
        if om == 2:
            raw[6] = -math.sin(phi2)
    else:
        raw[0] = (phi - 2.0 * phi1 + phi2) / (T * T)
        if form == 1:
            raw[1] = -(phi1 - phi2) / T
            raw[2] = sf[S_I2]
            raw[4] = -_offset_fn(om, phi2)
            if om == 2:
                raw[5] = -math.sin(phi2)
        else:
            raw[1] = -(phi - phi2) / (2.0 * T)
            raw[2] = 0.5 * (sf[S_I1] + sf[S_I2]) if i[I_HELD] != 0 else sf[S_I1]
            raw[4] = -_offset_fn(om, phi1)
            if om == 2:
                raw[5] = -math.sin(phi1)
        raw[3] = -sgn_v


@jit
def _run(
    f: FloatArray,
    i: IntArray,
    p_min: FloatArray,
    p_max: FloatArray,
    sos: FloatArray,
    zi_unit: FloatArray,
    q_s: FloatArray,
    cfg_theta0: FloatArray,
    p0_s: FloatArray,
    theta: FloatArray,
    P: FloatArray,
    x: FloatArray,
    Ps: FloatArray,
    Ks: FloatArray,
    zf: FloatArray,
    p_hat: FloatArray,
    p_ctrl: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    sf: FloatArray,
    si: IntArray,
    raw: FloatArray,
    frow: FloatArray,
    g: FloatArray,
    X: FloatArray,
    Xs: FloatArray,
    eff_min: FloatArray,
    eff_max: FloatArray,
    p_corner: FloatArray,
    th_corner: FloatArray,
    active: IntArray,
    target: FloatArray,
    M: FloatArray,
    z: FloatArray,
    angle: FloatArray,
    current: FloatArray,
    out: FloatArray,
    k_start: int,
    k_stop: int,
    stride: int,
) -> None:
    """THE per-sample step, applied to samples k_start..k_stop-1 of ``angle`` and ``current``.

    The online object runs it on one sample, the replay on a whole log, the simulator on one
    sample per control period. Row r of ``out`` receives the outputs of sample k_start +
    r*stride, and its last row those of sample k_stop - 1.

    Its phases, in the order of the comments below: feedforward (24), divergence detector,
    Kalman predictor (33), regression row and input filter, gate and decimation, RLS (12)
    with covariance modification (13)-(14), reset detector and resetting (15)-(16),
    projection (17)-(23), estimates and gains, outputs. The rule it follows: what runs in
    every sample is written here or is a leaf function taking scalars or few arrays
    (kalman_predict_step and rls_update are inlined by numba); the calls made on an update or
    a restart only (_refresh, theta_bounds_from_p_bounds, project, _restart) are ordinary
    calls. Its own array arguments are reference-counted once per call, not per sample.

    It stays one function on purpose: split into phase functions that take the state arrays
    (numba 0.68, inline="always" as kalman.py does), the 1 M-sample replay of
    benchmarks/bench_replay.py took 0.95 s instead of 0.29 s (each inlined phase adds
    reference counting of its array arguments in every sample; 0.59 s with the outputs
    written here again), and as ordinary calls 0.69 s.
    """
    km = f[F_KM]
    T = f[F_T]
    n = i[I_NTHETA]
    om = i[I_OFFSET]
    last_row = out.shape[0] - 1
    for k in range(k_start, k_stop):
        phi = angle[k]
        cur = current[k]
        si[C_N_SAMPLES] += 1
        updated = False
        valid = math.isfinite(phi) and math.isfinite(cur)
        if valid and si[C_STARTED] == 0:
            x[0] = phi
            x[1] = 0.0
            x[2] = 0.0
            x[3] = 0.0
            si[C_STARTED] = 1
        # the prediction x_k that this sample's controller used
        phi_pred = x[0]
        v_hat = x[1]
        tau_d_pred = x[2]
        tau_dd_pred = x[3]
        # feedforward (24) from the estimates before this sample
        i_ff = (
            p_ctrl[2] * sgn_deadband(v_hat, sf[S_DEADBAND])
            + _offset_torque(om, p_ctrl[3], p_ctrl[4], phi_pred)
        ) / km
        if not valid:
            si[C_N_NONFINITE] += 1
            if si[C_STARTED] != 0:
                # pure prediction with the last valid input: R = inf removes the measurement
                kalman_predict_step(
                    x,
                    Ps,
                    x[0],
                    sf[S_UBAR],
                    sf[S_A11],
                    sf[S_A12],
                    sf[S_B1],
                    T,
                    q_s,
                    math.inf,
                    Ks,
                    Xs,
                )
            si[C_N_HIST] = 0
            si[C_FILTER_READY] = 0
            si[C_SINCE_BAD] = 0
        else:
            # divergence detector: the Kalman velocity against the difference velocity, whose
            # scale is the largest long-run mean square it has had (bias-corrected from the
            # first samples) plus the encoder step's velocity (q/T)^2, q the smallest change
            # seen so far
            if si[C_N_HIST] >= 2:
                step_phi = abs(phi - sf[S_PHI1])
                if 0.0 < step_phi < sf[S_QMIN]:
                    sf[S_QMIN] = step_phi
                v_diff = (phi - sf[S_PHI2]) / (2.0 * T)
                dev = v_hat - v_diff
                sf[S_DEV_SHORT] += 0.1 * (min(dev * dev, 1e300) - sf[S_DEV_SHORT])
                sf[S_V2_LONG] += f[F_RMS_BETA] * (v_diff * v_diff - sf[S_V2_LONG])
                sf[S_V2_WEIGHT] *= 1.0 - f[F_RMS_BETA]
                si[C_SINCE_RESTART] += 1
                q_rate = sf[S_QMIN] / T if math.isfinite(sf[S_QMIN]) else 0.0
                v2 = sf[S_V2_LONG] / (1.0 - sf[S_V2_WEIGHT])
                if si[C_SINCE_RESTART] > 100 and v2 > sf[S_V2_PEAK]:
                    sf[S_V2_PEAK] = v2  # the largest mean square speed so far: rests do not
                    # shrink the scale
                scale2 = sf[S_V2_PEAK] + q_rate * q_rate
                if (
                    si[C_SINCE_RESTART] > 100
                    and scale2 > 0.0
                    and sf[S_DEV_SHORT] > f[F_DIVERGE] * scale2
                ):
                    # the filter no longer follows the angle: restart it from the measured
                    # angle and difference velocity, and the RLS from theta0 with P0 (the
                    # estimate that drove it there is not to be trusted)
                    _restart(
                        f,
                        i,
                        p_min,
                        p_max,
                        cfg_theta0,
                        theta,
                        P,
                        x,
                        Ps,
                        p0_s,
                        p_hat,
                        p_ctrl,
                        sf,
                        si,
                        phi,
                    )
                    i_ff = (
                        p_ctrl[2] * sgn_deadband(x[1], sf[S_DEADBAND])
                        + _offset_torque(om, p_ctrl[3], p_ctrl[4], phi)
                    ) / km
                    v_hat = x[1]
            # Kalman predictor (33) with u_bar = I - I_ff (NOTES 6)
            u_bar = cur - i_ff
            sf[S_UBAR] = u_bar
            kalman_predict_step(
                x, Ps, phi, u_bar, sf[S_A11], sf[S_A12], sf[S_B1], T, q_s, f[F_R], Ks, Xs
            )
            if si[C_N_HIST] >= 2:
                # regression row, input filter
                if i[I_SIGN_DIFF] != 0:
                    dv = phi - sf[S_PHI2] if i[I_FORM] == 2 else sf[S_PHI1] - sf[S_PHI2]
                else:
                    dv = v_hat
                sgn_v = 1.0 if dv > 0.0 else (-1.0 if dv < 0.0 else 0.0)
                _build_row(f, i, sf, raw, phi, sgn_v)
                if i[I_FILTER_ON] != 0:
                    if si[C_FILTER_READY] == 0:
                        for c in range(n + 1):
                            sos_init(zf, c, zi_unit, raw[c])
                        si[C_FILTER_READY] = 1
                    zero: int = np.int64(0)  # type: ignore[assignment]  # not a literal
                    y_f = sos_step(zf, zero, sos, raw[0])
                    for c in range(n):
                        frow[c] = sos_step(zf, c + 1, sos, raw[c + 1])
                else:
                    y_f = raw[0]
                    for c in range(n):
                        frow[c] = raw[c + 1]
                # a row that overflowed (absurd but finite inputs) never reaches the RLS
                row_ok = math.isfinite(y_f)
                for c in range(n):
                    row_ok = row_ok and math.isfinite(frow[c])
                if not row_ok:
                    si[C_FILTER_READY] = 0
                    si[C_SINCE_BAD] = 0
                # gate: at rest or saturated (or, with the sign check, a row whose own
                # displacement contradicts sgn(v_hat)), and the filter's hold-off after such a
                # sample
                offer = row_ok
                if row_ok and i[I_GATE_ON] != 0:
                    bad = abs(v_hat) < f[F_MIN_SPEED] or abs(cur) >= f[F_I_SAT]
                    if i[I_COULOMB_STEP] != 0 and not bad:
                        # within one sample's Coulomb speed change the feedforward takes the
                        # friction as 0 (its deadband): v_hat is a prediction with a wrong
                        # input there, and friction alone can stop the axis within the row
                        bad = abs(v_hat) <= sf[S_COULOMB_STEP]
                    if i[I_SIGN_CHECK] != 0 and not bad:
                        disp = phi - sf[S_PHI2]
                        bad = disp * v_hat <= 0.0 and 2.0 * T * abs(v_hat) > sf[S_QMIN]
                    if i[I_GATE_RESTART] != 0 and (bad or si[C_SINCE_BAD] < 2):
                        # this row, or one of the two before it, holds a gated sample: the
                        # filter forgets it and starts again from zero on the next row
                        for c in range(n + 1):
                            for sec in range(zf.shape[1]):
                                zf[c, sec, 0] = 0.0
                                zf[c, sec, 1] = 0.0
                    if bad:
                        si[C_SINCE_BAD] = 0
                    else:
                        si[C_SINCE_BAD] += 1
                    offer = si[C_SINCE_BAD] > i[I_GATE_HOLDOFF]
                if not offer:
                    si[C_N_GATED] += 1
                else:
                    si[C_DECIM] += 1
                if offer and si[C_DECIM] >= i[I_DECIM]:
                    si[C_DECIM] = 0
                    updated = True
                    # RLS (12) and covariance modification (13)-(14)
                    eps = rls_update(theta, P, frow, y_f, n, g, X)
                    covariance_modification(
                        P, n, f[F_Q], f[F_TRACE_MAX], f[F_METRIC : F_METRIC + n]
                    )
                    si[C_N_UPDATES] += 1
                    si[C_SINCE_RESET] += 1
                    si[C_SINCE_START] += 1
                    e2 = eps * eps
                    # reset detector (short vs long mean of e^2) and resetting (15)-(16)
                    if si[C_N_UPDATES] == 1:
                        sf[S_SHORT_E2] = e2
                        sf[S_LONG_E2] = e2
                    sf[S_SHORT_E2] += f[F_SHORT_BETA] * (e2 - sf[S_SHORT_E2])
                    thr2 = f[F_K_SIGMA] * f[F_K_SIGMA] * sf[S_LONG_E2]
                    if (
                        i[I_RESET_ON] != 0
                        and si[C_N_UPDATES] > i[I_WARMUP]
                        and si[C_SINCE_RESET] > i[I_HOLDOFF]
                        and sf[S_SHORT_E2] > thr2
                    ):
                        alpha = f[F_ALPHA_MIN] * sf[S_SHORT_E2] / thr2
                        alpha = min(max(alpha, f[F_ALPHA_MIN]), f[F_ALPHA_MAX])
                        covariance_reset(P, n, alpha, f[F_METRIC : F_METRIC + n])
                        si[C_N_RESETS] += 1
                        si[C_SINCE_RESET] = 0
                        sf[S_SHORT_E2] = sf[S_LONG_E2]
                    sf[S_LONG_E2] += f[F_RMS_BETA] * (e2 - sf[S_LONG_E2])
                    sf[S_EPS] = eps
                    # projection (17)-(23), theta bounds recomputed when (22) changes the box
                    if i[I_PROJ_ON] != 0:
                        p_from_theta_into(i[I_FORM], i[I_NP], km, T, theta, p_hat)
                        code = _bounds_code(p_hat, p_min, p_max, i[I_NP])
                        if code != si[C_BOUNDS_CODE]:
                            si[C_BOUNDS_CODE] = theta_bounds_from_p_bounds(
                                i[I_FORM],
                                km,
                                T,
                                n,
                                p_hat,
                                p_min,
                                p_max,
                                lo,
                                hi,
                                eff_min,
                                eff_max,
                                p_corner,
                                th_corner,
                            )
                        if violates(theta, lo, hi, n):
                            project(theta, P, lo, hi, n, active, target, M, z)
                    # estimates and gains (37), (38), (40), (47)
                    _refresh(
                        f,
                        i,
                        p_min,
                        p_max,
                        theta,
                        p_hat,
                        p_ctrl,
                        sf,
                        np.bool_(False),  # type: ignore[arg-type]
                        si[C_SINCE_START],
                    )
            sf[S_PHI2] = sf[S_PHI1]
            sf[S_PHI1] = phi
            sf[S_I2] = sf[S_I1]
            sf[S_I1] = cur
            si[C_N_HIST] += 1
        # outputs
        rel = k - k_start
        if rel % stride == 0:
            r = rel // stride
        elif k == k_stop - 1:
            r = last_row
        else:
            continue
        out[r, OUT_PHI] = phi_pred
        out[r, OUT_VEL] = v_hat
        out[r, OUT_TAUD] = tau_d_pred
        out[r, OUT_TAUDD] = tau_dd_pred
        for c in range(MAX_THETA - 1):
            out[r, OUT_THETA + c] = theta[c]
        out[r, OUT_THETA5] = theta[MAX_THETA - 1]
        out[r, OUT_J] = p_hat[0]
        out[r, OUT_D] = p_hat[1]
        out[r, OUT_TC] = p_hat[2]
        out[r, OUT_TU] = p_hat[3]
        out[r, OUT_TV] = p_hat[4]
        out[r, OUT_TRACE] = trace(P, n, f[F_METRIC : F_METRIC + n])
        out[r, OUT_EPS] = sf[S_EPS] if updated else math.nan
        out[r, OUT_RESETS] = si[C_N_RESETS]
        out[r, OUT_UPDATED] = 1.0 if updated else 0.0
        out[r, OUT_K1] = sf[S_K1]
        out[r, OUT_K2] = sf[S_K2]
        out[r, OUT_W1] = sf[S_W1]
        out[r, OUT_W2] = sf[S_W2]
        out[r, OUT_IFF] = i_ff
        out[r, OUT_VALID] = 1.0 if valid else 0.0


@jit
def _restart(
    f: FloatArray,
    i: IntArray,
    p_min: FloatArray,
    p_max: FloatArray,
    theta0: FloatArray,
    theta: FloatArray,
    P: FloatArray,
    x: FloatArray,
    Ps: FloatArray,
    p0_s: FloatArray,
    p_hat: FloatArray,
    p_ctrl: FloatArray,
    sf: FloatArray,
    si: IntArray,
    phi: float,
) -> None:
    """Recovery from a divergence: Kalman state from the measured angle and the difference
    velocity (phi_k - phi_{k-2})/2T, P_s = P_s0; RLS back to theta0, P0; p_ctrl from theta0."""
    n = i[I_NTHETA]
    x[0] = phi
    x[1] = (phi - sf[S_PHI2]) / (2.0 * f[F_T])
    x[2] = 0.0
    x[3] = 0.0
    for r in range(4):
        for c in range(4):
            Ps[r, c] = p0_s[r] if r == c else 0.0
    for r in range(MAX_THETA):
        theta[r] = theta0[r]
        for c in range(MAX_THETA):
            P[r, c] = f[F_P0_DIAG + r] if (r == c and r < n) else 0.0
    sf[S_DEV_SHORT] = 0.0
    si[C_SINCE_RESTART] = 0
    si[C_SINCE_START] = 0
    si[C_N_DIVERGED] += 1
    si[C_SINCE_BAD] = 0
    si[C_SINCE_RESET] = 0
    si[C_BOUNDS_CODE] = -1
    # np.bool_/np.int64, not literals: _refresh compiles once, for the types of new_state's call
    fresh: bool = np.bool_(True)  # type: ignore[assignment]
    since: int = np.int64(0)  # type: ignore[assignment]
    _refresh(f, i, p_min, p_max, theta, p_hat, p_ctrl, sf, fresh, since)


@jit
def _bounds_code(p_hat: FloatArray, p_min: FloatArray, p_max: FloatArray, n_p: int) -> int:
    """Which of the n_p parameters (22) collapses, and to which limit, as a number in
    0..3^n_p - 1."""
    code = 0
    scale = 1
    for j in range(n_p):
        if p_hat[j] > p_max[j]:
            code += scale
        elif p_hat[j] < p_min[j]:
            code += 2 * scale
        scale *= 3
    return code


@jit
def _command(
    f: FloatArray,
    i: IntArray,
    sf: FloatArray,
    x: FloatArray,
    p_ctrl: FloatArray,
    ref: float,
    ref_next: float,
) -> float:
    """The core of :func:`command` on unpacked arrays."""
    return control_current(
        ref,
        ref_next,
        f[F_T],
        sf[S_K1],
        sf[S_K2],
        sf[S_W1],
        sf[S_W2],
        x[0],
        x[1],
        x[2],
        p_ctrl[2],
        p_ctrl[3],
        p_ctrl[4] if i[I_OFFSET] == 2 else 0.0,
        i[I_OFFSET] != 1,
        f[F_KM],
        sf[S_DEADBAND],
        f[F_I_LIMIT],
    )


def run(
    cfg: Config,
    st: State,
    angle: FloatArray,
    current: FloatArray,
    out: FloatArray,
    k_start: int,
    k_stop: int,
    stride: int = 1,
) -> None:
    """Run the pipeline step over samples k_start..k_stop-1 (see :func:`_run`).

    Parameters
    ----------
    cfg : Config
    st : State
        Updated in place.
    angle, current : (n,) float64
        Measured angle phi_k (rad) and motor current I_k (A).
    out : (n_rows, N_OUT) float64
        Output rows: estimates after each kept sample; the Kalman columns hold the prediction
        x_k that the controller of that sample used.
    k_start, k_stop, stride : int
        Sample range and the stride of kept rows (the last sample is always kept).
    """
    args = (*core_arrays(cfg, st), angle, current, out, k_start, k_stop, stride)
    _run(*args)  # type: ignore[arg-type]  # the packed arrays in _run's order


def core_arrays(cfg: Config, st: State) -> tuple[Any, ...]:
    """The leading arguments of :func:`_run`: the configuration arrays it reads, then the state."""
    return (
        cfg.f,
        cfg.i,
        cfg.p_min,
        cfg.p_max,
        cfg.sos,
        cfg.zi_unit,
        cfg.q_s,
        cfg.theta0,
        cfg.p0_s,
        *st,
    )


@jit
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
    return _command(cfg.f, cfg.i, st.sf, st.x, st.p_ctrl, ref, ref_next)
