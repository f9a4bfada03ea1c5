"""The recommended-bounds rule: what the data and the torques the model lacks leave of each
parameter, and the thresholds of the assessment.

The bounds seed a controller's projection, so they must hold for what else could have made
the log, not only for its noise (the reasoning: docs/estimators.md, "Recommended bounds").
With a batch fit, p_j's bounds are the hull of

    p_batch_j + c_j +- (K max(std_j, std_post_j) + r |p_j|)   for c_j in {0, shift_f,j},

K = 4, r = max(model_allowance, model_factor x the fit's relative torque error) for what
scales with each parameter (the filter's and the differences' discretisation), widened to
include the replayed estimate (or, when the two disagree, its own interval). std_post comes
from the regression with the columns of all the torques the model lacks
(:mod:`camplat_ident.estimation.confounders`: position torques, position-dependent and
Stribeck friction, a constant torque, a current lag), each family's amplitudes with a Gaussian
prior (AssessmentOptions: shares of |tau_c| and of the peak torque), shift_f the change of the
estimate when family f alone is added: in torque units, carried to p through the regressor,
wide where the data cannot tell a shape from the model and narrow where they can.

A parameter widened so by a named shape gets a warning that names it and the experiment that
separates it; where its bounds would reach beyond max_bound_share times its size (tau_u and
tau_v: max(|tau_u|, |tau_c|)) it is withheld instead. A parameter the data did not excite
gets no bounds and a warning naming what it is confounded with: too few informative samples,
motion in one direction (tau_c, tau_u) or a relative std above max_relative_std.

Without a batch fit the replay's bounds are p_hat +- (K sqrt(s_cov^2 + s_traj^2) + shift +
r |p_hat|), r from the replay's relative torque error: s_cov the RLS covariance (sigma_e^2
tau_int G P G'), s_traj the estimate's wander over the converged half, shift the difference
between the step and ramp phases' medians (or two quarters); each parameter's torque must
reach excitation_ratio times the unexplained torque.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camplat_ident.estimation.batch import BatchEstimate
from camplat_ident.estimation.confounders import FAMILIES, Confounders, family_prior, posterior
from camplat_ident.online import ReplayResult
from camplat_ident.results import ParameterQuality, SegmentFit

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class AssessmentOptions:
    """The thresholds of the assessment (identifiability, bounds, trust box, convergence), in
    one record with their defaults; see the module docstring and
    :data:`camplat_ident.results.BOUNDS_RULE` for the rules.

    Attributes
    ----------
    bounds_k : float
        K, the std multiple of the bounds. Default 4.
    model_allowance : float
        The least model-error allowance r (share of |p|). Default 0.03.
    model_factor : float
        r = max(model_allowance, model_factor x the batch fit's relative torque error).
        Default 1.25.
    max_relative_std : float
        A parameter with a larger relative std is not identifiable. Default 0.5.
    excitation_ratio : tuple of 4 floats
        Without a batch fit, (J, d, tau_c, tau_u)'s torque must reach this multiple of the
        unexplained torque. Default (2, 0.5, 0.5, 0.5).
    trust_j_factor, trust_std, trust_rel, trust_torque : float
        The replay's trust box around the batch estimate: J within a factor trust_j_factor,
        the others within max(trust_std x std, trust_rel x |p|, trust_torque x torque RMS /
        regressor RMS). Defaults 2, 8, 0.5, 0.5.
    trust_rest : float
        Started from the batch fit, the replay's gate takes the axis as at rest below this
        multiple of the batch fit's rest speed (5 times the velocity noise of its zero-phase
        filtered angle, :attr:`BatchEstimate.rest_speed`), when that is above the data's own
        threshold (:func:`data_options`). The gate reads the Kalman velocity, which lags at
        rests and reversals, where the regression's sgn(v) is then wrong and the residual of
        a set-valued friction sample is many times the signal; the causal input filter
        carries it on. Default 4 (how it was chosen: docs/accuracy.md, the replay's rules).
    min_updates : int
        Informative RLS updates below which the replay says nothing. Default 500.
    information_gain : float
        The final RLS covariance over its initial value must fall below this for every
        parameter (the data informed the estimate). Default 1e-2.
    convergence : float
        Converged: the estimate moved by at most this share in the last quarter. Default 0.05.
    direction_share : (float, float)
        Both directions of motion: the share of updates with a positive velocity lies
        strictly between these. Default (0.05, 0.95).
    phase_share : (float, float)
        The shift is taken between the step and ramp phases when the ramp's share of the
        converged updates lies strictly between these. Default (0.1, 0.9).
    position_torque_std, coulomb_variation_std, stribeck_std : float
        The prior std (the family's total RMS amplitude over its shapes) of a torque that
        varies with the position (harmonics of 1-12 cycles per turn; Legendre polynomials
        over a linear axis's stroke), of a Coulomb friction's variation with the position
        and of the Stribeck friction's excess, as shares of |tau_c|: a quarter of the
        largest such effects on real drives (60 %, 30 % and 50 % of tau_c), which K = 4 std
        then cover. Defaults 0.15, 0.075, 0.125.
    constant_torque_std, current_offset_std : float
        A constant torque's prior std: this share of |tau_c| (a quarter of a 30 % asymmetry
        of the Coulomb friction) plus this share of the log's peak torque km*max|I| (a
        quarter of a 2 % sensor offset of a current limit up to 2.5 times the peak).
        Defaults 0.075, 0.0125.
    current_lag_std_samples : float
        The prior std of the current's lag beyond the fitted timing, in samples (a quarter
        of one sample). Default 0.25.
    max_bound_share : float
        A parameter whose bounds, widened for a named confounder, would reach further than
        this multiple of its size (tau_u, tau_v: of max(|tau_u|, |tau_c|)) is withheld.
        Default 2.
    """

    bounds_k: float = 4.0
    model_allowance: float = 0.03
    model_factor: float = 1.25
    max_relative_std: float = 0.5
    excitation_ratio: tuple[float, float, float, float] = (2.0, 0.5, 0.5, 0.5)
    trust_j_factor: float = 2.0
    trust_std: float = 8.0
    trust_rel: float = 0.5
    trust_torque: float = 0.5
    trust_rest: float = 4.0
    min_updates: int = 500
    information_gain: float = 1e-2
    convergence: float = 0.05
    direction_share: tuple[float, float] = (0.05, 0.95)
    phase_share: tuple[float, float] = (0.1, 0.9)
    position_torque_std: float = 0.15
    coulomb_variation_std: float = 0.075
    stribeck_std: float = 0.125
    constant_torque_std: float = 0.075
    current_offset_std: float = 0.0125
    current_lag_std_samples: float = 0.25
    max_bound_share: float = 2.0


ASSESSMENT = AssessmentOptions()  # the defaults analyze uses


@dataclass(frozen=True)
class ReplayStatistics:
    """What the assessment takes from a replay's informative updates (:class:`_Updates`)."""

    p_hat: FloatArray  # the reported estimate (before late resets, see _replay_statistics)
    late_reset_warning: str | None
    n_updates: int
    sigma2: float  # mean square a-priori error of the converged half of the updates
    tau_int: float  # its integrated autocorrelation time (samples)
    s_cov: FloatArray  # std of p from the RLS covariance, scaled by sigma2 and tau_int
    s_traj: FloatArray  # std of p over the converged half (NaN: fewer than two updates)
    shift: FloatArray  # |median difference| of p between the two parts of shift_basis
    shift_basis: str
    p_late: FloatArray | None  # p_hat at three quarters of the updates
    positive_share: float  # of the updates with a positive velocity estimate


@dataclass(frozen=True)
class Verdict:
    """Per parameter: the estimate, its std, the recommended bounds and the quality."""

    estimate: dict[str, float]
    std: dict[str, float]
    bounds: dict[str, tuple[float, float] | None]
    quality: dict[str, ParameterQuality]
    allowance: float  # the model-error allowance of the bounds rule
    warnings: tuple[str, ...]


@dataclass(frozen=True)
class ModelError:
    """The batch bounds' model-error part of each parameter, below and above the estimate
    beyond K std (:func:`model_error`): ``named`` the part the torques the model lacks take,
    ``confounder`` the candidate that takes most of it (None: noise and r |p| decide)."""

    below: FloatArray
    above: FloatArray
    floor: FloatArray  # r |p|
    named: FloatArray
    confounder: tuple[str | None, ...]
    family: tuple[str | None, ...]


def prior_stds(tau_c: float, a: AssessmentOptions, peak_torque: float) -> dict[str, float]:
    """Each candidate family's prior std (torque units; the lag's in samples): shares of the
    Coulomb friction's estimate |tau_c| and, for a current-sensor offset, of the log's peak
    torque km*max|I|."""
    tau_c = abs(tau_c)
    return {
        "position": a.position_torque_std * tau_c,
        "coulomb_position": a.coulomb_variation_std * tau_c,
        "stribeck": a.stribeck_std * tau_c,
        "constant": a.constant_torque_std * tau_c + a.current_offset_std * peak_torque,
        "lag": a.current_lag_std_samples,
    }


def model_error(batch: BatchEstimate, a: AssessmentOptions, peak_torque: float) -> ModelError:
    """The bounds' model-error part of a batch fit (:func:`model_error_of`)."""
    return model_error_of(
        batch.p, batch.std, batch.relative_torque_error, batch.confounders, a, peak_torque
    )


def model_error_of(
    p: FloatArray,
    std: FloatArray,
    relative_torque_error: float,
    conf: Confounders | None,
    a: AssessmentOptions,
    peak_torque: float,
) -> ModelError:
    """The bounds' model-error part (the bounds rule, BOUNDS_RULE) of an estimate p with std
    ``std``: r |p| with r = max(model_allowance, model_factor x the fit's relative torque
    error), for what scales with each parameter (the filter's and the differences'
    discretisation, a residual of no particular shape); and the reach of the inference over
    the torques the model lacks (:func:`camplat_ident.estimation.confounders.posterior`, each
    family's amplitudes with a prior of its std): K std of all families at once about the
    model's estimate and about each family's posterior mean, beyond K std of the batch fit.
    A designed experiment's prediction calls it with its predicted std and information."""
    rel = relative_torque_error
    r = max(a.model_allowance, a.model_factor * rel if math.isfinite(rel) else 0.0)
    base = r * np.abs(p)
    none: tuple[str | None, ...] = (None,) * p.size
    if conf is None or conf.n_p != p.size:
        return ModelError(base, base, base, np.zeros(p.size), none, none)
    try:
        return _inferred_model_error(conf, p, std, a, peak_torque, base)
    except np.linalg.LinAlgError:  # singular on the sampled rows: the noise and r |p| only
        return ModelError(base, base, base, np.zeros(p.size), none, none)


def _inferred_model_error(
    conf: Confounders,
    p: FloatArray,
    std: FloatArray,
    a: AssessmentOptions,
    peak_torque: float,
    base: FloatArray,
) -> ModelError:
    """:func:`model_error_of`'s part from the torques the model lacks."""
    k = a.bounds_k
    prior = family_prior(conf, prior_stds(float(p[2]), a, peak_torque))
    post = posterior(conf, prior)
    families = sorted({f for f, _ in conf.shapes})
    in_family = {f: np.array([g == f for g, _ in conf.shapes]) for f in families}
    # the structures: the model, and the model with each family; each centre with the
    # spread of all families at once (the centre of all at once overfits: its ~50 columns
    # take the residual of the model's own errors)
    shifts = [np.zeros(p.size)] + [posterior(conf, prior * in_family[f]).shift for f in families]
    spread = k * np.maximum(post.std, std)
    low = np.max([spread - c for c in shifts], axis=0)
    high = np.max([spread + c for c in shifts], axis=0)
    reach_below = np.maximum(0.0, low - k * std)
    reach_above = np.maximum(0.0, high - k * std)
    named = np.maximum(reach_below, reach_above)
    # which family takes most: the posterior's variance without it; then its column that
    # moves the parameter most at its prior
    var = np.diag(post.cov)
    drop = {f: var - np.diag(posterior(conf, prior * ~in_family[f]).cov) for f in families}
    reach = np.abs(conf.sensitivity()) * prior[None, :]
    which: list[str | None] = []
    fam: list[str | None] = []
    for j in range(p.size):
        if named[j] <= 0:
            which.append(None)
            fam.append(None)
            continue
        f = max(families, key=lambda g: drop[g][j])
        cols = np.flatnonzero(in_family[f]).tolist()
        which.append(conf.describe(max(cols, key=lambda i: reach[j, i])))
        fam.append(f)
    return ModelError(base + reach_below, base + reach_above, base, named, tuple(which), tuple(fam))


def identify(
    stats: ReplayStatistics,
    fit: SegmentFit,
    batch: BatchEstimate | None,
    result: ReplayResult,
    *,
    names: tuple[str, ...],
    p0: FloatArray,
    both_directions: bool,
    peak_torque: float,
    a: AssessmentOptions,
) -> Verdict:
    """Identifiability and the recommended bounds of each parameter (the bounds rule,
    BOUNDS_RULE): from the batch fit's information where there is one, else the replay's."""
    p_hat, s_cov, s_traj, shift = stats.p_hat, stats.s_cov, stats.s_traj, stats.shift
    n_upd, p_late = stats.n_updates, stats.p_late
    n_p = len(names)
    n = result.theta.size
    std = np.sqrt(s_cov**2 + np.nan_to_num(s_traj) ** 2)
    info_gain = np.diag(result.covariance) / p0
    rel_std = std / np.maximum(np.abs(p_hat), 1e-300)
    warnings: list[str] = []
    estimate: dict[str, float] = {}
    stds: dict[str, float] = {}
    bounds: dict[str, tuple[float, float] | None] = {}
    unexplained = fit.torque_rms_error
    regressor_rms = fit.regressor_rms
    rel_torque = batch.relative_torque_error if batch is not None else fit.relative_torque_error
    allowance = max(
        a.model_allowance,
        a.model_factor * rel_torque if math.isfinite(rel_torque) else 0.0,
    )
    per_parameter: dict[str, ParameterQuality] = {}
    b_p = batch.p if batch is not None else np.full(n_p, np.nan)
    b_std = batch.std if batch is not None else np.full(n_p, np.nan)
    model = model_error(batch, a, peak_torque) if batch is not None else None
    # tau_v (harmonic) is excited as tau_u is
    ratios = (*a.excitation_ratio, a.excitation_ratio[3])
    enough = n_upd >= a.min_updates or (batch is not None and batch.n_fitted >= a.min_updates)
    for j, name in enumerate(names):
        ratio = (
            abs(p_hat[j]) * regressor_rms[j] / unexplained
            if unexplained and math.isfinite(regressor_rms[j])
            else math.nan
        )
        s_replay = math.hypot(s_cov[j], float(np.nan_to_num(s_traj[j])))
        h_replay = a.bounds_k * s_replay + shift[j] + allowance * abs(p_hat[j])
        confounded = ""
        if model is not None:
            # information from the batch fit: its covariance and the model error
            scale = max(abs(b_p[j]), 1e-300)
            info_rel_std = float(b_std[j]) / scale
            below = a.bounds_k * float(b_std[j]) + float(model.below[j])
            above = a.bounds_k * float(b_std[j]) + float(model.above[j])
            noise = a.bounds_k * math.hypot(float(b_std[j]), s_replay)
            agree = (
                b_p[j] - noise - float(model.below[j])
                <= p_hat[j]
                <= b_p[j] + noise + float(model.above[j])
            )
            excited = (
                enough
                and bool(np.isfinite(b_p[j]))
                and (both_directions or name in ("J", "d"))
                and info_rel_std < a.max_relative_std
            )
            # an unbalance is measured against the friction it is told apart from
            size = max(scale, abs(b_p[2])) if j >= 3 else scale
            cand, family = model.confounder[j], model.family[j]
            # named when the torques the model lacks widen the bounds more than the noise and
            # r |p| do
            floor = max(a.bounds_k * float(b_std[j]), float(model.floor[j]))
            if cand is not None and model.named[j] > floor:
                confounded = (
                    f"{name} is confounded with {cand}: with the torques the model lacks at "
                    f"their prior sizes the data leave it {float(model.named[j]):.3g} less "
                    "certain than the noise does"
                )
            if excited and confounded and max(below, above) > a.max_bound_share * size:
                excited = False
                warnings.append(
                    f"{confounded}, more than {a.max_bound_share:g} times "
                    f"{'its' if size == scale else 'the Coulomb friction'} size; no bounds "
                    f"recommended. To separate them: {FAMILIES[family][1]}"  # type: ignore[index]
                )
                confounded = ""
        else:
            info_rel_std = float(rel_std[j])
            agree = True
            below = above = math.nan
            excited = (
                enough
                and bool(np.isfinite(p_hat[j]))
                and bool(np.all(info_gain[:n] < a.information_gain))
                and (both_directions or name in ("J", "d"))
                and info_rel_std < a.max_relative_std
                and (not math.isfinite(ratio) or ratio >= ratios[j])
            )
        if name == "J":
            excited = excited and (b_p[0] > 0 if batch is not None else p_hat[0] > 0)
        change = abs(p_hat[j] - p_late[j]) if p_late is not None else math.inf
        converged = bool(change <= a.convergence * abs(p_hat[j]) + 1e-12)
        per_parameter[name] = ParameterQuality(
            excited=bool(excited),
            converged=converged,
            relative_std=float(rel_std[j]) if np.isfinite(rel_std[j]) else None,
            batch_relative_std=info_rel_std if batch is not None else None,
            replay_agrees_with_batch=bool(agree) if batch is not None else None,
            excitation_ratio=float(ratio) if math.isfinite(ratio) else None,
            model_allowance=(
                (float(model.below[j]), float(model.above[j])) if model is not None else None
            ),
            confounder=model.confounder[j] if model is not None else None,
        )
        estimate[name] = float(p_hat[j])
        stds[name] = float(std[j])
        if excited:
            if batch is None:
                lo, hi = p_hat[j] - h_replay, p_hat[j] + h_replay
            elif agree:  # the batch interval, widened to the replayed estimate
                lo = min(b_p[j] - below, p_hat[j])
                hi = max(b_p[j] + above, p_hat[j])
            else:
                # they disagree: which one the data's unmodelled dynamics bias is not known
                # (the batch fit is off on a long log of the paper's rig with bearing ripple,
                # the replay on closed loops with noisy currents), so both intervals
                lo = min(b_p[j] - below, p_hat[j] - h_replay)
                hi = max(b_p[j] + above, p_hat[j] + h_replay)
            centre = b_p[j] if batch is not None else p_hat[j]
            if name == "J":
                lo = max(lo, 0.1 * centre)
            if name == "tau_c" and centre > 0:
                lo = max(lo, 0.0)  # Coulomb friction opposes motion: never negative
            bounds[name] = (float(lo), float(hi))
            if confounded:
                warnings.append(
                    f"{confounded}; the bounds cover it. To narrow them: {FAMILIES[family][1]}"  # type: ignore[index]
                )
        elif not any(w.startswith(f"{name} is confounded with") for w in warnings):
            bounds[name] = None
            why = [f"{n_upd} informative updates"]
            if not (both_directions or name in ("J", "d")):
                why.append("motion in one direction")
            if info_rel_std >= a.max_relative_std:
                why.append(f"relative std {info_rel_std:.2g}")
            if batch is None and math.isfinite(ratio) and ratio < ratios[j]:
                why.append(f"its torque is {ratio:.2g} times the unexplained torque")
            warnings.append(
                f"{name} is not identifiable from this segment (too little excitation: "
                + ", ".join(why)
                + "); it is confounded with "
                + _partner(j, names, both_directions, batch, model)
                + "; no bounds recommended"
            )
        else:
            bounds[name] = None
        # (with no update the replay's estimate is its start: nothing to converge or compare)
        if excited and not converged and n_upd:
            warnings.append(f"{name} has not converged (moved {change:.3g} in the last quarter)")
        if batch is not None and excited and not agree and n_upd:
            warnings.append(
                f"{name}: the replayed estimate {p_hat[j]:.4g} and the batch estimate "
                f"{b_p[j]:.4g} disagree beyond their uncertainty; the bounds cover both"
            )
    return Verdict(estimate, stds, bounds, per_parameter, allowance, tuple(warnings))


def _partner(
    j: int,
    names: tuple[str, ...],
    both_directions: bool,
    batch: BatchEstimate | None,
    model: ModelError | None,
) -> str:
    """What a parameter the data do not determine is confounded with, for its warning: on a
    motion in one direction the Coulomb friction and an offset torque (sgn(v) is constant),
    else the torque the model lacks that widens it most, else the parameter it is most
    correlated with in the batch fit, else the noise."""
    name = names[j]
    if not both_directions and name in ("tau_c", "tau_u", "tau_v"):
        other = "the offset torque" if name == "tau_c" else "the Coulomb friction"
        return f"{other} (the motion goes one way: sgn(v) is constant)"
    if model is not None and model.confounder[j] is not None:
        return str(model.confounder[j])
    if batch is None:
        return "the noise (too few informative samples)"
    cov = np.asarray(batch.cov, dtype=np.float64)
    k = min(len(names), cov.shape[0])
    std = np.sqrt(np.clip(np.diag(cov)[:k], 0.0, None))
    if k > 1 and np.all(np.isfinite(cov[:k, :k])) and np.all(std > 0):
        corr = np.abs(cov[j, :k] / (std[j] * std))
        corr[j] = -1.0
        i = int(np.argmax(corr))
        return f"{names[i]} (correlation {corr[i]:.3f} in the fit)"
    return "the noise (too few informative samples)"
