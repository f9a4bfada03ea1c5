"""Bounds as a ROS 2 parameter file, the form a controller node loads with --params-file.

Layout (one node; parallel arrays, one entry per configuration, in SI units)::

    camplat_controller:
      ros__parameters:
        labels: ["2c", "4c"]
        J_kgm2_min: [0.00178, 0.00571]
        J_kgm2_max: [0.00233, 0.00641]
        d_nms_per_rad_min: [...]
        d_nms_per_rad_max: [...]
        tau_c_nm_min: [...]
        tau_c_nm_max: [...]
        tau_u_nm_min: [...]
        tau_u_nm_max: [...]
        tau_v_nm_min: [...]   # only when a configuration bounds tau_v (--offset-model harmonic)
        tau_v_nm_max: [...]
        sample_time_s: [0.001, 0.001]
        certified: [true, true]

ROS 2 parameters are scalars or flat arrays, so each configuration is an index into the arrays
(a node picks its configuration by label). Written by ``camplat-ident check-bounds --export``
with the configurations that certify; read by ``simulate --bounds`` like a bounds.toml.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import yaml

from camplat_ident.errors import DataError
from camplat_ident.options import BoundsOptions

FIELDS = ("J_kgm2", "d_nms_per_rad", "tau_c_nm", "tau_u_nm")
HARMONIC_FIELD = "tau_v_nm"  # written when a configuration bounds it, optional when read
DEFAULT_NODE = "camplat_controller"


def ros2_params_text(
    entries: Sequence[tuple[str, BoundsOptions, float, bool]], node: str = DEFAULT_NODE
) -> str:
    """The parameter file of (label, bounds, sample time, certified) entries."""
    params: dict[str, object] = {"labels": [label for label, *_ in entries]}
    default_v = BoundsOptions().tau_v_nm
    harmonic = any(b.tau_v_nm != default_v for _, b, _, _ in entries)
    for name in (*FIELDS, HARMONIC_FIELD) if harmonic else FIELDS:
        params[f"{name}_min"] = [float(getattr(b, name)[0]) for _, b, _, _ in entries]
        params[f"{name}_max"] = [float(getattr(b, name)[1]) for _, b, _, _ in entries]
    params["sample_time_s"] = [float(t) for _, _, t, _ in entries]
    params["certified"] = [bool(c) for *_, c in entries]
    header = (
        "# Certified plant-parameter bounds (camplat-ident check-bounds --export); load with\n"
        f"# ros2 run <package> <node> --ros-args --params-file <this file>. Node: {node}\n"
    )
    body: str = yaml.safe_dump({node: {"ros__parameters": params}}, sort_keys=False)
    return header + body


def read_ros2_params(path: Path) -> tuple[dict[str, BoundsOptions], dict[str, float]]:
    """Per-label bounds and sample times from a parameter file in the layout above (its
    first node)."""
    try:
        doc = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        msg = f"{path}: bounds file not found"
        raise DataError(msg) from err
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        msg = f"{path}: cannot read the parameter file ({err})"
        raise DataError(msg) from err
    try:
        node = next(iter(doc.values()))
        params = node["ros__parameters"]
        labels = [str(v) for v in params["labels"]]
        out = {}
        times = {label: float(t) for label, t in zip(labels, params["sample_time_s"], strict=True)}
        for i, label in enumerate(labels):
            pairs = {
                name: (float(params[f"{name}_min"][i]), float(params[f"{name}_max"][i]))
                for name in (*FIELDS, HARMONIC_FIELD)
                if name in FIELDS or f"{name}_min" in params
            }
            if not all(math.isfinite(v) for pair in pairs.values() for v in pair):
                raise ValueError(f"non-finite bound for {label}")
            out[label] = BoundsOptions(**pairs)  # type: ignore[arg-type]
    except (AttributeError, KeyError, IndexError, TypeError, ValueError, StopIteration) as err:
        msg = (
            f"{path}: not a camplat-ident parameter file (<node>: ros__parameters: labels, "
            f"J_kgm2_min, ...): {err}"
        )
        raise DataError(msg) from err
    return out, times
