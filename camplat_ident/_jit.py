"""The one numba decorator all compiled numerics use.

``error_model="numpy"``: a float division by zero gives inf/nan as in numpy instead of raising
ZeroDivisionError; the kernels check for non-finite values where it matters, and the per-division
exception path would otherwise cost time in every sample. ``cache=True`` keeps compiled code
between runs: in the package's __pycache__, or, where that is not writable (a read-only
site-packages), in numba's per-user cache directory (``NUMBA_CACHE_DIR``, else
``~/.cache/numba``), so only the first run after an install compiles
(tests/test_startup.py checks both). :func:`announce_compiling` tells the user when it does,
and :func:`compile_ahead` lets a second process compile the replay kernel and part of the rest
meanwhile (camplat_ident._ahead).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import select
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar, cast

import numba as nb

F = TypeVar("F", bound=Callable[..., Any])


def announce_compiling(say: Callable[[str], None], text: str) -> None:
    """Call ``say(text)`` once, when numba first compiles a function in this process (not when
    it loads one from its cache): the first run after an install, or after an upgrade."""

    def once() -> None:
        if not _announced:
            _announced.append(True)
            say(text)

    _watch_compiles()
    _on_first_compile.append(once)


_announced: list[bool] = []


AHEAD_TIMEOUT_S = 120.0
_ahead: list[subprocess.Popen[bytes]] = []
_ready: list[subprocess.Popen[bytes]] = []
_owner: list[int] = []  # the process that started them


def compile_ahead(code: str | None = None) -> None:
    """Run ``code`` (by default :func:`camplat_ident._ahead.compile_listed`: the replay
    kernel's compile, then the other compiles of an analyze from the last needed backwards) in
    a second process now.

    For a first run: numba compiles there, on the second core, while this process reads the
    log and compiles from the first needed function on; the cache files it writes (numba writes
    them whole, under a temporary name first) are loaded here when this process needs them
    (:func:`wait_ahead` waits for the kernel). The second process is stopped when this one
    ends. A second call while one runs does nothing.
    """
    if any(p.poll() is None for p in _ahead):
        return
    if code is None:
        code = f"from camplat_ident._ahead import compile_listed; compile_listed({os.getpid()})"
    root = str(Path(__file__).resolve().parent.parent)  # this camplat_ident, installed or not
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
    with contextlib.suppress(OSError):  # no second process: this one compiles as before
        _ahead.append(
            subprocess.Popen(
                [sys.executable, "-c", code],
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.DEVNULL,
            )
        )
        if not _owner:
            _owner.append(os.getpid())
            atexit.register(_stop_ahead, os.getpid())


def wait_ahead(timeout_s: float = AHEAD_TIMEOUT_S) -> None:
    """Wait until the process of :func:`compile_ahead`, if one runs (a no-op otherwise), has
    the replay kernel in numba's cache (it writes a line then) or has ended: the kernel is then
    loaded from the cache instead of compiled again. One that takes longer than ``timeout_s``
    is stopped (this process compiles what it needs itself)."""
    from camplat_ident._ahead import READY

    if _owner and _owner[0] != os.getpid():
        return  # a forked copy: the pipe is the parent's
    for proc in _ahead:
        if proc in _ready or proc.stdout is None:
            continue
        _ready.append(proc)
        seen = b""
        deadline = time.monotonic() + timeout_s
        while READY not in seen:
            left = deadline - time.monotonic()
            if left <= 0:
                proc.kill()
                proc.wait()
                break
            if not select.select([proc.stdout], [], [], left)[0]:
                continue
            chunk = os.read(proc.stdout.fileno(), 256)
            if not chunk:  # it has ended
                proc.wait()
                break
            seen += chunk


def join_ahead(timeout_s: float = AHEAD_TIMEOUT_S) -> bytes:
    """Wait until the process of :func:`compile_ahead` has ended, and return what it wrote
    (b"" where none runs, or in a forked copy; not for a process :func:`wait_ahead` has read
    from). One that takes longer than ``timeout_s`` is stopped (its output is lost)."""
    if _owner and _owner[0] != os.getpid():
        return b""
    said = b""
    for proc in _ahead:
        try:
            out, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            out = b""
        said += out or b""
    _ahead.clear()
    _ready.clear()
    return said


def _stop_ahead(pid: int) -> None:
    """At exit: stop the process of :func:`compile_ahead` (what it compiles now, this process
    needed no more) and reap it."""
    if os.getpid() != pid:
        return
    for proc in _ahead:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    _ahead.clear()


_compiled: list[bool] = []  # one per compile numba made (not a load from its cache) here
_on_first_compile: list[Callable[[], None]] = []  # each called once, at the next compile
_watching: list[bool] = []


def compiled_here() -> bool:
    """Whether numba has compiled a function in this process (a first run after an install:
    its cache was empty), not only loaded compiled ones from its cache. A forked copy would
    compile again what it needs beside this process, so work is not split then."""
    return bool(_compiled)


def compile_count() -> int:
    """How many compiles numba has made in this process (each function and argument types
    once, its callees' and numba's own helpers counted too; loads from the cache are not)."""
    return len(_compiled)


def _watch_compiles() -> None:
    """Listen, once, for numba's compiles: each is counted (:func:`compiled_here`,
    :func:`compile_count`) and runs (and forgets) the callbacks waiting in
    ``_on_first_compile``."""
    if _watching:
        return
    _watching.append(True)
    from numba.core import event

    class _Compiles(event.Listener):
        def on_start(self, _event: Any) -> None:
            _compiled.append(True)
            while _on_first_compile:
                _on_first_compile.pop(0)()

        def on_end(self, _event: Any) -> None:
            pass

    event.register("numba:compile", _Compiles())  # type: ignore[no-untyped-call]


def jit(fn: F) -> F:
    """Compile ``fn`` in nopython mode with the project's settings."""
    _watch_compiles()
    return cast(F, nb.njit(cache=True, error_model="numpy")(fn))
