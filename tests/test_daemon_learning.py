"""Learning control through the daemon: `load_reference` with `learn`, against a real daemon.

A daemon on the committed small model (``tiny_model``) with inverse-feedforward+pid, the
controller learning control rides on. A 100 Hz raster over 40 um is learned to a small
fraction of the error feedback leaves, `client stream` shows the error per period, the table
is saved beside the stage model, and the same reference started again begins where the
first run got to. What cannot be learned is refused with nothing changed.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from harness import daemon_settings, reset_daemon, run_cli, stop_daemon, wait_state
from stagehil.wire.errors import ProtocolError

RASTER = "raster:freq=100,low=30,high=70"
CYCLES = 20_000  # 2 s at 10 kHz: the run's length, and the reference's


@pytest.fixture(scope="module")
def module_daemon(tiny_model, spawn_daemon, tmp_path_factory):
    d = spawn_daemon(tiny_model[1], tmp_path_factory.mktemp("daemon-learning"),
                     daemon_settings(seed=11, **{"controller.name": "inverse-feedforward+pid"}))
    yield d
    stop_daemon(d)


@pytest.fixture
def daemon(module_daemon):
    reset_daemon(module_daemon)
    return module_daemon


def run_once(c) -> tuple[int, object]:
    """Start the loaded reference, take its 2 s of rows, stop, wait for idle."""
    k0 = c.start().k_start
    rows, missed = c.telemetry(seconds=300.0, until_k=k0 + CYCLES)
    c.stop()
    wait_state(c, "idle")
    assert missed == 0
    return k0, rows


def test_a_raster_is_learned_and_started_again_begins_at_the_learned_error(daemon, tiny_model):
    c = daemon["client"]
    c.load_builtin(RASTER, duration_s=CYCLES * 1e-4, learn=True)
    s = c.status()
    assert s.learning is not None and s.learning.started_from in ("none", "saved")
    assert s.learning.frame_periods == 1 and s.learning.periods_per_iteration == 3
    assert {"learn_um", "learn_iter", "period_rms_um"} <= set(s.telemetry.fields)
    assert s.telemetry.unit("period_rms_um") == "um"
    k0, rows = run_once(c)
    first = c.status().learning
    errors = first.errors_um
    assert first.iteration == len(errors) >= 30  # 2 s of 10 ms periods, three an iteration, after the ramp-in
    # from ~0.17 um (0.4 % of the line: the feedforward inverts the model, the rest is its error)
    # to under 0.1 % of it within ten iterations, never worse than unlearned
    assert errors[0] > 0.1
    assert min(errors[:10]) < min(0.04, 0.3 * errors[0]), errors
    assert max(errors[1:]) <= 1.1 * errors[0]
    # the rows carry it: the table played, and the error of each whole period falls with it
    k = rows["k"]
    period_rms = rows["period_rms_um"][(k - k0) % 100 == 99]
    assert period_rms[-20:].max() < 0.3 * period_rms[25]  # 0.25 s in (after the ramp-in), and at the end
    assert rows["learn_iter"].max() == first.table
    saved = Path(first.saved)
    assert saved.is_file() and saved.parent == tiny_model[0].with_name(tiny_model[0].stem + ".learned")
    assert json.loads(saved.read_text())["key"] == first.key

    # started again: the first iteration of the second run is at the learned error, not the unlearned
    n_before = first.iteration
    c.start()
    stream = run_cli("client", "--command", daemon["cmd"], "--telemetry", daemon["pub"], "stream", "--seconds", "0.5",
                     timeout=120)
    c.stop()
    wait_state(c, "idle")
    assert stream.returncode == 0, stream.stderr
    assert "# learning:" in stream.stdout
    lines = [line.split() for line in stream.stdout.splitlines() if line and not line.startswith("#")]
    assert lines and all(len(cols) == 7 for cols in lines)  # t yd y e u, then the table and the period's RMS
    second = c.status().learning
    assert second.iteration > n_before
    assert second.errors_um[n_before] < 3 * first.best_rms_error_um


def test_what_cannot_be_learned_is_refused_and_nothing_changes(daemon):
    c = daemon["client"]
    c.load_builtin(RASTER, duration_s=1.0, learn=True)
    before = c.status()
    for ref, code, words in [("step", "bad_value", "does not repeat"),
                             ("sine:freq=3.14159,center=50,amplitude=5", "bad_value", "not a whole number"),
                             ("sine:freq=1,center=50,amplitude=5", "bad_value", "must run for at least"),
                             ("sine:freq=1000,center=50,amplitude=20", "cannot_follow", "1000 Hz")]:
        with pytest.raises(ProtocolError) as exc:
            c.load_builtin(ref, duration_s=1.0, learn=True)
        assert exc.value.code == code and words in exc.value.message, exc.value.message
    with pytest.raises(ProtocolError) as exc:
        c.call("load_reference", {"dt": 1e-4, "append": True, "learn": True}, np.full(100, 50.0))
    assert exc.value.code == "bad_request"
    after = c.status()
    assert after.reference.name == before.reference.name and after.learning.key == before.learning.key
    assert after.telemetry.fields == before.telemetry.fields


def test_binary_setpoints_learn_with_their_declared_period_and_a_new_controller_ends_learning(daemon):
    c = daemon["client"]
    t = np.arange(10_000) * 1e-4
    yd = 50.0 + 10.0 * np.sin(2 * np.pi * 50.0 * t)
    c.load_setpoints(yd, 1e-4, learn_period_s=0.02)
    s = c.status()
    assert s.learning is not None and s.learning.frame_samples == 200
    c.set_controller("pid")
    s = c.status()
    assert s.learning is None and "learn_iter" not in s.telemetry.fields
    c.set_controller("inverse-feedforward+pid")
