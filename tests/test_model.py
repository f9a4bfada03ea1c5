"""theta <-> p maps (8) and option validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from camplat_ident import (
    AxisConstants,
    BoundsOptions,
    ControlOptions,
    EstimatorOptions,
    FilterOptions,
    GateOptions,
    KalmanOptions,
    OptionError,
    PlantParams,
    RegressionForm,
    ResetOptions,
    RlsOptions,
    params_from_theta,
    theta_from_params,
)

AXIS = AxisConstants(km_nm_per_a=0.1, sample_time_s=1e-3)


@pytest.mark.parametrize("form", list(RegressionForm))
def test_theta_p_round_trip(form: RegressionForm) -> None:
    rng = np.random.default_rng(1)
    for _ in range(200):
        p = PlantParams(
            J_kgm2=float(rng.uniform(1e-4, 1.0)),
            d_nms_per_rad=float(rng.uniform(-0.1, 1.0)),
            tau_c_nm=float(rng.uniform(0.0, 1.0)),
            tau_u_nm=float(rng.uniform(-1.0, 1.0)),
        )
        theta = theta_from_params(p, AXIS, form)
        back = params_from_theta(theta, AXIS, form)
        np.testing.assert_allclose(back, p.as_array(), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(
            theta_from_params(PlantParams.from_array(back), AXIS, form),
            theta,
            rtol=1e-12,
            atol=1e-15,
        )


def test_paper_theta_matches_eq_8_with_errata() -> None:
    J, d, tc, tu = 2e-3, 1e-2, 1e-2, -1e-2
    T, km = AXIS.sample_time_s, AXIS.km_nm_per_a
    theta = theta_from_params(PlantParams(J, d, tc, tu), AXIS, RegressionForm.PAPER)
    expected = [T * d / J - 2, 1 - T * d / J, km * T**2 / J, tc * T**2 / J, tu * T**2 / J]
    np.testing.assert_allclose(theta, expected, rtol=1e-14)
    assert theta[0] + theta[1] == pytest.approx(-1.0, abs=1e-15)  # NOTES 3


def test_paper_d_is_mean_of_both_estimates() -> None:
    # a1 + 2 and 1 - a2 disagree; d must come from their mean
    T, km = AXIS.sample_time_s, AXIS.km_nm_per_a
    J = 2e-3
    theta = np.array([0.004 - 2, 1 - 0.006, km * T**2 / J, 0.0, 0.0])
    p = params_from_theta(theta, AXIS, RegressionForm.PAPER)
    assert p[1] == pytest.approx(0.005 * J / T, rel=1e-9)


@pytest.mark.parametrize(
    ("factory", "name"),
    [
        (lambda: RlsOptions(p0=0.0), "p0"),
        (lambda: RlsOptions(p0=-1.0), "p0"),
        (lambda: ControlOptions(lambda_s_per_sqrt_kgm2=0.0), "lambda_s_per_sqrt_kgm2"),
        (lambda: BoundsOptions(J_kgm2=(2.0, 1.0)), "J_kgm2"),
        (lambda: BoundsOptions(tau_c_nm=(0.5, 0.1)), "tau_c_nm"),
        (lambda: BoundsOptions(J_kgm2=(0.0, 1.0)), "J_kgm2"),
        (lambda: AxisConstants(km_nm_per_a=0.0, sample_time_s=1e-3), "km_nm_per_a"),
        (lambda: AxisConstants(km_nm_per_a=0.1, sample_time_s=-1.0), "sample_time_s"),
        (lambda: ResetOptions(alpha_min=10.0, alpha_max=1.0), "alpha_min"),
        (lambda: PlantParams(J_kgm2=-1.0, d_nms_per_rad=0, tau_c_nm=0, tau_u_nm=0), "J_kgm2"),
    ],
)
def test_invalid_options_name_the_option_and_value(factory: object, name: str) -> None:
    with pytest.raises(OptionError, match=name):
        factory()  # type: ignore[operator]


@pytest.mark.parametrize(
    ("factory", "name"),
    [
        (lambda: FilterOptions(decimation=1.5), "decimation"),
        (lambda: FilterOptions(decimation=True), "decimation"),
        (lambda: FilterOptions(order=2.5), "order"),
        (lambda: ResetOptions(holdoff_updates=math.inf), "holdoff_updates"),
        (lambda: ResetOptions(enabled="no"), "enabled"),
        (lambda: KalmanOptions(p0_diag=1.0), "p0_diag"),
        (lambda: KalmanOptions(p0_diag=(1.0, 1.0, 1.0)), "p0_diag"),
        (lambda: EstimatorOptions(rls=None), "rls"),
        (lambda: EstimatorOptions(filter={}), "filter"),
        (lambda: GateOptions(holdoff_s=1e9), "holdoff_s"),
        (lambda: BoundsOptions(d_nms_per_rad=(0.0,)), "d_nms_per_rad"),
        (lambda: BoundsOptions(d_nms_per_rad="ab"), "d_nms_per_rad"),
    ],
)
def test_option_types_are_checked(factory: object, name: str) -> None:
    with pytest.raises(OptionError, match=name):
        factory()  # type: ignore[operator]


def test_bounds_are_stored_as_float_tuples() -> None:
    b = BoundsOptions(J_kgm2=[1e-3, 2e-3])  # type: ignore[arg-type]
    assert b.J_kgm2 == (1e-3, 2e-3)
    assert isinstance(b.J_kgm2, tuple)
