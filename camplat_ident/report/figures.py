"""The report's figures (matplotlib, Agg backend, imported on use): each function returns a
matplotlib Figure (or None), :func:`encode` makes PNG or SVG bytes of it.

parameters.png       Fig. 2: J_hat, d_hat, tau_c_hat, tau_u_hat over time per segment, the
                     recommended bounds shaded, the truth dashed when the log states it, and
                     the cold start (the default initial guess, as on the platform) thin.
friction_offset.png  Fig. 3c: km*I over the angle at constant velocity in each direction with
                     the identified friction/offset model; below, the Kalman disturbance
                     estimate tau_d_hat on its own axis.
tracking.png         Fig. 3a/b: a step and a ramp of the reference with the angle, and errors.
validation.png       MATLAB's compare and resid: measured and free-run simulated angle on
                     windows (the online estimate at each window's start; the final estimate
                     on --validate logs), and the torque residual's autocorrelation with the
                     99 % band of a white residual.
poles.png            The closed-loop poles over the recommended bound box.

Plotted series are decimated to at most a few thousand points, so figure time does not grow
with the log length.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from camplat_ident import kernel
from camplat_ident.estimation.signals import RAMP_RATE_RAD_S, ramp_phases
from camplat_ident.model import OffsetModel
from camplat_ident.report import EPOCH_AFTER_S, utc_text
from camplat_ident.results import (
    FIGURE_POINTS,
    CompareWindow,
    ResidualAutocorrelation,
    SegmentAnalysis,
    ValidationTrace,
)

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
        "tau_v": "N m",
        "angle": "rad",
        "torque": "N m",
    }


def _names(linear: bool) -> dict[str, str]:
    if linear:
        return {"J": "mass M", "d": "viscous Fv", "tau_c": "Coulomb Fc", "tau_u": "offset"}
    return {
        "J": "inertia J",
        "d": "viscous d",
        "tau_c": "Coulomb τc",
        "tau_u": "unbalance τu",
        "tau_v": "unbalance τv (sin φ)",
    }


def _step(n: int) -> int:
    return max(1, n // MAX_POINTS)


DEFAULT_DPI = 110  # screen; --dpi 300 for print


def encode(fig: Any, fmt: str = "png", dpi: int = DEFAULT_DPI) -> bytes:
    """The figure as PNG (at ``dpi``) or SVG bytes (vector; text kept as text).

    A PNG of a figure with a layout engine (constrained layout) and axes is laid out here, at
    its resolution, and then drawn once: ``savefig`` would draw it twice, the first time
    without rendering, only to run the layout engine within that draw. The same pixels in
    less time (tests/test_figures.py compares the bytes with ``savefig``'s and counts the
    draws)."""
    engine = fig.get_layout_engine()
    if fmt != "png" or engine is None or not fig.axes:  # (Figure.draw lays out axes only)
        return _saved(fig, fmt, dpi)
    import matplotlib

    at = fig.get_dpi()
    fig.set_dpi(dpi)  # as savefig lays the figure out: at the resolution it is drawn at
    try:
        engine.execute(fig)
    except ValueError:  # Figure.draw ignores it: savefig's own way, then
        laid_out = False
    else:
        laid_out = True
    finally:
        fig.set_dpi(at)
    if not laid_out:
        return _saved(fig, fmt, dpi)
    # the positions stay where the engine put them (None whatever the user's matplotlibrc:
    # "none" would leave a placeholder engine, for which savefig draws twice again)
    with matplotlib.rc_context(
        {"figure.autolayout": False, "figure.constrained_layout.use": False}
    ):
        fig.set_layout_engine(None)
    try:
        return _saved(fig, fmt, dpi)
    finally:
        fig.set_layout_engine(engine)  # (an SVG after it is laid out by savefig, as before)


def _saved(fig: Any, fmt: str, dpi: int) -> bytes:
    import matplotlib

    buf = io.BytesIO()
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "camplat-ident"}):
        fig.savefig(buf, format=fmt, dpi=dpi, metadata={"Date": None} if fmt == "svg" else None)
    return buf.getvalue()


def close(fig: Any) -> None:
    """Free a figure made here."""
    import matplotlib.pyplot as plt

    plt.close(fig)


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _origin(segments: Sequence[SegmentAnalysis]) -> float:
    """Where the time axis starts: 0 for logs that count from 0, the first sample for epoch
    stamps (seconds since 1970 would print as an offset of 1.7e9)."""
    first = min((s.t_start_s for s in segments), default=0.0)
    return first if first >= EPOCH_AFTER_S else 0.0


def _time_label(t0: float) -> str:
    if t0 == 0.0:
        return "time [s]"
    return f"time since {utc_text(t0, 'seconds')} [s]"


def parameters_figure(segments: Sequence[SegmentAnalysis], linear: bool = False) -> Any:
    """Fig. 2: parameter trajectories per segment with bounds, truth and the cold start."""
    plt = _pyplot()
    units, names = _units(linear), _names(linear)
    # a fifth panel for tau_v when a segment has the harmonic offset model
    shown = max((s.offset_model.names for s in segments), key=len, default=OffsetModel.COS.names)
    rows = len(shown)
    fig, axes = plt.subplots(rows, 1, figsize=(10, 9 * rows / 4), sharex=True, layout="constrained")
    t0 = _origin(segments)
    for si, seg in enumerate(segments):
        color = COLORS[si % len(COLORS)]
        T = seg.axis.sample_time_s
        t = seg.t_start_s - t0 + seg.replay.sample_index * T
        k = _step(t.size)
        cold = seg.cold_start
        for j, (ax, name) in enumerate(zip(axes, shown, strict=True)):
            if name not in seg.estimate:
                continue
            column = kernel.OUT_P_COLUMNS[j]
            y = seg.replay.outputs[:, column]
            first = j == 0
            ax.plot(t[::k], y[::k], color=color, lw=1.4, label=seg.label if first else None)
            if cold is not None:
                tc = seg.t_start_s - t0 + cold.sample_index * T
                ax.plot(
                    tc,
                    cold.outputs[:, column],
                    color=color,
                    lw=0.8,
                    ls=":",
                    label=f"{seg.label}: cold start" if first else None,
                )
            b = seg.bounds.get(name)
            if b is not None:
                ax.fill_between([t[0], t[-1]], b[0], b[1], color=color, alpha=0.12, lw=0)
            if seg.truth and name in seg.truth:
                ax.hlines(seg.truth[name], t[0], t[-1], colors=color, linestyles="--", lw=1)
    for ax, name in zip(axes, shown, strict=True):
        ax.set_ylabel(f"{names[name]}\n[{units[name]}]")
        ax.grid(alpha=0.3)
        known = [b for b in (s.bounds.get(name) for s in segments) if b is not None]
        lows = [b[0] for b in known]
        highs = [b[1] for b in known]
        if lows and highs:
            span = max(highs) - min(lows)
            ax.set_ylim(min(lows) - 0.5 * span, max(highs) + 0.5 * span)
    fig.legend(
        loc="outside right upper",
        fontsize=8,
        title="segment\n(bounds shaded,\ntruth dashed,\ncold start dotted)",
        title_fontsize=8,
    )
    for seg in segments[1:]:  # where each segment begins, and why (summary: split_reason)
        for ax in axes:
            ax.axvline(seg.t_start_s - t0, color="0.4", lw=0.8, ls="--")
        axes[0].annotate(
            seg.split_reason,
            (seg.t_start_s - t0, 1.0),
            xycoords=("data", "axes fraction"),
            xytext=(2, -10),
            textcoords="offset points",
            fontsize=7,
            color="0.3",
        )
    axes[-1].set_xlabel(_time_label(t0))
    fig.suptitle("Estimated plant parameters (cf. Fig. 2)")
    return fig


def poles_figure(segments: Sequence[SegmentAnalysis]) -> Any:
    """The closed-loop poles of every (plant, estimate) pair of each segment's bound box
    (:mod:`camplat_ident.stability`), near z = 1 where they lie, with the unit circle; None
    when no segment has a certificate."""
    certs = [s.certificate for s in segments if s.certificate is not None]
    if not certs:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.5, 4.8), layout="constrained")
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
            rasterized=True,  # thousands of poles: an image inside the SVG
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
    fig.legend(loc="outside lower center", fontsize=8, ncols=2)
    ax.grid(True, lw=0.3)
    return fig


def friction_offset_figure(seg: SegmentAnalysis, linear: bool = False) -> Any:
    """Fig. 3c: km*I over the angle at constant velocity per direction with the identified
    model; the Kalman disturbance estimate below it on its own axis."""
    plt = _pyplot()
    units = _units(linear)
    p = [seg.estimate[n] for n in seg.offset_model.names]
    points = seg.friction
    if points is None or points.phi_range is None:
        return None
    cos = seg.offset_model != OffsetModel.CONST
    harmonic = seg.offset_model == OffsetModel.HARMONIC
    g_text = "g(φ) = cos φ" if cos else "g = 1 (constant offset)"
    fig, (ax, ax_d) = plt.subplots(
        2, 1, figsize=(10, 7), sharex=True, height_ratios=(2, 1), layout="constrained"
    )
    shown: list[np.ndarray] = []
    seen = {d.sign for d in points.directions}
    for d in points.directions:
        sign = d.sign
        arrow = "+" if sign > 0 else "−"
        color = "black" if sign > 0 else "tab:gray"
        ax.plot(
            d.phi,
            d.torque,
            ".",
            ms=1.5,
            color=color,
            label=f"km·I, moving {arrow}",
            rasterized=True,
        )
        shown.append(d.torque)
        lo, hi = points.phi_range
        grid = np.linspace(lo, hi, 200)
        g = np.cos(grid) if cos else np.ones_like(grid)
        model = p[1] * sign * d.speed + p[2] * sign + p[3] * g
        if harmonic:
            model = model + p[4] * np.sin(grid)
        ax.plot(
            grid,
            model,
            color="tab:red" if sign > 0 else "tab:orange",
            lw=1.8,
            label=f"model, moving {arrow} at {d.speed:.3g} {units['angle']}/s",
        )
        shown.append(model)
    missing = [arrow for sign, arrow in ((1, "+"), (-1, "−")) if sign not in seen]
    if missing:
        ax.text(
            0.01,
            0.02,
            "no constant-velocity motion in the "
            + " or ".join(missing)
            + " direction in this segment",
            transform=ax.transAxes,
            fontsize=8,
            color="tab:gray",
        )
    values = np.concatenate(shown) if shown else np.zeros(0)
    values = values[np.isfinite(values)]
    if values.size:
        lo, hi = np.percentile(values, [0.5, 99.5])
        pad = 0.2 * (hi - lo) + 1e-12
        ax.set_ylim(lo - pad, hi + pad)
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel(f"torque [{units['torque']}]")
    ax.set_title(
        f"Friction and offset torque at constant velocity, segment {seg.label} (cf. Fig. 3c)\n"
        f"model: d·v + τc·sgn(v) + "
        + ("τu·cos φ + τv·sin φ (harmonic)" if harmonic else f"τu·g(φ), {g_text}"),
        fontsize=10,
    )
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), markerscale=6)
    idx = points.index
    out_idx = np.clip(
        np.searchsorted(seg.replay.sample_index, idx), 0, seg.replay.outputs.shape[0] - 1
    )
    tau_d = seg.replay.outputs[out_idx, kernel.OUT_TAUD]
    ax_d.plot(points.phi, tau_d, ".", ms=1, color="tab:green", label="τ̂d (Kalman)", rasterized=True)
    ax_d.axhline(0.0, color="k", lw=0.5)
    ax_d.set_ylabel(f"τ̂d [{units['torque']}]")
    ax_d.set_title(
        "Kalman disturbance estimate: the torque the model's feed-forward leaves", fontsize=9
    )
    ax_d.grid(alpha=0.3)
    ax_d.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), markerscale=6)
    ax_d.set_xlabel(f"angle [{units['angle']}]")
    return fig


def _windows(ref: NDArray[np.float64], T: float) -> tuple[slice | None, slice | None]:
    """A step of the reference (faster than the ramps) and a ramp, each with some context."""
    step_size = np.diff(ref)  # (in place below: a long log's columns are big)
    np.abs(step_size, out=step_size)
    jumps = np.flatnonzero(step_size > RAMP_RATE_RAD_S[1] * T)
    del step_size
    step = None
    if jumps.size:
        k = int(jumps[len(jumps) // 2])
        step = slice(max(0, k - round(0.2 / T)), min(ref.size, k + round(1.0 / T)))
    ramp_mask = ramp_phases(ref, T)
    ramp = None
    if ramp_mask is not None and ramp_mask.any():
        k = int(np.flatnonzero(ramp_mask)[ramp_mask.sum() // 2])
        ramp = slice(max(0, k - round(2.0 / T)), min(ref.size, k + round(2.0 / T)))
    return step, ramp


def tracking_figure(segments: Sequence[SegmentAnalysis], linear: bool = False) -> Any:
    """Fig. 3a/b: one step and one ramp per segment with their tracking errors."""
    segs = [s for s in segments if s.reference_rad is not None]
    if not segs:
        return None
    plt = _pyplot()
    units = _units(linear)
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex="col", layout="constrained")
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
    handles = axes[0, 0].get_legend_handles_labels()[0] or axes[0, 1].get_legend_handles_labels()[0]
    if handles:
        fig.legend(handles=handles, loc="outside right upper", fontsize=8, title="reference dashed")
    return fig


def validation_figure(
    segments: Sequence[SegmentAnalysis],
    validation_windows: Sequence[ValidationTrace] = (),
    linear: bool = False,
) -> Any:
    """MATLAB's compare and resid: per segment its free-run windows (simulated with the online
    estimate at each window's start) and the torque residual's autocorrelation; then each
    --validate log's windows under the final estimate. None when there is nothing to show."""
    rows: list[tuple[str, Sequence[CompareWindow], ResidualAutocorrelation | None]] = [
        (
            f"{s.label}: simulated with the online estimate at each window's start",
            s.compare,
            s.residual,
        )
        for s in segments
        if s.compare or s.residual
    ]
    rows += [
        (
            f"{v.parameters_from} on {Path(v.log).name} {v.segment} (held out)",
            v.windows,
            None,
        )
        for v in validation_windows
        if v.windows and not v.parameters_from.endswith("(batch)")
    ]
    if not rows:
        return None
    plt = _pyplot()
    units = _units(linear)
    n_win = max(len(w) for _, w, _ in rows) or 1
    fig, axes = plt.subplots(
        2 * len(rows),
        n_win + 1,
        figsize=(3.2 * (n_win + 1), 3.6 * len(rows) + 0.6),
        squeeze=False,
        layout="constrained",
        height_ratios=[3, 2] * len(rows),
    )
    for r, (title, windows, residual) in enumerate(rows):
        top, low = 2 * r, 2 * r + 1
        for c in range(n_win):
            ax, ax_t = axes[top, c], axes[low, c]
            if c >= len(windows):
                ax.set_visible(False)
                ax_t.set_visible(False)
                continue
            w = windows[c]
            ax.plot(w.time_s, w.measured, color="black", lw=1.2, label="measured")
            ax.plot(w.time_s, w.simulated, color="tab:red", lw=1.0, label="model")
            fit_text = f"fit {w.fit_percent:.0f} %"
            if c == 0:  # the row's title above its first window
                ax.set_title(f"{title}\n{fit_text}", fontsize=8, loc="left")
            else:
                ax.set_title(f"\n{fit_text}", fontsize=8)
            ax_t.plot(w.time_s, w.torque, color="black", lw=1.0)
            ax_t.plot(w.time_s, w.torque_model, color="tab:red", lw=0.8)
            for a in (ax, ax_t):
                a.grid(alpha=0.3)
                a.tick_params(labelsize=7)
            if c == 0:
                ax.set_ylabel(f"angle [{units['angle']}]\n(free run)", fontsize=8)
                ax_t.set_ylabel(f"torque [{units['torque']}]\n(along the motion)", fontsize=8)
            if r == len(rows) - 1:
                ax_t.set_xlabel("time in window [s]", fontsize=8)
        ax = axes[top, n_win]
        axes[low, n_win].set_visible(False)
        if residual is None:
            ax.set_visible(False)
            continue
        lag_ms = 1e3 * residual.lag_s
        ax.plot(lag_ms, residual.acf, color="tab:blue", lw=1.0)
        ax.axhspan(-residual.band, residual.band, color="tab:blue", alpha=0.15, lw=0)
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title("torque residual autocorrelation\n(99 % band of a white residual)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.set_xlabel("lag [ms]", fontsize=8)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=2, fontsize=8)
    fig.suptitle(
        "Validation: free-run simulation from the measured state (compare) and residual (resid)",
        fontsize=10,
    )
    return fig
