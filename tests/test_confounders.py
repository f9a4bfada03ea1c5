"""The inference over torques the model lacks (estimation.confounders) against closed forms.

Oracles: numpy's least squares of [W, z] (a candidate with an unbounded prior is the
augmented fit), the Bayesian linear regression written out in the test (the posterior of a
Gaussian prior), W^+ z for the sensitivity, and the collinear limit, where the prior alone
decides the parameter's spread.
"""

from __future__ import annotations

import numpy as np
import pytest

from camplat_ident.estimation.confounders import (
    Confounders,
    candidate_columns,
    confounders,
    family_prior,
    posterior,
)

RNG = np.random.default_rng(7)


def _rows(m: int = 4000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A model regressor W (acc, v, sgn v, cos phi) of a slow sine motion, its angle and a
    torque with noise."""
    t = np.linspace(0.0, 20.0, m)
    phi = 0.4 * np.sin(0.7 * t) + 0.1 * np.sin(2.3 * t)
    v = np.gradient(phi, t)
    acc = np.gradient(v, t)
    W = np.column_stack((acc, v, np.tanh(v / 0.02), np.cos(phi)))
    p = np.array([0.02, 0.1, 0.3, 0.5])
    y = W @ p + 0.01 * RNG.standard_normal(m)
    return W, phi, y


def _conf(W: np.ndarray, y: np.ndarray, Z: np.ndarray, sigma: float) -> Confounders:
    shapes = tuple(("position", f"z{i}") for i in range(Z.shape[1]))
    # a batch covariance whose per-row residual variance is sigma^2
    cov = sigma**2 * np.linalg.inv(W.T @ W)
    conf = confounders(W, y, cov, shapes, Z)
    assert conf is not None
    return conf


def test_an_unbounded_prior_is_the_augmented_least_squares() -> None:
    W, phi, y = _rows()
    z = np.sin(3.0 * phi) + 0.2 * phi
    y = y + 0.05 * z
    conf = _conf(W, y, z[:, None], 0.01)
    post = posterior(conf, np.array([1e9]))
    own, *_ = np.linalg.lstsq(W, y, rcond=None)
    both, *_ = np.linalg.lstsq(np.column_stack((W, z)), y, rcond=None)
    np.testing.assert_allclose(own + post.shift, both[:4], rtol=1e-7, atol=1e-12)
    # its covariance: sigma^2 [(X'X)^-1] of the augmented regression
    X = np.column_stack((W, z))
    np.testing.assert_allclose(post.cov, 1e-4 * np.linalg.inv(X.T @ X)[:4, :4], rtol=1e-6)


def test_posterior_is_the_bayesian_linear_regression() -> None:
    W, phi, y = _rows()
    Z = np.column_stack((np.sin(2 * phi), np.cos(2 * phi), np.ones(phi.size)))
    sigma, tau = 0.01, np.array([0.05, 0.02, 0.1])
    conf = _conf(W, y, Z, sigma)
    post = posterior(conf, tau)
    X = np.hstack((W, Z))
    precision = X.T @ X / sigma**2 + np.diag(np.r_[np.zeros(4), 1.0 / tau**2])
    mean = np.linalg.solve(precision, X.T @ y / sigma**2)
    own, *_ = np.linalg.lstsq(W, y, rcond=None)
    np.testing.assert_allclose(own + post.shift, mean[:4], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(post.cov, np.linalg.inv(precision)[:4, :4], rtol=1e-7)
    # a zero prior leaves the candidate out: the model's own fit and covariance
    none = posterior(conf, np.zeros(3))
    np.testing.assert_allclose(none.shift, 0.0, atol=1e-12)
    np.testing.assert_allclose(none.cov, sigma**2 * np.linalg.inv(W.T @ W), rtol=1e-7)


def test_sensitivity_is_the_pseudo_inverse() -> None:
    W, phi, y = _rows()
    Z = np.column_stack((np.sin(5 * phi), phi**2))
    conf = _conf(W, y, Z, 0.01)
    expected = np.linalg.lstsq(W, Z, rcond=None)[0]
    np.testing.assert_allclose(conf.sensitivity(), expected, rtol=1e-7, atol=1e-12)


def test_a_shape_in_the_models_span_spreads_by_its_prior() -> None:
    """A candidate equal to the cos(phi) column: the data cannot tell its amplitude c from
    tau_u, so tau_u's posterior std is the prior's (and the other parameters keep theirs)."""
    W, _, y = _rows()
    sigma, tau = 1e-3, 0.2
    conf = _conf(W, y, W[:, 3:4].copy(), sigma)
    post = posterior(conf, np.array([tau]))
    own = sigma**2 * np.diag(np.linalg.inv(W.T @ W))
    assert post.std[3] == pytest.approx(np.sqrt(own[3] + tau**2), rel=1e-6)
    np.testing.assert_allclose(post.std[:3], np.sqrt(own[:3]), rtol=1e-6)


def test_family_prior_spreads_the_family_over_its_columns() -> None:
    W, phi, y = _rows()
    shapes, Z = candidate_columns(W, phi, y, np.roll(y, 1), offset_cos=True, harmonic=False)
    conf = confounders(W, y, 1e-4 * np.linalg.inv(W.T @ W), shapes, Z)
    assert conf is not None
    prior = family_prior(conf, {"position": 0.3, "lag": 0.5})
    position = [i for i, (f, _) in enumerate(shapes) if f == "position"]
    # the family's total variance is its std squared; families without a std are left out
    assert float(np.sum(prior[position] ** 2)) == pytest.approx(0.09)
    assert prior[[i for i, (f, _) in enumerate(shapes) if f == "lag"]] == pytest.approx(0.5)
    assert np.all(prior[[i for i, (f, _) in enumerate(shapes) if f == "stribeck"]] == 0)
    # the model's own cos(phi) is not a candidate; sin(phi) is (the cos model has no tau_v)
    assert "cos(1 phi)" not in {s for _, s in shapes}
    assert ("position", "sin(1 phi)") in shapes
