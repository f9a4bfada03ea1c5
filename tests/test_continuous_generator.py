"""The continuous-log generator (benchmarks/continuous_logs.py) checked without camplat_ident.

(a) a plain batch least-squares fit on each move phase recovers that phase's J, d, tau_c,
    tau_u (zero-phase Butterworth of angle and current, central differences, samples near zero
    speed masked); (b) the sampled dynamics obey the phase's parameters on both sides of a
    swap without rest; (c) rest phases: constant angle, zero commanded current, logged current
    = noise; (d) motion: both directions, no long pauses; (e) configurations A and B as
    specified; (f) MCAP round trip with the stock mcap + mcap_ros2 decoders, and the CLI.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from numpy.typing import NDArray
from scipy.signal import butter, sosfiltfilt

from benchmarks.continuous_logs import (
    ContinuousCase,
    draw_configs,
    encode_joint_states,
    main,
    no_change,
    simulate,
    swap_with_rest,
    swap_without_rest,
    three_logs,
    truth,
    write_case,
)

PHASE_S = 20.0
REST_S = 2.0
Sim = dict[str, NDArray[Any]]


@pytest.fixture(scope="module")
def with_rest() -> tuple[ContinuousCase, Sim]:
    case = swap_with_rest(1, phase_s=PHASE_S, rest_s=REST_S)
    return case, simulate(case)


@pytest.fixture(scope="module")
def without_rest() -> tuple[ContinuousCase, Sim]:
    case = swap_without_rest(2, phase_s=PHASE_S)
    return case, simulate(case)


def _ls_fit(
    angle: NDArray[np.float64], current: NDArray[np.float64], km: float, rate: float
) -> NDArray[np.float64]:
    """[J, d, tau_c, tau_u] from km*i = J*acc + d*vel + tau_c*sgn(vel) + tau_u*cos(phi)."""
    sos = butter(4, 15.0, fs=rate, output="sos")
    period = 1.0 / rate
    # the current logged at t_k is held over [t_k, t_k+1): at t_k it is the mean of two
    i_at = current.copy()
    i_at[1:] = 0.5 * (current[1:] + current[:-1])
    phi = sosfiltfilt(sos, angle)
    cur = sosfiltfilt(sos, i_at)
    vel = np.gradient(phi, period)
    acc = np.gradient(vel, period)
    edge = round(0.5 * rate)  # filter edges and the first transient
    sl = slice(edge, angle.size - edge)
    phi, cur, vel, acc = phi[sl], cur[sl], vel[sl], acc[sl]
    keep = np.abs(vel) > 0.05
    X = np.column_stack([acc, vel, np.sign(vel), np.cos(phi)])[keep]
    theta, *_ = np.linalg.lstsq(X, km * cur[keep], rcond=None)
    return np.asarray(theta)


def _move_phases(case: ContinuousCase) -> list[dict[str, Any]]:
    return [p for p in truth(case) if p["kind"] == "move"]


def _check_fit(case: ContinuousCase, sim: Sim) -> None:
    for ph in _move_phases(case):
        k0, k1 = ph["k_start"], ph["k_end"]
        J, d, tau_c, tau_u = _ls_fit(
            sim["angle"][k0:k1], sim["current_a"][k0:k1], case.km, case.rate_hz
        )
        tag = f"{case.name} {ph['label']}"
        assert abs(J / ph["J"] - 1.0) < 0.05, tag
        assert abs(d / ph["d"] - 1.0) < 0.15, tag
        assert abs(tau_c / ph["tau_c"] - 1.0) < 0.15, tag
        assert abs(tau_u / ph["tau_u"] - 1.0) < 0.15, tag


def _longest_run(mask: NDArray[np.bool_]) -> int:
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return int((ends - starts).max()) if starts.size else 0


# ---- (a) least squares per phase ----------------------------------------------------------


def test_least_squares_recovers_each_phase_with_rest(with_rest: tuple[ContinuousCase, Sim]) -> None:
    _check_fit(*with_rest)


def test_least_squares_recovers_each_phase_without_rest(
    without_rest: tuple[ContinuousCase, Sim],
) -> None:
    _check_fit(*without_rest)


def test_three_logs_share_configurations_and_fit() -> None:
    only_a, only_b, both = three_logs(3, phase_s=PHASE_S, rest_s=REST_S)
    ta, tb, tab = truth(only_a), truth(only_b), truth(both)
    keys = ("J", "d", "tau_c", "tau_u", "km")
    assert [p["kind"] for p in tab] == ["move", "rest", "move"]
    assert all(ta[0][k] == tab[0][k] and tb[0][k] == tab[2][k] for k in keys)
    assert ta[0]["label"] == "A" and tb[0]["label"] == "B"
    sims = [simulate(c) for c in (only_a, only_b, both)]
    # other motion and noise in each log
    assert not np.array_equal(sims[0]["angle"][:1000], sims[2]["angle"][:1000])
    for case, sim in zip((only_a, only_b), sims[:2], strict=True):
        _check_fit(case, sim)


def test_no_change_is_one_phase_moving_both_ways() -> None:
    case = no_change(4, minutes=1.0)
    sim = simulate(case)
    assert case.n_samples == 60_000 and len(truth(case)) == 1
    _check_fit(case, sim)
    v = sim["true_velocity"]
    assert np.mean(v > 0.05) > 0.3 and np.mean(v < -0.05) > 0.3
    # stops shorter than 1 s: the raw reference is never constant for 1 s, the axis never
    # still (|v| < 0.01 rad/s) for 1 s
    const = np.concatenate([[False], np.diff(sim["reference"]) == 0.0])
    assert _longest_run(const) < case.rate_hz
    assert _longest_run(np.abs(v) < 0.01) < case.rate_hz
    # well excited throughout: every 10 s window sees both directions and accelerations
    for w in range(6):
        vw = v[w * 10_000 : (w + 1) * 10_000]
        assert vw.max() > 0.1 and vw.min() < -0.1


# ---- (b) the dynamics on both sides of a swap ---------------------------------------------


def test_sampled_dynamics_follow_the_phase_parameters(
    without_rest: tuple[ContinuousCase, Sim],
) -> None:
    """v(t_k+1) - v(t_k) = T/J*(km*i_k - d*v - tau_c*sgn(v) - tau_u*cos(phi)) (trapezoid
    midpoints) with the parameters of the phase of sample k, on moving samples around the
    swap (no zero crossing of the speed inside the interval)."""
    case, sim = without_rest
    k_swap = truth(case)[1]["k_start"]
    assert k_swap == round(PHASE_S * case.rate_hz)
    T = 1.0 / case.rate_hz
    v, phi, cur = sim["true_velocity"], sim["true_angle"], sim["true_current_a"]
    phases = truth(case)
    for j, ph in enumerate(phases):
        k = np.arange(max(ph["k_start"], k_swap - 2000), min(ph["k_end"], k_swap + 2000) - 1)
        k = k[(v[k] * v[k + 1] > 0.0) & (np.abs(v[k]) > 0.02)]
        vm = 0.5 * (v[k] + v[k + 1])
        pm = 0.5 * (phi[k] + phi[k + 1])
        torque = case.km * cur[k] - ph["d"] * vm - ph["tau_c"] * np.sign(vm)
        torque -= ph["tau_u"] * np.cos(pm)
        predicted = T / ph["J"] * torque
        scale = T / ph["J"] * np.max(np.abs(case.km * cur[k]))
        assert np.max(np.abs(v[k + 1] - v[k] - predicted)) < 1e-4 * scale, ph["label"]
        # with the other phase's J the balance fails: the swap happens exactly at k_swap
        other = phases[1 - j]
        wrong = T / other["J"] * torque
        assert np.max(np.abs(v[k + 1] - v[k] - wrong)) > 0.05 * scale


def test_swap_without_rest_has_no_pause(without_rest: tuple[ContinuousCase, Sim]) -> None:
    case, sim = without_rest
    assert [p["kind"] for p in truth(case)] == ["move", "move"]
    assert truth(case)[0]["t_end_s"] == truth(case)[1]["t_start_s"] == PHASE_S
    const = np.concatenate([[False], np.diff(sim["reference"]) == 0.0])
    assert _longest_run(const) < 0.3 * case.rate_hz
    assert _longest_run(np.abs(sim["true_velocity"]) < 0.01) < 0.3 * case.rate_hz
    assert np.all(sim["true_current_a"] != 0.0)  # the drive is never off


# ---- (c) the rest phase -------------------------------------------------------------------


def test_rest_phase_is_brake_on_drive_off(with_rest: tuple[ContinuousCase, Sim]) -> None:
    case, sim = with_rest
    rest = truth(case)[1]
    assert rest["kind"] == "rest" and rest["J"] is None and rest["km"] == case.km
    assert rest["t_start_s"] == PHASE_S and rest["t_end_s"] == PHASE_S + REST_S
    k0, k1 = rest["k_start"], rest["k_end"]
    angle, cur = sim["angle"][k0:k1], sim["current_a"][k0:k1]
    assert np.ptp(angle) == 0.0 and np.ptp(sim["true_angle"][k0:k1]) == 0.0
    assert np.all(sim["true_velocity"][k0:k1] == 0.0)
    assert np.all(sim["true_current_a"][k0:k1] == 0.0)
    n = k1 - k0
    sigma = case.current_noise_a
    assert abs(cur.mean()) < 5.0 * sigma / np.sqrt(n)
    assert cur.std() == pytest.approx(sigma, rel=0.1)
    assert np.max(np.abs(cur)) < 6.0 * sigma
    # the axis was still when the brake engaged (the settle hold) and the angle is on the grid
    assert abs(sim["true_velocity"][k0 - 1]) < 0.01
    step = case.encoder_step
    assert angle[0] == np.floor(sim["true_angle"][k0] / step) * step
    # the drive is on and moving on both sides
    assert np.all(sim["true_current_a"][k0 - 500 : k0] != 0.0)
    assert np.ptp(sim["angle"][k1 : k1 + 5000]) > 0.01


# ---- (e) the configurations ---------------------------------------------------------------


@pytest.mark.parametrize("seed", range(20))
def test_configurations_a_and_b(seed: int) -> None:
    a, b, fields = draw_configs(seed)
    assert 1.6e-3 <= a.J <= 2.5e-3 and 0.8e-2 <= a.d <= 1.25e-2
    assert 0.8e-2 <= a.tau_c <= 1.25e-2 and -1.25e-2 <= a.tau_u <= -0.8e-2
    assert 1.8 <= b.J / a.J <= 2.3
    for name in ("d", "tau_c", "tau_u"):
        ratio = getattr(b, name) / getattr(a, name)
        assert ratio > 0 and abs(ratio - 1.0) >= 0.3, name
    assert fields["km"] == 0.1 and fields["rate_hz"] == 1000.0
    assert 16 <= fields["encoder_bits"] <= 19


# ---- (f) MCAP -----------------------------------------------------------------------------


def test_cdr_payload_matches_the_stock_serializer() -> None:
    from mcap_ros2.writer import Writer

    from benchmarks.axis_sweep import JOINT_STATE_MSGDEF, SCHEMA_NAME

    stamps = np.array([1_700_000_000_000_000_123, 1_700_000_001_999_999_999], dtype=np.int64)
    angle = np.array([0.25, -1e-7])
    cur = np.array([-0.125, 3.5])
    buf = io.BytesIO()
    writer = Writer(buf)
    schema = writer.register_msgdef(SCHEMA_NAME, JOINT_STATE_MSGDEF)
    for s, a, c in zip(stamps.tolist(), angle.tolist(), cur.tolist(), strict=True):
        sec, nsec = divmod(s, 1_000_000_000)
        msg = {
            "header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": ""},
            "name": ["yaw"],
            "position": [a],
            "velocity": [],
            "effort": [c],
        }
        writer.write_message("/joint_states", schema, msg, log_time=s, publish_time=s)
    writer.finish()
    buf.seek(0)
    stock = [m.data for _, _, m in make_reader(buf).iter_messages()]
    mine = encode_joint_states(stamps, angle, cur)
    assert [bytes(row) for row in mine] == stock


def test_mcap_round_trip(with_rest: tuple[ContinuousCase, Sim], tmp_path: Path) -> None:
    case, sim = with_rest
    path = tmp_path / "log.mcap"
    write_case(case, path, sim)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        assert len(summary.channels) == 1 and not summary.metadata_indexes
        assert not summary.attachment_indexes
        (channel,) = summary.channels.values()
        assert channel.topic == "/joint_states" and channel.message_encoding == "cdr"
        assert summary.schemas[channel.schema_id].name == "sensor_msgs/msg/JointState"
        stamps, log_times, seqs, pos, eff = [], [], [], [], []
        for _, _, message, ros in reader.iter_decoded_messages(log_time_order=False):
            assert list(ros.name) == ["yaw"] and list(ros.velocity) == []
            stamps.append(ros.header.stamp.sec * 1_000_000_000 + ros.header.stamp.nanosec)
            log_times.append(message.log_time)
            seqs.append(message.sequence)
            pos.append(ros.position[0])
            eff.append(ros.effort[0])
        assert not list(reader.iter_metadata())
    assert len(stamps) == case.n_samples == int(42.0 * case.rate_hz)
    st = np.array(stamps)
    lt = np.array(log_times)
    assert np.all(np.diff(st) > 0) and np.all(np.diff(lt) >= 0) and np.all(lt > st)
    assert np.all(np.abs(st - case.epoch_ns - np.arange(st.size) * 1_000_000) <= 60_000)
    np.testing.assert_array_equal(seqs, np.arange(st.size))
    np.testing.assert_array_equal(pos, sim["angle"])
    np.testing.assert_array_equal(eff, sim["current_a"])


def test_command_line_writes_log_and_truth(tmp_path: Path) -> None:
    main(["--out", str(tmp_path), "--case", "no_change", "--seed", "5", "--minutes", "0.2"])
    doc = json.loads((tmp_path / "no_change-5.truth.json").read_text())
    case = no_change(5, minutes=0.2)
    assert doc["phases"] == json.loads(json.dumps(truth(case)))
    assert doc["n_messages"] == 12_000 and doc["epoch_ns"] == case.epoch_ns
    with open(tmp_path / doc["file"], "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 12_000
