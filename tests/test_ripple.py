"""The position-ripple search and fit (camplat_ident/estimation/ripple.py) against oracles.

A regression with a known ripple (closed form: with the true n the fit is exact to rounding),
white noise without one (no false alarm), and logs of the independent sweep generator
(benchmarks/axis_sweep.py): seed 99 (a ripple of 3.5 % of tau_c, sin(9 phi), that the
axis model took into J: +4.2 %) and seed 1 (none).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from benchmarks import axis_sweep
from camplat_ident.estimation.batch import BatchOptions, batch_estimate
from camplat_ident.estimation.ripple import (
    Ripple,
    compensated_current,
    correlation_time,
    fit_ripple,
    search,
)


def _regression(seed: int, n_ripple: float, noise: float) -> tuple[np.ndarray, ...]:
    """Rows W (smooth, correlated with the angle like an axis's), an angle wandering over
    about 3 rad, y = W p + 0.3 sin(n phi) - 0.2 cos(n phi) + white noise."""
    rng = np.random.default_rng(seed)
    m = 20_000
    t = np.linspace(0.0, 40.0, m)
    phi = 1.5 * np.sin(0.37 * t) + 0.2 * np.sin(1.9 * t + 1.0)
    v = np.gradient(phi, t)
    W = np.column_stack([np.gradient(v, t), v, np.tanh(v / 0.05), np.cos(phi)])
    p = np.array([0.5, 0.2, 1.0, 0.4])
    y = W @ p + rng.normal(0.0, noise, m)
    if n_ripple:
        y += 0.3 * np.sin(n_ripple * phi) - 0.2 * np.cos(n_ripple * phi)
    return W, y, phi, v


def _residual(W: np.ndarray, y: np.ndarray) -> np.ndarray:
    coef, *_ = np.linalg.lstsq(W, y, rcond=None)
    return y - W @ coef


def test_the_search_finds_a_known_ripple_and_the_fit_is_exact_at_its_frequency() -> None:
    W, y, phi, v = _regression(0, 17.0, 0.01)
    found = search(W, _residual(W, y), phi, float(np.sqrt(np.mean(v * v))), 5.0, 1e-3)
    assert found is not None
    assert found.per_rad == pytest.approx(17.0, rel=2e-3)
    assert found.residual_share > 0.9 and found.f_statistic > found.f_threshold
    assert found.free_share > 0.5
    # with the true frequency and no noise the joint least squares gives (a, b) exactly
    W0, y0, _, _ = _regression(0, 17.0, 0.0)
    columns = np.column_stack([np.sin(17.0 * phi), np.cos(17.0 * phi)])
    ripple = fit_ripple(W0, y0, columns, dataclasses.replace(found, per_rad=17.0))
    assert ripple is not None
    assert ripple.sin_coefficient == pytest.approx(0.3, rel=1e-9)
    assert ripple.cos_coefficient == pytest.approx(-0.2, rel=1e-9)
    assert ripple.amplitude == pytest.approx(math.hypot(0.3, 0.2), rel=1e-9)
    # amplitude * sin(n phi + phase) is the same torque
    x = np.linspace(-1.0, 1.0, 7)
    np.testing.assert_allclose(
        ripple.torque(x), ripple.amplitude * np.sin(17.0 * x + ripple.phase_rad), atol=1e-12
    )


@pytest.mark.parametrize("seed", range(10))
def test_white_noise_is_no_ripple(seed: int) -> None:
    """Without a ripple the best of the candidates explains a small share of the residual
    (the order of 2 ln(M) / N_eff), far below the share the batch fit requires, and its F
    statistic stays below the false-alarm level (7-21 against 25 on these ten)."""
    W, y, phi, v = _regression(seed, 0.0, 0.1)
    found = search(W, _residual(W, y), phi, float(np.sqrt(np.mean(v * v))), 5.0, 1e-3)
    assert found is not None
    assert found.residual_share < BatchOptions().ripple_min_share / 10
    assert found.f_statistic < found.f_threshold


def test_correlation_time_of_an_ar1_sequence() -> None:
    """(1 + a)/(1 - a) for an AR(1) of coefficient a."""
    rng = np.random.default_rng(3)
    e = np.empty(400_000)
    e[0] = 0.0
    w = rng.normal(size=e.size)
    for k in range(1, e.size):
        e[k] = 0.8 * e[k - 1] + w[k]
    assert correlation_time(e, max_lag=2000) == pytest.approx(9.0, rel=0.05)


def test_compensated_current_is_the_current_less_the_ripple_over_km() -> None:
    ripple = Ripple(
        per_rad=9.0,
        residual_share=0.5,
        f_statistic=100.0,
        f_threshold=20.0,
        candidates=50,
        free_share=0.9,
        span=1.0,
        harmonic_free_share=0.9,
        sin_coefficient=0.02,
        cos_coefficient=-0.01,
    )
    phi = np.array([0.0, 0.1, np.nan, 1.0])
    cur = np.array([1.0, np.nan, 0.5, -0.2])
    out = compensated_current(cur, phi, ripple, 0.5)
    expected = cur - (0.02 * np.sin(9.0 * phi) - 0.01 * np.cos(9.0 * phi)) / 0.5
    np.testing.assert_array_equal(np.isnan(out), [False, True, True, False])
    np.testing.assert_allclose(out[[0, 3]], expected[[0, 3]], rtol=1e-15)


def _log(seed: int) -> tuple[axis_sweep.AxisCase, np.ndarray, np.ndarray]:
    case = axis_sweep.draw_case(seed)
    sim = axis_sweep.simulate_case(case)
    angle = np.full(case.n_samples, np.nan)
    current = np.full(case.n_samples, np.nan)
    angle[sim["sample_index"]] = sim["angle"]
    current[sim["sample_index"]] = sim["current_a"]
    return case, angle, current


@pytest.fixture(scope="module")
def seed_99() -> tuple[axis_sweep.AxisCase, np.ndarray, np.ndarray]:
    return _log(99)


@pytest.mark.slow
def test_the_batch_fit_finds_and_fits_the_ripple_of_an_independent_plant(
    seed_99: tuple[axis_sweep.AxisCase, np.ndarray, np.ndarray],
) -> None:
    case, angle, current = seed_99
    assert case.ripple > 0 and case.ripple_per_rad == 9.0
    T = 1.0 / case.rate_hz
    fit = batch_estimate(angle, current, T, case.km, True)
    plain = batch_estimate(angle, current, T, case.km, True, BatchOptions(ripple=False))
    assert fit is not None and plain is not None and fit.ripple is not None
    assert fit.ripple.per_rad == pytest.approx(9.0, rel=0.01)
    assert fit.ripple.amplitude == pytest.approx(case.ripple, rel=0.05)
    truth = np.array([case.J, case.d, case.tau_c, case.tau_u])
    err = fit.p / truth - 1.0
    assert abs(err[0]) < 0.02 and np.all(np.abs(err[1:]) < 0.02), err
    assert abs(plain.p[0] / case.J - 1.0) > 0.03  # what the ripple did to J
    assert plain.ripple is None
    entry = fit.summary()["ripple"]
    assert isinstance(entry, dict) and entry["per_rad"] == fit.ripple.per_rad


@pytest.mark.slow
def test_the_ripple_scales_with_km_and_its_frequency_does_not(
    seed_99: tuple[axis_sweep.AxisCase, np.ndarray, np.ndarray],
) -> None:
    case, angle, current = seed_99
    T = 1.0 / case.rate_hz
    a = batch_estimate(angle, current, T, case.km, True)
    b = batch_estimate(angle, current, T, 3.7 * case.km, True)
    assert a is not None and b is not None and a.ripple is not None and b.ripple is not None
    assert b.ripple.per_rad == a.ripple.per_rad
    assert b.ripple.amplitude == pytest.approx(3.7 * a.ripple.amplitude, rel=1e-6)
    np.testing.assert_allclose(b.p, 3.7 * a.p, rtol=1e-6)


@pytest.mark.slow
def test_no_ripple_is_found_on_an_axis_without_one() -> None:
    case, angle, current = _log(1)
    assert case.ripple == 0.0
    T = 1.0 / case.rate_hz
    fit = batch_estimate(angle, current, T, case.km, case.offset_model != "const")
    plain = batch_estimate(
        angle, current, T, case.km, case.offset_model != "const", BatchOptions(ripple=False)
    )
    assert fit is not None and plain is not None
    assert fit.ripple is None and fit.summary()["ripple"] is None
    np.testing.assert_array_equal(fit.p, plain.p)
