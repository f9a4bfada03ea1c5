"""Independent test data: continuous logs in which the camera configuration changes.

    .venv/bin/python -m benchmarks.continuous_logs --out DIR [--case all] [--seed 0] [--minutes 30]

The held-out oracle for segmenting a log that the logger kept writing while the camera on the
axis was swapped. Like ``benchmarks/axis_sweep.py``, whose pieces it reuses (the RK4/Karnopp
plant substep, the stamp model, the latency process, the JointState message definition), it
shares no code with ``camplat_ident`` and does not import it.

Physics (SI units, a rotary axis)::

    J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - tau_u*cos(phi)

with Karnopp stick-slip at zero speed (``stiction``). A case is a sequence of phases, each
with its own plant parameters (J, d, tau_c, tau_u); km (the motor's), the rate, the encoder
and the noise belong to the whole log.

* "move" phase: the drive is on. A PID current controller (the one of axis_sweep: gains
  from nominal J and d tuned for configuration A, prefiltered reference, friction and gravity
  feed-forward of configuration A) tracks a reference of ramps (+-5 deg/s, as in the paper,
  to +-60 deg/s), sines (0.2-1.5 Hz), steps (3-12 deg) in both directions and short stops.
  Two move phases in a row (a swap without a rest) switch the plant's parameters at the
  boundary sample while the controller keeps running with all its state (it does not know:
  a short transient follows).
* "rest" phase: the drive is off and the axis is held by its brake: the angle is constant
  (the quantised value of the angle at which the brake engaged), the commanded current is 0
  and the logged current is measurement noise only (zero-mean Gaussian, std current_noise_a).
  The move phase before a rest ends with a hold of ``settle_s`` (drive on) so that the axis
  is still when the brake engages; after a rest, the drive starts with a reset controller
  (integrator 0, prefilter at the held angle) and the brake released (a small gravity sag
  may follow). Rest phases have no plant parameters (None in the truth): the camera may be
  off the axis.

Log conventions (as in axis_sweep): sample k at t_k = k/rate_hz s from the start of the log;
angle = floor(phi(t_k)/step)*step, step = 2 pi/2**encoder_bits (not wrapped); current = the
command computed at t_k and held over [t_k, t_k+1) (plus noise); the plant's parameters of
phase p apply over samples [k_start, k_end) of that phase, so a parameter swap at t_swap acts
from the current held after sample k_swap = t_swap*rate_hz on. Stamps: t_k plus Gaussian
jitter (std stamp_jitter_s, clipped to 3 std: strictly increasing at 1 kHz), no drops.

The MCAP file has one topic ``/joint_states`` (sensor_msgs/msg/JointState, ROS 2 CDR): name
["yaw"], position [angle (rad)], velocity [], effort [current (A)], header.stamp = epoch +
stamp (ns; ``ContinuousCase.epoch_ns``), log_time = publish_time = stamp + 0.2-3 ms latency
(non-decreasing), sequence = k. No metadata or attachments: nothing tells where the
configuration changes. The truth goes beside it, in ``<stem>.truth.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from benchmarks.axis_sweep import (
    EPOCH_S,
    JOINT_STATE_MSGDEF,
    MAX_SUBSTEP_S,
    MIN_SUBSTEPS,
    SCHEMA_NAME,
    TOPIC,
    AxisCase,
    _ar1,
    _rotate,
    _substep,
    make_stamps,
)

FloatArray = NDArray[np.float64]

JOINT_NAME = "yaw"
KINDS: tuple[str, ...] = ("move", "rest")
CASES: tuple[str, ...] = ("swap_with_rest", "swap_without_rest", "no_change", "three_logs")

# plant parameter row (axis_sweep's layout): 1/J, d, tau_c, tau_u, tau_v, km, ripple,
# ripple_per_rad, rotary flag
_N_PP = 9


# --------------------------------------------------------------------------------------------
# Cases
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Phase:
    """One stretch of the log: the drive on ("move") or off with the brake on ("rest").

    J (kg m^2), d (N m s/rad), tau_c (N m), tau_u (N m; offset tau_u*cos(phi)) are the plant of
    a move phase; a rest phase has None (nothing to identify). ``label`` names the camera
    configuration ("A", "B"; "" for a rest).
    """

    duration_s: float
    kind: str
    J: float | None = None
    d: float | None = None
    tau_c: float | None = None
    tau_u: float | None = None
    label: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind {self.kind!r} not in {KINDS}")
        if not self.duration_s > 0:
            raise ValueError("duration_s must be positive")
        params = (self.J, self.d, self.tau_c, self.tau_u)
        if self.kind == "move":
            if any(p is None for p in params):
                raise ValueError("a move phase needs J, d, tau_c and tau_u")
            if not (self.J > 0 and self.d >= 0 and self.tau_c >= 0):  # type: ignore[operator]
                raise ValueError("J must be > 0 and d, tau_c >= 0")
        elif any(p is not None for p in params):
            raise ValueError("a rest phase has no plant parameters (None)")


@dataclass(frozen=True)
class Config:
    """A camera configuration on the axis: the plant parameters of its move phases (SI)."""

    label: str
    J: float
    d: float
    tau_c: float
    tau_u: float

    def move(self, duration_s: float) -> Phase:
        """A move phase of this configuration."""
        return Phase(duration_s, "move", self.J, self.d, self.tau_c, self.tau_u, self.label)


@dataclass(frozen=True)
class ContinuousCase:
    """A continuous log: phases one after the other, the logger writing throughout.

    Log-wide: km (N m/A), rate_hz, encoder_bits, current_noise_a (std of the logged current's
    noise, A), seed (random streams (seed, log_index, ...)), log_index (several logs of one
    seed: other motion and noise, another epoch). Controller: ``J_nominal``, ``d_nominal``,
    friction and gravity feed-forward ``tau_c_ff``, ``tau_u_ff`` (tuned for configuration A),
    PID bandwidth ``ctrl_bandwidth_rad_s`` (Kp = w^2, Kd = 2w, Ki = 0.2 w^3, times J_nominal),
    reference prefilter ``ref_bandwidth_rad_s``, limit ``current_limit_a``. Motion: centred on
    ``phi0`` (rad) within +-``amplitude_rad``; stops and step levels last at most
    ``max_hold_s``; a move phase followed by a rest ends with a hold of ``settle_s``.
    """

    name: str
    phases: tuple[Phase, ...]
    seed: int
    km: float = 0.1
    rate_hz: float = 1000.0
    encoder_bits: int = 17
    current_noise_a: float = 3e-3
    log_index: int = 0
    phi0: float = 0.0
    amplitude_rad: float = math.radians(30.0)
    max_hold_s: float = 0.9
    settle_s: float = 0.8
    stiction: bool = True
    J_nominal: float = 2e-3
    d_nominal: float = 1e-2
    tau_c_ff: float = 0.0
    tau_u_ff: float = 0.0
    ctrl_bandwidth_rad_s: float = 50.0
    ref_bandwidth_rad_s: float = 15.0
    current_limit_a: float = 4.0
    stamp_jitter_s: float = 2e-5

    def __post_init__(self) -> None:
        if not self.phases:
            raise ValueError("a case needs at least one phase")
        if self.phases[0].kind != "move":
            raise ValueError("the first phase must be a move phase")
        if not (self.km > 0 and self.rate_hz > 0 and self.encoder_bits >= 0):
            raise ValueError("km, rate_hz must be > 0 and encoder_bits >= 0")
        if 3.0 * self.stamp_jitter_s >= 0.5 / self.rate_hz:
            raise ValueError("stamp jitter must keep the stamps in order")

    @property
    def encoder_step(self) -> float:
        """Encoder quantum (rad); 0 means no quantisation."""
        return 2.0 * math.pi / 2.0**self.encoder_bits if self.encoder_bits > 0 else 0.0

    @property
    def phase_bounds(self) -> list[tuple[int, int]]:
        """[k_start, k_end) sample ranges of the phases (round(cumulative duration*rate))."""
        edges = np.round(np.cumsum([0.0] + [p.duration_s for p in self.phases]) * self.rate_hz)
        return [(int(a), int(b)) for a, b in itertools.pairwise(edges)]

    @property
    def n_samples(self) -> int:
        """Samples (= messages) in the log."""
        return self.phase_bounds[-1][1]

    @property
    def duration_s(self) -> float:
        """n_samples / rate_hz."""
        return self.n_samples / self.rate_hz

    @property
    def substeps(self) -> int:
        """RK4 substeps per sample (axis_sweep's rule: >= 20, step <= 100 us)."""
        return max(MIN_SUBSTEPS, math.ceil(1.0 / (self.rate_hz * MAX_SUBSTEP_S) - 1e-9))

    @property
    def epoch_ns(self) -> int:
        """Header stamp (ns) of t = 0: EPOCH_S + 1000 s*seed + 100 s*log_index."""
        return (EPOCH_S + 1000 * self.seed + 100 * self.log_index) * 1_000_000_000

    @property
    def stem(self) -> str:
        """File stem: <name>-<seed>."""
        return f"{self.name}-{self.seed}"

    def to_json(self) -> dict[str, Any]:
        """The fields as JSON-ready values."""
        return dataclasses.asdict(self)


def truth(case: ContinuousCase) -> list[dict[str, Any]]:
    """Per phase: t_start_s, t_end_s (s from t = 0, = k/rate_hz), kind, J, d, tau_c, tau_u
    (None on rest phases), km, and label, k_start, k_end (samples [k_start, k_end))."""
    out: list[dict[str, Any]] = []
    for ph, (a, b) in zip(case.phases, case.phase_bounds, strict=True):
        out.append(
            {
                "t_start_s": a / case.rate_hz,
                "t_end_s": b / case.rate_hz,
                "kind": ph.kind,
                "J": ph.J,
                "d": ph.d,
                "tau_c": ph.tau_c,
                "tau_u": ph.tau_u,
                "km": case.km,
                "label": ph.label,
                "k_start": a,
                "k_end": b,
            }
        )
    return out


def _log_uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _factor(
    rng: np.random.Generator, up: tuple[float, float], down: tuple[float, float], p_up: float
) -> float:
    """A ratio in ``up`` with probability p_up, else in ``down`` (both >= 30 % from 1)."""
    lo, hi = up if rng.random() < p_up else down
    return float(rng.uniform(lo, hi))


def draw_configs(seed: int) -> tuple[Config, Config, dict[str, Any]]:
    """Configurations A (light camera) and B (heavier) of one axis, and the log-wide fields.

    A: J = 2e-3 kg m^2, d = 1e-2 N m s/rad, tau_c = 1e-2 N m, tau_u = -1e-2 N m, each times a
    log-uniform factor in [0.8, 1.25]. B: J = (1.8-2.3) J_A; d, tau_c and tau_u each >= 30 %
    away from A's: d x1.4-2.0 (70 %) or x0.45-0.7, tau_c x1.35-1.9 (75 %) or x0.45-0.7, tau_u
    x1.5-2.5 (80 %, a larger unbalance) or x0.3-0.6 (same sign). km 0.1 N m/A, 1 kHz, encoder
    16-19 bits, current noise 2-5 mA, start angle +-20 deg. Controller tuned for A: nominal J
    x0.8-1.25 and d x0.7-1.4 of A's, friction feed-forward 0.5 tau_c(A), gravity 60-100 %
    tau_u(A). Generator seeded by (seed, 50).
    """
    rng = np.random.default_rng((seed, 50))
    a = Config(
        "A",
        J=2e-3 * _log_uniform(rng, 0.8, 1.25),
        d=1e-2 * _log_uniform(rng, 0.8, 1.25),
        tau_c=1e-2 * _log_uniform(rng, 0.8, 1.25),
        tau_u=-1e-2 * _log_uniform(rng, 0.8, 1.25),
    )
    b = Config(
        "B",
        J=a.J * float(rng.uniform(1.8, 2.3)),
        d=a.d * _factor(rng, (1.4, 2.0), (0.45, 0.7), 0.7),
        tau_c=a.tau_c * _factor(rng, (1.35, 1.9), (0.45, 0.7), 0.75),
        tau_u=a.tau_u * _factor(rng, (1.5, 2.5), (0.3, 0.6), 0.8),
    )
    fields: dict[str, Any] = {
        "km": 0.1,
        "rate_hz": 1000.0,
        "encoder_bits": int(rng.integers(16, 20)),
        "current_noise_a": float(rng.uniform(2e-3, 5e-3)),
        "phi0": math.radians(float(rng.uniform(-20.0, 20.0))),
        "J_nominal": a.J * _log_uniform(rng, 0.8, 1.25),
        "d_nominal": a.d * _log_uniform(rng, 0.7, 1.4),
        "tau_c_ff": 0.5 * a.tau_c,
        "tau_u_ff": a.tau_u * float(rng.uniform(0.6, 1.0)),
    }
    return a, b, fields


def _rest(duration_s: float) -> Phase:
    return Phase(duration_s, "rest")


def swap_with_rest(
    seed: int,
    *,
    phase_s: float = 60.0,
    rest_s: float = 10.0,
    log_index: int = 0,
    name: str = "swap_with_rest",
) -> ContinuousCase:
    """A for phase_s, drive off and brake on for rest_s (constant angle, noise current),
    then B for phase_s."""
    a, b, fields = draw_configs(seed)
    phases = (a.move(phase_s), _rest(rest_s), b.move(phase_s))
    return ContinuousCase(name, phases, seed, log_index=log_index, **fields)


def swap_without_rest(seed: int, *, phase_s: float = 60.0) -> ContinuousCase:
    """A for phase_s, then B for phase_s: the plant switches at t_swap = phase_s under the
    running controller. No stop or step level lasts 0.25 s or more (no pause to find)."""
    a, b, fields = draw_configs(seed)
    phases = (a.move(phase_s), b.move(phase_s))
    return ContinuousCase("swap_without_rest", phases, seed, log_index=1, max_hold_s=0.25, **fields)


def no_change(seed: int, minutes: float = 30.0) -> ContinuousCase:
    """Configuration A for ``minutes`` of continuous motion (stops < 1 s)."""
    a, _, fields = draw_configs(seed)
    return ContinuousCase("no_change", (a.move(60.0 * minutes),), seed, log_index=3, **fields)


def three_logs(
    seed: int, *, phase_s: float = 60.0, rest_s: float = 10.0
) -> tuple[ContinuousCase, ContinuousCase, ContinuousCase]:
    """Three logs of one axis: A only, B only, and A, rest, B (as swap_with_rest, other
    motion and noise). Same A and B (and controller tuned for A) in all three."""
    a, b, fields = draw_configs(seed)
    only_a = ContinuousCase("three_logs_A", (a.move(phase_s),), seed, log_index=4, **fields)
    only_b = ContinuousCase("three_logs_B", (b.move(phase_s),), seed, log_index=5, **fields)
    both = swap_with_rest(
        seed, phase_s=phase_s, rest_s=rest_s, log_index=6, name="three_logs_A_rest_B"
    )
    return only_a, only_b, both


def cases_by_name(name: str, seed: int, minutes: float = 30.0) -> list[ContinuousCase]:
    """The case(s) of one CLI name (or all of them for "all")."""
    if name == "all":
        return [c for n in CASES for c in cases_by_name(n, seed, minutes)]
    if name == "swap_with_rest":
        return [swap_with_rest(seed)]
    if name == "swap_without_rest":
        return [swap_without_rest(seed)]
    if name == "no_change":
        return [no_change(seed, minutes)]
    if name == "three_logs":
        return list(three_logs(seed))
    raise ValueError(f"case {name!r} not in {(*CASES, 'all')}")


# --------------------------------------------------------------------------------------------
# Motion
# --------------------------------------------------------------------------------------------


def _phase_reference(
    rng: np.random.Generator,
    n: int,
    rate: float,
    start: float,
    centre: float,
    amp: float,
    max_hold: float,
) -> FloatArray:
    """n samples of raw reference from ``start``: random ramps, sines, steps and stops.

    Segments (weights 0.3, 0.35, 0.25, 0.1): a ramp to a level >= 5 deg away in
    centre +- amp at 5 deg/s (a third of them, the paper's ramps) or 10-60 deg/s; 1-4 cycles of
    a sine from the current level, amplitude 3 deg to what fits, 0.2-1.5 Hz with peak
    acceleration <= 40 rad/s^2; 2-5 steps of 3-12 deg, each held 0.3-max_hold s (0.6-1 of
    max_hold when shorter); a stop of 0.3-max_hold s (0.6-1 of it when max_hold < 0.33 s), never
    right after steps or another stop, so that the reference is never constant for longer than
    max_hold (the final hold before a rest aside).
    """
    out = np.empty(n)
    lo, hi = centre - amp, centre + amp
    pos = min(max(start, lo), hi)
    k = 0
    deg = math.radians(1.0)

    def hold_s() -> float:
        if max_hold < 0.33:
            return float(rng.uniform(0.6, 1.0)) * max_hold
        return float(rng.uniform(0.3, max_hold))

    held = False  # the last segment ended on a hold: no stop right after it
    while k < n:
        u = rng.random()
        if held and u >= 0.9:
            u = 0.65 * rng.random()
        held = u >= 0.65
        if u < 0.3:  # ramp
            target = pos
            while abs(target - pos) < 5.0 * deg:
                target = float(rng.uniform(lo, hi))
            speed = 5.0 * deg if rng.random() < 1.0 / 3.0 else _log_uniform(rng, 10, 60) * deg
            m = max(round(abs(target - pos) / speed * rate), 1)
            seg = pos + (target - pos) * np.arange(1, m + 1) / m
            pos = target
        elif u < 0.65:  # sine from the current level
            room = min(pos - lo, hi - pos)
            if room < 3.0 * deg:  # too close to a bound: ramp back towards the centre
                target = centre + float(rng.uniform(-0.3, 0.3)) * amp
                m = max(round(abs(target - pos) / (20.0 * deg) * rate), 1)
                seg = pos + (target - pos) * np.arange(1, m + 1) / m
                pos = target
            else:
                a = float(rng.uniform(3.0 * deg, room))
                f = min(float(rng.uniform(0.2, 1.5)), math.sqrt(40.0 / a) / (2.0 * math.pi))
                cycles = int(rng.integers(1, 5))
                m = max(round(cycles / f * rate), 1)
                sign = 1.0 if rng.random() < 0.5 else -1.0
                seg = pos + sign * a * np.sin(2.0 * math.pi * f * np.arange(1, m + 1) / rate)
        elif u < 0.9:  # steps
            parts = []
            for _ in range(int(rng.integers(2, 6))):
                size = float(rng.uniform(3.0, 12.0)) * deg
                up = pos + size <= hi and (pos - size < lo or rng.random() < 0.5)
                pos = pos + size if up else pos - size
                pos = min(max(pos, lo), hi)
                parts.append(np.full(max(round(hold_s() * rate), 1), pos))
            seg = np.concatenate(parts)
        else:  # stop
            seg = np.full(max(round(hold_s() * rate), 1), pos)
        take = min(seg.size, n - k)
        out[k : k + take] = seg[:take]
        k += take
    return out


def reference(case: ContinuousCase) -> FloatArray:
    """The raw reference (rad) at every sample: random motion in move phases (each from where
    the previous one ended; a hold of settle_s at the end of one followed by a rest), the
    held level in rest phases. Generators seeded by (seed, log_index, 2, phase index)."""
    r = np.empty(case.n_samples)
    pos = case.phi0
    bounds = case.phase_bounds
    for p, (ph, (a, b)) in enumerate(zip(case.phases, bounds, strict=True)):
        if ph.kind == "rest":
            r[a:b] = pos
            continue
        rng = np.random.default_rng((case.seed, case.log_index, 2, p))
        seg = _phase_reference(
            rng, b - a, case.rate_hz, pos, case.phi0, case.amplitude_rad, case.max_hold_s
        )
        followed_by_rest = p + 1 < len(case.phases) and case.phases[p + 1].kind == "rest"
        if followed_by_rest:
            m = min(round(case.settle_s * case.rate_hz), seg.size)
            seg[seg.size - m :] = seg[seg.size - m]
        r[a:b] = seg
        pos = float(seg[-1])
    return r


# --------------------------------------------------------------------------------------------
# The closed loop with phases
# --------------------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _phased_loop(
    pp_rows: FloatArray,
    starts: NDArray[np.int64],
    moving: NDArray[np.bool_],
    cp: FloatArray,
    r_raw: FloatArray,
    n_sub: int,
    stiction: bool,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """axis_sweep's sampled PID loop, with the plant row pp_rows[p] over samples
    [starts[p], starts[p+1]) and the drive off (brake on: v = 0, phi held, current 0) in
    phases where not moving[p]. The controller state is reset when the drive comes on and kept
    across move -> move boundaries. cp = [T, step, phi0, J_n, d_n, tau_c_ff, tau_u_ff, wc, wr,
    i_lim, v_eps]. Returns true angle, true speed, quantised angle, held current, filtered
    reference and its speed at the samples."""
    n = r_raw.size
    T, step, phi = cp[0], cp[1], cp[2]
    J_n, d_n, tc_ff, tu_ff = cp[3], cp[4], cp[5], cp[6]
    wc, wr, i_lim, v_eps = cp[7], cp[8], cp[9], cp[10]
    kp, kd, ki = wc * wc, 2.0 * wc, 0.2 * wc * wc * wc
    wf = min(4.0 * wc, 0.5 * math.pi / T)
    alpha = 1.0 - math.exp(-wf * T)
    h = T / n_sub
    n_pre = 8
    hp = T / n_pre

    true_phi = np.empty(n)
    true_v = np.empty(n)
    meas = np.empty(n)
    cur = np.empty(n)
    ref_f = np.empty(n)
    ref_fd = np.empty(n)

    v = 0.0
    stuck = stiction
    rf, rfd, y_prev, vhat, integ = phi, 0.0, 0.0, 0.0, 0.0
    p = -1
    on = False
    pp = pp_rows[0]
    for k in range(n):
        if k == starts[p + 1]:
            p += 1
            pp = pp_rows[p]
            if moving[p] and not on:  # drive on: reset the controller, release the brake
                rf, rfd, vhat, integ = phi, 0.0, 0.0, 0.0
                y_prev = math.floor(phi / step) * step if step > 0.0 else phi
                stuck = stiction
            if not moving[p]:  # brake on
                v = 0.0
            on = moving[p]
        true_phi[k] = phi
        true_v[k] = v
        y = math.floor(phi / step) * step if step > 0.0 else phi
        meas[k] = y
        if not on:
            cur[k] = 0.0
            ref_f[k] = phi
            ref_fd[k] = 0.0
            continue
        vhat += alpha * ((y - y_prev) / T - vhat)
        y_prev = y
        rfdd = wr * wr * (r_raw[k] - rf) - 2.0 * wr * rfd
        ref_f[k] = rf
        ref_fd[k] = rfd
        e = rf - y
        u = J_n * (rfdd + kp * e + kd * (rfd - vhat) + ki * integ) + d_n * rfd
        u += tc_ff * math.tanh(rfd / v_eps) + tu_ff * math.cos(rf)
        i_un = u / pp[5]
        i = min(max(i_un, -i_lim), i_lim)
        if abs(i_un) < i_lim or e * i_un < 0.0:
            integ += e * T
        cur[k] = i
        for _ in range(n_pre):
            rfd += hp * (wr * wr * (r_raw[k] - rf) - 2.0 * wr * rfd)
            rf += hp * rfd
        c0, s0 = math.cos(phi), math.sin(phi)
        for _ in range(n_sub):
            dp, v, stuck = _substep(v, stuck, (c0, s0, 1.0, 0.0), i, h, stiction, pp)
            if dp != 0.0:
                phi += dp
                c0, s0 = _rotate(c0, s0, dp)
    return true_phi, true_v, meas, cur, ref_f, ref_fd


def _plant_rows(case: ContinuousCase) -> FloatArray:
    rows = np.zeros((len(case.phases), _N_PP))
    for p, ph in enumerate(case.phases):
        if ph.kind == "move":
            rows[p] = [1.0 / ph.J, ph.d, ph.tau_c, ph.tau_u, 0.0, case.km, 0.0, 0.0, 1.0]  # type: ignore[operator]
        else:
            rows[p, 0], rows[p, 5], rows[p, 8] = 1.0, case.km, 1.0
    return rows


def _stamps(case: ContinuousCase) -> tuple[NDArray[np.int64], FloatArray]:
    """axis_sweep.make_stamps ("mixed", Gaussian core only, no drops or bursts)."""
    carrier = AxisCase(
        seed=100 * case.seed + case.log_index,
        rate_hz=case.rate_hz,
        duration_s=case.n_samples / case.rate_hz,
        jitter_s=3.0 * case.stamp_jitter_s,
        jitter_core_s=case.stamp_jitter_s,
    )
    idx, stamps = make_stamps(carrier)
    if idx.size != case.n_samples:
        raise RuntimeError("stamp model dropped messages")
    return idx, stamps


def simulate(case: ContinuousCase) -> dict[str, NDArray[Any]]:
    """Simulate the whole log. Keys (one value per sample; s, rad, rad/s, A):

    time_s (stamp from t = 0), angle (quantised), current_a (held command + noise),
    sample_index, true_time_s (k/rate_hz), true_angle, true_velocity, true_current_a (noise
    free), reference (raw), reference_filtered, reference_velocity, phase (index per sample).
    """
    n = case.n_samples
    bounds = case.phase_bounds
    starts = np.array([a for a, _ in bounds] + [n, n + 1], dtype=np.int64)
    moving = np.array([ph.kind == "move" for ph in case.phases], dtype=np.bool_)
    r_raw = reference(case)
    period = 1.0 / case.rate_hz
    v_eps = max(0.02 * case.amplitude_rad * case.ref_bandwidth_rad_s, 1e-9)
    cp = np.array(
        [
            period,
            case.encoder_step,
            case.phi0,
            case.J_nominal,
            case.d_nominal,
            case.tau_c_ff,
            case.tau_u_ff,
            case.ctrl_bandwidth_rad_s,
            case.ref_bandwidth_rad_s,
            case.current_limit_a,
            v_eps,
        ]
    )
    phi, vel, meas, cur, ref_f, ref_fd = _phased_loop(
        _plant_rows(case), starts, moving, cp, r_raw, case.substeps, case.stiction
    )
    idx, stamps = _stamps(case)
    rng = np.random.default_rng((case.seed, case.log_index, 4))
    noise = rng.normal(0.0, 1.0, n) * case.current_noise_a
    phase = np.repeat(np.arange(len(bounds)), [b - a for a, b in bounds])
    return {
        "time_s": stamps,
        "angle": meas[idx],
        "current_a": (cur + noise)[idx],
        "sample_index": idx,
        "true_time_s": np.arange(n) * period,
        "true_angle": phi,
        "true_velocity": vel,
        "true_current_a": cur,
        "reference": r_raw,
        "reference_filtered": ref_f,
        "reference_velocity": ref_fd,
        "phase": phase,
    }


# --------------------------------------------------------------------------------------------
# MCAP
# --------------------------------------------------------------------------------------------

# sensor_msgs/msg/JointState with one joint of a 3-letter name, velocity [], in ROS 2 CDR
# (little endian): 4-byte encapsulation header, then offsets from the buffer's start
_CDR_FIELDS: tuple[tuple[str, str, int], ...] = (
    ("enc", "<u4", 0),  # encapsulation: bytes 00 01 00 00 (CDR little endian)
    ("sec", "<i4", 4),  # header.stamp
    ("nsec", "<u4", 8),
    ("frame_len", "<u4", 12),  # frame_id "": length 1 (the terminating zero), 3 bytes pad
    ("name_n", "<u4", 20),  # name: one string of length 4 ("yaw" and its zero)
    ("name_len", "<u4", 24),
    ("name", "S4", 28),
    ("pos_n", "<u4", 32),  # position: one float64 (8-aligned after the header)
    ("pos", "<f8", 36),
    ("vel_n", "<u4", 44),  # velocity: empty
    ("eff_n", "<u4", 48),  # effort: one float64
    ("eff", "<f8", 52),
)
_CDR = np.dtype(
    {
        "names": [f[0] for f in _CDR_FIELDS],
        "formats": [f[1] for f in _CDR_FIELDS],
        "offsets": [f[2] for f in _CDR_FIELDS],
        "itemsize": 60,
    }
)


def encode_joint_states(
    stamps_ns: NDArray[np.int64], angle: FloatArray, current: FloatArray
) -> NDArray[np.uint8]:
    """The CDR payloads (one 60-byte row per message) of JointState messages with name
    ["yaw"], position [angle], velocity [], effort [current], header.stamp = stamps_ns and
    frame_id "" (byte-for-byte what mcap_ros2's serializer writes)."""
    m = stamps_ns.size
    buf = np.zeros(m, dtype=_CDR)
    buf["enc"] = 0x100  # bytes 00 01 00 00: CDR little endian, no options
    sec, nsec = np.divmod(stamps_ns, 1_000_000_000)
    buf["sec"] = sec
    buf["nsec"] = nsec
    buf["frame_len"] = 1  # "" and its terminating zero
    buf["name_n"] = 1
    buf["name_len"] = len(JOINT_NAME) + 1
    buf["name"] = JOINT_NAME.encode()
    buf["pos_n"] = 1
    buf["pos"] = angle
    buf["eff_n"] = 1
    buf["eff"] = current
    return buf.view(np.uint8).reshape(m, 60)


def log_times_ns(case: ContinuousCase, stamps_ns: NDArray[np.int64]) -> NDArray[np.int64]:
    """log_time = stamp + latency (axis_sweep's: a level 0.6-2 ms plus an AR(1) process of std
    0.3 ms and 0.5 s time constant plus 5 us white, clipped to 0.2-3 ms), raised to keep it
    increasing by >= 1 us in file order. Generator (seed, log_index, 3)."""
    m = stamps_ns.size
    rng = np.random.default_rng((case.seed, case.log_index, 3))
    level = rng.uniform(0.6e-3, 2.0e-3)
    slow = _ar1(rng.normal(0.0, 1.0, m), math.exp(-1.0 / (0.5 * case.rate_hz)))
    latency = np.clip(level + 0.3e-3 * slow + rng.normal(0.0, 5e-6, m), 0.2e-3, 3e-3)
    log_ns = stamps_ns + np.round(latency * 1e9).astype(np.int64)
    ramp = 1000 * np.arange(m, dtype=np.int64)
    return np.asarray(np.maximum.accumulate(log_ns - ramp) + ramp, dtype=np.int64)


def write_case(
    case: ContinuousCase, path: str | Path, sim: dict[str, NDArray[Any]] | None = None
) -> dict[str, NDArray[Any]]:
    """Write the case's log as one MCAP file (mcap's stock Writer, zstd chunks, ros2 profile;
    CDR payloads from ``encode_joint_states``); return the simulation. No metadata record."""
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    if sim is None:
        sim = simulate(case)
    stamps_ns = case.epoch_ns + np.round(sim["time_s"] * 1e9).astype(np.int64)
    log_ns = log_times_ns(case, stamps_ns).tolist()
    payload = encode_joint_states(stamps_ns, sim["angle"], sim["current_a"]).tobytes()
    seq = sim["sample_index"].tolist()
    with open(path, "wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="benchmarks.continuous_logs")
        schema = writer.register_schema(
            SCHEMA_NAME, SchemaEncoding.ROS2, JOINT_STATE_MSGDEF.encode()
        )
        channel = writer.register_channel(TOPIC, MessageEncoding.CDR, schema)
        add = writer.add_message
        for j, lt in enumerate(log_ns):
            add(
                channel,
                log_time=lt,
                data=payload[60 * j : 60 * j + 60],
                publish_time=lt,
                sequence=seq[j],
            )
        writer.finish()  # type: ignore[no-untyped-call]
    return sim


def truth_document(case: ContinuousCase, file_name: str) -> dict[str, Any]:
    """What ``<stem>.truth.json`` holds: the file, its epoch, the phases' truth, the case."""
    return {
        "generator": "benchmarks.continuous_logs",
        "model": "J*phi_dd = km*i - d*phi_d - tau_c*sgn(phi_d) - tau_u*cos(phi)",
        "file": file_name,
        "topic": TOPIC,
        "joint": JOINT_NAME,
        "epoch_ns": case.epoch_ns,
        "n_messages": case.n_samples,
        "duration_s": case.duration_s,
        "km": case.km,
        "phases": truth(case),
        "case": case.to_json(),
    }


def write_with_truth(case: ContinuousCase, out: Path) -> tuple[Path, dict[str, NDArray[Any]]]:
    """Write out/<stem>.mcap and out/<stem>.truth.json; return the MCAP path and the sim."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{case.stem}.mcap"
    sim = write_case(case, path)
    doc = truth_document(case, path.name)
    (out / f"{case.stem}.truth.json").write_text(json.dumps(doc, indent=1) + "\n")
    return path, sim


# --------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> None:
    """Command line: write the chosen cases' MCAP logs and truth files."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--case", default="all", choices=[*CASES, "all"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--minutes", type=float, default=30.0, help="length of no_change")
    args = parser.parse_args(argv)
    for case in cases_by_name(args.case, args.seed, args.minutes):
        t0 = time.perf_counter()
        path, _ = write_with_truth(case, args.out)
        kinds = " ".join(f"{p.kind}{p.label}:{p.duration_s:g}s" for p in case.phases)
        print(
            f"{path.name}: {case.n_samples} messages ({kinds}) {time.perf_counter() - t0:.1f} s",
            flush=True,
        )


if __name__ == "__main__":
    main()
