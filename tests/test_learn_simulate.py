"""Learning control offline: `stagehil simulate --learn` on the simulated stage.

On the committed small model (``tiny_model``) and config/sim.toml's stage (800 Hz, damping
0.1): the 100 Hz sine that feedback alone tracks to about 1 % is learned to near the
sensor's floor, the table is saved beside the stage model and a second run starts from it,
and what learning cannot work on is refused before anything runs.
"""

from __future__ import annotations

import json

import pytest

from stagehil.config import load_config
from stagehil.errors import ParameterError
from stagehil.workflows.simulate import run_simulation
from stagehil.wire.telemetry import Rows

from harness import run_cli

CONTROLLER = "inverse-feedforward+pid"
SINE = "sine:freq=100,center=50,amplitude=20"


@pytest.fixture(scope="module")
def cfg(tiny_model):
    return load_config(tiny_model[1])


@pytest.fixture(scope="module")
def first(cfg):
    return run_simulation(cfg, controller=CONTROLLER, reference=SINE, duration_s=0.7, settle_s=0.3, learn=True,
                          learn_saved=False)


def test_learning_brings_a_fast_sine_to_the_sensor_floor(first):
    result, rows, fields = first
    learning = result["learning"]
    its = learning["iterations"]
    assert learning["frame_periods"] == 1 and learning["periods_per_iteration"] == 3
    assert len(its) >= 10
    unlearned = its[0]["rms_error_um"]
    assert unlearned > 20 * result["floor_rms_um"]  # feedback alone: far from the floor
    # within ten iterations at under three times the floor (this coarse model: about 2x; the
    # session's full model: 1.3x), and never worse than unlearned
    assert min(it["rms_error_um"] for it in its[:10]) < 3.0 * result["floor_rms_um"], its
    assert max(it["rms_error_um"] for it in its[1:]) <= 1.1 * unlearned
    # the true error beside it in every iteration
    assert all(it["true_rms_error_um"] > 0 for it in its)
    # the rows carry the correction and the table in force; yd_um stays the reference
    r = Rows(fields, rows)
    assert {"learn_um", "learn_iter", "y_true_um"} <= set(fields)
    assert r["learn_iter"].max() == len(its)
    assert abs(r["learn_um"]).max() > 0.1


def test_the_table_is_saved_and_a_second_run_starts_from_it(cfg, first, tiny_model):
    result = first[0]["learning"]
    saved = result["table"]
    assert saved is not None and saved.startswith(str(tiny_model[0].with_suffix("")))
    doc = json.loads(open(saved).read())
    assert doc["format"] == "stagehil-learned" and doc["key"] == result["key"]
    again, _, _ = run_simulation(cfg, controller=CONTROLLER, reference=SINE, duration_s=0.4, settle_s=0.3, learn=True)
    its = again["learning"]["iterations"]
    assert again["learning"]["started_from"] == "saved"
    assert its[0]["rms_error_um"] < 3.0 * result["best_rms_error_um"]  # begins at the learned error
    assert its[0]["rms_error_um"] < 0.1 * result["unlearned_rms_error_um"]


def test_another_reference_rate_or_controller_has_its_own_table(cfg, first):
    other, _, _ = run_simulation(cfg, controller=CONTROLLER, reference="sine:freq=100,center=50,amplitude=10",
                                 duration_s=0.4, settle_s=0.3, learn=True)
    assert other["learning"]["key"] != first[0]["learning"]["key"]
    assert other["learning"]["started_from"] == "none"


def test_a_stale_table_is_not_used(cfg, first, tmp_path):
    path = first[0]["learning"]["table"]
    doc = json.loads(open(path).read())
    doc["stage"] = "another identification"
    with open(path, "w") as f:
        json.dump(doc, f)
    again, _, _ = run_simulation(cfg, controller=CONTROLLER, reference=SINE, duration_s=0.4, settle_s=0.3, learn=True)
    assert again["learning"]["started_from"].startswith("stale: learned on another identification")


@pytest.mark.parametrize("reference, message", [
    ("step", "needs a reference that repeats"),
    ("sine:freq=3.14159,center=50,amplitude=5", "not a whole number of loop periods"),
    ("sine:freq=1,center=50,amplitude=5", "needs the reference to run for at least"),
])
def test_what_cannot_be_learned_is_refused_before_it_runs(cfg, tmp_path, reference, message):
    record = tmp_path / "run.h5"
    with pytest.raises(ParameterError, match=message):
        run_simulation(cfg, controller=CONTROLLER, reference=reference, duration_s=0.5, learn=True, record=record)
    assert not record.exists()


def test_the_command_line_learns_and_says_so(tiny_model):
    proc = run_cli("simulate", "--config", str(tiny_model[1]), "--controller", CONTROLLER, "--reference", SINE,
                   "--duration", "0.4", "--settle", "0.3", "--learn", "--fresh")
    assert proc.returncode == 0, proc.stderr
    assert "learning (3 periods an iteration, from none table)" in proc.stdout
    rows = [line.split() for line in proc.stdout.splitlines() if line.strip()[:1].isdigit()]
    assert len(rows) >= 3 and all(cols[1] == "rms" and "true" in cols for cols in rows)
