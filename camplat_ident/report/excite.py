"""The outputs of ``excite``: the reference to play back, the prediction, a page with figures.

reference.csv (time_s, angle_rad, speed_rad_s at the log's rate) and reference.mcap (the
/camplat/reference topic, sensor_msgs/msg/JointState: position = angle, velocity = speed, as
the simulator logs its reference) are what a controller loads; plant.toml and bounds.toml are
the estimated plant and the box the prediction's controller used, so that ``simulate
--reference`` reproduces the prediction; design.json holds the design and the prediction;
excite.html and the PNGs show them. Every file is written under a temporary name and renamed
at the end: a failed run leaves earlier outputs as they were.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from camplat_ident import __version__
from camplat_ident.design.excite import ExcitationDesign
from camplat_ident.design.source import SourceAxis
from camplat_ident.io import messages as m
from camplat_ident.io.mcap_write import ChannelData, write_mcap
from camplat_ident.report.staging import OutputError, Staged

FIGURES = ("excite_trajectory", "excite_limits", "excite_precision")


def _scales(design: ExcitationDesign) -> np.ndarray:
    """Each parameter's size: |p|, the offsets' max(|tau_u|, |tau_c|)."""
    p = design.plant.p
    return np.array([abs(p[j]) if j < 3 else max(abs(p[j]), abs(p[2])) for j in range(p.size)])


def design_document(
    design: ExcitationDesign, source: SourceAxis | None, command: str, simulate: str
) -> dict[str, Any]:
    """design.json: the limits, the motion, the closed loop's margins, the prediction (and
    the source's achieved std and bounds beside it)."""
    names = design.plant.offset_model.names
    pred = design.prediction
    lim = design.limits
    mo = design.motion

    def finite(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None

    doc: dict[str, Any] = {
        "command": command,
        "tool": f"camplat-ident {__version__}",
        "criterion": design.options.criterion,
        "criterion_value": design.criterion_value,
        "closed_loop_bandwidth_hz": design.bandwidth_hz,
        "limits": {
            "angle_range_rad": [lim.angle_min_rad, lim.angle_max_rad],
            "max_speed_rad_s": lim.max_speed_rad_s,
            "max_current_a": lim.max_current_a,
            "duration_s": lim.duration_s,
            "rate_hz": lim.rate_hz,
            "margin": lim.margin,
        },
        "plant": {
            "estimate": dict(zip(names, map(float, design.plant.p), strict=True)),
            "box": dict(zip(names, map(list, design.plant.bounds()), strict=True)),
            "km": design.plant.km_nm_per_a,
            "offset_model": design.plant.offset_model.name.lower(),
        },
        "noise": {
            "torque_noise_nm": design.noise.torque_noise_nm,
            "encoder_quantum_rad": design.noise.encoder_quantum_rad,
        },
        "motion": {
            "period_s": mo.period_s,
            "repetitions": mo.repetitions,
            "harmonics": mo.harmonics,
            "start_rad": mo.start_rad,
            "speed_cos_rad_s": list(mo.a_rad_s),
            "speed_sin_rad_s": list(mo.b_rad_s),
        },
        "predicted_closed_loop": {
            "angle_rad": [design.peaks.angle_min_rad, design.peaks.angle_max_rad],
            "peak_speed_rad_s": design.peaks.speed_rad_s,
            "peak_current_a": design.peaks.current_a,
            "margin": {
                "angle": design.peaks.angle_margin,
                "speed": design.peaks.speed_margin,
                "current": design.peaks.current_margin,
            },
        },
        "prediction": {
            n: {
                "std": finite(pred.std[j]),
                "bounds": None
                if pred.withheld[j]
                else [
                    float(design.plant.p[j] - pred.below[j]),
                    float(design.plant.p[j] + pred.above[j]),
                ],
                "confounder": pred.confounder[j],
            }
            for j, n in enumerate(names)
        },
        "simulate": simulate,
    }
    if source is not None:
        doc["source"] = {
            "file": source.path,
            "configuration": source.label,
            "std": source.std,
            "bounds": {k: list(v) if v else None for k, v in source.bounds.items()},
        }
    return doc


def reference_csv(design: ExcitationDesign) -> str:
    rows = np.column_stack((design.time_s, design.reference_rad, design.reference_speed))
    lines = ["time_s,angle_rad,speed_rad_s"]
    lines += [f"{t:.6f},{a:.9g},{v:.9g}" for t, a, v in rows]
    return "\n".join(lines) + "\n"


def _toml_pair(lo: float, hi: float) -> str:
    return f"[{lo!r}, {hi!r}]"


def plant_toml(design: ExcitationDesign) -> str:
    names = design.plant.offset_model.names
    lines = [
        "# The estimated plant the experiment was designed for: a simulate --config file.",
        'label = "design"',
        *(f"{n} = {float(v)!r}" for n, v in zip(names, design.plant.p, strict=True)),
        f'offset_model = "{design.plant.offset_model.name.lower()}"',
    ]
    return "\n".join(lines) + "\n"


def bounds_toml(design: ExcitationDesign) -> str:
    names = design.plant.offset_model.names
    lines = [
        "# The box the design took: the predicted controller's projection (simulate --bounds).",
        "[design]",
        *(f"{n} = {_toml_pair(*b)}" for n, b in zip(names, design.plant.bounds(), strict=True)),
        f"sample_time_s = {1.0 / design.limits.rate_hz!r}",
    ]
    return "\n".join(lines) + "\n"


def _reference_channel(design: ExcitationDesign) -> ChannelData:
    stamp = np.round(design.time_s * 1e9).astype(np.int64)
    data = m.encode_reference("ros2", stamp, design.reference_rad, design.reference_speed)
    return ChannelData(
        m.REFERENCE_TOPIC,
        "cdr",
        m.JOINT_STATE.name,
        "ros2msg",
        m.JOINT_STATE.msgdef.encode(),
        stamp,
        stamp,
        data,
    )


def figures(design: ExcitationDesign, source: SourceAxis | None) -> dict[str, bytes]:
    """The trajectory, the closed loop against the limits, the predicted precision."""
    from camplat_ident.report import figures as fig

    plt = fig._pyplot()
    sim, lim = design.simulation, design.limits
    t = sim.time_s
    out: dict[str, bytes] = {}

    f1, ax = plt.subplots(figsize=(8, 3.2), layout="constrained")
    ax.plot(t, np.rad2deg(design.reference_rad[:-1]), lw=0.8, label="reference")
    ax.plot(t, np.rad2deg(sim.true_angle_rad), lw=0.8, label="predicted angle")
    for edge in (lim.angle_min_rad, lim.angle_max_rad):
        ax.axhline(np.rad2deg(edge), color="k", ls="--", lw=0.8)
    ax.set(xlabel="time (s)", ylabel="angle (deg)", title="Designed experiment")
    ax.legend(loc="upper right", fontsize=8)
    out["excite_trajectory"] = fig.encode(f1)
    fig.close(f1)

    f2, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True, layout="constrained")
    km = design.plant.km_nm_per_a
    rows: tuple[tuple[np.ndarray, float, str], ...] = (
        (sim.true_velocity_rad_s, lim.max_speed_rad_s, "speed (rad/s)"),
        (sim.current_a, lim.max_current_a, "current (A)"),
        (sim.current_a * km, lim.max_current_a * km, "torque km I (N m)"),
    )
    for a, (y, limit, label) in zip(axes, rows, strict=True):
        a.plot(t, y, lw=0.6)
        a.axhline(limit, color="r", ls="--", lw=0.8)
        a.axhline(-limit, color="r", ls="--", lw=0.8)
        a.set_ylabel(label)
    axes[0].set_title("Predicted closed loop against the limits")
    axes[-1].set_xlabel("time (s)")
    out["excite_limits"] = fig.encode(f2)
    fig.close(f2)

    names = design.plant.offset_model.names
    scale = _scales(design)
    f3, ax = plt.subplots(figsize=(6, 3.2), layout="constrained")
    x = np.arange(len(names))
    ax.bar(x - 0.2, 100 * design.prediction.std / scale, 0.4, label="designed (predicted)")
    if source is not None and source.std:
        src = np.array([source.std.get(n, np.nan) for n in names]) / scale
        ax.bar(x + 0.2, 100 * src, 0.4, label=f"source ({source.label})")
    ax.set_xticks(x, names)
    ax.set_yscale("log")
    ax.set(ylabel="batch std (% of size)", title="Precision of the batch fit")
    ax.legend(fontsize=8)
    out["excite_precision"] = fig.encode(f3)
    fig.close(f3)
    return out


def _page(doc: dict[str, Any], pngs: dict[str, bytes], source: SourceAxis | None) -> str:
    import base64

    def num(x: Any) -> str:
        return "-" if x is None else f"{x:.4g}"

    rows = []
    for name, entry in doc["prediction"].items():
        b = entry["bounds"]
        src_std = source.std.get(name) if source is not None else None
        src_b = source.bounds.get(name) if source is not None else None
        rows.append(
            f"<tr><td>{name}</td><td>{num(doc['plant']['estimate'][name])}</td>"
            f"<td>{num(entry['std'])}</td>"
            f"<td>{'withheld' if b is None else f'[{b[0]:.4g}, {b[1]:.4g}]'}</td>"
            f"<td>{num(src_std)}</td>"
            f"<td>{'-' if not src_b else f'[{src_b[0]:.4g}, {src_b[1]:.4g}]'}</td></tr>"
        )
    lim, cl = doc["limits"], doc["predicted_closed_loop"]
    imgs = "".join(
        f'<p><img alt="{k}" src="data:image/png;base64,{base64.b64encode(v).decode()}"></p>'
        for k, v in pngs.items()
    )
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>camplat-ident excite</title>
<style>body{{font-family:sans-serif;max-width:60em;margin:2em auto}}
td,th{{padding:2px 8px;text-align:right}}table{{border-collapse:collapse}}
tr:nth-child(even){{background:#f4f4f4}}</style></head><body>
<h1>Designed experiment</h1>
<p><code>{html.escape(doc["command"])}</code></p>
<p>{doc["motion"]["repetitions"]} periods of {doc["motion"]["period_s"]:.4g} s,
{doc["motion"]["harmonics"]} harmonics (closed-loop bandwidth
{doc["closed_loop_bandwidth_hz"]:.3g} Hz), criterion {doc["criterion"]}; starts and ends at
rest at {doc["motion"]["start_rad"]:.5g} rad.</p>
<h2>Limits and the predicted closed loop</h2>
<table><tr><th></th><th>limit</th><th>predicted</th><th>margin</th></tr>
<tr><td>angle (rad)</td><td>[{lim["angle_range_rad"][0]:.4g}, {lim["angle_range_rad"][1]:.4g}]</td>
<td>[{cl["angle_rad"][0]:.4g}, {cl["angle_rad"][1]:.4g}]</td>
<td>{100 * cl["margin"]["angle"]:.1f} %</td></tr>
<tr><td>speed (rad/s)</td><td>{lim["max_speed_rad_s"]:.4g}</td><td>{cl["peak_speed_rad_s"]:.4g}</td>
<td>{100 * cl["margin"]["speed"]:.1f} %</td></tr>
<tr><td>current (A)</td><td>{lim["max_current_a"]:.4g}</td><td>{cl["peak_current_a"]:.4g}</td>
<td>{100 * cl["margin"]["current"]:.1f} %</td></tr></table>
<h2>Predicted precision</h2>
<table><tr><th>parameter</th><th>design's estimate</th><th>predicted std</th>
<th>predicted bounds</th><th>source std</th><th>source bounds</th></tr>
{"".join(rows)}</table>
<p>Run it in the simulator: <code>{html.escape(doc["simulate"])}</code></p>
{imgs}
<p>camplat-ident {__version__}</p></body></html>
"""


def write_excite(
    design: ExcitationDesign,
    out_dir: str | Path,
    *,
    source: SourceAxis | None = None,
    command: str = "",
    simulate: str = "",
) -> list[Path]:
    """Write the outputs (module docstring) into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    staged = Staged(out)
    put = staged.put
    try:
        doc = design_document(design, source, command, simulate)
        put("design.json", (json.dumps(doc, indent=2) + "\n").encode())
        put("reference.csv", reference_csv(design).encode())
        put("plant.toml", plant_toml(design).encode())
        put("bounds.toml", bounds_toml(design).encode())
        write_mcap(
            staged.path("reference.mcap"),
            [_reference_channel(design)],
            metadata={"camplat_ident.excite": {"design.json": json.dumps(doc)}},
            library=f"camplat-ident {__version__}",
        )
        pngs = figures(design, source)
        for stem, data in pngs.items():
            put(f"{stem}.png", data)
        put("excite.html", _page(doc, pngs, source).encode())
        return staged.commit()
    except OSError as err:
        msg = f"{out}: writing the outputs failed ({err.strerror}); previous outputs are untouched"
        raise OutputError(msg) from err
    finally:
        staged.discard()
