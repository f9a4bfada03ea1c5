"""Configurations over several logs: grouped by label, else by the consistency of their
estimates; logs from the independent generator (benchmarks/continuous_logs.py)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from benchmarks import continuous_logs as cl
from camplat_ident.analysis.configurations import agree
from camplat_ident.errors import OptionError
from camplat_ident.pipeline import AnalyzeOptions, analyze_logs
from cli.main import app

pytestmark = pytest.mark.slow  # every test here takes > 3 s (docs/testing.md)

PARAMS = ("J", "d", "tau_c", "tau_u")
Logs = tuple[list[Path], list[dict[str, float]]]


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Logs:
    """The generator's three logs of one axis: A only, B only, and A, a rest, B (20 s of
    motion each); the truths of A and B."""
    out = tmp_path_factory.mktemp("configs")
    cases = cl.three_logs(3, phase_s=20.0, rest_s=5.0)
    paths = []
    for case in cases:
        paths.append(out / f"{case.name}.mcap")
        cl.write_case(case, paths[-1])
    return paths, [cl.truth(cases[0])[0], cl.truth(cases[1])[0]]


def test_two_configurations_from_three_logs(logs: Logs, tmp_path: Path) -> None:
    paths, truths = logs
    out = tmp_path / "out"
    result = CliRunner().invoke(
        app, ["analyze", *map(str, paths), "-o", str(out), "--km", "0.1", "--quiet", "--jobs", "1"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    configs = summary["configurations"]
    assert [c["label"] for c in configs] == ["config-1", "config-2"]
    segments = summary["segments"]
    assert [s["configuration"] for s in segments] == [
        "config-1",
        "config-2",
        "config-1",
        "config-2",
    ]
    assert [s["split_reason"] for s in segments] == ["start", "start", "start", "rest"]
    assert [len(c["members"]) for c in configs] == [2, 2]
    assert all(c["grouped_by"] == "consistency" for c in configs)
    for config, truth in zip(configs, truths, strict=True):
        assert config["estimate"]["J"] == pytest.approx(truth["J"], rel=0.05)  # issue 8's
        for name in ("d", "tau_c", "tau_u"):
            assert config["estimate"][name] == pytest.approx(truth[name], rel=0.10), name
        for name in PARAMS:
            lo, hi = config["bounds"][name]
            assert lo <= truth[name] <= hi, (config["label"], name)
    members = [s for s in segments if s["configuration"] == "config-1"]
    # the information-weighted mean of the members' batch fits lies between them, and its std
    # is below each one's
    js = sorted(s["batch"]["estimate"]["J"] for s in members)
    assert js[0] <= configs[0]["estimate"]["J"] <= js[1]
    assert configs[0]["std"]["J"] < min(s["batch"]["std"]["J"] for s in members)
    # the hull of the members' bounds
    assert configs[0]["bounds"]["J"] == [
        min(s["bounds"]["J"][0] for s in members),
        max(s["bounds"]["J"][1] for s in members),
    ]
    table = tomllib.loads((out / "bounds.toml").read_text())
    assert set(table) == {"config-1", "config-2"}
    assert table["config-2"]["J"] == configs[1]["bounds"]["J"]


def test_labels_name_configurations_and_disagreement_is_reported(logs: Logs) -> None:
    """--label names the configurations in order of first appearance (their segments take the
    name); segments under one metadata label that do not agree are reported, not silently
    merged."""
    import dataclasses

    from camplat_ident.analysis.configurations import group

    paths, _ = logs
    result = analyze_logs(paths, AnalyzeOptions(km=0.1, labels=("light", "heavy")))
    assert [c.label for c in result.configurations] == ["light", "heavy"]
    assert [s.label for s in result.segments] == ["light", "heavy", "light", "heavy"]
    assert [m.segment for m in result.configurations[1].members] == ["heavy", "heavy"]
    with pytest.raises(OptionError, match="only 2 configurations"):
        analyze_logs(paths[:2], AnalyzeOptions(km=0.1, labels=("a", "b", "c")))
    a, b, again, b_again = result.segments
    assert agree(a, again)[0] and agree(b, b_again)[0] and not agree(a, b)[0]
    # A and B under one metadata label "cam"
    segs = [dataclasses.replace(s, label="cam") for s in (a, b, again)] + [b_again]
    configs, _ = group(segs, [True, True, True, False])
    assert [c.label for c in configs] == ["cam", "config-1"]
    assert len(configs[0].members) == 3
    warning = next(w for w in configs[0].disagreements if "disagree beyond" in w)
    # the numbers compared are the batch estimates (the replay's differ from them)
    j_a, j_b = (f"{s.batch.p[0]:.4g}" for s in (a, b))  # type: ignore[union-attr]
    assert f"J {j_a} vs {j_b}" in warning


def test_several_joints(tmp_path: Path) -> None:
    """--joint all on a JointState log of two moving joints (each the paper's experiment, 2c
    and 4c, with its own km): each joint its own segments, configurations and bounds tables
    [JOINT.LABEL], which simulate --bounds reads as labels JOINT.LABEL."""
    from camplat_ident.simulate.experiment import (
        ExperimentOptions,
        load_bounds,
        load_config,
        run_experiment,
    )
    from tests import log_factory as lf

    runs = {
        name: run_experiment([load_config(config)], ExperimentOptions(duration_s=8.0, seed=s))
        for name, config, s in (("pitch", "4c", 4), ("yaw", "2c", 5))
    }
    km = {"pitch": 0.2, "yaw": 0.1}  # pitch's current is half: the same torque at km 0.2
    pitch = runs["pitch"].segments[0].sim
    log = tmp_path / "two.mcap"
    lf.two_joint_states(
        log, runs["yaw"], (pitch.angle_rad, pitch.current_a / 2), topic="/robot/joint_states"
    )
    out = tmp_path / "out"
    args = ["analyze", str(log), "-o", str(out), "--quiet", "--joint", "all"]
    per_joint = [x for name, value in km.items() for x in ("--km", f"{name}={value}")]
    result = CliRunner().invoke(app, [*args, *per_joint])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert [s["joint"] for s in summary["segments"]] == ["pitch", "yaw"]
    assert [c["joint"] for c in summary["configurations"]] == ["pitch", "yaw"]
    for seg in summary["segments"]:
        truth = runs[seg["joint"]].segments[0].config.plant.params
        assert seg["estimate"]["J"] == pytest.approx(truth.J_kgm2, rel=0.1)
    table = tomllib.loads((out / "bounds.toml").read_text())
    assert set(table) == {"pitch", "yaw"} and set(table["yaw"]) == {"config-1"}
    assert set(load_bounds(out / "bounds.toml")) == {"pitch.config-1", "yaw.config-1"}
    bad = CliRunner().invoke(app, [*args[:-1], "elbow"])
    assert bad.exit_code == 1 and "joints: pitch, yaw" in bad.output
    mixed = CliRunner().invoke(app, [*args, "--angle", "/robot/joint_states.position[yaw]"])
    assert mixed.exit_code == 2


@pytest.mark.parametrize(
    ("case", "reasons"),
    [
        ("swap_with_rest", ["start", "rest"]),
        ("swap_without_rest", ["start", "change"]),
        ("no_change", ["start"]),
    ],
)
def test_continuous_logs_split_into_configurations(
    case: str, reasons: list[str], tmp_path: Path
) -> None:
    """One continuous log (no gaps, no metadata): --split auto finds the camera exchange at the
    rest or, without one, at the change of the parameters; one configuration stays one
    segment. The configurations match the generator's truth."""
    made = {
        "swap_with_rest": lambda: cl.swap_with_rest(11, phase_s=25.0, rest_s=5.0),
        "swap_without_rest": lambda: cl.swap_without_rest(12, phase_s=25.0),
        "no_change": lambda: cl.no_change(13, minutes=1.0),
    }[case]()
    path = tmp_path / f"{case}.mcap"
    cl.write_case(made, path)
    truths = [t for t in cl.truth(made) if t["kind"] == "move"]
    result = analyze_logs([path], AnalyzeOptions(km=0.1))
    assert [s.split_reason for s in result.segments] == reasons
    assert len(result.configurations) == len(truths)
    for config, truth in zip(result.configurations, truths, strict=True):
        assert config.estimate["J"] == pytest.approx(truth["J"], rel=0.1)
    t0 = result.segments[0].t_start_s  # the log's first sample: the generator's t = 0
    for seg, truth in zip(result.segments, truths, strict=True):
        assert seg.t_start_s - t0 == pytest.approx(truth["t_start_s"], abs=1.0)
    gaps_only = analyze_logs([path], AnalyzeOptions(km=0.1, split="gaps"))
    assert len(gaps_only.segments) == 1


def test_split_none_keeps_one_segment_per_log() -> None:
    """--split none: the sample log's exchange gap (5 s without messages) becomes dropped
    samples of one segment instead of a second segment."""
    sample = Path(__file__).resolve().parent.parent / "sample_logs" / "paper_2c_4c.mcap"
    split = analyze_logs([sample], AnalyzeOptions(max_rows=2000))
    whole = analyze_logs([sample], AnalyzeOptions(max_rows=2000, split="none"))
    assert [s.split_reason for s in split.segments] == ["start", "gap"]
    (seg,) = whole.segments
    assert seg.split_reason == "start"
    gap = split.segments[1].t_start_s - split.segments[0].t_end_s
    assert seg.facts["dropped_samples"] == round(gap / seg.axis.sample_time_s) - 1
    with pytest.raises(OptionError, match="--split"):
        AnalyzeOptions(split="rests")


def test_agreement_is_a_test_on_the_difference(logs: Logs) -> None:
    """Two segments of one configuration agree when the difference of their estimates is
    within 4 std of the difference plus the larger model allowance, whatever their boxes:
    with each box narrowed until it excludes the other's estimate (the case where the test
    of each estimate inside the other's box split one configuration) they still agree; a J
    three times larger (another camera) does not."""
    import dataclasses

    import numpy as np

    paths, _ = logs
    result = analyze_logs(paths[:1] + paths[2:], AnalyzeOptions(km=0.1))
    a, again = result.segments[0], result.segments[1]
    assert a.batch is not None and again.batch is not None
    pa, pb = a.batch.p, again.batch.p

    def narrow(seg: object, other: np.ndarray) -> dict[str, tuple[float, float]]:
        own = seg.batch.p  # type: ignore[attr-defined]
        half = 0.5 * np.abs(own - other)
        return {n: (float(own[j] - half[j]), float(own[j] + half[j])) for j, n in enumerate(PARAMS)}

    tight_a = dataclasses.replace(a, bounds=narrow(a, pb))
    tight_b = dataclasses.replace(again, bounds=narrow(again, pa))
    for j, name in enumerate(PARAMS):
        assert not tight_b.bounds[name][0] <= pa[j] <= tight_b.bounds[name][1]
    assert agree(tight_a, tight_b)[0]
    heavier = dataclasses.replace(
        again, batch=dataclasses.replace(again.batch, p=pb * np.array([3.0, 1.0, 1.0, 1.0]))
    )
    same, differ = agree(a, heavier)
    assert not same and differ == ["J"]
