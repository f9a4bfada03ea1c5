"""Control law: (35) = (36) with (37); pole locations; ramp tracking with (47)."""

from __future__ import annotations

import numpy as np
import pytest

from camplat_ident.control import (
    closed_loop_polynomial,
    control_current,
    controller_gains,
    desired_polynomial,
)


@pytest.mark.parametrize(("J", "d"), [(2e-3, 1e-2), (6e-3, 1.8e-2), (95.0, 203.0)])
def test_closed_loop_polynomial_equals_desired(J: float, d: float) -> None:
    km, T, lam, zeta = 0.1, 1e-3, 5.0, 1.1
    k1, k2, _, _, omega0, t_s = controller_gains(J, d, km, lam, zeta)
    assert t_s == pytest.approx(lam * np.sqrt(J), rel=1e-15)
    assert omega0 == pytest.approx(4.6 / (zeta * t_s), rel=1e-15)
    np.testing.assert_allclose(
        closed_loop_polynomial(J, d, km, k1, k2, T),
        desired_polynomial(omega0, zeta, T),
        rtol=1e-12,
        atol=1e-14,
    )
    # independent check: eigenvalues of the discretised loop (6) with u = -k1 phi - k2 v
    M = np.array([[1.0, T], [-T * km * k1 / J, 1.0 - T * d / J - T * km * k2 / J]])
    poles = np.sort_complex(np.linalg.eigvals(M))
    desired = np.sort_complex(np.roots(desired_polynomial(omega0, zeta, T)))
    np.testing.assert_allclose(poles, desired, rtol=1e-9)
    # zeta > 1: real poles, no overshoot
    assert np.all(np.abs(poles.imag) < 1e-12)


def _run_loop(J: float, d: float, d_hat: float, ref: np.ndarray) -> np.ndarray:
    km, T = 0.1, 1e-3
    k1, k2, w1, w2, _, _ = controller_gains(J, d_hat, km, 5.0, 1.1)
    phi, v = 0.0, 0.0
    out = np.empty(ref.size - 1)
    for k in range(ref.size - 1):
        out[k] = phi
        u = control_current(
            ref[k], ref[k + 1], T, k1, k2, w1, w2, phi, v, 0.0, 0.0, 0.0, 0.0, True, km, 0.0, 1e9
        )
        phi, v = phi + T * v, v + T / J * (km * u - d * v)
    return out


def test_ramp_is_tracked_without_steady_state_error() -> None:
    T = 1e-3
    t = np.arange(20001) * T
    ref = np.deg2rad(5.0) * t
    phi = _run_loop(2e-3, 1e-2, 1e-2, ref)
    err = ref[:-1] - phi
    assert abs(err[-1]) < 1e-9 * ref[-1]
    assert abs(err[-1000:]).max() < 1e-9
    # with d_hat != d the ramp error settles at a non-zero value ((44)-(47))
    biased = ref[:-1] - _run_loop(2e-3, 1e-2, 0.5e-2, ref)
    assert abs(biased[-1]) > 1e-4
