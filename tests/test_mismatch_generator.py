"""The mismatch generator (benchmarks/mismatch_sweep.py) against axis_sweep and closed forms.

These test the GENERATOR, not the estimator: with every effect off it is axis_sweep's plant bit
for bit; each effect is checked against a closed form or a conservation law on short runs. On a
reference table it is axis_sweep's table run bit for bit, and the effects still act.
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

from benchmarks import axis_sweep as sw
from benchmarks import mismatch_sweep as ms


def _axis(**kw: object) -> sw.AxisCase:
    """A rotary axis, no friction, offset, ripple or quantisation unless given."""
    base: dict[str, object] = {
        "seed": 11,
        "J": 2e-3,
        "d": 0.0,
        "tau_c": 0.0,
        "tau_u": 0.0,
        "km": 0.1,
        "rate_hz": 1000.0,
        "encoder_bits": 0,
        "duration_s": 1.0,
        "phi0": 0.3,
        "v0": 0.0,
    }
    base.update(kw)
    return sw.AxisCase(**base)  # type: ignore[arg-type]


def _coast(case: ms.MismatchCase) -> dict[str, np.ndarray]:
    return ms.simulate(case, open_loop_current_a=0.0)


# ---- with every effect off: axis_sweep's plant ---------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 5, 8])
def test_no_effects_is_axis_sweep_bit_for_bit(seed: int) -> None:
    base = dataclasses.replace(sw.draw_case(seed), duration_s=1.5)
    ours = ms.simulate(ms.MismatchCase(seed=seed, base=base))
    theirs = sw.simulate_case(base)
    for key, value in theirs.items():
        assert np.array_equal(ours[key], value), key
    assert np.array_equal(ours["command_a"], theirs["true_current_a"])


def test_no_effects_linear_axis_is_axis_sweep() -> None:
    seed = next(s for s in range(200) if sw.draw_case(s).kind == "linear")
    base = dataclasses.replace(sw.draw_case(seed), duration_s=1.5)
    ours = ms.simulate(ms.MismatchCase(seed=seed, base=base))
    theirs = sw.simulate_case(base)
    for key, value in theirs.items():
        assert np.array_equal(ours[key], value), key


# ---- each effect against a closed form -----------------------------------------------------


def test_low_order_ripple_conserves_its_potential_energy() -> None:
    """No friction, no current: 0.5 J v^2 - (R/n) cos(n phi + psi) is constant."""
    R, n, psi = 0.02, 3.0, 0.7
    case = ms.MismatchCase(
        seed=1, base=_axis(v0=4.0), ripple_lo=R, ripple_lo_per_rad=n, ripple_lo_phase=psi
    )
    sim = _coast(case)
    phi, v = sim["true_angle"], sim["true_velocity"]
    energy = 0.5 * case.base.J * v**2 - R / n * np.cos(n * phi + psi)
    assert np.ptp(phi) > 2.0  # crosses several ripple periods
    assert np.ptp(energy) < 1e-9 * abs(energy[0])


def test_coulomb_modulation_dissipates_its_integral() -> None:
    """Coasting forward (d = 0): the kinetic energy lost between two samples is the integral of
    tau_c*(1 + a sin(n phi + psi)) over the angle travelled."""
    tc, a, n, psi = 0.02, 0.3, 5.0, -1.1
    case = ms.MismatchCase(
        seed=1,
        base=_axis(tau_c=tc, v0=6.0),
        coulomb_mod=a,
        coulomb_mod_per_rad=n,
        coulomb_mod_phase=psi,
    )
    sim = _coast(case)
    phi, v = sim["true_angle"], sim["true_velocity"]
    moving = np.flatnonzero(v > 0.5)
    i0, i1 = moving[0], moving[-1]
    lost = 0.5 * case.base.J * (v[i0] ** 2 - v[i1] ** 2)
    work = tc * (
        (phi[i1] - phi[i0]) - a / n * (math.cos(n * phi[i1] + psi) - math.cos(n * phi[i0] + psi))
    )
    assert phi[i1] - phi[i0] > 2.0 * math.pi / n  # over more than a period
    assert lost == pytest.approx(work, rel=1e-9)


def test_asymmetric_coulomb_coast_decelerations_are_the_two_levels() -> None:
    tc, delta, J = 0.05, 0.25, 2e-3
    for v0, level in ((3.0, tc * (1 + delta)), (-3.0, tc * (1 - delta))):
        case = ms.MismatchCase(seed=1, base=_axis(tau_c=tc, J=J, v0=v0), coulomb_asym=delta)
        v = _coast(case)["true_velocity"]
        moving = v[np.abs(v) > 0.2] if v0 > 0 else v[v < -0.2]
        acc = np.diff(moving) * case.base.rate_hz
        assert np.allclose(acc, -math.copysign(level, v0) / J, rtol=1e-9)
    truth = ms.MismatchCase(seed=1, base=_axis(tau_c=tc), coulomb_asym=delta).truth()
    assert truth["tau_c"] == tc  # the mean of the two levels


def test_stribeck_coast_deceleration_follows_the_curve() -> None:
    """Coasting (d = 0): J*|phi_dd| = tau_c*(1 + r_s exp(-(v/v_s)^2)) at the mid-interval
    speed, within the discretisation of a sampled difference."""
    tc, r, vs, J = 0.05, 0.5, 0.5, 2e-3
    case = ms.MismatchCase(
        seed=1, base=_axis(tau_c=tc, J=J, v0=4.0), stribeck_ratio=r, stribeck_speed=vs
    )
    v = _coast(case)["true_velocity"]
    moving = v[v > 0.05]
    acc = np.diff(moving) * case.base.rate_hz
    mid = 0.5 * (moving[1:] + moving[:-1])
    expected = -tc * (1 + r * np.exp(-((mid / vs) ** 2))) / J
    assert np.max(np.abs(acc - expected)) < 1e-3 * tc / J
    assert np.min(expected) < -1.4 * tc / J  # the static part is exercised
    assert case.truth()["tau_c"] == tc  # the kinetic level


def test_stribeck_breakaway_is_the_static_level() -> None:
    """With Karnopp stiction the axis at rest breaks away only above tau_s = tau_c*(1 + r_s)."""
    tc, r, km = 0.05, 0.4, 0.1
    base = _axis(tau_c=tc, km=km, stiction=True)
    case = ms.MismatchCase(seed=1, base=base, stribeck_ratio=r, stribeck_speed=0.3)
    below = ms.simulate(case, open_loop_current_a=0.98 * tc * (1 + r) / km)
    above = ms.simulate(case, open_loop_current_a=1.02 * tc * (1 + r) / km)
    assert np.all(below["true_velocity"] == 0.0)
    assert above["true_velocity"][-1] > 0.0


def test_current_lag_shifts_the_applied_current_by_one_sample() -> None:
    base = dataclasses.replace(sw.draw_case(3), duration_s=1.0, current_noise_a=0.0)
    case = ms.MismatchCase(seed=3, base=base, current_lag=True)
    sim = ms.simulate(case)
    assert sim["true_current_a"][0] == 0.0
    assert np.array_equal(sim["true_current_a"][1:], sim["command_a"][:-1])
    assert np.array_equal(sim["current_a"], sim["command_a"][sim["sample_index"]])
    plain = ms.simulate(ms.MismatchCase(seed=3, base=base))
    assert np.array_equal(plain["true_current_a"], plain["command_a"])


def test_current_offset_is_a_constant_in_the_logged_current() -> None:
    base = dataclasses.replace(sw.draw_case(2), duration_s=1.0)
    offset = 0.015 * base.current_limit_a
    case = ms.MismatchCase(seed=2, base=base, current_offset_a=offset)
    sim = ms.simulate(case)
    plain = ms.simulate(ms.MismatchCase(seed=2, base=base))
    # the plant and the controller are unchanged: only the log moves
    assert np.array_equal(sim["true_angle"], plain["true_angle"])
    diff = sim["current_a"] - plain["current_a"]
    assert np.allclose(diff, offset, rtol=0, atol=1e-12 * base.current_limit_a)
    assert case.truth() == plain_truth(base)


def plain_truth(base: sw.AxisCase) -> dict[str, float]:
    return ms.MismatchCase(seed=0, base=base).truth()


def test_compliant_coupling_eigenvalues_are_the_designed_resonance() -> None:
    """The two-mass plant linearised (finite differences of its accelerations, at a moving
    state where the Coulomb sign is constant) has the pair -zeta*w_r +- i*w_r*sqrt(1-zeta^2)
    and a double zero (the rigid mode, d = 0)."""
    w_r, zeta = 800.0, 0.1
    case = ms.MismatchCase(
        seed=1,
        base=_axis(tau_c=0.05, J=3e-3),
        load_share=0.4,
        coupling_w_rad_s=w_r,
        coupling_zeta=zeta,
    )
    j1, j2, _, _ = case.coupling
    assert j1 + j2 == pytest.approx(case.truth()["J"]) and j2 == pytest.approx(0.4 * 3e-3)
    pp, ep = ms.plant_vectors(case)
    x0 = np.array([0.2, 0.5, 0.2, 0.5])
    A = np.zeros((4, 4))
    eps = 1e-6
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = eps
        fp = _deriv(x0 + dx, pp, ep)
        fm = _deriv(x0 - dx, pp, ep)
        A[:, j] = (fp - fm) / (2 * eps)
    eig = np.linalg.eigvals(A)
    pair = eig[np.abs(eig.imag) > 1.0]
    assert pair.size == 2
    assert np.abs(pair[0]) == pytest.approx(w_r, rel=1e-6)
    assert -pair[0].real / np.abs(pair[0]) == pytest.approx(zeta, rel=1e-6)
    assert np.all(np.abs(eig[np.abs(eig.imag) <= 1.0]) < 1e-3)


def _deriv(x: np.ndarray, pp: np.ndarray, ep: np.ndarray) -> np.ndarray:
    a1, a2 = ms.accelerations2(x[0], x[1], x[2], x[3], 0.0, pp, ep)
    return np.array([x[1], a1, x[3], a2])


def test_compliant_coupling_free_oscillation_frequency() -> None:
    """Open loop, no friction: an initial twist rings at w_r*sqrt(1 - zeta^2) (zero crossings
    of the motor speed), around the rigid motion."""
    w_r, zeta = 300.0, 0.02
    base = _axis(J=3e-3, v0=0.0, duration_s=0.3, rate_hz=2000.0)
    case = ms.MismatchCase(
        seed=1, base=base, load_share=0.5, coupling_w_rad_s=w_r, coupling_zeta=zeta
    )
    sim = ms.simulate(case, open_loop_current_a=np.r_[5.0, np.zeros(base.n_samples - 1)])
    v = sim["true_velocity"] - sim["load_velocity"]
    t = sim["true_time_s"]
    up = np.flatnonzero((v[:-1] < 0) & (v[1:] >= 0))
    crossings = t[up] - v[up] * (t[up + 1] - t[up]) / (v[up + 1] - v[up])
    period = np.mean(np.diff(crossings))
    assert 2 * math.pi / period == pytest.approx(w_r * math.sqrt(1 - zeta**2), rel=2e-3)


def test_one_cycle_ripple_is_part_of_the_unbalance() -> None:
    R, psi = 0.02, 0.4
    base = _axis(tau_u=0.01)
    one = ms.MismatchCase(
        seed=1, base=base, ripple_lo=R, ripple_lo_per_rad=1.0, ripple_lo_phase=psi
    ).truth()
    assert one["tau_u"] == pytest.approx(0.01 + R * math.sin(psi))
    assert one["tau_v"] == pytest.approx(R * math.cos(psi))
    two = ms.MismatchCase(seed=1, base=base, ripple_lo=R, ripple_lo_per_rad=2.0).truth()
    assert two["tau_u"] == 0.01 and two["tau_v"] == 0.0


# ---- the draws -------------------------------------------------------------------------------


def test_draws_have_effects_in_their_ranges() -> None:
    seen: set[str] = set()
    short_span = 0
    for seed in ms.TUNING_SEEDS:
        case = ms.draw_case(seed)
        effects = case.effects()
        assert 1 <= len(effects) <= 3
        seen |= set(effects)
        b = case.base
        assert case.base.seed == ms.BASE_SEED_OFFSET + seed
        if "low_order_ripple" in effects:
            e = effects["low_order_ripple"]
            assert 0.05 <= e["rel_tau_c"] <= 0.6
            if case.rotary:
                assert e["cycles_per_turn"] in range(1, 13)
            short_span += e["periods_in_span"] < 1.0
        if "coulomb_modulation" in effects:
            assert 0.05 <= effects["coulomb_modulation"]["a"] <= 0.3
        if "stribeck" in effects:
            assert 0.1 <= effects["stribeck"]["rel_excess"] <= 0.5
            assert 0.02 <= effects["stribeck"]["v_s_rel_typical_speed"] <= 0.3
        if "asymmetric_coulomb" in effects:
            assert 0.05 <= abs(effects["asymmetric_coulomb"]["delta"]) <= 0.3
        if "current_offset" in effects:
            assert 0.003 <= abs(effects["current_offset"]["rel_current_limit"]) <= 0.02
        if "compliant_coupling" in effects:
            e = effects["compliant_coupling"]
            assert e["w_r_over_bandwidth"] >= 3.0 and 0.2 <= e["load_share"] <= 0.8
            assert not b.stiction
    assert seen == set(ms.EFFECTS)
    assert short_span >= 3


def test_draws_are_deterministic_and_blocks_differ() -> None:
    assert ms.draw_case(1003) == ms.draw_case(1003)
    assert ms.draw_case(3).base != ms.draw_case(1003).base


def test_low_order_ripple_case_spans_less_than_a_period() -> None:
    for seed in range(5):
        case = ms.low_order_ripple_case(seed)
        e = case.effects()
        assert set(e) == {"low_order_ripple"}
        assert 0.3 <= e["low_order_ripple"]["rel_tau_c"] <= 0.5
        assert e["low_order_ripple"]["cycles_per_turn"] in (1.0, 2.0, 3.0)
        assert e["low_order_ripple"]["periods_in_span"] < 1.0
        assert case.base.profile == "random_steps" and case.base.duration_s == 30.0


def test_mcap_round_trip(tmp_path: Path) -> None:
    base = dataclasses.replace(sw.draw_case(2), duration_s=0.5)
    case = ms.MismatchCase(seed=2, base=base, current_offset_a=0.01, current_lag=True)
    sim = ms.write_mcap(case, tmp_path / "m.mcap")
    with open(tmp_path / "m.mcap", "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        effort = [m.effort[0] for _, _, _, m in reader.iter_decoded_messages()]
    assert np.array_equal(np.array(effort), sim["current_a"])
    assert case.to_json()["effects"].keys() == {"current_offset", "current_lag"}


# ---- reference tables ------------------------------------------------------------------------


def _table(base: sw.AxisCase) -> tuple[np.ndarray, np.ndarray]:
    """A 1.2 s table that does not start where the base axis does: a ramp, a hold, a step."""
    t = np.array([0.0, 0.3, 0.6, 0.6, 1.2])
    return t, base.phi0 + 0.5 + base.ref_amplitude * np.array([0.0, 0.5, 0.5, -0.3, -0.3])


@pytest.mark.parametrize("seed", [0, 3, 8])  # 3 is a linear axis
def test_no_effects_on_a_table_is_axis_sweep_bit_for_bit(seed: int) -> None:
    base = sw.draw_case(seed)
    table = _table(base)
    ours = ms.simulate_with_reference(ms.MismatchCase(seed=seed, base=base), *table)
    theirs = sw.simulate_with_reference(base, *table)
    assert theirs["true_time_s"].size == math.floor(1.2 * base.rate_hz) + 1
    for key, value in theirs.items():
        assert np.array_equal(ours[key], value), key
    run = ms.with_reference(ms.MismatchCase(seed=seed, base=base), *table)
    assert run.base == sw.with_reference(base, *table)
    assert ms.with_reference(run, *table) == run


ZERO_SIZE: dict[str, dict[str, float]] = {
    "low_order_ripple": {"ripple_lo": 0.0, "ripple_lo_per_rad": 3.0, "ripple_lo_phase": 0.7},
    "coulomb_modulation": {"coulomb_mod": 0.0, "coulomb_mod_per_rad": 5.0},
    "stribeck": {"stribeck_ratio": 0.0, "stribeck_speed": 0.1},
    "asymmetric_coulomb": {"coulomb_asym": 0.0},
    "compliant_coupling": {"load_share": 0.0, "coupling_w_rad_s": 900.0, "coupling_zeta": 0.1},
}
SIZED: dict[str, dict[str, float]] = {
    "low_order_ripple": {"ripple_lo": 0.5},
    "coulomb_modulation": {"coulomb_mod": 0.3},
    "stribeck": {"stribeck_ratio": 0.5},
    "asymmetric_coulomb": {"coulomb_asym": 0.3},
    "compliant_coupling": {"load_share": 0.4},
}
"""Each effect's size (ripple_lo in units of tau_c) that makes it act."""


@pytest.mark.parametrize("effect", sorted(ZERO_SIZE))
def test_effects_act_on_a_table_run_as_on_a_profile(effect: str) -> None:
    """On a table, an effect of size zero (its other parameters set) is axis_sweep's motion bit
    for bit; sized, it moves the axis differently, on the same reference and duration."""
    base = sw.draw_case(2)
    table = _table(base)
    axis = sw.simulate_with_reference(base, *table)
    zero = ms.MismatchCase(seed=2, base=base, **ZERO_SIZE[effect])  # type: ignore[arg-type]
    ours = ms.simulate(zero, reference=table)
    for key in ("true_angle", "angle", "true_current_a", "current_a", "reference_filtered"):
        assert np.array_equal(ours[key], axis[key]), key
    size = {k: v * (base.tau_c if k == "ripple_lo" else 1.0) for k, v in SIZED[effect].items()}
    sized = ms.simulate(dataclasses.replace(zero, **size), reference=table)  # type: ignore[arg-type]
    assert np.array_equal(sized["reference"], axis["reference"])
    assert sized["true_angle"].size == axis["true_angle"].size
    assert np.max(np.abs(sized["true_angle"] - axis["true_angle"])) > 1e-9


def test_current_offset_on_a_table_moves_only_the_log() -> None:
    base = sw.draw_case(2)
    table = _table(base)
    axis = sw.simulate_with_reference(base, *table)
    offset = 0.015 * base.current_limit_a
    sim = ms.simulate(ms.MismatchCase(seed=2, base=base, current_offset_a=offset), reference=table)
    for key in ("true_angle", "angle", "reference", "reference_filtered", "true_current_a"):
        assert np.array_equal(sim[key], axis[key]), key
    diff = sim["current_a"] - axis["current_a"]
    assert np.allclose(diff, offset, rtol=0, atol=1e-12 * base.current_limit_a)


def test_table_through_the_command_line(tmp_path: Path) -> None:
    """--reference: every drawn mismatch case runs on the CSV's table; the log is write_mcap's
    on it, cases.json's entry the table run (its base), with the effects drawn as without."""
    tab_t, tab_a = np.array([0.0, 0.25, 0.5]), np.array([0.1, 0.2, 0.2])
    path = tmp_path / "table.csv"
    path.write_text(
        "time_s,angle\n"
        + "".join(f"{t!r},{a!r}\n" for t, a in zip(tab_t.tolist(), tab_a.tolist(), strict=True))
    )
    out = tmp_path / "out"
    ms.main(["--out", str(out), "--n", "1", "--first-seed", "4", "--reference", str(path)])
    run = ms.with_reference(ms.draw_case(4), tab_t, tab_a)
    assert run.effects() == ms.draw_case(4).effects()
    ms.write_mcap(run, tmp_path / "expected.mcap", reference=(tab_t, tab_a))
    assert (out / "mismatch-4.mcap").read_bytes() == (tmp_path / "expected.mcap").read_bytes()
    entry = json.loads((out / "cases.json").read_text())["cases"][0]
    assert entry["base"]["profile"] == sw.TABLE_PROFILE and entry["base"]["phi0"] == 0.1
    assert entry["base"]["duration_s"] == run.base.duration_s
    assert entry["analyser_args"] == ms.draw_case(4).analyser_args()
