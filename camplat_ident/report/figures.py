"""The report's figures, as PNG bytes (matplotlib, Agg backend, imported on use).

parameters.png       Fig. 2: J_hat, d_hat, tau_c_hat, tau_u_hat over time per segment, the
                     recommended bounds shaded, the truth dashed when the log states it.
friction_offset.png  Fig. 3c: km*I over the angle while the axis moves, tau_d_hat, and the
                     identified friction/offset model for both directions.
tracking.png         Fig. 3a/b: a step and a ramp of the reference with the angle, and errors.

Plotted series are decimated to at most a few thousand points, so figure time does not grow
with the log length.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camplat_ident import kernel
from camplat_ident.analysis import FIGURE_POINTS, PARAMS, SegmentAnalysis
from camplat_ident.model import OffsetModel

MAX_POINTS = FIGURE_POINTS
COLORS = ("tab:blue", "tab:red", "tab:green", "tab:purple", "tab:orange", "tab:brown")


def _units(linear: bool) -> dict[str, str]:
    if linear:
        return {"J": "kg", "d": "N s/m", "tau_c": "N", "tau_u": "N", "angle": "m", "torque": "N"}
    return {
        "J": "kg m²",
        "d": "N m s/rad",
        "tau_c": "N m",
        "tau_u": "N m",
        "angle": "rad",
        "torque": "N m",
    }


def _names(linear: bool) -> dict[str, str]:
    if linear:
        return {"J": "mass M", "d": "viscous Fv", "tau_c": "Coulomb Fc", "tau_u": "offset"}
    return {"J": "inertia J", "d": "viscous d", "tau_c": "Coulomb τc", "tau_u": "unbalance τu"}


def _step(n: int) -> int:
    return max(1, n // MAX_POINTS)


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


def parameters_png(segments: Sequence[SegmentAnalysis], linear: bool = False) -> bytes:
    """Fig. 2: parameter trajectories per segment with bounds and truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    units, names = _units(linear), _names(linear)
    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for si, seg in enumerate(segments):
        color = COLORS[si % len(COLORS)]
        t = seg.t_start_s + seg.replay.sample_index * seg.axis.sample_time_s
        k = _step(t.size)
        for j, (ax, name) in enumerate(zip(axes, PARAMS, strict=True)):
            y = seg.replay.outputs[:, kernel.OUT_J + j]
            ax.plot(t[::k], y[::k], color=color, lw=1.2, label=seg.label if j == 0 else None)
            b = seg.bounds[name]
            if b is not None:
                ax.fill_between([t[0], t[-1]], b[0], b[1], color=color, alpha=0.12, lw=0)
            if seg.truth and name in seg.truth:
                ax.hlines(seg.truth[name], t[0], t[-1], colors=color, linestyles="--", lw=1)
    for ax, name in zip(axes, PARAMS, strict=True):
        ax.set_ylabel(f"{names[name]}\n[{units[name]}]")
        ax.grid(alpha=0.3)
        known = [b for b in (s.bounds[name] for s in segments) if b is not None]
        lows = [b[0] for b in known]
        highs = [b[1] for b in known]
        if lows and highs:
            span = max(highs) - min(lows)
            ax.set_ylim(min(lows) - 0.5 * span, max(highs) + 0.5 * span)
    axes[0].legend(loc="upper right", fontsize=8, title="segment (bounds shaded, truth dashed)")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle("Estimated plant parameters (cf. Fig. 2)")
    fig.tight_layout()
    return _png(fig)


def poles_png(segments: Sequence[SegmentAnalysis]) -> bytes | None:
    """The closed-loop poles of every (plant, estimate) pair of each segment's bound box
    (:mod:`camplat_ident.stability`), near z = 1 where they lie, with the unit circle; None
    when no segment has a certificate."""
    certs = [s.certificate for s in segments if s.certificate is not None]
    if not certs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.8), layout="constrained")
    reach = 0.0
    for i, cert in enumerate(certs):
        z = cert.poles[np.isfinite(cert.poles)]
        near = z[np.abs(z - 1) < 0.2]
        reach = max(reach, float(np.max(np.abs(near - 1)))) if near.size else reach
        verdict = "certified" if cert.certified else "NOT certified"
        ax.plot(
            z.real,
            z.imag,
            ".",
            ms=2,
            color=COLORS[i % len(COLORS)],
            label=f"{cert.label}: {verdict}, max |z| = {cert.worst_spectral_radius:.5f}",
        )
    t = np.linspace(0, 2 * np.pi, 2000)
    ax.plot(np.cos(t), np.sin(t), "k-", lw=0.8, label="unit circle")
    r = 1.2 * reach if reach > 0 else 0.05
    ax.set_xlim(1 - r, 1 + 0.3 * r)
    ax.set_ylim(-0.6 * r, 0.6 * r)
    ax.set_xlabel("Re z")
    ax.set_ylabel("Im z")
    ax.set_title("Closed-loop poles: every plant against every estimate in the box", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(True, lw=0.3)
    return _png(fig)


def friction_offset_png(seg: SegmentAnalysis, linear: bool = False) -> bytes:
    """Fig. 3c: km*I over the angle while moving, tau_d_hat, and the identified model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    units = _units(linear)
    p = [seg.estimate[n] for n in PARAMS]
    points = seg.friction or _friction_of(seg)
    fig, ax = plt.subplots(figsize=(9, 5))
    shown: list[np.ndarray] = []
    for d in points["directions"]:
        sign = d["sign"]
        color, label = ("black", "km·I, moving +") if sign > 0 else ("gray", "km·I, moving −")
        ax.plot(d["phi"], d["torque"], ".", ms=1.5, color=color, label=label)
        shown.append(d["torque"])
        lo, hi = points["phi_range"]
        grid = np.linspace(lo, hi, 200)
        g = np.cos(grid) if seg.offset_model == OffsetModel.COS else np.ones_like(grid)
        model = p[1] * sign * d["speed"] + p[2] * sign + p[3] * g
        ax.plot(
            grid,
            model,
            color="tab:red" if sign > 0 else "tab:orange",
            lw=1.5,
            label=f"model d·v + τc·sgn(v) + τu·g(φ), v {'+' if sign > 0 else '−'}",
        )
        shown.append(model)
    idx = points["index"]
    out_idx = np.clip(
        np.searchsorted(seg.replay.sample_index, idx), 0, seg.replay.outputs.shape[0] - 1
    )
    tau_d = seg.replay.outputs[out_idx, kernel.OUT_TAUD]
    ax.plot(points["phi"], tau_d, ".", ms=1, color="tab:green", label="τd estimate (Kalman)")
    shown.append(tau_d)
    values = np.concatenate(shown)
    values = values[np.isfinite(values)]
    if values.size:
        lo, hi = np.percentile(values, [0.5, 99.5])
        pad = 0.2 * (hi - lo) + 1e-12
        ax.set_ylim(lo - pad, hi + pad)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_xlabel(f"angle [{units['angle']}]")
    ax.set_ylabel(f"torque [{units['torque']}]")
    ax.set_title(
        f"Friction and offset torque at constant velocity, segment {seg.label} (cf. Fig. 3c)"
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best", markerscale=6)
    fig.tight_layout()
    return _png(fig)


def _friction_of(seg: SegmentAnalysis) -> dict[str, Any]:
    """friction_points of a segment made without them (assess_segment stores them)."""
    from camplat_ident.analysis import _phases, friction_points
    from camplat_ident.fit import smoothed_signals

    T = seg.axis.sample_time_s
    smoothed = smoothed_signals(seg.angle_rad, seg.current_a, T, 20.0)
    phases = _phases(seg.reference_rad, T)
    p = np.array([seg.estimate[n] for n in PARAMS])
    return friction_points(smoothed, T, seg.axis.km_nm_per_a, p, phases[0] if phases else None)


def _windows(ref: NDArray[np.float64], T: float) -> tuple[slice | None, slice | None]:
    from camplat_ident.fit import gradient

    step_size = np.diff(ref)  # (in place below: a long log's columns are big)
    np.abs(step_size, out=step_size)
    jumps = np.flatnonzero(step_size > 1.0 * T)  # faster than 1 rad/s: a step
    del step_size
    rate = gradient(ref, T)
    np.abs(rate, out=rate)
    step = None
    if jumps.size:
        k = int(jumps[len(jumps) // 2])
        step = slice(max(0, k - round(0.2 / T)), min(ref.size, k + round(1.0 / T)))
    ramp_mask = (rate > 1e-3) & (rate < 1.0)
    del rate
    ramp = None
    if ramp_mask.any():
        k = int(np.flatnonzero(ramp_mask)[ramp_mask.sum() // 2])
        ramp = slice(max(0, k - round(2.0 / T)), min(ref.size, k + round(2.0 / T)))
    return step, ramp


def tracking_png(segments: Sequence[SegmentAnalysis], linear: bool = False) -> bytes | None:
    """Fig. 3a/b: one step and one ramp per segment with their tracking errors."""
    segs = [s for s in segments if s.reference_rad is not None]
    if not segs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    units = _units(linear)
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex="col")
    for si, seg in enumerate(segs):
        assert seg.reference_rad is not None
        color = COLORS[si % len(COLORS)]
        T = seg.axis.sample_time_s
        for col, window in enumerate(_windows(seg.reference_rad, T)):
            if window is None:
                continue
            t = seg.time_s[window] - seg.time_s[window][0]
            ref, ang = seg.reference_rad[window], seg.angle_rad[window]
            axes[0, col].plot(t, ref, color=color, lw=0.8, ls="--")
            axes[0, col].plot(t, ang, color=color, lw=1.2, label=seg.label)
            axes[1, col].plot(t, ref - ang, color=color, lw=1.0)
    axes[0, 0].set_title("step response (cf. Fig. 3a)")
    axes[0, 1].set_title("ramp tracking (cf. Fig. 3b)")
    for ax in axes[0]:
        ax.set_ylabel(f"angle [{units['angle']}]")
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_ylabel(f"error [{units['angle']}]")
        ax.set_xlabel("time in window [s]")
        ax.grid(alpha=0.3)
    if axes[0, 0].get_legend_handles_labels()[0]:
        axes[0, 0].legend(fontsize=8, title="reference dashed")
    elif axes[0, 1].get_legend_handles_labels()[0]:
        axes[0, 1].legend(fontsize=8, title="reference dashed")
    fig.tight_layout()
    return _png(fig)
