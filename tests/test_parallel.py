"""camplat_ident._parallel: the second process, work in a forked copy, or in place where a fork
is not safe."""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

import pytest

from camplat_ident._parallel import in_child, second_process

FORKS = hasattr(os, "fork") and (os.cpu_count() or 1) >= 2
SAMPLE = Path(__file__).resolve().parents[1] / "sample_logs" / "paper_2c_4c.mcap"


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
def test_the_second_process_is_a_worker_forked_at_once_or_none_where_no_copy_is_made() -> None:
    """second_process: an executor whose one worker is another process, forked before any
    work was sent; none in a --jobs worker; and this process forks again afterwards (the
    pool's threads are gone)."""
    code = (
        "import os\nfrom camplat_ident import _parallel\nhere = os.getpid()\n"
        "with _parallel.second_process() as pool:\n"
        "    print(len(pool._processes), pool.submit(os.getpid).result() != here)\n"
        "print(_parallel.forking())\n"
        "_parallel.stay_in_one_process()\n"
        "with _parallel.second_process() as pool:\n"
        "    print(pool)\n"
    )
    assert _fresh(code) == "1 True\nTrue\nNone"


def test_with_another_thread_there_is_no_second_process() -> None:
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        with second_process() as pool:
            assert pool is None
    finally:
        stop.set()
        other.join()


@pytest.mark.slow
def test_compiled_here_is_true_after_a_compile_not_after_a_cache_load(tmp_path: Path) -> None:
    """A fresh numba cache: the first process compiles (True), the next loads (False)."""
    code = (
        "from camplat_ident._jit import compiled_here, jit\n"
        "import numpy as np\n"
        "from camplat_ident.estimation.batch import _fill_gaps\n"
        "before = compiled_here()\n"
        "_fill_gaps(np.ones(4), np.empty(4))\n"
        "print(before, compiled_here())"
    )
    import subprocess
    import sys

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}

    def run() -> str:
        done = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
        )
        return done.stdout.strip()

    assert run() == "False True"
    assert run() == "False False"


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


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_a_helper_readies_itself_and_runs_the_work_sent_later() -> None:
    """start_helper: the copy runs prepare at once, then the work submitted later (pickled
    on the way in: a module-level function with its arguments)."""
    code = (
        "import functools, os, time\nfrom camplat_ident._parallel import start_helper\n"
        "here = os.getpid()\n"
        "helper = start_helper(lambda: time.sleep(0.2))\n"
        "pending = helper.submit(functools.partial(divmod, 17, 5))\n"
        "print(pending())\n"
        "helper.close()\n"  # after submit: a no-op
        "h = start_helper(lambda: None)\n"
        "print(h.submit(os.getpid)() != here)\n"
    )
    assert _fresh(code) == "(3, 2)\nTrue"


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_a_helper_without_work_is_closed_and_one_that_failed_is_done_again_here() -> None:
    code = (
        "import os\nfrom camplat_ident._parallel import start_helper\n"
        "unused = start_helper(lambda: None)\n"
        "unused.close()\n"
        "try:\n"
        "    os.waitpid(-1, os.WNOHANG)\n"
        "    print('a child is left')\n"
        "except ChildProcessError:\n"
        "    print('no child left')\n"
        "def fail():\n"
        "    raise RuntimeError('prepare')\n"
        "broken = start_helper(fail)\n"
        "print(broken.submit(os.getpid)() == os.getpid())\n"
    )
    assert _fresh(code) == "no child left\nTrue"


def test_a_jobs_worker_starts_no_helper() -> None:
    code = (
        "import os\nfrom camplat_ident import _parallel\n_parallel.stay_in_one_process()\n"
        "print(_parallel.start_helper(lambda: None).submit(os.getpid)() == os.getpid())"
    )
    assert _fresh(code) == "True"


@pytest.mark.slow
@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_the_figure_helper_draws_the_same_bytes(tmp_path: Path) -> None:
    """write_outputs with the figure helper (forked first, as analyze forks it, before the
    imports; every figure drawn there, after its warm-up figure) writes the same files as
    without it. This process imports matplotlib only when it draws a figure itself."""
    code = (
        "import sys\n"
        "from camplat_ident.report import figure_helper\n"
        "helper = figure_helper()\n"
        "from camplat_ident.pipeline import analyze_logs\n"
        "from camplat_ident.report import outputs\n"
        f"result = analyze_logs([{str(SAMPLE)!r}], command='x')\n"
        f"outputs.write_outputs(result, {str(tmp_path / 'helper')!r}, helper=helper)\n"
        "print('matplotlib' in sys.modules)\n"  # False: every figure was drawn in the helper
        f"outputs.write_outputs(result, {str(tmp_path / 'plain')!r})\n"
    )
    assert _fresh(code) == "False"
    helper, plain = tmp_path / "helper", tmp_path / "plain"
    names = sorted(p.name for p in plain.iterdir())
    assert names == sorted(p.name for p in helper.iterdir())
    assert "parameters.png" in names and "tracking.png" in names
    for name in names:
        assert (helper / name).read_bytes() == (plain / name).read_bytes(), name


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_a_helper_readies_itself_at_once(tmp_path: Path) -> None:
    """start_helper (the figure helper, started before analyze's imports): the copy runs
    its prepare at once, before any work is sent."""
    mark = tmp_path / "ready"
    code = (
        "import os, time\nfrom pathlib import Path\nfrom camplat_ident import _parallel\n"
        f"mark = Path({str(mark)!r})\n"
        "helper = _parallel.start_helper(lambda: mark.write_text('x'))\n"
        "for _ in range(100):\n"
        "    if mark.exists():\n"
        "        break\n"
        "    time.sleep(0.05)\n"
        "print(mark.exists(), helper.submit(os.getpid)() != os.getpid())\n"
    )
    assert _fresh(code) == "True True"


# figures that draw quickly, each different; _draw is wrapped to record who drew which
_QUEUE_CODE = (
    "import functools, os\nfrom pathlib import Path\n"
    "from camplat_ident import _parallel\nfrom camplat_ident.report import outputs\n"
    "from camplat_ident.report.figures import _pyplot\n"
    "here = os.getpid()\n"
    "def tiny(i):\n"
    "    figure, ax = _pyplot().subplots(figsize=(2, 1))\n"
    "    ax.plot([0, 1, 2], [0, i, 1])\n"
    "    ax.set_title(f'{i}')\n"
    "    return figure\n"
    "makers = {f'f{i}': functools.partial(tiny, i) for i in range(7)}\n"
    "makers['none'] = lambda: None\n"  # a figure a log does not have (poles: no certificate)
    "real = outputs._draw\n"
    "def recorded(chosen, dpi, svg):\n"
    "    if FAIL and os.getpid() != here:\n"  # the copy dies with the figure it took
    "        with open(LOG, 'a') as f:\n"
    "            f.write(f'lost {\",\".join(chosen)}\\n')\n"
    "        os._exit(3)\n"
    "    if os.getpid() == here:\n"  # so that the copy surely takes one
    "        import time; time.sleep(0.2 if FAIL else 0.05)\n"
    "    with open(LOG, 'a') as f:\n"
    "        f.write(f'{os.getpid()} {\",\".join(chosen)}\\n')\n"
    "    return real(chosen, dpi, svg)\n"
    "with _parallel.one_process():\n"
    "    alone = outputs._Drawing(makers, 40, False)\n"
    "    one = alone()\n"
    "    alone.close()\n"
    "outputs._draw = recorded\n"
    "drawing = outputs._Drawing(makers, 40, False)\n"
    "two = drawing()\n"
    "drawing.close()\n"
    "print(sorted(one) == sorted(two), all(one[k] == two[k] for k in one), len(one))\n"
)


@pytest.mark.slow
@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_figures_drawn_in_two_are_the_bytes_of_one_process(tmp_path: Path) -> None:
    """The figure queue: both processes take figures from it, each figure once, and the
    figures are the bytes one process draws."""
    log = tmp_path / "drawn"
    code = f"FAIL = False\nLOG = {str(log)!r}\n" + _QUEUE_CODE
    assert _fresh(code) == "True True 7"
    taken = [line.split() for line in log.read_text().splitlines()]
    stems = [stem for _, stem in taken if stem]
    assert sorted(stems) == sorted([f"f{i}" for i in range(7)] + ["none"])  # each once
    assert len({pid for pid, _ in taken}) == 2  # both processes drew


@pytest.mark.slow
@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_a_figure_the_copy_took_and_lost_is_drawn_here(tmp_path: Path) -> None:
    """The copy takes a figure and fails: the figure is drawn here, and so is every other."""
    log = tmp_path / "drawn"
    code = f"FAIL = True\nLOG = {str(log)!r}\n" + _QUEUE_CODE
    assert _fresh(code) == "True True 7"
    taken = [line.split() for line in log.read_text().splitlines()]
    lost = [stem for who, stem in taken if who == "lost"]
    assert len(lost) == 1  # the copy took one and died
    here = [stem for who, stem in taken if who != "lost"]
    assert sorted(here) == sorted([f"f{i}" for i in range(7)] + ["none"])  # drawn here


@pytest.mark.skipif(not FORKS, reason="no fork or a single core")
def test_a_helper_readies_itself_at_a_lower_priority_and_works_at_this_ones(
    tmp_path: Path,
) -> None:
    """start_helper(prepare, niceness): prepare runs in a thread of the copy whose nice value
    is raised (Linux keeps one per thread); the work runs at this process's."""
    mark = tmp_path / "nice"
    code = (
        "import functools, os, threading\nfrom pathlib import Path\n"
        "from camplat_ident._parallel import start_helper\n"
        "def prepare():\n"
        "    me = threading.get_native_id()\n"
        f"    Path({str(mark)!r}).write_text(str(os.getpriority(os.PRIO_PROCESS, me)))\n"
        "helper = start_helper(prepare, 7)\n"
        "work = functools.partial(os.getpriority, os.PRIO_PROCESS, 0)\n"
        "print(os.getpriority(os.PRIO_PROCESS, 0), helper.submit(work)())\n"
    )
    here, there = _fresh(code).split()
    assert there == here  # the work at this process's priority
    if sys.platform.startswith("linux"):
        assert int(mark.read_text()) == int(here) + 7  # prepare's thread lowered
