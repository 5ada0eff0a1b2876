"""The daemon as a user runs it: `stagehil run` in a real subprocess, real ZeroMQ sockets."""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq

from harness import (REPLY_TIMEOUT_S, ROOT, SIM_CONFIG, daemon_settings, drain_headers, private_config, reset_daemon, run_cli,
                     run_cli_at_once, set_args, stop_daemon, subscribed, wait_state)
from stagehil.wire import commands, errors, telemetry
from stagehil.wire.client import Client

from stagehil.config import load_config
from stagehil.workflows.simulate import run_simulation


@pytest.fixture(scope="module")
def module_daemon(kp_config, spawn_daemon, tmp_path_factory):
    """A daemon on the simulated stage with the session's KP model, on ports it picked."""
    d = spawn_daemon(kp_config[1], tmp_path_factory.mktemp("daemon"))
    yield d
    stop_daemon(d)


@pytest.fixture
def daemon(module_daemon):
    """The module's daemon, put back as it started before each test (``harness.reset_daemon``):
    a test that failed half-way leaves nothing behind for the next."""
    reset_daemon(module_daemon)
    return module_daemon


def test_status_reports_the_contract(daemon):
    s = daemon["client"].status()
    assert s.state == "idle" and s.fault is None
    assert s.controller.name == "inverse-feedforward+pid"  # the default
    assert s.loop.dt == pytest.approx(1e-4)
    assert s.telemetry.fields[:7] == ["t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v"]
    assert s.limits.y_min_um < s.limits.y_max_um and s.limits.u_min_v < s.limits.u_max_v
    assert s.unknown_keys() == []  # the daemon's reply has exactly the documented keys
    assert [c.name for c in s.telemetry.columns] == s.telemetry.fields  # the schema, every column with its unit
    assert s.telemetry.unit("y_um") == "um" and s.telemetry.unit("u_v") == "V" and "paper-triangle" in s.builtins
    # It was told port 0: status names the port it bound, where a subscriber connects.
    assert daemon["settings"]["telemetry.pub"].endswith(":0")
    assert s.telemetry.pub == daemon["pub"] and not daemon["pub"].endswith(":0")


def test_tracks_paper_triangle_as_simulate_does(daemon, kp_config):
    c = daemon["client"]
    c.load_builtin("paper-triangle", duration_s=10.0)
    k_start = c.start().k_start
    # 3 s of loop time, however long a loaded machine takes to run them (bounded, not timed).
    rows, missed = c.telemetry(seconds=120.0, until_k=k_start + 30_000)
    c.stop()
    wait_state(c, "idle")
    k = rows["k"]
    settled = rows.where((k >= k_start + 10_000) & (k < k_start + 30_000))  # after 1 s, as `--settle 1`
    assert len(settled) == 20_000
    assert missed == 0
    e = settled["e_um"]
    rms_daemon = float(np.sqrt(np.mean(e * e)))
    cfg = load_config(kp_config[1])
    offline, _, _ = run_simulation(cfg, controller="inverse-feedforward+pid", reference="paper-triangle", duration_s=3.0, settle_s=1.0)
    # The same cycle, controller and stage; the daemon's run starts from a stage that sat idle.
    assert rms_daemon == pytest.approx(offline["rms_error_um"], rel=0.5)
    assert rms_daemon < 0.05


def test_bad_requests_get_error_codes_change_nothing_and_leave_no_telemetry_gap(daemon):
    ctx = zmq.Context.instance()
    req = ctx.socket(zmq.REQ)
    req.setsockopt(zmq.LINGER, 0)
    req.setsockopt(zmq.RCVTIMEO, int(REPLY_TIMEOUT_S * 1000))
    req.connect(daemon["cmd"])
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RCVTIMEO, int(REPLY_TIMEOUT_S * 1000))
    sub.setsockopt(zmq.SUBSCRIBE, b"tel")
    sub.connect(daemon["pub"])
    before = daemon["client"].status()
    bad = [
        ([b"{not json"], "bad_json"),
        ([json.dumps({"cmd": "start", "args": {"now": True}}).encode()], "bad_request"),
        ([json.dumps({"cmd": "set_params", "args": {"params": "fast"}}).encode()], "bad_request"),
        ([json.dumps({"cmd": "warp", "args": {}}).encode()], "unknown_command"),
        (commands.encode_request("load_reference", {"dt": 1e-4}, np.array([10.0, math.nan, 12.0])), "bad_value"),
        (commands.encode_request("load_reference", {"dt": 1e-4}, np.array([10.0, 500.0])), "outside_limits"),
        ([json.dumps({"cmd": "load_reference", "args": {"dt": 1e-4}}).encode(), b"\0" * (commands.DEFAULT_MAX_BYTES + 8)], "too_large"),
        ([json.dumps({"cmd": "reset_fault", "args": {}}).encode()], "bad_state"),
    ]
    headers = []
    for frames, code in bad:
        req.send_multipart(frames)
        reply = json.loads(req.recv())
        assert reply["ok"] is False and reply["error"]["code"] == code, (code, reply)
        assert reply["error"]["message"]
        drain_headers(sub, headers)  # keep draining telemetry between requests
    for _ in range(20):  # and telemetry still flows (each receive bounded by REPLY_TIMEOUT_S)
        msg = sub.recv_multipart()
        if msg[0] == b"tel":
            headers.append(telemetry.decode_telemetry(msg).header)
    after = daemon["client"].status()
    assert after.state == before.state and after.reference == before.reference
    assert len(headers) > 5
    assert sum(telemetry.gap_between(a, b) for a, b in zip(headers, headers[1:])) == 0
    req.close(0)
    sub.close(0)


def test_estop_latches_a_fault_until_reset(daemon):
    c = daemon["client"]
    c.estop()
    s = c.status()
    assert s.state == "fault" and "estop" in s.fault
    with pytest.raises(errors.CommandError, match="fault"):
        c.start()
    c.reset_fault()
    assert c.status().state == "idle"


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
    assert result["rows"] > 1_000 and result["missed_rows"] == 0  # however fast a loaded machine ran the loop
    from stagehil.workflows.record import read_recording

    rows, meta = read_recording(rec)
    assert "e_um" in meta["fields"] and rows.size == result["rows"]
    assert run_cli(*common, "stop").returncode == 0
    wait_state(daemon["client"], "idle")


def test_identify_runs_as_a_job_while_status_answers_and_telemetry_flows(daemon, tmp_path):
    c = daemon["client"]
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"tel")
    sub.connect(daemon["pub"])
    headers = subscribed(sub)  # the subscription is live before the job starts
    out = tmp_path / "job-kp.json"
    reply = c.request("identify", {"out": str(out)})
    assert reply["job"]["name"] == "identify" and reply["job_result"]["state"] == "collecting"
    with pytest.raises(errors.CommandError, match="identification in progress"):
        c.start()  # the stage is busy: refused, and the service stays responsive
    states, latencies_ms = set(), []
    deadline = time.monotonic() + 1200.0  # a bound against a hang: the fit runs at nice 10, a busy machine starves it
    while time.monotonic() < deadline:
        t0 = time.monotonic()
        result = c.status().job_result  # answers through collecting, fitting and the model reload
        latencies_ms.append((time.monotonic() - t0) * 1e3)
        states.add(result.state)
        drain_headers(sub, headers)
        if result.state in ("done", "failed", "aborted"):
            break
        time.sleep(0.02)
    sub.close(0)
    print(f"status during the job: {len(latencies_ms)} requests, max {max(latencies_ms):.1f} ms")  # reported only
    assert result.state == "done", result
    assert {"collecting", "fitting"} <= states
    assert out.exists() and result.model_path == str(out) and result.model_loaded is True
    assert result.validation.max_error_pct < 2.0
    assert len(headers) > 10
    assert sum(telemetry.gap_between(a, b) for a, b in zip(headers, headers[1:])) == 0  # no telemetry gap
    status = c.status()
    assert status.state == "idle" and status.job is None and status.job_result.state == "done"


def test_a_second_daemon_on_the_same_stage_exits_2_naming_what_is_taken(daemon, kp_config):
    first_pid = daemon["proc"].pid
    # Three would-be second daemons, started together (each is refused on its own account).
    # The same stage on other ports (port 0 picks others): still taken (one daemon per stage,
    # whatever its ports).
    other_ports = ["--config", str(kp_config[1]), *set_args(daemon_settings())]
    # Another stage on the first daemon's command port: the address is what is taken.
    other_stage = ["--config", str(kp_config[1]), *set_args(daemon_settings(seed=11, **{"command.bind": daemon["cmd"]}))]
    same, on_other_ports, on_other_stage = run_cli_at_once(
        *(("run", *args) for args in (daemon["args"], other_ports, other_stage)), timeout=120)
    assert same.returncode == 2, same.stderr
    lines = [line for line in same.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in same.stderr
    assert "already driven by another stagehil daemon" in lines[0] and f"pid {first_pid}" in lines[0]
    assert "(simulated, in the scope $STAGEHIL_SIM_SCOPE = 'pytest-" in lines[0]  # the session's own scope
    proc = on_other_ports
    assert proc.returncode == 2 and "already driven" in proc.stderr, proc.stderr
    proc = on_other_stage
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"command.bind = '{daemon['cmd']}': address already in use" in proc.stderr
    assert daemon["client"].status().state in ("idle", "running")  # the first one never noticed


def test_a_simulated_stage_is_claimed_in_its_scope_and_real_hardware_machine_wide(monkeypatch):
    """The claim of a simulated stage is made in the scope $STAGEHIL_SIM_SCOPE names: a test
    session's daemons and the one `make run` serves on the same simulated stage do not collide,
    two in one scope do. A real card is one card: its claim ignores the scope."""
    from stagehil.daemon.startup import SIM_SCOPE_ENV, DeviceLock
    from stagehil.errors import UnavailableError

    sim = f"sim:options-test-{time.monotonic_ns()}"  # a stage no one else claims
    monkeypatch.setenv(SIM_SCOPE_ENV, "")
    with DeviceLock(sim, simulated=True):  # the machine-wide claim: what `make run` holds
        with DeviceLock(sim, simulated=True, scope="session-a"), DeviceLock(sim, simulated=True, scope="session-b"):
            with pytest.raises(UnavailableError, match=r"simulated, in the scope \$STAGEHIL_SIM_SCOPE = 'session-a'"):
                DeviceLock(sim, simulated=True, scope="session-a").acquire()
        with pytest.raises(UnavailableError, match="already driven by another stagehil daemon"):
            DeviceLock(sim, simulated=True).acquire()
    monkeypatch.setenv(SIM_SCOPE_ENV, "session-a")
    assert DeviceLock(sim, simulated=True).scope == "session-a"  # the environment's scope by default
    card = f"pci:0000:{time.monotonic_ns() % 256:02x}:00.0-test"
    with DeviceLock(card):
        for scope in ("session-b", "", None):
            with pytest.raises(UnavailableError, match="already driven") as info:
                DeviceLock(card, scope=scope).acquire()  # whatever anyone sets
            assert "simulated" not in str(info.value)


def test_the_claim_follows_what_the_driver_says_it_is():
    from stagehil.daemon.startup import stage_claim

    assert stage_claim(load_config(SIM_CONFIG)).scope.startswith("pytest-")  # conftest's scope for this session
    emulated = load_config(ROOT / "config" / "pci1710-emulated.toml")
    assert stage_claim(emulated).scope.startswith("pytest-")  # the register emulator simulates a card
    real = load_config(ROOT / "config" / "pci1710.toml")
    claim = stage_claim(real)
    assert claim.scope == "" and claim.device.startswith("pci1710:pci:")  # a real card: machine-wide


@pytest.mark.parametrize(
    "change, expected",
    [
        ({"controller.name": "adaptive-kp-inversee"}, "unknown controller 'adaptive-kp-inversee'"),
        ({}, "needs a KP model"),  # no model file
        ({"loop.realtim": "off"}, "loop.realtim: unknown key"),  # an override is checked as the file is
        ({"command.bind": "tcp://127.0.0.1"}, "command.bind"),
    ],
)
def test_config_check_and_run_reject_a_bad_config_in_one_line_with_exit_2(tmp_path, change, expected):
    config, _ = private_config(tmp_path)  # a copy whose [model] path is in tmp_path: no file there
    settings = set_args({**daemon_settings(seed=21), **change})  # not the module daemon's stage
    commands = (("config", "check", str(config), *settings), ("run", "--config", str(config), *settings))
    for args, proc in zip(commands, run_cli_at_once(*commands, timeout=120)):  # both at once
        assert proc.returncode == 2, (args, proc.stderr)
        assert expected in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]  # the last: `run`'s
    assert len(lines) <= 2, proc.stderr  # `run`: the message, nothing else


def test_with_a_fresh_numba_cache_every_command_answers_and_kill_9_leaves_no_process(kp_config, spawn_daemon,
                                                                                      tmp_path):
    """A daemon whose compiled kernels are not cached yet: it compiles them all before it is
    ready, so nothing compiles inside the loop. Then the hardest way to end it."""
    import os

    cache = tmp_path / "numba-cache"
    cache.mkdir()
    d = spawn_daemon(kp_config[1], tmp_path, daemon_settings(seed=5), env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
    try:
        c = d["client"]
        compiled_before_ready = set(cache.rglob("*.nbi"))
        assert c.load_builtin("paper-triangle", duration_s=3.0).reference.samples == 30_000
        assert c.start().state == "running"
        assert c.status().state == "running"
        c.stop()
        wait_state(c, "idle")
        for name in ("smc", "pid", "adaptive-kp", "adaptive-kp-inverse"):
            assert c.set_controller(name).controller.name == name
        assert compiled_before_ready  # it did compile into the empty cache, all of it before it was ready:
        assert set(cache.rglob("*.nbi")) == compiled_before_ready  # a run and every controller compiled nothing
        main = d["proc"].pid
        children = [p for p in _pids() if _ppid(p) == main]
        assert children, "the loop process should be a child of the main process"
        d["proc"].send_signal(signal.SIGKILL)
        d["proc"].wait(10)
        t0 = time.monotonic()
        while any(_alive(p) for p in children) and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        print(f"kill -9: children gone after {time.monotonic() - t0:.2f} s")  # reported, not asserted
        assert not any(_alive(p) for p in children)
    finally:
        stop_daemon(d)


def _pids() -> list[int]:
    import os

    return [int(p) for p in os.listdir("/proc") if p.isdigit()]


def _ppid(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return -1


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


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
        "from stagehil.runtime.daq import Capabilities\n"
        "class FakeDriver:\n"
        "    Options = Options\n"
        "    def __init__(self, options): self.options = options\n"
        "    def capabilities(self):\n"
        "        return Capabilities('fake', 1, 1, (0.0, 10.0), (0.0, 10.0), 16, 16)\n"
        # The rest of the driver protocol (stagehil.runtime.daq.Driver): config check builds the
        # loop's cycle on it, as the loop process does, without opening it.
        "    def open(self, period_s, ai, ao): pass\n"
        "    def read(self, out): out[0] = 0.0\n"
        "    def write(self, v): pass\n"
        "    def safe_state(self): pass\n"
        "    def close(self): pass\n"
    )
    config = tmp_path / "fake.toml"
    config.write_text('[driver]\nname = "fake"\n\n[driver.options]\ngain = 2.0\n\n[controller]\nname = "pid"\n')
    env_code = (
        "import sys; sys.path.insert(0, %r);"
        "from stagehil.runtime.daq import available_drivers, create_driver;"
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


def test_a_subscriber_that_never_reads_stalls_neither_the_loop_nor_the_others(daemon):
    """PUB drops for a subscriber whose queue is full (its high-water mark) and goes on: the
    reading subscriber receives every row, the loop's overruns do not grow out of line."""
    ctx = zmq.Context.instance()
    stuck = []
    for _ in range(3):  # subscribed, never read, small queues
        s = ctx.socket(zmq.SUB)
        s.setsockopt(zmq.LINGER, 0)
        s.setsockopt(zmq.RCVHWM, 10)
        s.setsockopt(zmq.RCVBUF, 4096)
        s.setsockopt(zmq.SUBSCRIBE, b"")
        s.connect(daemon["pub"])
        stuck.append(s)
    c = daemon["client"]
    before = c.status().loop.cycles
    rows, missed = c.telemetry(seconds=120.0, until_k=before + 40_000)  # 4 s of loop time
    assert missed == 0 and len(rows) >= 30_000
    assert c.status().telemetry.dropped == 0  # the publisher kept up with the loop's ring
    for s in stuck:
        s.close(0)


def test_a_client_that_leaves_mid_request_does_not_wedge_the_command_socket(daemon):
    ctx = zmq.Context.instance()
    for _ in range(5):
        gone = ctx.socket(zmq.REQ)
        gone.setsockopt(zmq.LINGER, 0)
        gone.connect(daemon["cmd"])
        gone.send_multipart(commands.encode_request("status"))
        gone.close(0)  # before the reply: the daemon's reply has nowhere to go
    assert daemon["client"].status().state in ("idle", "running", "fault")  # the next client is served


def test_every_state_change_is_logged_once_with_its_origin(daemon):
    c = daemon["client"]
    if c.status().state == "fault":
        c.reset_fault()
    wait_state(c, "idle")
    marker = f"marker-{time.monotonic_ns()}"
    c.load_builtin("sine:amplitude=1,freq=2,center=20", duration_s=1.0)
    c.estop()
    c.reset_fault()
    c.status()
    try:
        c.request("set_params", {"params": {marker: 1}})  # refused: not logged as a command
    except Exception:
        pass
    deadline = time.monotonic() + REPLY_TIMEOUT_S
    while time.monotonic() < deadline:
        events = [json.loads(line) for line in daemon["log"].read_text().splitlines() if line.startswith("{")]
        commands = [e for e in events if e.get("event") == "command"]
        if commands and commands[-1]["cmd"] == "reset_fault":
            break
        time.sleep(0.1)
    last = [e["cmd"] for e in commands[-3:]]
    assert last == ["load_reference", "estop", "reset_fault"], last
    assert all("127.0.0.1" in (e["origin"] or "") for e in commands[-3:])
    assert not any(marker in json.dumps(e) for e in commands)


def test_a_frame_far_past_the_size_limit_is_dropped_by_the_socket_and_the_daemon_goes_on(daemon):
    ctx = zmq.Context.instance()
    big = ctx.socket(zmq.REQ)
    big.setsockopt(zmq.LINGER, 0)
    big.setsockopt(zmq.RCVTIMEO, 3000)
    big.connect(daemon["cmd"])
    big.send_multipart([json.dumps({"cmd": "load_reference", "args": {"dt": 1e-4}}).encode(),
                        b"\0" * (commands.DEFAULT_MAX_BYTES + 4 * 1024 * 1024)])
    with pytest.raises(zmq.Again):
        big.recv()  # no reply: libzmq dropped the peer before the frame was in memory whole
    big.close(0)
    assert daemon["client"].status().state in ("idle", "running", "fault")  # and the next client is served


# Last: it ends the module's daemon.
def test_sigterm_ends_the_daemon_cleanly(daemon):
    proc = daemon["proc"]
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
    took = time.monotonic() - t0  # reported, not asserted (a shared machine)
    print(f"SIGTERM to exit: {took:.2f} s")
    log = daemon["log"].read_text()
    assert "daemon.stopped" in log
    safe = [json.loads(line) for line in log.splitlines() if '"daemon.safe_state"' in line]
    assert len(safe) == 1 and safe[0]["outputs"] == "safe"  # the journal says where the outputs were left
