"""The independent test-data generator (benchmarks/axis_sweep.py) against closed-form oracles.

(a) open loop, no friction/offset/ripple/quantisation: the exponential solution of
    J*phi_dd = km*i - d*phi_d; with Coulomb friction and stiction: the stopping point.
(b) torque balance on the true substep signals of a closed-loop run with every term on.
(c) encoder quantisation; (d) stamp statistics; (e) MCAP round trip with the stock decoder;
(f) the ranges of draw_case over seeds 0..59.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from benchmarks.axis_sweep import (
    PROFILES,
    RATES_HZ,
    AxisCase,
    FloatArray,
    case_stats,
    draw_case,
    make_stamps,
    robot_joint_100hz,
    robot_joint_100hz_phase,
    simulate_case,
    write_mcap,
)

SEEDS = range(60)


def _plain(**kw: object) -> AxisCase:
    """A rotary axis with only inertia and viscous friction, no encoder quantisation."""
    base: dict[str, object] = {
        "seed": 7,
        "J": 2e-3,
        "d": 0.05,
        "tau_c": 0.0,
        "tau_u": 0.0,
        "km": 0.1,
        "rate_hz": 500.0,
        "encoder_bits": 0,
        "duration_s": 2.0,
        "phi0": 0.3,
        "v0": -1.5,
    }
    base.update(kw)
    return AxisCase(**base)  # type: ignore[arg-type]


# ---- (a) open loop against the closed form ------------------------------------------------


def test_open_loop_constant_current_is_the_exponential_solution() -> None:
    case = _plain()
    i0 = 0.8
    sim = simulate_case(case, open_loop_current_a=i0)
    t = sim["true_time_s"]
    tau = case.J / case.d
    v_inf = case.km * i0 / case.d
    decay = np.exp(-t / tau)
    phi = case.phi0 + v_inf * t + (case.v0 - v_inf) * tau * (1.0 - decay)
    vel = v_inf + (case.v0 - v_inf) * decay
    assert np.max(np.abs(sim["true_angle"] - phi)) <= 1e-8 * np.max(np.abs(phi))
    assert np.max(np.abs(sim["true_velocity"] - vel)) <= 1e-8 * np.max(np.abs(vel))
    # no quantisation, no noise: the log is the truth at the kept samples
    k = sim["sample_index"]
    np.testing.assert_array_equal(sim["angle"], sim["true_angle"][k])
    np.testing.assert_array_equal(sim["current_a"], np.full(k.size, i0))


def test_open_loop_linear_axis_constant_offset() -> None:
    case = _plain(
        kind="linear",
        offset_model="const",
        J=5.0,
        d=40.0,
        tau_u=-3.0,
        km=20.0,
        encoder_resolution=0.0,
        phi0=0.1,
        v0=0.2,
    )
    i0 = 0.5
    sim = simulate_case(case, open_loop_current_a=i0)
    t = sim["true_time_s"]
    tau = case.J / case.d
    v_inf = (case.km * i0 - case.tau_u) / case.d
    phi = case.phi0 + v_inf * t + (case.v0 - v_inf) * tau * (1.0 - np.exp(-t / tau))
    assert np.max(np.abs(sim["true_angle"] - phi)) <= 1e-8 * np.max(np.abs(phi))


@pytest.mark.parametrize("stiction", [False, True])
def test_coulomb_deceleration_stops_where_the_closed_form_says(stiction: bool) -> None:
    """i = 0, v0 > 0: v = (v0 + c/d) e^(-t/tau) - c/d until it stops at t* = tau ln(1 + d v0/c)."""
    case = _plain(tau_c=0.02, v0=3.0, stiction=stiction, duration_s=1.0)
    sim = simulate_case(case, open_loop_current_a=0.0)
    t = sim["true_time_s"]
    tau = case.J / case.d
    vc = case.tau_c / case.d
    t_stop = tau * math.log(1.0 + case.v0 / vc)
    phi_stop = case.phi0 + (case.v0 + vc) * tau * (1.0 - math.exp(-t_stop / tau)) - vc * t_stop
    moving = t < t_stop - 1e-3
    phi = case.phi0 + (case.v0 + vc) * tau * (1.0 - np.exp(-t / tau)) - vc * t
    scale = abs(phi_stop - case.phi0)
    assert np.max(np.abs(sim["true_angle"][moving] - phi[moving])) <= 1e-8 * scale
    after = t > t_stop + 1e-3
    if stiction:  # Karnopp: stopped exactly at the closed-form point and stuck there
        np.testing.assert_allclose(sim["true_angle"][after], phi_stop, rtol=0, atol=1e-9 * scale)
        assert np.all(sim["true_velocity"][after] == 0.0)
    else:  # plain sgn(v): chatters at the stop (speed within ~ tau_c/J * h), creeps slowly
        h = 1.0 / (case.rate_hz * case.substeps)
        assert np.max(np.abs(sim["true_velocity"][after])) <= 2.0 * case.tau_c / case.J * h
        np.testing.assert_allclose(sim["true_angle"][after], phi_stop, atol=1e-4 * scale)


def test_stiction_holds_below_breakaway_and_moves_above() -> None:
    case = _plain(tau_c=0.02, v0=0.0, stiction=True, duration_s=0.5)
    below = simulate_case(case, open_loop_current_a=0.95 * case.tau_c / case.km)
    assert np.all(below["true_angle"] == case.phi0)
    above = simulate_case(case, open_loop_current_a=1.05 * case.tau_c / case.km)
    assert above["true_angle"][-1] > case.phi0


# ---- (b) torque balance on the true high-rate signals --------------------------------------


def _offset(case: AxisCase, phi: FloatArray) -> FloatArray:
    if case.offset_model == "const":
        return np.full_like(phi, case.tau_u)
    return np.asarray(case.tau_u * np.cos(phi) + case.tau_v * np.sin(phi), dtype=np.float64)


@pytest.mark.parametrize("stiction", [False, True])
def test_torque_balance_on_the_true_substep_signals(stiction: bool) -> None:
    base = draw_case(3)
    case = dataclasses.replace(
        base,
        kind="rotary",
        offset_model="harmonic",
        tau_u=0.7 * base.tau_c,
        tau_v=-0.5 * base.tau_c,
        ripple=0.05 * base.tau_c,
        ripple_per_rad=24.0,
        encoder_bits=14,
        stiction=stiction,
        duration_s=4.0,
    )
    sim = simulate_case(case, high_rate=True)
    n_sub = case.substeps
    h = 1.0 / (case.rate_hz * n_sub)
    phi, v, i = sim["fine_angle"], sim["fine_velocity"], sim["fine_current_a"]
    j = np.arange(2, v.size - 2)
    # 4th-order central difference inside one sample interval (the current is held there)
    inside = (j % n_sub >= 2) & (j % n_sub <= n_sub - 3)
    acc = (-v[j + 2] + 8.0 * v[j + 1] - 8.0 * v[j - 1] + v[j - 2]) / (12.0 * h)
    same_sign = np.abs(np.sign(v[j - 2]) + np.sign(v[j + 2])) == 2.0
    moving = inside & same_sign & (np.abs(v[j]) > 1e-3 * np.max(np.abs(v)))
    assert moving.mean() > 0.3
    lhs = (
        case.J * acc
        + case.d * v[j]
        + case.tau_c * np.sign(v[j])
        + _offset(case, phi[j])
        + case.ripple * np.sin(case.ripple_per_rad * phi[j])
    )
    rhs = case.km * i[j]
    scale = np.max(np.abs(rhs))
    resid = np.abs(lhs - rhs)[moving]
    assert np.max(resid) <= 1e-6 * scale
    # ... and the sampled truth is the substep signal at the sample instants
    np.testing.assert_array_equal(sim["true_angle"], phi[::n_sub])
    np.testing.assert_array_equal(sim["true_current_a"], i[::n_sub])


# ---- (c) quantisation ---------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_logged_angle_is_a_multiple_of_the_encoder_step(seed: int) -> None:
    case = dataclasses.replace(draw_case(seed), duration_s=3.0)
    sim = simulate_case(case)
    step = case.encoder_step
    counts = sim["angle"] / step
    np.testing.assert_allclose(counts, np.round(counts), rtol=0, atol=1e-6)
    true = sim["true_angle"][sim["sample_index"]]
    err = true - sim["angle"]  # floor: 0 <= true - logged < step
    assert np.all(err >= -1e-12 * np.abs(true).max()) and np.all(err < step * (1 + 1e-9))
    assert np.unique(np.round(counts)).size > 10


# ---- (d) stamps ---------------------------------------------------------------------------


def test_stamp_median_interval_is_the_sample_period() -> None:
    for seed in SEEDS:
        case = draw_case(seed)
        k, stamps = make_stamps(case)
        period = 1.0 / case.rate_hz
        med = float(np.median(np.diff(stamps)))
        assert abs(med - period) <= 1e-3 * period, (seed, med * case.rate_hz)
        assert 1.0 - k.size / case.n_samples <= case.drop_fraction + 0.005
        if not case.bursts:
            assert np.max(np.abs(stamps - k * period)) <= case.jitter_s + 1e-12


@pytest.mark.parametrize("make", [robot_joint_100hz, robot_joint_100hz_phase])
def test_robot_joint_stamp_intervals_span_2_to_12_ms(make: object) -> None:
    for seed in range(3):
        case = make(seed)  # type: ignore[operator]
        assert case.rate_hz == 100.0
        k, stamps = make_stamps(case)
        dt = np.diff(stamps)
        assert abs(float(np.median(dt)) - 0.010) <= 5e-5
        assert 0.0019 <= dt.min() < 0.003 and 0.011 < dt.max() <= 0.0121
        assert np.max(np.abs(stamps - k * 0.01)) <= 0.004 + 1e-12


def test_robot_joint_cases() -> None:
    grav = robot_joint_100hz(1)
    phase = robot_joint_100hz_phase(1)
    assert grav.offset_model == "cos" and grav.tau_v == 0.0
    assert phase.offset_model == "harmonic" and phase.tau_v != 0.0
    assert math.hypot(phase.tau_u, phase.tau_v) == pytest.approx(abs(grav.tau_u))
    for case in (grav, phase):
        assert 0.5 <= case.J <= 20.0
        assert abs(case.tau_u) + abs(case.tau_v) > 3.0 * case.tau_c
        sim = simulate_case(dataclasses.replace(case, duration_s=20.0))
        stats = case_stats(case, sim)
        assert stats["saturated_fraction"] < 0.02
        assert stats["rms_tracking_error_rel"] < 0.1
        assert np.ptp(sim["true_angle"]) > math.radians(30.0)


# ---- (e) MCAP round trip --------------------------------------------------------------------


def test_mcap_decodes_with_the_stock_decoder(tmp_path: Path) -> None:
    case = dataclasses.replace(
        draw_case(5),
        duration_s=2.0,
        drop_fraction=0.01,
        bursts=True,
        burst_rate_hz=2.0,
        current_noise_a=0.01,
    )
    path = tmp_path / "axis.mcap"
    sim = write_mcap(case, path)
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        assert [c.topic for c in summary.channels.values()] == ["/joint_states"]
        assert [s.name for s in summary.schemas.values()] == ["sensor_msgs/msg/JointState"]
        assert not list(reader.iter_metadata())
        rows = [
            (
                msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec,
                m.log_time,
                m.publish_time,
                m.sequence,
                msg.name,
                msg.position,
                msg.velocity,
                msg.effort,
            )
            for _, _, m, msg in reader.iter_decoded_messages(log_time_order=False)
        ]
    stamp_ns = np.array([r[0] for r in rows], dtype=np.int64)
    log_ns = np.array([r[1] for r in rows], dtype=np.int64)
    assert len(rows) == sim["time_s"].size
    np.testing.assert_allclose((stamp_ns - case.epoch_ns) * 1e-9, sim["time_s"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal([r[5][0] for r in rows], sim["angle"])
    np.testing.assert_array_equal([r[7][0] for r in rows], sim["current_a"])
    np.testing.assert_array_equal([r[3] for r in rows], sim["sample_index"])
    assert all(r[4] == ["axis"] and len(r[6]) == 0 and len(r[5]) == 1 for r in rows)
    assert all(r[1] == r[2] for r in rows)
    latency = (log_ns - stamp_ns) * 1e-9
    assert latency.min() >= 0.2e-3 and np.mean(latency <= 3e-3) > 0.99
    assert np.all(np.diff(log_ns) > 0)


# ---- (f) draw_case ranges -------------------------------------------------------------------


def test_draw_case_spans_the_stated_ranges() -> None:
    cases = [draw_case(s) for s in SEEDS]
    assert cases[4] == draw_case(4)  # deterministic
    rot = [c for c in cases if c.kind == "rotary"]
    lin = [c for c in cases if c.kind == "linear"]
    assert 6 <= len(lin) <= 20
    j_rot = np.array([c.J for c in rot])
    assert j_rot.min() >= 1e-4 and j_rot.max() <= 1.0
    assert j_rot.min() < 5e-4 and j_rot.max() > 0.2
    assert all(1.0 <= c.J <= 200.0 and c.offset_model == "const" for c in lin)
    assert all(c.offset_model in ("cos", "harmonic") for c in rot)
    assert 3 <= sum(c.offset_model == "harmonic" for c in rot) <= 20
    assert all(c.tau_v == 0.0 for c in cases if c.offset_model != "harmonic")
    rates = [c.rate_hz for c in cases]
    assert set(rates) == set(RATES_HZ)
    assert np.mean(np.array(rates) >= 500) > 0.6
    bits = [c.encoder_bits for c in rot]
    assert min(bits) >= 12 and max(bits) <= 20 and len(set(bits)) >= 6
    assert all(1e-7 <= c.encoder_resolution <= 1e-5 for c in lin)
    assert {c.profile for c in cases} == set(PROFILES)
    km_rot = np.array([c.km for c in rot])
    assert km_rot.min() >= 0.02 and km_rot.max() <= 2.0
    assert km_rot.min() < 0.05 and km_rot.max() > 1.0
    for c in cases:
        assert 20.0 <= c.duration_s <= 120.0
        assert c.d > 0 and c.tau_c > 0 and c.current_limit_a > 0
        assert abs(c.tau_u) <= 1.5 * c.tau_c and abs(c.tau_v) <= 1.5 * c.tau_c
        friction = c.tau_c + c.d * c.typical_speed
        assert 0.05 <= friction / c.peak_torque <= 0.4
        assert 0.3 <= c.d * c.typical_speed / c.tau_c <= 3.0
        assert 0.0 <= c.jitter_s <= 0.8 / c.rate_hz and 0.0 <= c.drop_fraction <= 0.02
        assert 0.0 <= c.ripple <= 0.05 * c.tau_c
        assert 0.5 <= c.J_nominal / c.J <= 2.0
        i_typ = (friction + abs(c.tau_u) + abs(c.tau_v)) / c.km
        assert c.current_noise_a <= 0.02 * 0.5 * i_typ
        assert set(c.truth()) == {"J", "d", "tau_c", "tau_u", "tau_v", "km"}
    assert any(c.stiction for c in cases) and not all(c.stiction for c in cases)
    assert any(c.bursts for c in cases) and any(c.ripple > 0 for c in cases)
    assert any(c.tau_u > 0 for c in cases) and any(c.tau_u < 0 for c in cases)
    assert any(c.current_noise_a == 0 for c in cases)


@pytest.mark.parametrize("seed", [0, 6, 9, 14, 20])
def test_drawn_cases_move_both_ways_and_stay_feasible(seed: int) -> None:
    case = dataclasses.replace(draw_case(seed), duration_s=20.0)
    sim = simulate_case(case)
    stats = case_stats(case, sim)
    assert stats["positive_speed_fraction"] > 0.05 and stats["negative_speed_fraction"] > 0.05
    assert stats["saturated_fraction"] < 0.02
    assert stats["rms_tracking_error_rel"] < 0.15
    acc = np.diff(sim["true_velocity"]) * case.rate_hz
    assert np.max(np.abs(acc)) * case.J > 0.3 * case.peak_torque * 0.5
