"""Start-up stays light: importing the package or asking the command line for help loads none
of numba, scipy or matplotlib (they load when a command needs them; issue 13)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _last_line(code: str, cwd: Path, env: dict[str, str]) -> str:
    """The last line ``python -c code`` prints (run in ``cwd`` with ``env``; it must succeed)."""
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True, check=True
    ).stdout
    return out.splitlines()[-1]


# pydantic: typer's coercion of parameter values (cli/coercion.py keeps text options from it)
HEAVY = ("numba", "scipy", "matplotlib", "pandas", "mcap", "pydantic")


@pytest.mark.parametrize(
    "code",
    [
        "import camplat_ident",
        "import camplat_ident; camplat_ident.__version__; camplat_ident.OptionError",
        "from cli.main import main; main(['--help'])",
        "from cli.main import main; main(['--version'])",
        "from cli.main import main; main(['analyze', 'x.mcap'])",
        "from cli.main import main; main(['info', '--help'])",
    ],
)
def test_nothing_heavy_is_imported(code: str) -> None:
    probe = f"{code}\nimport sys\nprint([m for m in {HEAVY!r} if m in sys.modules])"
    result = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout + result.stderr


def test_the_lazy_names_resolve() -> None:
    import camplat_ident

    for name in camplat_ident.__all__:
        assert getattr(camplat_ident, name) is not None
    assert set(camplat_ident.__all__) <= set(dir(camplat_ident))


PROBE = """
import numpy as np
from camplat_ident import _jit
from camplat_ident.estimation.signals import velocity_at
said = []
_jit.announce_compiling(said.append, "compiling")
velocity_at(np.arange(5.0), 2, 0.5)
stats = velocity_at.stats
print(said, sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))
"""


@pytest.mark.slow
def test_an_unwritable_install_compiles_once(tmp_path: Path) -> None:
    """Where the package's __pycache__ cannot be written (a read-only site-packages; here each
    __pycache__ is a file, which stops root too), numba keeps the compiled code in its per-user
    cache: the second run loads it and announces nothing; the first run announces the compile
    once."""
    import shutil

    site = tmp_path / "site"
    shutil.copytree(
        ROOT / "camplat_ident", site / "camplat_ident", ignore=shutil.ignore_patterns("__pycache__")
    )
    for package in [site / "camplat_ident", *(p for p in (site / "camplat_ident").iterdir())]:
        if package.is_dir():
            (package / "__pycache__").write_text("not a directory")
    env = {
        "PATH": "/usr/bin:/bin",
        "HOME": str(tmp_path / "home"),
        "PYTHONPATH": str(site),
        "PYTHONDONTWRITEBYTECODE": "1",
    }
    runs = [_last_line(PROBE, tmp_path, env) for _ in range(2)]
    assert runs == ["['compiling'] 0 1", "[] 1 0"]  # (announced, cache hits, cache misses)
    assert list((tmp_path / "home").rglob("*.nbi")), "the per-user cache holds the index"


def test_info_on_a_small_log_loads_no_numba() -> None:
    """info indexes a small log in Python (io.columnar): numba's import and the loading of
    compiled code would cost several times the rest of the command."""
    log = ROOT / "sample_logs" / "paper_2c_json.mcap"
    probe = (
        f"from cli.main import main\nassert main(['info', {str(log)!r}]) == 0\nimport sys\n"
        f"print([m for m in {(*HEAVY[:4], 'pydantic')!r} if m in sys.modules])"
    )
    result = subprocess.run(
        [sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert result.stdout.strip().splitlines()[-1] == "[]", result.stdout + result.stderr


AHEAD = """
import numpy as np
from camplat_ident import _jit
from camplat_ident.estimation.signals import velocity_at
if {ahead}:
    _jit.compile_ahead("import numpy as np\\n"
                       "from camplat_ident.estimation.signals import velocity_at\\n"
                       "velocity_at(np.arange(5.0), 2, 0.5)\\n")
    _jit.wait_ahead()
velocity_at(np.arange(5.0), 2, 0.5)
stats = velocity_at.stats
print(sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))
"""


@pytest.mark.slow
@pytest.mark.parametrize("ahead", [True, False])
def test_code_compiled_ahead_is_loaded(tmp_path: Path, ahead: bool) -> None:
    """What the second process of _jit.compile_ahead compiles (a first run's replay kernel)
    is loaded from numba's cache by this one after wait_ahead, not compiled again."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    line = _last_line(AHEAD.format(ahead=ahead), tmp_path, {**env, "PYTHONPATH": str(ROOT)})
    assert line == ("1 0" if ahead else "0 1")  # (hits, misses)


KERNEL_AHEAD = """
import numpy as np
from camplat_ident import _jit, kernel
from camplat_ident.model import AxisConstants
from camplat_ident.online import replay
_jit.compile_ahead()
_jit.wait_ahead()
replay(np.zeros(64), np.zeros(64), AxisConstants(0.1, 1e-3))
stats = kernel._run.stats
helper = _jit._ahead[0]
_jit._stop_ahead(__import__("os").getpid())
print(sum(stats.cache_hits.values()), sum(stats.cache_misses.values()), helper.poll() is not None)
"""


@pytest.mark.slow
def test_the_kernel_compiled_ahead_is_loaded(tmp_path: Path) -> None:
    """The default second process (camplat_ident._ahead.compile_listed) has the replay kernel
    in numba's cache when wait_ahead returns; it is stopped when this process ends."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    assert _last_line(KERNEL_AHEAD, tmp_path, env) == "1 0 True"  # (hits, misses, helper ended)


LISTED = """
import json, sys, tempfile
from numba.core.registry import CPUDispatcher
from camplat_ident import _jit, _parallel
from camplat_ident._ahead import format_types
from cli.main import main
_jit.compile_ahead = lambda code=None: None  # all compiled here: the callees' types show
_parallel.stay_in_one_process()  # and the forked copies' compiles (the fits, the figures)
with tempfile.TemporaryDirectory() as out:
    assert main(["analyze", {log!r}, "--out", out, "--quiet"]) in (0, None)
for args in {others!r}:
    assert main(args) in (0, None)
seen = set()
for name, module in list(sys.modules.items()):
    for value in vars(module).values() if name.startswith("camplat_ident") else ():
        if isinstance(value, CPUDispatcher):
            f = value.py_func
            seen |= {{(f.__module__, f.__qualname__, format_types(s)) for s in value.signatures}}
print(json.dumps(sorted(seen)))
"""


@pytest.mark.slow
def test_the_ahead_list_is_what_analyze_compiles(tmp_path: Path) -> None:
    """camplat_ident/_ahead_list.py (what a first run's second process and ``camplat-ident
    compile`` compile) lists the functions and argument types that a first analyze of the
    sample log and then those of a log without segment metadata and of one with lost messages
    compile, and no others:
    regenerate it with ``python -m benchmarks.compile_profile --write``. (An empty numba cache:
    a function loaded from the cache does not show its callees' types.)"""
    import json

    from benchmarks.compile_profile import other_analyses
    from camplat_ident._ahead_list import COMPILES

    log = str(ROOT / "sample_logs" / "paper_2c_4c.mcap")
    code = LISTED.format(log=log, others=other_analyses(tmp_path))
    line = _last_line(code, ROOT, {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")})
    used = {tuple(c) for c in json.loads(line)}
    assert used == set(COMPILES)


AFTER_COMPILE = """
import sys, tempfile
from pathlib import Path
from camplat_ident import _jit, _parallel
from cli.main import main
_parallel.stay_in_one_process()  # the forked copies' loads here too
said = []
_jit.announce_compiling(said.append, "compiling")
with tempfile.TemporaryDirectory() as out:
    assert main(["analyze", {log!r}, "--out", out, "--quiet"]) == 0
    assert main(["simulate", "-o", str(Path(out) / "s.mcap"), "--duration", "2"]) == 0
for args in {others!r}:
    assert main(args) == 0
print(said, _jit.compile_count())
"""


@pytest.mark.slow
def test_after_compile_analyze_and_simulate_compile_nothing(tmp_path: Path) -> None:
    """``camplat-ident compile`` (the quick start's install step) leaves in numba's cache
    everything a first analyze of the sample log, a simulate and the analyses of a log without
    segment metadata and of one with lost messages compile: afterwards they load it all (no
    compile, no notice); a second ``compile`` compiles nothing either."""
    from benchmarks.compile_profile import other_analyses

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "PYTHONPATH": str(ROOT)}
    command = [sys.executable, "-c", "import sys; from cli.main import main; sys.exit(main())"]

    def compile_() -> str:
        return subprocess.run(
            [*command, "compile"], cwd=ROOT, env=env, capture_output=True, text=True, check=True
        ).stdout

    first = compile_()
    assert first.startswith("compiled the numerical kernels of analyze and simulate in ")
    here, there = re.search(r"(\d+) in this process, (\d+) in a second process", first).groups()
    assert int(here) > 0 and int(there) > 0  # both processes compiled
    log = str(ROOT / "sample_logs" / "paper_2c_4c.mcap")
    code = AFTER_COMPILE.format(log=log, others=other_analyses(tmp_path))
    assert _last_line(code, ROOT, env) == "[] 0"
    assert compile_().startswith("the numerical kernels of analyze and simulate were in numba's")


def test_every_listed_compile_resolves() -> None:
    """Each entry of the ahead list names a dispatcher of the package (directly or, for a
    function compiled in another module, through it) and argument types numba reads back."""
    from camplat_ident._ahead import _dispatcher, parse_types
    from camplat_ident._ahead_list import COMPILES

    for module, name, text in COMPILES:
        assert hasattr(_dispatcher(module, name), "overloads"), (module, name)
        assert parse_types(text), (module, name)
