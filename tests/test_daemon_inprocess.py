"""The daemon's two halves in this process: ``LoopState`` (the loop's state and command
handler) and ``Service.handle_request`` (decoding, checks, shared memory, ids), joined by an
in-process stand-in for the pipe. The real processes and sockets are in test_daemon.py."""

from __future__ import annotations

import json
import math
import os
import time
from collections import deque

import numpy as np
import pytest

from stagehil.wire import commands, errors
from stagehil.config import load_config
from stagehil.daemon import link as link_mod
from stagehil.daemon.loopproc import MAX_FIELDS, LoopState
from stagehil.daemon.messages import Call, Internal
from stagehil.daemon.service import Service
from stagehil.daemon.startup import check_config
from stagehil.daemon.trajectory import PAD, write_samples
from stagehil.errors import DriverError
from stagehil.runtime.loop import TelemetryRing


@pytest.fixture
def cfg(tiny_model):
    """config/sim.toml on the committed small stage model, realtime off."""
    return load_config(tiny_model[1], overrides={"loop.realtime": "off"})


def _loop_state(cfg):
    ring = TelemetryRing(4096, MAX_FIELDS)
    traj = np.zeros(10_000 + PAD)
    events = []
    st = LoopState(cfg, ring, traj, send_event=events.append)
    st.events = events
    st.traj = traj
    return st


@pytest.fixture
def loop(cfg):
    """A LoopState on the simulated stage with a private ring and trajectory buffer."""
    st = _loop_state(cfg)
    yield st
    st.close()


@pytest.fixture
def adaptive_loop(tiny_model):
    """The same, running the adaptive law (whose estimator gains are safe to change live)."""
    st = _loop_state(load_config(tiny_model[1], overrides={"loop.realtime": "off",
                                                             "controller.name": "adaptive-kp-inverse"}))
    yield st
    st.close()


def run(st: LoopState, n: int) -> None:
    for _ in range(n):
        st.cycle_fn(st.k_now + 1)


def call(st: LoopState, cmd, args=None):
    """Dispatch one call; returns the result or raises the refusal as a ProtocolError."""
    reply = st.dispatch(Call(1, str(cmd.value if isinstance(cmd, Internal) else cmd), args or {}))
    if not reply.ok:
        raise errors.ProtocolError(reply.code, reply.message)
    return reply.result


def load(st: LoopState, yd, *, append=False, at=0):
    write_samples(st.traj, at, np.asarray(yd, dtype=float))
    return call(st, Internal.LOAD, {"samples": len(yd), "name": "binary", "append": append, "at": at})


# -- LoopState ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "prepare, cmd, args, code",
    [
        (None, "start", {}, "bad_state"),  # nothing loaded
        (None, "stop", {}, "bad_state"),
        (None, "reset_fault", {}, "bad_state"),
        ("estop", "start", {}, "fault"),
        ("estop", "set_controller", {"name": "pid"}, "fault"),
        (None, "set_controller", {"name": "no-such-controller"}, "bad_value"),
        (None, "set_params", {"params": {"surface_hz": -1.0}}, "bad_value"),
        (None, Internal.LOAD, {"samples": 10, "name": "binary", "append": True, "at": 0}, "bad_state"),  # nothing to append to
    ],
)
def test_the_loop_refuses_with_a_code_and_changes_nothing(loop, prepare, cmd, args, code):
    if prepare:
        call(loop, prepare)
    before = (loop.state, loop.fault, loop.controller_name, dict(loop.controller_params), loop.playback.n, list(loop.fields))
    with pytest.raises(errors.ProtocolError) as info:
        call(loop, cmd, args)
    assert info.value.code == code and info.value.message
    after = (loop.state, loop.fault, loop.controller_name, dict(loop.controller_params), loop.playback.n, list(loop.fields))
    assert after == before
    run(loop, 10)  # and it still cycles


def test_a_failing_command_is_an_internal_error_reply_and_the_loop_goes_on(loop, tmp_path):
    reply = loop.dispatch(Call(7, Internal.RELOAD_MODEL.value, {"path": str(tmp_path / "missing.json")}))
    assert reply.id == 7 and not reply.ok and reply.code in ("internal", "bad_value")
    assert loop.state == "idle" and loop.model is not None
    rows = loop.ring.rows_written
    run(loop, 5)
    assert loop.ring.rows_written == rows + 5


def test_append_while_running_extends_the_source_and_a_later_start_replays_it_from_its_first_sample(loop):
    first = np.linspace(10.0, 20.0, 3000)
    load(loop, first)
    y0 = loop.y_last
    assert call(loop, "start")["state"] == "running"
    assert loop.playback.window()[0] == pytest.approx(y0)  # blended in from where the stage is
    run(loop, 1000)
    chunk = np.full(2000, 20.0)
    result = load(loop, chunk, append=True, at=loop.playback.n)
    assert result["appended"] == 2000 and result["reference"]["samples"] == 5000
    assert result["state"] == "running" and result["reference"]["remaining"] > 2000
    run(loop, 4500)  # past the end: the last setpoint is held
    assert loop.state == "running" and loop.playback.info(playing=True)["remaining"] == 0
    call(loop, "stop")
    run(loop, int(0.2 / loop.dt) + 5)
    assert loop.state == "idle" and any(e.kind == "done" for e in loop.events)
    # The source is as loaded (the ramp-in went into a private copy), so a second start
    # plays it again from 10 um, blended from where the stage now is (near 0 after the stop).
    np.testing.assert_array_equal(loop.traj[:3000], first)
    np.testing.assert_array_equal(loop.traj[3000:5000], chunk)
    call(loop, "start")
    windows = np.array([loop.playback.window()[0] for _ in range(3000)])
    assert windows[0] == pytest.approx(loop.y_last)
    ramp = loop.playback.n_ramp
    np.testing.assert_array_equal(windows[ramp:], first[ramp:3000])


def test_set_controller_switches_fields_from_the_next_cycle(loop):
    run(loop, 3)
    result = call(loop, "set_controller", {"name": "pid", "params": {"ki_per_s": 900.0}})
    assert result["controller"]["name"] == "pid" and result["controller"]["params"]["ki_per_s"] == 900.0
    assert result["fields"][8:] == ["p_i_v", "y_true_um"] and result["fields_from_k"] == loop.k_now + 1
    result = call(loop, "set_params", {"params": {"ki_per_s": 1100.0}})  # idle: any key, rebuilt
    assert result["controller"]["params"]["ki_per_s"] == 1100.0
    run(loop, 3)
    assert loop.ring.array[loop.k_now % loop.ring.capacity, 7] == loop.controller.tel[0]


def test_set_params_while_running_takes_safe_keys_live_and_refuses_the_others(adaptive_loop):
    loop = adaptive_loop
    load(loop, np.full(5000, 15.0))
    call(loop, "start")
    run(loop, 200)
    ctl = loop.controller
    result = call(loop, "set_params", {"params": {"gamma": 0.1}})
    assert loop.controller is ctl and result["controller"]["params"]["gamma"] == 0.1  # the same controller, live
    with pytest.raises(errors.ProtocolError) as info:
        call(loop, "set_params", {"params": {"surface_hz": 900.0}})
    assert info.value.code == "bad_state" and "surface_hz" in info.value.message
    with pytest.raises(errors.ProtocolError) as info:
        call(loop, "set_params", {"params": {"gamma": -1.0}})
    assert info.value.code == "bad_value"
    assert loop.controller.params.gamma == 0.1 and loop.state == "running"


def test_a_driver_error_latches_a_fault_with_the_output_safe_and_the_loop_keeps_cycling(loop):
    load(loop, np.full(5000, 30.0))
    call(loop, "start")
    run(loop, 1000)
    assert loop.driver.piezo_v > 10.0

    def broken(ai):
        raise DriverError("A/D conversion timed out (simulated)")

    good = loop.cycle._read
    loop.cycle._read = broken
    rows = loop.ring.rows_written
    run(loop, 20)
    assert loop.state == "fault" and "DriverError" in loop.fault and "timed out" in loop.fault
    assert [e.kind for e in loop.events].count("fault") == 1  # latched once, not once a cycle
    assert loop.ring.rows_written == rows + 20  # telemetry goes on (NaN rows while the read fails)
    assert math.isnan(loop.ring.array[loop.k_now % loop.ring.capacity, 3])
    loop.cycle._read = good
    run(loop, 50)
    assert loop.driver.piezo_v == pytest.approx(0.0)  # the safe value, held
    call(loop, "reset_fault")
    assert loop.state == "idle"


def test_a_fault_the_service_latches_ramps_the_output_out_and_keeps_its_first_cause(loop):
    """Internal.LATCH_FAULT, what the service sends when the amplifier's link is lost."""
    from stagehil.runtime.cycle import BASE_FIELDS
    from stagehil.runtime.safety import FAULT_CAUSES

    load(loop, np.full(5000, 30.0))
    call(loop, "start")
    run(loop, 1000)
    u_from = loop.cycle.safety.u_last
    assert u_from > 10.0
    with pytest.raises(errors.ProtocolError) as info:  # a cause that does not exist changes nothing
        call(loop, Internal.LATCH_FAULT, {"cause": "no-such-cause", "message": "x"})
    assert info.value.code == "bad_value" and loop.state == "running"
    result = call(loop, Internal.LATCH_FAULT, {"cause": "amplifier", "message": "amplifier: the link was lost"})
    assert result["state"] == "fault" and result["fault_cause"] == "amplifier" and result["state_k"] == loop.k_now + 1
    assert [(e.kind, e.cause) for e in loop.events] == [("fault", "amplifier")]
    k_first, n_ramp = loop.k_now + 1, loop.cycle.safety.fault_ramp_n
    run(loop, n_ramp + 50)
    rows = np.array([loop.ring.row(k)[: loop.n_fields] for k in range(k_first, loop.k_now + 1)])
    assert np.all(rows[:, BASE_FIELDS.index("fault_code")] == FAULT_CAUSES["amplifier"])
    u = rows[:, BASE_FIELDS.index("u_v")]
    assert u[0] < u_from and np.all(np.diff(u) <= 1e-9)  # a ramp down from where the output was, not a step
    assert u[0] > u_from - 2 * u_from / n_ramp and np.all(u[n_ramp - 1 :] == 0.0)
    assert loop.driver.piezo_v == pytest.approx(0.0)
    call(loop, "estop")  # a later fault: the first cause stays
    assert loop.fault_cause == "amplifier" and loop.fault == "amplifier: the link was lost"
    call(loop, "reset_fault")
    assert loop.state == "idle" and loop.fault_cause is None


# -- Service.handle_request, with the loop in this process -----------------------------------


class LoopThread:
    """The loop process's side, played by a thread of this process: it runs cycles and answers
    the calls the service posts in its mailbox, as ``loop_main`` does between cycles.
    ``hold`` stops it answering (a stalled loop); events reach the service as through its pipe."""

    def __init__(self, st: LoopState, calls, replies, snapshot):
        import threading

        self.st, self.calls, self.replies, self.snapshot = st, calls, replies, snapshot
        self.events = deque()
        st.send_event = self.events.append
        self.hold = False
        self._stop = False
        self._lock = threading.Lock()  # the test body also drives `st` (run, fields) now and then
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        import time

        last = self.calls.seq
        while not self._stop:
            with self._lock:
                if not self.hold:
                    run(self.st, 5)
                    self.snapshot.write(self.st)
                if not self.hold and self.calls.seq not in (0, last):
                    last, call = self.calls.take()
                    reply = self.st.dispatch(call)
                    self.snapshot.write(self.st)
                    self.replies.post(call.id, reply)
            time.sleep(0.0002)

    def stop(self):
        self._stop = True
        self._thread.join(10)

    # the pipe's interface, for events
    def poll(self, timeout=0.0):
        return bool(self.events)

    def recv(self):
        return self.events.popleft()


@pytest.fixture
def svc(cfg):
    service = Service(check_config(cfg))
    service.create_shared(max_samples=20_000)
    link = service.link
    st = LoopState(cfg, link.ring, link.trajectory.array)
    service.publisher.fields = list(st.fields)
    service.loop = st
    link.view.controller = st._controller_info
    link.conn = service.loop_thread = LoopThread(st, link.calls, link.replies, link.snapshot)
    yield service
    service.loop_thread.stop()
    st.close()
    service.shutdown()


def request(service: Service, cmd: str, args=None, setpoints=None) -> dict:
    return json.loads(service.handle_request(commands.encode_request(cmd, args, setpoints))[0])


def shm_blocks() -> set[str]:
    return set(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else set()


@pytest.mark.parametrize(
    "frames, code",
    [
        ([b"\xff\xfe"], "bad_json"),
        ([b"[1, 2]"], "bad_request"),
        ([json.dumps({"cmd": "peek", "args": {}}).encode()], "unknown_command"),  # internal commands stay internal
        ([json.dumps({"cmd": "shutdown", "args": {}}).encode()], "unknown_command"),
        ([json.dumps({"cmd": "start", "args": {}}).encode(), b"12345678"], "bad_request"),
        (commands.encode_request("load_reference", {"dt": 1e-4}, np.array([10.0, np.inf])), "bad_value"),
        (commands.encode_request("load_reference", {"dt": 2e-4}, np.array([10.0, 11.0])), "bad_value"),
        (commands.encode_request("load_reference", {"dt": 1e-4}, np.full(30_000, 10.0)), "too_large"),
        (commands.encode_request("load_reference", {"dt": 1e-4, "append": True}, np.full(10, 10.0)), "bad_state"),
        (commands.encode_request("load_reference", {"builtin": "triangle:low=1,high=500", "duration": 1.0}), "outside_limits"),
        (commands.encode_request("load_reference", {"builtin": "paper-triangle", "duration": 10.0}), "too_large"),
        # 40 um peak-to-peak at 1 kHz, above the model's 800 Hz resonance: refused by the model, as a
        # built-in and as setpoints
        (commands.encode_request("load_reference", {"builtin": "sine:center=25,amplitude=20,freq=1000",
                                                    "duration": 1.0}), "cannot_follow"),
        (commands.encode_request("load_reference", {"dt": 1e-4},
                                 25.0 + 20.0 * np.sin(2 * np.pi * 1000.0 * np.arange(10_000) * 1e-4)), "cannot_follow"),
        (commands.encode_request("set_controller", {"name": "pid", "params": {"ki": 1}}), "bad_request"),
        (commands.encode_request("reset_fault"), "bad_state"),
    ],
)
def test_bad_requests_get_their_code_and_change_nothing(svc, frames, code):
    before = request(svc, "status")
    reply = json.loads(svc.handle_request(frames)[0])
    assert reply["ok"] is False and reply["error"]["code"] == code, reply
    after = request(svc, "status")["result"]
    for key in ("state", "reference", "controller", "fault"):
        if key == "controller":
            after[key].pop("values"), before["result"][key].pop("values")
        assert after[key] == before["result"][key]


def test_a_trajectory_the_stage_cannot_follow_is_refused_with_the_reason_and_a_loaded_one_stays(svc):
    assert request(svc, "load_reference", {"builtin": "sine:center=25,amplitude=20,freq=100", "duration": 1.0})["ok"]
    before = svc.link.trajectory.array[:10_000].copy()
    r = request(svc, "load_reference", {"builtin": "sine:center=25,amplitude=20,freq=1000", "duration": 1.0})
    message = r["error"]["message"]
    assert r["error"]["code"] == "cannot_follow"
    assert "1000 Hz" in message and "first resonance, 800 Hz" in message and "800 Hz or less" in message
    status = request(svc, "status")["result"]
    assert status["reference"]["name"] == "sine:center=25,amplitude=20,freq=100"
    np.testing.assert_array_equal(svc.link.trajectory.array[:10_000], before)  # nothing written
    assert "reach" not in status["controller"]  # the service's own, not the status's


def test_loading_writes_shared_memory_and_appending_while_running_is_refused_past_the_limit(svc):
    r = request(svc, "load_reference", {"dt": 1e-4}, np.linspace(5.0, 15.0, 8000))
    assert r["ok"] and r["result"]["reference"]["samples"] == 8000 and r["result"]["appended"] == 8000
    assert request(svc, "start")["result"]["state"] == "running"
    r = request(svc, "load_reference", {"dt": 1e-4, "append": True}, np.full(10_000, 15.0))
    assert r["ok"] and r["result"]["reference"]["samples"] == 18_000
    np.testing.assert_array_equal(svc.link.trajectory.array[8000:18_000], 15.0)
    r = request(svc, "load_reference", {"dt": 1e-4, "append": True}, np.full(5000, 15.0))  # 23 000 > 20 000
    assert r["error"]["code"] == "too_large"
    assert request(svc, "status")["result"]["reference"]["samples"] == 18_000
    r = request(svc, "load_reference", {"builtin": "paper-triangle", "duration": 1.0})  # a replacing load while running
    assert r["error"]["code"] == "bad_state"
    assert svc.link.trajectory.array[0] == 5.0  # nothing was written


def test_an_exception_while_handling_is_an_internal_reply_and_the_service_goes_on(svc, monkeypatch):
    def boom(req, args):
        raise RuntimeError("a bug in the handler")

    monkeypatch.setattr(svc, "_load_reference", boom)
    r = request(svc, "load_reference", {"builtin": "paper-triangle"})
    assert r["error"]["code"] == "internal" and "a bug in the handler" in r["error"]["message"]
    assert request(svc, "status")["ok"]


def test_a_late_reply_is_dropped_by_its_id_and_never_answers_the_next_call(svc, monkeypatch):
    monkeypatch.setattr(link_mod, "CALL_TIMEOUT_S", 0.05)
    with svc.loop_thread._lock:
        svc.loop_thread.hold = True
    r = request(svc, "set_controller", {"name": "pid"})
    assert r["error"]["code"] == "internal" and "did not answer" in r["error"]["message"]
    late = svc.link.calls.seq
    svc.loop_thread.hold = False
    for _ in range(10_000):  # the loop comes back and answers the call that timed out
        if svc.link.replies.seq == late:
            break
        time.sleep(0.001)
    assert svc.link.replies.seq == late
    monkeypatch.setattr(link_mod, "CALL_TIMEOUT_S", 20.0)
    status = request(svc, "status")["result"]
    assert "loop" in status and "cycles" in status["loop"]  # the status reply, not the late one
    assert svc.link.stale_replies == 1
    assert status["controller"]["name"] == "pid"  # the late command did take effect, as the message warned


def test_a_refused_identify_leaves_no_job_and_no_shared_memory(svc):
    request(svc, "estop")
    before = shm_blocks()
    r = request(svc, "identify", {})
    assert r["error"]["code"] == "fault"
    assert svc.job is None and shm_blocks() == before
    status = request(svc, "status")["result"]
    assert status["job"] is None and status["job_result"] is None
    request(svc, "reset_fault")
    r = request(svc, "identify", {"out": "/no/such/dir/kp.json"})
    assert r["error"]["code"] == "bad_value" and svc.job is None and shm_blocks() == before


def test_status_takes_the_percentiles_from_the_shared_histograms(svc):
    from stagehil.runtime.loop import TimingStats

    stats = TimingStats(svc.link.dt, buffer=svc.link.stats_shm.buf)  # the loop's side of the same block
    for i in range(1000):
        stats.record(1000 + i, 5000, False)
    with svc.loop_thread._lock:
        svc.loop.stats = stats
        svc.link.snapshot.write(svc.loop)  # as the loop does after a command and every 100 cycles
    loop = request(svc, "status")["result"]["loop"]
    assert loop["cycles"] == 1000
    assert loop["jitter_us"]["max"] == pytest.approx(1.999) and 1.0 <= loop["jitter_us"]["p50"] <= 1.6
    assert loop["compute_us"]["p50"] == pytest.approx(5.0, abs=0.1)


class FakeLoopProcess:
    """What the service knows of its loop process: a pid, alive."""

    pid = os.getpid()

    @staticmethod
    def is_alive() -> bool:
        return True


def test_a_loop_the_machine_holds_back_is_waited_for_and_one_that_runs_without_answering_is_not(svc, monkeypatch):
    """A call's budget is the loop process's own CPU time (``link.process_cpu_s``): on a busy
    machine (realtime off beside other work) a loop that was not let run has not had its chance,
    and its command must not fail for that; a loop that has run its budget without answering
    is stuck, and the call is an ``internal`` error, as before."""
    import threading

    monkeypatch.setattr(link_mod, "CALL_TIMEOUT_S", 0.05)
    monkeypatch.setattr(svc.link, "proc", FakeLoopProcess())
    cpu = {"s": 100.0, "reads": 0}

    def loop_cpu(pid):
        assert pid == FakeLoopProcess.pid
        cpu["reads"] += 1
        return cpu["s"]

    monkeypatch.setattr(link_mod, "process_cpu_s", loop_cpu)
    # Held back: the loop's CPU time does not move while the call waits past its wall deadline.
    with svc.loop_thread._lock:
        svc.loop_thread.hold = True
    replies = []
    caller = threading.Thread(target=lambda: replies.append(request(svc, "set_controller", {"name": "pid"})))
    caller.start()
    deadline = time.monotonic() + 60.0  # a bound against a hang
    while cpu["reads"] < 4:  # the read at the post, then past the deadline, again and again
        assert time.monotonic() < deadline and caller.is_alive(), replies
        time.sleep(0.001)
    svc.loop_thread.hold = False  # the machine lets the loop run: it answers
    caller.join(60.0)
    assert replies[0]["ok"] and replies[0]["result"]["controller"]["name"] == "pid", replies
    # Running (its CPU time moves on) and not answering: a stuck loop, an internal error.
    with svc.loop_thread._lock:
        svc.loop_thread.hold = True

    def running(pid):
        cpu["s"] += 0.02
        return cpu["s"]

    monkeypatch.setattr(link_mod, "process_cpu_s", running)
    r = request(svc, "set_controller", {"name": "smc"})
    assert r["error"]["code"] == "internal" and "did not answer set_controller within 0.05 s of its own running time" \
        in r["error"]["message"]
    svc.loop_thread.hold = False


def test_process_cpu_s_reads_a_process_cpu_time():
    from stagehil.daemon.link import process_cpu_s

    first = process_cpu_s(os.getpid())
    assert isinstance(first, float) and first >= 0.0 and process_cpu_s(os.getpid()) >= first
    assert process_cpu_s(None) is None
    with open("/proc/sys/kernel/pid_max") as f:
        assert process_cpu_s(int(f.read()) + 1) is None  # no such process
