"""Fleet history: the identified parameters of every analysis, kept in one DuckDB file.

Each ``camplat-ident analyze`` run can append its results to a history file, one row per
segment and per configuration of its ``summary.json``. Over weeks of logs the history shows
whether an axis drifts: rising viscous friction ``d`` or Coulomb friction ``tau_c`` that leaves
the certified bounds of the first analysis points to bearing wear or a loose camera.

Units (the same as in ``summary.json``):

* ``J``: inertia in kg m²;
* ``d``: viscous friction in N m s/rad;
* ``tau_c``: Coulomb friction torque in N m;
* ``tau_u``: offset (unbalance) torque in N m;
* ``tau_v``: the sin(phi) unbalance torque of ``--offset-model harmonic`` in N m (NULL for the
  other models);
* ``*_std``: one standard deviation, in the unit of the parameter;
* ``*_lo``, ``*_hi``: the certified bounds, in the unit of the parameter, NULL where the
  analysis withheld them;
* ``t_start_s``, ``t_end_s``: seconds from the start of the log;
* ``log_start``: the log's first stamp, UTC (nanosecond resolution);
* ``analysed_at``: when the analysis ran, UTC;
* ``relative_torque_error``: dimensionless (RMS torque error over RMS torque).

The file holds two tables: ``schema_info(version INTEGER)`` with one row, and ``estimates``
(see :data:`COLUMNS`). The schema is versioned: a file with a newer or an unknown schema, or a
file that is not a DuckDB database, is refused with :class:`HistoryError` and never modified.
A file of schema 1 (before tau_v) is read as if its tau_v columns were NULL, and the first
append to it adds them (schema 2, in the append's transaction).
All rows of one :func:`append` are written in one transaction, so a failure leaves the file as
it was.

duckdb, pandas and matplotlib are imported when first used, so importing this module is light.
"""

from __future__ import annotations

import json
import math
import os
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import astuple, dataclass, field, fields
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import TYPE_CHECKING, Any

from camplat_ident.errors import CamplatError

if TYPE_CHECKING:
    import duckdb
    import pandas as pd
    from matplotlib.figure import Figure

__all__ = [
    "COLUMNS",
    "PARAMETERS",
    "SCHEMA_VERSION",
    "UNITS",
    "HistoryError",
    "HistoryRow",
    "append",
    "export_parquet",
    "plot_history",
    "read",
    "rows_from_summary",
    "wear_warnings",
]

SCHEMA_VERSION = 2
"""The version of the history schema this module writes and reads (2: with tau_v's columns;
files of version 1 are read, and migrated by an append)."""

PARAMETERS = ("J", "d", "tau_c", "tau_u")
"""The identified parameters, in the order of the paper."""

HARMONIC = "tau_v"
"""The harmonic offset model's fifth parameter (its columns come last, schema 2)."""

UNITS = {"J": "kg m²", "d": "N m s/rad", "tau_c": "N m", "tau_u": "N m", "tau_v": "N m"}
"""The unit of each parameter (and of its std and bounds)."""

FRICTION = ("d", "tau_c")
"""The parameters whose drift :func:`wear_warnings` reports."""

KINDS = ("segment", "configuration")

# (name, DuckDB type, constraint, comment) of each column of ``estimates``, in table order.
_COLUMN_SPEC: tuple[tuple[str, str, str, str], ...] = (
    ("id", "BIGINT", "PRIMARY KEY DEFAULT nextval('estimates_id_seq')", "insertion order"),
    ("analysis_id", "VARCHAR", "NOT NULL", "one value per append (one analysis)"),
    ("kind", "VARCHAR", "NOT NULL CHECK (kind IN ('segment', 'configuration'))", ""),
    ("log", "VARCHAR", "NOT NULL", "log path as given to analyze"),
    ("log_start", "TIMESTAMP_NS", "", "first stamp of the log, UTC"),
    ("joint", "VARCHAR", "NOT NULL", ""),
    ("label", "VARCHAR", "NOT NULL", ""),
    ("t_start_s", "DOUBLE", "", "s from the start of the log"),
    ("t_end_s", "DOUBLE", "", "s from the start of the log"),
    ("n_samples", "BIGINT", "", ""),
    *((p, "DOUBLE", "", UNITS[p]) for p in PARAMETERS),
    *((f"{p}_std", "DOUBLE", "", f"one std, {UNITS[p]}") for p in PARAMETERS),
    *(
        (f"{p}_{side}", "DOUBLE", "", f"certified bound, {UNITS[p]}; NULL if withheld")
        for p in PARAMETERS
        for side in ("lo", "hi")
    ),
    ("relative_torque_error", "DOUBLE", "", "dimensionless"),
    ("certified", "BOOLEAN", "", "NULL if no certificate"),
    ("n_warnings", "INTEGER", "NOT NULL", ""),
    ("members", "VARCHAR", "", "JSON list of {log, t_start_s, t_end_s}; configurations only"),
    ("tool_version", "VARCHAR", "NOT NULL", "camplat-ident version"),
    ("analysed_at", "TIMESTAMP", "NOT NULL", "UTC"),
)
# schema 2: tau_v of the harmonic offset model, last (ALTER TABLE ADD COLUMN appends)
_HARMONIC_SPEC: tuple[tuple[str, str, str, str], ...] = (
    (HARMONIC, "DOUBLE", "", "N m; --offset-model harmonic only, else NULL"),
    (f"{HARMONIC}_std", "DOUBLE", "", "one std, N m"),
    (f"{HARMONIC}_lo", "DOUBLE", "", "certified bound, N m; NULL if withheld"),
    (f"{HARMONIC}_hi", "DOUBLE", "", "certified bound, N m; NULL if withheld"),
)
_V1_COLUMNS = {name: sql_type for name, sql_type, _, _ in _COLUMN_SPEC}
_COLUMN_SPEC = (*_COLUMN_SPEC, *_HARMONIC_SPEC)

COLUMNS: dict[str, str] = {name: sql_type for name, sql_type, _, _ in _COLUMN_SPEC}
"""The columns of the ``estimates`` table and their DuckDB types, in table order."""

_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)

_ORDER = "log_start ASC NULLS LAST, t_start_s ASC NULLS LAST, id ASC"


class HistoryError(CamplatError, ValueError):
    """A history file or a summary cannot be used: the message says what, where and what to do.

    Raised for a file that is not a DuckDB database, a file with a newer or unknown history
    schema, a summary that lacks a required field, and an append that failed (and was rolled
    back).
    """


@dataclass(frozen=True, slots=True)
class HistoryRow:
    """One row of the ``estimates`` table: a segment or a configuration of one analysis.

    Parameters are in kg m² (J), N m s/rad (d) and N m (tau_c, tau_u); their std and bounds in
    the same units; ``t_start_s``/``t_end_s`` in s from the start of the log; ``log_start_ns``
    in ns since the Unix epoch (UTC) or None when unknown; ``analysed_at`` a UTC datetime.
    ``members`` is the JSON text of a configuration's members, None for a segment.
    """

    kind: str
    log: str
    log_start_ns: int | None
    joint: str
    label: str
    t_start_s: float | None
    t_end_s: float | None
    n_samples: int | None
    J: float | None
    d: float | None
    tau_c: float | None
    tau_u: float | None
    J_std: float | None
    d_std: float | None
    tau_c_std: float | None
    tau_u_std: float | None
    J_lo: float | None
    J_hi: float | None
    d_lo: float | None
    d_hi: float | None
    tau_c_lo: float | None
    tau_c_hi: float | None
    tau_u_lo: float | None
    tau_u_hi: float | None
    relative_torque_error: float | None
    certified: bool | None
    n_warnings: int
    members: str | None
    tool_version: str
    analysed_at: datetime = field(default_factory=lambda: datetime.now(UTC))
    tau_v: float | None = None
    tau_v_std: float | None = None
    tau_v_lo: float | None = None
    tau_v_hi: float | None = None

    @property
    def log_start(self) -> datetime | None:
        """The log's first stamp as a UTC datetime (to the microsecond), None when unknown."""
        if self.log_start_ns is None:
            return None
        return _EPOCH + timedelta(microseconds=self.log_start_ns // 1000)


# The row fields map one to one onto the table's columns after id and analysis_id, with
# log_start_ns stored as the TIMESTAMP_NS column log_start.
_ROW_FIELDS = tuple(f.name for f in fields(HistoryRow))
_INSERT_COLUMNS = tuple("log_start" if f == "log_start_ns" else f for f in _ROW_FIELDS)
assert tuple(COLUMNS)[2:] == _INSERT_COLUMNS, "HistoryRow and COLUMNS disagree"


# --------------------------------------------------------------------------- summary -> rows


def _where(context: str, key: str) -> str:
    return f"{context}.{key}" if context else key


def _number(value: object, where: str) -> float | None:
    """A finite float, or None for null/NaN; a HistoryError for anything but a number."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        msg = (
            f"summary field {where} is {value!r}, not a number; pass the summary.json written "
            "by camplat-ident analyze"
        )
        raise HistoryError(msg)
    result = float(value)
    return result if math.isfinite(result) else None


def _mapping(value: object, where: str, *, required: bool) -> Mapping[str, Any] | None:
    if value is None and not required:
        return None
    if not isinstance(value, Mapping):
        msg = (
            f"summary field {where} is {value!r}, not an object; pass the summary.json written "
            "by camplat-ident analyze"
        )
        raise HistoryError(msg)
    return value


def _required(item: Mapping[str, Any], key: str, where: str) -> Any:
    if item.get(key) is None:
        msg = (
            f"summary {where} has no {key!r}; pass the summary.json written by "
            "camplat-ident analyze"
        )
        raise HistoryError(msg)
    return item[key]


def _bound_pair(value: object, where: str) -> tuple[float | None, float | None]:
    if value is None:
        return None, None
    if not isinstance(value, Sequence) or isinstance(value, str) or len(value) != 2:
        msg = (
            f"summary field {where} is {value!r}, not [lo, hi] or null; pass the summary.json "
            "written by camplat-ident analyze"
        )
        raise HistoryError(msg)
    lo, hi = _number(value[0], f"{where}[0]"), _number(value[1], f"{where}[1]")
    if lo is None or hi is None:
        return None, None
    return lo, hi


def _row(
    item: Mapping[str, Any],
    where: str,
    *,
    kind: str,
    log: str,
    t_start_s: float | None,
    t_end_s: float | None,
    members: str | None,
    tool_version: str,
    log_start_ns: Mapping[str, int],
    joint: str,
    analysed_at: datetime,
) -> HistoryRow:
    estimate = _mapping(_required(item, "estimate", where), f"{where}.estimate", required=True)
    std = _mapping(item.get("std"), f"{where}.std", required=False) or {}
    bounds = _mapping(item.get("bounds"), f"{where}.bounds", required=False) or {}
    fit = _mapping(item.get("fit"), f"{where}.fit", required=False) or {}
    certificate = _mapping(item.get("certificate"), f"{where}.certificate", required=False) or {}
    warnings = item.get("warnings") or []
    if not isinstance(warnings, list):
        msg = f"summary field {where}.warnings is {warnings!r}, not a list; pass the summary.json"
        raise HistoryError(msg)
    assert estimate is not None
    certified = certificate.get("certified")
    if certified is not None and not isinstance(certified, bool):
        msg = f"summary field {where}.certificate.certified is {certified!r}, not true/false"
        raise HistoryError(msg)
    n_samples = item.get("n_samples")
    if n_samples is not None and (isinstance(n_samples, bool) or not isinstance(n_samples, int)):
        msg = f"summary field {where}.n_samples is {n_samples!r}, not an integer"
        raise HistoryError(msg)
    values: dict[str, Any] = {}
    for p in (*PARAMETERS, HARMONIC) if HARMONIC in estimate else PARAMETERS:
        values[p] = _number(estimate.get(p), f"{where}.estimate.{p}")
        values[f"{p}_std"] = _number(std.get(p), f"{where}.std.{p}")
        values[f"{p}_lo"], values[f"{p}_hi"] = _bound_pair(bounds.get(p), f"{where}.bounds.{p}")
    item_joint = item.get("joint")
    start = log_start_ns.get(log)
    return HistoryRow(
        kind=kind,
        log=log,
        log_start_ns=None if start is None else int(start),
        joint=str(item_joint) if item_joint is not None else joint,
        label=str(_required(item, "label", where)),
        t_start_s=t_start_s,
        t_end_s=t_end_s,
        n_samples=n_samples,
        relative_torque_error=_number(
            fit.get("relative_torque_error"), f"{where}.fit.relative_torque_error"
        ),
        certified=certified,
        n_warnings=len(warnings),
        members=members,
        tool_version=tool_version,
        analysed_at=analysed_at,
        **values,
    )


def rows_from_summary(
    summary: Mapping[str, Any],
    *,
    tool_version: str,
    log_start_ns: Mapping[str, int] | None = None,
    joint: str = "",
    analysed_at: datetime | None = None,
) -> list[HistoryRow]:
    """The history rows of one analysis: its configurations first, then its segments.

    ``summary`` is the content of ``summary.json`` (``camplat-ident analyze``): each entry of
    ``segments[]`` gives one row of kind ``"segment"``; each entry of ``configurations[]`` (when
    present) one row of kind ``"configuration"``, whose ``log``, ``t_start_s`` and ``t_end_s`` are
    those of its first member and whose ``members`` column keeps all members as JSON.

    ``log_start_ns`` maps a log path, as written in the summary, to the log's first stamp in ns
    since the Unix epoch (UTC); logs it does not name get a NULL start. ``joint`` is used for
    entries without their own ``joint`` field. ``analysed_at`` defaults to now (UTC); a naive
    datetime is taken as UTC.

    Units are those of the summary: J in kg m², d in N m s/rad, tau_c and tau_u in N m, times
    in s. Null or non-finite numbers become None (NULL). A summary that lacks a required field
    (``segments``, a label, a log, an estimate) raises :class:`HistoryError`.
    """
    if not isinstance(summary, Mapping):
        msg = f"summary is {type(summary).__name__}, not an object; pass the parsed summary.json"
        raise HistoryError(msg)
    starts: Mapping[str, int] = log_start_ns or {}
    when = analysed_at if analysed_at is not None else datetime.now(UTC)
    when = when.replace(tzinfo=UTC) if when.tzinfo is None else when.astimezone(UTC)
    common: dict[str, Any] = {
        "tool_version": tool_version,
        "log_start_ns": starts,
        "joint": joint,
        "analysed_at": when,
    }
    rows: list[HistoryRow] = []
    configurations = summary.get("configurations") or []
    if not isinstance(configurations, list):
        msg = "summary field configurations is not a list; pass the summary.json of analyze"
        raise HistoryError(msg)
    for i, raw in enumerate(configurations):
        where = f"configurations[{i}]"
        item = _mapping(raw, where, required=True)
        assert item is not None
        members_raw = _required(item, "members", where)
        if not isinstance(members_raw, list) or not members_raw:
            msg = f"summary field {where}.members is {members_raw!r}, not a non-empty list"
            raise HistoryError(msg)
        members: list[dict[str, Any]] = []
        for k, member_raw in enumerate(members_raw):
            mwhere = f"{where}.members[{k}]"
            member = _mapping(member_raw, mwhere, required=True)
            assert member is not None
            members.append(
                {
                    "log": str(_required(member, "log", mwhere)),
                    "t_start_s": _number(member.get("t_start_s"), f"{mwhere}.t_start_s"),
                    "t_end_s": _number(member.get("t_end_s"), f"{mwhere}.t_end_s"),
                }
            )
        first = members[0]
        rows.append(
            _row(
                item,
                where,
                kind="configuration",
                log=first["log"],
                t_start_s=first["t_start_s"],
                t_end_s=first["t_end_s"],
                members=json.dumps(members),
                **common,
            )
        )
    segments = summary.get("segments")
    if not isinstance(segments, list):
        msg = "summary has no segments list; pass the summary.json written by camplat-ident analyze"
        raise HistoryError(msg)
    for i, raw in enumerate(segments):
        where = f"segments[{i}]"
        item = _mapping(raw, where, required=True)
        assert item is not None
        rows.append(
            _row(
                item,
                where,
                kind="segment",
                log=str(_required(item, "log", where)),
                t_start_s=_number(item.get("t_start_s"), f"{where}.t_start_s"),
                t_end_s=_number(item.get("t_end_s"), f"{where}.t_end_s"),
                members=None,
                **common,
            )
        )
    return rows


# --------------------------------------------------------------------------- the database


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def _ddl(*, temporary: bool) -> list[str]:
    """The statements that create the schema (as TEMP tables for reading an empty file)."""
    temp = "TEMP " if temporary else ""
    columns = []
    for name, sql_type, constraint, _ in _COLUMN_SPEC:
        if temporary:
            constraint = "NOT NULL" if "NOT NULL" in constraint else ""
        columns.append(f'"{name}" {sql_type} {constraint}'.rstrip())
    statements = [f"CREATE {temp}TABLE schema_info (version INTEGER NOT NULL)"]
    if not temporary:
        statements.append("CREATE SEQUENCE estimates_id_seq START 1")
    statements.append(f"CREATE {temp}TABLE estimates (" + ", ".join(columns) + ")")
    statements.append(f"INSERT INTO schema_info VALUES ({SCHEMA_VERSION})")
    if not temporary:
        for name, _, _, comment in _COLUMN_SPEC:
            if comment:
                quoted = comment.replace("'", "''")
                statements.append(f"COMMENT ON COLUMN estimates.\"{name}\" IS '{quoted}'")
    return statements


_DUCKDB_MAGIC = b"DUCK"


def _check_file(path: Path) -> None:
    """Refuse an existing file that does not start with a DuckDB header."""
    if not path.exists():
        if not path.parent.is_dir():
            msg = (
                f"{path}: the directory {path.parent} does not exist; create it or pass a "
                "history path in an existing directory"
            )
            raise HistoryError(msg)
        return
    if not path.is_file():
        msg = f"{path}: not a file; pass the path of a .duckdb history file"
        raise HistoryError(msg)
    with path.open("rb") as f:
        head = f.read(12)
    if head[8:12] != _DUCKDB_MAGIC:
        msg = (
            f"{path}: not a DuckDB database; pass a history file written by camplat-ident "
            "(analyze --history) or a path that does not exist yet"
        )
        raise HistoryError(msg)


def _connect(path: Path, *, read_only: bool) -> duckdb.DuckDBPyConnection:
    import duckdb

    _check_file(path)
    try:
        return duckdb.connect(str(path), read_only=read_only)
    except duckdb.Error as exc:
        msg = (
            f"{path}: cannot open the history ({_one_line(str(exc))}); check the file is a "
            "DuckDB history and not open for writing in another process"
        )
        raise HistoryError(msg) from exc


def _has_schema(con: duckdb.DuckDBPyConnection, path: Path) -> bool:
    """True for a history of this schema version, False for a database without tables.

    A file of schema 1 is brought to this version: with a writable connection by adding
    tau_v's columns (in the caller's transaction), read-only by a TEMP view of its table with
    them NULL. Raises HistoryError for a newer or an unknown schema (or tables of something
    else).
    """
    tables = {
        str(name)
        for (name,) in con.execute(
            "SELECT table_name FROM duckdb_tables() "
            "WHERE database_name = current_database() AND schema_name = 'main'"
        ).fetchall()
    }
    if not tables:
        return False
    what_to_do = "pass a history file written by camplat-ident, or a path that does not exist yet"
    if "schema_info" not in tables:
        msg = (
            f"{path}: unknown schema (a DuckDB database without a schema_info table, tables: "
            f"{', '.join(sorted(tables))}); {what_to_do}"
        )
        raise HistoryError(msg)
    try:
        versions = con.execute("SELECT version FROM main.schema_info").fetchall()
    except Exception as exc:  # duckdb.Error; a schema_info table without a version column
        msg = f"{path}: unknown schema (schema_info has no version column); {what_to_do}"
        raise HistoryError(msg) from exc
    if len(versions) != 1 or not isinstance(versions[0][0], int):
        msg = (
            f"{path}: unknown schema (schema_info holds {versions!r}, not one version); "
            f"{what_to_do}"
        )
        raise HistoryError(msg)
    version = versions[0][0]
    if version > SCHEMA_VERSION:
        msg = (
            f"{path}: history schema version {version} is newer than this camplat-ident reads "
            f"({SCHEMA_VERSION}); upgrade camplat-ident or use another history file"
        )
        raise HistoryError(msg)
    if version not in (1, SCHEMA_VERSION):
        msg = (
            f"{path}: unknown history schema version {version} (this camplat-ident reads "
            f"1 and {SCHEMA_VERSION}); {what_to_do}"
        )
        raise HistoryError(msg)
    found = con.execute(
        "SELECT column_name, data_type FROM duckdb_columns() "
        "WHERE database_name = current_database() AND schema_name = 'main' "
        "AND table_name = 'estimates' ORDER BY column_index"
    ).fetchall()
    expected = _V1_COLUMNS if version == 1 else COLUMNS
    if [(str(n), str(t)) for n, t in found] != list(expected.items()):
        msg = (
            f"{path}: unknown schema (schema version {version} but the estimates table has "
            f"other columns); {what_to_do}"
        )
        raise HistoryError(msg)
    if version == 1:
        _upgrade_v1(con)
    return True


def _upgrade_v1(con: duckdb.DuckDBPyConnection) -> None:
    """Schema 1 -> 2: tau_v's columns, added to the file (a writable connection) or, on a
    read-only one, to a TEMP view that shadows the file's table."""
    import duckdb

    try:
        for name, sql_type, _, comment in _HARMONIC_SPEC:
            con.execute(f'ALTER TABLE main.estimates ADD COLUMN "{name}" {sql_type}')
            con.execute(f"COMMENT ON COLUMN main.estimates.\"{name}\" IS '{comment}'")
        con.execute(f"UPDATE main.schema_info SET version = {SCHEMA_VERSION}")
    except duckdb.Error:  # read-only
        (db,) = con.execute("SELECT current_database()").fetchone() or ("",)
        quoted = str(db).replace('"', '""')
        extra = ", ".join(f'NULL::{t} AS "{n}"' for n, t, _, _ in _HARMONIC_SPEC)
        con.execute(
            f'CREATE TEMP VIEW estimates AS SELECT *, {extra} FROM "{quoted}".main.estimates'
        )


def _utc_naive(when: datetime) -> datetime:
    """A datetime as naive UTC (the TIMESTAMP columns hold UTC)."""
    return when if when.tzinfo is None else when.astimezone(UTC).replace(tzinfo=None)


def _parameters(row: HistoryRow, analysis_id: str) -> list[Any]:
    values = list(astuple(row))
    at = _ROW_FIELDS.index("analysed_at")
    if isinstance(values[at], datetime):
        values[at] = _utc_naive(values[at])
    return [analysis_id, *values]


_INSERT = (
    "INSERT INTO estimates ("
    + ", ".join(f'"{c}"' for c in ("analysis_id", *_INSERT_COLUMNS))
    + ") VALUES (?, "
    + ", ".join("make_timestamp_ns(?)" if c == "log_start" else "?" for c in _INSERT_COLUMNS)
    + ")"
)


def append(db_path: str | os.PathLike[str], rows: Iterable[HistoryRow]) -> int:
    """Append the rows of one analysis to the history at ``db_path``; return how many.

    Creates the file and its schema on first use. All rows are written in one transaction
    (with the schema, for a new file): on any failure nothing is written, no file appears, and
    :class:`HistoryError` says why. A file that is not a DuckDB database, or holds a newer or
    unknown schema, is refused unchanged. The rows share one ``analysis_id`` (a UUID). Units
    as in :class:`HistoryRow`.

    A new history is written under a temporary name and linked into place only if no file of
    that name exists by then (another process may create it first; the rows then go into
    that one): a failure removes only the file this call made, never another's history.
    """
    path = Path(db_path)
    batch = list(rows)
    analysis_id = uuid.uuid4().hex
    _check_file(path)  # the directory exists; an existing file is a DuckDB database
    if not path.exists() and _create(path, batch, analysis_id):
        return len(batch)
    con = _connect(path, read_only=False)
    try:
        _write(con, path, batch, analysis_id)
    finally:
        con.close()
    return len(batch)


def _create(path: Path, batch: list[HistoryRow], analysis_id: str) -> bool:
    """A new history at ``path`` holding ``batch``; False (nothing written) where a file of
    that name appeared meanwhile. The database is complete under its temporary name before
    the link, which, unlike a rename, fails on an existing file instead of replacing it."""
    import duckdb

    tmp = path.with_name(f".{path.name}.{analysis_id}.tmp")
    try:
        try:
            con = duckdb.connect(str(tmp))
        except duckdb.Error as exc:
            msg = f"{path}: cannot create the history ({_one_line(str(exc))})"
            raise HistoryError(msg) from exc
        try:
            _write(con, path, batch, analysis_id)
        finally:
            con.close()
        try:
            os.link(tmp, path)
        except FileExistsError:
            return False
        except OSError as exc:
            msg = f"{path}: cannot create the history ({exc.strerror})"
            raise HistoryError(msg) from exc
        return True
    finally:
        for leftover in (tmp, tmp.with_name(tmp.name + ".wal")):
            leftover.unlink(missing_ok=True)


def _write(
    con: duckdb.DuckDBPyConnection, path: Path, batch: list[HistoryRow], analysis_id: str
) -> None:
    """The schema where there is none and the rows, in one transaction."""
    import duckdb

    con.begin()
    try:
        if not _has_schema(con, path):
            for statement in _ddl(temporary=False):
                con.execute(statement)
        if batch:
            con.executemany(_INSERT, [_parameters(row, analysis_id) for row in batch])
        con.commit()
    except duckdb.Error as exc:
        con.rollback()
        msg = (
            f"{path}: appending {len(batch)} rows failed, nothing was written "
            f"({_one_line(str(exc))}); check the rows (HistoryRow types) and retry"
        )
        raise HistoryError(msg) from exc
    except BaseException:
        con.rollback()
        raise


def _reader(db_path: str | os.PathLike[str]) -> tuple[duckdb.DuckDBPyConnection, Path]:
    """A read-only connection where ``estimates`` resolves (empty TEMP tables for an empty file)."""
    path = Path(db_path)
    if not path.exists():
        msg = (
            f"{path}: no such history file; create it with camplat-ident analyze --history "
            f"{path}, or check the path"
        )
        raise HistoryError(msg)
    con = _connect(path, read_only=True)
    try:
        if not _has_schema(con, path):
            for statement in _ddl(temporary=True):
                con.execute(statement)
    except BaseException:
        con.close()
        raise
    return con, path


def _select(*, joint: str | None, label: str | None, kind: str | None) -> tuple[str, list[str]]:
    conditions, parameters = [], []
    for column, value in (("joint", joint), ("label", label), ("kind", kind)):
        if value is not None:
            conditions.append(f'"{column}" = ?')
            parameters.append(value)
    if kind is not None and kind not in KINDS:
        msg = f"kind {kind!r} is not one of {', '.join(KINDS)}; pass one of them or None"
        raise HistoryError(msg)
    where = f" WHERE {' AND '.join(conditions)}" if conditions else ""
    columns = ", ".join(f'"{c}"' for c in COLUMNS)
    return f"SELECT {columns} FROM estimates{where} ORDER BY {_ORDER}", parameters


def read(
    db_path: str | os.PathLike[str],
    *,
    joint: str | None = None,
    label: str | None = None,
    kind: str | None = None,
) -> pd.DataFrame:
    """The history as a pandas DataFrame, ordered by log start time, then t_start_s.

    Rows without a log start come last; ties keep the order of appending. ``joint``,
    ``label`` and ``kind`` (``"segment"`` or ``"configuration"``) select rows when given. The
    columns are :data:`COLUMNS`: J in kg m², d in N m s/rad, tau_c and tau_u in N m (with their
    ``_std``, ``_lo`` and ``_hi``), times in s, ``log_start`` (ns) and ``analysed_at`` (µs) as
    naive UTC datetimes. The file is opened read-only; a missing file, one that is not a
    DuckDB database, or one with a newer or unknown schema raises :class:`HistoryError`.
    """
    sql, parameters = _select(joint=joint, label=label, kind=kind)
    con, _ = _reader(db_path)
    try:
        return con.execute(sql, parameters).df()
    finally:
        con.close()


def export_parquet(
    db_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    *,
    joint: str | None = None,
    label: str | None = None,
    kind: str | None = None,
) -> int:
    """Write the history (or the selected rows) to a Parquet file; return the number of rows.

    Uses DuckDB's ``COPY ... TO ... (FORMAT PARQUET)`` with the columns, order and selection
    of :func:`read` (units as there). The file is written next to ``out_path`` and renamed
    into place, so a failure leaves no partial Parquet file.
    """
    import duckdb

    sql, parameters = _select(joint=joint, label=label, kind=kind)
    out = Path(out_path)
    partial = out.with_name(f".{out.name}.{uuid.uuid4().hex}.partial")
    quoted = str(partial).replace("'", "''")
    con, path = _reader(db_path)
    try:
        result = con.execute(f"COPY ({sql}) TO '{quoted}' (FORMAT PARQUET)", parameters).fetchone()
        os.replace(partial, out)
    except duckdb.Error as exc:
        msg = (
            f"{out}: cannot export the history of {path} ({_one_line(str(exc))}); check the "
            "output directory exists and is writable"
        )
        raise HistoryError(msg) from exc
    finally:
        con.close()
        partial.unlink(missing_ok=True)
    return int(result[0]) if result else 0


# --------------------------------------------------------------------------- figures, warnings


def _require(frame: pd.DataFrame, columns: Iterable[str], what: str) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        msg = (
            f"{what}: the frame lacks the columns {', '.join(missing)}; pass the DataFrame "
            "returned by camplat_ident.history.read"
        )
        raise HistoryError(msg)


def _ordered(frame: pd.DataFrame) -> pd.DataFrame:
    keys = [c for c in ("log_start", "t_start_s", "id") if c in frame.columns]
    return frame.sort_values(keys, kind="stable", na_position="last")


def _groups(frame: pd.DataFrame) -> list[tuple[tuple[str, str, str], pd.DataFrame]]:
    """(kind, joint, label) and its rows in time order, in order of first appearance."""
    ordered = _ordered(frame)
    return [
        ((str(kind), str(joint), str(label)), rows)
        for (kind, joint, label), rows in ordered.groupby(
            ["kind", "joint", "label"], sort=False, dropna=False
        )
    ]


def _name(kind: str, joint: str, label: str) -> str:
    name = f"{joint} {label}" if joint else label
    return name if kind == "segment" else f"{name} ({kind})"


def _first_bounds(rows: pd.DataFrame, p: str) -> tuple[int, float, float] | None:
    """Position, lo and hi of the earliest row with both bounds of ``p``."""
    lo, hi = rows[f"{p}_lo"].to_numpy(dtype=float), rows[f"{p}_hi"].to_numpy(dtype=float)
    for i in range(len(rows)):
        if math.isfinite(lo[i]) and math.isfinite(hi[i]):
            return i, float(lo[i]), float(hi[i])
    return None


_PLOT_COLUMNS = (
    "kind", "joint", "label", "log_start", "analysed_at",
    *PARAMETERS, *(f"{p}_std" for p in PARAMETERS),
    *(f"{p}_{s}" for p in PARAMETERS for s in ("lo", "hi")),
)  # fmt: skip


def plot_history(frame: pd.DataFrame, out_png: str | os.PathLike[str]) -> Figure:
    """Draw J, d, tau_c and tau_u over log start time (4 panels; a fifth for tau_v when a row
    has the harmonic offset model's tau_v) and save a PNG.

    ``frame`` is a DataFrame from :func:`read`. Each (kind, joint, label) is one line with
    markers and error bars of ±2 std; where bounds exist, the band of the earliest row with
    bounds is shaded in the line's colour. Rows without a log start are placed at their
    analysis time. Units on the axes: J in kg m², d in N m s/rad, tau_c and tau_u in N m; time
    in UTC. Returns the matplotlib Figure (not attached to pyplot).
    """
    _require(frame, _PLOT_COLUMNS, "plot_history")
    if len(frame) == 0:
        msg = f"plot_history: the history is empty, nothing to draw into {out_png}; append first"
        raise HistoryError(msg)
    import numpy as np
    from matplotlib.figure import Figure

    columns = (f"{HARMONIC}{s}" for s in ("", "_std", "_lo", "_hi"))
    harmonic = all(c in frame.columns for c in columns) and frame[HARMONIC].notna().any()
    shown = (*PARAMETERS, HARMONIC) if harmonic else PARAMETERS
    fig = Figure(figsize=(9, 9 * len(shown) / len(PARAMETERS)), layout="constrained")
    axes = fig.subplots(len(shown), 1, sharex=True, squeeze=False)[:, 0]
    fallback = False
    for gi, (key, rows) in enumerate(_groups(frame)):
        color = f"C{gi % 10}"
        start = rows["log_start"].to_numpy(dtype="datetime64[ns]")
        analysed = rows["analysed_at"].to_numpy(dtype="datetime64[ns]")
        unknown = np.isnat(start)
        fallback |= bool(unknown.any())
        x = np.where(unknown, analysed, start)
        for ax, p in zip(axes, shown, strict=True):
            y = rows[p].to_numpy(dtype=float)
            err = 2.0 * np.nan_to_num(rows[f"{p}_std"].to_numpy(dtype=float), nan=0.0)
            ax.errorbar(
                x, y, yerr=err, fmt="-o", color=color, markersize=4, capsize=3,
                label=_name(*key),
            )  # fmt: skip
            band = _first_bounds(rows, p)
            if band is not None:
                ax.axhspan(band[1], band[2], color=color, alpha=0.12, linewidth=0)
    for ax, p in zip(axes, shown, strict=True):
        ax.set_ylabel(f"{p} [{UNITS[p]}]")
        ax.grid(True, alpha=0.3)
    fig.autofmt_xdate()
    axes[-1].set_xlabel(
        "log start (UTC; analysis time where the log start is unknown)"
        if fallback
        else "log start (UTC)"
    )
    axes[0].legend(loc="best", fontsize="small")
    axes[0].set_title("Identified parameters over time (±2 std; shaded: bounds of the first row)")
    fig.savefig(os.fspath(out_png), format="png", dpi=110)
    return fig


def _when(value: object) -> str:
    import pandas as pd

    if value is None or pd.isna(value):
        return "log start unknown"
    return f"log start {pd.Timestamp(value).strftime('%Y-%m-%d %H:%M:%S')} UTC"


def wear_warnings(frame: pd.DataFrame) -> list[str]:
    """Warnings of friction drift: d or tau_c leaving the bounds of the first analysis.

    ``frame`` is a DataFrame from :func:`read`. For each (kind, joint, label), in time order,
    the earliest row with both bounds of d (N m s/rad) or of tau_c (N m) sets the reference;
    every later row whose estimate lies outside that interval gives one warning naming the log,
    the value and the bounds with units. Rows without an estimate are skipped.
    """
    _require(
        frame,
        ("kind", "joint", "label", "log", "log_start", "t_start_s", "t_end_s",
         *FRICTION, *(f"{p}_{s}" for p in FRICTION for s in ("lo", "hi"))),
        "wear_warnings",
    )  # fmt: skip
    out: list[str] = []
    for key, rows in _groups(frame):
        logs, starts = rows["log"].tolist(), rows["log_start"].tolist()
        t0, t1 = rows["t_start_s"].to_numpy(dtype=float), rows["t_end_s"].to_numpy(dtype=float)
        for p in FRICTION:
            ref = _first_bounds(rows, p)
            if ref is None:
                continue
            first, lo, hi = ref
            values = rows[p].to_numpy(dtype=float)
            unit = UNITS[p]
            for i in range(first + 1, len(rows)):
                value = float(values[i])
                if not math.isfinite(value) or lo <= value <= hi:
                    continue
                span = (
                    f", {t0[i]:.3f}-{t1[i]:.3f} s"
                    if math.isfinite(t0[i]) and math.isfinite(t1[i])
                    else ""
                )
                out.append(
                    f"{_name(*key)}: {p} = {value:.4g} {unit} in {logs[i]} ({_when(starts[i])}"
                    f"{span}) is outside [{lo:.4g}, {hi:.4g}] {unit}, the bounds from "
                    f"{logs[first]} ({_when(starts[first])}); bearing wear or a loose camera?"
                )
    return out
