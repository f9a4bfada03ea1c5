"""The numba compiles of a first analyze, listed for a second process (see
:func:`camplat_ident._jit.compile_ahead`).

:data:`camplat_ident._ahead_list.COMPILES` holds each compiled function of an analyze of the
sample log and then of a log without segment metadata and one with lost messages, with its
argument types, in the order that analyze finished compiling them (callees before their
callers); ``.venv/bin/python -m benchmarks.compile_profile --write`` regenerates it and
``tests/test_startup.py`` checks that it matches what those analyses compile.
:func:`compile_listed` runs in the second process: the replay kernel first (the replay waits
for it), then the others from the last needed backwards while the first process compiles
from the first needed on; it stops at the first one found in numba's cache (the first process
got there first). Each is compiled with the same argument types as the call that needs it, so
the first process loads it from numba's cache instead of compiling it. :func:`compile_all`
(``camplat-ident compile``) runs the same split at install time, this process taking the
list forwards.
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
COUNT_WORD = b"compiles"  # the last line of compile_listed: how many compiles numba made there
FIRST_MODULE = "camplat_ident.kernel"  # the replay kernel's functions: compiled first
CACHED, COMPILED, HERE = "cached", "compiled", "here"  # what _compile did, when it did not fail
_DONE = (CACHED, COMPILED, HERE)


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
    process ``parent`` has ended; then :func:`_count_line`. SIGTERM ends this at the next
    Python step (numba writes its cache files under a temporary name and renames them; one
    being written then is left as ``*.tmp.*``, which numba never reads)."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    from camplat_ident._jit import compile_count

    first, rest = _kernel_and_rest()
    for entry in first:
        _compile(*entry)
    sys.stdout.buffer.write(READY)
    sys.stdout.flush()
    for entry in reversed(rest):
        if os.getppid() != parent or _compile(*entry) == CACHED:
            break
    sys.stdout.buffer.write(_count_line(compile_count()))
    sys.stdout.flush()


def _count_line(n: int) -> bytes:
    """The last line :func:`compile_listed` writes: how many compiles numba made there."""
    return b"%s %d\n" % (COUNT_WORD, n)


def _count_of(said: bytes) -> int | None:
    """The count of :func:`_count_line` in what the second process wrote; None without one
    (it did not start, or did not finish)."""
    _, sep, tail = said.rpartition(COUNT_WORD + b" ")
    return int(tail.strip()) if sep and tail.strip().isdigit() else None


def _kernel_and_rest() -> tuple[list[tuple[str, str, str]], list[tuple[str, str, str]]]:
    """The listed compiles: the replay kernel's, and the others, each in the list's order."""
    from camplat_ident._ahead_list import COMPILES

    return (
        [c for c in COMPILES if c[0] == FIRST_MODULE],
        [c for c in COMPILES if c[0] != FIRST_MODULE],
    )


@dataclass(frozen=True)
class CompileCounts:
    """What :func:`compile_all` did: how many compiles numba made in this process and in the
    second one (a function's callees and numba's own helpers counted too; None: no second
    process finished), the listed compiles that failed ("module.function: reason"), the
    seconds it took, and the folder of the replay kernel's cache files."""

    compiles_here: int
    compiles_there: int | None
    failed: tuple[str, ...]
    elapsed_s: float
    cache_folder: str


def compile_all(also: Callable[[], object] | None = None) -> CompileCounts:
    """Compile every listed function into numba's cache now, on two cores: a second process
    (:func:`camplat_ident._jit.compile_ahead`) compiles the replay kernel and then the others
    from the last needed backwards, this process the others from the first needed forwards
    (loading from numba's cache what the second one has finished) and then the kernel's (loaded
    from the cache the second process wrote, once it has ended); then ``also`` runs (a short
    simulation: what it compiles beyond the list). A first analyze of a log like the listed
    ones afterwards loads every compile it needs instead of compiling it. What was in the cache
    already is loaded, not compiled again."""
    from camplat_ident import _jit

    start, before = time.perf_counter(), _jit.compile_count()
    first, rest = _kernel_and_rest()
    _jit.compile_ahead()
    done = [(entry, _compile(*entry)) for entry in rest]
    there = _count_of(_jit.join_ahead())
    done += [(entry, _compile(*entry)) for entry in first]
    if also is not None:
        also()
    kernel = importlib.import_module(FIRST_MODULE)._run
    return CompileCounts(
        compiles_here=_jit.compile_count() - before,
        compiles_there=there,
        failed=tuple(f"{e[0]}.{e[1]}: {status}" for e, status in done if status not in _DONE),
        elapsed_s=time.perf_counter() - start,
        cache_folder=str(kernel.stats.cache_path),
    )


def _compile(module: str, name: str, text: str) -> str:
    """Compile one listed function here, or load it from numba's cache: :data:`CACHED` if it
    was there, :data:`COMPILED` if numba compiled it now, :data:`HERE` if it is in this
    process already (compiled with a caller); otherwise why it failed (an entry older than the
    code, or numba's error: whoever needs the function compiles it then)."""
    try:
        dispatcher = _dispatcher(module, name)
        types = parse_types(text)
    except (ImportError, AttributeError, SyntaxError, NameError, TypeError) as err:
        return f"not in the code as listed ({err})"
    if types in dispatcher.overloads:
        return HERE
    hits = sum(dispatcher.stats.cache_hits.values())
    try:
        dispatcher.compile(types)
    except Exception as err:  # types the function no longer takes; a cache not written
        return f"{type(err).__name__}: {err}".splitlines()[0]
    return CACHED if sum(dispatcher.stats.cache_hits.values()) > hits else COMPILED


def _dispatcher(module: str, name: str) -> Any:
    """The numba dispatcher of a listed name: the name itself, or, for a Python function that
    another module compiles (``columnar.accumulate``, compiled as
    ``columnar_kernels._accumulate``), its dispatcher in a module of the list (all imported
    first); AttributeError if there is none."""
    from camplat_ident._ahead_list import COMPILES

    value = getattr(importlib.import_module(module), name)
    if hasattr(value, "overloads"):
        return value
    for listed in sorted({c[0] for c in COMPILES}):
        for other in vars(importlib.import_module(listed)).values():
            if getattr(other, "py_func", None) is value and hasattr(other, "overloads"):
                return other
    msg = f"{module}.{name} is compiled in no listed module"
    raise AttributeError(msg)


if __name__ == "__main__":
    compile_listed(int(sys.argv[1]))
