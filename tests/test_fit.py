"""The memory-bounded filters and fits against scipy's and numpy's literal formulations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from camplat_ident.analysis import fit
from camplat_ident.estimation import signals


@pytest.mark.parametrize("n", [31, 1000, signals.FILTER_BLOCK, signals.FILTER_BLOCK + 1, 200_003])
@pytest.mark.parametrize("kind", ["butter", "cheby"])
def test_filtfilt_bounded_is_sosfiltfilt(n: int, kind: str) -> None:
    rng = np.random.default_rng(n)
    x = np.cumsum(rng.normal(size=n)) + 3.0
    sos = (
        signal.butter(4, 20.0, fs=1000.0, output="sos")
        if kind == "butter"
        else signal.cheby1(8, 0.05, 0.08, output="sos")
    )
    expected = signal.sosfiltfilt(sos, x)
    np.testing.assert_allclose(signals.filtfilt_bounded(sos, x), expected, rtol=0, atol=1e-12)
    y = x.copy()
    assert signals.filtfilt_bounded(sos, y, out=y) is y  # in place
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-12)


def _literal_benchmark_error(
    p: np.ndarray, km: float, q: np.ndarray, current: np.ndarray, T: float, offset_cos: bool
) -> float:
    """The EMPS IDIM-LS procedure written with scipy's sosfiltfilt and decimate as they are."""
    sos = signal.butter(4, 100.0, fs=1 / T, output="sos")
    qf = signal.sosfiltfilt(sos, q)
    qd = np.gradient(qf, T)
    qdd = np.gradient(qd, T)
    cols = [qdd, qd, np.sign(qd), np.cos(qf) if offset_cos else np.ones_like(qf)]
    cols = [signal.decimate(c[49:], 10, ftype="iir", zero_phase=True) for c in cols]
    f = signal.decimate(km * current[49:], 10, ftype="iir", zero_phase=True)
    model = np.column_stack(cols) @ p
    return float(np.linalg.norm(f - model) / np.linalg.norm(f))


@pytest.mark.parametrize("offset_cos", [False, True])
def test_benchmark_force_error_is_the_literal_procedure(offset_cos: bool) -> None:
    rng = np.random.default_rng(3)
    T = 1e-3
    t = np.arange(150_000) * T
    q = 0.3 * np.sin(2 * math.pi * 0.7 * t) + 1e-5 * rng.normal(size=t.size)
    p = np.array([0.01, 0.02, 0.03, 0.004])
    current = 5.0 * (p[0] * np.gradient(np.gradient(q, T), T) + p[1] * np.gradient(q, T))
    current += 0.01 * rng.normal(size=t.size)
    ours = fit.benchmark_force_error(p, 0.2, q, current, sample_time_s=T, offset_cos=offset_cos)
    assert ours == pytest.approx(_literal_benchmark_error(p, 0.2, q, current, T, offset_cos), 1e-9)


def test_torque_fit_is_the_masked_numpy_formula() -> None:
    rng = np.random.default_rng(5)
    T = 1e-3
    t = np.arange(20_000) * T
    angle = np.sin(2 * math.pi * 0.5 * t) + 1e-6 * rng.normal(size=t.size)
    current = rng.normal(size=t.size)
    p = np.array([0.02, 0.1, 0.05, -0.03])
    out = fit.torque_fit(p, 0.1, angle, current, sample_time_s=T, offset_cos=True, min_speed=0.05)
    phi, v, acc, cur = fit.smoothed_derivatives(angle, current, T, 20.0)
    use = np.abs(v) > 0.05
    use[:5] = use[-5:] = False
    regressors = [acc, v, np.sign(v), np.cos(phi)]
    model = sum(pj * r for pj, r in zip(p, regressors, strict=True))
    err = (model - 0.1 * cur)[use]
    assert out.n_samples == int(use.sum())
    assert out.relative_torque_error == pytest.approx(
        np.linalg.norm(err) / np.linalg.norm(0.1 * cur[use]), 1e-12
    )
    assert out.torque_rms_error == pytest.approx(np.sqrt(np.mean(err**2)), 1e-12)
    for got, r in zip(out.regressor_rms, regressors, strict=True):
        assert got == pytest.approx(np.sqrt(np.mean(r[use] ** 2)), 1e-12)


def test_free_run_windows_are_capped_and_spread() -> None:
    T = 1e-3
    n = (fit.MAX_WINDOWS * 3) * 100 + 5
    t = np.arange(n) * T
    # the axis rests for the first 90 % and oscillates in the last 10 %: only windows spread
    # over the whole log (not the first MAX_WINDOWS, a third of it) see an error
    angle = np.where(t > 0.9 * t[-1], 0.1 * np.sin(50 * (t - 0.9 * t[-1])), 0.0)
    out = fit.free_run_fit(
        np.array([0.01, 0.01, 0.0, 0.0]),
        0.1,
        angle,
        np.zeros(n),
        sample_time_s=T,
        offset_cos=False,
        window_s=0.1,
    )
    assert out.n_windows == fit.MAX_WINDOWS
    assert out.free_run_rms_error > 1e-3


@pytest.mark.parametrize("n", [2, 3, 10, 1001])
def test_gradient_is_numpys(n: int) -> None:
    f = np.cumsum(np.random.default_rng(n).normal(size=n))
    np.testing.assert_array_equal(signals.gradient(f, 1e-3), np.gradient(f, 1e-3))


@pytest.mark.parametrize("n", [2, 3, 4, 50])
def test_compiled_derivatives_are_numpys_gradients(n: int) -> None:
    rng = np.random.default_rng(n)
    phi = np.cumsum(rng.normal(size=n))
    h = 1e-3
    v = np.gradient(phi, h)
    acc = np.gradient(v, h)
    np.testing.assert_array_equal([signals.velocity_at(phi, k, h) for k in range(n)], v)
    np.testing.assert_array_equal([signals.acceleration_at(phi, k, h) for k in range(n)], acc)
    np.testing.assert_array_equal(signals.velocities(phi, np.arange(n), h), v)


def test_steady_directions_is_the_numpy_mask() -> None:
    rng = np.random.default_rng(9)
    T = 1e-3
    t = np.arange(30_000) * T
    phi = np.sin(2 * math.pi * 0.3 * t) + 1e-7 * rng.normal(size=t.size)
    _, v, acc, _ = fit.smoothed_derivatives(phi, np.zeros_like(phi), T, 20.0)
    J, tau_c = 0.01, 0.02
    steady = (np.abs(v) > 0.02) & (np.abs(acc) * J < 0.1 * tau_c + 1e-12)
    ramp = rng.uniform(size=t.size) > 0.3
    phi_s, _ = fit.smoothed_signals(phi, np.zeros_like(phi), T, 20.0)
    for mask in (None, ramp):
        expected = np.where(steady & (True if mask is None else mask), np.sign(v), 0)
        got = fit.steady_directions(
            phi_s, T, J, tau_c, np.zeros(0, dtype=bool) if mask is None else mask
        )
        np.testing.assert_array_equal(got, expected)
        assert 0 < (got != 0).sum() < t.size
