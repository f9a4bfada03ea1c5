"""Start-up stays light: importing the package or asking the command line for help loads none
of numba, scipy or matplotlib (they load when a command needs them; issue 13)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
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
from camplat_ident.analysis.fit import velocity_at
said = []
_jit.announce_compiling(said.append, "compiling")
velocity_at(np.arange(5.0), 2, 0.5)
stats = velocity_at.stats
print(said, sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))
"""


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
    runs = [
        subprocess.run(
            [sys.executable, "-c", PROBE],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split("\n")[-2]
        for _ in range(2)
    ]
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
from camplat_ident.analysis.fit import velocity_at
if {ahead}:
    _jit.compile_ahead("import numpy as np\\nfrom camplat_ident.analysis.fit import velocity_at\\n"
                       "velocity_at(np.arange(5.0), 2, 0.5)\\n")
    _jit.wait_ahead()
velocity_at(np.arange(5.0), 2, 0.5)
stats = velocity_at.stats
print(sum(stats.cache_hits.values()), sum(stats.cache_misses.values()))
"""


@pytest.mark.parametrize("ahead", [True, False])
def test_code_compiled_ahead_is_loaded(tmp_path: Path, ahead: bool) -> None:
    """What the second process of _jit.compile_ahead compiles (a first run's replay kernel)
    is loaded from numba's cache by this one after wait_ahead, not compiled again."""
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
    result = subprocess.run(
        [sys.executable, "-c", AHEAD.format(ahead=ahead)],
        cwd=tmp_path,
        env={**env, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        check=True,
    )
    assert result.stdout.split("\n")[-2] == ("1 0" if ahead else "0 1")  # (hits, misses)
