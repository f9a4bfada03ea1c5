"""Torques the model lacks and how far they leave the batch fit's parameters undetermined.

The batch fit's regression km*I_f = W p holds exactly only for the model. An axis may carry
other torques of known shape z(t) and unknown amplitude c: cogging or a load ripple of low
order, a Coulomb friction that varies with the angle, Stribeck friction, a constant torque
(asymmetric Coulomb friction, a current-sensor offset), a current that lags by part of a
sample. Least squares then returns p + W^+ z c: the part of z in W's span is absorbed by the
parameters however small the residual stays, and that is the case the residual and the
sandwich covariance cannot show (a ripple of less than one period over the motion's span
looks like part of tau_u*cos(phi)).

So the parameters are inferred over all these model structures at once: the regression on
[W, Z] with every candidate column, each amplitude with a zero-mean Gaussian prior of the size
the family's bound allows, p without one (:func:`posterior`). Where the data separate a shape
from W they determine its amplitude and the parameters stay as narrow as the noise makes them;
where they cannot, the prior's amplitude moves the parameters and their covariance grows by
exactly that much. Several effects at once are fitted together, so one does not bias the
inference about another.

This module holds the normal equations of [W, Z] on the batch fit's rows (``Confounders``);
the bounds rule (analysis.assess) chooses the priors. The columns are not filtered as W's are:
each is a smooth function of the filtered angle, or the filtered sgn(v) times one, below the
fit's cut-off, where the zero-phase low-pass passes it. Amplitudes are in torque units at the
shape's peak (a lag's in samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

HARMONICS = tuple(range(1, 13))  # cycles per turn of the position-dependent candidates
STRIBECK_SPEEDS = (0.03, 0.1, 0.3)  # Stribeck speeds, shares of the fitted samples' RMS speed
LEGENDRE_ORDERS = (0, 1, 2, 3)  # a linear axis's position torques: over the stroke's span
# families: what the candidate is, and the experiment that separates it from the model
FAMILIES: dict[str, tuple[str, str]] = {
    "position": (
        "a torque that varies with the position (cogging, a load ripple)",
        "move over a wider angle, several periods of the ripple",
    ),
    "coulomb_position": (
        "a Coulomb friction that varies with the position",
        "move in both directions over a wider angle",
    ),
    "stribeck": (
        "Stribeck friction (more friction at low speed)",
        "hold several constant speeds, slow and fast, in both directions",
    ),
    "constant": (
        "a constant torque (a current-sensor offset or an asymmetric Coulomb friction)",
        "move over a wider angle, where cos(phi) changes more",
    ),
    "lag": (
        "a current that lags the torque by up to a sample",
        "log the current at the encoder's instant, or excite with slower current changes",
    ),
}


@dataclass(frozen=True)
class Confounders:
    """The information of the regression on [W, Z] (W the model's columns, Z the candidates'),
    columns scaled to unit RMS: ``information`` = X_s'X_s / sigma^2, ``score`` = X_s'y /
    sigma^2, with ``sigma2`` the residual's variance per row that the batch fit's sandwich
    covariance implies (so its correlation counts). ``scale``: the columns' RMS; ``shapes``:
    (family, shape) of each column of Z."""

    shapes: tuple[tuple[str, str], ...]
    information: FloatArray
    score: FloatArray
    scale: FloatArray
    sigma2: float = math.nan

    @property
    def n_p(self) -> int:
        """The model's parameters (W's columns)."""
        return self.scale.size - len(self.shapes)

    def describe(self, column: int) -> str:
        """What candidate column ``column`` (of Z) is, in words, with its shape."""
        family, shape = self.shapes[column]
        return f"{FAMILIES[family][0]}, {shape}"

    def sensitivity(self) -> FloatArray:
        """(n_p, Q): W^+ z per unit amplitude of each candidate column, the parameters'
        change when the model is fitted to data with that torque (in the axis's units)."""
        k = self.n_p
        A = self.information
        s = np.linalg.solve(A[:k, :k], A[:k, k:])
        return np.asarray(s * self.scale[k:][None, :] / self.scale[:k, None])


@dataclass(frozen=True)
class Posterior:
    """p's change from the model's own least squares and its covariance, when every
    candidate amplitude has a Gaussian prior of std ``prior_std`` (:func:`posterior`)."""

    shift: FloatArray
    cov: FloatArray

    @property
    def std(self) -> FloatArray:
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))


def candidate_columns(
    W: FloatArray,
    phi: FloatArray,
    y: FloatArray,
    y_before: FloatArray,
    offset_cos: bool,
    harmonic: bool,
    v_rms: float | None = None,
) -> tuple[tuple[tuple[str, str], ...], FloatArray]:
    """The candidates' columns at the fitted samples W's rows are: (family, shape) per
    column and Z (m, Q).

    ``phi``: the filtered angle at those samples, ``y``/``y_before``: the filtered torque
    there and a sample earlier (a lag's column is their difference). Rotary axes (the cos and
    harmonic models) take harmonics of the angle; a linear one (const) Legendre polynomials
    over the stroke. The Stribeck speeds are shares of ``v_rms``, by default the rows' RMS
    speed (a designed motion gives its weighted one, which moves smoothly with the motion)."""
    sgn = W[:, 2]
    v = W[:, 1]
    shapes: list[tuple[str, str]] = []
    cols: list[FloatArray] = []

    def add(family: str, shape: str, col: FloatArray) -> None:
        shapes.append((family, shape))
        cols.append(col)

    if offset_cos:
        for n in HARMONICS:
            s, c = np.sin(n * phi), np.cos(n * phi)
            if n > 1:  # cos(phi) is the model's; sin(phi) too with the harmonic model
                add("position", f"cos({n} phi)", c)
            if n > 1 or not harmonic:
                add("position", f"sin({n} phi)", s)
            add("coulomb_position", f"sgn(v) sin({n} phi)", sgn * s)
            add("coulomb_position", f"sgn(v) cos({n} phi)", sgn * c)
    else:
        # over the stroke; P0, a position torque's mean there, is the const model's own
        # column: only its prior tells them apart
        lo, hi = float(np.min(phi)), float(np.max(phi))
        x = (2.0 * phi - (lo + hi)) / max(hi - lo, 1e-300)
        legendre = {0: np.ones(phi.size), 1: x, 2: 1.5 * x * x - 0.5, 3: 2.5 * x**3 - 1.5 * x}
        for order in LEGENDRE_ORDERS:
            add("position", f"P{order}(x) over the stroke", legendre[order])
            add("coulomb_position", f"sgn(v) P{order}(x) over the stroke", sgn * legendre[order])
    add("constant", "a constant", np.ones(phi.size))
    if v_rms is None:
        v_rms = float(np.sqrt(np.mean(v * v)))
    for share in STRIBECK_SPEEDS:
        vs = max(share * v_rms, 1e-300)
        add("stribeck", f"sgn(v) exp(-(v/{share:g} v_rms)^2)", sgn * np.exp(-((v / vs) ** 2)))
    add("lag", "km (I_k - I_k-1)", y - y_before)
    return tuple(shapes), np.column_stack(cols)


def confounders(
    W: FloatArray,
    y: FloatArray,
    cov: FloatArray,
    shapes: tuple[tuple[str, str], ...],
    Z: FloatArray,
) -> Confounders | None:
    """The information of [W, Z] on the rows ``W``, ``y`` (module docstring); ``cov``: the
    batch fit's covariance of p. None when W is singular there or cov is not finite."""
    X = np.hstack((W, Z))
    scale = np.sqrt(np.mean(X * X, axis=0))
    scale[~(scale > 0)] = 1.0
    Xs = X / scale
    A = Xs.T @ Xs
    b = Xs.T @ y
    k = W.shape[1]
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(b))):
        return None
    try:
        inv_w = np.linalg.inv(A[:k, :k])
    except np.linalg.LinAlgError:
        return None
    d = np.diag(inv_w) / scale[:k] ** 2  # [(W'W)^-1]_jj
    ratios = np.diag(cov) / d
    if not (np.all(np.isfinite(ratios)) and np.all(d > 0)):
        return None
    sigma2 = max(float(np.max(ratios)), 1e-300)
    return Confounders(shapes, A / sigma2, b / sigma2, scale, sigma2)


def posterior(conf: Confounders, prior_std: FloatArray) -> Posterior:
    """p's change from the model's own least squares, and its covariance, in the regression
    on [W, Z] with a zero-mean Gaussian prior of std ``prior_std`` (Q,) on each candidate
    amplitude (0: the candidate is left out) and none on p."""
    k = conf.n_p
    keep = np.flatnonzero(prior_std > 0)
    idx = np.concatenate((np.arange(k), k + keep))
    A = conf.information[np.ix_(idx, idx)].copy()
    b = conf.score[idx]
    prior = prior_std[keep] * conf.scale[k + keep]  # in the scaled columns' units
    A[k:, k:] += np.diag(1.0 / prior**2)
    full = np.linalg.solve(A, b)
    cov_s = np.linalg.inv(A)[:k, :k]
    own = np.linalg.solve(conf.information[:k, :k], conf.score[:k])
    scale = conf.scale[:k]
    shift = (full[:k] - own) / scale
    return Posterior(shift=shift, cov=cov_s / np.outer(scale, scale))


def family_prior(conf: Confounders, stds: dict[str, float]) -> FloatArray:
    """Each candidate column's prior std from its family's: std / sqrt(columns of the
    family), so that the family's total RMS amplitude is its std whatever the number of
    shapes it is spread over."""
    counts: dict[str, int] = {}
    for family, _ in conf.shapes:
        counts[family] = counts.get(family, 0) + 1
    return np.array(
        [stds.get(f, 0.0) / math.sqrt(counts[f]) for f, _ in conf.shapes], dtype=np.float64
    )
