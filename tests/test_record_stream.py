"""`stagehil client record` as a user runs it, against a real PUB socket publishing the daemon's
telemetry framing: rows reach the file while recording, a SIGKILL of the recorder loses nothing
flushed, Ctrl-C leaves a complete file, a gap is written as a gap, and no telemetry at all is
an error without a file."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq

from harness import ROOT, bind_any, ctrl_c, run_cli, silent_endpoint
from stagehil.wire import telemetry
from stagehil.workflows.record import read_recording


FIELDS = ["t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v", "fault_code"]
N = 100  # rows per batch, as the daemon's 100 Hz batches at 10 kHz
DT = 1e-4


class Publisher(threading.Thread):
    """Batches of the daemon's framing at about 100 Hz; ``skip`` rows once when asked."""

    def __init__(self):
        super().__init__(daemon=True)
        self.sock = zmq.Context.instance().socket(zmq.PUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.addr = bind_any(self.sock)
        self.k = 1000
        self.seq = 0
        self.skip = 0
        self.stop = False
        self.skipped_at: int | None = None

    def run(self):
        while not self.stop:
            if self.skip:
                self.skipped_at, self.k, self.skip = self.k, self.k + self.skip, 0
            k = np.arange(self.k, self.k + N, dtype=float)
            rows = np.column_stack([k * DT, k] + [np.sin(k * DT)] * (len(FIELDS) - 2))
            self.sock.send_multipart(telemetry.encode_telemetry(self.seq, self.k, DT, self.k * DT, FIELDS, rows))
            self.seq += 1
            self.k += N
            time.sleep(0.01)
        self.sock.close(0)


def recorder(addr: str, path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "stagehil.cli", "client", "--telemetry", addr,
                             "--json", "record", str(path), *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def rows_in(path) -> int:
    try:
        return read_recording(path)[0].shape[0]
    except Exception:
        return 0


def wait_rows(path, at_least: int, proc, bound_s: float = 60.0) -> int:
    deadline = time.monotonic() + bound_s  # a bound against a hang, not a timing claim
    while time.monotonic() < deadline:
        n = rows_in(path)
        if n >= at_least:
            return n
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.05)
    raise AssertionError(f"{path}: {rows_in(path)} rows, waited for {at_least}")


@pytest.fixture
def publisher():
    pub = Publisher()
    pub.start()
    yield pub.addr, pub
    pub.stop = True
    pub.join(5)


def contiguous(data) -> bool:
    k = data["k"]
    return bool(np.all(np.diff(k) == 1))


def test_rows_reach_the_file_while_recording_and_a_sigkill_loses_none_of_them(publisher, tmp_path):
    addr, pub = publisher
    path = tmp_path / "live.h5"
    proc = recorder(addr, path, "--forever")
    flushed = wait_rows(path, 2000, proc)  # readable while the recorder still writes it
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    data, meta = read_recording(path)  # SWMR: the file of a writer that died opens
    assert data.shape[0] >= flushed and contiguous(data) and meta["gaps"] == []
    assert data["k"][0] == meta["k_first"]


def test_ctrl_c_leaves_a_complete_file_and_says_so(publisher, tmp_path):
    addr, pub = publisher
    path = tmp_path / "ctrlc.h5"
    proc = recorder(addr, path, "--forever")
    wait_rows(path, 1000, proc)
    out, err = ctrl_c(proc)
    assert proc.returncode == 0 and "Traceback" not in err
    result = __import__("json").loads(out)
    data, _ = read_recording(path)
    assert result["ended_by"] == "Ctrl-C" and result["rows"] == data.shape[0] and contiguous(data)
    import h5py

    with h5py.File(path, "r") as f:  # closed cleanly: plain h5py opens it too
        assert f["signals"].shape[0] == data.shape[0]


def test_a_gap_in_the_stream_is_written_as_a_gap(publisher, tmp_path):
    addr, pub = publisher
    path = tmp_path / "gap.h5"
    proc = recorder(addr, path, "--seconds", "60")
    wait_rows(path, 1000, proc)
    pub.skip = 730
    wait_rows(path, rows_in(path) + 1000, proc)
    out, _ = ctrl_c(proc)
    data, meta = read_recording(path)
    assert meta["gaps"] == [[pub.skipped_at, 730]]
    assert __import__("json").loads(out)["missed_rows"] == 730
    k = data["k"]
    jump = np.flatnonzero(np.diff(k) != 1)
    assert len(jump) == 1 and k[jump[0]] == pub.skipped_at - 1 and k[jump[0] + 1] == pub.skipped_at + 730


def test_no_telemetry_is_an_error_asking_whether_the_daemon_runs_and_writes_no_file(tmp_path):
    path = tmp_path / "none.h5"
    with silent_endpoint() as nothing:
        proc = run_cli("client", "--telemetry", nothing, "record", str(path), "--wait", "1")
    assert proc.returncode == 2 and "is the daemon running" in proc.stderr
    assert not path.exists()
