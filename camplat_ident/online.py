"""The online estimator object and the batch replay: two entry points, one compiled step.

>>> from camplat_ident import AxisConstants, OnlineEstimator
>>> est = OnlineEstimator(AxisConstants(km_nm_per_a=0.1, sample_time_s=1e-3))
>>> current = est.command(ref_rad=0.0, ref_next_rad=0.0)   # control law (34), before reading
>>> estimate = est.step(angle_rad=0.0, current_a=current)  # then the sample's update

:func:`replay` runs exactly the same compiled :func:`camplat_ident.kernel.update` over arrays.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

from camplat_ident import kernel
from camplat_ident._jit import wait_ahead
from camplat_ident.errors import DataError, OptionError
from camplat_ident.model import AxisConstants, theta_size
from camplat_ident.options import EstimatorOptions

if TYPE_CHECKING:
    import pandas as pd

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Estimate:
    """Estimates and controller gains after one sample.

    The Kalman quantities are the prediction x_k that the control law of this sample used.
    """

    J_kgm2: float
    d_nms_per_rad: float
    tau_c_nm: float
    tau_u_nm: float
    tau_d_nm: float
    phi_hat_rad: float
    phi_dot_hat_rad_s: float
    k1_a_per_rad: float
    k2_a_s_per_rad: float
    w1_a_per_rad: float
    w2_a_s_per_rad: float
    trace_p: float
    resets: int
    updated: bool
    tau_v_nm: float = 0.0  # the harmonic offset model's sin(phi) torque (N m), else 0


@dataclass(frozen=True)
class Counters:
    """Sample accounting of a run."""

    n_samples: int
    n_updates: int
    n_resets: int
    n_nonfinite: int
    n_gated: int
    n_divergences: int = 0


def _counters(st: kernel.State) -> Counters:
    si = st.si
    return Counters(
        n_samples=int(si[kernel.C_N_SAMPLES]),
        n_updates=int(si[kernel.C_N_UPDATES]),
        n_resets=int(si[kernel.C_N_RESETS]),
        n_nonfinite=int(si[kernel.C_N_NONFINITE]),
        n_gated=int(si[kernel.C_N_GATED]),
        n_divergences=int(si[kernel.C_N_DIVERGED]),
    )


class OnlineEstimator:
    """The paper's adaptive pipeline, one sample at a time (sec. III-V).

    Parameters
    ----------
    axis : AxisConstants
        km and the sample time.
    options : EstimatorOptions, optional
        Tuning; defaults as documented in :mod:`camplat_ident.options`.
    """

    def __init__(self, axis: AxisConstants, options: EstimatorOptions | None = None) -> None:
        self._axis = axis
        self._options = options if options is not None else EstimatorOptions()
        self._cfg = kernel.make_config(axis, self._options)
        self._state = kernel.new_state(self._cfg)
        self._sample = np.empty((2, 1))  # angle, current of the sample being processed
        self._out = np.empty((1, kernel.N_OUT))
        self._run_args = (
            *kernel.core_arrays(self._cfg, self._state),
            self._sample[0],
            self._sample[1],
            self._out,
            0,
            1,
            1,
        )

    @property
    def axis(self) -> AxisConstants:
        """The axis constants this estimator was built for."""
        return self._axis

    @property
    def options(self) -> EstimatorOptions:
        """The options this estimator was built with."""
        return self._options

    @property
    def theta(self) -> FloatArray:
        """Copy of the current regression parameter estimate theta_hat."""
        return self._state.theta[
            : theta_size(self._options.rls.form, self._options.rls.offset_model)
        ].copy()

    @property
    def covariance(self) -> FloatArray:
        """Copy of the current RLS covariance P."""
        n = theta_size(self._options.rls.form, self._options.rls.offset_model)
        return self._state.P[:n, :n].copy()

    @property
    def counters(self) -> Counters:
        """Samples seen, RLS updates made, resets, skipped non-finite and gated samples."""
        return _counters(self._state)

    def command(self, ref_rad: float, ref_next_rad: float) -> float:
        """Current (A) of the control law (34) for this sample, from the predicted state.

        Call it before :meth:`step` of the same sample. ``ref_next_rad`` is the next sample of
        the planned reference (NOTES 7).
        """
        return float(kernel.command(self._cfg, self._state, float(ref_rad), float(ref_next_rad)))

    def step(self, angle_rad: float, current_a: float) -> Estimate:
        """Process one sample and return the estimates and gains after it.

        Non-finite inputs are counted and skipped (see :mod:`camplat_ident.kernel`).
        """
        self._sample[0, 0] = angle_rad
        self._sample[1, 0] = current_a
        kernel._run(*self._run_args)  # type: ignore[arg-type]  # replay()'s step, one sample
        row = self._out[0]
        return Estimate(
            J_kgm2=float(row[kernel.OUT_J]),
            d_nms_per_rad=float(row[kernel.OUT_D]),
            tau_c_nm=float(row[kernel.OUT_TC]),
            tau_u_nm=float(row[kernel.OUT_TU]),
            tau_d_nm=float(row[kernel.OUT_TAUD]),
            phi_hat_rad=float(row[kernel.OUT_PHI]),
            phi_dot_hat_rad_s=float(row[kernel.OUT_VEL]),
            k1_a_per_rad=float(row[kernel.OUT_K1]),
            k2_a_s_per_rad=float(row[kernel.OUT_K2]),
            w1_a_per_rad=float(row[kernel.OUT_W1]),
            w2_a_s_per_rad=float(row[kernel.OUT_W2]),
            trace_p=float(row[kernel.OUT_TRACE]),
            resets=int(row[kernel.OUT_RESETS]),
            updated=bool(row[kernel.OUT_UPDATED]),
            tau_v_nm=float(row[kernel.OUT_TV]),
        )


@dataclass(frozen=True)
class ReplayResult:
    """Per-sample outputs of a replay.

    Attributes
    ----------
    outputs : (n_rows, len(columns)) float64, read-only
        One row per kept sample (every ``stride``-th and the last), columns of
        :data:`camplat_ident.kernel.OUTPUT_COLUMNS`.
    sample_index : (n_rows,) int64, read-only
        Index of the input sample of each row.
    sample_time_s : float
    counters : Counters
    theta : final theta_hat
    covariance : final P
    n_params : int
        Entries of p: 4, or 5 (with tau_v) for the harmonic offset model.
    """

    outputs: FloatArray
    sample_index: NDArray[np.int64]
    sample_time_s: float
    counters: Counters
    theta: FloatArray
    covariance: FloatArray
    columns: tuple[str, ...] = field(default=kernel.OUTPUT_COLUMNS)
    n_params: int = 4

    def column(self, name: str) -> FloatArray:
        """One output column by name (a read-only view)."""
        try:
            index = self.columns.index(name)
        except ValueError as err:
            msg = f"no output column {name!r}; columns are {', '.join(self.columns)}"
            raise KeyError(msg) from err
        return self.outputs[:, index]

    @property
    def final(self) -> FloatArray:
        """p_hat = (J, d, tau_c, tau_u[, tau_v]) after the last sample."""
        return self.outputs[-1, list(kernel.OUT_P_COLUMNS[: self.n_params])]

    def to_dataframe(self) -> pd.DataFrame:
        """The outputs as a pandas DataFrame indexed by time (s from the first sample)."""
        import pandas as pd

        index = pd.Index(self.sample_index * self.sample_time_s, name="time_s")
        return pd.DataFrame(self.outputs, columns=list(self.columns), index=index)


def _as_samples(name: str, values: ArrayLike) -> FloatArray:
    array = np.ascontiguousarray(values, dtype=np.float64)
    if array.ndim != 1:
        msg = f"{name} must be one-dimensional, got shape {array.shape}"
        raise DataError(msg)
    return array


def replay(
    angle_rad: ArrayLike,
    current_a: ArrayLike,
    axis: AxisConstants,
    options: EstimatorOptions | None = None,
    *,
    stride: int = 1,
    on_block: Callable[[int, FloatArray], None] | None = None,
    block_size: int = 16384,
) -> ReplayResult:
    """Replay logged samples through the pipeline (the same compiled step as the online object).

    Parameters
    ----------
    angle_rad, current_a : array_like, shape (n,)
        Uniformly sampled angle (rad) and motor current (A), at ``axis.sample_time_s``.
    axis : AxisConstants
    options : EstimatorOptions, optional
    stride : int
        Keep every stride-th output row (and the last) to bound memory on long logs.
    on_block : callable, optional
        ``on_block(k0, rows)`` sees every sample's output rows, block by block (``rows[i]``
        is sample ``k0 + i``; read-only, valid during the call): statistics over all samples
        in memory that does not grow with the log. The result is the same as without it.
    block_size : int
        Samples per block for ``on_block``.
    """
    angle = _as_samples("angle_rad", angle_rad)
    current = _as_samples("current_a", current_a)
    if angle.shape != current.shape:
        msg = (
            "angle_rad and current_a must have the same length, "
            f"got {angle.size} and {current.size}"
        )
        raise DataError(msg)
    if angle.size == 0:
        msg = "no samples to replay (angle_rad is empty)"
        raise DataError(msg)
    if stride < 1 or block_size < 1:
        msg = f"stride and block_size must be >= 1, got {stride!r} and {block_size!r}"
        raise OptionError(msg)
    opts = options if options is not None else EstimatorOptions()
    wait_ahead()  # a first run's kernel, compiled in a second process (see _jit.compile_ahead)
    cfg = kernel.make_config(axis, opts)
    st = kernel.new_state(cfg)
    n_rows = -(-angle.size // stride)
    last_kept = (angle.size - 1) % stride == 0
    if not last_kept:
        n_rows += 1
    out = np.empty((n_rows, kernel.N_OUT))
    if on_block is None:
        kernel.run(cfg, st, angle, current, out, 0, angle.size, stride)
    else:
        block = np.empty((min(block_size, angle.size), kernel.N_OUT))
        view = block.view()
        view.setflags(write=False)
        for k0 in range(0, angle.size, block_size):
            k1 = min(angle.size, k0 + block_size)
            kernel.run(cfg, st, angle, current, block, k0, k1, 1)
            kept = np.arange(-(-k0 // stride) * stride, k1, stride)
            out[kept // stride] = block[kept - k0]
            on_block(k0, view[: k1 - k0])
        out[-1] = block[k1 - k0 - 1]
    index = np.arange(0, angle.size, stride, dtype=np.int64)
    if not last_kept:
        index = np.append(index, angle.size - 1)
    out.setflags(write=False)
    index.setflags(write=False)
    n = theta_size(opts.rls.form, opts.rls.offset_model)
    return ReplayResult(
        outputs=out,
        sample_index=index,
        sample_time_s=axis.sample_time_s,
        counters=_counters(st),
        theta=st.theta[:n].copy(),
        covariance=st.P[:n, :n].copy(),
        n_params=opts.rls.offset_model.n_params,
    )
