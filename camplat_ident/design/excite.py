"""The experiment that identifies every parameter: an optimal periodic excitation in closed loop.

Given an axis's estimates (from a log's analysis or typed in) and its limits, find a motion
whose log lets the batch fit determine (J, d, tau_c, tau_u[, tau_v]) as well as the limits
allow, and the reference that makes the platform's controller perform it.

1. **The motion** (:mod:`.fourier`): a Fourier series of H harmonics whose period divides the
   duration, at rest at its start and end, its harmonics at most ``bandwidth_share`` of the
   closed loop's bandwidth w0 (38) so that the loop follows it. On a grid of one period its
   angle, speed and acceleration are linear in its coefficients, and so are the limits, each
   within (1 - margin): the angle within the range, the speed, and the current the box's
   largest J and d need on top of the largest Coulomb and offset torques (:class:`_Search`).
2. **The criterion** on the batch fit's information (:func:`information`): the rows are W =
   (acc, v, sgn v, g(phi)) at the samples the fit keeps (moving faster than the rest speed and
   away from reversals by the fit's margin), with the per-sample torque noise. ``d-optimal``
   minimises log det of the covariance of p inferred over the torques the model lacks (the
   bounds rule's candidate columns with their priors, so that a span too small to tell tau_u
   from a constant torque costs what it costs the bounds), ``condition`` the condition number
   of W with unit-RMS columns (Gautier and Khalil). A few random starts, each at the largest
   size the limits allow and improved by SLSQP within the limits' linear constraints, for
   each of a few harmonic counts; the best is kept. The design sees its inputs to
   SEARCH_DIGITS significant digits, so that digits below an estimate's precision choose
   neither the local optimum nor the prediction.
3. **The reference** is the motion with each harmonic divided by the closed loop's transfer
   function at its frequency (:meth:`.FourierMotion.reference`); the closed loop is then
   simulated with the estimated plant and the controller configured with the design's box
   (:func:`predict`), and the motion shrunk until the simulated angle, speed and current, and
   the reference itself, keep half the margin to their limits.
4. **The prediction**: the batch fit on that simulated log (with the log's current noise and
   encoder quantum), its covariance and the recommended bounds the rule gives from it
   (:func:`camplat_ident.analysis.bounds.model_error`), the median over three noise
   realisations. A design whose log would still leave a parameter withheld is refused: the
   range is too small for it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import optimize

from camplat_ident.analysis.assess import REST_COUNTS_PER_S, REST_SPEED_SHARE
from camplat_ident.analysis.bounds import (
    ASSESSMENT,
    AssessmentOptions,
    model_error,
    prior_stds,
)
from camplat_ident.control import controller_gains
from camplat_ident.design.fourier import FourierMotion, motion_from, rest_basis
from camplat_ident.errors import OptionError
from camplat_ident.estimation.batch import BatchOptions, batch_estimate
from camplat_ident.estimation.confounders import (
    Confounders,
    candidate_columns,
    family_prior,
    posterior,
)
from camplat_ident.model import AxisConstants, OffsetModel, PlantParams
from camplat_ident.options import BoundsOptions, ControlOptions, EstimatorOptions
from camplat_ident.simulation.closed_loop import (
    SensorOptions,
    SimulationResult,
    TruePlant,
    simulate_closed_loop,
)

FloatArray = NDArray[np.float64]
CRITERIA = ("d-optimal", "condition")
MIN_RATE_OVER_BANDWIDTH = 20.0  # the log's rate over the closed loop's bandwidth, at least
CUTOFF_OVER_TOP = 4.0  # the fit's cut-off predicted as this multiple of the top harmonic
PREDICTION_LOGS = 3  # noise realisations of the predicted log whose fits' median is predicted
DEFAULT_BOX_FACTOR = 1.25  # the box about typed estimates (DesignPlant.bounds)
SEARCH_DIGITS = 4  # significant digits of the inputs the design sees (design_experiment)
# the search's finite-difference step, relative to u: the criterion carries rounding noise of
# about 1e-9 (an ill-conditioned posterior), which a smaller step turns into the gradient's
FD_STEP = 1e-6


@dataclass(frozen=True)
class ExcitationLimits:
    """What the experiment must respect, in the axis's units (rad or m, A, s, Hz).

    ``margin``: the share of each limit the designed motion keeps free (its size is set to
    (1 - margin) of the limits; the simulated closed loop must keep at least half of it).
    """

    angle_min_rad: float
    angle_max_rad: float
    max_speed_rad_s: float
    max_current_a: float
    duration_s: float
    rate_hz: float
    margin: float = 0.1

    def __post_init__(self) -> None:
        for name in ("angle_min_rad", "angle_max_rad"):
            if not math.isfinite(getattr(self, name)):
                raise OptionError(f"{name} must be finite, got {getattr(self, name)!r}")
        if not self.angle_max_rad > self.angle_min_rad:
            msg = (
                f"the angle range {self.angle_min_rad:g}..{self.angle_max_rad:g} is empty: "
                "give MIN < MAX"
            )
            raise OptionError(msg)
        for name in ("max_speed_rad_s", "max_current_a", "duration_s", "rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise OptionError(f"{name} must be > 0, got {value!r}")
        if not (0.0 <= self.margin < 0.5):
            raise OptionError(f"margin must be in [0, 0.5), got {self.margin!r}")
        if self.duration_s * self.rate_hz < 200:
            msg = (
                f"{self.duration_s:g} s at {self.rate_hz:g} Hz is "
                f"{self.duration_s * self.rate_hz:.0f} samples: too few for a batch fit; "
                "give at least 200"
            )
            raise OptionError(msg)


@dataclass(frozen=True)
class DesignPlant:
    """The axis the experiment is designed for: the estimate ``params``, the ``box`` of each
    parameter's (min, max) (the current budget takes its worst case, the controller its
    projection), ``km_nm_per_a`` and the offset model."""

    params: PlantParams
    km_nm_per_a: float
    offset_model: OffsetModel = OffsetModel.COS
    box: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        if not (math.isfinite(self.km_nm_per_a) and self.km_nm_per_a > 0):
            raise OptionError(f"km must be > 0, got {self.km_nm_per_a!r}")
        if self.params.tau_c_nm < 0:
            raise OptionError(f"tau_c must be >= 0 (friction), got {self.params.tau_c_nm!r}")
        if self.box and len(self.box) != self.offset_model.n_params:
            msg = f"box has {len(self.box)} entries, the model {self.offset_model.n_params}"
            raise OptionError(msg)

    @property
    def p(self) -> FloatArray:
        return self.params.as_array(self.offset_model.n_params)

    def bounds(self) -> tuple[tuple[float, float], ...]:
        """The box, or a default one about the estimate: J, d and tau_c within a factor
        DEFAULT_BOX_FACTOR, the offsets within +-(DEFAULT_BOX_FACTOR - 1)(|tau_u| + |tau_c|)."""
        if self.box:
            return self.box
        p, f = self.p, DEFAULT_BOX_FACTOR
        out = [tuple(sorted((p[j] / f, p[j] * f))) for j in range(3)]
        for j in range(3, p.size):
            reach = (f - 1.0) * (abs(p[j]) + abs(p[2]))
            out.append((p[j] - reach, p[j] + reach))
        return tuple((float(a), float(b)) for a, b in out)


@dataclass(frozen=True)
class SensorNoise:
    """The log's noise as the batch fit sees it: ``torque_noise_nm`` the per-sample std of
    the torque residual (km times the current's noise, or the residual a source log's fit
    implies), ``encoder_quantum_rad`` the angle's quantum (0: an ideal encoder)."""

    torque_noise_nm: float
    encoder_quantum_rad: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.torque_noise_nm) and self.torque_noise_nm > 0):
            raise OptionError(f"torque noise must be > 0, got {self.torque_noise_nm!r}")
        if not (math.isfinite(self.encoder_quantum_rad) and self.encoder_quantum_rad >= 0):
            raise OptionError(f"encoder quantum must be >= 0, got {self.encoder_quantum_rad!r}")


@dataclass(frozen=True)
class DesignOptions:
    """How the design searches: ``criterion`` (CRITERIA), the harmonic counts tried, the
    harmonics' top as a share of the closed loop's bandwidth, random starts per count and
    their seed, the SLSQP iterations per start, and the points per period of the top
    harmonic on which the criterion and the limits are evaluated."""

    criterion: str = "d-optimal"
    harmonics: tuple[int, ...] = (4, 6, 8)
    bandwidth_share: float = 0.5
    starts: int = 3
    seed: int = 0
    iterations: int = 60
    points_per_top_period: int = 24
    control: ControlOptions = dataclasses.field(default_factory=ControlOptions)
    assessment: AssessmentOptions = ASSESSMENT

    def __post_init__(self) -> None:
        if self.criterion not in CRITERIA:
            msg = f"unknown criterion {self.criterion!r}; choose {' or '.join(CRITERIA)}"
            raise OptionError(msg)
        if not self.harmonics or min(self.harmonics) < 2:
            raise OptionError(f"harmonics must be >= 2, got {self.harmonics!r}")
        if not (0 < self.bandwidth_share <= 1):
            raise OptionError(f"bandwidth_share must be in (0, 1], got {self.bandwidth_share!r}")
        if self.starts < 1 or self.iterations < 1 or self.points_per_top_period < 8:
            raise OptionError("starts and iterations must be >= 1, points_per_top_period >= 8")


@dataclass(frozen=True)
class Prediction:
    """What the designed log is predicted to give: the batch fit's ``std`` of p, and the
    recommended bounds' half-widths ``below``/``above`` the estimate (NaN where the rule would
    withhold the parameter, ``confounder`` naming the shape that widens it most)."""

    std: FloatArray
    below: FloatArray
    above: FloatArray
    confounder: tuple[str | None, ...]

    @property
    def withheld(self) -> tuple[bool, ...]:
        return tuple(not math.isfinite(float(b)) for b in self.below)


@dataclass(frozen=True)
class Peaks:
    """The simulated closed loop's extremes and the share of each limit left free."""

    angle_min_rad: float
    angle_max_rad: float
    speed_rad_s: float
    current_a: float
    angle_margin: float
    speed_margin: float
    current_margin: float


@dataclass(frozen=True)
class ExcitationDesign:
    """The designed experiment: the ``motion``, the ``reference`` at the log's n + 1 sample
    instants (rad), the closed loop simulated on the estimated plant (``simulation``), its
    ``peaks``, the ``prediction`` and the criterion's value. ``plant`` and ``noise`` are the
    inputs as given; the design saw them to SEARCH_DIGITS digits."""

    plant: DesignPlant
    limits: ExcitationLimits
    noise: SensorNoise
    options: DesignOptions
    motion: FourierMotion
    reference_rad: FloatArray
    simulation: SimulationResult
    peaks: Peaks
    prediction: Prediction
    criterion_value: float
    bandwidth_hz: float

    @property
    def time_s(self) -> FloatArray:
        return np.arange(self.reference_rad.size) / self.limits.rate_hz

    @property
    def reference_speed(self) -> FloatArray:
        """The reference's rate (rad/s) at its instants, for a controller's feed-forward."""
        return np.asarray(np.gradient(self.reference_rad, 1.0 / self.limits.rate_hz))

    def estimator_options(self) -> EstimatorOptions:
        """The controller of the prediction (and of ``simulate --reference``)."""
        return controller_options(self.plant, self.limits, self.options.control)


def controller_options(
    plant: DesignPlant, limits: ExcitationLimits, control: ControlOptions
) -> EstimatorOptions:
    """The platform's controller configured for the design: the box as its projection
    bounds, the current limit as its saturation, the offset model's regression."""
    box = plant.bounds()
    J = (max(box[0][0], plant.p[0] * 1e-3), box[0][1])
    bounds = BoundsOptions(
        J_kgm2=J,
        d_nms_per_rad=box[1],
        tau_c_nm=box[2],
        tau_u_nm=box[3],
        tau_v_nm=box[4] if len(box) > 4 else (-1.0, 1.0),
    )
    opts = EstimatorOptions(
        bounds=bounds, control=dataclasses.replace(control, current_limit_a=limits.max_current_a)
    )
    return dataclasses.replace(
        opts, rls=dataclasses.replace(opts.rls, offset_model=plant.offset_model)
    )


# --------------------------------------------------------------------------------------------
# the information of the batch fit
# --------------------------------------------------------------------------------------------


def regressor(phi: FloatArray, v: FloatArray, acc: FloatArray, model: OffsetModel) -> FloatArray:
    """W = (acc, v, sgn v, g(phi)[, sin phi]), the batch fit's columns (km I = W p)."""
    cols = [acc, v, np.sign(v), np.cos(phi) if model != OffsetModel.CONST else np.ones(phi.size)]
    if model == OffsetModel.HARMONIC:
        cols.append(np.sin(phi))
    return np.column_stack(cols)


def fitted_weight(v: FloatArray, acc: FloatArray, rest_speed: float, margin_s: float) -> FloatArray:
    """The batch fit's mask, made smooth for the search's gradient: 0 at rest (|v| below
    ``rest_speed``) and within ``margin_s`` of it (|v| < |acc| margin_s there), rising to 1
    over one more rest speed along a smoothstep (flat at both ends)."""
    x = np.clip((np.abs(v) - np.abs(acc) * margin_s) / rest_speed - 1.0, 0.0, 1.0)
    return np.asarray(x * x * (3.0 - 2.0 * x))


def information(
    phi: FloatArray,
    v: FloatArray,
    acc: FloatArray,
    weight: FloatArray,
    rows_per_point: float,
    plant: DesignPlant,
    torque_noise_nm: float,
    sample_time_s: float,
) -> tuple[FloatArray, Confounders | None]:
    """The batch fit's information on p, W'W/sigma^2, and that of [W, Z] with the bounds
    rule's candidate columns Z (:class:`~camplat_ident.estimation.confounders.Confounders`),
    from points of the motion each standing for ``rows_per_point`` samples of the log."""
    W = regressor(phi, v, acc, plant.offset_model)
    keep = weight > 0
    if np.count_nonzero(keep) < W.shape[1] + 2:
        return np.zeros((W.shape[1], W.shape[1])), None
    w = np.sqrt(weight[keep] * rows_per_point) / torque_noise_nm
    Wk = W[keep]
    y = Wk @ plant.p
    dy = np.gradient(W @ plant.p, sample_time_s * rows_per_point)[keep] * sample_time_s
    wk = weight[keep]
    shapes, Z = candidate_columns(
        Wk,
        phi[keep],
        y,
        y - dy,
        plant.offset_model != OffsetModel.CONST,
        plant.offset_model == OffsetModel.HARMONIC,
        v_rms=float(np.sqrt(np.sum(wk * v[keep] ** 2) / np.sum(wk))),
    )
    # a candidate absent from this motion (a Stribeck shape where it never moves slowly)
    present = np.sqrt(np.mean(Z * Z, axis=0)) > 1e-9
    shapes = tuple(sh for sh, keep_it in zip(shapes, present, strict=True) if keep_it)
    X = np.hstack((Wk, Z[:, present]))
    scale = np.sqrt(np.mean(X * X, axis=0))
    scale[~(scale > 0)] = 1.0
    Xs = (X / scale) * w[:, None]
    A = Xs.T @ Xs
    info_p = (Wk * w[:, None]).T @ (Wk * w[:, None])
    conf = Confounders(shapes, A, np.zeros(A.shape[0]), scale, torque_noise_nm**2)
    return np.asarray(info_p), conf


def _posterior_cov(
    conf: Confounders, tau_c: float, peak_torque: float, a: AssessmentOptions
) -> FloatArray:
    """p's covariance inferred over the candidate torques at the bounds rule's priors."""
    prior = family_prior(conf, prior_stds(tau_c, a, peak_torque))
    return posterior(conf, prior).cov


# --------------------------------------------------------------------------------------------
# the search
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Shape:
    """One harmonic count's search space: period, repetitions, basis and the grid."""

    harmonics: int
    period_s: float
    repetitions: int
    basis: FloatArray
    t: FloatArray  # one period's points


def closed_loop_bandwidth(plant: DesignPlant, control: ControlOptions) -> float:
    """w0 (rad/s) of the control law (38) on the estimated plant."""
    p = plant.p
    return float(
        controller_gains(
            float(p[0]),
            float(p[1]),
            plant.km_nm_per_a,
            control.lambda_s_per_sqrt_kgm2,
            control.zeta,
        )[4]
    )


def _static_torque(plant: DesignPlant, limits: ExcitationLimits) -> float:
    """The largest Coulomb plus offset torque over the box and the angle range."""
    box = plant.bounds()
    tau_c = max(abs(box[2][0]), abs(box[2][1]))
    if plant.offset_model == OffsetModel.CONST:
        return tau_c + max(abs(box[3][0]), abs(box[3][1]))
    grid = np.linspace(limits.angle_min_rad, limits.angle_max_rad, 257)
    c, s = np.cos(grid), np.sin(grid)
    tau_v = box[4] if plant.offset_model == OffsetModel.HARMONIC else (0.0, 0.0)
    # the offset torque is linear in (tau_u, tau_v): its largest |.| is at a corner of the box
    offset = max(float(np.max(np.abs(u * c + v * s))) for u in box[3] for v in tau_v)
    return tau_c + offset


def _rest_speed(v: FloatArray, quantum: float) -> float:
    """The batch fit's rest speed for a motion of speeds v (analysis.assess's rule)."""
    rms = float(np.sqrt(np.mean(v * v)))
    return max(REST_COUNTS_PER_S * quantum, REST_SPEED_SHARE * rms, 1e-12)


def _criterion(
    name: str,
    info_p: FloatArray,
    conf: Confounders | None,
    plant: DesignPlant,
    peak_torque: float,
    a: AssessmentOptions,
) -> float:
    """The value to minimise (module docstring, step 2); inf where W is singular."""
    if conf is None:
        return math.inf
    try:
        if name == "condition":
            d = np.sqrt(np.diag(info_p))
            if not np.all(d > 0):
                return math.inf
            return math.sqrt(float(np.linalg.cond(info_p / np.outer(d, d))))
        cov = _posterior_cov(conf, float(plant.p[2]), peak_torque, a)
        sign, logdet = np.linalg.slogdet(cov)
        return float(logdet) if sign > 0 else math.inf
    except np.linalg.LinAlgError:
        return math.inf


class _Search:
    """The criterion of a motion and the limits as linear constraints on it (steps 1-2).

    The search's variables u are the shape's null-space coordinates z in units of the speed
    limit and the start's offset from the range's centre in units of its half width, so that
    neither the finite differences nor the tolerances depend on the axis's units. On the
    grid of one period, the angle, speed and acceleration are linear in u, and so are the
    limits (1 - margin of each): |v| within the speed, q within the range, and
    J_hi |acc| + d_hi |v| within the current the static torques leave (one row for each sign
    combination), G u <= 1. The criterion is smooth in u (the fitted samples' weight flat at
    its ends), so that its gradient exists; a path from a start still amplifies the
    criterion's rounding noise (hence design_experiment's rounded inputs)."""

    def __init__(
        self,
        shape: _Shape,
        plant: DesignPlant,
        limits: ExcitationLimits,
        noise: SensorNoise,
        options: DesignOptions,
        top_hz: float,
    ) -> None:
        self.shape, self.plant, self.limits, self.noise, self.options = (
            shape,
            plant,
            limits,
            noise,
            options,
        )
        cutoff = min(CUTOFF_OVER_TOP * top_hz, limits.rate_hz / 5.0)
        self.margin_s = 1.0 / cutoff
        n = shape.t.size
        self.rows_per_point = shape.repetitions * shape.period_s * limits.rate_hz / n
        self.centre = 0.5 * (limits.angle_min_rad + limits.angle_max_rad)
        self.half = 0.5 * (limits.angle_max_rad - limits.angle_min_rad)
        self.speed = limits.max_speed_rad_s
        # (q - start, v, acc) on the grid per unit of z (fourier's series, column by column)
        w = 2.0 * math.pi / shape.period_s
        mw = np.arange(1, shape.harmonics + 1, dtype=np.float64) * w
        phase = np.outer(shape.t, mw)
        c, s = np.cos(phase), np.sin(phase)
        scale = self.speed * shape.basis
        self.Mq = np.hstack((s / mw, (1.0 - c) / mw)) @ scale
        self.Mv = np.hstack((c, s)) @ scale
        self.Ma = np.hstack((-s * mw, c * mw)) @ scale
        keep = 1.0 - limits.margin
        box = plant.bounds()
        J_hi, d_hi = abs(box[0][1]), max(abs(box[1][0]), abs(box[1][1]))
        budget = keep * limits.max_current_a * plant.km_nm_per_a - _static_torque(plant, limits)
        zero, one = np.zeros((n, 1)), np.ones((n, 1))
        rows = [
            np.hstack((self.Mv / (keep * self.speed), zero)),
            np.hstack((self.Mq / (keep * self.half), one / keep)),
        ]
        for sa in (1.0, -1.0):
            rows.append(np.hstack(((J_hi * sa * self.Ma + d_hi * self.Mv) / budget, zero)))
        G = np.vstack(rows)
        self.G = np.vstack((G, -G))

    def motion(self, u: FloatArray) -> FourierMotion:
        sh = self.shape
        start = self.centre + self.half * float(u[-1])
        return motion_from(self.speed * u[:-1], sh.basis, sh.period_s, start, sh.repetitions)

    def start_point(self, x0: FloatArray) -> FloatArray | None:
        """u of the coefficients x0's shape at the largest size the limits allow, centred in
        the range (None: no size fits)."""
        z = self.shape.basis.T @ x0
        if not float(np.linalg.norm(z)) > 0:
            return None
        u = np.concatenate((z / self.speed, [0.0]))
        q = self.Mq @ u[:-1]
        u[-1] = -0.5 * float(np.max(q) + np.min(q)) / self.half
        reach = float(np.max(self.G @ u))
        return u / reach if reach > 0 else None

    def feasible(self, u: FloatArray) -> FloatArray:
        """u scaled into the limits' polytope (symmetric about 0, so a scaling reaches it);
        for the ``condition`` criterion, which does not see the motion's size, onto its
        boundary: the largest size the limits allow (the d-optimal optimum is there)."""
        reach = float(np.max(self.G @ u))
        grow = self.options.criterion == "condition"
        return u / reach if reach > 1.0 or (grow and reach > 0) else u

    def value(self, u: FloatArray) -> float:
        z = u[:-1]
        phi = self.centre + self.half * float(u[-1]) + self.Mq @ z
        v, acc = self.Mv @ z, self.Ma @ z
        weight = fitted_weight(
            v, acc, _rest_speed(v, self.noise.encoder_quantum_rad), self.margin_s
        )
        info_p, conf = information(
            phi,
            v,
            acc,
            weight,
            self.rows_per_point,
            self.plant,
            self.noise.torque_noise_nm,
            1.0 / self.limits.rate_hz,
        )
        W = regressor(phi, v, acc, self.plant.offset_model)
        peak = float(np.max(np.abs(W @ self.plant.p)))
        c = _criterion(
            self.options.criterion, info_p, conf, self.plant, peak, self.options.assessment
        )
        return c if math.isfinite(c) else 1e300


def _shapes(limits: ExcitationLimits, top_hz: float, options: DesignOptions) -> list[_Shape]:
    """For each harmonic count H: the period (a whole number of them in the duration) whose
    H-th harmonic is at most ``top_hz``, and the grid of one period."""
    out = []
    most = math.floor(limits.duration_s * top_hz + 1e-9)  # harmonics below top in one period
    for h in sorted({min(h, most) for h in options.harmonics if min(h, most) >= 2}):
        repetitions = max(1, math.floor(limits.duration_s * top_hz / h + 1e-9))
        period = limits.duration_s / repetitions
        n = max(200, options.points_per_top_period * h)
        t = np.arange(n, dtype=np.float64) * (period / n)
        out.append(_Shape(h, period, repetitions, rest_basis(h), t))
    if not out:
        msg = (
            f"--duration {limits.duration_s:g} s holds fewer than 2 harmonics below "
            f"{top_hz:.3g} Hz (half the closed loop's bandwidth): lengthen it to at least "
            f"{2.0 / top_hz:.3g} s"
        )
        raise OptionError(msg)
    return out


def _rounded(x: float) -> float:
    return float(f"{x:.{SEARCH_DIGITS}g}")


def _rounded_inputs(plant: DesignPlant, noise: SensorNoise) -> tuple[DesignPlant, SensorNoise]:
    """The plant, its box and the noise with every value to SEARCH_DIGITS digits."""
    rounded_plant = DesignPlant(
        PlantParams(*(_rounded(float(x)) for x in plant.p)),
        _rounded(plant.km_nm_per_a),
        plant.offset_model,
        tuple((_rounded(lo), _rounded(hi)) for lo, hi in plant.bounds()),
    )
    return rounded_plant, SensorNoise(
        _rounded(noise.torque_noise_nm), _rounded(noise.encoder_quantum_rad)
    )


def design_motion(
    plant: DesignPlant, limits: ExcitationLimits, noise: SensorNoise, options: DesignOptions
) -> tuple[FourierMotion, float, float]:
    """Steps 1-2: the best motion over the harmonic counts and starts, its criterion and the
    closed loop's bandwidth (Hz)."""
    w0 = closed_loop_bandwidth(plant, options.control)
    bandwidth_hz = w0 / (2.0 * math.pi)
    if limits.rate_hz < MIN_RATE_OVER_BANDWIDTH * bandwidth_hz:
        msg = (
            f"--rate {limits.rate_hz:g} Hz is below {MIN_RATE_OVER_BANDWIDTH:g} times the closed "
            f"loop's bandwidth ({bandwidth_hz:.3g} Hz for J = {plant.p[0]:.4g}): log faster"
        )
        raise OptionError(msg)
    static = _static_torque(plant, limits)
    need = static / plant.km_nm_per_a
    if need >= (1.0 - limits.margin) * limits.max_current_a * 0.9:
        msg = (
            f"--max-current {limits.max_current_a:g} A: Coulomb friction and the offset alone "
            f"need up to {need:.3g} A (tau_c + |tau_u| over the box, /km) of the "
            f"{(1 - limits.margin) * limits.max_current_a:.3g} A the margin leaves; "
            "raise the limit (or narrow the box)"
        )
        raise OptionError(msg)
    top_hz = options.bandwidth_share * bandwidth_hz
    rng = np.random.default_rng(options.seed)
    best: tuple[float, FourierMotion] | None = None
    for shape in _shapes(limits, top_hz, options):
        search = _Search(shape, plant, limits, noise, options, top_hz)
        m = np.arange(1, shape.harmonics + 1, dtype=np.float64)
        limits_rows = {
            "type": "ineq",
            "fun": lambda u, G=search.G: 1.0 - G @ u,
            "jac": lambda u, G=search.G: -G,
        }
        for _ in range(options.starts):
            # more speed in the low harmonics: a smooth start whose span the angle range sets
            x0 = rng.normal(size=2 * shape.harmonics) / np.concatenate((m, m))
            u0 = search.start_point(x0)
            if u0 is None:
                continue
            res = optimize.minimize(
                search.value,
                u0,
                method="SLSQP",
                jac="2-point",
                constraints=[limits_rows],
                options={"maxiter": options.iterations, "finite_diff_rel_step": FD_STEP},
            )
            u = search.feasible(np.asarray(res.x))
            value = search.value(u)
            if value >= 1e300:
                continue
            if best is None or value < best[0]:
                best = (value, search.motion(u))
    if best is None:
        msg = (
            f"no motion within the angle range {limits.angle_min_rad:g}..{limits.angle_max_rad:g}"
            ", the speed and the current limits excites the batch fit: widen the range or raise "
            "the limits"
        )
        raise OptionError(msg)
    return best[1], best[0], bandwidth_hz


# --------------------------------------------------------------------------------------------
# the closed loop and the prediction
# --------------------------------------------------------------------------------------------


def _peaks(sim: SimulationResult, limits: ExcitationLimits) -> Peaks:
    lo, hi = float(np.min(sim.true_angle_rad)), float(np.max(sim.true_angle_rad))
    half = 0.5 * (limits.angle_max_rad - limits.angle_min_rad)
    room = min(lo - limits.angle_min_rad, limits.angle_max_rad - hi)
    speed = float(np.max(np.abs(sim.true_velocity_rad_s)))
    current = float(np.max(np.abs(sim.current_a)))
    return Peaks(
        lo,
        hi,
        speed,
        current,
        room / half,
        1.0 - speed / limits.max_speed_rad_s,
        1.0 - current / limits.max_current_a,
    )


def predict(
    motion: FourierMotion,
    plant: DesignPlant,
    limits: ExcitationLimits,
    noise: SensorNoise,
    options: DesignOptions,
    seed: int = 0,
) -> tuple[FloatArray, SimulationResult]:
    """The reference of a motion (step 3) and its closed loop on the estimated plant, with
    the log's noise (the current's from the torque noise, the encoder's quantum)."""
    T = 1.0 / limits.rate_hz
    n = round(limits.duration_s * limits.rate_hz)
    w0 = closed_loop_bandwidth(plant, options.control)
    t = np.arange(n + 1, dtype=np.float64) * T
    ref = motion.reference(t, (w0, options.control.zeta))
    q = noise.encoder_quantum_rad
    counts = round(2.0 * math.pi / q) if q > 0 else 0
    sensors = SensorOptions(counts, noise.torque_noise_nm / plant.km_nm_per_a)
    sim = simulate_closed_loop(
        TruePlant(plant.params, plant.offset_model),
        AxisConstants(plant.km_nm_per_a, T),
        ref,
        options=controller_options(plant, limits, options.control),
        sensors=sensors,
        seed=seed,
        initial_angle_rad=motion.start_rad,
    )
    return ref, sim


def prediction(
    sim: SimulationResult,
    plant: DesignPlant,
    limits: ExcitationLimits,
    assessment: AssessmentOptions = ASSESSMENT,
) -> Prediction:
    """Step 4: the batch fit itself on the predicted log (the closed loop on the estimated
    plant, with the log's current noise and encoder quantum): its covariance and the bounds
    the rule gives from it. The fit's own cut-off, masks, quantum and instruments then
    decide, as they will on the real log; an information matrix built beside the fit missed
    J's information above the motion's harmonics, which the fit's cut-off keeps."""
    T = 1.0 / limits.rate_hz
    km = plant.km_nm_per_a
    k = plant.p.size
    nan = np.full(k, math.nan)
    batch = batch_estimate(
        sim.angle_rad,
        sim.current_a,
        T,
        km,
        plant.offset_model != OffsetModel.CONST,
        BatchOptions(),
        harmonic=plant.offset_model == OffsetModel.HARMONIC,
    )
    if batch is None:
        return Prediction(nan, nan.copy(), nan.copy(), (None,) * k)
    std = batch.std
    model = model_error(batch, assessment, km * float(np.max(np.abs(sim.current_a))))
    below = assessment.bounds_k * std + model.below
    above = assessment.bounds_k * std + model.above
    p = batch.p
    for j in range(k):
        size = max(abs(p[j]), abs(p[2])) if j >= 3 else abs(p[j])
        if model.confounder[j] is not None and max(below[j], above[j]) > (
            assessment.max_bound_share * size
        ):
            below[j] = above[j] = math.nan
    return Prediction(std, below, above, model.confounder)


def design_experiment(
    plant: DesignPlant,
    limits: ExcitationLimits,
    noise: SensorNoise,
    options: DesignOptions | None = None,
) -> ExcitationDesign:
    """The designed experiment (module docstring, steps 1-4)."""
    opts = options if options is not None else DesignOptions()
    # the design sees its inputs to SEARCH_DIGITS: the search's path from a start amplifies
    # the criterion's rounding noise, and the predicted log's chattering current any change,
    # so digits below an estimate's precision would choose the local optimum and the std
    given = plant, noise
    plant, noise = _rounded_inputs(plant, noise)
    motion, value, bandwidth_hz = design_motion(plant, limits, noise, opts)
    previous = -math.inf
    for _ in range(6):
        ref, sim = predict(motion, plant, limits, noise, opts)
        peaks = _peaks(sim, limits)
        margins = {
            "angle": peaks.angle_margin,
            "speed": peaks.speed_margin,
            "current": peaks.current_margin,
            "reference's angle": _reference_room(ref, limits),
        }
        which = min(margins, key=lambda k: margins[k])
        worst = margins[which]
        if worst >= 0.5 * limits.margin:
            break
        if worst <= previous + 0.01 * limits.margin:
            msg = (
                f"the closed loop on the estimated plant reaches its {which} limit whatever "
                f"the motion's size (margin {100 * worst:.1f} %): the controller oscillates or "
                "saturates on this plant at this rate; check the estimates or raise the rate"
            )
            raise OptionError(msg)
        previous = worst
        # shrink about the range's centre by what the worst limit needs, and simulate again
        factor = max(0.5, (1.0 - 0.5 * limits.margin) / (1.0 - worst + 1e-12))
        motion = _shrunk(motion, factor, limits)
    else:
        msg = (
            "the closed loop on the estimated plant does not keep within the limits for any "
            "size of the designed motion: raise the limits or lengthen the experiment"
        )
        raise OptionError(msg)
    # the fit's std on one log scatters (a few blocks of chatter can double J's): the median
    # over PREDICTION_LOGS noise realisations of the predicted log
    preds = [prediction(sim, plant, limits, opts.assessment)]
    for seed in range(1, PREDICTION_LOGS):
        preds.append(
            prediction(
                predict(motion, plant, limits, noise, opts, seed)[1], plant, limits, opts.assessment
            )
        )
    pred = Prediction(
        np.median([q.std for q in preds], axis=0),
        np.median([q.below for q in preds], axis=0),
        np.median([q.above for q in preds], axis=0),
        preds[0].confounder,
    )
    lost = [n for n, w in zip(plant.offset_model.names, pred.withheld, strict=True) if w]
    if lost:
        j = plant.offset_model.names.index(lost[0])
        msg = (
            f"the angle range {limits.angle_min_rad:g}..{limits.angle_max_rad:g} rad is too small "
            f"for {', '.join(lost)}: the designed log would leave {lost[0]} confounded with "
            f"{pred.confounder[j]}; widen the range (or lengthen the experiment)"
        )
        raise OptionError(msg)
    return ExcitationDesign(
        given[0], limits, given[1], opts, motion, ref, sim, peaks, pred, value, bandwidth_hz
    )


def _reference_room(ref: FloatArray, limits: ExcitationLimits) -> float:
    """The reference's own room in the range, as a share of its half width (< 0: it leaves
    the range, which a controller other than the one it was made for would follow)."""
    half = 0.5 * (limits.angle_max_rad - limits.angle_min_rad)
    room = min(float(np.min(ref)) - limits.angle_min_rad, limits.angle_max_rad - float(np.max(ref)))
    return room / half


def _shrunk(motion: FourierMotion, factor: float, limits: ExcitationLimits) -> FourierMotion:
    """The motion scaled by ``factor`` about the range's centre."""
    t = np.linspace(0.0, motion.period_s, 2001)
    q = motion.evaluate(t)[0]
    mid = 0.5 * (float(np.max(q)) + float(np.min(q)))
    centre = 0.5 * (limits.angle_min_rad + limits.angle_max_rad)
    start = centre + factor * (motion.start_rad - mid)
    return FourierMotion(
        motion.period_s,
        start,
        tuple(factor * a for a in motion.a_rad_s),
        tuple(factor * b for b in motion.b_rad_s),
        motion.repetitions,
    )
