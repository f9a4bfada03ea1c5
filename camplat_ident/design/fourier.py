"""Periodic, band-limited motions that start and end at rest: the excitation's trajectory.

A motion of H harmonics of the fundamental w = 2 pi/period (Swevers et al. 1997)::

    v(t) = sum_m a_m cos(m w t) + b_m sin(m w t)
    q(t) = start + sum_m [a_m sin(m w t) + b_m (1 - cos(m w t))]/(m w)

is periodic, so repeating it a whole number of times over the experiment ends where it began.
It is at rest at t = 0 (and so at every period's end) when v(0) = sum a_m = 0 and
acc(0) = w sum m b_m = 0: those two linear constraints are taken out by writing the
coefficients x = (a, b) as N z, N an orthonormal basis of their null space, so that every z
is a motion that starts and ends at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import null_space

FloatArray = NDArray[np.float64]


def rest_basis(harmonics: int) -> FloatArray:
    """N (2H, 2H - 2): the coefficient vectors (a_1..a_H, b_1..b_H) at rest at t = 0."""
    m = np.arange(1, harmonics + 1, dtype=np.float64)
    constraints = np.zeros((2, 2 * harmonics))
    constraints[0, :harmonics] = 1.0  # v(0) = sum a_m
    constraints[1, harmonics:] = m  # acc(0) / w = sum m b_m
    return np.asarray(null_space(constraints))


@dataclass(frozen=True)
class FourierMotion:
    """One period of the motion (module docstring): ``a_rad_s``, ``b_rad_s`` the speed
    amplitudes of cos and sin of harmonic m = 1..H, ``start_rad`` q(0), repeated
    ``repetitions`` times. Angles in rad (m on a linear axis)."""

    period_s: float
    start_rad: float
    a_rad_s: tuple[float, ...]
    b_rad_s: tuple[float, ...]
    repetitions: int = 1

    @property
    def harmonics(self) -> int:
        return len(self.a_rad_s)

    @property
    def duration_s(self) -> float:
        return self.period_s * self.repetitions

    @property
    def omega(self) -> float:
        """The fundamental w (rad/s)."""
        return 2.0 * math.pi / self.period_s

    def evaluate(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(q, v, acc) at times t (s)."""
        w = self.omega
        m = np.arange(1, self.harmonics + 1, dtype=np.float64)
        a = np.asarray(self.a_rad_s)
        b = np.asarray(self.b_rad_s)
        phase = np.outer(np.asarray(t, dtype=np.float64), m * w)
        c, s = np.cos(phase), np.sin(phase)
        q = self.start_rad + (s @ (a / (m * w)) + (1.0 - c) @ (b / (m * w)))
        v = c @ a + s @ b
        acc = (c @ (b * m * w)) - (s @ (a * m * w))
        return q, v, acc

    def reference(self, t: FloatArray, closed_loop: tuple[float, float]) -> FloatArray:
        """The reference whose closed-loop response, with the loop's transfer function
        H(s) = (w0^2 + 2 zeta w0 s)/(s^2 + 2 zeta w0 s + w0^2) (the control law (34) with the
        gains (37) on the plant it was designed for), is this motion: each harmonic divided by
        H(j m w); ``closed_loop`` = (w0 rad/s, zeta)."""
        w0, zeta = closed_loop
        w = self.omega
        m = np.arange(1, self.harmonics + 1, dtype=np.float64)
        a = np.asarray(self.a_rad_s)
        b = np.asarray(self.b_rad_s)
        # q - mean = Re(Q_m e^{j m w t}) with Q_m = (-b_m - j a_m)/(m w)
        Q = (-b - 1j * a) / (m * w)
        s = 1j * m * w
        H = (w0 * w0 + 2.0 * zeta * w0 * s) / (s * s + 2.0 * zeta * w0 * s + w0 * w0)
        R = Q / H
        mean = self.start_rad + float(np.sum(b / (m * w)))
        phase = np.outer(np.asarray(t, dtype=np.float64), m * w)
        return np.asarray(mean + np.cos(phase) @ R.real - np.sin(phase) @ R.imag)


def motion_from(
    z: FloatArray, basis: FloatArray, period_s: float, start_rad: float, repetitions: int
) -> FourierMotion:
    """The motion of null-space coordinates z (speed units, rad/s)."""
    x = basis @ z
    h = basis.shape[0] // 2
    return FourierMotion(
        period_s, start_rad, tuple(map(float, x[:h])), tuple(map(float, x[h:])), repetitions
    )
