"""Text and path options coerced without pydantic.

typer (from 0.2x) coerces every parameter value with a pydantic TypeAdapter that it builds
when a command is parsed: importing pydantic and building the adapters cost more than typer's
own import (a usage error of ``analyze`` took 3-4.5x ``python -c "import typer"``, ``info``
paid for it too). A ``str``, ``Path``, ``list[str]`` or ``list[Path]`` given on the command
line is coerced here to what typer's adapter returns (``tests/test_cli.py`` compares the two);
a value of any other type, or one that typer would check further (an unreadable existing
path), goes to typer's own coercion, and so do all parameters of a typer without it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from typer.core import TyperCommand, TyperGroup

try:  # typer's coercion layer (typer >= 0.2x); older typers use click's types
    from typer._coercion import RuntimeParam, build_runtime_param
    from typer.core import _TyperParameter
except ImportError:  # pragma: no cover - older typer
    RuntimeParam = None  # type: ignore[assignment,misc]

if TYPE_CHECKING:
    from typer._click import Context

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


def _prepare(params: list[Any]) -> None:
    for param in params if RuntimeParam is not None else ():
        if isinstance(param, _TyperParameter) and param._runtime_param is None:
            plain = plain_coercion(param)
            if plain is not None:
                param._runtime_param = plain


class PlainCommand(TyperCommand):
    """A typer command whose text, path and flag parameters skip pydantic (see the module)."""

    def parse_args(self, ctx: Context, args: list[str]) -> list[str]:
        _prepare(self.get_params(ctx))
        return super().parse_args(ctx, args)


class PlainGroup(TyperGroup):
    """The same for the group's own options (--version, --help)."""

    def parse_args(self, ctx: Context, args: list[str]) -> list[str]:
        _prepare(self.get_params(ctx))
        return super().parse_args(ctx, args)
