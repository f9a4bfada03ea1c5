"""The one numba decorator all compiled numerics use.

``error_model="numpy"``: a float division by zero gives inf/nan as in numpy instead of raising
ZeroDivisionError; the kernels check for non-finite values where it matters, and the per-division
exception path would otherwise cost time in every sample. ``cache=True`` keeps compiled code
between runs: in the package's __pycache__, or, where that is not writable (a read-only
site-packages), in numba's per-user cache directory (``NUMBA_CACHE_DIR``, else
``~/.cache/numba``), so only the first run after an install compiles
(tests/test_startup.py checks both). :func:`announce_compiling` tells the user when it does,
and :func:`compile_ahead` lets a second process compile the replay kernel meanwhile.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

import numba as nb

F = TypeVar("F", bound=Callable[..., Any])


_announced: list[bool] = []


def announce_compiling(say: Callable[[str], None], text: str) -> None:
    """Call ``say(text)`` once, when numba first compiles a function in this process (not when
    it loads one from its cache): the first run after an install, or after an upgrade."""
    from numba.core import event

    class _Once(event.Listener):
        def on_start(self, _event: Any) -> None:
            if not _announced:
                _announced.append(True)
                say(text)

        def on_end(self, _event: Any) -> None:
            pass

    event.register("numba:compile", _Once())  # type: ignore[no-untyped-call]


# compiles the replay kernel: the same signatures as every replay (arrays of the
# configuration and the state, the sample range as ints), whatever the options
KERNEL_WARM_UP = (
    "import numpy as np\n"
    "from camplat_ident.model import AxisConstants\n"
    "from camplat_ident.online import replay\n"
    "replay(np.zeros(64), np.zeros(64), AxisConstants(0.1, 1e-3))\n"
)
AHEAD_TIMEOUT_S = 120.0
_ahead: list[subprocess.Popen[bytes]] = []


def compile_ahead(code: str = KERNEL_WARM_UP) -> None:
    """Run ``code`` (by default the replay kernel's compile) in a second process now.

    For a first run: numba compiles the kernel there, on the second core, while this process
    reads the log and compiles the rest; the cache files it writes (numba writes them whole,
    under a temporary name first) are loaded here when :func:`wait_ahead` has waited for it. A
    second call while one runs does nothing.
    """
    if any(p.poll() is None for p in _ahead):
        return
    root = str(Path(__file__).resolve().parent.parent)  # this camplat_ident, installed or not
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
    with contextlib.suppress(OSError):  # no second process: this one compiles as before
        _ahead.append(
            subprocess.Popen(
                [sys.executable, "-c", code],
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        )


def wait_ahead(timeout_s: float = AHEAD_TIMEOUT_S) -> None:
    """Wait for the process of :func:`compile_ahead`, if one runs (a no-op otherwise): what it
    compiled is then loaded from numba's cache instead of compiled again. One that takes
    longer than ``timeout_s`` is stopped (this process compiles what it needs itself)."""
    while _ahead:
        proc = _ahead.pop()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def jit(fn: F) -> F:
    """Compile ``fn`` in nopython mode with the project's settings."""
    return cast(F, nb.njit(cache=True, error_model="numpy")(fn))
