"""The RLS input filter of sec. IV ([9]): one linear filter for y and every regressor column.

Filtering both sides of y = phi' theta with the same linear filter H(q) leaves theta unchanged
(H commutes with the constant theta) while it suppresses the high-frequency quantisation and
current noise that biases the equation-error estimate (NOTES 4).

The filter is a Butterworth low-pass in second-order sections (:mod:`.iir`), run in the kernel
in transposed direct form II.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.errors import OptionError
from camplat_ident.estimation.iir import butter_sos, sosfilt, sosfilt_zi

FloatArray = NDArray[np.float64]


def design_lowpass(
    order: int, cutoff_hz: float, sample_time_s: float
) -> tuple[FloatArray, FloatArray]:
    """Second-order sections and their unit-step initial state for a Butterworth low-pass.

    Returns
    -------
    sos : (n_sections, 6) float64
        As scipy.signal.butter(..., output="sos") returns them (b0, b1, b2, 1, a1, a2).
    zi_unit : (n_sections, 2) float64
        Section states in steady state for a unit constant input (scipy.signal.sosfilt_zi), so
        a column can start in steady state on its first value instead of ringing up from zero.
    """
    nyquist_hz = 0.5 / sample_time_s
    if not 0.0 < cutoff_hz < nyquist_hz:
        msg = (
            f"filter cutoff_hz must lie in (0, {nyquist_hz:g}) Hz, the Nyquist range of a "
            f"{sample_time_s:g} s sample time, got {cutoff_hz!r}"
        )
        raise OptionError(msg)
    sos = butter_sos(order, cutoff_hz, 1.0 / sample_time_s)
    zi_unit = sosfilt_zi(sos)
    return sos, zi_unit


def settling_time_s(
    order: int, cutoff_hz: float, sample_time_s: float, tolerance: float = 0.02
) -> float:
    """The filter's settling time: from the first sample on, the time after which its step
    response (from zero state) stays within ``tolerance`` of 1 (the textbook 2 % criterion by
    default). Rows filtered by a filter restarted from zero are the steady filter's rows from
    then on, to within that share of a constant input.
    """
    sos, _ = design_lowpass(order, cutoff_hz, sample_time_s)
    n = 64
    while True:
        step, _ = sosfilt(sos, np.ones(n))
        outside = np.flatnonzero(np.abs(step - 1.0) > tolerance)
        if outside.size == 0 or outside[-1] < n // 2 or n >= 1 << 24:
            last = int(outside[-1]) + 1 if outside.size else 0
            return last * sample_time_s
        n *= 4


@jit
def sos_init(zf: FloatArray, col: int, zi_unit: FloatArray, value: float) -> None:
    """Put the sections of column ``col`` in steady state for a constant input ``value``."""
    for s in range(zi_unit.shape[0]):
        zf[col, s, 0] = zi_unit[s, 0] * value
        zf[col, s, 1] = zi_unit[s, 1] * value


@jit
def sos_step(zf: FloatArray, col: int, sos: FloatArray, x: float) -> float:
    """Filter one sample of column ``col`` through all sections (transposed direct form II).

    Parameters
    ----------
    zf : (n_columns, n_sections, 2) float64
        Section states, updated in place.
    col : int
        Column index.
    sos : (n_sections, 6) float64
        Second-order sections.
    x : float
        Input sample.
    """
    v = x
    for s in range(sos.shape[0]):
        out = sos[s, 0] * v + zf[col, s, 0]
        zf[col, s, 0] = sos[s, 1] * v - sos[s, 4] * out + zf[col, s, 1]
        zf[col, s, 1] = sos[s, 2] * v - sos[s, 5] * out
        v = out
    return v
