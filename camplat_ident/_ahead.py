"""The numba compiles of a first analyze, listed for a second process (see
:func:`camplat_ident._jit.compile_ahead`).

:data:`camplat_ident._ahead_list.COMPILES` holds each compiled function of an analyze of the
sample log with its argument types, in the order that analyze finished compiling them
(callees before their callers); ``.venv/bin/python -m benchmarks.compile_profile --write``
regenerates it and ``tests/test_startup.py`` checks that it matches what analyze compiles.
:func:`compile_listed` runs in the second process: the replay kernel first (the replay waits
for it), then the others from the last needed backwards while the first process compiles
from the first needed on; it stops at the first one found in numba's cache (the first process
got there first). Each is compiled with the same argument types as the call that needs it, so
the first process loads it from numba's cache instead of compiling it.
"""

from __future__ import annotations

import importlib
import os
import signal
import sys
from typing import Any

READY = b"ready\n"  # written when the replay kernel is in numba's cache
FIRST_MODULE = "camplat_ident.kernel"  # the replay kernel's functions: compiled first


def format_types(types: tuple[Any, ...]) -> str:
    """Argument types as numba's signature strings read them back ('float64[::1], int64');
    ValueError for a type without such a spelling (a literal, an omitted argument)."""
    from numba.core import types as nt

    def one(t: Any) -> str:
        if isinstance(t, nt.Array) and t.aligned and t.layout in "CA":
            if t.mutable and t.layout == "C" and t.ndim >= 1:
                return f"{t.dtype}[{', '.join([':'] * (t.ndim - 1) + ['::1'])}]"
            return f"Array({t.dtype}, {t.ndim}, {t.layout!r}, readonly={not t.mutable})"
        if isinstance(t, nt.UniTuple):
            return f"UniTuple({one(t.dtype)}, {t.count})"
        if isinstance(t, nt.Boolean | nt.Integer | nt.Float | nt.Complex):
            return str(t)
        msg = f"no signature spelling for {t!r}"
        raise ValueError(msg)

    text = ", ".join(one(t) for t in types)
    if parse_types(text) != tuple(types):
        msg = f"{text!r} does not read back as {types!r}"
        raise ValueError(msg)
    return text


def parse_types(text: str) -> tuple[Any, ...]:
    """The argument types of a :func:`format_types` string."""
    from numba.core import types as nt

    parsed = eval(f"({text},)", {"__builtins__": {}}, vars(nt))  # our own list
    return tuple(parsed)


def compile_listed(parent: int) -> None:
    """Compile the listed functions (the replay kernel's first; then :data:`READY` on stdout),
    the others from the last needed backwards, until one is found in numba's cache or the
    process ``parent`` has ended. SIGTERM ends this at the next Python step (numba writes its
    cache files under a temporary name, removed on the way out)."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    from camplat_ident._ahead_list import COMPILES

    first = [c for c in COMPILES if c[0] == FIRST_MODULE]
    rest = [c for c in reversed(COMPILES) if c[0] != FIRST_MODULE]
    for module, name, text in first:
        _compile(module, name, text)
    sys.stdout.buffer.write(READY)
    sys.stdout.flush()
    for module, name, text in rest:
        if os.getppid() != parent or _compile(module, name, text):
            return


def _compile(module: str, name: str, text: str) -> bool:
    """Compile one listed function here (or load it from numba's cache); True if it was in the
    cache. A list entry older than the code is skipped (the first process compiles what it
    needs itself)."""
    try:
        dispatcher = getattr(importlib.import_module(module), name)
        types = parse_types(text)
    except (ImportError, AttributeError, SyntaxError, NameError):
        return False
    if types in dispatcher.overloads:
        return False  # compiled here already, with a caller
    hits = sum(dispatcher.stats.cache_hits.values())
    try:
        dispatcher.compile(types)
    except Exception:  # types the function no longer takes
        return False
    return bool(sum(dispatcher.stats.cache_hits.values()) > hits)


if __name__ == "__main__":
    compile_listed(int(sys.argv[1]))
