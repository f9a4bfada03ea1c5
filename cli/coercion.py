"""Text and path options coerced without pydantic; help with click's metavars.

typer (from 0.2x) coerces every parameter value with a pydantic TypeAdapter that it builds
when a command is parsed: importing pydantic and building the adapters cost more than typer's
own import (a usage error of ``analyze`` took 3-4.5x ``python -c "import typer"``, ``info``
paid for it too). A ``str``, ``Path``, ``list[str]`` or ``list[Path]`` given on the command
line is coerced here to what typer's adapter returns (``tests/test_cli.py`` compares the two);
a value of any other type, or one that typer would check further (an unreadable existing
path), goes to typer's own coercion, and so do all parameters of a typer without it.

The same typers print Python type names in ``--help`` (``{logs}...``, ``<list[str]>``,
``--out <path>``); the commands here print what click prints and a command-line user reads:
``LOGS...``, ``--out PATH``, ``--rate FLOAT``, ``--label TEXT``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args, get_origin

from typer.core import TyperCommand, TyperGroup

try:  # typer's coercion layer (typer >= 0.2x); older typers use click's types
    from typer._coercion import RuntimeParam, build_runtime_param
    from typer.core import _TyperParameter
except ImportError:  # pragma: no cover - older typer
    RuntimeParam = None  # type: ignore[assignment,misc]

if TYPE_CHECKING:
    from typer._click import Context, HelpFormatter

# the Path flags typer checks beyond the conversion, at the values that check nothing but
# readability (which _plain_path checks the same way)
_PATH_DEFAULTS = {
    "exists": False,
    "resolve_path": False,
    "allow_dash": False,
    "file_okay": True,
    "dir_okay": True,
    "writable": False,
    "readable": True,
    "path_type": None,
}
_UNCHANGED = object()


def _plain_path(text: str) -> Any:
    """Path(text) as typer returns it; _UNCHANGED where typer's check would fail."""
    try:
        os.stat(text)
    except OSError:
        return Path(text)
    return Path(text) if os.access(text, os.R_OK) else _UNCHANGED


if RuntimeParam is not None:

    @dataclass(frozen=True)
    class _PlainCoercion(RuntimeParam):
        """A str, Path or list of them from the command line, a flag's bool; anything else goes
        to typer's coercion."""

        item: type = str
        many: bool = False

        def _coerce_value(self, value: Any, param: _TyperParameter, ctx: Context) -> Any:
            if self.item is bool:
                if isinstance(value, bool):
                    return value
            elif isinstance(items := value if self.many else (value,), (tuple, list)) and all(
                isinstance(v, str) for v in items
            ):
                out = [_plain_path(v) if self.item is Path else v for v in items]
                if all(v is not _UNCHANGED for v in out):
                    return out if self.many else out[0]
            descriptor = param.type_descriptor
            return build_runtime_param(descriptor)._coerce_value(value, param=param, ctx=ctx)


def plain_coercion(param: object) -> RuntimeParam | None:
    """The coercion of this parameter without pydantic, or None where typer's is needed."""
    if RuntimeParam is None or not isinstance(param, _TyperParameter):
        return None
    descriptor = param.type_descriptor
    info = descriptor.parameter_info
    annotation = descriptor.annotation
    kinds = {str: (str, False), Path: (Path, False), bool: (bool, False)}
    kinds.update({list[str]: (str, True), list[Path]: (Path, True)})
    kind = kinds.get(annotation)
    if kind is None or descriptor.file_annotation is not None or info.parser is not None:
        return None
    if getattr(info, "click_type", None) is not None:
        return None
    if kind[0] is Path and any(getattr(info, k) != v for k, v in _PATH_DEFAULTS.items()):
        return None
    return _PlainCoercion(info, annotation, item=kind[0], many=kind[1])


# click's names of the types (click.types: STRING's is TEXT, INT's INTEGER)
_CLICK_TYPE_NAMES = {str: "TEXT", Path: "PATH", float: "FLOAT", int: "INTEGER", bool: "BOOLEAN"}


def click_metavar(param: Any) -> str | None:
    """What click shows for a value of this parameter: an argument's name in capitals, an
    option's type (TEXT, PATH, FLOAT, ...; a list's its item's); None for a flag."""
    if getattr(param, "is_flag", False) or getattr(param, "count", False):
        return None
    if param.param_type_name == "argument":
        return str(param.metavar or param.name.upper())
    if param.metavar is not None:
        return str(param.metavar)
    descriptor = getattr(param, "type_descriptor", None)
    if descriptor is None:  # a plain click parameter
        return str(param.type.get_metavar(param) or param.type.name.upper())
    annotation = descriptor.annotation
    if get_origin(annotation) in (list, tuple) and get_args(annotation):
        annotation = get_args(annotation)[0]
    if descriptor.is_choice:
        return "[" + "|".join(str(c) for c in descriptor.choices or ()) + "]"
    return _CLICK_TYPE_NAMES.get(annotation, getattr(annotation, "__name__", "TEXT").upper())


def _argument_usage(param: Any) -> str:
    """An argument in the usage line as click writes it: LOGS..., [NAME]."""
    name = click_metavar(param) or ""
    name = name if param.required else f"[{name}]"
    return name + ("..." if param.nargs != 1 else "")


def _click_style_help(command: Any, ctx: Context) -> None:
    """The options' metavars set to click's (typer shows them then instead of its own)."""
    for param in command.get_params(ctx):
        if param.param_type_name == "option" and param.metavar is None:
            param.metavar = click_metavar(param)


def _click_style_records(command: Any, ctx: Context) -> tuple[list[Any], list[Any]]:
    """The help records of the arguments (named as in the usage line) and the options."""
    args, opts = [], []
    for param in command.get_params(ctx):
        record = param.get_help_record(ctx)
        if record is None:
            continue
        if param.param_type_name == "argument":
            name = click_metavar(param) or ""
            args.append((name + ("..." if param.nargs != 1 else ""), record[1]))
        elif param.param_type_name == "option":
            opts.append(record)
    return args, opts


def _prepare(params: list[Any]) -> None:
    for param in params if RuntimeParam is not None else ():
        if isinstance(param, _TyperParameter) and param._runtime_param is None:
            plain = plain_coercion(param)
            if plain is not None:
                param._runtime_param = plain


class PlainCommand(TyperCommand):
    """A typer command whose text, path and flag parameters skip pydantic, and whose help
    shows click's metavars (see the module)."""

    def parse_args(self, ctx: Context, args: list[str]) -> list[str]:
        _prepare(self.get_params(ctx))
        return super().parse_args(ctx, args)

    def collect_usage_pieces(self, ctx: Context) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        return pieces + [
            _argument_usage(p) for p in self.get_params(ctx) if p.param_type_name == "argument"
        ]

    def format_options(self, ctx: Context, formatter: HelpFormatter) -> None:
        _click_style_help(self, ctx)
        args, opts = _click_style_records(self, ctx)
        for title, records in (("Arguments", args), ("Options", opts)):
            if records:
                with formatter.section(title):
                    formatter.write_dl(records)


class PlainGroup(TyperGroup):
    """The same for the group's own options (--version, --help)."""

    def parse_args(self, ctx: Context, args: list[str]) -> list[str]:
        _prepare(self.get_params(ctx))
        return super().parse_args(ctx, args)

    def format_options(self, ctx: Context, formatter: HelpFormatter) -> None:
        _click_style_help(self, ctx)
        super().format_options(ctx, formatter)
