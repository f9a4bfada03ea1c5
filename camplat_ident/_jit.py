"""The one numba decorator all compiled numerics use.

``error_model="numpy"``: a float division by zero gives inf/nan as in numpy instead of raising
ZeroDivisionError; the kernels check for non-finite values where it matters, and the per-division
exception path would otherwise cost time in every sample. ``cache=True`` keeps compiled code
between runs: in the package's __pycache__, or, where that is not writable (a read-only
site-packages), in numba's per-user cache directory (``NUMBA_CACHE_DIR``, else
``~/.cache/numba``), so only the first run after an install compiles
(tests/test_startup.py checks both). :func:`announce_compiling` tells the user when it does.
"""

from __future__ import annotations

from collections.abc import Callable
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


def jit(fn: F) -> F:
    """Compile ``fn`` in nopython mode with the project's settings."""
    return cast(F, nb.njit(cache=True, error_model="numpy")(fn))
