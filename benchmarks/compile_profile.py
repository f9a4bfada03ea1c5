"""Where a first analyze's compile time goes: each numba compile of ``camplat-ident analyze``
on the sample log, in this process with an empty numba cache (no second process: the work
of the pipeline's second process and of the figures' copies done here too), timed with
numba's compile events; then those of two more analyses (:func:`other_analyses`: a log
without segment metadata, a log with lost messages) and of a ``camplat-ident simulate`` of
2 s in the same process (what each compiles beyond the ones before).

    .venv/bin/python -m benchmarks.compile_profile [--write] [--ahead]

Printed: per function, its compiles (one per argument types), the seconds spent in them
without the callees' compiles, and the seconds of the compiles called from Python (with the
callees'). ``--write`` regenerates camplat_ident/_ahead_list.py, analyze's list the second
process of a first run and ``camplat-ident compile`` compile from (camplat_ident._ahead); a
simulate's compiles are not listed (its loop takes a record numba types only from a value;
``camplat-ident compile`` runs a short simulation instead). ``--ahead``
runs analyze as a user would (with that second process) and prints when each compile of this
process ran.
"""

from __future__ import annotations

import argparse
import collections
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
LOG = ROOT / "sample_logs" / "paper_2c_4c.mcap"
LIST = ROOT / "camplat_ident" / "_ahead_list.py"


class _Compile:
    def __init__(self, name: str, module: str, qualname: str, args: tuple[Any, ...]) -> None:
        self.name, self.module, self.qualname, self.args = name, module, qualname, args
        self.start = time.perf_counter()
        self.end = self.start
        self.callees = 0.0
        self.depth = 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true", help="regenerate the ahead list")
    parser.add_argument("--ahead", action="store_true", help="with the second process")
    args = parser.parse_args(argv)
    cache = tempfile.mkdtemp()
    os.environ["NUMBA_CACHE_DIR"] = cache  # before numba's import
    from numba.core import event

    done: list[_Compile] = []
    stack: list[_Compile] = []

    class Recorder(event.Listener):
        def on_start(self, ev: Any) -> None:
            f = ev.data["dispatcher"].py_func
            name = f"{f.__module__}.{f.__qualname__}"
            c = _Compile(name, f.__module__, f.__qualname__, tuple(ev.data["args"]))
            c.depth = len(stack)
            stack.append(c)

        def on_end(self, _ev: Any) -> None:
            c = stack.pop()
            c.end = time.perf_counter()
            if stack:
                stack[-1].callees += c.end - c.start
            done.append(c)

    event.register("numba:compile", Recorder())  # type: ignore[no-untyped-call]
    from camplat_ident import _jit, _parallel
    from cli.main import main as cli

    if not args.ahead:
        _jit.compile_ahead = lambda code=None: None  # type: ignore[assignment]
        # the second process's work here too: its compiles are analyze's as well
        _parallel.stay_in_one_process()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        if cli(["analyze", str(LOG), "--out", out, "--quiet"]):
            raise SystemExit("analyze failed")
        wall = time.perf_counter() - t0
        sampled = len(done)
        for more in other_analyses(Path(out)):
            if cli(more):
                raise SystemExit(f"{' '.join(more)} failed")
        analyzed = len(done)
        log = str(Path(out) / "simulated.mcap")
        if cli(["simulate", "-o", log, "--duration", "2"]):
            raise SystemExit("simulate failed")
    _print(done[:sampled], f"analyze {wall:.1f} s")
    _print(done[sampled:analyzed], "then the analyses of other_analyses")
    _print(done[analyzed:], "then simulate")
    if args.ahead:
        print("\nanalyze's compiles called from Python (s from the command's start):")
        for c in sorted((c for c in done[:analyzed] if c.depth == 0), key=lambda c: c.start):
            print(f"{c.start - t0:7.2f} {c.end - t0:7.2f}  {c.name}")
    if args.write:
        _write(done[:analyzed])
    return 0


def other_analyses(folder: Path) -> list[list[str]]:
    """The arguments of two more analyses whose logs are written into ``folder`` now, each
    compiling what the sample log's analyze does not (as a user's logs would):

    - a log without the simulator's segment metadata (``benchmarks.continuous_logs``, seed 0:
      20 s of one camera, 5 s at rest with the drive off and the brake on, 20 s of another;
      jittered stamps), split at its rest and parameter change: the segmentation's compiles;
    - a log with lost messages (``benchmarks.axis_sweep`` case 161: 21 s at 1 kHz, 1.1 % of
      the messages dropped in runs, jittered stamps with bursts): the aligner's compiles for
      lost samples.
    """
    from benchmarks import axis_sweep, continuous_logs

    unmarked = continuous_logs.swap_with_rest(0, phase_s=20.0, rest_s=5.0)
    continuous_logs.write_case(unmarked, folder / "unmarked.mcap")
    lossy = axis_sweep.draw_case(161)
    axis_sweep.write_mcap(lossy, folder / "lossy.mcap")
    runs = []
    for stem, km in (("unmarked", unmarked.km), ("lossy", lossy.km)):
        out = str(folder / stem)
        runs.append(["analyze", f"{out}.mcap", "--km", repr(km), "--out", out, "--quiet"])
    return runs


def _print(done: list[_Compile], title: str) -> None:
    by: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0, 0.0])
    for c in done:
        row = by[c.name]
        row[0] += 1
        row[1] += c.end - c.start - c.callees
        row[2] += c.end - c.start if c.depth == 0 else 0.0
    own = sum(r[1] for r in by.values())
    print(f"{title}: {len(done)} compiles, {own:.1f} s compiling")
    print(f"{'own s':>7} {'count':>5} {'from Python s':>13}  function")
    for name, (n, ex, top) in sorted(by.items(), key=lambda kv: -kv[1][1]):
        print(f"{ex:7.2f} {int(n):5d} {top:13.2f}  {name}")


def _write(done: list[_Compile]) -> None:
    from camplat_ident._ahead import format_types

    lines = []
    skipped = []
    for c in done:
        if not c.module.startswith("camplat_ident.") or "<" in c.qualname:
            continue
        try:
            lines.append(f"    ({c.module!r}, {c.qualname!r}, {format_types(c.args)!r}),")
        except ValueError as err:
            skipped.append(f"{c.name}: {err}")
    LIST.write_text(
        "# ruff: noqa: E501\n"
        '"""Generated by ``python -m benchmarks.compile_profile --write``: the numba compiles of\n'
        "an analyze of sample_logs/paper_2c_4c.mcap and then of a log without segment\n"
        "metadata and one with lost messages (benchmarks/compile_profile.other_analyses):\n"
        "module, function, argument types, in the order they finished (see\n"
        'camplat_ident._ahead)."""\n\n'
        "COMPILES: tuple[tuple[str, str, str], ...] = (\n" + "\n".join(lines) + "\n)\n"
    )
    ruff = Path(sys.executable).parent / "ruff"  # the project's formatting, if installed
    if ruff.exists():
        subprocess.run([str(ruff), "format", "-q", str(LIST)], check=False)
    print(f"wrote {LIST.relative_to(ROOT)}", file=sys.stderr)
    for text in skipped:
        print(f"not listed: {text}", file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
