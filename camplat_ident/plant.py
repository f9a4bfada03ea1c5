"""Continuous-time plant (5) with stiction, integrated finer than the log rate.

Between substeps the current and the position-dependent torques are held, and the linear
velocity dynamics J*v' = F - d*v are integrated exactly (exponential solution), so the
discretisation error is that of holding cos(phi) over one substep. Coulomb friction follows
Karnopp's model (NOTES 9): at rest the axis stays stuck while the driving torque is within
+-tau_c, and a velocity zero crossing inside a substep stops the axis at the crossing.

An optional bearing torque ripple tau_r*sin(n_r*phi) (unmodelled by the estimator, as in the
paper's Fig. 3c) adds to the disturbance.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit

FloatArray = NDArray[np.float64]


@jit
def _advance_free(v0: float, F: float, J: float, d: float, h: float) -> tuple[float, float]:
    """Exact (dphi, v) after time h of J*v' = F - d*v from v0."""
    if d * h / J < 1e-9:
        a = F / J
        return v0 * h + 0.5 * a * h * h, v0 + a * h
    lam = d / J
    v_inf = F / d
    e = math.exp(-lam * h)
    return v_inf * h + (v0 - v_inf) * (1.0 - e) / lam, v_inf + (v0 - v_inf) * e


@jit
def _time_to_stop(v0: float, F: float, J: float, d: float, h: float) -> float:
    """Time at which v reaches 0 under J*v' = F - d*v (F opposes v0), or h if not within h."""
    if d * h / J < 1e-9:
        if F == 0.0:
            return h
        t = -v0 * J / F
        return t if 0.0 <= t <= h else h
    v_inf = F / d
    ratio = -v_inf / (v0 - v_inf)
    if not 0.0 < ratio < 1.0:
        return h
    t = -math.log(ratio) * J / d
    return t if t <= h else h


@jit
def plant_step(
    phi: float,
    v: float,
    torque_nm: float,
    J: float,
    d: float,
    tau_c: float,
    tau_u: float,
    tau_v: float,
    offset_cos: bool,
    ripple_nm: float,
    ripple_per_rad: float,
    h: float,
) -> tuple[float, float, float]:
    """Advance the plant by h seconds with motor torque km*I = ``torque_nm`` held.

    Returns
    -------
    (phi, v, tau_dist)
        New angle (rad), velocity (rad/s) and the disturbance torque (N m) acting at the start
        of the step: friction + offset + ripple, with the sign in which (5) subtracts it.
    """
    g = math.cos(phi) if offset_cos else 1.0
    tau_off = tau_u * g
    if tau_v != 0.0:  # the harmonic offset model's sin(phi) term (5)
        tau_off += tau_v * math.sin(phi)
    tau_pos = tau_off + ripple_nm * math.sin(ripple_per_rad * phi)
    drive = torque_nm - tau_pos
    if v == 0.0:
        if abs(drive) <= tau_c:
            return phi, 0.0, drive + tau_pos
        s = 1.0 if drive > 0.0 else -1.0
    else:
        s = 1.0 if v > 0.0 else -1.0
    F = drive - tau_c * s
    t_stop = h
    if v != 0.0 and F * s < 0.0:
        t_stop = _time_to_stop(v, F, J, d, h)
    dphi, v_new = _advance_free(v, F, J, d, t_stop)
    tau_dist = tau_c * s + tau_pos
    if t_stop < h:
        # stopped inside the step: stuck (Karnopp) unless the drive breaks it loose again
        v_new = 0.0
        if abs(drive) > tau_c:
            s2 = 1.0 if drive > 0.0 else -1.0
            dphi2, v_new = _advance_free(0.0, drive - tau_c * s2, J, d, h - t_stop)
            dphi += dphi2
    elif v != 0.0 and v_new * s < 0.0:
        v_new = 0.0
    return phi + dphi, v_new, tau_dist
