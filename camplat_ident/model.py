"""Plant model (5), its discretisation and the maps theta <-> p of (8).

Plant (paper eq. 5, sign convention of NOTES 1)::

    J*phi_dd = km*I - d*phi_d - tau_c*sgn(phi_d) - tau_u*g(phi)

with g(phi) = cos(phi) (the paper's unbalance torque, ``OffsetModel.COS``) or g = 1 (a constant
offset, for linear axes, ``OffsetModel.CONST``). Physical tau_c > 0 is friction opposing motion;
tau_u is the torque that g(phi) multiplies, with the sign of (5).

``OffsetModel.HARMONIC`` (a gravity-loaded joint whose zero is not horizontal: an unbalance at
any phase) adds a fifth parameter tau_v::

    J*phi_dd = km*I - d*phi_d - tau_c*sgn(phi_d) - tau_u*cos(phi) - tau_v*sin(phi)

An unbalance of amplitude A whose load torque (the torque the plant subtracts, the sign of
(5)) peaks at phi = delta is A*cos(phi - delta) = A*cos(delta)*cos(phi) + A*sin(delta)*sin(phi):
tau_u = A*cos(delta), tau_v = A*sin(delta) (delta = 0 is the paper's cos model). Each
regression form then has one more column, -sin(phi) at the same instant as its -cos(phi)
column, and theta one more entry: tau_v/J (reduced forms) or tau_v*T^2/J (paper form),
appended last. p is (J, d, tau_c, tau_u, tau_v) for the harmonic
model and (J, d, tau_c, tau_u) otherwise (``OffsetModel.n_params``).

Regression forms (all with y = phi_row . theta, regressor entries ``-sgn`` and ``-g`` so that the
Coulomb and offset parameters carry the physical sign, NOTES 1):

``RegressionForm.PAPER`` (eq. 9-11, forward differences (6))
    y = phi_k,
    row = (-phi_{k-1}, -phi_{k-2}, I_{k-2}, -sgn(v), -g(phi_{k-2})),
    theta = (a1, a2, b2, delta1, delta2) = (Td/J - 2, 1 - Td/J, km T^2/J, tau_c T^2/J, tau_u T^2/J).
``RegressionForm.REDUCED`` (NOTES 3, same timing as the paper, constraint a1 + a2 = -1 used)
    y = (phi_k - 2 phi_{k-1} + phi_{k-2}) / T^2,
    row = (-(phi_{k-1} - phi_{k-2})/T, I_{k-2}, -sgn(v), -g(phi_{k-2})),
    theta = (d/J, km/J, tau_c/J, tau_u/J).
``RegressionForm.ALIGNED`` (NOTES 4b, the default: every term centred at k-1)
    y = (phi_k - 2 phi_{k-1} + phi_{k-2}) / T^2,
    row = (-(phi_k - phi_{k-2})/(2T), I_c, -sgn(v), -g(phi_{k-1})),
    with I_c = (I_{k-1} + I_{k-2})/2 for a held (zero-order-hold) current, the default, else
    I_{k-1} (``RlsOptions.held_current``),
    theta = (d/J, km/J, tau_c/J, tau_u/J).

The reduced forms are scaled by 1/T^2 so that theta is of order one for typical axes; their
parameters are continuous-time ratios, independent of the sample time.

How d is taken from the paper's 5-parameter theta (NOTES 3): a1 + 2 and 1 - a2 both estimate
Td/J; their mean (the least-squares projection onto the constraint a1 + a2 = -1) is used,
d = J * ((a1 + 2) + (1 - a2)) / (2T).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camplat_ident._jit import jit
from camplat_ident.errors import OptionError

FloatArray = NDArray[np.float64]

N_PARAMS = 4
"""Number of physical parameters p = (J, d, tau_c, tau_u), eq. (21)."""

MAX_PARAMS = 5
"""p = (J, d, tau_c, tau_u, tau_v) of the harmonic offset model."""

PARAMETER_NAMES = ("J", "d", "tau_c", "tau_u", "tau_v")
"""Names of p's entries; the first ``OffsetModel.n_params`` of them apply."""


def linear_state_space(
    J: float, d: float, km: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The linear part of (5) in continuous time: x = (phi, phi_d), input the current (A),
    output phi; (A, B, C, D) with A = [[0, 1], [0, -d/J]], B = [[0], [km/J]].

    The rest of (5), -tau_c*sgn(phi_d) - tau_u*g(phi), acts as a torque disturbance
    (divide by km for its current); its transfer function is km/(J s^2 + d s).
    """
    A = np.array([[0.0, 1.0], [0.0, -d / J]])
    B = np.array([[0.0], [km / J]])
    C = np.array([[1.0, 0.0]])
    D = np.zeros((1, 1))
    return A, B, C, D


def parameter_units(linear: bool, harmonic: bool = False) -> dict[str, str]:
    """SI units of (J, d, tau_c, tau_u): a rotary axis's, or a linear axis's (M, Fv, Fc,
    offset); with ``harmonic`` tau_v's too (N m)."""
    if linear:
        return {"J": "kg", "d": "N s/m", "tau_c": "N", "tau_u": "N"}
    units = {"J": "kg m^2", "d": "N m s/rad", "tau_c": "N m", "tau_u": "N m"}
    return {**units, "tau_v": "N m"} if harmonic else units


class RegressionForm(enum.IntEnum):
    """Which linear regression the RLS runs on (see the module docstring)."""

    PAPER = 0
    REDUCED = 1
    ALIGNED = 2

    @property
    def n_theta(self) -> int:
        """Number of regression parameters: 5 for the paper's form, 4 for the reduced ones."""
        return 5 if self is RegressionForm.PAPER else 4

    @property
    def current_column(self) -> int:
        """Index of the current's entry in the row and in theta (b2 = km T^2/J, or km/J)."""
        return 2 if self is RegressionForm.PAPER else 1


class OffsetModel(enum.IntEnum):
    """The position-dependent torque term: tau_u*cos(phi) (paper, eq. 4), a constant, or
    tau_u*cos(phi) + tau_v*sin(phi) (an unbalance at any phase)."""

    COS = 0
    CONST = 1
    HARMONIC = 2

    @property
    def n_params(self) -> int:
        """Number of physical parameters: 5 (with tau_v) for ``HARMONIC``, else 4."""
        return MAX_PARAMS if self is OffsetModel.HARMONIC else N_PARAMS

    @property
    def names(self) -> tuple[str, ...]:
        """Names of the estimated parameters, ``PARAMETER_NAMES[:n_params]``."""
        return PARAMETER_NAMES[: self.n_params]


OFFSET_MODELS = {m.name.lower(): m for m in OffsetModel}
"""The offset models by their TOML and command-line names: cos, const, harmonic."""


def theta_size(form: RegressionForm, offset_model: OffsetModel = OffsetModel.COS) -> int:
    """Number of regression parameters of a form with an offset model: ``form.n_theta``, one
    more for the harmonic model's sin(phi) column."""
    return RegressionForm(form).n_theta + OffsetModel(offset_model).n_params - N_PARAMS


def _check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        msg = f"{name} must be finite, got {value!r}"
        raise OptionError(msg)


def _check_positive(name: str, value: float) -> None:
    _check_finite(name, value)
    if value <= 0.0:
        msg = f"{name} must be > 0, got {value!r}"
        raise OptionError(msg)


@dataclass(frozen=True)
class AxisConstants:
    """What is known about the axis before identification.

    Attributes
    ----------
    km_nm_per_a : float
        Motor torque constant km (N m/A), eq. (1). For a linear axis: force per drive unit.
    sample_time_s : float
        Sample time T (s) of the samples fed to the pipeline.
    """

    km_nm_per_a: float
    sample_time_s: float

    def __post_init__(self) -> None:
        _check_positive("km_nm_per_a", self.km_nm_per_a)
        _check_positive("sample_time_s", self.sample_time_s)


@dataclass(frozen=True)
class PlantParams:
    """Physical plant parameters p = (J, d, tau_c, tau_u[, tau_v]) of eq. (5) and (21).

    Attributes
    ----------
    J_kgm2 : float
        Inertia J (kg m^2), > 0.
    d_nms_per_rad : float
        Viscous friction d (N m s/rad).
    tau_c_nm : float
        Coulomb friction tau_c (N m); > 0 for friction that opposes motion.
    tau_u_nm : float
        Unbalance (or constant offset) torque tau_u (N m), the cos(phi) term.
    tau_v_nm : float
        The sin(phi) term of the harmonic offset model (N m); 0 (default) for the others.
    """

    J_kgm2: float
    d_nms_per_rad: float
    tau_c_nm: float
    tau_u_nm: float
    tau_v_nm: float = 0.0

    def __post_init__(self) -> None:
        _check_positive("J_kgm2", self.J_kgm2)
        _check_finite("d_nms_per_rad", self.d_nms_per_rad)
        _check_finite("tau_c_nm", self.tau_c_nm)
        _check_finite("tau_u_nm", self.tau_u_nm)
        _check_finite("tau_v_nm", self.tau_v_nm)

    def as_array(self, n_params: int = N_PARAMS) -> FloatArray:
        """Return p as a float64 array (J, d, tau_c, tau_u), with tau_v for ``n_params`` 5."""
        values = [self.J_kgm2, self.d_nms_per_rad, self.tau_c_nm, self.tau_u_nm, self.tau_v_nm]
        if n_params not in (N_PARAMS, MAX_PARAMS):
            msg = f"n_params must be {N_PARAMS} or {MAX_PARAMS}, got {n_params!r}"
            raise OptionError(msg)
        return np.array(values[:n_params])

    @classmethod
    def from_array(cls, p: FloatArray) -> PlantParams:
        """Build from an array (J, d, tau_c, tau_u) or (J, d, tau_c, tau_u, tau_v)."""
        values = np.asarray(p, dtype=np.float64)
        if values.shape not in ((N_PARAMS,), (MAX_PARAMS,)):
            msg = f"p must have shape ({N_PARAMS},) or ({MAX_PARAMS},), got {values.shape}"
            raise OptionError(msg)
        tau_v = float(values[4]) if values.size == MAX_PARAMS else 0.0
        return cls(float(values[0]), float(values[1]), float(values[2]), float(values[3]), tau_v)


# --------------------------------------------------------------------------------------------
# Compiled maps, used by the kernel. Scalar code, no allocation in the hot path.
# --------------------------------------------------------------------------------------------


@jit
def theta_from_p_into(
    form: int, n_p: int, km: float, T: float, p: FloatArray, theta: FloatArray
) -> None:
    """Write theta(p) of eq. (8) (paper form) or of the reduced forms into ``theta``.

    Parameters
    ----------
    form : int
        A :class:`RegressionForm` value.
    n_p : int
        Number of physical parameters, 4, or 5 for the harmonic offset model.
    km, T : float
        Torque constant (N m/A) and sample time (s).
    p : (>=n_p,) float64
        (J, d, tau_c, tau_u[, tau_v]).
    theta : (>=n_theta,) float64
        Output: 5 (paper) or 4 entries, one more (tau_v T^2/J or tau_v/J) when n_p is 5.
    """
    J = p[0]
    if form == 0:
        c = T * p[1] / J
        theta[0] = c - 2.0
        theta[1] = 1.0 - c
        theta[2] = km * T * T / J
        theta[3] = p[2] * T * T / J
        theta[4] = p[3] * T * T / J
        if n_p > 4:
            theta[5] = p[4] * T * T / J
    else:
        theta[0] = p[1] / J
        theta[1] = km / J
        theta[2] = p[2] / J
        theta[3] = p[3] / J
        if n_p > 4:
            theta[4] = p[4] / J


@jit
def p_from_theta_into(
    form: int, n_p: int, km: float, T: float, theta: FloatArray, p: FloatArray
) -> None:
    """Write p(theta), the inverse of :func:`theta_from_p_into`, into ``p``.

    For the paper form d is taken from the mean of the two estimates of Td/J (module docstring).
    A non-positive input-gain parameter gives J = +inf or a negative J; callers that need a
    usable J (the control law) clip it to the plant-parameter bounds.
    """
    if form == 0:
        b2 = theta[2]
        J = km * T * T / b2 if b2 != 0.0 else math.inf
        c = 0.5 * ((theta[0] + 2.0) + (1.0 - theta[1]))
        p[0] = J
        p[1] = c * J / T
        p[2] = theta[3] * J / (T * T)
        p[3] = theta[4] * J / (T * T)
        if n_p > 4:
            p[4] = theta[5] * J / (T * T)
    else:
        b = theta[1]
        J = km / b if b != 0.0 else math.inf
        p[0] = J
        p[1] = theta[0] * J
        p[2] = theta[2] * J
        p[3] = theta[3] * J
        if n_p > 4:
            p[4] = theta[4] * J


def theta_from_params(
    params: PlantParams,
    axis: AxisConstants,
    form: RegressionForm = RegressionForm.ALIGNED,
    offset_model: OffsetModel = OffsetModel.COS,
) -> FloatArray:
    """theta(p) for a regression form, eq. (8) for the paper's form (with tau_v's entry last
    for the harmonic offset model)."""
    om = OffsetModel(offset_model)
    theta = np.empty(theta_size(form, om))
    p = params.as_array(om.n_params)
    theta_from_p_into(int(form), om.n_params, axis.km_nm_per_a, axis.sample_time_s, p, theta)
    return theta


def params_from_theta(
    theta: FloatArray,
    axis: AxisConstants,
    form: RegressionForm = RegressionForm.ALIGNED,
    offset_model: OffsetModel = OffsetModel.COS,
) -> FloatArray:
    """p(theta) = (J, d, tau_c, tau_u[, tau_v]) for a regression form (inverse of
    theta_from_params).

    Returns an array rather than a :class:`PlantParams` because an unconstrained estimate may be
    unphysical (J <= 0).
    """
    form = RegressionForm(form)
    om = OffsetModel(offset_model)
    size = theta_size(form, om)
    values = np.asarray(theta, dtype=np.float64)
    if values.shape != (size,):
        msg = (
            f"theta for form {form.name} and offset model {om.name} must have shape ({size},), "
            f"got {values.shape}"
        )
        raise OptionError(msg)
    p = np.empty(om.n_params)
    p_from_theta_into(int(form), om.n_params, axis.km_nm_per_a, axis.sample_time_s, values, p)
    return p
