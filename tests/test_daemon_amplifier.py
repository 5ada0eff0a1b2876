"""The daemon with a serial amplifier: `stagehil run` in a subprocess, config/sim.toml plus an
``[amplifier]`` on a simulated MDT693B served on a pty by this test process.

The cable pulled mid-run is the simulator's pty closed behind a stable name (``link``, as
/dev/serial/by-id/...), the daemon configured with that name; put back, a new pty behind it.

The daemon's helpers are the harness's. The controller is ``open-loop``, which needs no
stage model, so this module runs without the session's identification.
"""

from __future__ import annotations

import json
import signal
import time
from contextlib import contextmanager

import numpy as np
import pytest

from harness import daemon_settings, private_config, reset_daemon, run_cli, set_args, stop_daemon, wait_state
from stagehil.config import load_config
from stagehil.runtime.safety import FAULT_CAUSES
from stagehil.wire import errors
from stagehil_mdt69x import SimulatedMdt69x

pytestmark = pytest.mark.daemon  # every test here starts `stagehil run`

AMP_TIMEOUT_S = 2.0
CLAMP_V = 90.0  # below [safety] u_max_v = 100 V
WAIT_S = 60.0  # bounds on "eventually"; a healthy daemon takes a fraction of a second


def amplifier_config(directory, sim: SimulatedMdt69x, *, seed: int, on_link_lost: str | None = None, **options):
    """config/sim.toml (a copy with no stage model beside it; open-loop, realtime off, free
    ports, stage ``seed``) with ``[amplifier]`` on ``sim``'s pty (its ``link`` if it has one).
    Returns ``(path, overrides)``."""
    path, _ = private_config(directory)
    opts = {"port": sim.link or sim.port, "timeout_s": AMP_TIMEOUT_S, "status_hz": 5.0, "clamp_v": CLAMP_V, **options}
    policy = {} if on_link_lost is None else {"amplifier.on_link_lost": on_link_lost}
    settings = daemon_settings(seed=seed, **{"controller.name": "open-loop", "amplifier.name": "mdt69x"}, **policy,
                               **{f"amplifier.options.{key}": value for key, value in opts.items()})
    return path, settings


def until(predicate, what: str, timeout_s: float = WAIT_S):
    """Poll ``predicate()`` until it returns something truthy; that value, or fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"not within {timeout_s:g} s: {what}")


def all_zero(sim) -> bool:
    state = sim.snapshot()
    return all(c["setpoint_v"] == 0.0 for c in state["channels"].values()) and not state["master_scan"]


def unsafe(sim) -> None:
    """Someone turns the knobs and master scan on behind the daemon's back."""
    for ch in ("x", "y", "z"):
        sim.set_setpoint_v(ch, 25.0)
    sim.set_master_scan(True, 5.0)
    assert not all_zero(sim)


def log_events(d: dict, event: str) -> list[dict]:
    out = []
    for line in d["log"].read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if rec.get("event") == event:
            out.append(rec)
    return out


def logged(d: dict, event: str) -> list[dict]:
    """The daemon's log lines of ``event``, once there is one: the daemon logs what status
    already shows a moment later (and later still on a loaded machine)."""
    return until(lambda: log_events(d, event), f"{event} in the daemon's log")


@pytest.fixture(scope="module")
def amp_bench(spawn_daemon, tmp_path_factory):
    """A simulated MDT693B that powered up with 37.5 V restored, echo on and master scan on,
    and a daemon wired to it."""
    sim = SimulatedMdt69x(model="693B", limit_v=100.0, echo=True, offset_v=37.5, master_scan=True).start()
    directory = tmp_path_factory.mktemp("amp-daemon")
    config, settings = amplifier_config(directory, sim, seed=41)
    d = spawn_daemon(config, directory, settings)
    yield sim, d
    stop_daemon(d)
    sim.stop()


@pytest.fixture
def bench(amp_bench):
    """The module's bench, its daemon put back as it started before each test
    (``harness.reset_daemon``): a test that failed half-way leaves no fault for the next."""
    reset_daemon(amp_bench[1])
    return amp_bench


def test_at_start_the_offset_is_0_v_the_clamp_set_and_status_shows_it(bench):
    sim, d = bench
    state = sim.snapshot()
    assert all_zero(sim) and state["echo"] is False
    assert state["channels"]["x"]["max_v"] == CLAMP_V and state["channels"]["x"]["min_v"] == 0.0
    amp = d["client"].status().amplifier
    assert amp.name == "mdt69x" and amp.port == sim.port and amp.state == "ok" and amp.error is None
    st = amp.status
    assert st["model"] == "MDT693B" and st["limit_v"] == 100.0 and st["clamp_v"] == CLAMP_V
    assert st["echo_at_connect"] is True and st["master_scan"] is False
    assert st["channels"]["x"]["max_v"] == CLAMP_V and abs(st["channels"]["x"]["output_v"]) < 0.5
    (ready,) = log_events(d, "amplifier.ready")
    assert ready["clamp_v"] == CLAMP_V and ready["echo_at_connect"] is True
    polls = amp.polls
    until(lambda: d["client"].status().amplifier.polls > polls + 2, "the status poll goes on")


def test_an_estop_puts_the_amplifier_safe(bench):
    sim, d = bench
    c = d["client"]
    unsafe(sim)
    c.estop()
    until(lambda: all_zero(sim), "setpoints at 0 V and master scan off after the estop")
    safe = until(lambda: c.status().amplifier.safe_state, "status.amplifier.safe_state")
    assert safe["reason"] == "estop" and safe["ok"] is True
    assert [e["reason"] for e in logged(d, "amplifier.safe_state")] == ["estop"]  # once
    c.reset_fault()
    assert c.status().state == "idle"


def test_a_run_stop_puts_the_amplifier_safe(bench):
    sim, d = bench
    c = d["client"]
    c.load_builtin("paper-triangle", duration_s=5.0)
    c.start()
    unsafe(sim)
    c.stop()
    wait_state(c, "idle")
    until(lambda: all_zero(sim), "setpoints at 0 V after the run's stop")
    until(lambda: c.status().amplifier.safe_state["reason"] == "run stopped", "the safe state's reason")


def test_a_silent_amplifier_shows_in_status_and_never_stalls_a_reply(bench):
    sim, d = bench
    c = d["client"]
    sim.set_fault("silent")
    try:
        seen = len(sim.received)
        until(lambda: len(sim.received) > seen, "the next status poll reaches the unit (and gets no reply)")
        # The supervisor now waits AMP_TIMEOUT_S for a reply, and as long again to resync;
        # a status reply that shows the call still in flight cannot have waited for it.
        amp = c.status().amplifier
        assert amp.busy is not None and amp.busy["operation"] == "status", amp
        assert c.load_builtin("paper-triangle", duration_s=1.0).reference.samples > 0  # commands still go
        lost = until(lambda: (a := c.status().amplifier).state == "lost" and a, "status.amplifier.state lost")
        assert "AmplifierTimeout" in lost.error and "no reply to" in lost.error
        assert lost.errors >= 1
        assert len(logged(d, "amplifier.lost")) == 1
        # Lost with the loop idle, holding its output: the fault latches too (on_link_lost = "fault")
        faulted = until(lambda: (s := c.status()).state == "fault" and s, "the fault latched")
        assert faulted.fault_cause == "amplifier"
        # An estop with the amplifier dead: the loop faults at once, the amplifier's safe state
        # is attempted (and recorded as failed), the reply never waits for it.
        unsafe(sim)
        assert c.estop().state == "fault"
        failed = until(lambda: (f := c.status().amplifier.safe_state)["reason"] == "estop" and not f["ok"] and f,
                       "the failed safe state recorded")
        assert "AmplifierTimeout" in failed["error"]
        assert logged(d, "amplifier.safe_state_failed")[-1]["reason"] == "estop"
    finally:
        sim.set_fault(None)
    back = until(lambda: (a := c.status().amplifier).state == "ok" and a, "reconnected once the unit answers")
    assert back.reconnects >= 1 and back.error is None and back.status["clamp_v"] == CLAMP_V
    assert len(logged(d, "amplifier.reconnected")) == 1
    assert all_zero(sim)  # a reconnect is a safe state too: what the dead link could not do is done
    c.reset_fault()


def test_sigterm_leaves_the_amplifier_safe(bench):
    sim, d = bench
    unsafe(sim)
    d["proc"].send_signal(signal.SIGTERM)
    assert d["proc"].wait(timeout=60) == 0
    assert all_zero(sim)
    assert log_events(d, "amplifier.safe_state")[-1]["reason"] == "daemon shutdown"
    assert log_events(d, "daemon.stopped")


# -- the link lost mid-run: the cable pulled and put back --------------------------------------------


@contextmanager
def unpluggable(spawn_daemon, directory, *, seed: int, on_link_lost: str | None = None):
    """A simulated MDT693B behind a stable name (as /dev/serial/by-id/...), a daemon configured
    with that name, and the loop running paper-triangle. ``sim.stop()`` pulls the cable (the
    pty closes: the daemon's reads fail and the node goes away), ``sim.start()`` puts it back
    on a new pty behind the same name."""
    sim = SimulatedMdt69x(model="693B", limit_v=100.0, link=directory / "usb-Thorlabs_MDT693B-if00").start()
    config, settings = amplifier_config(directory, sim, seed=seed, on_link_lost=on_link_lost)
    d = spawn_daemon(config, directory, settings)
    try:
        c = d["client"]
        c.load_builtin("paper-triangle", duration_s=60.0)
        c.start()
        wait_state(c, "running")
        yield sim, d, load_config(config, overrides=settings)
    finally:
        stop_daemon(d)
        sim.stop()


def rows_after(c, status, n: int):
    """Telemetry rows from a subscription made now until ``n`` rows past the cycle ``status``
    was built at."""
    rows, _ = c.telemetry(seconds=WAIT_S, until_k=status.loop.cycles + n)
    return rows


def test_the_link_lost_mid_run_latches_fault_amplifier_until_a_reset_once_it_is_back(spawn_daemon, tmp_path):
    with unpluggable(spawn_daemon, tmp_path, seed=44) as (sim, d, cfg):
        c = d["client"]
        assert c.status().amplifier.on_link_lost == "fault"  # the default
        sim.stop()
        s = until(lambda: (s := c.status()).state == "fault" and s, "the fault latched after the cable was pulled")
        assert s.fault_cause == "amplifier" and "the link to mdt69x" in s.fault and "reset_fault" in s.fault
        assert s.amplifier.state == "lost" and s.amplifier.error
        last = until(lambda: c.status().last_run, "the run ended by the fault")
        assert last.end_state == "fault" and last.fault_cause == "amplifier"

        # The telemetry: the fault's code from its first row on, and past the ramp
        # ([safety] fault_ramp_s) the output at the safe value
        rows = rows_after(c, s, 3000)
        code = rows["fault_code"]
        assert code.any(), "no row of the fault"
        first = int(np.argmax(code != 0))
        assert np.all(code[first:] == FAULT_CAUSES["amplifier"])
        ramp_rows = int(round(cfg.safety.fault_ramp_s / cfg.period_s))
        settled = rows.where(slice(first + ramp_rows, None))
        assert len(settled) > 1000
        assert np.all(settled["u_v"] == cfg.safety.u_min_v)
        assert np.all(settled["ao_v"] == 0.0)

        # reset_fault while the link is down: refused, the fault stays
        with pytest.raises(errors.CommandError, match="the amplifier's link is still lost") as info:
            c.reset_fault()
        assert info.value.code == "bad_state"
        assert c.status().state == "fault"

        # The cable back: reconnected (and zeroed), but the fault stays latched until reset_fault
        sim.start()
        back = until(lambda: (a := c.status().amplifier).state == "ok" and a, "reconnected through the same name")
        assert back.reconnects == 1 and back.error is None
        s = c.status()
        assert s.state == "fault" and s.fault_cause == "amplifier"
        assert all_zero(sim)
        c.reset_fault()
        assert c.status().state == "idle"
        c.start()  # and it runs again
        wait_state(c, "running")

        (lost,) = logged(d, "amplifier.lost")
        assert lost["on_link_lost"] == "fault" and "reset_fault" in lost["hint"]
        assert [f["cause"] for f in logged(d, "loop.fault")] == ["amplifier"]
        assert len(logged(d, "amplifier.reconnected")) == 1


def test_with_on_link_lost_warn_the_run_goes_on_and_the_loss_is_logged(spawn_daemon, tmp_path):
    with unpluggable(spawn_daemon, tmp_path, seed=45, on_link_lost="warn") as (sim, d, cfg):
        c = d["client"]
        sim.stop()
        amp = until(lambda: (a := c.status().amplifier).state == "lost" and a, "status.amplifier.state lost")
        assert amp.on_link_lost == "warn" and amp.error
        (lost,) = until(lambda: log_events(d, "amplifier.lost"), "amplifier.lost in the log")
        assert lost["on_link_lost"] == "warn" and "nobody supervising the amplifier" in lost["hint"]
        failed = amp.errors
        until(lambda: c.status().amplifier.errors > failed + 2, "reconnects tried, and failing, meanwhile")
        s = c.status()
        assert s.state == "running" and s.fault is None and s.amplifier.state == "lost"
        rows = rows_after(c, s, 3000)
        assert len(rows) > 1000 and np.all(rows["fault_code"] == 0)
        assert np.ptp(rows["u_v"]) > 1.0  # the controller still drives the stage
        sim.start()
        until(lambda: c.status().amplifier.state == "ok", "reconnected through the same name")
        assert c.status().state == "running"
        c.stop()
        wait_state(c, "idle")
        assert log_events(d, "loop.fault") == []


# -- start-up failures: one line, the right exit code, before the loop drives anything --------------


@pytest.mark.parametrize(
    "device, fault, code, expected",
    [
        ({}, "silent", 1, "AmplifierTimeout: no reply from"),  # off, or another port: systemd may retry
        ({"limit_v": 150.0}, None, 2, "limit switch is at 150 V, so its EXT gain is 15 V/V, but [io] amplifier_gain = 10"),
    ],
)
def test_an_amplifier_that_cannot_be_made_ready_is_a_clean_start_error(tmp_path, device, fault, code, expected):
    with SimulatedMdt69x(**device) as sim:
        if fault:
            sim.set_fault(fault)
        config, settings = amplifier_config(tmp_path, sim, seed=42, timeout_s=0.5)
        proc = run_cli("run", "--config", str(config), *set_args(settings), timeout=240)
        assert proc.returncode == code, proc.stderr
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert expected in lines[0]


def test_config_check_names_a_bad_amplifier_option(tmp_path):
    with SimulatedMdt69x() as sim:
        config, settings = amplifier_config(tmp_path, sim, seed=43, clamp_v=120.0)
        proc = run_cli("config", "check", str(config), *set_args(settings), timeout=120)
        assert proc.returncode == 2
        assert "amplifier.options.clamp_v = 120 V is above safety.u_max_v = 100 V" in proc.stderr
        assert sim.received == []  # checked without a byte sent
