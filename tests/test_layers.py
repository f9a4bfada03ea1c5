"""Each subpackage, and each top-level module, is a layer of its own (docs/layout.md): LAYERS
names, from the bottom up, the layers each may import besides itself, and nothing else.

Each module's imports are read from its source (ast, the lazy imports inside functions too),
so an upward import fails here before it can make a cycle or pull the command line's
dependencies into the numerics; the table itself may name only layers below the one it is
for, so that it cannot let an upward import through.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# the layers from the bottom up, each with the layers it may import (besides itself)
LAYERS: dict[str, set[str]] = {
    # the base: errors, the command line's light defaults, numba's cache and the compiles
    # ahead (_jit, _ahead, _ahead_list: one layer, they call each other), the process layout
    # (the second process, the figures' forked copies) and glibc's memory settings
    "errors": set(),
    "defaults": set(),
    "compile": set(),
    "_parallel": set(),
    "_memory": set(),
    "camplat_ident": {"errors"},  # the package's front: the version, the errors, lazy names
    # the numerics: the model and its plant, the control law, the estimators, the kernel
    "model": {"compile", "errors"},
    "plant": {"compile"},
    "control": {"compile"},
    "options": {"errors", "model"},
    "estimation": {"compile", "errors", "model", "plant"},
    "estimation.batch": {"compile", "errors", "model", "estimation"},
    "kernel": {"compile", "control", "errors", "estimation", "model", "options"},
    "online": {"compile", "errors", "kernel", "model", "options"},
    "stability": {"control", "options"},
    "simulation": {"compile", "errors", "kernel", "model", "options", "plant"},
    # formats only
    "io": {"compile", "errors", "options"},
    # the records of results (io's LogInfo as an annotation only: TYPING_ONLY)
    "results": {"errors", "estimation.batch", "model", "online", "stability"},
    # the assessment of segments and the grouping into configurations
    "analysis": {
        "compile",
        "defaults",
        "errors",
        "estimation",
        "estimation.batch",
        "kernel",
        "model",
        "online",
        "options",
        "results",
        "stability",
    },
    # the experiment design, on the numerics and the assessment's bounds rule
    "design": {
        "analysis",
        "control",
        "errors",
        "estimation",
        "estimation.batch",
        "model",
        "options",
        "simulation",
    },
    # what analyze and excite write: it renders the records, it computes no analysis
    "report": {
        "_parallel",
        "camplat_ident",
        "design",
        "errors",
        "estimation",
        "io",
        "kernel",
        "model",
        "results",
    },
    # the commands' jobs, above io
    "importer": {"camplat_ident", "errors", "io"},
    "history": {"errors"},
    "fleet": {"errors"},
    "simulate": {
        "camplat_ident",
        "errors",
        "estimation.batch",
        "io",
        "kernel",
        "model",
        "online",
        "options",
        "simulation",
    },
    # analyze: read -> select -> align -> segment -> assess -> configurations
    "pipeline": {
        "_parallel",
        "analysis",
        "compile",
        "defaults",
        "errors",
        "estimation",
        "estimation.batch",
        "fleet",
        "io",
        "model",
        "options",
        "results",
    },
    # the typer app
    "cli": {
        "_memory",
        "_parallel",
        "camplat_ident",
        "compile",
        "defaults",
        "design",
        "errors",
        "history",
        "importer",
        "io",
        "model",
        "pipeline",
        "report",
        "simulate",
        "stability",
    },
}
# what a layer may import for annotations only (under TYPE_CHECKING), besides LAYERS': none
# of these is imported when the program runs
TYPING_ONLY: dict[str, set[str]] = {
    "camplat_ident": {"model", "online", "options", "pipeline", "results"},  # the lazy names
    "results": {"io"},  # LogFacts.info: LogInfo
    "cli": {"results"},
}
GROUPS = {  # top-level modules that are one layer together
    "camplat_ident._jit": "compile",
    "camplat_ident._ahead": "compile",
    "camplat_ident._ahead_list": "compile",
}


def _layer(module: str) -> str:
    """The layer of a module: its group's, its subpackage's (the longest one named in LAYERS:
    estimation.batch before estimation) or its own name's as a top-level module."""
    if module in GROUPS:
        return GROUPS[module]
    if module == "camplat_ident" or module.split(".")[0] == "cli":
        return module.split(".")[0]
    parts = module.split(".")[1:]
    for n in range(len(parts), 0, -1):
        name = ".".join(parts[:n])
        if name in LAYERS:
            return name
    msg = f"{module}: in no layer; add it to LAYERS in tests/test_layers.py (and docs/layout.md)"
    raise AssertionError(msg)


def _modules() -> list[tuple[str, Path]]:
    found = []
    for package in ("camplat_ident", "cli"):
        for path in sorted((ROOT / package).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found.append((".".join(parts), path))
    return found


MODULES = dict(_modules())


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imports(path: Path) -> Iterator[tuple[str, str | None, bool, int]]:
    """(module, name or None, under TYPE_CHECKING, line) of each camplat_ident/cli import."""

    def visit(node: ast.AST, typing_only: bool) -> Iterator[tuple[str, str | None, bool, int]]:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for stmt in child.body:
                    yield from visit_one(stmt, True)
                for stmt in child.orelse:
                    yield from visit_one(stmt, typing_only)
            else:
                yield from visit_one(child, typing_only)

    def visit_one(node: ast.AST, typing_only: bool) -> Iterator[tuple[str, str | None, bool, int]]:
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, None, typing_only, node.lineno
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                yield node.module, alias.name, typing_only, node.lineno
        yield from visit(node, typing_only)

    yield from visit(ast.parse(path.read_text(encoding="utf-8")), False)


def _targets(module: str, name: str | None) -> str | None:
    """The project module an import reaches (``from a import b`` reaches a.b if that is one)."""
    if module.split(".")[0] not in ("camplat_ident", "cli"):
        return None
    if name is not None and f"{module}.{name}" in MODULES:
        return f"{module}.{name}"
    return module


def _violations(module: str, path: Path) -> list[str]:
    layer = _layer(module)
    found = []
    for imported, name, typing_only, line in _imports(path):
        target = _targets(imported, name)
        if target is None or target == module:
            continue
        where = f"{path.name}:{line} imports {target}"
        other = _layer(target)
        allowed = LAYERS[layer] | (TYPING_ONLY.get(layer, set()) if typing_only else set())
        if other != layer and other not in allowed:
            found.append(f"{where} ({layer} -> {other})")
        private = (
            name is not None
            and name.startswith("_")
            and not name.endswith("__")  # __version__ is public
            and target == imported
        )
        package = target.rsplit(".", 1)[0] if target.count(".") > 1 else target
        if private and not module.startswith(package):
            found.append(f"{where}: the private name {name} from outside its package")
    return found


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module: str) -> None:
    assert _violations(module, MODULES[module]) == []


def test_the_table_names_only_layers_below() -> None:
    """Each layer may import only layers listed before it (so the table has no cycle and no
    upward import), and each subpackage on disk is in exactly one layer."""
    order = list(LAYERS)
    for i, (layer, allowed) in enumerate(LAYERS.items()):
        assert allowed <= set(order[:i]), (layer, sorted(allowed - set(order[:i])))
        typing = TYPING_ONLY.get(layer, set())
        assert typing <= set(order) - {layer}, (layer, typing)
    packages = {m for m, p in MODULES.items() if p.name == "__init__.py"}
    for package in sorted(packages):
        _layer(package)  # raises for a subpackage in no layer
    top = {f"camplat_ident.{p.stem}" for p in (ROOT / "camplat_ident").glob("*.py")}
    named = {_layer(m) for m in top - {"camplat_ident.__init__"}}
    assert named <= set(LAYERS)


def test_the_rule_sees_an_upward_import(tmp_path: Path) -> None:
    """The check itself: io importing the pipeline typing-only, the kernel, lazily the
    analysis and a private name of it, and the results importing io at run time, are
    caught; the results' annotation of io is not."""
    bad = tmp_path / "bad.py"
    bad.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from camplat_ident.pipeline import AnalysisResult\n"
        "def f():\n"
        "    from camplat_ident import kernel\n"
        "    from camplat_ident.analysis.assess import _Updates\n",
        encoding="utf-8",
    )
    found = _violations("camplat_ident.io.bad", bad)
    assert len(found) == 4, found
    assert "io -> pipeline" in found[0]
    assert "io -> kernel" in found[1]
    assert "io -> analysis" in found[2]
    assert "private name _Updates" in found[3]
    records = tmp_path / "records.py"
    records.write_text(
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from camplat_ident.io.mcap_read import LogInfo\n"
        "from camplat_ident.io import mcap_read\n"
        "from camplat_ident.analysis import fit\n",
        encoding="utf-8",
    )
    found = _violations("camplat_ident.results", records)
    assert len(found) == 2, found
    assert "results -> io" in found[0] and ":4 " in found[0]
    assert "results -> analysis" in found[1]


def test_no_code_names_a_sweep_seed_or_grows_past_a_thousand_lines() -> None:
    """Docstrings and comments state the design and the reason; the cases behind a rule (sweep
    seeds, before-and-after figures) are in docs/accuracy.md. And the modules stay readable:
    none over 1,000 lines but the compiled kernel."""
    seeds, long = [], []
    for path in sorted(MODULES.values()):
        text = path.read_text()
        seeds += [
            f"{path.name}:{n}"
            for n, line in enumerate(text.splitlines(), 1)
            if re.search(r"\bseeds? [0-9]", line, flags=re.I)
        ]
        if text.count("\n") > 1000 and path != ROOT / "camplat_ident" / "kernel.py":
            long.append(str(path.relative_to(ROOT)))
    assert not seeds, seeds
    assert not long, long
