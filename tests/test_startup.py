"""Start-up stays light: importing the package or asking the command line for help loads none
of numba, scipy or matplotlib (they load when a command needs them; issue 13)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("numba", "scipy", "matplotlib", "pandas", "mcap")


@pytest.mark.parametrize(
    "code",
    [
        "import camplat_ident",
        "import camplat_ident; camplat_ident.__version__; camplat_ident.OptionError",
        "from cli.main import main; main(['--help'])",
        "from cli.main import main; main(['--version'])",
        "from cli.main import main; main(['analyze', 'x.mcap'])",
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
