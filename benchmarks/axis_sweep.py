"""Independent test-data generator: random motor axes in closed loop, logged as MCAP.

    .venv/bin/python -m benchmarks.axis_sweep --out DIR [--n 40] [--first-seed 0] [--robot]
        [--reference TABLE.csv]

This module is the held-out oracle for the identification pipeline. It is written from scratch
and shares no code with ``camplat_ident`` (it does not import it).

Physics (SI units; "rotary" axes in rad, N m, kg m^2; "linear" axes in m, N, kg)::

    J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - offset(phi) - ripple*sin(ripple_per_rad*phi)

    offset(phi) = tau_u*cos(phi)                   offset_model "cos"      (rotary)
                = tau_u*cos(phi) + tau_v*sin(phi)  offset_model "harmonic" (rotary)
                = tau_u                            offset_model "const"    (linear)

phi is the axis angle (rad) or position (m), i the motor current (A), km the torque (force)
constant (N m/A or N/A), J the inertia (kg m^2) or mass (kg), d the viscous friction
(N m s/rad or N s/m), tau_c the Coulomb friction (N m or N), tau_u/tau_v the unbalance
(gravity) amplitudes on cos/sin of the angle or, on a linear axis, a constant force (N).
Positive current drives phi in the positive direction; a positive tau_u pulls towards
negative phi where cos(phi) > 0.

A discrete PID controller at ``rate_hz`` (gains designed from a mistuned nominal J and d,
velocity from a low-passed difference of the quantised encoder, reference smoothed by a
critically damped second-order prefilter, optional mistuned friction and gravity feed-forward)
commands the current, held constant over each sample period (zero-order hold) and clipped to
+-current_limit_a. The plant is integrated with RK4 at >= 20 substeps per sample (Karnopp
stick-slip at zero speed when ``stiction``).

Reference tables: a case can follow an external reference instead of its drawn profile, a
table (time_s, angle) of times in s from the start of the run (the first 0, non-decreasing: a
repeated time is a step, to the last value given at it) and angles in rad (m on a linear axis),
e.g. an experiment designed elsewhere (``read_reference`` reads it from a CSV file). The raw
reference at sample k is the table linearly interpolated at t_k (np.interp). The run has a
sample at every instant k/rate_hz in [0, the table's last time] (at least MIN_TABLE_SAMPLES of
them; longer or shorter than the drawn duration alike) and starts at rest on the table: phi0 =
the first angle, v0 = 0. Everything else stays as drawn: plant, controller gains, prefilter
and feed-forward (which act on the table as on any reference), sensors, noise, stamps and drops
(drawn over the table's run). ``with_reference`` gives the case such a run is (profile
"table", that duration, phi0 and v0: its ``to_json`` and ``analyser_args`` describe the log);
``simulate_case``, ``write_mcap`` and ``generate`` take the table as ``reference=(time_s,
angle)``, ``simulate_with_reference`` is the short form.

Log conventions (what a user of the generated data must know):

* Sample k is taken at exactly t_k = k/rate_hz (s, from the start of the run). Its angle is the
  true angle at t_k quantised by the encoder: floor(phi/step)*step, step = 2*pi/2**encoder_bits
  rad (rotary, an absolute multi-turn encoder: angles are not wrapped) or encoder_resolution m
  (linear).
* Its current is the command the controller computed from that angle and then held over
  [t_k, t_k+1) (the current that flowed during the following interval), plus Gaussian
  measurement noise of std current_noise_a (the plant sees the noise-free current).
* Its stamp (``time_s``, and header.stamp in the MCAP file) is t_k plus stamp jitter: a
  Gaussian core (std jitter_core_s) on most messages, uniform +-jitter_s on a fraction, or
  (stamp_model "walk") a bounded random walk; |stamp - t_k| <= jitter_s except for burst
  groups, whose messages are all stamped late, at the time of the group's last sample plus a
  delay, 1 us apart. Dropped messages are missing from the log. Messages stay in sample order,
  so stamps can be out of order (by less than the jitter) when jitter_s > 1/(2*rate_hz).
* The MCAP file has one topic ``/joint_states`` (sensor_msgs/msg/JointState, ROS 2 CDR):
  name ["axis"], position [angle], velocity [], effort [current (A)], header.stamp =
  EPOCH + stamp (EPOCH = 1.7e9 s + 1000 s * seed), log_time = publish_time = stamp + a slowly
  varying latency of 0.2-3 ms (made non-decreasing in file order, as a recorder would),
  sequence = sample index k. No metadata: an analyser gets km (and the offset model) from
  ``AxisCase.analyser_args()``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Trig = tuple[float, float, float, float]
Table = tuple[ArrayLike, ArrayLike]
"""A reference table (time_s, angle): see the module docstring."""

RATES_HZ: tuple[float, ...] = (100.0, 200.0, 250.0, 500.0, 1000.0, 2000.0)
RATE_WEIGHTS: tuple[float, ...] = (0.07, 0.08, 0.09, 0.25, 0.26, 0.25)
PROFILES: tuple[str, ...] = ("steps", "chirp", "random_steps", "paper")
KINDS: tuple[str, ...] = ("rotary", "linear")
OFFSET_MODELS: tuple[str, ...] = ("cos", "const", "harmonic")
STAMP_MODELS: tuple[str, ...] = ("mixed", "walk")
TABLE_PROFILE = "table"
"""The profile of a case that follows a reference table (``with_reference``); not drawn."""
MIN_TABLE_SAMPLES = 10
"""Fewest samples a reference table's run may have (its stamps and drops are drawn over it)."""

TOPIC = "/joint_states"
JOINT_NAME = "axis"
SCHEMA_NAME = "sensor_msgs/msg/JointState"
_SEP = "=" * 80
JOINT_STATE_MSGDEF = (
    "std_msgs/Header header\n"
    "string[] name\n"
    "float64[] position\n"
    "float64[] velocity\n"
    "float64[] effort\n"
    f"{_SEP}\nMSG: std_msgs/Header\n"
    "builtin_interfaces/Time stamp\n"
    "string frame_id\n"
    f"{_SEP}\nMSG: builtin_interfaces/Time\n"
    "int32 sec\n"
    "uint32 nanosec\n"
)
EPOCH_S = 1_700_000_000
"""Header stamps are EPOCH_S + 1000 s * seed + time_s (integer nanoseconds)."""

MIN_SUBSTEPS = 20
MAX_SUBSTEP_S = 1e-4
"""RK4 substeps per sample: max(20, ceil(1/(rate_hz*1e-4))), i.e. h <= 100 us."""


# --------------------------------------------------------------------------------------------
# The case
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AxisCase:
    """One simulated axis and experiment. Units: rotary rad, N m, kg m^2; linear m, N, kg.

    Plant: J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - offset(phi) - ripple*sin(
    ripple_per_rad*phi), offset as in the module docstring. ``ripple_per_rad`` is the spatial
    angular frequency of the ripple (rad of ripple phase per rad, i.e. cycles per turn; per m on
    a linear axis). ``peak_torque`` is the drive torque (N m or N) the experiment was designed
    for (inertial + friction + offset at the reference's peak acceleration), ``typical_speed``
    (rad/s or m/s) the speed at which the friction shares were set (half the peak speed).

    Controller: PID with acceleration gains Kp = w^2, Kd = 2w, Ki = 0.2 w^3 (w =
    ctrl_bandwidth_rad_s) times J_nominal, plus feed-forward J_nominal*r_dd + d_nominal*r_d +
    tau_c_ff*tanh(r_d/v_eps) + tau_u_ff*cos(r) + tau_v_ff*sin(r) (linear: + tau_u_ff) on the
    prefiltered reference r (critical damping, ref_bandwidth_rad_s).
    """

    seed: int
    kind: str = "rotary"
    J: float = 1e-2
    d: float = 2e-2
    tau_c: float = 5e-2
    tau_u: float = 0.0
    tau_v: float = 0.0
    offset_model: str = "cos"
    km: float = 0.1
    rate_hz: float = 1000.0
    encoder_bits: int = 16
    encoder_resolution: float = 0.0
    current_noise_a: float = 0.0
    current_limit_a: float = 20.0
    ripple: float = 0.0
    ripple_per_rad: float = 0.0
    stiction: bool = False
    profile: str = "steps"
    duration_s: float = 20.0
    phi0: float = 0.0
    v0: float = 0.0
    jitter_s: float = 0.0
    drop_fraction: float = 0.0
    bursts: bool = False
    # profile details (rad or m, rad/s or m/s)
    ref_amplitude: float = math.radians(15.0)
    ramp_speed: float = math.radians(5.0)
    step_period_s: float = 2.0
    chirp_f0_hz: float = 0.1
    chirp_f1_hz: float = 2.0
    # controller
    ctrl_bandwidth_rad_s: float = 60.0
    ref_bandwidth_rad_s: float = 20.0
    J_nominal: float = 1e-2
    d_nominal: float = 2e-2
    tau_c_ff: float = 0.0
    tau_u_ff: float = 0.0
    tau_v_ff: float = 0.0
    # stamps
    stamp_model: str = "mixed"
    jitter_core_s: float = 0.0
    jitter_uniform_fraction: float = 0.0
    burst_rate_hz: float = 0.0
    peak_torque: float = 0.0
    typical_speed: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind {self.kind!r} not in {KINDS}")
        if self.offset_model not in OFFSET_MODELS:
            raise ValueError(f"offset_model {self.offset_model!r} not in {OFFSET_MODELS}")
        if (self.kind == "linear") != (self.offset_model == "const"):
            raise ValueError("linear axes have offset_model 'const', rotary 'cos'/'harmonic'")
        if self.profile not in (*PROFILES, TABLE_PROFILE):
            raise ValueError(f"profile {self.profile!r} not in {(*PROFILES, TABLE_PROFILE)}")
        if self.stamp_model not in STAMP_MODELS:
            raise ValueError(f"stamp_model {self.stamp_model!r} not in {STAMP_MODELS}")
        if not (self.J > 0 and self.km > 0 and self.rate_hz > 0 and self.duration_s > 0):
            raise ValueError("J, km, rate_hz and duration_s must be positive")
        if self.d < 0 or self.tau_c < 0 or self.current_limit_a <= 0:
            raise ValueError("d, tau_c must be >= 0 and current_limit_a > 0")

    # ---- derived quantities -----------------------------------------------------------------

    @property
    def encoder_step(self) -> float:
        """Encoder quantum (rad or m); 0 means no quantisation."""
        if self.kind == "linear":
            return float(self.encoder_resolution)
        return 2.0 * math.pi / 2.0**self.encoder_bits if self.encoder_bits > 0 else 0.0

    @property
    def n_samples(self) -> int:
        """Number of sample instants k/rate_hz, k = 0 .. n-1."""
        return round(self.duration_s * self.rate_hz)

    @property
    def substeps(self) -> int:
        """RK4 substeps per sample period (>= 20, step <= 100 us)."""
        return max(MIN_SUBSTEPS, math.ceil(1.0 / (self.rate_hz * MAX_SUBSTEP_S) - 1e-9))

    @property
    def epoch_ns(self) -> int:
        """Header-stamp epoch of the MCAP file (ns): t = 0 of the run."""
        return (EPOCH_S + 1000 * self.seed) * 1_000_000_000

    def truth(self) -> dict[str, float]:
        """True parameters: J (kg m^2 | kg), d, tau_c, tau_u, tau_v (N m | N), km (N m/A | N/A)."""
        return {
            "J": float(self.J),
            "d": float(self.d),
            "tau_c": float(self.tau_c),
            "tau_u": float(self.tau_u),
            "tau_v": float(self.tau_v),
            "km": float(self.km),
        }

    def analyser_args(self) -> list[str]:
        """Command-line options the analyser is given for this log (km; offset model)."""
        args = ["--km", repr(float(self.km))]
        if self.offset_model == "const":
            args += ["--offset-model", "const"]
        return args

    def to_json(self) -> dict[str, Any]:
        """The fields, the truth and the analyser options as JSON-ready values."""
        out: dict[str, Any] = dataclasses.asdict(self)
        out["truth"] = self.truth()
        out["encoder_step"] = self.encoder_step
        out["analyser_args"] = self.analyser_args()
        out["epoch_ns"] = self.epoch_ns
        return out


# --------------------------------------------------------------------------------------------
# Drawing random cases
# --------------------------------------------------------------------------------------------


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _motion_design(
    profile: str, amplitude: float, wr: float, rng: np.random.Generator
) -> tuple[float, float, float, float]:
    """Peak reference acceleration, typical speed and chirp band (f0, f1 Hz) of a profile.

    Step-like profiles through the critically damped prefilter: a step S gives peak
    acceleration S*wr^2 and peak speed S*wr/e; the typical speed is half the peak.
    """
    if profile == "chirp":
        w1 = wr / rng.uniform(2.0, 4.0)
        f1 = w1 / (2.0 * math.pi)
        f0 = f1 * rng.uniform(0.05, 0.2)
        return amplitude * w1 * w1, 0.5 * amplitude * w1, f0, f1
    step = 2.0 * amplitude
    return step * wr * wr, 0.5 * step * wr / math.e, 0.1, 1.0


def _friction_design(
    rng: np.random.Generator,
    inertial_torque: float,
    v_typ: float,
    beta_max: float = 1.5,
    harmonic: bool = False,
) -> tuple[float, float, float, float, float]:
    """tau_c, d, tau_u, tau_v and the peak drive torque from the inertial torque J*a_peak.

    Friction at the typical speed, tau_c + d*v_typ, is a share f (5-40 %) of the peak drive
    torque; the viscous part d*v_typ is rho = 0.3-3 times the Coulomb part; tau_u = beta*tau_c,
    |beta| <= beta_max (and tau_v = gamma*tau_c, |gamma| <= 1.5, when harmonic). Peak torque
    T = J*a + f*T + (|beta| + |gamma|)*tau_c.
    """
    f = rng.uniform(0.05, 0.4)
    rho = _log_uniform(rng, 0.3, 3.0)
    beta = rng.uniform(-beta_max, beta_max)
    gamma = rng.uniform(-1.5, 1.5) if harmonic else 0.0
    offset_share = (abs(beta) + abs(gamma)) * f / (1.0 + rho)
    if 1.0 - f - offset_share < 0.35:  # keep the inertial torque >= 35 % of the peak
        scale = (0.65 - f) / offset_share
        beta, gamma = beta * scale, gamma * scale
        offset_share *= scale
    peak = inertial_torque / (1.0 - f - offset_share)
    tau_c = f * peak / (1.0 + rho)
    d = rho * tau_c / v_typ
    return tau_c, d, beta * tau_c, gamma * tau_c, peak


def _stamp_design(rng: np.random.Generator, rate: float) -> dict[str, Any]:
    period = 1.0 / rate
    jitter_s = period * 0.8 * rng.uniform(0.0, 1.0) ** 1.5
    bursts = bool(rng.random() < 0.25)
    return {
        "jitter_s": jitter_s,
        "jitter_core_s": min(period * rng.uniform(0.0, 0.01), jitter_s / 3.0),
        "jitter_uniform_fraction": float(rng.uniform(0.0, 0.15)),
        "drop_fraction": 0.0 if rng.random() < 0.3 else float(rng.uniform(0.0, 0.02)),
        "bursts": bursts,
        # burst groups of 2-8 messages touch at most ~1 % of the messages
        "burst_rate_hz": min(float(rng.uniform(0.05, 0.5)), 0.00125 * rate) if bursts else 0.0,
    }


def draw_case(seed: int) -> AxisCase:
    """A random, physically consistent axis and experiment (numpy Generator seeded by seed).

    Ranges: about 1 in 5 linear (mass 1-200 kg, constant offset force, km 1-50 N/A, encoder
    0.1-10 um, amplitude 0.05-0.2 m); rotary J log-uniform 1e-4-1 kg m^2, km 0.02-2 N m/A,
    encoder 12-20 bits, amplitude 10-60 deg (paper: 15 deg), 1 in 6 rotary cases harmonic
    (tau_v, amplitude 45-90 deg); rates {100, 200, 250, 500, 1000, 2000} Hz, 3/4 of them
    500-2000. Motion: PID bandwidth w_c = 2 pi rate/(25..60), at most 150 rad/s; reference
    prefilter 0.3-0.7 w_c, slower for heavier axes (peak reference acceleration <= 2000
    (J/1e-4)^-0.35 rad/s^2, linear 30 (M/10)^-0.3 m/s^2); step levels held 8-25 prefilter time
    constants (0.25-2 s). Friction at the typical speed (half the peak speed) 5-40 % of the peak
    drive torque, its viscous part 0.3-3 times the Coulomb part; |tau_u|, |tau_v| <= 1.5 tau_c,
    random signs (reduced so that the inertial torque stays >= 35 % of the peak). km
    log-uniform in its range where the peak current is 0.2-50 A. Controller model: J and d
    0.5-2 times the truth, friction feed-forward 0.5-1.5 tau_c on half of the cases. Current
    limit 1.15-1.6 times the designed peak current (of the mistuned model; 0.85-1.0 on 15 %:
    brief saturation); current noise 0-2 % of the typical current, taken as half of (friction
    at the typical speed + |offsets|)/km, none on 15 %; ripple 0-5 % of tau_c, 4-60 cycles per
    turn (linear: 10-60 mm pitch) on half of the cases; Karnopp stiction on 40 %; duration
    20-120 s (paper: 20-120 s in 20 s steps); start at rest or at up to the typical speed;
    stamp jitter: a core of std <= 1 % of a sample on every message, uniform up to +-0.8 of a
    sample on 0-15 % of them; 0-2 % drops (none on 30 %); bursts on 25 %.
    """
    rng = np.random.default_rng(seed)
    linear = bool(rng.random() < 0.2)
    rate = float(rng.choice(np.array(RATES_HZ), p=np.array(RATE_WEIGHTS)))
    wc = min(2.0 * math.pi * rate / rng.uniform(25.0, 60.0), 150.0)
    harmonic = False
    if linear:
        J = _log_uniform(rng, 1.0, 200.0)
        profile = str(rng.choice(np.array(PROFILES), p=np.array([0.25, 0.2, 0.25, 0.3])))
        wr_nat = 10.0 ** (rng.uniform(0.5, 1.2) - 0.25 * math.log10(J))
        amplitude = float(rng.uniform(0.05, 0.2))
        ramp_speed = amplitude / 3.0
    else:
        J = _log_uniform(rng, 1e-4, 1.0)
        harmonic = bool(rng.random() < 1.0 / 6.0)
        if harmonic:
            profile = str(rng.choice(np.array(["steps", "chirp", "random_steps"])))
            amplitude = math.radians(rng.uniform(45.0, 90.0))
        else:
            profile = str(rng.choice(np.array(PROFILES), p=np.array([0.25, 0.2, 0.25, 0.3])))
            amplitude = math.radians(rng.uniform(10.0, 60.0))
        if profile == "paper":
            amplitude = math.radians(15.0)
        ramp_speed = math.radians(5.0)
        wr_nat = 10.0 ** (rng.uniform(0.9, 1.6) - 0.2 * math.log10(J))
    wr = min(wr_nat, wc * rng.uniform(0.3, 0.7))
    # bigger axes accelerate less: peak reference acceleration <= a_cap (rad/s^2 or m/s^2)
    a_cap = 30.0 * (J / 10.0) ** -0.3 if linear else 2000.0 * (J / 1e-4) ** -0.35
    step_size = amplitude if profile == "chirp" else 2.0 * amplitude
    wr = min(wr, math.sqrt(a_cap / step_size))
    a_pk, v_typ, f0, f1 = _motion_design(profile, amplitude, wr, rng)
    # steps: hold each level for 8-25 prefilter time constants (the axis moves a good part
    # of the time), 0.25-2 s
    step_period = 2.0 * float(np.clip(rng.uniform(8.0, 25.0) / wr, 0.25, 2.0))
    if profile == "paper":
        step_period = 2.0
    tau_c, d, tau_u, tau_v, peak = _friction_design(rng, J * a_pk, v_typ, harmonic=harmonic)

    # km log-uniform in its range (0.02-2 N m/A, 1-50 N/A) where the peak current is 0.2-50 A
    km_lo, km_hi = (1.0, 50.0) if linear else (0.02, 2.0)
    lo, hi = max(km_lo, peak / 50.0), min(km_hi, peak / 0.2)
    km = _log_uniform(rng, lo, hi) if lo < hi else float(np.clip(peak / 5.0, km_lo, km_hi))
    J_nominal = J * _log_uniform(rng, 0.5, 2.0)
    d_nominal = d * _log_uniform(rng, 0.5, 2.0)
    tau_c_ff = tau_c * float(rng.uniform(0.5, 1.5)) if rng.random() < 0.5 else 0.0
    peak_nominal = peak * max(1.0, J_nominal / J)
    margin = rng.uniform(0.85, 1.0) if rng.random() < 0.15 else rng.uniform(1.15, 1.6)
    current_limit = margin * peak_nominal / km
    # typical current: half of what friction and offset take at the typical speed (the axis
    # rests or moves slowly part of the time)
    i_typ = 0.5 * (tau_c + d * v_typ + abs(tau_u) + abs(tau_v)) / km
    noise = 0.0 if rng.random() < 0.15 else float(rng.uniform(0.0, 0.02)) * i_typ

    ripple = ripple_per_rad = 0.0
    if rng.random() < 0.5:
        ripple = float(rng.uniform(0.0, 0.05)) * tau_c
        ripple_per_rad = (
            2.0 * math.pi / rng.uniform(0.01, 0.06) if linear else float(rng.integers(4, 61))
        )
    if profile == "paper":
        duration = float(20 * rng.integers(1, 7))
    else:
        duration = float(rng.integers(20, 121))

    if linear:
        phi0 = float(rng.uniform(-0.3, 0.3))
    elif harmonic:
        phi0 = float(rng.uniform(-math.pi, math.pi))
    else:
        # keep |cos(phi)| >= 0.5 around the start so that tau_u shows; any number of turns
        phi0 = math.radians(rng.uniform(-60.0, 60.0)) + (math.pi if rng.random() < 0.5 else 0.0)
        phi0 += 2.0 * math.pi * float(rng.choice(np.array([-1, 0, 0, 0, 0, 0, 0, 0, 1, 2])))
    v0 = 0.0 if rng.random() < 0.5 else float(rng.uniform(-1.0, 1.0)) * v_typ
    stamps = _stamp_design(rng, rate)
    return AxisCase(
        seed=seed,
        kind="linear" if linear else "rotary",
        J=J,
        d=d,
        tau_c=tau_c,
        tau_u=tau_u,
        tau_v=tau_v,
        offset_model="const" if linear else ("harmonic" if harmonic else "cos"),
        km=km,
        rate_hz=rate,
        encoder_bits=0 if linear else int(rng.integers(12, 21)),
        encoder_resolution=_log_uniform(rng, 1e-7, 1e-5) if linear else 0.0,
        current_noise_a=noise,
        current_limit_a=current_limit,
        ripple=ripple,
        ripple_per_rad=ripple_per_rad,
        stiction=bool(rng.random() < 0.4),
        profile=profile,
        duration_s=duration,
        phi0=phi0,
        v0=v0,
        ref_amplitude=amplitude,
        ramp_speed=ramp_speed,
        step_period_s=step_period,
        chirp_f0_hz=f0,
        chirp_f1_hz=f1,
        ctrl_bandwidth_rad_s=wc,
        ref_bandwidth_rad_s=wr,
        J_nominal=J_nominal,
        d_nominal=d_nominal,
        tau_c_ff=tau_c_ff,
        peak_torque=peak,
        typical_speed=v_typ,
        **stamps,
    )


def robot_joint_100hz(seed: int, *, phase_offset: bool = False) -> AxisCase:
    """A gravity-loaded robot joint at 100 Hz with irregular stamps (intervals 2-12 ms).

    J 0.5-20 kg m^2, random steps of +-40-80 deg at a peak reference acceleration of 3-30
    rad/s^2; the gravity (unbalance) amplitude is 1-3 times the inertial torque J*a_peak and at
    least 3-6 times tau_c (friction at the typical speed is 5-40 % of inertial + gravity
    torque); km (a geared joint: N m/A at the joint, outside draw_case's 0.02-2) puts the peak
    current at 3-20 A. With ``phase_offset`` the gravity acts at a phase psi (20-70 deg, random
    sign): offset = R*cos(phi - psi) = tau_u*cos(phi) + tau_v*sin(phi) (offset_model
    "harmonic").
    The controller has a 50-120 % gravity feed-forward. Stamps follow the "walk" model: each
    stamp is its nominal time plus a bounded error in +-4 ms that mostly stays put (interval
    10.0 ms), creeps later by up to 2 ms per message (10-12 ms) or catches up by 2-8 ms at once
    (2-8 ms); median interval 10.0 ms, no drops.
    """
    rng = np.random.default_rng((seed, 100))
    rate = 100.0
    J = _log_uniform(rng, 0.5, 20.0)
    wc = 2.0 * math.pi * rate / rng.uniform(25.0, 40.0)
    amplitude = math.radians(rng.uniform(40.0, 80.0))
    wr = min(math.sqrt(_log_uniform(rng, 3.0, 30.0) / (2.0 * amplitude)), 0.5 * wc)
    a_pk, v_typ, f0, f1 = _motion_design("random_steps", amplitude, wr, rng)
    inertial = J * a_pk
    ratio = rng.uniform(1.0, 3.0)
    # friction 5-40 % of the peak of inertial + gravity torque
    tau_c, d, _, _, _ = _friction_design(rng, inertial * (1.0 + ratio), v_typ, beta_max=0.0)
    gravity = max(ratio * inertial, rng.uniform(3.0, 6.0) * tau_c)
    gravity *= 1.0 if rng.random() < 0.5 else -1.0
    psi = math.radians(rng.uniform(20.0, 70.0)) * (1.0 if rng.random() < 0.5 else -1.0)
    if phase_offset:
        tau_u, tau_v = gravity * math.cos(psi), gravity * math.sin(psi)
    else:
        tau_u, tau_v = gravity, 0.0
    ff = rng.uniform(0.5, 1.2)
    peak = inertial + tau_c + d * 2.0 * v_typ + abs(gravity)
    km = peak / _log_uniform(rng, 3.0, 20.0)
    J_nominal = J * _log_uniform(rng, 0.6, 1.6)
    return AxisCase(
        seed=seed,
        kind="rotary",
        J=J,
        d=d,
        tau_c=tau_c,
        tau_u=tau_u,
        tau_v=tau_v,
        offset_model="harmonic" if phase_offset else "cos",
        km=km,
        rate_hz=rate,
        encoder_bits=int(rng.integers(16, 21)),
        current_noise_a=float(rng.uniform(0.0, 0.01)) * peak / km,
        current_limit_a=1.4 * peak * max(1.0, J_nominal / J) / km,
        ripple=float(rng.uniform(0.0, 0.05)) * tau_c,
        ripple_per_rad=float(rng.integers(50, 200)),
        stiction=bool(rng.random() < 0.5),
        profile="random_steps",
        step_period_s=float(rng.uniform(2.0, 5.0)),
        duration_s=float(rng.integers(60, 121)),
        phi0=math.radians(rng.uniform(-30.0, 30.0)),
        v0=0.0,
        jitter_s=0.004,
        drop_fraction=0.0,
        bursts=False,
        ref_amplitude=amplitude,
        chirp_f0_hz=f0,
        chirp_f1_hz=f1,
        ctrl_bandwidth_rad_s=wc,
        ref_bandwidth_rad_s=wr,
        J_nominal=J_nominal,
        d_nominal=d * _log_uniform(rng, 0.5, 2.0),
        tau_c_ff=tau_c * float(rng.uniform(0.5, 1.2)),
        tau_u_ff=ff * tau_u,
        tau_v_ff=ff * tau_v,
        stamp_model="walk",
        peak_torque=peak,
        typical_speed=v_typ,
    )


def robot_joint_100hz_phase(seed: int) -> AxisCase:
    """``robot_joint_100hz`` with the gravity at a phase offset (tau_u*cos + tau_v*sin)."""
    return robot_joint_100hz(seed, phase_offset=True)


# --------------------------------------------------------------------------------------------
# Reference profiles
# --------------------------------------------------------------------------------------------


def reference_profile(case: AxisCase, t: FloatArray) -> FloatArray:
    """The raw reference (rad or m) at times t (s), centred on case.phi0.

    steps: square wave +-ref_amplitude, period step_period_s, + first. chirp: ref_amplitude *
    sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T))), a linear sweep f0 -> f1 over the duration T.
    random_steps: levels uniform in +-ref_amplitude (successive levels >= 0.3 amplitude apart),
    each held for U(0.4, 1.6) * step_period_s/2. paper: alternating 10 s blocks, a square wave
    +-ref_amplitude with 2 s period, then a triangle of slope +-ramp_speed and 10 s period
    starting at 0 upwards (15 deg and 5 deg/s on a rotary axis). A "table" case has no
    profile: its reference is its table (``reference_samples``).
    """
    if case.profile == TABLE_PROFILE:
        raise ValueError("a table case follows its table: pass reference=(time_s, angle)")
    amp = case.ref_amplitude
    if case.profile == "steps":
        phase = np.mod(t, case.step_period_s) / case.step_period_s
        return case.phi0 + amp * np.where(phase < 0.5, 1.0, -1.0)
    if case.profile == "chirp":
        f0, f1, dur = case.chirp_f0_hz, case.chirp_f1_hz, case.duration_s
        return case.phi0 + amp * np.sin(2.0 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t * t / dur))
    if case.profile == "random_steps":
        rng = np.random.default_rng((case.seed, 2))
        out = np.empty_like(t)
        level, t_next, start = 0.0, 0.0, 0
        while start < t.size:
            new = level
            while abs(new - level) < 0.3 * amp:
                new = float(rng.uniform(-amp, amp))
            level = new
            t_next += float(rng.uniform(0.4, 1.6)) * 0.5 * case.step_period_s
            stop = int(np.searchsorted(t, t_next, side="left"))
            out[start:stop] = level
            start = max(stop, start)
        return case.phi0 + out
    # paper
    block = np.floor(t / 10.0)
    tau = t - 10.0 * block
    square = amp * np.where(np.mod(tau, 2.0) < 1.0, 1.0, -1.0)
    s = case.ramp_speed
    tri = np.where(tau < 2.5, s * tau, np.where(tau < 7.5, s * (5.0 - tau), s * (tau - 10.0)))
    return case.phi0 + np.where(np.mod(block, 2.0) < 1.0, square, tri)


# --------------------------------------------------------------------------------------------
# Reference tables
# --------------------------------------------------------------------------------------------


def _table(time_s: ArrayLike, angle: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The table as float arrays, checked: 1-D, equal lengths >= 2, finite, times from 0 up."""
    t = np.asarray(time_s, dtype=np.float64)
    a = np.asarray(angle, dtype=np.float64)
    if t.ndim != 1 or t.shape != a.shape or t.size < 2:
        raise ValueError("a reference table is two 1-D arrays of equal length >= 2")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a))):
        raise ValueError("a reference table's times and angles must be finite")
    if t[0] != 0.0 or np.any(np.diff(t) < 0.0):
        raise ValueError("a reference table's times start at 0 (the run's start) and never fall")
    return t, a


def with_reference(case: AxisCase, time_s: ArrayLike, angle: ArrayLike) -> AxisCase:
    """The case that runs on the reference table (time_s, angle): see the module docstring.

    Profile "table"; duration n/rate_hz with n = floor(last time * rate_hz) + 1 samples (one
    at every instant k/rate_hz in [0, last time], 1e-6 of a sample of rounding allowed; at
    least MIN_TABLE_SAMPLES, else ValueError); phi0 = the first angle, v0 = 0. Every other
    field is the case's. Idempotent: a table case given its table again is unchanged.
    """
    t, a = _table(time_s, angle)
    n = math.floor(float(t[-1]) * case.rate_hz + 1e-6) + 1
    if n < MIN_TABLE_SAMPLES:
        raise ValueError(
            f"the reference table lasts {t[-1]:g} s: {n} samples at {case.rate_hz:g} Hz, "
            f"fewer than {MIN_TABLE_SAMPLES}"
        )
    return dataclasses.replace(
        case, profile=TABLE_PROFILE, duration_s=n / case.rate_hz, phi0=float(a[0]), v0=0.0
    )


def reference_samples(
    case: AxisCase, reference: Table | None = None
) -> tuple[AxisCase, FloatArray, FloatArray]:
    """(the case run, its sample instants t_k (s), its raw reference at them (rad or m)).

    Without a table: the case, k*(1/rate_hz) and ``reference_profile``. With one: the case
    ``with_reference`` makes and the table interpolated at the instants (np.interp).
    """
    if reference is not None:
        t_tab, a_tab = _table(*reference)
        case = with_reference(case, t_tab, a_tab)
    t = np.arange(case.n_samples, dtype=np.float64) * (1.0 / case.rate_hz)
    if reference is None:
        return case, t, reference_profile(case, t)
    return case, t, np.interp(t, t_tab, a_tab)


def read_reference(path: str | Path) -> tuple[FloatArray, FloatArray]:
    """A reference table from a CSV file: a header row naming the columns ``time_s`` and
    ``angle`` (others are ignored), then one row per point; blank rows are skipped."""
    with open(path, newline="") as f:
        rows = [row for row in csv.reader(f) if any(cell.strip() for cell in row)]
    header = [cell.strip() for cell in rows[0]] if rows else []
    if "time_s" not in header or "angle" not in header:
        raise ValueError(f"{path}: the header must name the columns time_s and angle")
    it, ia = header.index("time_s"), header.index("angle")
    t = np.array([float(row[it]) for row in rows[1:]])
    a = np.array([float(row[ia]) for row in rows[1:]])
    return t, a


# --------------------------------------------------------------------------------------------
# The compiled closed loop
# --------------------------------------------------------------------------------------------

# plant parameter vector layout: 1/J, d, tau_c, tau_u, tau_v, km, ripple, ripple_per_rad, and
# 1 for a rotary axis (offset on cos/sin of the angle), 0 for a linear one (constant offset)
_PJ, _PD, _PTC, _PTU, _PTV, _PKM, _PRIP, _PRPR, _PROT = range(9)
_SERIES_MAX = 0.01
"""|x| up to which cos x, sin x come from their Taylor series (error < 2e-15)."""
_C2, _C4 = -1.0 / 2.0, 1.0 / 24.0
_S3, _S5 = -1.0 / 6.0, 1.0 / 120.0
_SIXTH = 1.0 / 6.0


@njit(cache=True, error_model="numpy")
def _cos_sin(x: float) -> tuple[float, float]:
    """(cos x, sin x); a Taylor polynomial for |x| <= 0.01 (error < 2e-15), else libm."""
    if abs(x) > _SERIES_MAX:
        return math.cos(x), math.sin(x)
    x2 = x * x
    return 1.0 + x2 * (_C2 + x2 * _C4), x * (1.0 + x2 * (_S3 + x2 * _S5))


@njit(cache=True, error_model="numpy")
def _rotate(c: float, s: float, delta: float) -> tuple[float, float]:
    """(cos(a + delta), sin(a + delta)) from (cos a, sin a) by the angle-addition formulas."""
    cd, sd = _cos_sin(delta)
    return c * cd - s * sd, s * cd + c * sd


@njit(cache=True, error_model="numpy")
def _drive(delta: float, trig: Trig, cur: float, pp: FloatArray) -> float:
    """km*i - offset(phi + delta) - ripple*sin(ripple_per_rad*(phi + delta)) (N m or N).

    trig = (cos phi, sin phi, cos(r phi), sin(r phi)) at the substep's start angle phi
    ((1, 0, ...) on a linear axis, where the offset is the constant tau_u), so the stage angles
    need no libm call (angle addition with a series for the small delta). Branch-free: the
    terms that are off have zero coefficients.
    """
    cd, sd = _cos_sin(delta * pp[_PROT])
    cr, sr = _cos_sin(delta * pp[_PRPR])
    return float(
        pp[_PKM] * cur
        - pp[_PTU] * (trig[0] * cd - trig[1] * sd)
        - pp[_PTV] * (trig[1] * cd + trig[0] * sd)
        - pp[_PRIP] * (trig[3] * cr + trig[2] * sr)
    )


@njit(cache=True, error_model="numpy")
def _acc(delta: float, v: float, trig: Trig, cur: float, s: float, pp: FloatArray) -> float:
    """phi_dd (rad/s^2 or m/s^2) at phi + delta, speed v; Coulomb sign s, or sgn(v) if s == 2."""
    sv = s
    if s > 1.5:
        sv = 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)
    return float((_drive(delta, trig, cur, pp) - pp[_PD] * v - pp[_PTC] * sv) * pp[_PJ])


@njit(cache=True, error_model="numpy")
def _rk4(
    v: float, trig: Trig, cur: float, h: float, s: float, pp: FloatArray
) -> tuple[float, float]:
    """One classical RK4 step over h from (phi, v): returns (phi increment, new v).

    Coulomb sign s held over the step (s == 2: sgn(v) at every stage).
    """
    a1 = _acc(0.0, v, trig, cur, s, pp)
    v2 = v + 0.5 * h * a1
    a2 = _acc(0.5 * h * v, v2, trig, cur, s, pp)
    v3 = v + 0.5 * h * a2
    a3 = _acc(0.5 * h * v2, v3, trig, cur, s, pp)
    v4 = v + h * a3
    a4 = _acc(h * v3, v4, trig, cur, s, pp)
    h6 = h * _SIXTH
    return h6 * (v + 2.0 * v2 + 2.0 * v3 + v4), v + h6 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)


@njit(cache=True, error_model="numpy")
def _substep(
    v: float,
    stuck: bool,
    trig: Trig,
    cur: float,
    h: float,
    stiction: bool,
    pp: FloatArray,
) -> tuple[float, float, bool]:
    """Advance the plant by h: returns (phi increment, new v, stuck).

    Without stiction: RK4 with tau_c*sgn(v) evaluated at every stage. With stiction
    (Karnopp): at rest the axis stays stuck while |km*i - offset - ripple| <= tau_c, else it
    breaks away in the direction of that drive torque; while moving, the Coulomb sign is held
    over the substep and a zero crossing of the speed inside it is located (Newton on the RK4
    sub-step), the axis stopped there and then stuck or reversed for the rest of the substep.
    """
    if not stiction:
        dp, v1 = _rk4(v, trig, cur, h, 2.0, pp)
        return dp, v1, False
    tau_c = pp[_PTC]
    if stuck or v == 0.0:
        f = _drive(0.0, trig, cur, pp)
        if abs(f) <= tau_c:
            return 0.0, 0.0, True
        s = 1.0 if f > 0.0 else -1.0
        dp, v1 = _rk4(0.0, trig, cur, h, s, pp)
        if v1 * s <= 0.0:
            return 0.0, 0.0, True
        return dp, v1, False
    s = 1.0 if v > 0.0 else -1.0
    dp, v1 = _rk4(v, trig, cur, h, s, pp)
    if v1 * s > 0.0:
        return dp, v1, False
    theta = v / (v - v1)
    for _ in range(4):
        dt, vt = _rk4(v, trig, cur, theta * h, s, pp)
        at = _acc(dt, vt, trig, cur, s, pp)
        if at == 0.0:
            break
        theta = min(max(theta - vt / (at * h), 0.0), 1.0)
    dt, vt = _rk4(v, trig, cur, theta * h, s, pp)
    rest = (1.0 - theta) * h
    f = _drive(dt, trig, cur, pp)
    if abs(f) <= tau_c or rest <= 0.0:
        return dt, 0.0, True
    # reverse from rest at phi + dt for the rest of the substep
    c0, s0 = _rotate(trig[0], trig[1], pp[_PROT] * dt)
    c1, s1 = _rotate(trig[2], trig[3], pp[_PRPR] * dt)
    trig2 = (c0, s0, c1, s1)
    s2 = 1.0 if f > 0.0 else -1.0
    d2, v2 = _rk4(0.0, trig2, cur, rest, s2, pp)
    if v2 * s2 <= 0.0:
        return dt, 0.0, True
    return dt + d2, v2, False


@njit(cache=True, error_model="numpy")
def _closed_loop(
    pp: FloatArray,
    cp: FloatArray,
    r_raw: FloatArray,
    ol_current: FloatArray,
    n_sub: int,
    stiction: bool,
    record_fine: bool,
) -> tuple[
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
    FloatArray,
]:
    """The sampled closed loop (see ``simulate_case``).

    cp = [T, step, phi0, v0, J_n, d_n, tau_c_ff, tau_u_ff, tau_v_ff, wc, wr, i_lim, v_eps,
    const_offset]. ol_current (length n) replaces the controller when it is not empty.
    Returns true angle, true speed, measured angle, held current, filtered reference and its
    speed at the sample instants, and (record_fine) phi, v, i at every substep start.
    """
    n = r_raw.size
    T = cp[0]
    step = cp[1]
    phi = cp[2]
    v = cp[3]
    J_n, d_n, tc_ff, tu_ff, tv_ff = cp[4], cp[5], cp[6], cp[7], cp[8]
    wc, wr, i_lim, v_eps = cp[9], cp[10], cp[11], cp[12]
    const_off = cp[13] > 0.5
    km = pp[_PKM]
    rpr = pp[_PRPR]
    rot = pp[_PROT]
    rotary = rot > 0.5
    kp, kd, ki = wc * wc, 2.0 * wc, 0.2 * wc * wc * wc
    wf = min(4.0 * wc, 0.5 * math.pi / T)
    alpha = 1.0 - math.exp(-wf * T)
    open_loop = ol_current.size == n
    h = T / n_sub

    true_phi = np.empty(n)
    true_v = np.empty(n)
    meas = np.empty(n)
    cur = np.empty(n)
    ref_f = np.empty(n)
    ref_fd = np.empty(n)
    m_fine = n * n_sub if record_fine else 0
    fine_phi = np.empty(m_fine)
    fine_v = np.empty(m_fine)
    fine_i = np.empty(m_fine)

    stuck = stiction and v == 0.0
    rf, rfd = phi, 0.0
    y_prev = 0.0
    vhat = 0.0
    integ = 0.0
    n_pre = 8
    hp = T / n_pre
    for k in range(n):
        true_phi[k] = phi
        true_v[k] = v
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
        cur[k] = i
        # prefilter to t_k+1 (semi-implicit Euler, held raw reference)
        for _ in range(n_pre):
            rfd += hp * (wr * wr * (r_raw[k] - rf) - 2.0 * wr * rfd)
            rf += hp * rfd
        # exact trig at the sample, then rotated from substep to substep
        c0 = math.cos(phi) if rotary else 1.0
        s0 = math.sin(phi) if rotary else 0.0
        c1 = math.cos(rpr * phi)
        s1 = math.sin(rpr * phi)
        for j in range(n_sub):
            if record_fine:
                idx = k * n_sub + j
                fine_phi[idx] = phi
                fine_v[idx] = v
                fine_i[idx] = i
            dp, v, stuck = _substep(v, stuck, (c0, s0, c1, s1), i, h, stiction, pp)
            if dp != 0.0:
                phi += dp
                c0, s0 = _rotate(c0, s0, rot * dp)
                c1, s1 = _rotate(c1, s1, rpr * dp)
    return true_phi, true_v, meas, cur, ref_f, ref_fd, fine_phi, fine_v, fine_i


# --------------------------------------------------------------------------------------------
# Stamps
# --------------------------------------------------------------------------------------------


def make_stamps(case: AxisCase) -> tuple[IntArray, FloatArray]:
    """Indices k of the logged samples and their stamps (s from the start of the run).

    "mixed": stamp = k/rate + e_k, e_k ~ N(0, jitter_core_s^2) clipped to 3 std, or on a share
    jitter_uniform_fraction of the messages e_k ~ U(-jitter_s, jitter_s). "walk": a bounded
    random walk e_k in [-jitter_s, jitter_s]: 70 % of messages keep it (+-10 us), 25 % move it
    later by U(0, jitter_s/2), 5 % earlier by U(jitter_s/2, 2 jitter_s). Bursts (groups of
    2-8 consecutive messages at burst_rate_hz): all stamped at the nominal time of the group's
    last sample plus U(0, 0.3)/rate, 1 us apart. Drops: drop_fraction of the messages, in runs
    of 1-3, removed last. Uses the Generator seeded by (seed, 1).
    """
    rng = np.random.default_rng((case.seed, 1))
    n = case.n_samples
    period = 1.0 / case.rate_hz
    k = np.arange(n, dtype=np.int64)
    nominal = k * period
    if case.stamp_model == "walk":
        e = np.empty(n)
        lim = case.jitter_s
        u = rng.random(n)
        up = rng.uniform(0.0, 0.5 * lim, n)
        down = rng.uniform(0.5 * lim, 2.0 * lim, n)
        small = rng.normal(0.0, 1e-5, n).clip(-3e-5, 3e-5)
        cur = float(rng.uniform(-lim, lim))
        for j in range(n):
            if u[j] < 0.70:
                cur += small[j]
            elif u[j] < 0.95:
                cur += up[j]
            else:
                cur -= down[j]
            cur = min(max(cur, -lim), lim)
            e[j] = cur
    else:
        core = case.jitter_core_s
        e = rng.normal(0.0, 1.0, n).clip(-3.0, 3.0) * core
        uni = rng.random(n) < case.jitter_uniform_fraction
        e[uni] = rng.uniform(-case.jitter_s, case.jitter_s, int(uni.sum()))
    stamps = nominal + e
    if case.bursts and case.burst_rate_hz > 0.0:
        n_bursts = rng.poisson(case.burst_rate_hz * case.duration_s)
        for start in rng.integers(1, max(n - 10, 2), n_bursts):
            length = int(rng.integers(2, 9))
            last = min(int(start) + length - 1, n - 1)
            t_flush = nominal[last] + rng.uniform(0.0, 0.3) * period
            stamps[start : last + 1] = t_flush + 1e-6 * np.arange(last + 1 - start)
    keep = np.ones(n, dtype=bool)
    n_drop = round(case.drop_fraction * n)
    while n_drop > 0 and np.count_nonzero(~keep) < n_drop:
        need = n_drop - np.count_nonzero(~keep)
        starts = rng.integers(1, n - 1, max(int(need) // 2, 1))
        runs = rng.choice(np.array([1, 1, 1, 2, 3]), starts.size)
        for off in range(3):
            sel = runs > off
            keep[np.minimum(starts[sel] + off, n - 2)] = False
    return k[keep], stamps[keep]


# --------------------------------------------------------------------------------------------
# Simulation
# --------------------------------------------------------------------------------------------


def simulate_case(
    case: AxisCase,
    *,
    reference: Table | None = None,
    open_loop_current_a: FloatArray | float | None = None,
    high_rate: bool = False,
) -> dict[str, NDArray[Any]]:
    """Simulate the case in closed loop (or open loop) and return the log and the truth.

    Keys (arrays; angles rad or m, speeds rad/s or m/s, currents A, times s from t = 0):

    time_s, angle, current_a, sample_index
        the logged messages after drops: stamp, quantised angle at the sample instant, held
        current over the following interval plus noise, sample index k.
    true_time_s, true_angle, true_velocity, true_current_a, reference, reference_filtered,
    reference_velocity
        every sample k (k/rate_hz): true state, noise-free applied current (after clipping),
        raw profile reference, and the prefiltered reference and its speed the PID tracks.
    fine_time_s, fine_angle, fine_velocity, fine_current_a (only with high_rate)
        the state at the start of every RK4 substep and the current applied over it.

    ``reference`` (time_s, angle), a reference table, replaces the profile: the run is
    ``with_reference(case, time_s, angle)``'s (duration, start at rest on the table) and its
    raw reference the table interpolated at the sample instants (module docstring).
    ``open_loop_current_a`` (a scalar or one value per sample) replaces the controller: the
    plant is driven by that current, held over each sample period and applied as given (not
    clipped to current_limit_a). Randomness (stamps, drops, noise, random steps) comes from
    Generators seeded by (case.seed, stream): the same case gives the same arrays.
    """
    case, t, r_raw = reference_samples(case, reference)
    n = case.n_samples
    period = 1.0 / case.rate_hz
    if open_loop_current_a is None:
        ol = np.empty(0)
    else:
        ol = np.broadcast_to(np.asarray(open_loop_current_a, dtype=np.float64), (n,)).copy()
    pp = np.array(
        [
            1.0 / case.J,
            case.d,
            case.tau_c,
            case.tau_u,
            case.tau_v,
            case.km,
            case.ripple,
            case.ripple_per_rad,
            0.0 if case.offset_model == "const" else 1.0,
        ]
    )
    const = case.offset_model == "const"
    v_eps = max(0.02 * case.ref_amplitude * case.ref_bandwidth_rad_s, 1e-9)
    cp = np.array(
        [
            period,
            case.encoder_step,
            case.phi0,
            case.v0,
            case.J_nominal,
            case.d_nominal,
            case.tau_c_ff,
            case.tau_u_ff,
            0.0 if const else case.tau_v_ff,
            case.ctrl_bandwidth_rad_s,
            case.ref_bandwidth_rad_s,
            case.current_limit_a,
            v_eps,
            1.0 if const else 0.0,
        ]
    )
    n_sub = case.substeps
    phi, vel, meas, cur, ref_f, ref_fd, f_phi, f_v, f_i = _closed_loop(
        pp, cp, r_raw, ol, n_sub, case.stiction, high_rate
    )
    idx, stamps = make_stamps(case)
    rng = np.random.default_rng((case.seed, 4))
    noise = rng.normal(0.0, 1.0, n) * case.current_noise_a
    out: dict[str, NDArray[Any]] = {
        "time_s": stamps,
        "angle": meas[idx],
        "current_a": (cur + noise)[idx],
        "sample_index": idx,
        "true_time_s": t,
        "true_angle": phi,
        "true_velocity": vel,
        "true_current_a": cur,
        "reference": r_raw,
        "reference_filtered": ref_f,
        "reference_velocity": ref_fd,
    }
    if high_rate:
        out["fine_time_s"] = np.arange(n * n_sub) * (period / n_sub)
        out["fine_angle"] = f_phi
        out["fine_velocity"] = f_v
        out["fine_current_a"] = f_i
    return out


def simulate_with_reference(
    case: AxisCase, time_s: ArrayLike, angle: ArrayLike
) -> dict[str, NDArray[Any]]:
    """``simulate_case`` on the reference table (time_s, angle); the case the log describes
    (for ``to_json``, ``case_stats``) is ``with_reference(case, time_s, angle)``."""
    return simulate_case(case, reference=(time_s, angle))


def case_stats(case: AxisCase, sim: dict[str, NDArray[Any]]) -> dict[str, float]:
    """Informativeness checks: saturation share, motion both ways, tracking error, torques."""
    v = sim["true_velocity"]
    i = sim["true_current_a"]
    err = sim["true_angle"] - sim["reference_filtered"]
    span = float(np.ptp(sim["reference"])) or 1.0
    return {
        "n_messages": float(sim["time_s"].size),
        "saturated_fraction": float(np.mean(np.abs(i) >= case.current_limit_a * (1 - 1e-12))),
        "positive_speed_fraction": float(np.mean(v > 0.0)),
        "negative_speed_fraction": float(np.mean(v < 0.0)),
        "rms_tracking_error_rel": float(np.sqrt(np.mean(err * err)) / span),
        "peak_current_a": float(np.max(np.abs(i))),
        "rms_current_a": float(np.sqrt(np.mean(i * i))),
    }


# --------------------------------------------------------------------------------------------
# MCAP
# --------------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _ar1(white: FloatArray, a: float) -> FloatArray:
    """Unit-variance AR(1) process x_k = a x_(k-1) + sqrt(1 - a^2) w_k, x_0 = w_0."""
    out = np.empty_like(white)
    b = math.sqrt(1.0 - a * a)
    x = white[0] if white.size else 0.0
    for k in range(white.size):
        x = a * x + b * white[k] if k else x
        out[k] = x
    return out


def write_mcap(
    case: AxisCase,
    path: str | Path,
    sim: dict[str, NDArray[Any]] | None = None,
    *,
    reference: Table | None = None,
) -> dict[str, NDArray[Any]]:
    """Write the case's log as MCAP (stock ``mcap_ros2.writer.Writer``); return the simulation.

    Without ``sim``, the case is simulated (on the reference table ``reference`` if given);
    the file depends on the case only through its seed and rate, so a table's log is written
    as any other (and analysed with the same ``analyser_args``).

    Topic ``/joint_states``, sensor_msgs/msg/JointState in ROS 2 CDR, one message per logged
    sample in sample order: name ["axis"], position [angle], velocity [], effort [current_a],
    header.stamp = case.epoch_ns + round(time_s*1e9) ns, sequence = sample index, log_time =
    publish_time = stamp + latency, latency = 0.2-3 ms varying slowly (a smoothed random
    process per case, Generator (seed, 3)), raised where needed to keep log_time
    non-decreasing in file order (1 us after the previous message).
    """
    from mcap_ros2.writer import Writer

    if sim is None:
        sim = simulate_case(case, reference=reference)
    stamps_ns = case.epoch_ns + np.round(sim["time_s"] * 1e9).astype(np.int64)
    m = stamps_ns.size
    rng = np.random.default_rng((case.seed, 3))
    # latency: a random level plus an AR(1) process (std 0.3 ms, time constant 0.5 s) plus
    # 5 us of white noise, clipped to 0.2-3 ms
    level = rng.uniform(0.6e-3, 2.0e-3)
    a = math.exp(-1.0 / (0.5 * case.rate_hz))
    slow = _ar1(rng.normal(0.0, 1.0, m), a)
    latency = np.clip(level + 0.3e-3 * slow + rng.normal(0.0, 5e-6, m), 0.2e-3, 3e-3)
    log_ns = stamps_ns + np.round(latency * 1e9).astype(np.int64)
    ramp = 1000 * np.arange(m, dtype=np.int64)
    log_ns = np.maximum.accumulate(log_ns - ramp) + ramp
    angle = sim["angle"]
    current = sim["current_a"]
    seq = sim["sample_index"]
    with open(path, "wb") as f:
        writer = Writer(f)
        schema = writer.register_msgdef(SCHEMA_NAME, JOINT_STATE_MSGDEF)
        for j in range(m):
            sec, nsec = divmod(int(stamps_ns[j]), 1_000_000_000)
            msg = {
                "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": ""},
                "name": [JOINT_NAME],
                "position": [float(angle[j])],
                "velocity": [],
                "effort": [float(current[j])],
            }
            lt = int(log_ns[j])
            writer.write_message(
                TOPIC, schema, msg, log_time=lt, publish_time=lt, sequence=int(seq[j])
            )
        writer.finish()  # type: ignore[no-untyped-call]
    return sim


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def _describe(case: AxisCase, stats: dict[str, float], elapsed: float) -> str:
    unit = "kg" if case.kind == "linear" else "kgm2"
    return (
        f"seed {case.seed:3d} {case.kind:6s} {case.profile:12s} {case.offset_model:8s} "
        f"{case.rate_hz:6.0f} Hz {case.duration_s:5.0f} s  J={case.J:.3g} {unit} "
        f"d={case.d:.3g} tau_c={case.tau_c:.3g} tau_u={case.tau_u:+.3g} "
        f"tau_v={case.tau_v:+.3g} km={case.km:.3g}  msgs={stats['n_messages']:.0f} "
        f"sat={100 * stats['saturated_fraction']:.2f}% "
        f"err={100 * stats['rms_tracking_error_rel']:.1f}%  {elapsed:.2f} s"
    )


def generate(
    out: Path,
    n: int,
    first_seed: int = 0,
    robot: bool = False,
    quiet: bool = False,
    reference: Table | None = None,
) -> list[dict[str, Any]]:
    """Write axis-SEED.mcap for n seeds (and robot-SEED.mcap, robot-phase-SEED.mcap when
    ``robot``) and cases.json into out; return the cases.json entries. With ``reference``
    every case runs on that table (its entry is ``with_reference``'s case)."""
    out.mkdir(parents=True, exist_ok=True)
    cases: list[tuple[str, AxisCase]] = [
        (f"axis-{s}.mcap", draw_case(s)) for s in range(first_seed, first_seed + n)
    ]
    if robot:
        for s in range(first_seed, first_seed + max(1, n // 20)):
            cases.append((f"robot-{s}.mcap", robot_joint_100hz(s)))
            cases.append((f"robot-phase-{s}.mcap", robot_joint_100hz_phase(s)))
    if reference is not None:
        cases = [(name, with_reference(case, *reference)) for name, case in cases]
    entries: list[dict[str, Any]] = []
    for name, case in cases:
        t0 = time.perf_counter()
        sim = write_mcap(case, out / name, reference=reference)
        stats = case_stats(case, sim)
        elapsed = time.perf_counter() - t0
        entry = {"file": name, **case.to_json(), "stats": stats}
        entries.append(entry)
        if not quiet:
            print(_describe(case, stats, elapsed), flush=True)
    doc = {
        "generator": "benchmarks.axis_sweep",
        "model": "J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - offset(phi) - ripple",
        "topic": TOPIC,
        "cases": entries,
    }
    (out / "cases.json").write_text(json.dumps(doc, indent=1) + "\n")
    return entries


def main(argv: list[str] | None = None) -> None:
    """Command line: write the sweep's MCAP logs and cases.json."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--n", type=int, default=40, help="number of random cases")
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first case")
    parser.add_argument("--robot", action="store_true", help="also the 100 Hz robot-joint cases")
    parser.add_argument(
        "--reference",
        type=Path,
        help="CSV reference table (columns time_s, angle) that every case follows",
    )
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    table = None if args.reference is None else read_reference(args.reference)
    entries = generate(args.out, args.n, args.first_seed, robot=args.robot, reference=table)
    print(f"{len(entries)} cases in {time.perf_counter() - t0:.1f} s -> {args.out}")


if __name__ == "__main__":
    main()
