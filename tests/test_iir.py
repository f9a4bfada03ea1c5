"""The analysis's IIR filters against scipy.signal's (the oracle): the designs, the initial
states, the recursion and the window, on the orders, cut-offs and rates the analysis uses and
beyond them."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from camplat_ident.estimation import iir

RNG = np.random.default_rng(7)
X = RNG.standard_normal(5000).cumsum()


@pytest.mark.parametrize("order", [2, 4, 6, 8])
@pytest.mark.parametrize("cutoff_hz", [0.05, 1.7, 36.3, 171.0, 449.0])
def test_even_butterworth_sections_are_scipys(order: int, cutoff_hz: float) -> None:
    """The same sections (scipy pairs each conjugate pair of poles with the double zero at -1
    and orders them as here), to the last bit but for a rounding near the Nyquist rate."""
    ours = iir.butter_sos(order, cutoff_hz, 1000.0)
    theirs = signal.butter(order, cutoff_hz, fs=1000.0, output="sos")
    np.testing.assert_allclose(ours, theirs, rtol=1e-14, atol=1e-16)


@pytest.mark.parametrize("order", [1, 3, 5, 7])
@pytest.mark.parametrize("cutoff_hz", [0.5, 30.0, 400.0])
def test_odd_butterworth_is_scipys_filter(order: int, cutoff_hz: float) -> None:
    """An odd order's real pole takes one zero here, the double zero in scipy: the same
    transfer function, so the same output to rounding (order 1: the same section)."""
    ours = iir.butter_sos(order, cutoff_hz, 1000.0)
    theirs = signal.butter(order, cutoff_hz, fs=1000.0, output="sos")
    assert ours.shape == theirs.shape
    y_ours, _ = iir.sosfilt(ours, X)
    np.testing.assert_allclose(y_ours, signal.sosfilt(theirs, X), rtol=1e-10, atol=1e-12)
    if order == 1:
        np.testing.assert_array_equal(ours, theirs)


def test_butterworth_has_unit_gain_at_dc_and_half_power_at_the_cutoff() -> None:
    """Closed forms: |H(1)| = 1 and |H(e^{j w_c})|^2 = 1/2."""
    fs, fc = 1000.0, 36.3
    for order in range(1, 9):
        sos = iir.butter_sos(order, fc, fs)
        _, h = signal.sosfreqz(sos, worN=[0.0, fc], fs=fs)
        np.testing.assert_allclose(np.abs(h) ** 2, [1.0, 0.5], rtol=1e-12)


@pytest.mark.parametrize("factor", [2, 5, 10])
def test_chebyshev_is_scipys_decimation_filter(factor: int) -> None:
    ours = iir.cheby1_sos(8, 0.05, 0.8 / factor)
    np.testing.assert_allclose(
        ours, signal.cheby1(8, 0.05, 0.8 / factor, output="sos"), rtol=1e-14, atol=1e-16
    )


@pytest.mark.parametrize("order", [1, 2, 3, 4, 8])
def test_steady_state_and_recursion_are_scipys_bit_for_bit(order: int) -> None:
    """sosfilt_zi, and sosfilt with a carried state over two blocks, a reversed view among
    them: the same numbers as scipy's."""
    sos = signal.butter(order, 20.0, fs=1000.0, output="sos")
    zi = iir.sosfilt_zi(sos)
    np.testing.assert_array_equal(zi, signal.sosfilt_zi(sos))
    y1, z1 = iir.sosfilt(sos, X[:3000], zi * X[0])
    s1, w1 = signal.sosfilt(sos, X[:3000], zi=signal.sosfilt_zi(sos) * X[0])
    np.testing.assert_array_equal(y1, s1)
    np.testing.assert_array_equal(z1, w1)
    y2, z2 = iir.sosfilt(sos, X[3000:][::-1], z1)
    s2, w2 = signal.sosfilt(sos, X[3000:][::-1], zi=w1)
    np.testing.assert_array_equal(y2, s2)
    np.testing.assert_array_equal(z2, w2)
    y0, _ = iir.sosfilt(sos, X)
    np.testing.assert_array_equal(y0, signal.sosfilt(sos, X))


@pytest.mark.parametrize("n", [17, 64, 4096])
def test_hann_is_scipys_periodic_window(n: int) -> None:
    np.testing.assert_array_equal(iir.hann(n), signal.get_window("hann", n))


def test_a_cutoff_outside_the_nyquist_range_is_refused() -> None:
    with pytest.raises(ValueError, match="Nyquist"):
        iir.butter_sos(4, 600.0, 1000.0)
    with pytest.raises(ValueError, match="order"):
        iir.butter_sos(0, 10.0, 1000.0)


def test_the_analysis_does_not_import_scipy_signal() -> None:
    """The reason this module exists (docs/speed.md): the analysis's modules, imported in a
    fresh process, leave scipy.signal (and the scipy.stats it pulls in) unimported."""
    import subprocess
    import sys

    code = (
        "import sys, camplat_ident.pipeline, camplat_ident.analysis.assess, "
        "camplat_ident.estimation.batch, camplat_ident.analysis.segmentation; "
        "print(sorted(m for m in ('scipy.signal', 'scipy.stats') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
