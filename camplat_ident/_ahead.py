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
import time
from collections.abc import Callable
from dataclasses import dataclass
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
    try:
        read_back = parse_types(text)
    except (NameError, SyntaxError, TypeError) as err:  # a literal's spelling ('Literal[int](0)')
        msg = f"{text!r} does not read back: {err}"
        raise ValueError(msg) from None
    if read_back != tuple(types):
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
    from camplat_ident._jit import compiles_here

    for entry in first:
        _compile(*entry)
    sys.stdout.buffer.write(READY)
    sys.stdout.flush()
    for entry in rest:
        if os.getppid() != parent or _compile(*entry) == CACHED:
            break
    sys.stdout.buffer.write(b"%s %d\n" % (COMPILED_THERE, compiles_here()))
    sys.stdout.flush()


COMPILED_THERE = b"compiles"  # the last line of compile_listed: how many numba compiled there


@dataclass(frozen=True)
class CompileCounts:
    """What :func:`compile_all` did: numba's compiles (a function's callees and numba's own
    helpers included) in this process and in the second one, the seconds it took, and the
    folder where numba keeps the replay kernel's compiled code."""

    compiles_here: int
    compiles_there: int
    elapsed_s: float
    cache_folder: str


def compile_all(also: Callable[[], object] | None = None) -> CompileCounts:
    """Compile every listed function into numba's cache now, on two cores: a second process
    (:func:`camplat_ident._jit.compile_ahead`) compiles the replay kernel and then the others
    from the last needed backwards, this process the others from the first needed forwards
    (loading from numba's cache what the second one has finished), then runs ``also`` (a
    short simulation: what it compiles beyond the list, once the kernel is in the cache), waits
    for the second process, and loads the replay kernel (a check that it is in the cache). A
    first analyze afterwards loads every compile it needs instead of compiling it. What was in
    the cache already is loaded, not compiled again."""
    from camplat_ident import _jit
    from camplat_ident._ahead_list import COMPILES

    start, before = time.perf_counter(), _jit.compiles_here()
    _jit.compile_ahead()
    for entry in COMPILES:
        if entry[0] != FIRST_MODULE:
            _compile(*entry)
    if also is not None:
        _jit.wait_ahead()
        also()
    said = _jit.join_ahead().rsplit(COMPILED_THERE + b" ", 1)
    for entry in COMPILES:
        if entry[0] == FIRST_MODULE:
            _compile(*entry)
    there = said[-1].strip() if len(said) == 2 else b""
    kernel = importlib.import_module(FIRST_MODULE)._run
    return CompileCounts(
        compiles_here=_jit.compiles_here() - before,
        compiles_there=int(there) if there.isdigit() else 0,
        elapsed_s=time.perf_counter() - start,
        cache_folder=str(kernel._cache.cache_path),
    )


CACHED, COMPILED, SKIPPED = "cached", "compiled", "skipped"  # what _compile did


def _compile(module: str, name: str, text: str) -> str:
    """Compile one listed function here, or load it from numba's cache: :data:`CACHED` if it
    was there, :data:`COMPILED` if numba compiled it now, :data:`SKIPPED` if it is compiled in
    this process already (with a caller) or the entry is older than the code (whoever needs it
    compiles it then)."""
    try:
        dispatcher = _dispatcher(getattr(importlib.import_module(module), name))
        types = parse_types(text)
    except (ImportError, AttributeError, SyntaxError, NameError):
        return SKIPPED
    if types in dispatcher.overloads:
        return SKIPPED
    hits = sum(dispatcher.stats.cache_hits.values())
    try:
        dispatcher.compile(types)
    except Exception:  # types the function no longer takes
        return SKIPPED
    return CACHED if sum(dispatcher.stats.cache_hits.values()) > hits else COMPILED


def _dispatcher(value: Any) -> Any:
    """The numba dispatcher of a listed name: the name itself, or, for a Python function that
    another module compiles (``columnar.accumulate``, compiled as
    ``columnar_kernels._accumulate``), the dispatcher of it in a loaded module of the package;
    AttributeError if there is none."""
    if hasattr(value, "overloads"):
        return value
    for name, module in list(sys.modules.items()):
        if name.startswith("camplat_ident.") and module is not None:
            for other in vars(module).values():
                if getattr(other, "py_func", None) is value and hasattr(other, "overloads"):
                    return other
    msg = f"{value!r} is compiled in no loaded module"
    raise AttributeError(msg)


if __name__ == "__main__":
    compile_listed(int(sys.argv[1]))
