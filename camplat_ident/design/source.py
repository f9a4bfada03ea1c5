"""What an earlier analysis says about the axis to design for: summary.json or bounds.toml.

From summary.json a configuration gives its estimate and recommended bounds, and its longest
segment the batch fit's std, the residual's per-sample std and the encoder's quantum (the
noise the design's prediction takes); km and the sample time are the summary's. bounds.toml
gives the box only: the estimate is its centre, and km must be given.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from camplat_ident.errors import DataError, OptionError
from camplat_ident.model import PARAMETER_NAMES, OffsetModel

Interval = tuple[float, float]


@dataclass(frozen=True)
class SourceAxis:
    """An analysed axis: per parameter the ``estimate``, the recommended ``bounds`` (None:
    withheld) and the batch fit's ``std`` (empty from bounds.toml); ``km_nm_per_a`` and
    ``sample_time_s`` (None where the file has none), the noise, the label and the file."""

    path: str
    label: str
    estimate: dict[str, float]
    bounds: dict[str, Interval | None]
    std: dict[str, float]
    km_nm_per_a: float | None
    sample_time_s: float | None
    residual_std_nm: float | None
    encoder_quantum_rad: float | None

    @property
    def offset_model(self) -> OffsetModel:
        return OffsetModel.HARMONIC if "tau_v" in self.estimate else OffsetModel.COS


def _pick(labels: list[str], label: str | None, path: Path) -> str:
    if label is None:
        if len(labels) != 1:
            msg = (
                f"{path}: {len(labels)} configurations ({', '.join(labels)}); "
                "choose one with --config"
            )
            raise OptionError(msg)
        return labels[0]
    if label not in labels:
        msg = f"{path}: no configuration {label!r}; it has {', '.join(labels) or 'none'}"
        raise OptionError(msg)
    return label


def _interval(value: Any, where: str) -> Interval | None:
    if value is None:
        return None
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise DataError(f"{where}: expected [min, max], got {value!r}") from err
    if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
        raise DataError(f"{where}: expected finite min <= max, got {value!r}")
    return lo, hi


def _from_summary(path: Path, doc: dict[str, Any], label: str | None) -> SourceAxis:
    configs = {str(c.get("label")): c for c in doc.get("configurations", [])}
    name = _pick(list(configs), label, path)
    conf = configs[name]
    segments = [
        s for s in doc.get("segments", []) if s.get("configuration", s.get("label")) == name
    ]
    longest = max(segments, key=lambda s: s.get("n_samples", 0)) if segments else {}
    batch = longest.get("batch") or {}
    estimate = {k: float(v) for k, v in conf.get("estimate", {}).items() if v is not None}
    if not all(k in estimate for k in PARAMETER_NAMES[:4]):
        msg = f"{path}: configuration {name!r} has no estimate of J, d, tau_c and tau_u"
        raise DataError(msg)
    bounds = {
        k: _interval(conf.get("bounds", {}).get(k), f"{path}: {name}.bounds.{k}") for k in estimate
    }
    std = {k: float(v) for k, v in (batch.get("std") or conf.get("std") or {}).items()}
    residual = batch.get("residual_std_per_sample")
    quantum = (longest.get("facts") or {}).get("encoder_quantum")
    km, T = doc.get("km"), doc.get("sample_time_s")
    return SourceAxis(
        str(path),
        name,
        estimate,
        bounds,
        std,
        float(km) if km else None,
        float(T) if T else None,
        float(residual) if residual else None,
        float(quantum) if quantum else None,
    )


def _from_bounds(path: Path, doc: dict[str, Any], label: str | None) -> SourceAxis:
    tables: dict[str, dict[str, Any]] = {}
    for key, value in doc.items():
        if isinstance(value, dict) and "J" in value:
            tables[key] = value
        elif isinstance(value, dict):  # [JOINT.LABEL]
            for sub, inner in value.items():
                if isinstance(inner, dict) and "J" in inner:
                    tables[f"{key}.{sub}"] = inner
    name = _pick(list(tables), label, path)
    table = tables[name]
    bounds = {
        k: _interval(table[k], f"{path}: [{name}] {k}") for k in PARAMETER_NAMES if k in table
    }
    missing = [k for k in ("J", "d", "tau_c") if bounds.get(k) is None]
    if missing:
        msg = (
            f"{path}: [{name}] has no bounds of {', '.join(missing)}; "
            "give them with --J, --d, --tau-c"
        )
        raise DataError(msg)
    estimate = {k: 0.5 * (b[0] + b[1]) for k, b in bounds.items() if b is not None}
    estimate.setdefault("tau_u", 0.0)
    bounds.setdefault("tau_u", None)
    T = table.get("sample_time_s")
    return SourceAxis(
        str(path), name, estimate, bounds, {}, None, float(T) if T else None, None, None
    )


def load_source(path: str | Path, label: str | None = None) -> SourceAxis:
    """The axis of configuration ``label`` (None: the only one) in summary.json or
    bounds.toml; a missing, unreadable or incomplete file is a one-line error."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise DataError(f"{p}: file not found") from err
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{p}: cannot read ({err})") from err
    try:
        if p.suffix.lower() == ".json":
            return _from_summary(p, json.loads(text), label)
        if p.suffix.lower() == ".toml":
            return _from_bounds(p, tomllib.loads(text), label)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as err:
        raise DataError(f"{p}: not valid {p.suffix[1:].upper()} ({err})") from err
    except (AttributeError, TypeError, KeyError) as err:
        raise DataError(f"{p}: not an analyze summary.json or bounds.toml ({err})") from err
    msg = f"{p}: give analyze's summary.json or bounds.toml (--from)"
    raise OptionError(msg)
