"""A subset of the held-out sweep (benchmarks/bench_accuracy.py) in the test suite.

Logs of axes made by the independent generator ``benchmarks/axis_sweep.py`` (not by the
package's simulator), analysed with only km given, as a user would: the batch estimate within J
5 % and the others 10 %, every recommended bound containing the truth (or withheld with what it
is confounded with named), the replay finite and without a divergence restart. Seeds 3 and 17
are tuning cases, 38 and 53 held out; 54 is a harmonic axis (an unbalance at a phase:
``--offset-model harmonic``, tau_v scored too). Seeds 5 and 27 are two the batch fit missed: 5
(harmonic, steps with stiction and a current limit; the IV estimate along a nearly collinear
sgn(v), cos, v was noise, J +140 %: least squares is kept when an IV std is above 5 times the
LS one) and 27 (the paper's profile, 14-bit: the Butterworth velocity's wrong signs near
reversals and the sampled timing they made the residual prefer gave J -10 %, d -10 %). Seed 77
(a chirp driven into its current limit thousands of times, 12-bit) had no batch fit (the
saturated samples' margins left too few) and, with the replay's gate taking none of its
samples, no bounds for tau_c and tau_u (the direction test read the replay's updates only). The
replay itself is checked on eleven axes it used to miss (one harmonic, one with ripple).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import axis_sweep
from benchmarks.bench_accuracy import LIMITS, relative_errors
from camplat_ident.model import OffsetModel
from camplat_ident.pipeline import AnalyzeOptions, analyze_logs
from camplat_ident.results import SegmentAnalysis


def _bounded_or_withheld_with_its_confounder(
    seg: SegmentAnalysis, name: str, truth: dict[str, float]
) -> None:
    """The parameter's bounds contain the truth, or it is withheld with a warning that names
    what the motion cannot tell it from."""
    bounds = seg.bounds[name]
    if bounds is None:
        assert any(w.startswith(name) and "confounded with" in w for w in seg.warnings), name
    else:
        assert bounds[0] <= truth[name] <= bounds[1], (name, bounds, truth[name])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 17, 38, 53, 54, 5, 27, 77])
def test_an_axis_we_did_not_simulate(seed: int, tmp_path: Path) -> None:
    case = axis_sweep.draw_case(seed)
    log = tmp_path / f"axis-{seed}.mcap"
    axis_sweep.write_mcap(case, log)
    offset = {"const": OffsetModel.CONST, "harmonic": OffsetModel.HARMONIC}.get(
        case.offset_model, OffsetModel.COS
    )
    result = analyze_logs([log], AnalyzeOptions(km=case.km, offset_model=offset))
    (seg,) = result.segments
    truth = case.truth()
    assert seg.batch is not None
    errors = relative_errors(seg.batch.summary()["estimate"], truth)  # type: ignore[arg-type]
    assert set(errors) == set(offset.names)
    for name in offset.names:
        assert abs(errors[name]) <= LIMITS[name], (name, errors)
        _bounded_or_withheld_with_its_confounder(seg, name, truth)
    assert seg.bounds["J"] is not None
    assert seg.replay.counters.n_divergences == 0
    assert result.sample_time_s == pytest.approx(1.0 / case.rate_hz, rel=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [9, 31, 7, 10, 0, 35, 52, 106, 133, 146, 240])
def test_the_replay_on_axes_it_missed(seed: int, tmp_path: Path) -> None:
    """The replayed pipeline itself within the targets on eleven axes it missed.

    Seeds 9 (tuning; the paper's profile at 500 Hz) and 31 (held out; 100 Hz steps): torque
    mostly Coulomb friction, where J ran to twice the truth (the trust box's edge) while the
    Kalman disturbance noise and the gate's rest speed were the camera platform's (J +96 %
    and +20 %). Seeds 7 (tuning; the paper's profile at 2 kHz, J = 8e-4 kg m^2) and 10
    (tuning; 250 Hz steps, J = 4e-4): small-inertia axes whose step transients last a few
    tens of ms; with the input filter running through rests and reversals and a fixed 50 ms
    hold-off, the rows offered were the transients' tails, carrying the residual of
    set-valued friction samples (J +26 % and +60 %). Started from the batch fit, the gate now
    restarts the filter after every gated sample, holds off for its settling time only and
    checks sgn(v) against each row's own displacement. Seed 0 (tuning; the paper's profile at
    500 Hz, J = 1.2e-4 kg m^2, stiction): one sample of Coulomb friction changes its speed by
    2.5 rad/s, the Kalman feedforward's deadband, inside which the velocity estimate chattered
    and flipped sign while the axis decelerated (J +34 %); the gate now takes that speed as a
    rest. Seed 35 (held out; a harmonic axis, a slow chirp): with the covariance modification
    (13) the replay was a sliding window over the chirp's end (J +8 %, tau_u +16 %); started
    from the batch fit it runs without it. Seed 52 (1 kHz steps, J = 1.1e-4 kg m^2, a ripple
    of 3.9 % of tau_c at 9 per rad over 0.52 rad of motion): the ripple was a fixed function
    of the step transients' regressors (J -9.3 %); the batch fit now finds it and the replay
    runs on the current without it. Seed 106 (29 s of 100 Hz steps): the cut-off's spectrum,
    smoothed over two bins of its coarse grid, ended at a dip between the steps' lines (4.1
    Hz instead of 6.9: J +13.9 %). Seed 133 (1 kHz steps, stamp jitter): a sample misplaced
    by its stamp fired the reset detector 14 s in, and the RLS after it ended at J +6.4 %;
    started from the batch fit the replay runs without it (one segment is one axis). Seeds
    146 (500 Hz steps, 13 bits) and 240 (100 Hz steps, 12 bits): the spectrum's cut-off (7.9
    and 5.1 Hz) was near the closed loop's bandwidth and the batch fit there had J < 0 and
    J +65 % (the replay J +332 % and +66 %); the fits at higher cut-offs are simulated against
    the log and the better one taken (batch module docstring, step 8)."""
    case = axis_sweep.draw_case(seed)
    log = tmp_path / f"axis-{seed}.mcap"
    axis_sweep.write_mcap(case, log)
    offset = {"const": OffsetModel.CONST, "harmonic": OffsetModel.HARMONIC}.get(
        case.offset_model, OffsetModel.COS
    )
    result = analyze_logs([log], AnalyzeOptions(km=case.km, offset_model=offset))
    seg = max(result.segments, key=lambda s: s.time_s.size)
    errors = relative_errors(seg.estimate, case.truth())
    assert set(errors) == set(offset.names)
    for name in offset.names:
        assert abs(errors[name]) <= LIMITS[name], (name, errors)
    assert seg.replay.counters.n_divergences == 0


@pytest.mark.slow
def test_an_axis_whose_log_ties_its_parameters_is_warned_and_bounded_honestly(
    tmp_path: Path,
) -> None:
    """Seed 218 (harmonic steps, a ripple of 5 % of tau_c, 33 s): the batch fit's five
    parameters are correlated to 0.9999 (J, d and tau_u move up where tau_c and tau_v move
    down, at every cut-off); the replay is J +11 %. The segment says so, and every bound, as
    wide as that makes it, contains the truth."""
    case = axis_sweep.draw_case(218)
    log = tmp_path / "axis-218.mcap"
    axis_sweep.write_mcap(case, log)
    result = analyze_logs([log], AnalyzeOptions(km=case.km, offset_model=OffsetModel.HARMONIC))
    seg = max(result.segments, key=lambda s: s.time_s.size)
    tied = [w for w in seg.warnings if "only together" in w]
    assert len(tied) == 1 and "J +-" in tied[0], seg.warnings
    truth = case.truth()
    for name in OffsetModel.HARMONIC.names:
        _bounded_or_withheld_with_its_confounder(seg, name, truth)
