"""The independent test-data generator (benchmarks/axis_sweep.py) against closed-form oracles.

(a) open loop, no friction/offset/ripple/quantisation: the exponential solution of
    J*phi_dd = km*i - d*phi_d; with Coulomb friction and stiction: the stopping point.
(b) torque balance on the true substep signals of a closed-loop run with every term on.
(c) encoder quantisation; (d) stamp statistics; (e) MCAP round trip with the stock decoder;
(f) the ranges of draw_case over seeds 0..59; (g) reference tables: a case's own profile as a
table is the case bit for bit, a table sets the run's duration and initial state, a slow
sinusoid is tracked after the prefilter's delay.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from benchmarks.axis_sweep import (
    MIN_TABLE_SAMPLES,
    PROFILES,
    RATES_HZ,
    TABLE_PROFILE,
    AxisCase,
    FloatArray,
    case_stats,
    draw_case,
    main,
    make_stamps,
    read_reference,
    reference_profile,
    robot_joint_100hz,
    robot_joint_100hz_phase,
    simulate_case,
    simulate_with_reference,
    with_reference,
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


# ---- (g) reference tables -------------------------------------------------------------------


def _on_its_start(seed: int, duration_s: float = 2.0) -> AxisCase:
    """A drawn case that starts at rest on its reference: a chirp (r(0) = phi0), v0 = 0."""
    return dataclasses.replace(draw_case(seed), profile="chirp", v0=0.0, duration_s=duration_s)


def _own_table(case: AxisCase) -> tuple[FloatArray, FloatArray]:
    """The case's reference profile sampled at its sample instants, as a table."""
    t = np.arange(case.n_samples) * (1.0 / case.rate_hz)
    return t, reference_profile(case, t)


@pytest.mark.parametrize("seed", [0, 3, 5])  # 3 is a linear axis, 5 runs at 2 kHz
def test_own_profile_as_a_table_is_the_case_bit_for_bit(seed: int, tmp_path: Path) -> None:
    case = _on_its_start(seed)
    t, r = _own_table(case)
    assert r[0] == case.phi0
    assert with_reference(case, t, r) == dataclasses.replace(case, profile=TABLE_PROFILE)
    plain = simulate_case(case)
    table = simulate_with_reference(case, t, r)
    assert table.keys() == plain.keys()
    for key, value in plain.items():
        assert np.array_equal(table[key], value), key
    # ... and the MCAP file is the same, byte for byte
    write_mcap(case, tmp_path / "plain.mcap")
    write_mcap(case, tmp_path / "table.mcap", reference=(t, r))
    assert (tmp_path / "plain.mcap").read_bytes() == (tmp_path / "table.mcap").read_bytes()


def test_a_table_sets_the_duration_and_starts_at_rest_on_it() -> None:
    case = draw_case(6)  # steps: its own run starts off its reference, at phi0
    assert case.duration_s >= 20.0
    rate = case.rate_hz
    t_last = 1.2345  # not on the sample grid
    tab_t = np.array([0.0, 0.4, 0.4, t_last])  # a repeated time: a step at 0.4 s
    tab_a = case.phi0 + np.array([0.1, -0.05, 0.08, 0.02])
    run = with_reference(case, tab_t, tab_a)
    n = math.floor(t_last * rate) + 1  # every sample instant in [0, t_last]
    assert run.n_samples == n and run.duration_s == n / rate
    assert (run.phi0, run.v0, run.profile) == (tab_a[0], 0.0, TABLE_PROFILE)
    assert dataclasses.replace(run, duration_s=case.duration_s, phi0=case.phi0, v0=case.v0) == (
        dataclasses.replace(case, profile=TABLE_PROFILE)
    )
    assert with_reference(run, tab_t, tab_a) == run  # idempotent
    sim = simulate_with_reference(case, tab_t, tab_a)
    tt = sim["true_time_s"]
    assert tt.size == n and tt[-1] <= t_last < tt[-1] + 1.0 / rate
    np.testing.assert_array_equal(sim["reference"], np.interp(tt, tab_t, tab_a))
    assert sim["true_angle"][0] == tab_a[0] and sim["true_velocity"][0] == 0.0
    assert sim["reference_filtered"][0] == tab_a[0]
    # the log is the table run's: its stamps and drops drawn over n samples
    idx, stamps = make_stamps(run)
    np.testing.assert_array_equal(sim["sample_index"], idx)
    np.testing.assert_array_equal(sim["time_s"], stamps)
    assert idx.max() < n
    # a table longer than the drawn duration lengthens the run alike
    short = dataclasses.replace(case, duration_s=0.5)
    longer = simulate_with_reference(short, np.array([0.0, 1.0]), np.array([0.0, 0.1]))
    assert longer["true_time_s"].size == round(rate) + 1


def test_bad_tables_are_refused() -> None:
    case = draw_case(0)
    period = 1.0 / case.rate_hz
    with pytest.raises(ValueError, match="start at 0"):
        with_reference(case, [0.1, 1.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="never fall"):
        with_reference(case, [0.0, 1.0, 0.5], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        with_reference(case, [0.0, 1.0], [0.0, np.nan])
    with pytest.raises(ValueError, match="equal length"):
        with_reference(case, [0.0, 1.0], [0.0])
    with pytest.raises(ValueError, match=f"fewer than {MIN_TABLE_SAMPLES}"):
        with_reference(case, [0.0, (MIN_TABLE_SAMPLES - 2) * period], [0.0, 0.0])
    with_reference(case, [0.0, (MIN_TABLE_SAMPLES - 1) * period], [0.0, 0.0])
    # a table case has no profile to fall back on
    run = with_reference(case, [0.0, 1.0], [0.0, 0.0])
    with pytest.raises(ValueError, match="follows its table"):
        simulate_case(run)


@pytest.mark.parametrize("seed", [3, 4, 13])  # 3 is linear
def test_slow_sinusoid_table_is_tracked_after_the_prefilter_delay(seed: int) -> None:
    """Ideal sensors (no quantisation, no current noise) and no Coulomb friction (which the
    loop breaks only with a tracking error of about tau_c/(J_nominal w_c^2)); the drawn
    controller, plant and stamps otherwise. A table phi0 + A(1 - cos wt), w = w_r/20, goes
    through the critically damped prefilter with gain 1/(1 + (w/w_r)^2) (0.25 % low) and a
    lag of about 2/w_r: after 10/w_r, the true angle is the table 2/w_r earlier within 0.5 %
    of A (the gain's 0.25 % and the loop's error), while the undelayed table is ~10 % off."""
    drawn = draw_case(seed)
    case = dataclasses.replace(
        drawn, encoder_bits=0, encoder_resolution=0.0, current_noise_a=0.0, tau_c=0.0
    )
    wr, amp = case.ref_bandwidth_rad_s, case.ref_amplitude
    w = wr / 20.0
    tab_t = np.linspace(0.0, 4.0 * math.pi / w, 2001)  # two periods
    tab_a = drawn.phi0 + amp * (1.0 - np.cos(w * tab_t))
    sim = simulate_with_reference(case, tab_t, tab_a)
    t, phi = sim["true_time_s"], sim["true_angle"]
    after = t > 10.0 / wr
    delayed = np.interp(t - 2.0 / wr, tab_t, tab_a)
    assert np.max(np.abs(phi - delayed)[after]) <= 5e-3 * amp
    assert np.max(np.abs(phi - np.interp(t, tab_t, tab_a))[after]) > 0.05 * amp
    # the logged angle is the true angle at the kept samples (ideal encoder)
    np.testing.assert_array_equal(sim["angle"], phi[sim["sample_index"]])


def test_reference_csv_through_the_command_line(tmp_path: Path) -> None:
    """A CSV table (header time_s, angle, another column, a blank row) read by read_reference
    and given with --reference: the log is write_mcap's on the table, cases.json the run."""
    tab_t = np.linspace(0.0, 0.6, 7)
    tab_a = 0.2 + 0.05 * np.sin(tab_t)
    lines = ["index,time_s,angle"] + [
        f"{k},{t!r},{a!r}"
        for k, (t, a) in enumerate(zip(tab_t.tolist(), tab_a.tolist(), strict=True))
    ]
    path = tmp_path / "table.csv"
    path.write_text("\n".join([*lines[:3], "", *lines[3:]]) + "\n")
    t, a = read_reference(path)
    np.testing.assert_array_equal(t, tab_t)
    np.testing.assert_array_equal(a, tab_a)
    (tmp_path / "bad.csv").write_text("t,phi\n0,0\n1,0\n")
    with pytest.raises(ValueError, match="time_s and angle"):
        read_reference(tmp_path / "bad.csv")
    out = tmp_path / "out"
    main(["--out", str(out), "--n", "1", "--first-seed", "2", "--reference", str(path)])
    run = with_reference(draw_case(2), tab_t, tab_a)
    write_mcap(run, tmp_path / "expected.mcap", reference=(tab_t, tab_a))
    assert (out / "axis-2.mcap").read_bytes() == (tmp_path / "expected.mcap").read_bytes()
    entry = json.loads((out / "cases.json").read_text())["cases"][0]
    assert entry["profile"] == TABLE_PROFILE and entry["duration_s"] == run.duration_s
    assert entry["phi0"] == tab_a[0] and entry["v0"] == 0.0
    assert entry["analyser_args"] == draw_case(2).analyser_args()
