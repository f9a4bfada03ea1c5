"""Bounds on axes the model does not fit, from the independent mismatch generator
(benchmarks/mismatch_sweep.py, written by a helper who did not write the estimator).

The oracle is the generator's physical truth. The rule before the torques the model lacks
were inferred (p_batch +- (4 std + r |p|), widened to the replayed estimate, r = max(3 %,
1.25 x relative torque error)) is written out here from its documentation, so that the test
shows what it missed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import pytest

from benchmarks import mismatch_sweep as ms
from camplat_ident.pipeline import AnalyzeOptions, analyze_logs
from camplat_ident.results import SegmentAnalysis

pytestmark = pytest.mark.slow  # each test simulates and analyses a log (10-30 s)


def _old_rule(seg: SegmentAnalysis, j: int, name: str) -> tuple[float, float]:
    b = seg.batch
    assert b is not None
    r = max(0.03, 1.25 * b.relative_torque_error)
    h = 4.0 * float(b.std[j]) + r * abs(float(b.p[j]))
    return min(b.p[j] - h, seg.estimate[name]), max(b.p[j] + h, seg.estimate[name])


def test_a_low_order_ripple_over_a_short_span_is_covered(tmp_path: Path) -> None:
    """A ripple of 36 % of tau_c at one cycle per turn, over half its period (200 Hz random
    steps): least squares puts part of it into tau_u, and the rule before gave tau_u a box
    that excluded the truth. Now every bound holds it, and tau_u's warning names the
    confounder and the experiment that separates it."""
    case = ms.low_order_ripple_case(2)
    path = tmp_path / "ripple.mcap"
    ms.write_mcap(case, path)
    result = analyze_logs([path], AnalyzeOptions(km=case.base.km))
    assert len(result.segments) == 1
    seg = result.segments[0]
    truth = case.truth()
    names = seg.offset_model.names
    for name in names:
        bounds = seg.bounds[name]
        assert bounds is not None, name
        assert bounds[0] <= truth[name] <= bounds[1], (name, bounds, truth[name])
    j = names.index("tau_u")
    lo, hi = _old_rule(seg, j, "tau_u")
    assert not lo <= truth["tau_u"] <= hi  # the rule before excluded it
    warning = next(w for w in seg.warnings if w.startswith("tau_u is confounded with"))
    assert "To narrow them" in warning
    # the allowance is in torque units: beyond the rule before's r |tau_u| on both sides
    below, above = seg.quality.parameters["tau_u"].model_allowance  # type: ignore[misc]
    b = seg.batch
    assert b is not None
    r = max(0.03, 1.25 * b.relative_torque_error)
    assert math.isfinite(below + above)
    assert min(below, above) > 2.0 * r * abs(float(b.p[j]))


@pytest.mark.parametrize(
    "make", [lambda: ms.low_order_ripple_case(2), lambda: ms.draw_case(14)], ids=["steps", "paper"]
)
def test_one_configuration_is_not_split_at_a_change(
    make: Callable[[], ms.MismatchCase], tmp_path: Path
) -> None:
    """One set of parameters throughout, with torque the model lacks: a low-order ripple
    over less than a period (random steps), and a ripple with a lagging current under the
    paper's alternating squares and ramps, where the change detector's regression sees the
    ripple differently in the two kinds of motion and cut the log at every switch. The
    segments' estimates agree within their uncertainty, so the log stays one segment."""
    case = make()
    path = tmp_path / "one.mcap"
    ms.write_mcap(case, path)
    result = analyze_logs([path], AnalyzeOptions(km=case.base.km))
    assert [s.split_reason for s in result.segments] == ["start"]
    assert len(result.configurations) == 1
