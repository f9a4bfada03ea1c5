"""Closed-loop simulation: the plant (5) driven by the adaptive controller, with real sensors.

The controller is the pipeline's own compiled step (:func:`camplat_ident.kernel.command` and
:func:`camplat_ident.kernel.update`), not a copy. Per sample k:

1. the encoder reads phi(t_k) (quantised);
2. the control law (34) gives I_k from the predicted state x_k;
3. the estimator processes (phi_k, I_k + current noise), the values a log would hold;
4. the plant integrates over [t_k, t_k + T) in ``substeps`` exact substeps with I_k held.

Noise comes from a seeded ``numpy.random.Generator``; the same seed gives the same run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from camplat_ident import kernel
from camplat_ident._jit import jit
from camplat_ident.errors import OptionError
from camplat_ident.model import AxisConstants, OffsetModel, PlantParams
from camplat_ident.options import EstimatorOptions
from camplat_ident.plant import plant_step

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SensorOptions:
    """Sensors and actuator of the simulated axis.

    Attributes
    ----------
    counts_per_rev : int
        Encoder resolution; 0 for an ideal (unquantised) angle. Default 2^16.
    current_noise_a : float
        Standard deviation of the current measurement noise (A). Default 0.003.
    substeps : int
        Plant integration substeps per sample. Default 10.
    """

    counts_per_rev: int = 2**16
    current_noise_a: float = 0.003
    substeps: int = 10

    def __post_init__(self) -> None:
        if self.counts_per_rev < 0:
            msg = f"counts_per_rev must be >= 0 (0: ideal encoder), got {self.counts_per_rev!r}"
            raise OptionError(msg)
        if not (math.isfinite(self.current_noise_a) and self.current_noise_a >= 0.0):
            msg = f"current_noise_a must be finite and >= 0, got {self.current_noise_a!r}"
            raise OptionError(msg)
        if self.substeps < 1:
            msg = f"substeps must be >= 1, got {self.substeps!r}"
            raise OptionError(msg)


@dataclass(frozen=True)
class TruePlant:
    """The simulated axis: plant parameters (5) plus unmodelled bearing torque ripple.

    Attributes
    ----------
    params : PlantParams
    offset_model : OffsetModel
        Position-dependent term of the true plant (HARMONIC: params.tau_v_nm*sin(phi) too;
        a non-zero tau_v_nm needs it).
    ripple_nm : float
        Amplitude of tau_r*sin(n_r*phi) (N m). Default 0.
    ripple_per_rad : float
        n_r, rad of ripple phase per rad of angle (n_r periods per turn). Default 20.
    """

    params: PlantParams
    offset_model: OffsetModel = OffsetModel.COS
    ripple_nm: float = 0.0
    ripple_per_rad: float = 20.0

    def __post_init__(self) -> None:
        if self.params.tau_v_nm != 0.0 and self.offset_model != OffsetModel.HARMONIC:
            msg = (
                f"tau_v_nm = {self.params.tau_v_nm!r} needs offset_model HARMONIC, "
                f"got {self.offset_model.name}"
            )
            raise OptionError(msg)


@dataclass(frozen=True)
class SimulationResult:
    """Arrays of a closed-loop run, one entry per sample (time t_k = k*T).

    ``estimates`` holds the estimator outputs (columns of kernel.OUTPUT_COLUMNS) per sample.
    """

    time_s: FloatArray
    angle_rad: FloatArray
    current_a: FloatArray
    true_angle_rad: FloatArray
    true_velocity_rad_s: FloatArray
    true_disturbance_nm: FloatArray
    reference_rad: FloatArray
    estimates: FloatArray


@jit
def _closed_loop(
    cfg: kernel.Config,
    st: kernel.State,
    p: FloatArray,
    switch_at: NDArray[np.int64],
    offset_cos: bool,
    ripple_nm: float,
    ripple_per_rad: float,
    km: float,
    T: float,
    substeps: int,
    quantum: float,
    ref: FloatArray,
    noise: FloatArray,
    phi0: float,
    angle_out: FloatArray,
    current_out: FloatArray,
    phi_out: FloatArray,
    vel_out: FloatArray,
    dist_out: FloatArray,
    est_out: FloatArray,
) -> None:
    (f, i, theta0, p_min, p_max, sos, zi_unit, q_s, p0_s) = cfg
    (
        theta,
        P,
        x,
        Ps,
        Ks,
        zf,
        p_hat,
        p_ctrl,
        lo,
        hi,
        sf,
        si,
        raw,
        frow,
        g,
        X,
        Xs,
        eff_min,
        eff_max,
        p_corner,
        th_corner,
        active,
        target,
        M,
        z,
    ) = st
    phi = phi0
    v = 0.0
    h = T / substeps
    row = np.empty((1, kernel.N_OUT))
    seg = 0
    one: int = np.int64(1)  # type: ignore[assignment]  # not a literal 1: the kernel compiles once
    for k in range(angle_out.shape[0]):
        while seg + 1 < switch_at.shape[0] and k >= switch_at[seg + 1]:
            seg += 1
        meas = math.floor(phi / quantum + 0.5) * quantum if quantum > 0.0 else phi
        u = kernel._command(f, i, sf, x, p_ctrl, ref[k], ref[k + 1])
        angle_out[k] = meas
        current_out[k] = u + noise[k]
        kernel._run(
            f,
            i,
            p_min,
            p_max,
            sos,
            zi_unit,
            q_s,
            theta0,
            p0_s,
            theta,
            P,
            x,
            Ps,
            Ks,
            zf,
            p_hat,
            p_ctrl,
            lo,
            hi,
            sf,
            si,
            raw,
            frow,
            g,
            X,
            Xs,
            eff_min,
            eff_max,
            p_corner,
            th_corner,
            active,
            target,
            M,
            z,
            angle_out,
            current_out,
            row,
            k,
            k + 1,
            one,
        )
        phi_out[k] = phi
        vel_out[k] = v
        for c in range(kernel.N_OUT):
            est_out[k, c] = row[0, c]
        for s in range(substeps):
            phi, v, tau = plant_step(
                phi,
                v,
                km * u,
                p[seg, 0],
                p[seg, 1],
                p[seg, 2],
                p[seg, 3],
                p[seg, 4],
                offset_cos,
                ripple_nm,
                ripple_per_rad,
                h,
            )
            if s == 0:
                dist_out[k] = tau


def simulate_closed_loop(
    plant: TruePlant,
    axis: AxisConstants,
    reference_rad: FloatArray,
    *,
    options: EstimatorOptions | None = None,
    sensors: SensorOptions | None = None,
    seed: int = 0,
    initial_angle_rad: float = 0.0,
    changes: tuple[tuple[float, PlantParams], ...] = (),
) -> SimulationResult:
    """Simulate the adaptive closed loop over a planned reference.

    Parameters
    ----------
    plant : TruePlant
    axis : AxisConstants
        km and the control/log sample time T.
    reference_rad : (n + 1,) array
        phi_ref at t_k for k = 0..n (one sample beyond the run, NOTES 7).
    options : EstimatorOptions, optional
        Controller/estimator tuning.
    sensors : SensorOptions, optional
    seed : int
        Seed of the noise generator.
    initial_angle_rad : float
    changes : ((time_s, PlantParams), ...)
        Abrupt changes of the plant parameters during the run (the ripple and offset model
        stay), in increasing time order.
    """
    ref = np.ascontiguousarray(reference_rad, dtype=np.float64)
    if ref.ndim != 1 or ref.size < 2:
        msg = f"reference_rad must be one-dimensional with >= 2 samples, got shape {ref.shape}"
        raise OptionError(msg)
    sens = sensors if sensors is not None else SensorOptions()
    opts = options if options is not None else EstimatorOptions()
    cfg = kernel.make_config(axis, opts)
    st = kernel.new_state(cfg)
    st.x[0] = initial_angle_rad  # the observer starts where the axis is, at rest
    n = ref.size - 1
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, sens.current_noise_a, n) if sens.current_noise_a > 0 else np.zeros(n)
    quantum = 2.0 * np.pi / sens.counts_per_rev if sens.counts_per_rev > 0 else 0.0
    params = np.array([plant.params.as_array(5)] + [p.as_array(5) for _, p in changes])
    switch_at = np.array([0] + [round(t / axis.sample_time_s) for t, _ in changes], dtype=np.int64)
    if np.any(np.diff(switch_at) < 0):
        msg = f"changes must be in increasing time order, got times {[t for t, _ in changes]}"
        raise OptionError(msg)
    angle, current, true_angle, true_velocity, disturbance = (np.empty(n) for _ in range(5))
    est = np.empty((n, kernel.N_OUT))
    _closed_loop(
        cfg,
        st,
        params,
        switch_at,
        plant.offset_model != OffsetModel.CONST,
        plant.ripple_nm,
        plant.ripple_per_rad,
        axis.km_nm_per_a,
        axis.sample_time_s,
        sens.substeps,
        quantum,
        ref,
        noise,
        initial_angle_rad,
        angle,
        current,
        true_angle,
        true_velocity,
        disturbance,
        est,
    )
    return SimulationResult(
        time_s=np.arange(n, dtype=np.float64) * axis.sample_time_s,
        angle_rad=angle,
        current_a=current,
        true_angle_rad=true_angle,
        true_velocity_rad_s=true_velocity,
        true_disturbance_nm=disturbance,
        reference_rad=ref[:n].copy(),
        estimates=est,
    )


BUILTIN_CONFIGS: dict[str, TruePlant] = {
    # sec. VII: J_2c ~ 0.002, J_4c ~ 0.006 kg m^2; tau_u < 0 for 2c and > 0 for 4c; friction
    # hysteresis ~ +-0.01 N m and offset ~ -0.01 N m for 2c; d grows with the number of cameras.
    "2c": TruePlant(PlantParams(2.0e-3, 1.0e-2, 1.0e-2, -1.0e-2), ripple_nm=1.5e-3),
    "4c": TruePlant(PlantParams(6.0e-3, 1.8e-2, 1.1e-2, 8.0e-3), ripple_nm=1.5e-3),
}
"""Built-in camera configurations of the paper's experiment."""

BUILTIN_KM_NM_PER_A = 0.1
"""Torque constant of the simulated platform drive (N m/A)."""


def paper_reference(duration_s: float, sample_time_s: float, switch_s: float = 10.0) -> FloatArray:
    """The reference of the paper's experiment (sec. VII), n + 1 samples.

    Alternates every ``switch_s`` between a square wave (steps of 15 deg between 0 and 15 deg,
    2 s cycle) and a triangular position ramp (slope +-5 deg/s, 10 s cycle, 0..25 deg).
    """
    n = round(duration_s / sample_time_s)
    t = np.arange(n + 1) * sample_time_s
    square = np.where((t % 2.0) < 1.0, 0.0, np.deg2rad(15.0))
    phase = t % 10.0
    ramp = np.deg2rad(5.0) * np.where(phase < 5.0, phase, 10.0 - phase)
    use_square = (t // switch_s) % 2 == 0
    return np.where(use_square, square, ramp)
