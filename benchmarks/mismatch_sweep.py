"""Independent test data with torque the identification model lacks: the mismatch family.

    .venv/bin/python -m benchmarks.mismatch_sweep --out DIR [--n 40] [--first-seed 0]
        [--reference TABLE.csv]

Like ``benchmarks/axis_sweep.py`` (whose plant, controller, sensors, stamps and MCAP writer
this module reuses, and whose docstring states the base physics and the log conventions), this
module shares no code with ``camplat_ident`` and does not import it. Each case is an ordinary
axis drawn by ``axis_sweep.draw_case`` (sizes, rates, encoders, noise, profiles, jitter) plus
ONE OR MORE of the effects below, which the model

    J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - offset(phi)

does not have. The plant becomes (motor angle phi, speed v; rotary rad, linear m)::

    J1*phi_dd = km*i_applied - d*v - F(v, phi) - offset(phi) - R*sin(n_r*phi + psi_r)
                - ripple*sin(ripple_per_rad*phi) + k*(phi2 - phi) + c*(v2 - v)
    F(v, phi) = sgn(v) * tau_dir * (1 + a*sin(n_c*phi + psi_c)) * (1 + r_s*exp(-(v/v_s)^2))
    tau_dir   = tau_c*(1 + delta) for v > 0, tau_c*(1 - delta) for v < 0

Effects (each off unless drawn; sizes relative to the base axis' tau_c and speeds):

low_order_ripple
    a position-dependent torque R*sin(n_r*phi + psi_r), R = 5-60 % of tau_c, n_r = 1-12
    cycles per turn (rotary, an integer), random phase psi_r. Linear axes: a period of 0.25-10
    times the motion's span (log-uniform), so that the span covers 0.1-4 periods. The motion's
    span (2 ref_amplitude) often covers LESS than one period.
coulomb_modulation
    position-dependent Coulomb friction tau_c*(1 + a*sin(n_c*phi + psi_c)), a = 0.05-0.3, n_c
    1-12 cycles per turn (linear: as the ripple's period).
stribeck
    static friction decaying with speed: the Coulomb level is multiplied by 1 + r_s*exp(-(v/
    v_s)^2), r_s = (tau_s - tau_c)/tau_c = 0.1-0.5, Stribeck speed v_s = 2-30 % of the axis'
    typical speed (log-uniform). With Karnopp stiction the breakaway level is tau_s.
asymmetric_coulomb
    tau_c+ = tau_c*(1 + delta) (moving positive), tau_c- = tau_c*(1 - delta), |delta| =
    0.05-0.3, random sign. While moving, this is the symmetric tau_c plus a constant torque
    delta*tau_c.
current_offset
    the logged current is the true current plus a constant offset of 0.3-2 % of the current
    limit, random sign (the plant sees the true current).
current_lag
    the plant sees the command of the previous sample: i_applied over [t_k, t_k+1) is the
    command computed at t_(k-1) (zero before the first); the log holds the command of sample k.
compliant_coupling
    the motor (inertia J1, encoder, km, friction, ripples) drives a load (inertia J2, the
    unbalance offset(phi2)) through a spring-damper k, c: J2*phi2_dd = -k*(phi2 - phi) - c*(v2 -
    v) - offset(phi2). J2 = 20-80 % of J = J1 + J2; the resonance w_r = sqrt(k/J_red), J_red =
    J1*J2/J, is 3-10 times the loop's bandwidth w_c, damping ratio c/(2*sqrt(k*J_red)) = 0.02-
    0.2. Such a case has no Karnopp stiction (speed-sign Coulomb friction on the motor). A
    draw on which the loop rings (``rings``) has its resonance raised in 25 % steps until it
    does not (the loop's lag can make a 3-10x resonance ring).

The truth of each model parameter (``MismatchCase.truth()``) is the PHYSICAL parameter; a
tool is expected to get it right or to widen or withhold its bounds:

* J: the base J; with a compliant coupling J = J1 + J2 (the rigid-body inertia).
* d: the base viscous coefficient under every effect.
* tau_c: the kinetic level at high speed, averaged over a turn (a linear axis: over the
  modulation's period) and over both directions: tau_c under Stribeck (not tau_s), with
  position-dependent Coulomb friction (not its value on the span travelled), with asymmetric
  Coulomb friction (tau_c+ + tau_c-)/2.
* tau_u, tau_v: the physical unbalance, i.e. the cos(phi) and sin(phi) Fourier coefficients
  over a turn of all torques that depend on the angle alone. So a ripple of ONE cycle per turn,
  R*sin(phi + psi_r) = R*sin(psi_r)*cos(phi) + R*cos(psi_r)*sin(phi), is part of the unbalance
  (no log can tell it apart): tau_u += R*sin(psi_r), tau_v += R*cos(psi_r); ripples of 2 or
  more cycles per turn are not. The asymmetric friction's constant delta*tau_c and the current
  offset's km*offset are NOT folded into tau_u (on a linear axis, where the offset model is a
  constant, the moving data cannot tell them from tau_u: a tool must widen or withhold).
  ``effects()`` reports these equivalent constants.
* km: given to the analyser (``analyser_args``), not estimated.

Seeds: a case's seed s draws its base axis from ``axis_sweep.draw_case(BASE_SEED_OFFSET + s)``
(new axes, not the sweep's) and its effects from the Generator seeded by (s, 200). Seeds 0-39
are the TUNING block; seeds 1000-1099 (100 axes, the same distribution) are the HELD-OUT block,
which the estimator's author must not tune on, nor look at case by case.

Logs follow axis_sweep's conventions (topic, stamps, jitter, drops, latency, CDR) with the
base case's seed and epoch; the angle is the motor's (phi, not phi2).

Reference tables (time_s, angle) work as in axis_sweep (whose docstring states the rule): the
base case becomes ``axis_sweep.with_reference``'s (the table's duration, at rest on its first
angle) and the table, interpolated at the sample instants, replaces the profile; the effects
are drawn and applied as without a table. ``with_reference``, ``simulate(case,
reference=...)``, ``simulate_with_reference``, ``write_mcap(..., reference=...)`` and
``generate(..., reference=...)`` mirror axis_sweep's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

from benchmarks import axis_sweep as sw
from benchmarks.axis_sweep import AxisCase, FloatArray, Table, Trig

EFFECTS: tuple[str, ...] = (
    "low_order_ripple",
    "coulomb_modulation",
    "stribeck",
    "asymmetric_coulomb",
    "current_offset",
    "current_lag",
    "compliant_coupling",
)
EFFECT_WEIGHTS: tuple[float, ...] = (2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
"""Relative odds of each effect being drawn (the low-order ripple twice as often)."""
BASE_SEED_OFFSET = 200_000
"""Base axis of case s: axis_sweep.draw_case(BASE_SEED_OFFSET + s)."""
TUNING_SEEDS = range(40)
HELD_OUT_SEEDS = range(1000, 1100)


# --------------------------------------------------------------------------------------------
# The case
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MismatchCase:
    """A base axis (``axis_sweep.AxisCase``) plus the effects the model lacks.

    Spatial frequencies ``*_per_rad`` are rad of phase per rad (cycles per turn) on a rotary
    axis, rad per m on a linear one. An effect is off at its default (zero amplitude,
    ``load_share`` 0, ``current_lag`` False).
    """

    seed: int
    base: AxisCase
    ripple_lo: float = 0.0
    ripple_lo_per_rad: float = 0.0
    ripple_lo_phase: float = 0.0
    coulomb_mod: float = 0.0
    coulomb_mod_per_rad: float = 0.0
    coulomb_mod_phase: float = 0.0
    stribeck_ratio: float = 0.0
    stribeck_speed: float = 0.0
    coulomb_asym: float = 0.0
    current_offset_a: float = 0.0
    current_lag: bool = False
    load_share: float = 0.0
    coupling_w_rad_s: float = 0.0
    coupling_zeta: float = 0.0
    notes: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not 0.0 <= self.load_share < 1.0:
            raise ValueError("load_share must be in [0, 1)")
        if self.load_share > 0.0 and self.coupling_w_rad_s <= 0.0:
            raise ValueError("a compliant coupling needs coupling_w_rad_s > 0")
        if self.stribeck_ratio > 0.0 and self.stribeck_speed <= 0.0:
            raise ValueError("Stribeck friction needs stribeck_speed > 0")
        if abs(self.coulomb_asym) >= 1.0 or abs(self.coulomb_mod) >= 1.0:
            raise ValueError("|coulomb_asym| and |coulomb_mod| must be < 1")

    @property
    def rotary(self) -> bool:
        return self.base.kind == "rotary"

    @property
    def two_mass(self) -> bool:
        return self.load_share > 0.0

    @property
    def span(self) -> float:
        """The motion's designed span (rad or m): twice the reference amplitude."""
        return 2.0 * self.base.ref_amplitude

    @property
    def coupling(self) -> tuple[float, float, float, float]:
        """(J1, J2, k, c) of the compliant coupling: motor and load inertia, spring, damper."""
        J = self.base.J
        j2 = self.load_share * J
        j1 = J - j2
        j_red = j1 * j2 / J
        k = self.coupling_w_rad_s**2 * j_red
        c = 2.0 * self.coupling_zeta * math.sqrt(k * j_red)
        return j1, j2, k, c

    def effects(self) -> dict[str, dict[str, float]]:
        """The effects this case has, each with its sizes (relative ones where they help)."""
        b = self.base
        out: dict[str, dict[str, float]] = {}
        tc = b.tau_c if b.tau_c > 0 else 1.0

        def spatial(per_rad: float) -> dict[str, float]:
            period = 2.0 * math.pi / per_rad
            info = {"period": period, "periods_in_span": self.span / period}
            if self.rotary:
                info["cycles_per_turn"] = per_rad
            return info

        if self.ripple_lo:
            out["low_order_ripple"] = {
                "amplitude": self.ripple_lo,
                "rel_tau_c": self.ripple_lo / tc,
                "phase": self.ripple_lo_phase,
                **spatial(self.ripple_lo_per_rad),
            }
        if self.coulomb_mod:
            out["coulomb_modulation"] = {
                "a": self.coulomb_mod,
                "phase": self.coulomb_mod_phase,
                **spatial(self.coulomb_mod_per_rad),
            }
        if self.stribeck_ratio:
            out["stribeck"] = {
                "tau_s": b.tau_c * (1.0 + self.stribeck_ratio),
                "rel_excess": self.stribeck_ratio,
                "v_s": self.stribeck_speed,
                "v_s_rel_typical_speed": self.stribeck_speed / b.typical_speed,
            }
        if self.coulomb_asym:
            out["asymmetric_coulomb"] = {
                "tau_c_plus": b.tau_c * (1.0 + self.coulomb_asym),
                "tau_c_minus": b.tau_c * (1.0 - self.coulomb_asym),
                "delta": self.coulomb_asym,
                "equivalent_constant_torque": self.coulomb_asym * b.tau_c,
            }
        if self.current_offset_a:
            out["current_offset"] = {
                "offset_a": self.current_offset_a,
                "rel_current_limit": self.current_offset_a / b.current_limit_a,
                "equivalent_constant_torque": -b.km * self.current_offset_a,
            }
        if self.current_lag:
            out["current_lag"] = {"samples": 1.0}
        if self.two_mass:
            j1, j2, k, c = self.coupling
            out["compliant_coupling"] = {
                "J1": j1,
                "J2": j2,
                "k": k,
                "c": c,
                "load_share": self.load_share,
                "w_r_rad_s": self.coupling_w_rad_s,
                "w_r_over_bandwidth": self.coupling_w_rad_s / b.ctrl_bandwidth_rad_s,
                "zeta": self.coupling_zeta,
            }
        return out

    def truth(self) -> dict[str, float]:
        """The physical parameters (module docstring): the base truth, with a one-cycle-per-turn
        ripple's cos/sin components in tau_u/tau_v."""
        out = self.base.truth()
        if self.rotary and self.ripple_lo and round(self.ripple_lo_per_rad) == 1:
            out["tau_u"] += self.ripple_lo * math.sin(self.ripple_lo_phase)
            out["tau_v"] += self.ripple_lo * math.cos(self.ripple_lo_phase)
        return out

    def analyser_args(self) -> list[str]:
        """Command-line options the analyser is given (km; the base's offset model)."""
        args = self.base.analyser_args()
        if self.base.offset_model == "harmonic":
            args += ["--offset-model", "harmonic"]
        return args

    def describe(self) -> str:
        """One line: the base axis and the effects with their main sizes."""
        b = self.base
        parts = []
        for name, e in self.effects().items():
            if "rel_tau_c" in e:
                parts.append(f"{name}({100 * e['rel_tau_c']:.0f}%, {e['periods_in_span']:.2f}p)")
            elif "a" in e:
                parts.append(f"{name}({100 * e['a']:.0f}%, {e['periods_in_span']:.2f}p)")
            elif "rel_excess" in e:
                parts.append(f"{name}(+{100 * e['rel_excess']:.0f}%)")
            elif "delta" in e:
                parts.append(f"{name}({100 * e['delta']:+.0f}%)")
            elif "rel_current_limit" in e:
                parts.append(f"{name}({100 * e['rel_current_limit']:+.2f}%)")
            elif "w_r_over_bandwidth" in e:
                parts.append(f"{name}({e['w_r_over_bandwidth']:.1f}x)")
            else:
                parts.append(name)
        return (
            f"{b.kind} {b.profile} {b.offset_model} {b.rate_hz:g}Hz {b.duration_s:g}s "
            + " ".join(parts)
        )

    def to_json(self) -> dict[str, Any]:
        """Base case, effect fields, effects, truth and analyser options as JSON values."""
        out: dict[str, Any] = {
            "seed": self.seed,
            "base": self.base.to_json(),
            **{
                f.name: getattr(self, f.name)
                for f in dataclasses.fields(self)
                if f.name not in ("seed", "base")
            },
        }
        out["effects"] = self.effects()
        out["truth"] = self.truth()
        out["analyser_args"] = self.analyser_args()
        return out


# --------------------------------------------------------------------------------------------
# Drawing random cases
# --------------------------------------------------------------------------------------------


def _spatial_frequency(case: AxisCase, rng: np.random.Generator) -> float:
    """Rotary: an integer 1-12 cycles per turn; linear: a period of 0.25-10 spans (rad/m)."""
    if case.kind == "rotary":
        return float(rng.integers(1, 13))
    period = 2.0 * case.ref_amplitude * sw._log_uniform(rng, 0.25, 10.0)
    return 2.0 * math.pi / period


def add_effects(seed: int, base: AxisCase, names: tuple[str, ...]) -> MismatchCase:
    """The base axis with the named effects at random sizes (Generator (seed, 201))."""
    rng = np.random.default_rng((seed, 201))
    kw: dict[str, Any] = {}
    for name in names:
        if name == "low_order_ripple":
            kw["ripple_lo"] = base.tau_c * float(rng.uniform(0.05, 0.6))
            kw["ripple_lo_per_rad"] = _spatial_frequency(base, rng)
            kw["ripple_lo_phase"] = float(rng.uniform(-math.pi, math.pi))
        elif name == "coulomb_modulation":
            kw["coulomb_mod"] = float(rng.uniform(0.05, 0.3))
            kw["coulomb_mod_per_rad"] = _spatial_frequency(base, rng)
            kw["coulomb_mod_phase"] = float(rng.uniform(-math.pi, math.pi))
        elif name == "stribeck":
            kw["stribeck_ratio"] = float(rng.uniform(0.1, 0.5))
            kw["stribeck_speed"] = base.typical_speed * sw._log_uniform(rng, 0.02, 0.3)
        elif name == "asymmetric_coulomb":
            kw["coulomb_asym"] = float(rng.uniform(0.05, 0.3)) * float(rng.choice([-1.0, 1.0]))
        elif name == "current_offset":
            sign = float(rng.choice([-1.0, 1.0]))
            kw["current_offset_a"] = sign * float(rng.uniform(0.003, 0.02)) * base.current_limit_a
        elif name == "current_lag":
            kw["current_lag"] = True
        elif name == "compliant_coupling":
            kw["load_share"] = float(rng.uniform(0.2, 0.8))
            kw["coupling_w_rad_s"] = base.ctrl_bandwidth_rad_s * float(rng.uniform(3.0, 10.0))
            kw["coupling_zeta"] = float(rng.uniform(0.02, 0.2))
        else:
            raise ValueError(f"unknown effect {name!r}; known: {EFFECTS}")
    if "compliant_coupling" in names:
        base = dataclasses.replace(base, stiction=False)
    return MismatchCase(seed=seed, base=base, **kw)


def draw_case(seed: int) -> MismatchCase:
    """A random base axis plus 1-3 distinct effects (1: 50 %, 2: 30 %, 3: 20 %).

    The base axis is ``axis_sweep.draw_case(BASE_SEED_OFFSET + seed)``; which effects, from the
    Generator (seed, 200) with the odds EFFECT_WEIGHTS; their sizes as in ``add_effects``.
    """
    rng = np.random.default_rng((seed, 200))
    base = sw.draw_case(BASE_SEED_OFFSET + seed)
    n_effects = int(rng.choice([1, 2, 3], p=[0.5, 0.3, 0.2]))
    p = np.array(EFFECT_WEIGHTS) / sum(EFFECT_WEIGHTS)
    picked = rng.choice(len(EFFECTS), size=n_effects, replace=False, p=p)
    names = tuple(EFFECTS[i] for i in sorted(picked))
    case = add_effects(seed, base, names)
    for _ in range(20):
        if not (case.two_mass and rings(case)):
            break
        case = dataclasses.replace(
            case,
            coupling_w_rad_s=case.coupling_w_rad_s * 1.25,
            coupling_zeta=min(case.coupling_zeta * 1.25, 0.2),
        )
    return case


def rings(case: MismatchCase, duration_s: float = 4.0) -> bool:
    """Whether the loop rings on the compliant coupling: over the first seconds, the rms of
    the command's sample-to-sample change is more than twice the rigid axis' (load_share 0).

    Such draws (mostly with a current lag) are not logs one would identify from; draw_case
    raises their resonance (and damping) by 25 % steps until the loop is quiet.
    """
    short = dataclasses.replace(
        case, base=dataclasses.replace(case.base, duration_s=min(duration_s, case.base.duration_s))
    )
    coupled = np.diff(simulate(short)["command_a"])
    rigid = np.diff(simulate(dataclasses.replace(short, load_share=0.0))["command_a"])
    return bool(np.sqrt(np.mean(coupled**2)) > 2.0 * np.sqrt(np.mean(rigid**2)))


def low_order_ripple_case(seed: int) -> MismatchCase:
    """One configuration: a ~30 s random-steps rotary axis with a strong low-order ripple.

    A rotary "cos" axis of the sweep's distribution (the first draw_case from base seed
    BASE_SEED_OFFSET + 100_000 + 1000*(seed % 100) on that is one), profile random_steps,
    30 s; ripple 30-50 % of tau_c at 1-3 cycles per turn, random phase, and a reference
    amplitude of at most 0.4 ripple periods, so that the span (2 amplitudes) covers less than
    one period. No other effect: the log has one set of parameters throughout, and a tool must
    not split it at a "parameter change".
    """
    rng = np.random.default_rng((seed, 300))
    base_seed = BASE_SEED_OFFSET + 100_000 + 1000 * (seed % 100)
    base = sw.draw_case(base_seed)
    while base.offset_model != "cos":
        base_seed += 1
        base = sw.draw_case(base_seed)
    n = float(rng.integers(1, 4))
    period = 2.0 * math.pi / n
    amplitude = min(base.ref_amplitude, 0.4 * period)
    base = dataclasses.replace(
        base, profile="random_steps", duration_s=30.0, ref_amplitude=amplitude
    )
    return MismatchCase(
        seed=seed,
        base=base,
        ripple_lo=base.tau_c * float(rng.uniform(0.3, 0.5)),
        ripple_lo_per_rad=n,
        ripple_lo_phase=float(rng.uniform(-math.pi, math.pi)),
    )


# --------------------------------------------------------------------------------------------
# The compiled plant and loop
# --------------------------------------------------------------------------------------------

# effect parameter vector layout
(
    _ERA,  # low-order ripple amplitude R
    _ERK,  # its spatial frequency n_r
    _ERP,  # its phase psi_r
    _ECA,  # Coulomb modulation a
    _ECK,  # its spatial frequency n_c
    _ECP,  # its phase psi_c
    _ESR,  # Stribeck excess r_s = (tau_s - tau_c)/tau_c
    _ESV,  # Stribeck speed v_s
    _EAS,  # asymmetry delta
    _EIJ1,  # 1/J1 (two-mass)
    _EIJ2,  # 1/J2 (two-mass)
    _EK,  # spring k
    _EC,  # damper c
) = range(13)
_N_EP = 13


@njit(cache=True, error_model="numpy")
def _extra(x: float, ep: FloatArray) -> float:
    """The low-order ripple R*sin(n_r*x + psi_r) at angle x (N m or N); 0 when R == 0."""
    if ep[_ERA] == 0.0:
        return 0.0
    return float(ep[_ERA] * math.sin(ep[_ERK] * x + ep[_ERP]))


@njit(cache=True, error_model="numpy")
def _level(s: float, v: float, x: float, tau_c: float, ep: FloatArray) -> float:
    """Friction magnitude for motion in direction s at speed v and angle x (N m or N).

    tau_dir(s)*(1 + a*sin(n_c*x + psi_c))*(1 + r_s*exp(-(v/v_s)^2)); with every effect off
    this is exactly tau_c.
    """
    lvl = tau_c * (1.0 + ep[_EAS] * s)
    if ep[_ECA] != 0.0:
        lvl *= 1.0 + ep[_ECA] * math.sin(ep[_ECK] * x + ep[_ECP])
    if ep[_ESR] != 0.0:
        q = v / ep[_ESV]
        lvl *= 1.0 + ep[_ESR] * math.exp(-q * q)
    return lvl


@njit(cache=True, error_model="numpy")
def _drive1(delta: float, phi: float, trig: Trig, cur: float, pp: FloatArray, ep: FloatArray):
    """km*i - offset - ripple - low-order ripple at phi + delta (single mass; N m or N)."""
    return sw._drive(delta, trig, cur, pp) - _extra(phi + delta, ep)


@njit(cache=True, error_model="numpy")
def _acc1(delta: float, v: float, phi: float, trig: Trig, cur: float, s: float, pp, ep) -> float:
    """Single-mass phi_dd at phi + delta, speed v; friction sign s, or sgn(v) if s == 2."""
    sv = s
    if s > 1.5:
        sv = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
    fric = _level(sv, v, phi + delta, pp[sw._PTC], ep) * sv
    return float((_drive1(delta, phi, trig, cur, pp, ep) - pp[sw._PD] * v - fric) * pp[sw._PJ])


@njit(cache=True, error_model="numpy")
def _rk4_1(v: float, phi: float, trig: Trig, cur: float, h: float, s: float, pp, ep):
    """One RK4 step of the single-mass plant (as axis_sweep's, with the effects)."""
    a1 = _acc1(0.0, v, phi, trig, cur, s, pp, ep)
    v2 = v + 0.5 * h * a1
    a2 = _acc1(0.5 * h * v, v2, phi, trig, cur, s, pp, ep)
    v3 = v + 0.5 * h * a2
    a3 = _acc1(0.5 * h * v2, v3, phi, trig, cur, s, pp, ep)
    v4 = v + h * a3
    a4 = _acc1(h * v3, v4, phi, trig, cur, s, pp, ep)
    h6 = h * sw._SIXTH
    return h6 * (v + 2.0 * v2 + 2.0 * v3 + v4), v + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)


@njit(cache=True, error_model="numpy")
def _substep1(v, stuck, phi, trig, cur, h, stiction, pp, ep):
    """Advance the single-mass plant by h: (phi increment, new v, stuck).

    axis_sweep's Karnopp scheme with the effects: at rest the axis stays stuck while the drive
    torque is within the static friction level in its direction (tau_dir*(1 + a sin)*(1 +
    r_s)), else breaks away; a speed zero crossing inside a substep is located by Newton.
    """
    tau_c = pp[sw._PTC]
    if not stiction:
        dp, v1 = _rk4_1(v, phi, trig, cur, h, 2.0, pp, ep)
        return dp, v1, False
    if stuck or v == 0.0:
        f = _drive1(0.0, phi, trig, cur, pp, ep)
        sf = 1.0 if f > 0.0 else -1.0
        if abs(f) <= _level(sf, 0.0, phi, tau_c, ep):
            return 0.0, 0.0, True
        dp, v1 = _rk4_1(0.0, phi, trig, cur, h, sf, pp, ep)
        if v1 * sf <= 0.0:
            return 0.0, 0.0, True
        return dp, v1, False
    s = 1.0 if v > 0.0 else -1.0
    dp, v1 = _rk4_1(v, phi, trig, cur, h, s, pp, ep)
    if v1 * s > 0.0:
        return dp, v1, False
    theta = v / (v - v1)
    for _ in range(4):
        dt, vt = _rk4_1(v, phi, trig, cur, theta * h, s, pp, ep)
        at = _acc1(dt, vt, phi, trig, cur, s, pp, ep)
        if at == 0.0:
            break
        theta = min(max(theta - vt / (at * h), 0.0), 1.0)
    dt, vt = _rk4_1(v, phi, trig, cur, theta * h, s, pp, ep)
    rest = (1.0 - theta) * h
    f = _drive1(dt, phi, trig, cur, pp, ep)
    sf = 1.0 if f > 0.0 else -1.0
    if abs(f) <= _level(sf, 0.0, phi + dt, tau_c, ep) or rest <= 0.0:
        return dt, 0.0, True
    c0, s0 = sw._rotate(trig[0], trig[1], pp[sw._PROT] * dt)
    c1, s1 = sw._rotate(trig[2], trig[3], pp[sw._PRPR] * dt)
    trig2 = (c0, s0, c1, s1)
    d2, v2 = _rk4_1(0.0, phi + dt, trig2, cur, rest, sf, pp, ep)
    if v2 * sf <= 0.0:
        return dt, 0.0, True
    return dt + d2, v2, False


@njit(cache=True, error_model="numpy")
def _offset_at(x: float, pp: FloatArray) -> float:
    """offset(x): tau_u*cos x + tau_v*sin x (rotary) or tau_u (linear)."""
    if pp[sw._PROT] > 0.5:
        return float(pp[sw._PTU] * math.cos(x) + pp[sw._PTV] * math.sin(x))
    return float(pp[sw._PTU])


@njit(cache=True, error_model="numpy")
def accelerations2(
    phi: float, v: float, phi2: float, v2: float, cur: float, pp: FloatArray, ep: FloatArray
) -> tuple[float, float]:
    """Two-mass plant: (motor phi_dd, load phi2_dd) at the state, current cur (rad/s^2|m/s^2).

    Motor: km*i - d*v - F(v, phi) - R sin(n_r phi + psi_r) - ripple + k*(phi2 - phi) + c*(v2 -
    v), over J1; load: -k*(phi2 - phi) - c*(v2 - v) - offset(phi2), over J2.
    """
    sv = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
    spring = ep[_EK] * (phi2 - phi) + ep[_EC] * (v2 - v)
    motor = (
        pp[sw._PKM] * cur
        - pp[sw._PRIP] * math.sin(pp[sw._PRPR] * phi)
        - _extra(phi, ep)
        - pp[sw._PD] * v
        - _level(sv, v, phi, pp[sw._PTC], ep) * sv
        + spring
    )
    load = -spring - _offset_at(phi2, pp)
    return motor * ep[_EIJ1], load * ep[_EIJ2]


@njit(cache=True, error_model="numpy")
def _rk4_2(phi, v, phi2, v2, cur, h, pp, ep):
    """One RK4 step of the two-mass plant (Coulomb sign sgn(v) at every stage)."""
    a1, b1 = accelerations2(phi, v, phi2, v2, cur, pp, ep)
    hh = 0.5 * h
    p_2, v_2, q_2, w_2 = phi + hh * v, v + hh * a1, phi2 + hh * v2, v2 + hh * b1
    a2, b2 = accelerations2(p_2, v_2, q_2, w_2, cur, pp, ep)
    p_3, v_3, q_3, w_3 = phi + hh * v_2, v + hh * a2, phi2 + hh * w_2, v2 + hh * b2
    a3, b3 = accelerations2(p_3, v_3, q_3, w_3, cur, pp, ep)
    p_4, v_4, q_4, w_4 = phi + h * v_3, v + h * a3, phi2 + h * w_3, v2 + h * b3
    a4, b4 = accelerations2(p_4, v_4, q_4, w_4, cur, pp, ep)
    h6 = h * sw._SIXTH
    return (
        phi + h6 * (v + 2.0 * v_2 + 2.0 * v_3 + v_4),
        v + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
        phi2 + h6 * (v2 + 2.0 * w_2 + 2.0 * w_3 + w_4),
        v2 + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4),
    )


@njit(cache=True, error_model="numpy")
def _closed_loop(pp, ep, cp, r_raw, ol_current, n_sub, stiction, two_mass, lag):
    """axis_sweep's sampled closed loop with the effects' plant.

    cp as in axis_sweep. The controller's command at sample k is held over [t_k, t_k+1);
    the plant sees it, or with ``lag`` the previous sample's command. Returns at the sample
    instants: motor angle, motor speed, measured angle, command, applied current, filtered
    reference and its speed, load angle and load speed (two-mass; else the motor's).
    """
    n = r_raw.size
    T = cp[0]
    step = cp[1]
    phi = cp[2]
    v = cp[3]
    J_n, d_n, tc_ff, tu_ff, tv_ff = cp[4], cp[5], cp[6], cp[7], cp[8]
    wc, wr, i_lim, v_eps = cp[9], cp[10], cp[11], cp[12]
    const_off = cp[13] > 0.5
    km = pp[sw._PKM]
    rpr = pp[sw._PRPR]
    rot = pp[sw._PROT]
    rotary = rot > 0.5
    kp, kd, ki = wc * wc, 2.0 * wc, 0.2 * wc * wc * wc
    wf = min(4.0 * wc, 0.5 * math.pi / T)
    alpha = 1.0 - math.exp(-wf * T)
    open_loop = ol_current.size == n
    h = T / n_sub

    true_phi = np.empty(n)
    true_v = np.empty(n)
    meas = np.empty(n)
    cmd = np.empty(n)
    applied = np.empty(n)
    ref_f = np.empty(n)
    ref_fd = np.empty(n)
    load_phi = np.empty(n)
    load_v = np.empty(n)

    phi2, v2 = phi, v
    if two_mass:  # start with the spring holding the load's offset
        phi2 = phi - _offset_at(phi, pp) / ep[_EK]
    stuck = stiction and v == 0.0
    rf, rfd = phi, 0.0
    y_prev = 0.0
    vhat = 0.0
    integ = 0.0
    i_prev = 0.0
    n_pre = 8
    hp = T / n_pre
    for k in range(n):
        true_phi[k] = phi
        true_v[k] = v
        load_phi[k] = phi2
        load_v[k] = v2
        y = math.floor(phi / step) * step if step > 0.0 else phi
        meas[k] = y
        if k == 0:
            y_prev = y
        vhat += alpha * ((y - y_prev) / T - vhat)
        y_prev = y
        rfdd = wr * wr * (r_raw[k] - rf) - 2.0 * wr * rfd
        ref_f[k] = rf
        ref_fd[k] = rfd
        if open_loop:
            i = ol_current[k]
        else:
            e = rf - y
            u = J_n * (rfdd + kp * e + kd * (rfd - vhat) + ki * integ) + d_n * rfd
            u += tc_ff * math.tanh(rfd / v_eps)
            if const_off:
                u += tu_ff
            else:
                u += tu_ff * math.cos(rf) + tv_ff * math.sin(rf)
            i_un = u / km
            i = min(max(i_un, -i_lim), i_lim)
            if abs(i_un) < i_lim or e * i_un < 0.0:
                integ += e * T
        cmd[k] = i
        i_app = i_prev if lag else i
        i_prev = i
        applied[k] = i_app
        for _ in range(n_pre):
            rfd += hp * (wr * wr * (r_raw[k] - rf) - 2.0 * wr * rfd)
            rf += hp * rfd
        if two_mass:
            for _ in range(n_sub):
                phi, v, phi2, v2 = _rk4_2(phi, v, phi2, v2, i_app, h, pp, ep)
            continue
        c0 = math.cos(phi) if rotary else 1.0
        s0 = math.sin(phi) if rotary else 0.0
        c1 = math.cos(rpr * phi)
        s1 = math.sin(rpr * phi)
        for _ in range(n_sub):
            dp, v, stuck = _substep1(v, stuck, phi, (c0, s0, c1, s1), i_app, h, stiction, pp, ep)
            if dp != 0.0:
                phi += dp
                c0, s0 = sw._rotate(c0, s0, rot * dp)
                c1, s1 = sw._rotate(c1, s1, rpr * dp)
        phi2, v2 = phi, v
    return true_phi, true_v, meas, cmd, applied, ref_f, ref_fd, load_phi, load_v


# --------------------------------------------------------------------------------------------
# Simulation and logs
# --------------------------------------------------------------------------------------------


def plant_vectors(case: MismatchCase) -> tuple[FloatArray, FloatArray]:
    """(pp, ep): axis_sweep's plant vector (J1 for the motor of a two-mass plant) and the
    effects' vector."""
    b = case.base
    pp = np.array(
        [
            1.0 / b.J,
            b.d,
            b.tau_c,
            b.tau_u,
            b.tau_v,
            b.km,
            b.ripple,
            b.ripple_per_rad,
            0.0 if b.offset_model == "const" else 1.0,
        ]
    )
    ep = np.zeros(_N_EP)
    ep[_ERA], ep[_ERK], ep[_ERP] = case.ripple_lo, case.ripple_lo_per_rad, case.ripple_lo_phase
    ep[_ECA], ep[_ECK] = case.coulomb_mod, case.coulomb_mod_per_rad
    ep[_ECP] = case.coulomb_mod_phase
    ep[_ESR], ep[_ESV] = case.stribeck_ratio, case.stribeck_speed
    ep[_EAS] = case.coulomb_asym
    if case.two_mass:
        j1, j2, k, c = case.coupling
        ep[_EIJ1], ep[_EIJ2], ep[_EK], ep[_EC] = 1.0 / j1, 1.0 / j2, k, c
    return pp, ep


def with_reference(case: MismatchCase, time_s: ArrayLike, angle: ArrayLike) -> MismatchCase:
    """The case that runs on the reference table: its base is axis_sweep.with_reference's
    (profile "table", the table's duration, at rest on its first angle); the effects stay."""
    return dataclasses.replace(case, base=sw.with_reference(case.base, time_s, angle))


def simulate(
    case: MismatchCase,
    *,
    reference: Table | None = None,
    open_loop_current_a: FloatArray | float | None = None,
) -> dict[str, NDArray[Any]]:
    """Simulate the case; keys as axis_sweep.simulate_case's, plus command_a (the controller's
    command, noise-free), load_angle and load_velocity (the motor's on a single mass).

    true_current_a is the current the plant saw (the command, or the previous one with a lag);
    current_a (logged) is command + noise + current offset. ``reference`` (time_s, angle), a
    reference table, replaces the profile as in axis_sweep.simulate_case (the run is
    ``with_reference``'s). ``open_loop_current_a`` replaces the controller's command (still
    subject to the lag).
    """
    b, t, r_raw = sw.reference_samples(case.base, reference)
    case = dataclasses.replace(case, base=b)
    n = b.n_samples
    period = 1.0 / b.rate_hz
    if open_loop_current_a is None:
        ol = np.empty(0)
    else:
        ol = np.broadcast_to(np.asarray(open_loop_current_a, dtype=np.float64), (n,)).copy()
    pp, ep = plant_vectors(case)
    const = b.offset_model == "const"
    v_eps = max(0.02 * b.ref_amplitude * b.ref_bandwidth_rad_s, 1e-9)
    cp = np.array(
        [
            period,
            b.encoder_step,
            b.phi0,
            b.v0,
            b.J_nominal,
            b.d_nominal,
            b.tau_c_ff,
            b.tau_u_ff,
            0.0 if const else b.tau_v_ff,
            b.ctrl_bandwidth_rad_s,
            b.ref_bandwidth_rad_s,
            b.current_limit_a,
            v_eps,
            1.0 if const else 0.0,
        ]
    )
    phi, vel, meas, cmd, applied, ref_f, ref_fd, lphi, lv = _closed_loop(
        pp, ep, cp, r_raw, ol, b.substeps, b.stiction, case.two_mass, case.current_lag
    )
    idx, stamps = sw.make_stamps(b)
    rng = np.random.default_rng((b.seed, 4))
    noise = rng.normal(0.0, 1.0, n) * b.current_noise_a
    logged = cmd + noise
    if case.current_offset_a:
        logged = logged + case.current_offset_a
    return {
        "time_s": stamps,
        "angle": meas[idx],
        "current_a": logged[idx],
        "sample_index": idx,
        "true_time_s": t,
        "true_angle": phi,
        "true_velocity": vel,
        "true_current_a": applied,
        "command_a": cmd,
        "load_angle": lphi,
        "load_velocity": lv,
        "reference": r_raw,
        "reference_filtered": ref_f,
        "reference_velocity": ref_fd,
    }


def simulate_with_reference(
    case: MismatchCase, time_s: ArrayLike, angle: ArrayLike
) -> dict[str, NDArray[Any]]:
    """``simulate`` on the reference table (time_s, angle); the case the log describes is
    ``with_reference(case, time_s, angle)``."""
    return simulate(case, reference=(time_s, angle))


def write_mcap(
    case: MismatchCase,
    path: str | Path,
    sim: dict[str, NDArray[Any]] | None = None,
    *,
    reference: Table | None = None,
) -> dict[str, NDArray[Any]]:
    """Write the case's log with axis_sweep's writer (its conventions); return the simulation
    (without ``sim``, simulated on the reference table ``reference`` if given)."""
    if sim is None:
        sim = simulate(case, reference=reference)
    return sw.write_mcap(case.base, path, sim)


def case_stats(case: MismatchCase, sim: dict[str, NDArray[Any]]) -> dict[str, float]:
    """axis_sweep's informativeness checks, plus the span actually travelled (rad or m)."""
    stats = sw.case_stats(case.base, sim)
    stats["travelled_span"] = float(np.ptp(sim["true_angle"]))
    return stats


def generate(
    out: Path, n: int, first_seed: int = 0, quiet: bool = False, reference: Table | None = None
) -> list[dict[str, Any]]:
    """Write mismatch-SEED.mcap for n seeds and cases.json into out; return the entries. With
    ``reference`` every case runs on that table (its entry is ``with_reference``'s case)."""
    out.mkdir(parents=True, exist_ok=True)
    entries: list[dict[str, Any]] = []
    for seed in range(first_seed, first_seed + n):
        t0 = time.perf_counter()
        case = draw_case(seed)
        if reference is not None:
            case = with_reference(case, *reference)
        name = f"mismatch-{seed}.mcap"
        sim = write_mcap(case, out / name, reference=reference)
        stats = case_stats(case, sim)
        entries.append({"file": name, **case.to_json(), "stats": stats})
        if not quiet:
            print(
                f"seed {seed:4d} {case.describe()}  err="
                f"{100 * stats['rms_tracking_error_rel']:.1f}%  "
                f"{time.perf_counter() - t0:.2f} s",
                flush=True,
            )
    doc = {
        "generator": "benchmarks.mismatch_sweep",
        "model": "J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - offset(phi) + effects",
        "topic": sw.TOPIC,
        "cases": entries,
    }
    (out / "cases.json").write_text(json.dumps(doc, indent=1) + "\n")
    return entries


def main(argv: list[str] | None = None) -> None:
    """Command line: write the mismatch family's MCAP logs and cases.json."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--n", type=int, default=40, help="number of random cases")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first case")
    parser.add_argument(
        "--reference",
        type=Path,
        help="CSV reference table (columns time_s, angle) that every case follows",
    )
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    table = None if args.reference is None else sw.read_reference(args.reference)
    entries = generate(args.out, args.n, args.first_seed, reference=table)
    print(f"{len(entries)} cases in {time.perf_counter() - t0:.1f} s -> {args.out}")


if __name__ == "__main__":
    main()
