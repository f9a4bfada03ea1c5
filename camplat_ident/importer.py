"""``camplat-ident import``: CSV, Parquet and MATLAB .mat tables into an MCAP log.

The log has the project's layout (/camplat/joint_states with position = angle and effort =
current, optional /camplat/reference), so ``analyze`` finds the signals without selectors, and
a ``camplat_ident`` metadata record with km, the units, the labels and the source file.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from camplat_ident import __version__
from camplat_ident.errors import CamplatError, OptionError
from camplat_ident.io import messages as m
from camplat_ident.io.mcap_write import ChannelData, write_mcap

ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0, "m": 1.0, "mm": 1e-3}
CURRENT_UNITS = {"A": 1.0, "mA": 1e-3, "V": 1.0}
FloatArray = NDArray[np.float64]


class TableError(CamplatError):
    """A table cannot be imported as given."""


@dataclass(frozen=True)
class ImportOptions:
    """What to take from the table and how to read it."""

    angle: str
    current: str
    reference: str | None = None
    time: str | None = None
    rate_hz: float | None = None
    angle_unit: str = "rad"
    current_unit: str = "A"
    time_unit_s: float = 1.0
    km: str | None = None
    label: str | None = None
    encoding: str = "ros2"


TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
PLAUSIBLE_RATE_HZ = (10.0, 100_000.0)  # sample rates of a motor axis's logs


def time_unit_seconds(text: str) -> float:
    """``--time-unit``: s, ms, us, ns, or a number of seconds per unit."""
    if text in TIME_UNITS:
        return TIME_UNITS[text]
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        msg = f"--time-unit {text!r}: use s, ms, us, ns or seconds per unit (e.g. 0.001)"
        raise OptionError(msg)
    return value


def rate_warning(time_s: FloatArray, what: str, unit_s: float) -> str | None:
    """A warning when the median interval of ``time_s`` (s; read with ``unit_s`` seconds per
    unit) implies an implausible rate, naming the unit that would give a plausible one."""
    dt = np.diff(time_s[np.isfinite(time_s)])
    dt = dt[dt > 0]
    if dt.size == 0:
        return None
    rate = 1.0 / float(np.median(dt))
    lo, hi = PLAUSIBLE_RATE_HZ
    if lo <= rate <= hi:
        return None
    better = [u for u, scale in TIME_UNITS.items() if lo <= rate * unit_s / scale <= hi]
    hint = f"; is it in {better[0]}? give --time-unit {better[0]}" if better else ""
    return f"{what} implies a sample rate of {rate:.4g} Hz, outside {lo:g}-{hi:g} Hz{hint}"


def read_table(path: Path) -> dict[str, FloatArray | float]:
    """Columns (1-D float arrays) and scalars of a CSV, Parquet or .mat file."""
    if not path.exists():
        msg = f"{path}: no such file"
        raise TableError(msg)
    suffix = path.suffix.lower()
    try:
        if suffix == ".mat":
            from scipy.io import loadmat

            raw = loadmat(path)
            out: dict[str, FloatArray | float] = {}
            for key, value in raw.items():
                if key.startswith("__"):
                    continue
                arr = np.asarray(value)
                if arr.dtype.kind not in "fiub":
                    continue
                arr = arr.astype(np.float64).ravel()
                out[key] = float(arr[0]) if arr.size == 1 else arr
            return out
        import pandas as pd

        if suffix in (".parquet", ".pq"):
            try:
                df = pd.read_parquet(path)
            except ImportError as err:
                msg = f"{path}: reading Parquet needs pyarrow (pip install pyarrow)"
                raise TableError(msg) from err
        elif suffix in (".csv", ".txt", ".tsv"):
            df = pd.read_csv(path, sep=None, engine="python")
        else:
            msg = f"{path}: unknown table format {suffix!r}; use .csv, .parquet or .mat"
            raise TableError(msg)
    except TableError:
        raise
    except Exception as err:
        msg = f"{path}: cannot read the table ({err})"
        raise TableError(msg) from err
    return {
        str(c): pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=np.float64) for c in df.columns
    }


def _column(table: dict[str, FloatArray | float], name: str, path: Path, what: str) -> FloatArray:
    value = table.get(name)
    if value is None or isinstance(value, float):
        columns = ", ".join(k for k, v in table.items() if not isinstance(v, float)) or "none"
        msg = f"{path}: no column {name!r} for the {what}; columns: {columns}"
        raise TableError(msg)
    return value


def import_table(source: str | Path, out: str | Path, options: ImportOptions) -> dict[str, object]:
    """Convert a table into an MCAP log; returns the metadata written."""
    path = Path(source)
    if options.angle_unit not in ANGLE_UNITS:
        msg = f"--angle-unit {options.angle_unit!r}: use one of {', '.join(ANGLE_UNITS)}"
        raise TableError(msg)
    if options.current_unit not in CURRENT_UNITS:
        msg = f"--current-unit {options.current_unit!r}: use one of {', '.join(CURRENT_UNITS)}"
        raise TableError(msg)
    table = read_table(path)
    angle = _column(table, options.angle, path, "angle") * ANGLE_UNITS[options.angle_unit]
    current = _column(table, options.current, path, "current") * CURRENT_UNITS[options.current_unit]
    if angle.size != current.size:
        msg = f"{path}: angle and current columns differ in length ({angle.size}, {current.size})"
        raise TableError(msg)
    if options.time is not None:
        time_s = _column(table, options.time, path, "time") * options.time_unit_s
        if time_s.size != angle.size:
            msg = f"{path}: the time column has {time_s.size} rows, the angle {angle.size}"
            raise TableError(msg)
    elif options.rate_hz is not None and options.rate_hz > 0:
        time_s = np.arange(angle.size) / options.rate_hz
    else:
        msg = f"{path}: give the time column (--time NAME) or the sample rate (--rate HZ)"
        raise TableError(msg)
    keep = np.isfinite(time_s)
    km: float | None = None
    if options.km is not None:
        try:
            km = float(options.km)
        except ValueError:
            scalar = table.get(options.km)
            if not isinstance(scalar, float):
                msg = f"{path}: --km {options.km!r} is neither a number nor a scalar variable"
                raise TableError(msg) from None
            km = scalar
        if not (math.isfinite(km) and km > 0):
            msg = f"{path}: km must be > 0, got {km!r}"
            raise TableError(msg)
    stamp = np.round(time_s[keep] * 1e9).astype(np.int64)
    channels = [
        ChannelData(
            m.JOINT_STATES_TOPIC,
            *_encoding(options.encoding, m.JOINT_STATE),
            stamp,
            stamp,
            m.encode_joint_states(options.encoding, stamp, angle[keep], current[keep]),
        ),
    ]
    if options.reference:
        ref = _column(table, options.reference, path, "reference") * ANGLE_UNITS[options.angle_unit]
        rate = np.gradient(ref[keep], time_s[keep]) if keep.sum() > 1 else np.zeros(keep.sum())
        channels.append(
            ChannelData(
                m.REFERENCE_TOPIC,
                *_encoding(options.encoding, m.JOINT_STATE),
                stamp,
                stamp,
                m.encode_reference(options.encoding, stamp, ref[keep], rate),
            )
        )
    label = options.label or path.stem
    t0, t1 = float(time_s[keep][0]), float(time_s[keep][-1])
    warning = (
        rate_warning(time_s, f"the time column {options.time!r}", options.time_unit_s)
        if options.time
        else None
    )
    meta: dict[str, object] = {
        "source": path.name,
        "angle": f"{options.angle} [{options.angle_unit}]",
        "current": f"{options.current} [{options.current_unit}]",
        "segments": [{"label": label, "t_start_s": t0, "t_end_s": t1}],
    }
    if km is not None:
        meta["km"] = km
    write_mcap(
        out,
        channels,
        metadata={
            "camplat_ident": {
                k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()
            }
        },
        profile="ros2" if options.encoding == "ros2" else "",
        library=f"camplat-ident {__version__}",
    )
    if warning:
        meta["warnings"] = [warning]  # for the caller; not written into the log
    return meta


def _encoding(encoding: str, mtype: m.MessageType) -> tuple[str, str, str, bytes]:
    if encoding == "ros2":
        return "cdr", mtype.name, "ros2msg", mtype.msgdef.encode()
    return "json", mtype.name, "jsonschema", json.dumps(m.JSON_SCHEMAS[mtype.name]).encode()
