"""The experiment design (camplat_ident.design.excite) checked by the independent oracle.

A few short (20 s) cases of ``benchmarks/bench_excite.py``: each axis is drawn by the
independent generator ``benchmarks/axis_sweep.py`` (held-out seeds), the experiment is designed
from its true parameters within the limits an engineer would type, and the designed reference
runs through the generator's own closed loop (its PID, prefilter, sensors, stamps); the log is
analysed with only km and the offset model given. The checks are the benchmark's: the design's
own closed loop inside the angle range, speed and current; the batch estimate within J 2 %,
the others 5 %; bounds for every parameter, each containing the truth; each batch std within a
factor STD_SCATTER of the predicted one and their median within STD_BIAS (not scored on a
noise-free axis, whose prediction the typed noise floor sets). The benchmark scores the issue's
factor 1.5 over many axes; one log's std scatters about its expectation (J's over five noise
seeds of one design spans a factor 5 on an axis whose current chatters), so a single log is
held to 3 for each parameter, and the prediction's bias, which moves every parameter's ratio
the same way, to 2 for their median (seed 316: ratios 1.3-2.1, median 1.6; the independent
PID loop identifies a little less than the design's own loop predicts).
"""

from __future__ import annotations

import statistics
from pathlib import Path

import pytest

from benchmarks.bench_excite import LIMITS, run_case

pytestmark = pytest.mark.slow

DURATION_S = 20.0
STD_SCATTER = 3.0
STD_BIAS = 2.0


@pytest.mark.parametrize("seed", [309, 303, 316])
def test_the_design_keeps_its_promises_on_an_independent_loop(seed: int, tmp_path: Path) -> None:
    row = run_case("axis", seed, DURATION_S, cache=tmp_path, exact_duration=True)
    assert row.status == "ok", row.message
    # the design's own closed loop (its controller) inside every limit
    assert row.design_room >= 0.0, row.design_room
    assert row.design_speed <= 1.0, row.design_speed
    assert row.design_current <= 1.0, row.design_current
    assert row.checks["limits"]
    # the independent log's batch estimate and bounds
    assert set(row.errors) == set(row.names)
    for name in row.names:
        assert abs(row.errors[name]) <= LIMITS[name], (name, row.errors)
        assert row.given[name], (name, "no bounds")
        assert row.contain[name], (name, "bounds miss the truth")
    # the predicted std: within the scatter of one log (where the case's noise sets it)
    if row.noise_free:
        assert "std" not in row.checks
        return
    off = {k: r for k, r in row.ratios.items() if not 1.0 / STD_SCATTER <= r <= STD_SCATTER}
    assert not off, off
    bias = statistics.median(row.ratios.values())
    assert 1.0 / STD_BIAS <= bias <= STD_BIAS, row.ratios
