"""The pipeline as a plain numpy per-sample loop: the baseline of the replay benchmark.

Same algorithm as camplat_ident.kernel, written with numpy matrix operations per sample
(np.outer, @, np.linalg.solve) instead of compiled scalar loops, and with the textbook forms of
(12), (18) and (33). tests/test_numpy_reference.py checks that both agree, so the benchmark
compares like with like.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident.estimation.kalman import discrete_model
from camplat_ident.estimation.prefilter import design_lowpass
from camplat_ident.model import (
    AxisConstants,
    PlantParams,
    RegressionForm,
    params_from_theta,
    theta_from_params,
)
from camplat_ident.options import EstimatorOptions

FloatArray = NDArray[np.float64]


def _theta_box(
    p_hat: FloatArray,
    p_min: FloatArray,
    p_max: FloatArray,
    axis: AxisConstants,
    form: RegressionForm,
) -> tuple[FloatArray, FloatArray]:
    lo_p = np.where(p_hat > p_max, p_max, p_min)
    hi_p = np.where(p_hat < p_min, p_min, p_max)
    corners = (
        np.array(
            [
                theta_from_params(
                    PlantParams.from_array(np.where([(c >> j) & 1 for j in range(4)], hi_p, lo_p)),
                    axis,
                    form,
                )
                for c in range(16)
            ]
        )
        if lo_p[0] > 0
        else None
    )
    assert corners is not None
    return corners.min(axis=0), corners.max(axis=0)


def numpy_replay(
    angle: FloatArray, current: FloatArray, axis: AxisConstants, options: EstimatorOptions
) -> FloatArray:
    """Replay; returns per sample (J_hat, d_hat, tau_c_hat, tau_u_hat, tau_d_hat)."""
    T, km = axis.sample_time_s, axis.km_nm_per_a
    o = options
    form, n = o.rls.form, o.rls.form.n_theta
    cos_offset = o.rls.offset_model == 0
    bounds = np.array(o.bounds.as_rows())
    p_min, p_max = bounds[:, 0], bounds[:, 1]
    init = o.rls.initial.as_array()
    if o.bounds.enabled:
        init = np.clip(init, p_min, p_max)
    theta = theta_from_params(PlantParams.from_array(init), axis, form)
    P = np.eye(n) * o.rls.p0
    sos, zi = design_lowpass(o.filter.order, o.filter.cutoff_hz, T)
    zf = np.zeros((n + 1, sos.shape[0], 2))
    q_s = np.diag(o.kalman.q_diag(km))
    Ps = np.diag(o.kalman.p0_diag_si(km))
    C = np.array([1.0, 0, 0, 0])
    x = np.zeros(4)
    hist: list[tuple[float, float]] = []
    filter_ready = False
    since_bad = 0
    decim = 0
    n_updates = 0
    since_reset = 0
    short = long = 0.0
    holdoff = math.ceil(o.gate.holdoff_s / T - 1e-9)
    started = False
    p_hat = params_from_theta(theta, axis, form)
    theta0 = theta.copy()
    pc = np.clip(p_hat, p_min, p_max)  # what the Kalman model and the control law use
    trust = o.control.trust_rate_per_s * T
    dev_short = v2_long = v2_peak = 0.0
    v2_weight = 1.0
    q_min = math.inf
    since_restart = since_start = 0
    beta = 1.0 / o.reset.rms_window_updates

    def follow(pc: FloatArray) -> FloatArray:
        """The trust region: pc keeps its initial value for warmup_updates updates after a
        (re)start, then moves towards the clipped estimate by a bounded step."""
        target = np.clip(p_hat, p_min, p_max)
        if since_start <= o.reset.warmup_updates:
            return pc
        limit = trust * (np.abs(pc) + np.abs(target))
        return np.clip(target, pc - limit, pc + limit)

    out = np.empty((angle.size, 5))
    for k in range(angle.size):
        phi, cur = angle[k], current[k]
        if not started:
            x = np.array([phi, 0.0, 0.0, 0.0])
            started = True
        tau_d_prior = x[2]
        if len(hist) >= 2:
            step_phi = abs(phi - hist[-1][0])
            if 0.0 < step_phi < q_min:
                q_min = step_phi
            v_diff = (phi - hist[-2][0]) / (2 * T)
            dev_short += 0.1 * ((x[1] - v_diff) ** 2 - dev_short)
            v2_long += beta * (v_diff**2 - v2_long)
            v2_weight *= 1.0 - beta
            since_restart += 1
            if since_restart > 100:
                v2_peak = max(v2_peak, v2_long / (1.0 - v2_weight))
            scale2 = v2_peak + ((q_min / T) ** 2 if math.isfinite(q_min) else 0.0)
            if (
                since_restart > 100
                and scale2 > 0
                and (dev_short > o.kalman.divergence_ratio**2 * scale2)
            ):
                x = np.array([phi, v_diff, 0.0, 0.0])
                Ps = np.diag(o.kalman.p0_diag_si(km))
                theta, P = theta0.copy(), np.eye(n) * o.rls.p0
                p_hat = params_from_theta(theta, axis, form)
                pc = np.clip(p_hat, p_min, p_max)
                dev_short = 0.0
                since_bad = since_reset = since_restart = since_start = 0
        v_hat = x[1]
        db = max(o.control.sign_deadband_rad_s, abs(pc[2]) * T / pc[0])
        s_ff = 1.0 if v_hat > db else (-1.0 if v_hat < -db else 0.0)
        i_ff = (pc[2] * s_ff + pc[3] * (math.cos(x[0]) if cos_offset else 1.0)) / km
        A, B, _ = discrete_model(pc[0], pc[1], km, T)
        K = A @ Ps @ C / (C @ Ps @ C + o.kalman.r_angle_rad2)
        x = (A - np.outer(K, C)) @ x + B * (cur - i_ff) + K * phi
        Ps = (A - np.outer(K, C)) @ Ps @ A.T + q_s
        Ps = 0.5 * (Ps + Ps.T)
        if len(hist) >= 2:
            (phi1, i1), (phi2, i2) = hist[-1], hist[-2]
            sgn = float(np.sign(v_hat))
            g1 = math.cos(phi1) if cos_offset else 1.0
            g2 = math.cos(phi2) if cos_offset else 1.0
            if form is RegressionForm.PAPER:
                raw = np.array([phi, -phi1, -phi2, i2, -sgn, -g2])
            elif form is RegressionForm.REDUCED:
                raw = np.array([(phi - 2 * phi1 + phi2) / T**2, -(phi1 - phi2) / T, i2, -sgn, -g2])
            else:
                i_c = 0.5 * (i1 + i2) if o.rls.held_current else i1
                raw = np.array(
                    [(phi - 2 * phi1 + phi2) / T**2, -(phi - phi2) / (2 * T), i_c, -sgn, -g1]
                )
            if not filter_ready:
                zf = zi[None, :, :] * raw[:, None, None]
                filter_ready = True
            v = raw.copy()
            for s in range(sos.shape[0]):
                b0, b1, b2, _, a1, a2 = sos[s]
                y = b0 * v + zf[:, s, 0]
                zf[:, s, 0] = b1 * v - a1 * y + zf[:, s, 1]
                zf[:, s, 1] = b2 * v - a2 * y
                v = y
            bad = abs(v_hat) < o.gate.min_speed_rad_s or abs(cur) >= o.gate.saturation_current_a
            since_bad = 0 if bad else since_bad + 1
            if since_bad > holdoff:
                decim += 1
                if decim >= o.filter.decimation:
                    decim = 0
                    row, yf = v[1:], v[0]
                    g = P @ row
                    s_ = 1.0 + row @ g
                    eps = yf - row @ theta
                    theta = theta + g / s_ * eps
                    P = P - np.outer(g, g) / s_
                    P = 0.5 * (P + P.T)
                    if np.trace(P) < o.rls.trace_max:
                        P = P + o.rls.q * np.eye(n)
                    n_updates += 1
                    since_reset += 1
                    since_start += 1
                    if n_updates == 1:
                        short = long = eps**2
                    short += (eps**2 - short) / o.reset.short_window_updates
                    thr2 = o.reset.k_sigma**2 * long
                    if (
                        o.reset.enabled
                        and n_updates > o.reset.warmup_updates
                        and since_reset > o.reset.holdoff_updates
                        and short > thr2
                    ):
                        alpha = np.clip(
                            o.reset.alpha_min * short / thr2, o.reset.alpha_min, o.reset.alpha_max
                        )
                        P = alpha * np.eye(n)
                        since_reset = 0
                        short = long
                    long += (eps**2 - long) / o.reset.rms_window_updates
                    p_hat = params_from_theta(theta, axis, form)
                    lo, hi = _theta_box(p_hat, p_min, p_max, axis, form)
                    S: list[int] = []
                    for _ in range(n):
                        new = [
                            i
                            for i in range(n)
                            if (theta[i] > hi[i] or theta[i] < lo[i]) and i not in S
                        ]
                        if not new:
                            break
                        S += new
                        target = np.clip(theta[S], lo[S], hi[S])
                        z = np.linalg.solve(P[np.ix_(S, S)], target - theta[S])
                        theta = theta + P[:, S] @ z
                        theta[S] = target
                    p_hat = params_from_theta(theta, axis, form)
                    pc = follow(pc)
        hist.append((phi, cur))
        if len(hist) > 2:
            hist.pop(0)
        out[k, :4] = p_hat
        out[k, 4] = tau_d_prior
    return out
