"""Real data: the EMPS benchmark (Janot, Gautier, Brunot 2019) through import and analyze."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli.main import app
from tests.mcap_decode import decode_topics

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "sample_logs"
SHARED = ROOT.parent / "shared" / "datasets" / "emps"
KM = "35.15065188248547"
# published IDIM-LS values (EMPS_Description.pdf, sec. 3.4): M, Fv, Fc, offset
REFERENCE = {"J": 95.1089, "d": 203.5034, "tau_c": 20.3935, "tau_u": -3.1648}
BENCHMARK_VALIDATION_ERROR = 0.059824
runner = CliRunner()


@pytest.fixture(scope="module")
def emps_report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("emps")
    result = runner.invoke(
        app,
        [
            "analyze",
            str(SAMPLES / "emps_estimation.mcap"),
            "--offset-model",
            "const",
            "--km",
            KM,
            "--validate",
            str(SAMPLES / "emps_validation.mcap"),
            "--out",
            str(out),
            "--quiet",
        ],
    )
    assert result.exit_code == 0, result.output
    return out


@pytest.mark.slow
def test_replayed_estimate_matches_the_published_values(emps_report: Path) -> None:
    seg = json.loads((emps_report / "summary.json").read_text())["segments"][0]
    assert seg["label"] == "estimation"
    est = seg["estimate"]
    for name in ("J", "d", "tau_c"):
        assert est[name] == pytest.approx(REFERENCE[name], rel=0.03), name
    assert est["tau_u"] == pytest.approx(REFERENCE["tau_u"], rel=0.15)
    for name, value in REFERENCE.items():
        lo, hi = seg["bounds"][name]
        assert lo <= value <= hi, name
    # only the torques the model lacks that this motion cannot tell from it, named
    assert all(" is confounded with " in w for w in seg["warnings"]), seg["warnings"]


@pytest.mark.slow
def test_batch_reference_is_within_the_published_two_sigma(emps_report: Path) -> None:
    """The batch fit (IDIM-IV, cut-off from the data) against the published IDIM-LS values
    and their 2-sigma (M 0.23 %, Fv 1.1 %, Fc 1.0 %, offset 2.8 %)."""
    batch = json.loads((emps_report / "summary.json").read_text())["segments"][0]["batch"]
    two_sigma = {"J": 0.0023, "d": 0.0113, "tau_c": 0.0099, "tau_u": 0.028}
    for name, value in REFERENCE.items():
        assert batch["estimate"][name] == pytest.approx(value, rel=two_sigma[name]), name


@pytest.mark.slow
def test_validation_error_is_within_the_benchmark_margin(emps_report: Path) -> None:
    summary = json.loads((emps_report / "summary.json").read_text())
    rows = {row["parameters_from"]: row for row in summary["validation"]}
    assert set(rows) == {"estimation", "estimation (batch)"}
    for row in rows.values():
        assert row["segment"] == "validation"
        assert row["relative_force_error"] < 1.2 * BENCHMARK_VALIDATION_ERROR
        # the benchmark's simulation metric, in m: the published parameters give 8.40 mm
        assert row["simulation_rms_error"] < 1.1 * 8.40e-3
    row = rows["estimation"]
    est_fit = summary["segments"][0]["fit"]["benchmark_relative_force_error"]
    assert est_fit < 1.2 * 0.040834  # the benchmark's 4.08 % on the estimation run


@pytest.mark.slow
def test_report_reads_as_a_linear_axis(emps_report: Path) -> None:
    html = (emps_report / "report.html").read_text()
    for text in ("M [kg]", "Fv [N s/m]", "Fc [N]", "offset [N]", "N/V", "Validation"):
        assert text in html, text
    assert "kg m²" not in html and "rad/s^2" not in html


@pytest.mark.slow
def test_benchmark_procedure_reproduces_the_published_errors() -> None:
    """benchmark_force_error with the published parameters gives the published 4.08/5.98 %."""
    from camplat_ident.analysis.fit import benchmark_force_error

    p = np.array(list(REFERENCE.values()))
    for name, published in (
        ("emps_estimation.mcap", 0.040834),
        ("emps_validation.mcap", BENCHMARK_VALIDATION_ERROR),
    ):
        js = decode_topics(SAMPLES / name)["/camplat/joint_states"]
        err = benchmark_force_error(
            p, float(KM), js["position"], js["effort"], sample_time_s=1e-3, offset_cos=False
        )
        assert err == pytest.approx(published, abs=0.001)


@pytest.mark.slow
def test_benchmark_simulation_error_of_the_published_parameters() -> None:
    """The nonlinear benchmark's EMPS metric: free-run simulation of the published model with
    vir as the input after a 20-sample initialisation, position RMS error 8.40 mm on the
    pulses run (our own simulation; about 8.4 mm as the issue measured it independently)."""
    from camplat_ident.analysis.fit import benchmark_simulation_error

    js = decode_topics(SAMPLES / "emps_validation.mcap")["/camplat/joint_states"]
    p = np.array(list(REFERENCE.values()))
    err = benchmark_simulation_error(
        p, float(KM), js["position"], js["effort"], sample_time_s=1e-3, offset_cos=False
    )
    assert err == pytest.approx(8.40e-3, abs=0.02e-3)


@pytest.mark.slow
@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/datasets/emps not present")
@pytest.mark.parametrize(
    ("log", "mat"),
    [("emps_estimation.mcap", "DATA_EMPS.mat"), ("emps_validation.mcap", "DATA_EMPS_PULSES.mat")],
)
def test_sample_logs_hold_the_benchmark_data(log: str, mat: str) -> None:
    from scipy.io import loadmat

    data = loadmat(SHARED / mat)
    topics = decode_topics(SAMPLES / log)
    js = topics["/camplat/joint_states"]
    np.testing.assert_array_equal(js["position"], data["qm"].ravel())
    np.testing.assert_array_equal(js["effort"], data["vir"].ravel())
    np.testing.assert_array_equal(topics["/camplat/reference"]["position"], data["qg"].ravel())
    np.testing.assert_array_equal(js["stamp_ns"], np.round(data["t"].ravel() * 1e9))
