"""The process layout of a run: a second process for the second core, chosen by the caller.

:func:`second_process` gives the executor the pipeline and the command line hand to the
numerics (which take a ``concurrent.futures.Executor``, or None to run serially, and never
fork themselves): a ``ProcessPoolExecutor`` of one worker forked at once, or None where a
fork is not safe or not useful (no fork, a single core, another Python thread: a fork copies
only the calling thread, and a lock held by another would stay held in the copy; a worker of
``--jobs``, whose siblings keep the cores busy).

The report's figures use the older helpers: :func:`in_child` starts a function in a copy made
by ``os.fork`` (it sees this process's memory as it is, nothing is pickled on the way in) and
gives back what it returns (pickled on the way out); :func:`start_helper` forks a copy early
that readies itself (imports what its work will need) while this process goes on, and runs
one piece of work sent to it later (pickled on the way in). Their result is the function's
whatever the process: where there is no fork, or the copy fails, the function runs here.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Generic, TypeVar

if TYPE_CHECKING:
    from concurrent.futures import Executor

R = TypeVar("R")
_one_process: list[bool] = []


def stay_in_one_process() -> None:
    """From now on this process forks no copy (a worker of ``--jobs``: the workers already
    keep the cores busy)."""
    _one_process.append(True)


@contextlib.contextmanager
def one_process() -> Iterator[None]:
    """Within: this process forks no copy (it shares the cores with one already)."""
    _one_process.append(True)
    try:
        yield
    finally:
        _one_process.pop()


@contextlib.contextmanager
def second_process() -> Iterator[Executor | None]:
    """Within: a ``ProcessPoolExecutor`` of one worker, forked now (the fork context: the
    worker has this process's imports, and the work is pickled on the way in and out), or
    None where :func:`forking` is False. The worker is forked before the caller's work
    begins (it holds none of the work's columns) and before the pool starts its threads; the
    streams are flushed first, since the worker flushes what it inherited when it ends."""
    if not _may_fork():
        yield None
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    sys.stdout.flush()
    sys.stderr.flush()
    pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("fork"))
    try:
        pool.submit(os.getpid).result()  # the fork, now
        yield pool
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class Pending(Generic[R]):
    """The result of :func:`in_child`: call it for the value; :meth:`close` when the value
    is no longer wanted (an error on the way), so that the copy does not wait for ever to
    hand over a result nobody reads, and is reaped."""

    def __init__(self, work: Callable[[], R], pid: int = 0, read_end: int = -1) -> None:
        self._work = work
        self._pid = pid  # 0: the work runs here, when called
        self._read_end = read_end

    def __call__(self) -> R:
        if self._pid == 0:
            return self._work()
        read_end, self._read_end = self._read_end, -1  # closed below, whatever happens
        with os.fdopen(read_end, "rb") as f:
            data = f.read()
        _, status = os.waitpid(self._pid, 0)
        self._pid = 0
        if status != 0:
            return self._work()  # the copy failed: compute it here
        value: R = pickle.loads(data)
        return value

    def close(self) -> None:
        """Stop the copy and reap it, if it was not waited for (a no-op otherwise)."""
        if self._pid == 0:
            return
        if self._read_end >= 0:
            os.close(self._read_end)
            self._read_end = -1
        with contextlib.suppress(ProcessLookupError):
            os.kill(self._pid, signal.SIGKILL)
        with contextlib.suppress(ChildProcessError):
            os.waitpid(self._pid, 0)
        self._pid = 0


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, which a container's or a
    scheduler's limit sets), not the machine's count."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity call on this platform
        return os.cpu_count() or 1


def forking() -> bool:
    """Whether :func:`in_child` would fork a copy here now (else it runs the work here, when
    its result is asked for), and :func:`second_process` start a worker."""
    return _may_fork()


def _may_fork() -> bool:
    """A forked copy is allowed and useful here: not in one-process mode, where fork exists,
    on two cores or more, and with no other thread (whose locks a copy could inherit held)."""
    return not (
        _one_process or not hasattr(os, "fork") or usable_cpus() < 2 or threading.active_count() > 1
    )


def _send(fd: int, work: Callable[[], object]) -> int:
    """In a copy: run ``work`` and write its pickled result to ``fd``; the exit code, 0."""
    with os.fdopen(fd, "wb") as f:
        f.write(pickle.dumps(work()))
    return 0


def in_child(work: Callable[[], R]) -> Pending[R]:
    """Start ``work`` in a forked copy now; the :class:`Pending` returned gives its result."""
    if not _may_fork():
        return Pending(work)
    read_end, write_end = os.pipe()
    try:
        pid = os.fork()
    except OSError:
        os.close(read_end)
        os.close(write_end)
        return Pending(work)
    if pid == 0:  # the copy: compute, send, and leave without running the parent's cleanup
        code = 1
        try:
            os.close(read_end)
            code = _send(write_end, work)
        finally:
            os._exit(code)
    os.close(write_end)
    return Pending(work, pid, read_end)


class Helper:
    """A forked copy from :func:`start_helper`: :meth:`submit` sends it its work (once);
    :meth:`close` ends it if it is still there (an error on the way, or no work for it)."""

    def __init__(self, pid: int = 0, to_child: int = -1, from_child: int = -1) -> None:
        self._pid = pid  # 0: no copy (the work runs here, when its result is asked for)
        self._to_child = to_child
        self._from_child = from_child

    def submit(self, work: Callable[[], R]) -> Pending[R]:
        """Send ``work`` (picklable: a module-level function, a partial of one) to the copy;
        the :class:`Pending` returned gives its result (computed here if the copy is gone)."""
        if self._pid == 0:
            return Pending(work)
        pid, self._pid = self._pid, 0
        try:
            with os.fdopen(self._to_child, "wb") as f:
                pickle.dump(work, f, protocol=pickle.HIGHEST_PROTOCOL)
        except (OSError, pickle.PicklingError, TypeError, AttributeError):
            Pending(work, pid, self._from_child).close()
            return Pending(work)
        return Pending(work, pid, self._from_child)

    def close(self) -> None:
        """End the copy if no work was sent to it (a no-op otherwise)."""
        if self._pid == 0:
            return
        os.close(self._to_child)
        Pending(lambda: None, self._pid, self._from_child).close()
        self._pid = 0


def start_helper(prepare: Callable[[], object], niceness: int = 0) -> Helper:
    """Fork a copy now that runs ``prepare`` at once (imports, caches: what its work will
    need; best started where this process has a core's worth of work of its own ahead, such
    as its imports) and then waits for the one piece of work :meth:`Helper.submit` sends it.
    With ``niceness``, ``prepare`` runs at a priority lower by that much
    (:func:`_at_lower_priority`), and the work at this process's. No copy where
    :func:`in_child` would make none."""
    if not _may_fork():
        return Helper()
    work_read, work_write = os.pipe()
    result_read, result_write = os.pipe()
    try:
        pid = os.fork()
    except OSError:
        for fd in (work_read, work_write, result_read, result_write):
            os.close(fd)
        return Helper()
    if pid == 0:  # the copy: ready itself, wait for the work, send its result, leave
        code = 1
        try:
            os.close(work_write)
            os.close(result_read)
            if niceness:
                _at_lower_priority(prepare, niceness)
            else:
                prepare()
            with os.fdopen(work_read, "rb") as f:
                work = pickle.load(f)  # EOFError: nothing was sent (the copy is not needed)
            code = _send(result_write, work)
        finally:
            os._exit(code)
    os.close(work_read)
    os.close(result_write)
    return Helper(pid, work_write, result_read)


def _at_lower_priority(prepare: Callable[[], object], niceness: int) -> None:
    """``prepare()`` in a thread of its own whose nice value is raised by ``niceness``, so that
    it takes only what CPU the other processes leave; it raises what ``prepare`` raised. Linux
    keeps a nice value per thread, so this thread's ends with it and the process's other
    threads keep theirs (a process cannot lower its nice value again); where the thread's
    cannot be set alone (its id is no process id: ESRCH), it runs at the process's."""
    from concurrent.futures import ThreadPoolExecutor

    def run() -> None:
        with contextlib.suppress(OSError, AttributeError):  # (AttributeError: not POSIX)
            me = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, me, os.getpriority(os.PRIO_PROCESS, me) + niceness)
        prepare()

    # (the pool's thread has ended when it is shut down: the copy may fork again afterwards)
    with ThreadPoolExecutor(1, thread_name_prefix="prepare") as pool:
        pool.submit(run).result()
