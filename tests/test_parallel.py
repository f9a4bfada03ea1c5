"""camplat_ident._parallel: work in a forked copy, or in place where a fork is not safe."""

from __future__ import annotations

import os
import threading

import pytest

from camplat_ident._parallel import in_child

FORKS = hasattr(os, "fork") and (os.cpu_count() or 1) >= 2


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_work_runs_in_a_copy_and_returns_its_result() -> None:
    here = os.getpid()
    assert in_child(os.getpid)() != here
    assert in_child(lambda: {"a": b"\x00" * 100_000})() == {"a": b"\x00" * 100_000}


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_a_failed_copy_is_done_again_here() -> None:
    here = os.getpid()

    def fails_in_the_copy() -> int:
        if os.getpid() != here:
            raise RuntimeError("copy")
        return 7

    assert in_child(fails_in_the_copy)() == 7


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
    import subprocess
    import sys

    probe = (
        "import os\nfrom camplat_ident import _parallel\n_parallel.stay_in_one_process()\n"
        "print(_parallel.in_child(os.getpid)() == os.getpid())"
    )
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "True"
