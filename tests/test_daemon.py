"""The daemon as a user runs it: `stagehil run` in a real subprocess, real ZeroMQ sockets."""

from __future__ import annotations

import json
import math
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq

from conftest import ROOT, run_cli
from stagehil import protocol
from stagehil.client import Client
from stagehil.config import load_config
from stagehil.simulate import run_simulation


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def daemon(kp_config, tmp_path_factory):
    """A daemon on the simulated stage with the session's KP model, on free loopback ports."""
    model_path, base_config = kp_config
    cmd_port, pub_port = free_port(), free_port()
    text = base_config.read_text()
    text = text.replace('bind = "tcp://127.0.0.1:5556"', f'bind = "tcp://127.0.0.1:{cmd_port}"')
    text = text.replace('pub = "tcp://127.0.0.1:5555"', f'pub = "tcp://127.0.0.1:{pub_port}"')
    # No SCHED_FIFO in the suite: a spinning real-time loop on a 2-core CI machine would starve it.
    text = text.replace('realtime = "auto"', 'realtime = "off"')
    # A shorter identification excitation, for the daemon-job test.
    assert text.count("seed = 1\n") == 1
    text = text.replace("seed = 1\n", "seed = 1\nreversals = 10\nvalidation_s = 1.0\n")
    config = tmp_path_factory.mktemp("daemon") / "daemon.toml"
    config.write_text(text)
    proc = subprocess.Popen(
        [sys.executable, "-m", "stagehil.cli", "run", "--config", str(config)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    client = Client(f"tcp://127.0.0.1:{cmd_port}", f"tcp://127.0.0.1:{pub_port}", timeout_s=2.0)
    deadline = time.monotonic() + 120.0
    while True:
        try:
            client.status()
            break
        except Exception:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise RuntimeError(f"daemon did not come up: {proc.stderr.read()}")
            time.sleep(0.5)
    yield {"proc": proc, "client": client, "config": config, "cmd": f"tcp://127.0.0.1:{cmd_port}",
           "pub": f"tcp://127.0.0.1:{pub_port}"}
    client.close()
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def wait_state(client: Client, state: str, timeout_s: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = client.status()
        if status["state"] == state:
            return status
        time.sleep(0.05)
    raise AssertionError(f"state {status['state']!r}, expected {state!r}")


def test_status_reports_the_contract(daemon):
    s = daemon["client"].status()
    assert s["state"] == "idle" and s["fault"] is None
    assert s["controller"]["name"] == "adaptive-kp-inverse"
    assert s["loop"]["dt"] == pytest.approx(1e-4)
    assert s["telemetry"]["fields"][:7] == ["t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v"]
    assert {"y_min_um", "y_max_um", "u_min_v", "u_max_v"} <= set(s["limits"])


def test_tracks_paper_triangle_as_simulate_does(daemon, kp_config):
    c = daemon["client"]
    c.load_builtin("paper-triangle", duration_s=10.0)
    k_start = c.start()["k_start"]
    fields, rows, missed = c.telemetry(seconds=3.0)
    c.stop()
    wait_state(c, "idle")
    k = rows[:, fields.index("k")]
    settled = rows[k >= k_start + 10_000]  # after 1 s, as `--settle 1`
    assert settled.shape[0] > 5_000
    assert missed == 0
    e = settled[:, fields.index("e_um")]
    rms_daemon = float(np.sqrt(np.mean(e * e)))
    cfg = load_config(kp_config[1])
    offline, _, _ = run_simulation(cfg, controller="adaptive-kp-inverse", reference="paper-triangle", duration_s=3.0, settle_s=1.0)
    # The same cycle, controller and stage; the daemon's run starts from a stage that sat idle.
    assert rms_daemon == pytest.approx(offline["rms_error_um"], rel=0.5)
    assert rms_daemon < 0.05


def test_bad_requests_get_error_codes_change_nothing_and_leave_no_telemetry_gap(daemon):
    ctx = zmq.Context.instance()
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.setsockopt(zmq.RCVTIMEO, 3000)
    req.connect(daemon["cmd"])
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RCVTIMEO, 3000)
    sub.setsockopt(zmq.SUBSCRIBE, b"tel")
    sub.connect(daemon["pub"])
    before = daemon["client"].status()
    bad = [
        ([b"{not json"], "bad_json"),
        ([json.dumps({"cmd": "start", "args": {"now": True}}).encode()], "bad_request"),
        ([json.dumps({"cmd": "set_params", "args": {"params": "fast"}}).encode()], "bad_request"),
        ([json.dumps({"cmd": "warp", "args": {}}).encode()], "unknown_command"),
        (protocol.encode_request("load_reference", {"dt": 1e-4}, np.array([10.0, math.nan, 12.0])), "bad_value"),
        (protocol.encode_request("load_reference", {"dt": 1e-4}, np.array([10.0, 500.0])), "outside_limits"),
        ([json.dumps({"cmd": "load_reference", "args": {"dt": 1e-4}}).encode(), b"\0" * (protocol.DEFAULT_MAX_BYTES + 8)], "too_large"),
        ([json.dumps({"cmd": "reset_fault", "args": {}}).encode()], "bad_state"),
    ]
    headers = []
    for frames, code in bad:
        req.send_multipart(frames)
        reply = json.loads(req.recv())
        assert reply["ok"] is False and reply["error"]["code"] == code, (code, reply)
        assert reply["error"]["message"]
        while True:  # keep draining telemetry between requests
            try:
                msg = sub.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                break
            if msg[0] == b"tel":
                headers.append(protocol.decode_telemetry(msg)[0])
    time.sleep(0.3)
    for _ in range(20):
        msg = sub.recv_multipart()
        if msg[0] == b"tel":
            headers.append(protocol.decode_telemetry(msg)[0])
    after = daemon["client"].status()
    assert after["state"] == before["state"] and after["reference"] == before["reference"]
    assert len(headers) > 5
    assert sum(protocol.gap_between(a, b) for a, b in zip(headers, headers[1:])) == 0
    req.close(0)
    sub.close(0)


def test_estop_latches_a_fault_until_reset(daemon):
    c = daemon["client"]
    c.estop()
    s = c.status()
    assert s["state"] == "fault" and "estop" in s["fault"]
    with pytest.raises(protocol.CommandError, match="fault"):
        c.start()
    c.reset_fault()
    assert c.status()["state"] == "idle"


def test_a_client_written_from_the_protocol_doc_alone(daemon, tmp_path):
    """The example in docs/protocol.md, with nothing but pyzmq and numpy, against the daemon."""
    doc = (ROOT / "docs" / "protocol.md").read_text()
    code = re.search(r"```python\n(.*?)```", doc, re.S).group(1)
    code = code.replace("tcp://127.0.0.1:5556", daemon["cmd"]).replace("tcp://127.0.0.1:5555", daemon["pub"])
    script = tmp_path / "doc_client.py"
    script.write_text(code)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    rms = float(re.search(r"RMS error over \d+ cycles: ([0-9.]+) um", proc.stdout).group(1))
    assert rms < 0.5  # the first second includes the ramp-in from rest
    wait_state(daemon["client"], "idle")


def test_the_cli_client_loads_starts_streams_and_records(daemon, tmp_path):
    common = ["client", "--command", daemon["cmd"], "--telemetry", daemon["pub"]]
    assert run_cli(*common, "load", "paper-triangle", "--duration", "5").returncode == 0
    assert run_cli(*common, "start").returncode == 0
    rec = tmp_path / "live.h5"
    proc = run_cli(*common, "--json", "record", str(rec), "--seconds", "1.5")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["rows"] > 5_000 and result["missed_rows"] == 0
    from stagehil.record import read_recording

    rows, meta = read_recording(rec)
    assert "e_um" in meta["fields"] and rows.size == result["rows"]
    assert run_cli(*common, "stop").returncode == 0
    wait_state(daemon["client"], "idle")


def test_identify_runs_as_a_daemon_job_and_the_loop_uses_the_new_model(daemon, tmp_path):
    c = daemon["client"]
    out = tmp_path / "job-kp.json"
    reply = c.request("identify", {"out": str(out)})
    assert reply["job"]["name"] == "identify" and reply["job_result"]["state"] == "collecting"
    with pytest.raises(protocol.CommandError, match="identification in progress"):
        c.start()  # the stage is busy: the loop refuses, the service stays responsive
    deadline = time.monotonic() + 300.0
    while True:
        result = c.status()["job_result"]
        if result["state"] in ("done", "failed", "aborted") or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert result["state"] == "done", result
    assert out.exists() and result["model_path"] == str(out)
    assert result["validation"]["max_error_pct"] < 2.0
    status = c.status()
    assert status["state"] == "idle" and status["job"] is None


def test_sigterm_ends_the_daemon_cleanly(daemon):
    proc = daemon["proc"]
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    took = time.monotonic() - t0  # reported, not asserted (a shared machine)
    print(f"SIGTERM to exit: {took:.2f} s")
    assert "daemon.stopped" in proc.stderr.read()


def test_a_driver_from_another_package_is_found(tmp_path):
    """A third-party package that registers the entry point is a driver, without touching stagehil."""
    site = tmp_path / "site"
    (site / "fake_stagehil_driver-0.1.dist-info").mkdir(parents=True)
    (site / "fake_stagehil_driver-0.1.dist-info" / "METADATA").write_text("Metadata-Version: 2.1\nName: fake-stagehil-driver\nVersion: 0.1\n")
    (site / "fake_stagehil_driver-0.1.dist-info" / "entry_points.txt").write_text(
        "[stagehil.drivers]\nfake = fake_stagehil_driver:FakeDriver\n"
    )
    (site / "fake_stagehil_driver.py").write_text(
        "import pydantic\n"
        "class Options(pydantic.BaseModel):\n"
        "    model_config = pydantic.ConfigDict(extra='forbid')\n"
        "    gain: float = 1.0\n"
        "class FakeDriver:\n"
        "    Options = Options\n"
        "    def __init__(self, options): self.options = options\n"
    )
    config = tmp_path / "fake.toml"
    config.write_text('[driver]\nname = "fake"\n\n[driver.options]\ngain = 2.0\n')
    env_code = (
        "import sys; sys.path.insert(0, %r);"
        "from stagehil.daq import available_drivers, create_driver;"
        "assert 'fake' in available_drivers() and 'sim' in available_drivers();"
        "d = create_driver('fake', {'gain': 2.0}); print(type(d).__name__, d.options.gain)" % str(site)
    )
    proc = subprocess.run([sys.executable, "-c", env_code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "FakeDriver 2.0"
    # Swapping drivers is one line of config: the same file validates against the other driver.
    bad = subprocess.run(
        [sys.executable, "-c", "import sys; sys.path.insert(0, %r); from stagehil.cli import main; sys.exit(main(['config', 'check', %r]))" % (str(site), str(config))],
        capture_output=True, text=True, timeout=60,
    )
    assert bad.returncode == 0, bad.stderr
