"""The daemon's own recorder (``[recorder]``): every run into a file of its own, with what
ran; a fault's wind-down in it; a recorder that dies shown in status and replaced.

A real daemon in a subprocess, real files, a real subscriber to compare against.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from stagehil.workflows.record import read_recording
from harness import daemon_settings, reset_daemon, stop_daemon, wait_state

FILE_TIMEOUT_S = 60.0  # bounds a hang; a loaded machine may be slow to close a file


@pytest.fixture(scope="module")
def module_rec_daemon(kp_config, spawn_daemon, tmp_path_factory):
    d = tmp_path_factory.mktemp("recorder")
    daemon = spawn_daemon(kp_config[1], d, daemon_settings(**{"recorder.dir": str(d / "runs"), "recorder.tail_s": 0.2}))
    daemon["runs"] = d / "runs"
    yield daemon
    stop_daemon(daemon)


@pytest.fixture
def rec_daemon(module_rec_daemon):
    reset_daemon(module_rec_daemon)
    return module_rec_daemon


def wait_for(condition, what: str):
    deadline = time.monotonic() + FILE_TIMEOUT_S
    while not condition():
        assert time.monotonic() < deadline, f"not within {FILE_TIMEOUT_S:g} s: {what}"
        time.sleep(0.05)


def closed_recording(client, runs_before: int) -> tuple[np.ndarray, dict]:
    """The file of run ``runs_before + 1``, once the recorder has closed it (its meta then
    says how it ended)."""
    deadline = time.monotonic() + FILE_TIMEOUT_S
    path = None
    while time.monotonic() < deadline:
        rec = client.status().recorder
        if rec.runs > runs_before and rec.file is None and path is None:
            path = Path(sorted(Path(rec.dir).glob("*.h5"), key=os.path.getmtime)[-1])
        if path is not None:
            data, meta = read_recording(path)
            if "ended_by" in meta:
                return data, meta
        time.sleep(0.1)
    raise AssertionError(f"no closed recording of run {runs_before + 1}: {client.status()['recorder']}")


def test_a_run_is_recorded_whole_with_what_ran(rec_daemon):
    c = rec_daemon["client"]
    assert rec_daemon["initial"].recorder.runs == 0  # its first status
    status = c.status()
    assert status.recorder.alive
    runs = status.recorder.runs
    c.load_builtin("paper-triangle", duration_s=1.0)
    k_start = c.start().k_start
    rows, missed = c.telemetry(seconds=120.0, until_k=k_start + 12_000)
    c.stop()  # at its end the last setpoint is held until stop: the run is start to idle
    wait_state(c, "idle")
    data, meta = closed_recording(c, runs)

    assert meta["recorded_by"] == "daemon" and meta["kind"] == "daemon"
    assert meta["controller"] == status.controller.name
    assert meta["params"] == status.controller.params
    assert meta["reference"]["name"].startswith("paper-triangle") and meta["reference"]["duration_s"] == 1.0
    assert meta["config"] == str(rec_daemon["config"]) and meta["model"] and meta["stagehil_version"]
    assert meta["end_state"] == "idle" and meta["fault"] is None
    # From the run's first cycle (a batch that holds it is kept whole) to past its end, no gap.
    k = data["k"]
    assert k[0] <= k_start < k[0] + 1_000 and k[-1] >= k_start + 10_000 + 2_000
    assert np.all(np.diff(k) == 1) and meta["gaps"] == [] and meta["missed_rows"] == 0
    assert meta["fields"] == list(rows.fields)
    # The same rows a subscriber got, where both have them.
    k_sub = rows["k"]
    both = np.intersect1d(k, k_sub)
    assert both.size > 9_000
    recorded = np.column_stack([data[f] for f in rows.fields])[np.isin(k, both)]
    np.testing.assert_array_equal(recorded, rows.where(np.isin(k_sub, both)).array)


def test_a_fault_and_its_ramp_to_safe_are_in_the_run_file(rec_daemon):
    c = rec_daemon["client"]
    runs = c.status().recorder.runs
    c.load_builtin("paper-triangle", duration_s=5.0)
    k_start = c.start().k_start
    c.telemetry(seconds=120.0, until_k=k_start + 3_000)
    c.estop()
    wait_state(c, "fault")
    data, meta = closed_recording(c, runs)
    c.reset_fault()
    assert meta["end_state"] == "fault" and meta["fault"] and meta["fault_cause"] == "estop"
    u = data["u_v"]
    assert abs(u[-1]) < 1e-6 and np.max(np.abs(u)) > 1.0  # it was driving, and ended at the safe value
    assert np.all(np.diff(data["k"]) == 1)


def test_a_killed_recorder_is_shown_leaves_a_readable_file_and_is_replaced(rec_daemon):
    c = rec_daemon["client"]
    runs = c.status().recorder.runs
    c.load_builtin("paper-triangle", duration_s=10.0)
    k_start = c.start().k_start
    c.telemetry(seconds=120.0, until_k=k_start + 5_000)
    rec = c.status().recorder
    wait_for(lambda: read_recording(rec.file)[0].shape[0] > 0, "a flush of the run's rows")  # read as it is written
    os.kill(rec.pid, signal.SIGKILL)
    wait_for(lambda: c.status().recorder.error is not None, "the killed recorder shown in status")
    shown = c.status()
    assert shown.state == "running"  # the run goes on without its recorder
    assert "exited" in shown.recorder.error and shown.recorder.file is None
    data, _ = read_recording(rec.file)  # what was flushed before the kill
    assert data.shape[0] > 0 and np.all(np.diff(data["k"]) == 1) and data["k"][0] <= k_start
    c.stop()
    wait_state(c, "idle")
    # a new one, started without waiting for it (the service never waits)
    wait_for(lambda: c.status().recorder.alive, "a new recorder")

    c.load_builtin("paper-triangle", duration_s=0.5)
    k_start = c.start().k_start
    c.telemetry(seconds=120.0, until_k=k_start + 2_000)
    c.stop()
    wait_state(c, "idle")
    data, meta = closed_recording(c, runs + 1)
    assert c.status().recorder.alive and c.status().recorder.pid != rec.pid
    assert meta["end_state"] == "idle" and data["k"][0] <= k_start and np.all(np.diff(data["k"]) == 1)
