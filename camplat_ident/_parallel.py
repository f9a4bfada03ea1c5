"""Work in a forked copy of the process, for the second core.

:func:`in_child` starts a function in a copy made by ``os.fork`` (it sees this process's
memory as it is, nothing is pickled on the way in) and gives back what it returns (pickled on
the way out). The result is the function's whatever the process: where there is no fork, a
single core, another Python thread (a fork copies only the calling thread, and a lock held by
another would stay held in the copy), or the copy fails, the function runs here instead.
"""

from __future__ import annotations

import os
import pickle
import threading
from collections.abc import Callable
from typing import TypeVar

R = TypeVar("R")
_one_process: list[bool] = []


def stay_in_one_process() -> None:
    """From now on this process forks no copy (a worker of ``--jobs``: the workers already
    keep the cores busy)."""
    _one_process.append(True)


def in_child(work: Callable[[], R]) -> Callable[[], R]:
    """Start ``work`` in a forked copy now; the function returned waits for its result."""
    if (
        _one_process
        or not hasattr(os, "fork")
        or (os.cpu_count() or 1) < 2
        or threading.active_count() > 1
    ):
        return work
    read_end, write_end = os.pipe()
    try:
        pid = os.fork()
    except OSError:
        os.close(read_end)
        os.close(write_end)
        return work
    if pid == 0:  # the copy: compute, send, and leave without running the parent's cleanup
        code = 1
        try:
            os.close(read_end)
            with os.fdopen(write_end, "wb") as f:
                f.write(pickle.dumps(work()))
            code = 0
        finally:
            os._exit(code)
    os.close(write_end)

    def result() -> R:
        with os.fdopen(read_end, "rb") as f:
            data = f.read()
        _, status = os.waitpid(pid, 0)
        if status != 0:
            return work()  # the copy failed: compute it here
        value: R = pickle.loads(data)
        return value

    return result
