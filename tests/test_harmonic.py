"""The harmonic offset model (issue 11.6): tau_u*cos(phi) + tau_v*sin(phi).

Sign convention (camplat_ident.model): an unbalance of amplitude A whose load torque peaks at
phi = delta, A*cos(phi - delta), has tau_u = A*cos(delta) and tau_v = A*sin(delta).

Oracles: the plant's own torque against A*cos(phi - delta); theta <-> p of every form written
out from its definition; the RLS on a noise-free harmonic regression against regularised
least squares of rows built here from the definitions; a simulated harmonic axis analysed by
``analyze --offset-model harmonic`` against its truth; the cos model on the same log worse.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from camplat_ident import (
    BoundsOptions,
    EstimatorOptions,
    FilterOptions,
    GateOptions,
    RegressionForm,
    ResetOptions,
    RlsOptions,
    replay,
)
from camplat_ident.errors import DataError, OptionError
from camplat_ident.model import (
    OffsetModel,
    PlantParams,
    params_from_theta,
    theta_from_params,
    theta_size,
)
from camplat_ident.plant import plant_step
from camplat_ident.simulate.experiment import load_bounds_file, load_config
from camplat_ident.simulation.closed_loop import (
    SensorOptions,
    SimulationResult,
    TruePlant,
    paper_reference,
    simulate_closed_loop,
)
from cli.main import app
from tests.conftest import AXIS
from tests.mcap_decode import decode_topics
from tests.test_rls import prior_std

runner = CliRunner()
AMPLITUDE_NM = 0.012
DELTA_RAD = math.radians(60.0)
TRUTH = PlantParams(
    J_kgm2=2.0e-3,
    d_nms_per_rad=1.0e-2,
    tau_c_nm=1.0e-2,
    tau_u_nm=AMPLITUDE_NM * math.cos(DELTA_RAD),
    tau_v_nm=AMPLITUDE_NM * math.sin(DELTA_RAD),
)
HARMONIC_PARAMS = ("J", "d", "tau_c", "tau_u", "tau_v")


def test_sign_convention_is_an_unbalance_peaking_at_delta() -> None:
    """The plant's disturbance torque while moving, without friction and ripple, is the
    unbalance's A*cos(phi - delta)."""
    p = TRUTH
    for phi in np.linspace(-3.0, 3.0, 13):
        _, _, tau = plant_step(
            float(phi), 1.0, 0.0, p.J_kgm2, 0.0, 0.0, p.tau_u_nm, p.tau_v_nm, True, 0.0, 1.0, 1e-4
        )
        assert tau == pytest.approx(AMPLITUDE_NM * math.cos(phi - DELTA_RAD), abs=1e-15)


@pytest.mark.parametrize("form", list(RegressionForm))
def test_theta_p_round_trip_and_definitions(form: RegressionForm) -> None:
    rng = np.random.default_rng(7)
    T, km = AXIS.sample_time_s, AXIS.km_nm_per_a
    assert theta_size(form, OffsetModel.HARMONIC) == form.n_theta + 1
    for _ in range(50):
        p = PlantParams(
            J_kgm2=float(rng.uniform(1e-4, 1.0)),
            d_nms_per_rad=float(rng.uniform(0.0, 1.0)),
            tau_c_nm=float(rng.uniform(0.0, 1.0)),
            tau_u_nm=float(rng.uniform(-1.0, 1.0)),
            tau_v_nm=float(rng.uniform(-1.0, 1.0)),
        )
        theta = theta_from_params(p, AXIS, form, OffsetModel.HARMONIC)
        J = p.J_kgm2
        if form is RegressionForm.PAPER:
            c = T * p.d_nms_per_rad / J
            expected = [c - 2, 1 - c, km * T * T / J, p.tau_c_nm * T * T / J]
            expected += [p.tau_u_nm * T * T / J, p.tau_v_nm * T * T / J]
        else:
            expected = [p.d_nms_per_rad / J, km / J, p.tau_c_nm / J, p.tau_u_nm / J]
            expected += [p.tau_v_nm / J]
        np.testing.assert_allclose(theta, expected, rtol=1e-12)
        back = params_from_theta(theta, AXIS, form, OffsetModel.HARMONIC)
        np.testing.assert_allclose(back, p.as_array(5), rtol=1e-9, atol=1e-12)
        # the cos model's theta is the harmonic one without its last entry
        cos_theta = theta_from_params(p, AXIS, form)
        np.testing.assert_array_equal(cos_theta, theta[:-1])
    with pytest.raises(OptionError, match="shape"):
        params_from_theta(np.zeros(form.n_theta), AXIS, form, OffsetModel.HARMONIC)


@pytest.fixture(scope="module")
def clean_harmonic() -> SimulationResult:
    """20 s of the harmonic axis, ideal sensors, the controller's estimator harmonic too."""
    opts = EstimatorOptions(rls=RlsOptions(offset_model=OffsetModel.HARMONIC))
    return simulate_closed_loop(
        TruePlant(TRUTH, OffsetModel.HARMONIC),
        AXIS,
        paper_reference(20.0, AXIS.sample_time_s),
        options=opts,
        sensors=SensorOptions(0, 0.0),
        seed=2,
    )


def _rows(
    form: RegressionForm, angle: np.ndarray, current: np.ndarray, v_hat: np.ndarray, T: float
) -> tuple[np.ndarray, np.ndarray]:
    """The harmonic regression written out from its definition (model.py), k = 2..n-1."""
    k = np.arange(2, angle.size)
    sgn = -np.sign(v_hat[k])
    if form is RegressionForm.PAPER:
        Y = angle[k]
        a = angle[k - 2]
        Phi = np.column_stack(
            [-angle[k - 1], -angle[k - 2], current[k - 2], sgn, -np.cos(a), -np.sin(a)]
        )
        return Phi, Y
    Y = (angle[k] - 2 * angle[k - 1] + angle[k - 2]) / T**2
    if form is RegressionForm.REDUCED:
        a = angle[k - 2]
        vel = -(angle[k - 1] - angle[k - 2]) / T
        cur = current[k - 2]
    else:
        a = angle[k - 1]
        vel = -(angle[k] - angle[k - 2]) / (2 * T)
        cur = 0.5 * (current[k - 1] + current[k - 2])
    return np.column_stack([vel, cur, sgn, -np.cos(a), -np.sin(a)]), Y


@pytest.mark.parametrize(
    ("form", "p0"),
    [(RegressionForm.PAPER, 1e2), (RegressionForm.REDUCED, 1e4), (RegressionForm.ALIGNED, 1e2)],
)
def test_rls_equals_regularised_least_squares(
    clean_harmonic: SimulationResult, form: RegressionForm, p0: float
) -> None:
    n = 15000
    angle, current = clean_harmonic.angle_rad[:n], clean_harmonic.current_a[:n]
    opts = EstimatorOptions(
        rls=RlsOptions(form=form, offset_model=OffsetModel.HARMONIC, p0=p0, q=0.0),
        reset=ResetOptions(enabled=False),
        bounds=BoundsOptions(enabled=False),
        filter=FilterOptions(enabled=False),
        gate=GateOptions(enabled=False),
    )
    result = replay(angle, current, AXIS, opts)
    Phi, Y = _rows(form, angle, current, result.column("phi_dot_hat"), AXIS.sample_time_s)
    theta0 = theta_from_params(opts.rls.initial, AXIS, form, OffsetModel.HARMONIC)
    m = theta_size(form, OffsetModel.HARMONIC)
    sd = prior_std(form, p0, m)
    A = np.vstack([Phi, np.diag(1.0 / sd)])
    b = np.concatenate([Y, theta0 / sd])
    expected = np.linalg.lstsq(A, b, rcond=None)[0]
    assert result.counters.n_updates == n - 2
    assert result.theta.shape == (m,)
    assert np.linalg.norm(result.theta - expected) / np.linalg.norm(expected) < 1e-9
    assert result.final.shape == (5,)
    np.testing.assert_allclose(
        result.final, params_from_theta(result.theta, AXIS, form, OffsetModel.HARMONIC)
    )


def test_paper_form_uses_the_sixth_column(clean_harmonic: SimulationResult) -> None:
    """The paper's form with the harmonic model has six regression parameters (MAX_THETA):
    the output columns theta_0..theta_5 and tau_v_hat carry them."""
    opts = EstimatorOptions(
        rls=RlsOptions(form=RegressionForm.PAPER, offset_model=OffsetModel.HARMONIC, p0=1e2)
    )
    result = replay(clean_harmonic.angle_rad[:5000], clean_harmonic.current_a[:5000], AXIS, opts)
    assert result.theta.shape == (6,)
    last = [result.column(f"theta_{i}")[-1] for i in range(6)]
    np.testing.assert_array_equal(last, result.theta)
    assert result.column("tau_v_hat")[-1] == result.final[4]
    assert result.final[4] == pytest.approx(result.theta[5] * result.final[0] / 1e-6)


@pytest.fixture(scope="module")
def harmonic_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``simulate --config`` of a harmonic TOML configuration (default sensor noise)."""
    root = tmp_path_factory.mktemp("harmonic")
    cfg = root / "tilted.toml"
    cfg.write_text(
        'label = "tilted"\noffset_model = "harmonic"\n'
        f"J = {TRUTH.J_kgm2!r}\nd = {TRUTH.d_nms_per_rad!r}\ntau_c = {TRUTH.tau_c_nm!r}\n"
        f"tau_u = {TRUTH.tau_u_nm!r}\ntau_v = {TRUTH.tau_v_nm!r}\n"
    )
    log = root / "tilted.mcap"
    result = runner.invoke(
        app, ["simulate", "--out", str(log), "--config", str(cfg), "--duration", "40"]
    )
    assert result.exit_code == 0, result.output
    return log


def _analyze(log: Path, out: Path, model: str, *extra: str) -> dict[str, object]:
    result = runner.invoke(
        app, ["analyze", str(log), "--out", str(out), "--offset-model", model, "--quiet", *extra]
    )
    assert result.exit_code == 0, result.output
    return dict(json.loads((out / "summary.json").read_text()))


@pytest.fixture(scope="module")
def harmonic_report(harmonic_log: Path) -> Path:
    out = harmonic_log.parent / "report"
    _analyze(harmonic_log, out, "harmonic")
    return out


@pytest.mark.slow
def test_analyze_recovers_the_harmonic_axis(harmonic_report: Path) -> None:
    summary = json.loads((harmonic_report / "summary.json").read_text())
    seg = summary["segments"][0]
    truth = dict(zip(HARMONIC_PARAMS, TRUTH.as_array(5), strict=True))
    assert seg["truth"]["tau_v"] == pytest.approx(TRUTH.tau_v_nm)  # from the log's metadata
    assert set(seg["estimate"]) == set(HARMONIC_PARAMS) == set(seg["std"]) == set(seg["bounds"])
    assert set(seg["batch"]["estimate"]) == set(HARMONIC_PARAMS)
    for name in HARMONIC_PARAMS:
        for which in (seg["estimate"], seg["batch"]["estimate"]):
            assert which[name] == pytest.approx(truth[name], rel=0.03), name
        lo, hi = seg["bounds"][name]
        assert lo <= truth[name] <= hi, name
        assert seg["quality"][name]["excited"] is True
    # the phase of the unbalance: delta = atan2(tau_v, tau_u)
    delta = math.atan2(seg["batch"]["estimate"]["tau_v"], seg["batch"]["estimate"]["tau_u"])
    assert delta == pytest.approx(DELTA_RAD, abs=math.radians(2.0))
    html = (harmonic_report / "report.html").read_text()
    assert "τv [N m]" in html
    header = (harmonic_report / "trajectories.csv").open().readline().strip().split(",")
    assert "tau_v_hat" in header and header[-1] == "segment"


@pytest.mark.slow
def test_results_mcap_carries_tau_v_hat(harmonic_report: Path) -> None:
    """results.mcap's tau_v_hat is the replay's, as trajectories.csv has it; its last value the
    summary's estimate."""
    import pandas as pd

    est = decode_topics(harmonic_report / "results.mcap")["/camplat_ident/estimates"]
    df = pd.read_csv(harmonic_report / "trajectories.csv")
    summary = json.loads((harmonic_report / "summary.json").read_text())
    np.testing.assert_allclose(est["tau_v_hat"], df["tau_v_hat"].to_numpy(), rtol=1e-8)
    assert est["tau_v_hat"][-1] == pytest.approx(summary["segments"][0]["estimate"]["tau_v"])
    assert np.ptp(est["tau_v_hat"]) > 0


@pytest.mark.slow
def test_cos_model_is_worse_on_a_harmonic_axis(harmonic_log: Path, harmonic_report: Path) -> None:
    """Without the ripple search the cos model leaves the sin(phi) term in its residual (3
    times the harmonic model's). With it, the search takes that term for a ripple of half a
    period over the motion's span, and the analysis says that the ripple is mostly what the
    harmonic model's sin(phi) would explain."""
    cos = _analyze(harmonic_log, harmonic_log.parent / "cos", "cos", "--no-ripple")
    harmonic = json.loads((harmonic_report / "summary.json").read_text())
    seg_cos = cos["segments"][0]  # type: ignore[index]
    seg_h = harmonic["segments"][0]
    assert "tau_v" not in seg_cos["estimate"]
    assert seg_cos["batch"]["ripple"] is None and seg_h["batch"]["ripple"] is None
    assert "--no-ripple" in cos["command"]  # type: ignore[operator]
    err_cos = seg_cos["batch"]["relative_torque_error"]
    err_h = seg_h["batch"]["relative_torque_error"]
    assert err_cos > 3.0 * err_h
    # and the cos model's J and tau_u absorb the missing term
    assert abs(seg_cos["batch"]["estimate"]["tau_u"] / TRUTH.tau_u_nm - 1) > 0.1
    searched = _analyze(harmonic_log, harmonic_log.parent / "cos-ripple", "cos")
    seg = searched["segments"][0]  # type: ignore[index]
    assert seg["batch"]["ripple"]["harmonic_free_share"] < 0.5
    assert any("--offset-model harmonic" in w for w in seg["warnings"])


@pytest.mark.slow
def test_bounds_toml_round_trip(harmonic_log: Path, harmonic_report: Path, tmp_path: Path) -> None:
    text = (harmonic_report / "bounds.toml").read_text()
    summary = json.loads((harmonic_report / "summary.json").read_text())
    table = tomllib.loads(text)["tilted"]
    assert table["tau_v"] == summary["configurations"][0]["bounds"]["tau_v"]
    assert "tau_v N m" in text
    boxes, times = load_bounds_file(harmonic_report / "bounds.toml")
    assert boxes["tilted"].tau_v_nm == tuple(table["tau_v"])
    assert times["tilted"] == pytest.approx(1e-3)
    export = tmp_path / "bounds.yaml"
    check = runner.invoke(
        app, ["check-bounds", str(harmonic_report / "bounds.toml"), "--export", str(export)]
    )
    assert check.exit_code == 0, check.output
    assert "tilted: certified" in check.output
    assert load_bounds_file(export)[0]["tilted"].tau_v_nm == tuple(table["tau_v"])
    cfg = harmonic_log.parent / "tilted.toml"
    out = tmp_path / "again.mcap"
    sim = runner.invoke(
        app,
        [
            *("simulate", "--out", str(out), "--config", str(cfg), "--duration", "3"),
            *("--bounds", str(harmonic_report / "bounds.toml")),
        ],
    )
    assert sim.exit_code == 0, sim.output


def test_bad_harmonic_input(tmp_path: Path) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("J = 0.002\nd = 0.01\ntau_c = 0.01\ntau_u = 0.0\ntau_v = 0.01\n")
    with pytest.raises(DataError, match='tau_v needs offset_model = "harmonic"'):
        load_config(str(cfg))
    cfg.write_text('offset_model = "sine"\nJ = 0.002\nd = 0.01\ntau_c = 0.01\ntau_u = 0.0\n')
    with pytest.raises(DataError, match="offset_model 'sine'"):
        load_config(str(cfg))
    with pytest.raises(OptionError, match="needs offset_model HARMONIC"):
        TruePlant(TRUTH)
    result = runner.invoke(
        app, ["analyze", "missing.mcap", "--out", str(tmp_path), "--offset-model", "sine"]
    )
    assert result.exit_code != 0
    assert "use cos, const, harmonic" in result.output


@pytest.mark.slow
def test_history_keeps_tau_v_and_reads_schema_1(harmonic_report: Path, tmp_path: Path) -> None:
    import duckdb

    from camplat_ident.history import COLUMNS, SCHEMA_VERSION, append, read, rows_from_summary

    summary = json.loads((harmonic_report / "summary.json").read_text())
    rows = rows_from_summary(summary, tool_version="test")
    seg = summary["segments"][0]
    db = tmp_path / "history.duckdb"
    append(db, rows)
    frame = read(db, kind="segment")
    assert frame["tau_v"].iloc[0] == seg["estimate"]["tau_v"]
    assert [frame["tau_v_lo"].iloc[0], frame["tau_v_hi"].iloc[0]] == seg["bounds"]["tau_v"]
    # a file of schema 1 (before tau_v): read with tau_v NULL, migrated by the next append
    old = tmp_path / "old.duckdb"
    append(old, rows)
    with duckdb.connect(str(old)) as con:
        for name in ("tau_v", "tau_v_std", "tau_v_lo", "tau_v_hi"):
            con.execute(f'ALTER TABLE estimates DROP COLUMN "{name}"')
        con.execute("UPDATE schema_info SET version = 1")
    before = read(old)
    assert list(before.columns) == list(COLUMNS) and before["tau_v"].isna().all()
    with duckdb.connect(str(old), read_only=True) as con:  # reading left it as it was
        assert con.execute("SELECT version FROM schema_info").fetchall() == [(1,)]
    append(old, rows)
    after = read(old)
    assert len(after) == 2 * len(rows)
    assert after["tau_v"].notna().sum() == sum(r.tau_v is not None for r in rows)
    with duckdb.connect(str(old), read_only=True) as con:
        assert con.execute("SELECT version FROM schema_info").fetchall() == [(SCHEMA_VERSION,)]
