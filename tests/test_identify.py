"""`stagehil identify` end to end on the simulated stage, through the real command line."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import stagehil
from harness import ROOT, SIM_CONFIG, run_cli, run_cli_json, set_args
from stagehil.runtime.stagefile import load_stage_model


@pytest.fixture(scope="module")
def nnls_result(kp_identified):
    """`stagehil identify --config config/sim.toml --out FILE --json` (the default method, nnls):
    the session's run of that very command (conftest.kp_identified; the stage model of the
    other tests is a tuned copy of its file, this one stays as identify wrote it)."""
    return kp_identified


def test_nnls_identification_meets_the_validation_bound(nnls_result):
    result, out = nnls_result
    assert result["method"] == "nnls"
    assert result["levels"] == 60 and result["kernels"] == 1891
    assert result["samples"] > 100_000
    assert result["validation"]["signal"] == "paper complex wave"
    # The paper: 1.21 % on the complex wave on a real stage; the issue asks 0.8 % here.
    assert result["validation"]["max_error_pct"] <= 0.8
    assert result["training"]["max_error_pct"] <= 0.8
    assert result["model_path"] == str(out)


def test_the_model_file_reproduces_the_stage(nnls_result):
    result, out = nnls_result
    model = load_stage_model(out).kp
    doc = json.loads(out.read_text())
    assert (doc["format"], doc["version"]) == ("stagehil.stage-model", 3)
    assert doc["kp"]["mesh"] == {"u_min": 0.0, "u_max": 100.0, "levels": 60, "kernels": 1891}
    made = doc["provenance"]
    assert made["fitted_on"]["driver"] == "sim" and made["method"] == "nnls" and made["levels"] == 60
    assert made["validation"]["max_error_pct"] == pytest.approx(result["validation"]["max_error_pct"])
    assert made["config"]["driver"] == {"name": "sim", "options": made["fitted_on"]["driver_options"]}
    # the session's identify ran on a verbatim copy of config/sim.toml (harness.private_config)
    assert Path(made["config_path"]).read_text() == SIM_CONFIG.read_text()
    assert made["stagehil_version"] == stagehil.__version__
    assert made["created_utc"] and made["migrated_from"] is None
    assert (model.weights >= 0).all()
    # A full stroke of the settled model spans about gain x 100 V = 75 um.
    model.run(np.linspace(0.0, 100.0, 200))
    lo, hi = model.output(0.0), model.output(100.0)
    assert 70.0 < hi - lo < 80.0


# The small-signal dynamics test (played after the KP excitation and the validation wave) at one
# operating point for the fewest periods. The KP fit, its lag and its training and validation
# figures use only the samples before that test, and the simulated stage is seeded: they are
# the same as with the config itself.
SHORT_DYNAMICS_TEST = set_args({"identify.dynamics_levels": 1, "identify.dynamics_periods": 2})


@pytest.mark.slow  # a whole identification in a subprocess
def test_lms_identification_is_within_two_percent(tmp_path):
    result = run_cli_json("identify", "--config", str(SIM_CONFIG), *SHORT_DYNAMICS_TEST, "--method", "lms",
                          "--out", str(tmp_path / "lms.json"))
    assert result["method"] == "lms"
    assert result["validation"]["max_error_pct"] <= 2.0


@pytest.mark.slow  # a whole identification in a subprocess
def test_bouc_wen_mismatch_degrades_honestly(tmp_path):
    result = run_cli_json("identify", "--config", str(ROOT / "config" / "sim-bouc-wen.toml"), *SHORT_DYNAMICS_TEST,
                          "--out", str(tmp_path / "bw.json"))
    # A different hysteresis family than the KP kernels: worse than the Preisach stage, but a usable model.
    assert 0.8 < result["validation"]["max_error_pct"] < 10.0


def test_bad_config_exits_2_and_writes_nothing(config_file, tmp_path):
    out = tmp_path / "never.json"
    proc = run_cli("identify", "--config", str(config_file("[identify]\nlevles = 17\n")), "--out", str(out), "--json")
    assert proc.returncode == 2
    assert "identify.levles: unknown key" in proc.stderr
    assert proc.stdout == ""
    assert not out.exists()


def test_missing_config_is_a_clear_error(tmp_path):
    proc = run_cli("identify", "--config", str(tmp_path / "nope.toml"))
    assert proc.returncode == 2
    assert "no such config file" in proc.stderr


def test_readings_at_the_sensors_end_codes_are_not_positions():
    from stagehil.config import load_config
    from stagehil.workflows.identify import sensor_reads

    cfg = load_config(SIM_CONFIG)  # 12-bit ADC on 0..10 V, 10 um/V: end codes below 0.012 and above 99.96 um
    y = np.array([-1.0, 0.0, 0.01, 0.05, 50.0, 99.9, 99.99, 100.0, 130.0])
    assert sensor_reads(cfg, y).tolist() == [False, False, False, True, True, True, False, False, False]
