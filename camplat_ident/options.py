"""Tuning options of the identification pipeline, as small frozen records.

Every number that shapes the estimator is here, with its unit in its name and its default
documented. Records validate themselves on construction and raise :class:`OptionError` naming
the option and its value. Defaults suit a rotary axis of about 1e-3..1e-2 kg m^2 sampled at
1 kHz (the paper's camera platform); they are scale-aware where that is cheap (the reduced
regression forms have order-one parameters for most axes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from camplat_ident.errors import OptionError
from camplat_ident.model import OffsetModel, PlantParams, RegressionForm


def _require(condition: bool, name: str, value: object, rule: str) -> None:
    if not condition:
        msg = f"{name} must be {rule}, got {value!r}"
        raise OptionError(msg)


def _positive(name: str, value: float) -> None:
    _require(math.isfinite(value) and value > 0.0, name, value, "finite and > 0")


def _nonnegative(name: str, value: float) -> None:
    _require(math.isfinite(value) and value >= 0.0, name, value, "finite and >= 0")


def _flag(name: str, value: object) -> None:
    _require(isinstance(value, bool), name, value, "True or False")


def _count(name: str, value: object, minimum: int = 0) -> None:
    _require(
        isinstance(value, int) and not isinstance(value, bool) and value >= minimum,
        name,
        value,
        f"an integer >= {minimum}",
    )


def _interval(record: object, name: str) -> None:
    """Check a (min, max) field and store it as a tuple of two floats."""
    value = getattr(record, name)
    rule = "a (min, max) pair of finite numbers with min <= max"
    try:
        pair = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        pair = ()
    _require(
        len(pair) == 2 and all(math.isfinite(v) for v in pair) and pair[0] <= pair[1],
        name,
        value,
        rule,
    )
    object.__setattr__(record, name, pair)


def _diagonal(record: object, name: str, size: int | None = None) -> None:
    """Check an optional diagonal field (None, or positive finite numbers, ``size`` of them
    where given) and store it as a tuple of floats."""
    value = getattr(record, name)
    if value is None:
        return
    try:
        diag = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        diag = ()
    sized = len(diag) > 0 and (size is None or len(diag) == size)
    count = "a tuple of" if size is None else f"{size}"
    _require(
        sized and all(math.isfinite(v) and v > 0 for v in diag),
        name,
        value,
        f"{count} positive finite numbers",
    )
    object.__setattr__(record, name, diag)


@dataclass(frozen=True)
class RlsOptions:
    """RLS (12) with covariance modification (13)-(14).

    Attributes
    ----------
    form : RegressionForm
        Regression the RLS runs on; default ``ALIGNED`` (NOTES 4b). See :mod:`camplat_ident.model`.
    offset_model : OffsetModel
        ``COS``: tau_u*cos(phi) as in the paper; ``CONST``: constant offset (linear axes);
        ``HARMONIC``: tau_u*cos(phi) + tau_v*sin(phi) (an unbalance at any phase; theta and p
        get one more entry, see :mod:`camplat_ident.model`).
    p0 : float
        Initial covariance P0 = p0*S, in units of theta^2 with the current measured in units of
        the drive's current limit (``ControlOptions.current_limit_a``): S is I but for theta's
        current entry (km/J), 1/current_limit^2, so that the prior does not change with the
        unit the current is logged in. Default 1e4 (reduced forms).
    p0_diag : tuple of float, optional
        P0's diagonal, one positive entry per theta entry in theta's own units, instead of
        p0*S (the covariance after a divergence restart too). Default None (p0*S). ``analyze``
        sets it when the replay starts from the batch fit
        (:func:`camplat_ident.analysis.assess.batch_start`).
    q : float
        Covariance modification Q = q*S added each update while trace(S^-1 P) <
        ``trace_max`` (13)-(14), S as for p0. Default 1e-7. Zero disables drift tracking.
    trace_max : float
        Windup threshold on trace(S^-1 P) above which Q is not added. Default 1e2.
    initial : PlantParams
        Plant parameters that give theta0 = theta(p_init).
    held_current : bool
        The logged current is held over each sample interval (zero-order hold: a commanded
        current, or a current loop much faster than the sample rate). The ``ALIGNED`` form then
        uses (I_{k-1} + I_{k-2})/2, which is exactly what the second difference centred at k-1
        sees of a held current; False uses I_{k-1} (NOTES 4b, a current sampled at the instants).
        Default True. The paper's forms use I_{k-2} either way.
    sign_from_difference : bool
        Take sgn(v) in the regressor from the row's own velocity difference (phi_k - phi_{k-2}
        for the aligned form, phi_{k-1} - phi_{k-2} otherwise), which lies exactly at the row's
        time, instead of the Kalman velocity estimate (NOTES 9). Suits fine encoders (EMPS:
        50 nm); with a coarse encoder the difference is 0 or one count at low speed, and the
        Kalman estimate is better. Default False.
    """

    form: RegressionForm = RegressionForm.ALIGNED
    offset_model: OffsetModel = OffsetModel.COS
    p0: float = 1e4
    q: float = 1e-7
    trace_max: float = 1e2
    initial: PlantParams = field(default_factory=lambda: PlantParams(4e-3, 1e-2, 1e-2, 0.0))
    held_current: bool = True
    sign_from_difference: bool = False
    p0_diag: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _flag("sign_from_difference", self.sign_from_difference)
        _diagonal(self, "p0_diag")
        _flag("held_current", self.held_current)
        _require(isinstance(self.initial, PlantParams), "initial", self.initial, "a PlantParams")
        _require(isinstance(self.form, RegressionForm), "form", self.form, "a RegressionForm")
        _require(
            isinstance(self.offset_model, OffsetModel),
            "offset_model",
            self.offset_model,
            "an OffsetModel",
        )
        _positive("p0", self.p0)
        _nonnegative("q", self.q)
        _positive("trace_max", self.trace_max)


@dataclass(frozen=True)
class ResetOptions:
    """Covariance resetting (15)-(16) when the a-priori error jumps.

    Detector: with e_k the a-priori error (16) of an RLS update, a short running mean S_k of
    e^2 (exponential, about ``short_window_updates`` updates) is compared with a long one L_k
    (about ``rms_window_updates``). A reset fires when S_k > k_sigma^2 * L_{k-1}, i.e. when
    the recent RMS error exceeds k_sigma times its long-run RMS, once ``warmup_updates``
    updates have been made and ``holdoff_updates`` have passed since the last reset. A mean,
    not a run of single errors above a threshold, detects a jump in either direction: after a
    drop of the inertia the error is large but crosses zero every few updates. On a reset
    P = alpha*I (I with ``RlsOptions.p0``'s current entry) with
    alpha = alpha_min * S_k/(k_sigma^2 * L_{k-1}) clipped to [alpha_min, alpha_max] (a larger
    jump opens the covariance further), and S is set to L.

    Attributes
    ----------
    enabled : bool
        Default True.
    k_sigma : float
        Threshold in long-run RMS units. Default 5.
    short_window_updates : float
        Window of the short mean of e^2, in updates. Default 20.
    rms_window_updates : float
        Window of the long-run mean of e^2, in updates. Default 2000.
    warmup_updates : int
        No reset before this many updates. Default 2000.
    holdoff_updates : int
        No reset within this many updates after the previous one. Default 1000.
    alpha_min, alpha_max : float
        Range of the reset covariance alpha (15), in the units of ``RlsOptions.p0``.
        Defaults 1e2 and 1e4.
    """

    enabled: bool = True
    k_sigma: float = 5.0
    short_window_updates: float = 20.0
    rms_window_updates: float = 2000.0
    warmup_updates: int = 2000
    holdoff_updates: int = 1000
    alpha_min: float = 1e2
    alpha_max: float = 1e4

    def __post_init__(self) -> None:
        _flag("enabled", self.enabled)
        _positive("k_sigma", self.k_sigma)
        _require(
            math.isfinite(self.short_window_updates) and self.short_window_updates >= 1.0,
            "short_window_updates",
            self.short_window_updates,
            ">= 1",
        )
        _require(
            math.isfinite(self.rms_window_updates)
            and self.rms_window_updates >= self.short_window_updates,
            "rms_window_updates",
            self.rms_window_updates,
            ">= short_window_updates",
        )
        _count("warmup_updates", self.warmup_updates)
        _count("holdoff_updates", self.holdoff_updates)
        _positive("alpha_min", self.alpha_min)
        _positive("alpha_max", self.alpha_max)
        _require(
            self.alpha_min <= self.alpha_max,
            "alpha_min",
            (self.alpha_min, self.alpha_max),
            "<= alpha_max",
        )


@dataclass(frozen=True)
class BoundsOptions:
    """Plant-parameter bounds (20) for projection (17)-(23) and for a safe control law.

    Theta bounds follow from these through all 2^4 corners (23) (2^5 with the harmonic offset
    model's tau_v), after the bound adaptation (22).
    The control law always uses J_hat and d_hat clipped to these bounds, even with projection off.

    Attributes
    ----------
    enabled : bool
        Apply parameter projection. Default True.
    J_kgm2, d_nms_per_rad, tau_c_nm, tau_u_nm : (float, float)
        (min, max) of each plant parameter. J_min must be > 0.
    tau_v_nm : (float, float)
        (min, max) of tau_v, used by the harmonic offset model only.
    """

    enabled: bool = True
    J_kgm2: tuple[float, float] = (1e-4, 1.0)
    d_nms_per_rad: tuple[float, float] = (0.0, 1.0)
    tau_c_nm: tuple[float, float] = (0.0, 1.0)
    tau_u_nm: tuple[float, float] = (-1.0, 1.0)
    tau_v_nm: tuple[float, float] = (-1.0, 1.0)

    def __post_init__(self) -> None:
        _flag("enabled", self.enabled)
        for name in ("J_kgm2", "d_nms_per_rad", "tau_c_nm", "tau_u_nm", "tau_v_nm"):
            _interval(self, name)
        _require(self.J_kgm2[0] > 0.0, "J_kgm2", self.J_kgm2, "a range with min > 0")

    def as_rows(self, n_params: int = 4) -> tuple[tuple[float, float], ...]:
        """Bounds in the order (J, d, tau_c, tau_u), with tau_v's for ``n_params`` 5."""
        rows = (self.J_kgm2, self.d_nms_per_rad, self.tau_c_nm, self.tau_u_nm, self.tau_v_nm)
        return rows[:n_params]


@dataclass(frozen=True)
class FilterOptions:
    """The RLS input filter of sec. IV ([9]), applied to y and to every regressor column.

    A Butterworth low-pass of ``order`` at ``cutoff_hz`` (second-order sections), then every
    ``decimation``-th filtered row is offered to the RLS. Differences are always taken at the
    log rate, so theta keeps its meaning whatever the decimation.

    Attributes
    ----------
    enabled : bool
        Default True (NOTES 4: the unfiltered regression is biased on real data).
    order : int
        Filter order, 1..8. Default 2.
    cutoff_hz : float
        Cut-off frequency (Hz), below the Nyquist frequency of the log. Default 20.
    decimation : int
        Offer every n-th row to the RLS. Default 1.
    """

    enabled: bool = True
    order: int = 2
    cutoff_hz: float = 20.0
    decimation: int = 1

    def __post_init__(self) -> None:
        _flag("enabled", self.enabled)
        _count("order", self.order, 1)
        _require(self.order <= 8, "order", self.order, "in 1..8")
        _positive("cutoff_hz", self.cutoff_hz)
        _count("decimation", self.decimation, 1)


MAX_HOLDOFF_S = 10.0  # the longest gate hold-off GateOptions accepts


@dataclass(frozen=True)
class GateOptions:
    """Skips uninformative samples: axis at rest and saturated current (sec. IV, NOTES 9).

    A sample is uninformative when the Kalman velocity estimate is below ``min_speed_rad_s`` in
    magnitude (Coulomb friction is set-valued at rest) or the current is at or above
    ``saturation_current_a``. Rows within ``holdoff_s`` after an uninformative sample are skipped
    too, because the input filter still carries it.

    Attributes
    ----------
    enabled : bool
        Default True.
    min_speed_rad_s : float
        Default 0.02 rad/s.
    saturation_current_a : float
        Default inf (no saturation gate); set it just below the drive's current limit.
    holdoff_s : float
        Default 0.05 s (at most 10 s); at least two samples are always held off, since a row
        holds the currents of the two previous samples.
    restart_filter : bool
        Zero the input filter's state after every row that still holds a gated sample (the
        row of the gated sample and the two after it, whose differences reach back to it):
        the filtered regression then never carries the residual of a rejected sample, which
        at rest or at a reversal (set-valued friction, a wrong sgn(v)) is many times the
        signal and which a hold-off shorter than the filter's memory would let through. The
        filter starts again from zero on valid rows only, so ``holdoff_s`` need only cover its
        settling time. Default False (the filter runs through gated rows).
    sign_check : bool
        Also gate a sample whose row's own displacement phi_k - phi_{k-2} contradicts the
        sign of the Kalman velocity the row's sgn(v) is taken from: of the opposite sign, or
        zero while the velocity estimate claims more than one encoder count (the smallest
        angle step seen so far) over the row's 2T. A lagging or noisy velocity estimate then
        cannot put a wrong sgn(v) into the regression; at speeds below a count per 2T the
        displacement says nothing and the check does not apply. Default False.
    coulomb_step : bool
        Also take the axis as at rest while the velocity estimate is within tau_c_hat*T/J_hat,
        the speed one sample of Coulomb friction changes (of the estimates the Kalman model
        uses): there the feedforward's sign deadband (``ControlOptions.sign_deadband_rad_s``)
        takes the friction as 0, so the Kalman velocity is a prediction with an input wrong
        by up to tau_c/km, which chatters across the deadband (on a small-inertia axis by
        more than the deadband itself), and friction alone can stop or reverse the axis
        within the row's two samples, so its sgn(v) is not determined. Only the data's part
        of the deadband counts, not the camera platform's fixed minimum. Default False.
    """

    enabled: bool = True
    min_speed_rad_s: float = 0.02
    saturation_current_a: float = math.inf
    holdoff_s: float = 0.05
    restart_filter: bool = False
    sign_check: bool = False
    coulomb_step: bool = False

    def __post_init__(self) -> None:
        _flag("enabled", self.enabled)
        _flag("restart_filter", self.restart_filter)
        _flag("sign_check", self.sign_check)
        _flag("coulomb_step", self.coulomb_step)
        _nonnegative("min_speed_rad_s", self.min_speed_rad_s)
        _require(
            self.saturation_current_a > 0.0,
            "saturation_current_a",
            self.saturation_current_a,
            "> 0 (inf for none)",
        )
        _nonnegative("holdoff_s", self.holdoff_s)
        _require(
            self.holdoff_s <= MAX_HOLDOFF_S, "holdoff_s", self.holdoff_s, f"<= {MAX_HOLDOFF_S:g} s"
        )


@dataclass(frozen=True)
class KalmanOptions:
    """Kalman filter (29)-(33) in predictor form, state x = (phi, phi_d, tau_d, tau_d_dot).

    The disturbance torque's noise and initial uncertainty are given as the current that
    would produce it (tau_d/km, in the log's current unit), and their defaults as shares of
    the drive's current limit (``ControlOptions.current_limit_a``): the filter then does the
    same on an axis whose km, J, d, tau_c and tau_u are all k times larger, and on the same
    axis with its current in another unit, and a disturbance is measured against what the
    drive can do. :meth:`q_diag` and :meth:`p0_diag_si` convert to the state's units.

    Attributes
    ----------
    q_angle_rad2 : float
        Process noise on phi per sample (rad^2). Default 0.
    q_velocity_rad2_per_s2 : float
        Process noise on phi_d per sample ((rad/s)^2). Default 1e-6.
    q_tau_d_a2 : float
        Process noise on tau_d/km per sample (A^2). Default 0.
    q_tau_d_dot_a2_per_s2 : float, optional
        Process noise on tau_d_dot/km per sample ((A/s)^2). Default None: (I_max/20 per s)^2
        with I_max the current limit (1e-2 (A/s)^2 at the camera platform's 2 A, 1e-4
        (N m/s)^2 with its km = 0.1 N m/A).
    r_angle_rad2 : float
        Measurement noise R_s (rad^2); a 16-bit encoder quantises with variance 7.7e-10.
        Default 1e-9.
    p0_diag : (float, float, float, float), optional
        Initial P_s diagonal in (rad^2, (rad/s)^2, A^2, (A/s)^2), the disturbance entries as
        current like the Q above. Default None: (1e-6, 1e-2, (I_max/20)^2, (I_max/2 per s)^2),
        (1e-6, 1e-2, 1e-2, 1.0) at 2 A.
    divergence_ratio : float
        Divergence detector: with dv = phi_d_hat - (phi_k - phi_{k-2})/2T, the filter is taken
        as diverged when the mean of dv^2 over about 10 samples exceeds divergence_ratio^2
        times a velocity scale: the largest long-run (about ResetOptions.rms_window_updates
        samples, bias-corrected from the start) mean square of the difference velocity so
        far, plus (q/T)^2 with q the smallest angle change seen (an encoder step); checked
        from 100 samples after a start. The velocity estimate has then left the angle it
        filters (an estimate far off rebuilt its model). The Kalman state then
        restarts from the measured angle and difference velocity and the RLS from theta0
        with P0 (``Counters.n_divergences``). Scale-free: it compares velocities with
        velocities of the same log. Default 30; inf disables it.
    """

    q_angle_rad2: float = 0.0
    q_velocity_rad2_per_s2: float = 1e-6
    q_tau_d_a2: float = 0.0
    q_tau_d_dot_a2_per_s2: float | None = None
    r_angle_rad2: float = 1e-9
    p0_diag: tuple[float, float, float, float] | None = None
    divergence_ratio: float = 30.0

    def __post_init__(self) -> None:
        _nonnegative("q_angle_rad2", self.q_angle_rad2)
        _nonnegative("q_velocity_rad2_per_s2", self.q_velocity_rad2_per_s2)
        _nonnegative("q_tau_d_a2", self.q_tau_d_a2)
        if self.q_tau_d_dot_a2_per_s2 is not None:
            _nonnegative("q_tau_d_dot_a2_per_s2", self.q_tau_d_dot_a2_per_s2)
        _positive("r_angle_rad2", self.r_angle_rad2)
        _require(self.divergence_ratio > 1.0, "divergence_ratio", self.divergence_ratio, "> 1")
        _diagonal(self, "p0_diag", 4)

    def q_diag(
        self, km_nm_per_a: float, current_limit_a: float
    ) -> tuple[float, float, float, float]:
        """Q_s diagonal in state units (rad^2, (rad/s)^2, (N m)^2, (N m/s)^2) for this km and
        current limit."""
        km2 = km_nm_per_a * km_nm_per_a
        q_dot = self.q_tau_d_dot_a2_per_s2
        if q_dot is None:
            q_dot = (current_limit_a / 20.0) ** 2
        return (self.q_angle_rad2, self.q_velocity_rad2_per_s2, self.q_tau_d_a2 * km2, q_dot * km2)

    def p0_diag_si(
        self, km_nm_per_a: float, current_limit_a: float
    ) -> tuple[float, float, float, float]:
        """Initial P_s diagonal in state units for this km and current limit."""
        km2 = km_nm_per_a * km_nm_per_a
        p = self.p0_diag
        if p is None:
            p = (1e-6, 1e-2, (current_limit_a / 20.0) ** 2, (current_limit_a / 2.0) ** 2)
        return (p[0], p[1], p[2] * km2, p[3] * km2)


@dataclass(frozen=True)
class ControlOptions:
    """Control law (34) with gains (37), omega0 (38), t_s (40) and reference weights (47).

    Attributes
    ----------
    lambda_s_per_sqrt_kgm2 : float
        lambda of t_s = lambda*sqrt(J_hat) (40), s/sqrt(kg m^2). Default 5.
    zeta : float
        Closed-loop damping, > 1 for no overshoot. Default 1.1.
    current_limit_a : float
        Symmetric limit of the commanded current (A). Default 2.
    sign_deadband_rad_s : float
        |phi_d_hat| below which sgn(phi_d_hat) is taken as 0 in the feedforward (24)/(34), so
        the feedforward does not chatter at rest; the deadband used is the larger of this and
        tau_c_hat*T/J_hat, the speed one sample of Coulomb friction changes (for the paper's
        2c platform at 1 kHz both are 0.005 rad/s). Default 0.005 rad/s.
    trust_rate_per_s : float
        Trust region of the estimates the Kalman model, the gate, the feedforward and the
        control law use (p_ctrl): each RLS update moves each of them from its previous value
        towards the new estimate (clipped to the bounds) by at most
        trust_rate*T*(|previous| + |new|), so they follow a sustained change within a few
        1/trust_rate seconds and a transient of the RLS not at all. Default 10 /s; inf
        follows the estimates at once (the paper's law).
    """

    lambda_s_per_sqrt_kgm2: float = 5.0
    zeta: float = 1.1
    current_limit_a: float = 2.0
    sign_deadband_rad_s: float = 0.005
    trust_rate_per_s: float = 10.0

    def __post_init__(self) -> None:
        _require(self.trust_rate_per_s > 0.0, "trust_rate_per_s", self.trust_rate_per_s, "> 0")
        _positive("lambda_s_per_sqrt_kgm2", self.lambda_s_per_sqrt_kgm2)
        _positive("zeta", self.zeta)
        _positive("current_limit_a", self.current_limit_a)
        _nonnegative("sign_deadband_rad_s", self.sign_deadband_rad_s)


@dataclass(frozen=True)
class EstimatorOptions:
    """All tuning options of the pipeline, one record per stage."""

    rls: RlsOptions = field(default_factory=RlsOptions)
    reset: ResetOptions = field(default_factory=ResetOptions)
    bounds: BoundsOptions = field(default_factory=BoundsOptions)
    filter: FilterOptions = field(default_factory=FilterOptions)
    gate: GateOptions = field(default_factory=GateOptions)
    kalman: KalmanOptions = field(default_factory=KalmanOptions)
    control: ControlOptions = field(default_factory=ControlOptions)

    def __post_init__(self) -> None:
        expected = {
            "rls": RlsOptions,
            "reset": ResetOptions,
            "bounds": BoundsOptions,
            "filter": FilterOptions,
            "gate": GateOptions,
            "kalman": KalmanOptions,
            "control": ControlOptions,
        }
        for name, cls in expected.items():
            value = getattr(self, name)
            _require(isinstance(value, cls), name, value, f"a {cls.__name__}")
