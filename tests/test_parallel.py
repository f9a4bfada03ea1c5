"""camplat_ident._parallel: work in a forked copy, or in place where a fork is not safe."""

from __future__ import annotations

import os
import threading

import pytest

from camplat_ident._parallel import in_child

FORKS = hasattr(os, "fork") and (os.cpu_count() or 1) >= 2


def _fresh(code: str) -> str:
    """Run code in a fresh interpreter (a test process may have other threads, which keep
    in_child from forking) and return what it prints."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return done.stdout.strip()


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_work_runs_in_a_copy_and_returns_its_result() -> None:
    code = (
        "import os\nfrom camplat_ident._parallel import in_child\n"
        "print(in_child(os.getpid)() != os.getpid(),"
        " in_child(lambda: {'a': bytes(100_000)})() == {'a': bytes(100_000)})"
    )
    assert _fresh(code) == "True True"


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_a_failed_copy_is_done_again_here() -> None:
    code = (
        "import os\nfrom camplat_ident._parallel import in_child\nhere = os.getpid()\n"
        "def fails_in_the_copy():\n"
        "    if os.getpid() != here:\n"
        "        raise RuntimeError('copy')\n"
        "    return 7\n"
        "print(in_child(fails_in_the_copy)())"
    )
    assert _fresh(code) == "7"


def test_with_another_thread_the_work_stays_here() -> None:
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        assert in_child(os.getpid)() == os.getpid()
    finally:
        stop.set()
        other.join()


def test_a_jobs_worker_forks_nothing() -> None:
    code = (
        "import os\nfrom camplat_ident import _parallel\n_parallel.stay_in_one_process()\n"
        "print(_parallel.in_child(os.getpid)() == os.getpid())"
    )
    assert _fresh(code) == "True"


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_a_result_nobody_takes_is_closed_and_the_copy_reaped() -> None:
    """An error between the start and the result (write_outputs failing): close() stops the
    copy, which would otherwise wait for ever to write a result larger than the pipe holds."""
    code = (
        "import os, time\nfrom camplat_ident._parallel import in_child\n"
        "pending = in_child(lambda: bytes(10_000_000))\n"
        "time.sleep(0.5)\n"
        "pending.close()\n"
        "try:\n"
        "    os.waitpid(-1, os.WNOHANG)\n"
        "    print('a child is left')\n"
        "except ChildProcessError:\n"
        "    print('no child left')\n"
        "pending.close()\n"  # a second close is a no-op
        "print(in_child(lambda: 3)())"
    )
    assert _fresh(code) == "no child left\n3"
