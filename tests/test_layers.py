"""The layers import one way (docs/layout.md): cli -> pipeline -> {report, jobs, io, numerics}.

Each module's imports are read from its source (ast, the lazy imports inside functions too),
so an upward import fails here before it can make a cycle or pull the command line's
dependencies into the numerics.
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

NUMERICS = {
    "camplat_ident.analysis",  # the subpackages' __init__: docstrings only
    "camplat_ident.simulation",
    "camplat_ident._jit",
    "camplat_ident._ahead",  # _jit's second process and its list of compiles
    "camplat_ident._ahead_list",
    "camplat_ident._parallel",
    "camplat_ident.errors",
    "camplat_ident.defaults",
    "camplat_ident.model",
    "camplat_ident.options",
    "camplat_ident.control",
    "camplat_ident.kernel",
    "camplat_ident.online",
    "camplat_ident.simulation.plant",
    "camplat_ident.simulation.closed_loop",
    "camplat_ident.analysis.fit",
    "camplat_ident.analysis.align",
    "camplat_ident.stability",
    "camplat_ident.analysis.segmentation",
}
RESULTS = {"camplat_ident.results"}
ASSESSMENT = {
    "camplat_ident.analysis.assess",
    "camplat_ident.analysis.bounds",
    "camplat_ident.analysis.configurations",
}
JOBS = {
    "camplat_ident.simulate.log",
    "camplat_ident.importer",
    "camplat_ident.simulate.experiment",
    "camplat_ident.simulate.demo",
    "camplat_ident.history",
    "camplat_ident.fleet",
    "camplat_ident._memory",
}
DESIGN = {  # the experiment design: on the numerics and the bounds rule, below the report
    "camplat_ident.design",
    "camplat_ident.design.fourier",
    "camplat_ident.design.excite",
    "camplat_ident.design.source",
    "camplat_ident.design.inputs",
}
IO_RECORDS = {
    "camplat_ident.errors",
    "camplat_ident._jit",
    "camplat_ident._ahead",
    "camplat_ident._ahead_list",
    "camplat_ident.options",
}


def _layer(module: str) -> str:
    if module in ("camplat_ident", "camplat_ident.pipeline"):
        return module.rsplit(".", 1)[-1]
    if module.startswith("cli"):
        return "cli"
    if module.startswith("camplat_ident.estimation") or module in NUMERICS:
        return "numerics"
    if module.startswith("camplat_ident.io"):
        return "io"
    if module.startswith("camplat_ident.report"):
        return "report"
    for name, members in (
        ("results", RESULTS),
        ("assessment", ASSESSMENT),
        ("design", DESIGN),
        ("jobs", JOBS),
    ):
        if module in members:
            return name
    msg = f"{module}: in no layer; add it to tests/test_layers.py (and docs/layout.md)"
    raise AssertionError(msg)


# the layers each layer may import (besides itself)
ALLOWED = {
    "numerics": {"numerics"},
    "results": {"numerics"},
    "assessment": {"numerics", "results"},
    "design": {"numerics", "results", "assessment"},
    "io": set(),  # and IO_RECORDS
    "report": {"numerics", "results", "assessment", "design", "io", "camplat_ident"},
    "jobs": {"numerics", "results", "assessment", "io", "camplat_ident"},
    "pipeline": {"numerics", "results", "assessment", "io", "report", "jobs", "camplat_ident"},
    "cli": {"numerics", "results", "design", "io", "report", "jobs", "pipeline", "camplat_ident"},
    "camplat_ident": {"numerics", "results", "pipeline"},
}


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
        if layer == "io":
            ok = other == "io" or target in IO_RECORDS
        elif layer == "results" and typing_only:
            ok = other in {"numerics", "io"}  # annotations may name io's records (LogInfo)
        else:
            ok = other == layer or other in ALLOWED[layer]
        if not ok:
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


def test_the_rule_sees_an_upward_import(tmp_path: Path) -> None:
    """The check itself: io importing the pipeline, lazily and typing-only, is caught."""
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
    assert "io -> numerics" in found[1]
    assert "io -> assessment" in found[2]
    assert "private name _Updates" in found[3]


def test_no_code_names_a_sweep_seed_or_grows_past_a_thousand_lines() -> None:
    """Docstrings and comments state the design and the reason; the cases behind a rule (sweep
    seeds, before-and-after figures) are in docs/accuracy.md. And the modules stay readable:
    none over 1,000 lines but the compiled kernel and the two that are still to be split
    (pipeline, segmentation: issue 33)."""
    package = Path(__file__).resolve().parent.parent / "camplat_ident"
    seeds, long = [], []
    for path in sorted(package.rglob("*.py")):
        text = path.read_text()
        seeds += [
            f"{path.name}:{n}"
            for n, line in enumerate(text.splitlines(), 1)
            if re.search(r"\bseeds? [0-9]", line, flags=re.I)
        ]
        if text.count("\n") > 1000 and path.stem not in {"kernel", "pipeline", "segmentation"}:
            long.append(path.name)
    assert not seeds, seeds
    assert not long, long
