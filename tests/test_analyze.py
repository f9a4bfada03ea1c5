"""analyze: from logs to summary, bounds, trajectories, results.mcap, figures and report."""

from __future__ import annotations

import functools
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from camplat_ident.pipeline import AnalysisResult, AnalyzeOptions, analyze_logs
from camplat_ident.simulate.experiment import (
    ExperimentOptions,
    load_bounds,
    load_config,
    run_experiment,
)
from camplat_ident.simulate.log import write_experiment
from cli.main import app
from tests import log_factory as lf
from tests.mcap_decode import decode_topics

SAMPLE = Path(__file__).resolve().parent.parent / "sample_logs" / "paper_2c_4c.mcap"
runner = CliRunner()
PARAMS = ("J", "d", "tau_c", "tau_u")


@pytest.fixture(scope="module")
def sample_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    result = runner.invoke(app, ["analyze", str(SAMPLE), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


@pytest.mark.slow
def test_summary_json_contract(sample_report: Path) -> None:
    text = (sample_report / "summary.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    summary = json.loads(text)
    assert summary["km"] == 0.1
    assert summary["sample_time_s"] == pytest.approx(1e-3)
    labels = [s["label"] for s in summary["segments"]]
    assert labels == ["2c", "4c"]  # from the log's metadata
    for seg in summary["segments"]:
        for key in (
            "label",
            "log",
            "t_start_s",
            "t_end_s",
            "n_samples",
            "estimate",
            "std",
            "bounds",
            "fit",
            "quality",
            "warnings",
        ):
            assert key in seg
        assert set(seg["estimate"]) == set(PARAMS) == set(seg["std"]) == set(seg["bounds"])
        assert seg["n_samples"] == 15000
        truth = seg["truth"]
        for name in PARAMS:
            assert seg["estimate"][name] == pytest.approx(truth[name], rel=0.15)
            assert seg["std"][name] > 0
            if seg["bounds"][name] is None:
                # withheld only for what the motion cannot tell from it, and said so
                assert seg["quality"][name]["confounder"]
                assert any(
                    w.startswith(f"{name} is confounded with") and "no bounds" in w
                    for w in seg["warnings"]
                )
                continue
            lo, hi = seg["bounds"][name]
            assert lo <= truth[name] <= hi, (seg["label"], name)
            assert seg["quality"][name]["excited"] is True
        # the paper's 15 deg motion hardly tells tau_u*cos(phi) from a constant torque (a
        # sensor offset): tau_u's bounds cover one, J's stay within 5 %
        lo, hi = seg["bounds"]["J"]
        assert (hi - lo) / 2 < 0.05 * truth["J"]
        assert any(w.startswith("tau_u is confounded with a constant") for w in seg["warnings"])
        assert 0 < seg["fit"]["relative_torque_error"] < 0.3
        assert seg["fit"]["free_run_rms_error"] < 0.05  # rad over 1 s windows
        assert all(" is confounded with " in w for w in seg["warnings"]), seg["warnings"]
    assert summary["segments"][1]["t_start_s"] == pytest.approx(20.0)


@pytest.mark.slow
def test_example_report_is_reproduced(sample_report: Path) -> None:
    """reports/paper_2c_4c/summary.json is what analyze makes from the sample log."""
    committed = json.loads(
        (SAMPLE.parent.parent / "reports" / "paper_2c_4c" / "summary.json").read_text()
    )
    fresh = json.loads((sample_report / "summary.json").read_text())
    for old, new in zip(committed["segments"], fresh["segments"], strict=True):
        assert old["label"] == new["label"]
        for name in PARAMS:
            assert new["estimate"][name] == pytest.approx(old["estimate"][name], rel=1e-9)
            assert new["std"][name] == pytest.approx(old["std"][name], rel=1e-9)
            assert new["bounds"][name] == pytest.approx(old["bounds"][name], rel=1e-9)


@pytest.mark.slow
def test_bounds_toml_feeds_simulate(sample_report: Path) -> None:
    text = (sample_report / "bounds.toml").read_text()
    assert text.startswith("# Recommended plant-parameter bounds")
    table = tomllib.loads(text)
    assert set(table) == {"2c", "4c"}
    bounds = load_bounds(sample_report / "bounds.toml")
    assert bounds["4c"].J_kgm2[0] < 0.006 < bounds["4c"].J_kgm2[1]
    summary = json.loads((sample_report / "summary.json").read_text())
    assert list(bounds["2c"].tau_c_nm) == summary["segments"][0]["bounds"]["tau_c"]
    assert list(bounds["2c"].tau_u_nm) == summary["segments"][0]["bounds"]["tau_u"]


@pytest.mark.slow
def test_trajectories_and_results_mcap(sample_report: Path) -> None:
    import pandas as pd

    df = pd.read_csv(sample_report / "trajectories.csv", index_col="time_s")
    for column in (
        "segment",
        "theta_0",
        "J_hat",
        "d_hat",
        "tau_c_hat",
        "tau_u_hat",
        "trace_P",
        "error",
        "resets",
        "tau_d_hat",
    ):
        assert column in df.columns
    assert len(df) == 30000
    assert df.index[15000] == pytest.approx(20.0)
    topics = decode_topics(sample_report / "results.mcap")
    est = topics["/camplat_ident/estimates"]
    log = decode_topics(SAMPLE)["/camplat/joint_states"]
    np.testing.assert_array_equal(est["stamp_ns"], log["stamp_ns"])  # the log's time base
    np.testing.assert_allclose(est["j_hat"], df["J_hat"].to_numpy(), rtol=1e-8)


@pytest.mark.slow
def test_results_mcap_keeps_source_log_times_and_exact_epoch_stamps(tmp_path: Path) -> None:
    """An epoch-stamped log with a varying recorder latency: every estimate's header.stamp is
    its sample's stamp to the nanosecond and its log_time its source message's log_time;
    the summary and the bounds ride along in the metadata."""
    sim = lf.experiment(6.0).segments[0].sim
    n = sim.angle_rad.size
    rng = np.random.default_rng(5)
    stamp = 1_765_000_000_123_456_789 + np.arange(n, dtype=np.int64) * 1_000_000
    latency = rng.integers(200_000, 3_000_000, n)  # 0.2-3 ms from sampling to recording
    log = tmp_path / "epoch.mcap"
    lf.joint_state_log(
        log,
        sim.time_s,
        sim.angle_rad,
        sim.current_a,
        metadata={"camplat_ident": {"km": "0.1"}},
        log_time_ns=stamp + latency,
        stamp_ns=stamp,
    )
    out = tmp_path / "out"
    result = runner.invoke(app, ["analyze", str(log), "-o", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    est = decode_topics(out / "results.mcap")["/camplat_ident/estimates"]
    assert est["stamp_ns"].size == n
    order = np.argsort(est["stamp_ns"])
    np.testing.assert_array_equal(est["stamp_ns"][order], stamp)
    np.testing.assert_array_equal(est["log_time_ns"][order], stamp + latency)
    from mcap.reader import make_reader

    with (out / "results.mcap").open("rb") as f:
        meta = {r.name: r.metadata for r in make_reader(f).iter_metadata()}
    assert json.loads(meta["camplat_ident.summary"]["summary.json"]) == json.loads(
        (out / "summary.json").read_text()
    )
    assert meta["camplat_ident.bounds"]["bounds.toml"] == (out / "bounds.toml").read_text()


@pytest.mark.slow
def test_figures_and_report(sample_report: Path) -> None:
    for name in ("parameters.png", "friction_offset.png", "tracking.png", "validation.png"):
        data = (sample_report / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    html = (sample_report / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 5
    # the verdict first, then warnings, results, figures; the log's facts after the results
    order = [html.index(h) for h in ("<h2>Verdict", "<h2>Results per segment", "<h2>Figures")]
    assert order == sorted(order) and html.index("<h2>Logs: facts") > order[-1]
    assert "check-bounds bounds.toml --config 2c" in html
    assert "simulate --out check.mcap --config 4c --bounds bounds.toml" in html
    assert 'src="http' not in html and "<link" not in html  # self-contained
    assert "camplat-ident analyze" in html  # the reproducing command
    assert "/camplat/joint_states" in html and "2c" in html


@pytest.mark.slow
def test_report_lists_each_warning_once_and_says_what_to_do(tmp_path: Path) -> None:
    """A segment that only ramps upwards for 4 s: the verdict withholds its bounds and names
    the experiment that would identify each parameter; every warning appears once."""
    from camplat_ident.report.html import _NEXT_EXPERIMENT

    exp = run_experiment(
        [load_config("2c")], ExperimentOptions(duration_s=4.0, profile="ramp", seed=1)
    )
    log = tmp_path / "short.mcap"
    write_experiment(log, exp)
    out = tmp_path / "out"
    result = runner.invoke(app, ["analyze", str(log), "-o", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    html = (out / "report.html").read_text()
    import html as html_lib

    text = html_lib.unescape(html)
    withheld = [n for seg in summary["segments"] for n, b in seg["bounds"].items() if b is None]
    assert withheld and any(seg["warnings"] for seg in summary["segments"])  # not vacuous
    for seg in summary["segments"]:
        for w in seg["warnings"]:
            assert text.count(f"{seg['label']}: {w}") == 1
        for name, b in seg["bounds"].items():
            if b is None:
                assert _NEXT_EXPERIMENT[name] in text


@pytest.mark.slow
def test_fig3c_shows_both_directions_when_the_log_has_them(tmp_path: Path) -> None:
    from camplat_ident.report import figures

    exp = run_experiment(
        [load_config("2c")], ExperimentOptions(duration_s=12.0, profile="ramp", seed=2)
    )
    log = tmp_path / "ramp.mcap"
    write_experiment(log, exp)
    (seg,) = analyze_logs([log]).segments
    assert {d.sign for d in seg.friction.directions} == {1, -1}
    fig = figures.friction_offset_figure(seg)
    top, below = fig.axes[:2]
    labels = top.get_legend_handles_labels()[1]
    assert "km·I, moving +" in labels and "km·I, moving −" in labels
    assert sum(lab.startswith("model, moving") for lab in labels) == 2
    assert below.get_legend_handles_labels()[1] == ["τ̂d (Kalman)"]  # on its own axis
    assert "g(φ) = cos φ" in top.get_title()
    figures.close(fig)


@pytest.mark.slow
def test_svg_and_dpi(tmp_path: Path) -> None:
    log = tmp_path / "short.mcap"
    write_experiment(log, lf.experiment(6.0))
    sizes = {}
    for dpi in (60, 200):
        out = tmp_path / f"out{dpi}"
        args = ["analyze", str(log), "-o", str(out), "--quiet", "--dpi", str(dpi), "--svg"]
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        for stem in ("parameters", "friction_offset", "validation", "poles"):
            svg = (out / f"{stem}.svg").read_text()
            assert svg.lstrip().startswith("<?xml") and "<svg" in svg
        from PIL import Image

        with Image.open(out / "parameters.png") as image:
            sizes[dpi] = image.size
    assert sizes[200][0] == pytest.approx(sizes[60][0] * 200 / 60, rel=0.02)
    out = tmp_path / "out60"  # a later run without --svg removes the stale SVGs
    assert runner.invoke(app, ["analyze", str(log), "-o", str(out), "--quiet"]).exit_code == 0
    assert not list(out.glob("*.svg"))
    bad = runner.invoke(app, ["analyze", str(log), "-o", str(out), "--dpi", "0"])
    assert bad.exit_code == 2


@pytest.mark.slow
def test_cold_start_and_compare_windows(
    sample_analysis: AnalysisResult, sample_analysis_every_row: AnalysisResult
) -> None:
    """Fig. 2's cold start begins at the default initial guess, as the online object does;
    the compare windows are simulated with the online estimate at their first sample (and
    the current the replay saw: the sample log's ripple taken off)."""
    from camplat_ident import kernel
    from camplat_ident.analysis.fit import compare_windows
    from camplat_ident.estimation.ripple import compensated_current
    from camplat_ident.options import EstimatorOptions

    result, every_row = sample_analysis, sample_analysis_every_row
    guess = EstimatorOptions().rls.initial
    for seg, whole in zip(result.segments, every_row.segments, strict=True):
        assert seg.cold_start is not None
        first = seg.cold_start.outputs[0, kernel.OUT_J : kernel.OUT_J + 4]
        np.testing.assert_allclose(first, guess.as_array(), rtol=1e-12)
        assert len(seg.compare) == 3
        w = seg.compare[1]
        p = whole.replay.outputs[w.start - 1, kernel.OUT_J : kernel.OUT_J + 4]
        length = w.measured.size
        # the fit measures see the current with the batch fit's ripple taken off
        assert seg.batch is not None and seg.batch.ripple is not None
        current = compensated_current(
            seg.current_a, seg.angle_rad, seg.batch.ripple, seg.axis.km_nm_per_a
        )
        again = compare_windows(
            p,
            seg.axis.km_nm_per_a,
            seg.angle_rad,
            current,
            sample_time_s=seg.axis.sample_time_s,
            offset_cos=True,
            starts=np.array([w.start]),
            length=length,
            cutoff_hz=seg.batch.noise_cutoff_hz if seg.batch else 20.0,
        )
        np.testing.assert_array_equal(again[0].simulated, w.simulated)
        np.testing.assert_array_equal(w.measured, seg.angle_rad[w.start :][:length])
        resid = seg.residual
        assert resid is not None and resid.acf[0] == pytest.approx(1.0)
        assert resid.band == pytest.approx(2.576 / math.sqrt(resid.n_samples))


def test_python_api_dataframes(sample_analysis: AnalysisResult) -> None:
    result = sample_analysis
    table = result.to_dataframe()
    assert list(table.index) == ["2c", "4c"]
    assert table.loc["4c", "J"] == pytest.approx(0.006, rel=0.1)
    assert table.loc["2c", "J_min"] < 0.002 < table.loc["2c", "J_max"]
    traj = result.trajectories()
    assert set(traj["segment"]) == {"2c", "4c"}


@pytest.mark.slow
def test_bounds_contain_the_truth_over_seeds(tmp_path: Path) -> None:
    """The recommended-bounds rule (docs/estimators.md) on simulated logs of several seeds."""
    widths = []
    for seed in (11, 12, 13):
        exp = run_experiment(
            [load_config("2c"), load_config("4c")], ExperimentOptions(duration_s=15.0, seed=seed)
        )
        path = tmp_path / f"s{seed}.mcap"
        write_experiment(path, exp)
        for seg, truth_seg in zip(analyze_logs([path]).segments, exp.segments, strict=True):
            truth = truth_seg.config.plant.params.as_array()
            for j, name in enumerate(PARAMS):
                b = seg.bounds[name]
                assert b is not None
                assert b[0] <= truth[j] <= b[1], (seed, seg.label, name, b, truth[j])
                if name != "tau_u":
                    widths.append((b[1] - b[0]) / 2 / abs(truth[j]))
            # tau_u: the 15 deg motion hardly tells it from a constant torque (a sensor
            # offset); its bounds cover one and say so, within twice max(|tau_u|, |tau_c|)
            assert any(w.startswith("tau_u is confounded with") for w in seg.warnings)
            lo, hi = seg.bounds["tau_u"]  # type: ignore[misc]
            assert (hi - lo) / 2 <= 2.2 * max(abs(truth[3]), abs(truth[2]))
    assert max(widths) < 0.8  # no wider than needed: below 80 % of the value
    assert np.median(widths) < 0.3


@pytest.mark.slow
def test_float64_topics_with_alignment_units_and_km(tmp_path: Path) -> None:
    exp = lf.experiment(8.0, seed=4)
    path = tmp_path / "f64.mcap"
    # current at half the rate and in mA, angle in degrees; no header: publish time
    lf.float64_topics(path, exp, current_every=2, angle_scale=180 / math.pi, current_scale=1e3)
    result = runner.invoke(
        app,
        [
            "analyze",
            str(path),
            "--angle",
            "/encoder/angle.data",
            "--current",
            "/motor/current.data",
            "--angle-unit",
            "deg",
            "--current-unit",
            "mA",
            "--km",
            "0.1",
            "--out",
            str(tmp_path / "out"),
            "--label",
            "bench",
        ],
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    seg = summary["segments"][0]
    assert seg["label"] == "bench"
    assert summary["logs"][0]["time_source"] == "publish"
    assert summary["sample_time_s"] == pytest.approx(1e-3)
    errors = lf.truth_errors(seg["estimate"], exp)
    assert errors[0] < 0.1
    assert not (tmp_path / "out" / "tracking.png").exists()  # no reference given


@pytest.mark.slow
@pytest.mark.parametrize(
    ("writer", "angle", "current"),
    [
        (
            lf.two_joint_states,
            "/platform/joint_states.position[yaw]",
            "/platform/joint_states.effort[yaw]",
        ),
        (
            lf.dynamic_joint_states,
            "/dynamic_joint_states.interface_values[yaw].values[position]",
            "/dynamic_joint_states.interface_values[yaw].values[effort]",
        ),
        (lf.json_topics, "/motor/state.angle", "/motor/state.current"),
        (lf.protobuf_topics, "/motor/pb.angle", "/motor/pb.current"),
        (lf.protobuf_joint_states, "/joints_pb.position[yaw]", "/joints_pb.effort[yaw]"),
    ],
    ids=["jointstate-by-name", "dynamic-joint-state", "json", "protobuf", "protobuf-joints"],
)
def test_encodings_and_selectors(tmp_path: Path, writer: object, angle: str, current: str) -> None:
    exp = lf.experiment(8.0, seed=6)
    path = tmp_path / "log.mcap"
    writer(path, exp)  # type: ignore[operator]
    result = analyze_logs([path], AnalyzeOptions(angle=angle, current=current, km=0.1))
    assert len(result.segments) == 1
    est = result.segments[0].estimate
    assert lf.truth_errors(est, exp)[0] < 0.1
    direct = run_sim_replay(exp)
    assert est["J"] == pytest.approx(direct, rel=1e-6)


def run_sim_replay(exp: object) -> float:
    from camplat_ident.analysis.assess import assess_segment
    from camplat_ident.pipeline import AnalyzeOptions

    seg = exp.segments[0]  # type: ignore[attr-defined]
    sim = seg.sim
    a = assess_segment(
        "x",
        "x",
        time_s=sim.time_s,
        angle_rad=sim.angle_rad,
        current_a=sim.current_a,
        reference_rad=None,
        axis=exp.axis,
        options=AnalyzeOptions().estimator_options(),
    )
    return a.estimate["J"]


def test_ambiguous_log_lists_candidates(tmp_path: Path) -> None:
    path = tmp_path / "f64.mcap"
    lf.float64_topics(path, lf.experiment(2.0))
    result = runner.invoke(app, ["analyze", str(path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1
    line = result.stderr.strip().splitlines()[-1]
    assert line.startswith("error: ") and "/encoder/angle.data" in line
    assert "--angle" in line and "camplat-ident analyze" in line


def test_km_required_without_metadata(tmp_path: Path) -> None:
    path = tmp_path / "f64.mcap"
    lf.float64_topics(path, lf.experiment(2.0))
    result = runner.invoke(
        app,
        [
            "analyze",
            str(path),
            "--angle",
            "/encoder/angle.data",
            "--current",
            "/motor/current.data",
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert result.exit_code == 1
    assert "--km" in result.stderr


def test_suspicious_units_warn(tmp_path: Path) -> None:
    path = tmp_path / "f64.mcap"
    lf.float64_topics(path, lf.experiment(6.0), angle_scale=180 / math.pi * 30, current_scale=1e4)
    result = analyze_logs(
        [path], AnalyzeOptions(angle="/encoder/angle.data", current="/motor/current.data", km=0.1)
    )
    text = " ".join(result.warnings)
    assert "--angle-unit deg" in text and "--current-unit mA" in text


@pytest.mark.slow
def test_report_escapes_text_from_the_log(tmp_path: Path) -> None:
    exp = lf.experiment(4.0)
    sim = exp.segments[0].sim
    topic = "<script>alert(1)</script>"
    path = tmp_path / "evil.mcap"
    lf.joint_state_log(
        path,
        sim.time_s,
        sim.angle_rad,
        sim.current_a,
        topic=topic,
        metadata={"camplat_ident": {"km": "0.1", "note": "<b>x</b>"}},
    )
    out = tmp_path / "out"
    result = runner.invoke(
        app, ["analyze", str(path), "--out", str(out), "--label", "<img src=x onerror=alert(2)>"]
    )
    assert result.exit_code == 0, result.output
    html = (out / "report.html").read_text()
    assert "<script>alert(1)</script>" not in html
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in html
    assert "<img src=x" not in html and "<b>x</b>" not in html


@pytest.mark.slow
def test_failed_run_keeps_previous_outputs(sample_report: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    for f in sample_report.iterdir():
        (out / f.name).write_bytes(f.read_bytes())
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    result = runner.invoke(
        app,
        [
            "analyze",
            str(SAMPLE),
            "--angle",
            "/camplat/joint_states.nope",
            "--current",
            "/camplat/joint_states.effort[yaw]",
            "--out",
            str(out),
        ],
    )
    assert result.exit_code == 1
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before


@pytest.mark.slow
def test_progress_and_quiet(tmp_path: Path) -> None:
    loud = runner.invoke(app, ["analyze", str(SAMPLE), "--out", str(tmp_path / "a")])
    assert "replaying 2c" in loud.stderr
    quiet = runner.invoke(app, ["analyze", str(SAMPLE), "--out", str(tmp_path / "b"), "--quiet"])
    assert quiet.exit_code == 0 and quiet.stderr == ""


def test_info_shows_topics_and_selectors() -> None:
    result = runner.invoke(app, ["info", str(SAMPLE)])
    assert result.exit_code == 0
    out = result.stdout
    assert "/camplat/joint_states" in out and "sensor_msgs/msg/JointState" in out
    assert "30000" in out and "1000.0" in out
    assert "--angle '/camplat/joint_states.position[yaw]'" in out
    assert "metadata camplat_ident.truth" in out


@pytest.mark.slow
def test_not_identifiable_when_at_rest(tmp_path: Path) -> None:
    exp = lf.experiment(3.0)
    sim = exp.segments[0].sim
    path = tmp_path / "rest.mcap"
    still = np.zeros_like(sim.angle_rad)
    lf.joint_state_log(path, sim.time_s, still, still + 0.05)
    result = analyze_logs([path], AnalyzeOptions(km=0.1))
    seg = result.segments[0]
    assert all(seg.bounds[name] is None for name in PARAMS)
    assert all(not seg.quality.parameters[name].excited for name in PARAMS)
    assert any("not identifiable" in w for w in seg.warnings)
    out = tmp_path / "out"
    from camplat_ident.report.outputs import write_outputs

    write_outputs(result, out)
    # no bounds, only the sample time the stability check reads
    assert tomllib.loads((out / "bounds.toml").read_text()) == {"config-1": {"sample_time_s": 1e-3}}


@pytest.mark.slow
def test_several_logs_jitter_and_dropped_samples(tmp_path: Path) -> None:
    exp_a = run_experiment([load_config("2c")], ExperimentOptions(duration_s=8.0, seed=21))
    exp_b = run_experiment(
        [load_config("4c")], ExperimentOptions(duration_s=8.0, seed=22, jitter_s=3e-4)
    )
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_experiment(a, exp_a)
    write_experiment(b, exp_b)
    # on log times (jittered) instead of header stamps; drop a few messages from the first log
    result = analyze_logs([a, b], AnalyzeOptions(time_source="log"))
    assert [s.label for s in result.segments] == ["2c", "4c"]
    assert [s.log for s in result.segments] == [str(a), str(b)]
    facts_b = result.logs[1]
    assert facts_b.time_source == "log"
    assert result.segments[1].facts["jitter_s"] > 1e-4
    for seg, exp in zip(result.segments, (exp_a, exp_b), strict=True):
        assert lf.truth_errors(seg.estimate, exp)[0] < 0.1
    sim = exp_a.segments[0].sim
    keep = np.ones(sim.angle_rad.size, dtype=bool)
    keep[3000:3040] = False  # 40 ms of lost messages
    lossy = tmp_path / "lossy.mcap"
    lf.joint_state_log(lossy, sim.time_s[keep], sim.angle_rad[keep], sim.current_a[keep])
    seg = analyze_logs([lossy], AnalyzeOptions(km=0.1)).segments[0]
    assert seg.facts["dropped_samples"] == 40
    assert seg.replay.counters.n_nonfinite == 40
    assert any("40 dropped samples" in w for w in seg.warnings)
    assert lf.truth_errors(seg.estimate, exp_a)[0] < 0.1


@pytest.mark.slow
def test_parallel_run_equals_serial_and_folders_expand(tmp_path: Path) -> None:
    folder = tmp_path / "logs"
    folder.mkdir()
    for i, cfg in enumerate(("2c", "4c", "2c")):
        exp = run_experiment([load_config(cfg)], ExperimentOptions(duration_s=5.0, seed=40 + i))
        write_experiment(folder / f"run{i}.mcap", exp)
    serial = analyze_logs([folder], jobs=1)
    parallel = analyze_logs([folder], jobs=2)
    assert [s.log for s in serial.segments] == [str(folder / f"run{i}.mcap") for i in range(3)]
    assert json.dumps(serial.summary(), default=str) == json.dumps(parallel.summary(), default=str)
    for a, b in zip(serial.segments, parallel.segments, strict=True):
        np.testing.assert_array_equal(a.replay.outputs, b.replay.outputs)


@pytest.mark.slow
def test_kept_rows_do_not_change_the_statistics(sample_analysis_every_row: AnalysisResult) -> None:
    """Decimating the kept trajectories (long logs) leaves every number of the summary as it
    is: the statistics see every sample, block by block."""
    full = sample_analysis_every_row
    few = analyze_logs([SAMPLE], AnalyzeOptions(max_rows=1000))
    for a, b in zip(full.segments, few.segments, strict=True):
        assert a.replay.outputs.shape[0] == a.time_s.size
        assert b.replay.outputs.shape[0] <= 1001
        np.testing.assert_array_equal(b.replay.outputs, a.replay.outputs[b.replay.sample_index])
        assert a.summary_entry() == b.summary_entry()


@pytest.mark.slow
@settings(max_examples=5, deadline=None)
@given(log10_factor=st.floats(min_value=-4.0, max_value=4.0))
def test_km_multiplies_every_estimate_and_bound(log10_factor: float) -> None:
    """The same log with km k times larger: J, d, tau_c, tau_u, their std and bounds all k
    times larger, the replay's as the batch fit's (units only: nothing else may change)."""
    factor = 10.0**log10_factor
    base = _km_result(0.1)
    scaled = _km_result(0.1 * factor)
    for a, b in zip(base.segments, scaled.segments, strict=True):
        assert a.batch is not None and b.batch is not None
        for j, name in enumerate(PARAMS):
            assert b.estimate[name] == pytest.approx(factor * a.estimate[name], rel=1e-6)
            assert b.std[name] == pytest.approx(factor * a.std[name], rel=1e-6)
            assert b.batch.p[j] == pytest.approx(factor * a.batch.p[j], rel=1e-6)
            lo_a, hi_a = a.bounds[name] or (math.nan, math.nan)
            lo_b, hi_b = b.bounds[name] or (math.nan, math.nan)
            assert lo_b == pytest.approx(factor * lo_a, rel=1e-6, abs=1e-12 * factor)
            assert hi_b == pytest.approx(factor * hi_a, rel=1e-6)
        assert a.quality.n_updates == b.quality.n_updates


@functools.cache
def _km_result(km: float) -> AnalysisResult:
    return analyze_logs([SAMPLE], AnalyzeOptions(km=km))


@pytest.mark.slow
def test_model_export_and_the_python_control_conversion(tmp_path: Path) -> None:
    """analyze --export writes the documented layout; the linear part is km/(J s^2 + d s),
    checked against python-control's own conversion of the StateSpace."""
    import control

    model = tmp_path / "model.json"
    result = runner.invoke(
        app, ["analyze", str(SAMPLE), "-o", str(tmp_path / "r"), "--export", str(model), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(model.read_text())
    assert doc["layout"] == "camplat-ident model 1"
    seg_doc = doc["segments"][0]
    assert set(seg_doc["models"]) == {"replay", "batch"}
    J = seg_doc["models"]["replay"]["parameters"]["J"]
    d = seg_doc["models"]["replay"]["parameters"]["d"]
    assert seg_doc["models"]["replay"]["transfer_function"]["den"] == [J, d, 0.0]
    seg = _km_result(0.1).segments[0]
    tf = control.ss2tf(seg.to_control())
    num, den = np.ravel(tf.num[0][0]), np.ravel(tf.den[0][0])
    # ss2tf may leave a leading coefficient of round-off size (-8.9e-16 s + 47.7)
    num = np.trim_zeros(np.where(np.abs(num) < 1e-12 * np.abs(num).max(), 0.0, num), "f")
    np.testing.assert_allclose(num / den[0], [0.1 / seg.estimate["J"]], rtol=1e-9)
    np.testing.assert_allclose(
        den / den[0], [1.0, seg.estimate["d"] / seg.estimate["J"], 0.0], rtol=1e-9, atol=1e-12
    )
    assert control.ss2tf(seg.to_control("batch")).den[0][0][1] == pytest.approx(
        seg.batch.p[1] / seg.batch.p[0], rel=1e-9
    )


def test_batch_start_takes_the_unit_information_prior() -> None:
    """The replay started from the batch fit has P0 = diag(1/E[phi_i^2]) of the aligned row
    (-v, I, -sgn, -cos): E from the batch fit's column RMS and the current's (torque over
    km); the same for any km (scaled torque and km), p0*I for the paper's form."""
    from camplat_ident.analysis.assess import ASSESSMENT, batch_start
    from camplat_ident.estimation.batch import BatchEstimate
    from camplat_ident.model import RegressionForm
    from camplat_ident.options import EstimatorOptions, RlsOptions

    def batch(k: float) -> BatchEstimate:
        p = np.array([2e-3, 1e-2, 1e-2, -1e-2]) * k
        cov = np.diag((0.01 * p) ** 2)
        return BatchEstimate(
            p=p,
            cov=cov,
            p_ls=p,
            cov_ls=cov,
            method="LS",
            cutoff_hz=20.0,
            n_samples=10000,
            n_fitted=8000,
            relative_torque_error=0.1,
            torque_rms_error=0.002 * k,  # km I_f has an RMS of 0.02 k
            condition_number=10.0,
            correlation_samples=1.0,
            regressor_rms=np.array([50.0, 2.0, 0.9, 0.7]),
            rest_speed=0.01,
        )

    expected = 1.0 / np.array([2.0, 0.2, 0.9, 0.7]) ** 2
    for k in (1.0, 7.0):
        started = batch_start(EstimatorOptions(), batch(k), ASSESSMENT, 1e-3, 0.1 * k)
        assert started is not None and started.rls.p0_diag is not None
        np.testing.assert_allclose(started.rls.p0_diag, expected, rtol=1e-12)
    paper = EstimatorOptions(rls=RlsOptions(form=RegressionForm.PAPER))
    started = batch_start(paper, batch(1.0), ASSESSMENT, 1e-3, 0.1)
    assert started is not None and started.rls.p0_diag is None
    # one segment is one axis: no covariance modification and no reset detector
    assert started.rls.q == 0.0 and not started.reset.enabled
    assert EstimatorOptions().reset.enabled  # the online object keeps it


@pytest.mark.slow
def test_an_unphysical_batch_fit_is_not_used(monkeypatch: pytest.MonkeyPatch) -> None:
    """A batch fit with J <= 0 (sweep seed 146: J -182 % at a 7.9 Hz cut-off) is no reference:
    it is reported in a warning, the segment has no batch entry, and neither the replay's start
    nor the configuration's estimate is taken from it."""
    import dataclasses

    import camplat_ident.analysis.assess as assess

    real = assess.batch_estimate

    def negative_inertia(*args: object, **kwargs: object) -> object:
        est = real(*args, **kwargs)  # type: ignore[arg-type]
        assert est is not None
        p = est.p.copy()
        p[0] = -p[0]
        return dataclasses.replace(est, p=p)

    monkeypatch.setattr(assess, "batch_estimate", negative_inertia)
    result = analyze_logs([SAMPLE], AnalyzeOptions())
    for seg, config in zip(result.segments, result.configurations, strict=True):
        assert seg.batch is None
        assert any("not physical" in w for w in seg.warnings)
        assert seg.estimate["J"] > 0 and config.estimate["J"] > 0


@pytest.fixture(scope="module")
def two_labelled_configs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A log whose metadata labels two configurations, 2c then 4c."""
    exp = run_experiment(
        [load_config("2c"), load_config("4c")], ExperimentOptions(duration_s=6.0, seed=5)
    )
    log = tmp_path_factory.mktemp("labels") / "two.mcap"
    write_experiment(log, exp)
    return log


def test_a_repeated_label_is_a_usage_error(
    two_labelled_configs: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--label a --label a would name two configurations a: two [a] tables, invalid TOML."""
    from camplat_ident.errors import OptionError
    from cli.main import main

    out = tmp_path / "out"
    args = ["analyze", str(two_labelled_configs), "-o", str(out), "--quiet"]
    assert main([*args, "--label", "a", "--label", "a"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "--label" in lines[0]
    assert "a given more than once" in lines[0]
    assert not out.exists()  # refused before anything was read or written
    with pytest.raises(OptionError, match="more than once"):  # the library refuses it too
        AnalyzeOptions(labels=("a", "b", "a"))


@pytest.mark.slow
def test_a_label_that_is_another_configurations_metadata_label_is_reported(
    two_labelled_configs: Path, tmp_path: Path
) -> None:
    """--label 4c names the first configuration (2c in the metadata) 4c, which the metadata
    gives the second: an error that says so, and no bounds.toml with two [4c] tables."""
    out = tmp_path / "out"
    args = ["analyze", str(two_labelled_configs), "-o", str(out), "--quiet", "--label", "4c"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --label 4c"), result.output
    assert "metadata" in lines[0]
    assert not (out / "bounds.toml").exists()


@pytest.mark.slow
def test_labels_that_swap_the_metadata_labels_give_valid_toml(
    two_labelled_configs: Path, tmp_path: Path
) -> None:
    """Labels in another order than the metadata's are unique: a bounds.toml tomllib reads,
    one table per configuration, named in order of first appearance."""
    out = tmp_path / "out"
    args = ["analyze", str(two_labelled_configs), "-o", str(out), "--quiet"]
    result = runner.invoke(app, [*args, "--label", "4c", "--label", "2c"])
    assert result.exit_code == 0, result.output
    bounds = tomllib.loads((out / "bounds.toml").read_text())
    assert list(bounds) == ["4c", "2c"]
    assert bounds["4c"]["J"][1] < bounds["2c"]["J"][0]  # the first (2c's truth) is lighter
