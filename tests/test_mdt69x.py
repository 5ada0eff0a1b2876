"""The MDT69xB amplifier driver, through pyserial, against the simulated unit on a real pty.

Every test but the protocol ones at the end opens ``SimulatedMdt69x.port`` (a ``/dev/pts/N``)
with pyserial, as the driver opens ``/dev/ttyACM0``. Timeouts here bound a hang ("gives up,
and not much later than its timeout"); none measures anything.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from contextlib import contextmanager

import pytest
import serial

from harness import ROOT
from stagehil.runtime.amplifier import (
    Amplifier, AmplifierCommandError, AmplifierError, AmplifierMismatchError, AmplifierProtocolError,
    AmplifierTimeout, AmplifierUnavailableError, RunLimits, amplifier_class, amplifier_safe_state,
    available_amplifiers, check_amplifier_config, create_amplifier,
)
from stagehil.config import parse_config
from stagehil.errors import ConfigError, DriverNotFoundError, DriverStateError, ParameterError, restart_cannot_fix
from stagehil_mdt69x import Mdt69xAmplifier, SimulatedMdt69x
from stagehil_mdt69x.simulator import CommandSplitter
from stagehil_mdt69x import protocol as P

LIMITS = RunLimits(u_min_v=0.0, u_max_v=100.0, amplifier_gain=10.0)  # config/sim.toml's
HEALTHY_TIMEOUT_S = 2.0  # never reached by a healthy exchange; generous for a loaded machine
FAULT_TIMEOUT_S = 1.0  # the driver's default; a healthy reply on a loaded machine stays far below it
HANG_BOUND = 10.0  # a failing call returns within this many timeouts (it takes one: a bound against a hang, not a timing claim)
MODELS = ("693B", "694B")
ECHO = (True, False)


@contextmanager
def unit(**device):
    with SimulatedMdt69x(**device) as sim:
        yield sim


def driver(sim, **options) -> Mdt69xAmplifier:
    return create_amplifier("mdt69x", {"port": sim.port, "timeout_s": HEALTHY_TIMEOUT_S, **options})


def channels(sim) -> dict:
    return sim.snapshot()["channels"]


# -- connect -------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
def test_open_leaves_the_unit_at_0_v_echo_off_and_reads_its_identity_and_limits(model, echo):
    # The unit restores its last output at power-up: 37.5 V, and master scan on (693B).
    with unit(model=model, echo=echo, offset_v=37.5, master_scan=True, limit_v=100.0) as sim:
        amp = driver(sim)
        amp.open()
        try:
            state = sim.snapshot()
            assert all(c["setpoint_v"] == 0.0 for c in state["channels"].values())
            assert state["master_scan"] is False
            assert state["echo"] is False and amp.echo_at_connect is echo
            assert amp.identity["model"] == f"MDT{model}" and amp.identity["firmware"] == "1.10"
            assert amp.limit_v == 100.0
            assert set(amp.limits_v) == set(state["channels"])
            assert amp.limits_v["x"] == (0.0, 100.5)
            assert amp.sys_limits_v == (0.0, 100.5)
            status = amp.status()
            assert status["echo"] is False and status["echo_at_connect"] is echo
            assert status["master_scan"] is (False if model == "693B" else None)
            assert isinstance(amp, Amplifier)
        finally:
            amp.close()


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
def test_compatibility_mode_at_power_up_is_switched_off(model, echo):
    with unit(model=model, echo=echo, compat_mode=True) as sim:
        with driver(sim) as amp:
            assert amp.compat_mode_at_connect is True
            assert sim.snapshot()["compat_mode"] is False
            assert "cm=0" in sim.received
            assert amp.status()["channels"]["x"]["max_v"] == 100.5  # plain replies again, not "[ 100.5]"


def test_a_unit_that_stays_in_compatibility_mode_is_refused_and_the_port_closed():
    with unit(compat_mode=True) as sim:
        sim.set_fault("cmd_not_defined", commands="cm=")
        amp = driver(sim, timeout_s=FAULT_TIMEOUT_S)
        with pytest.raises(AmplifierProtocolError, match="stays in compatibility mode"):
            amp.open()
        assert not amp.is_open


@pytest.mark.parametrize("configured, found", [("693B", "694B"), ("694B", "693B")])
def test_a_unit_other_than_the_configured_model_is_refused_after_its_outputs_are_zeroed(configured, found):
    with unit(model=found, offset_v=20.0) as sim:
        amp = driver(sim, model=configured)
        with pytest.raises(AmplifierMismatchError, match=f"is an MDT{found}, but amplifier.options.model = '{configured}'"):
            amp.open()
        assert all(c["setpoint_v"] == 0.0 for c in channels(sim).values())
        assert restart_cannot_fix(AmplifierMismatchError("x"))  # the daemon exits 2: restarting cannot help
        amp.close()


def test_auto_model_with_a_channel_the_unit_lacks_is_refused():
    with unit(model="694B") as sim:
        amp = driver(sim, channels="xy")
        with pytest.raises(AmplifierMismatchError, match="channel"):
            amp.open()
        amp.close()


# -- offset, clamp, run preparation --------------------------------------------------------------


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
def test_set_and_read_the_offset_the_readback_is_measured_and_includes_ext(model, echo):
    with unit(model=model, echo=echo, readback_noise_v=0.0) as sim, driver(sim) as amp:
        amp.prepare_for_run(LIMITS)
        bias_v = sim.device.readback_offset_v[0]  # 0.24 V on the 693B's x, as on a real unit
        amp.set_offset_v(12.5)
        assert channels(sim)["x"]["setpoint_v"] == pytest.approx(12.5)
        assert amp.output_v("x") == pytest.approx(12.5 + bias_v, abs=1e-6)
        sim.set_ext_v("x", 2.0)  # the DAQ drives EXT: output = setpoint + G x EXT, G = 10 V/V here
        assert amp.output_v("x") == pytest.approx(12.5 + 10.0 * 2.0 + bias_v, abs=1e-6)
        with pytest.raises(ParameterError, match=r"within 0\.\.100 V \(the clamp\)"):
            amp.set_offset_v(120.0)
        with pytest.raises(ParameterError):
            amp.set_offset_v(-1.0)
        with pytest.raises(ParameterError, match="channel 'q'"):
            amp.output_v("q")


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("clamp_v, expected_v", [(None, 100.0), (80.0, 80.0)])
def test_prepare_sets_the_clamp_at_or_below_the_safety_limit_and_verifies_0_v(model, clamp_v, expected_v):
    with unit(model=model, offset_v=5.0, readback_noise_v=0.0) as sim:
        sim.set_limit_v("x", min_v=3.0)  # a minimum someone left: 0 V would be out of reach
        with driver(sim, clamp_v=clamp_v) as amp:
            sim.set_setpoint_v("x", 5.0)  # and a setpoint put back since
            status = amp.prepare_for_run(LIMITS)
            x = channels(sim)["x"]
            assert (x["min_v"], x["max_v"], x["setpoint_v"]) == (0.0, expected_v, 0.0)
            assert status["clamp_v"] == expected_v and status["channels"]["x"]["max_v"] == expected_v
            assert abs(status["channels"]["x"]["output_v"]) <= 0.5 and status["warnings"] == []
            sim.set_ext_v("x", 10.0)  # EXT asks for 100 V: the simulated unit caps the sum at the clamp
            assert channels(sim)["x"]["output_v"] == expected_v
            if model == "693B":  # channels not used keep their limits
                assert channels(sim)["y"]["max_v"] == 100.5


def test_prepare_refuses_to_verify_0_v_while_ext_is_driven():
    with unit(model="694B") as sim, driver(sim) as amp:
        sim.set_ext_v("x", 1.5)  # the DAQ card still holds 1.5 V: 15 V at the output
        with pytest.raises(AmplifierError, match=r"reads 15\.\d\d V with its setpoint at 0 V.*stagehil safe-state"):
            amp.prepare_for_run(LIMITS)
        assert amp.prepare_for_run(LIMITS, verify_output=False)["clamp_v"] == 100.0  # a reconnect mid-run


@pytest.mark.parametrize(
    "limits, options, match",
    [
        (LIMITS, {"clamp_v": 120.0}, r"clamp_v = 120 V is above safety\.u_max_v = 100 V"),
        (RunLimits(-5.0, 100.0, 10.0), {}, r"u_min_v = -5 V.*negative input damages it"),
        (RunLimits(0.0, 100.0, 12.0), {}, r"amplifier_gain = 12: an MDT69xB's EXT gain is 7\.5, 10 or 15"),
        (RunLimits(0.0, 120.0, 10.0), {}, r"u_max_v = 120 V is 12 V on the MDT69xB's EXT input"),
    ],
)
def test_options_that_no_unit_could_honour_are_config_errors_without_io(limits, options, match):
    amp = create_amplifier("mdt69x", {"port": "/dev/nonexistent-amplifier", **options})
    with pytest.raises(ConfigError, match=match):
        amp.check_limits(limits)


def test_the_config_check_validates_the_amplifier_section_with_key_paths():
    def cfg(amplifier: dict):
        return parse_config({"amplifier": amplifier})

    with pytest.raises(ConfigError, match=r"amplifier\.options\.prot: unknown key"):
        check_amplifier_config(cfg({"name": "mdt69x", "options": {"prot": "/dev/ttyACM0"}}))
    with pytest.raises(ConfigError, match=r"amplifier\.options\.port: Field required"):
        check_amplifier_config(cfg({"name": "mdt69x"}))
    with pytest.raises(ConfigError, match=r"amplifier\.options: .*MDT694B has only channel"):
        check_amplifier_config(cfg({"name": "mdt69x", "options": {"port": "/dev/x", "model": "694B", "channels": "xy"}}))
    with pytest.raises(ConfigError, match=r"clamp_v = 101 V is above safety\.u_max_v = 100 V"):
        check_amplifier_config(cfg({"name": "mdt69x", "options": {"port": "/dev/x", "clamp_v": 101.0}}))
    with pytest.raises(DriverNotFoundError, match=r"no amplifier driver named 'mdt70x' \(registered: .*mdt69x"):
        check_amplifier_config(cfg({"name": "mdt70x", "options": {"port": "/dev/x"}}))
    assert check_amplifier_config(parse_config({})) is None
    ok = check_amplifier_config(cfg({"name": "mdt69x", "options": {"port": "/dev/x", "channels": "zx"}}))
    assert ok.options.channels == "xz"  # no I/O: /dev/x does not exist


@pytest.mark.parametrize("limit_v, match", [(150.0, r"limit switch is at 150 V, so its EXT gain is 15 V/V, but \[io\] "
                                                    r"amplifier_gain = 10"),
                                            (75.0, r"limit switch is at 75 V")])
def test_a_limit_switch_that_disagrees_with_the_gain_is_refused(limit_v, match):
    with unit(limit_v=limit_v) as sim, driver(sim) as amp:
        with pytest.raises(AmplifierMismatchError, match=match):
            amp.prepare_for_run(LIMITS)


def test_a_system_limit_below_the_clamp_is_refused():
    with unit() as sim, driver(sim) as amp:
        amp._transact("sysmax=50.000")
        amp.open()  # reads the system limits again
        with pytest.raises(AmplifierMismatchError, match=r"sysmax is 50 V, below the clamp of 100 V"):
            amp.prepare_for_run(LIMITS)


def test_firmware_without_system_limits_is_accepted():
    with unit(has_sys_limits=False) as sim, driver(sim) as amp:
        assert amp.sys_limits_v == (None, None)
        assert amp.prepare_for_run(LIMITS)["sysmax_v"] is None


# -- safe state ------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
def test_safe_state_zeroes_every_channel_and_turns_master_scan_off(model, echo):
    with unit(model=model, echo=echo) as sim, driver(sim) as amp:
        amp.prepare_for_run(LIMITS)
        for ch in channels(sim):
            sim.set_setpoint_v(ch, 42.0)
        sim.set_master_scan(True, 10.0)
        status = amp.status()
        if model == "693B":
            assert any("master scan is on" in w for w in status["warnings"])
        amp.safe_state()
        state = sim.snapshot()
        assert all(c["setpoint_v"] == 0.0 for c in state["channels"].values())
        assert state["master_scan"] is False
        assert ("msenable=0" in sim.received) is (model == "693B")


def test_safe_state_of_the_used_channels_only_leaves_the_others():
    with unit(model="693B") as sim, driver(sim, safe_channels="used", channels="x") as amp:
        sim.set_setpoint_v("x", 10.0)
        sim.set_setpoint_v("y", 20.0)
        amp.safe_state()
        assert channels(sim)["x"]["setpoint_v"] == 0.0 and channels(sim)["y"]["setpoint_v"] == 20.0


@pytest.mark.parametrize("configured", ["auto", "694B"])
def test_safe_state_works_never_opened_and_on_a_unit_that_is_not_the_configured_one(configured):
    """`stagehil safe-state` path: from closed, and whatever the config says, the unit's own
    channels go to 0 V (the configured 694B is a 693B here)."""
    with unit(model="693B", echo=True, compat_mode=True, offset_v=30.0, master_scan=True) as sim:
        cfg = parse_config({"amplifier": {"name": "mdt69x", "options": {"port": sim.port, "model": configured,
                                                                       "timeout_s": HEALTHY_TIMEOUT_S}}})
        assert amplifier_safe_state(cfg) == {"name": "mdt69x", "port": sim.port}
        state = sim.snapshot()
        assert all(c["setpoint_v"] == 0.0 for c in state["channels"].values()) and not state["master_scan"]
        assert not state["compat_mode"]
    assert amplifier_safe_state(parse_config({})) is None


def test_safe_state_reports_a_refused_command_after_doing_the_rest():
    with unit(model="693B") as sim, driver(sim) as amp:
        for ch in "xyz":
            sim.set_setpoint_v(ch, 10.0)
        sim.set_fault("cmd_not_defined", commands="yvoltage=")
        with pytest.raises(AmplifierCommandError, match="refused 'yvoltage=0.000'") as info:
            amp.safe_state()
        assert info.value.command == "yvoltage=0.000"
        sim.set_fault(None)
        ch = channels(sim)
        assert ch["x"]["setpoint_v"] == 0.0 and ch["z"]["setpoint_v"] == 0.0 and ch["y"]["setpoint_v"] == 10.0


def test_close_is_safe_in_every_state_and_a_closed_driver_says_how_to_reconnect():
    with unit() as sim:
        amp = driver(sim)
        amp.close()  # never opened
        with pytest.raises(DriverStateError, match="not connected.*call open"):
            amp.status()
        amp.open()
        amp.close()
        amp.close()
        with pytest.raises(DriverStateError, match="call open"):
            amp.output_v("x")


# -- faults: typed errors within the timeout, and the link afterwards ---------------------------------


def timed(fn):
    t0 = time.monotonic()
    try:
        fn()
    except Exception as exc:
        return exc, time.monotonic() - t0
    raise AssertionError(f"{fn} did not raise")


@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
@pytest.mark.parametrize(
    "fault, commands, error, link_after",
    [
        ("silent", None, AmplifierTimeout, "closed"),  # no reply, nor to the blank line after it
        ("garbled", None, AmplifierProtocolError, "closed"),
        ("noise", None, AmplifierProtocolError, "closed"),
        ("garbled", "xvoltage?", AmplifierProtocolError, "resynchronised"),  # one command's reply
        ("noise", "xvoltage?", AmplifierProtocolError, "resynchronised"),
        ("cmd_not_defined", "xvoltage?", AmplifierCommandError, "untouched"),
    ],
)
def test_a_bad_reply_is_a_typed_error_within_the_timeout_and_the_link_is_known_after(
        echo, fault, commands, error, link_after):
    with unit(echo=echo, readback_noise_v=0.0) as sim, driver(sim, timeout_s=FAULT_TIMEOUT_S) as amp:
        sim.set_fault(fault, commands=commands, count=1 if commands else None)
        exc, took_s = timed(lambda: amp.output_v("x"))
        assert type(exc) is error, exc
        assert took_s < HANG_BOUND * FAULT_TIMEOUT_S
        assert "xvoltage?" in str(exc)
        sim.set_fault(None)
        if link_after == "closed":
            assert not amp.is_open and "the port was closed" in str(exc)
            with pytest.raises(DriverStateError):
                amp.output_v("x")
            amp.open()  # reconnects
        else:
            assert amp.is_open
            assert ("resynchronised" in str(exc)) is (link_after == "resynchronised")
        assert amp.output_v("x") == pytest.approx(0.24)  # the reply to this command, not a stale one
        assert amp.status()["channels"]["x"]["max_v"] == 100.5


def test_a_late_reply_is_never_read_as_the_answer_to_the_next_command():
    with unit(readback_noise_v=0.0) as sim, driver(sim, timeout_s=FAULT_TIMEOUT_S) as amp:
        amp._transact("xmax=77.000")
        # "77.00" comes after the reply's share of the timeout and before its end: the blank line
        # of the resynchronisation is answered after it, so the link is in step again (on a
        # machine slow enough to miss even that, the port is closed instead: known either way)
        sim.set_fault("slow", commands="xmax?", count=1, delay_s=0.85 * FAULT_TIMEOUT_S)
        exc, took_s = timed(lambda: amp._transact("xmax?"))
        assert isinstance(exc, AmplifierTimeout) and took_s < HANG_BOUND * FAULT_TIMEOUT_S
        if amp.is_open:
            assert "resynchronised" in str(exc)
        else:
            assert "the port was closed" in str(exc)
            amp.open()
        assert amp.output_v("x") == pytest.approx(0.24)  # not 77


def test_a_slow_reply_within_the_timeout_is_fine():
    with unit(reply_delay_s=0.01) as sim, driver(sim) as amp:
        sim.set_fault("slow", commands="xvoltage?", delay_s=0.5 * HEALTHY_TIMEOUT_S)
        status = amp.prepare_for_run(LIMITS)  # reads xvoltage? twice: verify, then status
        assert status["clamp_v"] == 100.0 and status["channels"]["x"]["output_v"] == pytest.approx(0.24, abs=0.01)


@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
def test_a_silent_unit_at_connect_is_a_timeout_and_the_port_closed(echo):
    with unit(echo=echo) as sim:
        sim.set_fault("silent")
        amp = driver(sim, timeout_s=FAULT_TIMEOUT_S)
        exc, took_s = timed(amp.open)
        assert type(exc) is AmplifierTimeout and isinstance(exc, TimeoutError) and isinstance(exc, OSError)
        assert took_s < HANG_BOUND * FAULT_TIMEOUT_S
        assert "is the amplifier on, and is this its port?" in str(exc) and not amp.is_open
        assert not restart_cannot_fix(exc)  # systemd may retry: the unit may just be off


def test_a_port_with_nothing_behind_it_is_a_timeout():
    master, slave = os.openpty()  # a terminal, but no unit serving it
    try:
        amp = create_amplifier("mdt69x", {"port": os.ttyname(slave), "timeout_s": FAULT_TIMEOUT_S})
        exc, took_s = timed(amp.open)
        assert type(exc) is AmplifierTimeout and took_s < HANG_BOUND * FAULT_TIMEOUT_S
    finally:
        os.close(master)
        os.close(slave)


def test_a_wrong_prompt_is_a_protocol_error():
    with unit(prompt=b"#") as sim:
        amp = driver(sim, timeout_s=FAULT_TIMEOUT_S)
        exc, took_s = timed(amp.open)
        assert type(exc) is AmplifierProtocolError and took_s < HANG_BOUND * FAULT_TIMEOUT_S
        assert "never the reply to a blank line" in str(exc) and not amp.is_open


def test_a_missing_port_and_a_port_held_by_another_process_say_so():
    with pytest.raises(AmplifierError, match="no such serial device") as info:
        create_amplifier("mdt69x", {"port": "/dev/nonexistent-amplifier"}).open()
    assert not restart_cannot_fix(info.value)
    with unit() as sim, driver(sim) as first:
        with pytest.raises(AmplifierUnavailableError, match="held by another process") as info:
            driver(sim).open()
        assert restart_cannot_fix(info.value)
        assert first.status()["model"] == "MDT693B"  # the first one never noticed


def test_a_power_cycle_mid_session_with_echo_on_is_tolerated():
    with unit(echo=True, offset_v=0.0) as sim, driver(sim) as amp:
        amp.prepare_for_run(LIMITS)
        assert amp.status()["echo"] is False
        sim.power_cycle()  # echo back on, as at power-up
        status = amp.status()
        assert status["echo"] is True and status["channels"]["x"]["max_v"] == 100.0


def test_a_clamp_changed_behind_the_drivers_back_shows_as_a_warning():
    with unit() as sim, driver(sim) as amp:
        amp.prepare_for_run(LIMITS)
        sim.set_limit_v("x", max_v=150.5)
        (warning,) = amp.status()["warnings"]
        assert "max is 150.5 V, not the clamp of 100 V" in warning


def test_an_unplugged_unit_is_a_typed_error_the_port_closed_and_the_same_link_reconnects(tmp_path):
    """The cable pulled mid-session (the pty closed: reads fail, the node goes away) and put
    back (a new pty behind the same stable name, as udev's /dev/serial/by-id/ link)."""
    link = tmp_path / "usb-Thorlabs_MDT693B-if00"
    with unit(link=link, readback_noise_v=0.0) as sim, driver(sim, port=str(link)) as amp:
        amp.prepare_for_run(LIMITS)
        sim.stop()
        assert not link.exists()
        exc, took_s = timed(lambda: amp.status())
        assert type(exc) is AmplifierError and took_s < HANG_BOUND * HEALTHY_TIMEOUT_S, exc
        assert "the link failed during" in str(exc) and "the port was closed" in str(exc) and not amp.is_open
        with pytest.raises(AmplifierError, match="no such serial device"):
            amp.open()
        sim.start()
        assert os.path.realpath(link) == sim.port  # plugged back in: the stable name finds the new pty
        amp.open()
        assert amp.prepare_for_run(LIMITS)["channels"]["x"]["output_v"] == pytest.approx(0.24)


# -- command endings: CR, LF or both, each one command (reference/mdt69xb.md) -------------------------


def echoed(echo: bool, line: bytes, ending: bytes) -> bytes:
    """What the unit sends back first for ``line`` ended by ``ending``: with echo on, the
    line and the byte that ended it (the reply goes out at that byte, before any companion)."""
    return line + ending[:1] if echo else b""


@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
@pytest.mark.parametrize("ending", [b"\n\r", b"\r\n", b"\r", b"\n"], ids=["LF-CR", "CR-LF", "CR", "LF"])
def test_a_blank_line_probe_gets_one_reply_whatever_its_ending(echo, ending):
    """A third-party client finds the unit by sending a blank line and reading one
    CMD_NOT_DEFINED> (with "\\n\\r" it got two, and gave up on the device)."""
    with unit(echo=echo) as sim, serial.Serial(sim.port, 115200, timeout=HEALTHY_TIMEOUT_S) as raw:
        raw.write(ending)
        assert raw.read_until(b">") == echoed(echo, b"", ending) + b"CMD_NOT_DEFINED>"
        # Nothing more was owed: the next reply is this command's (a second CMD_NOT_DEFINED
        # would come first, the unit answering in order)
        raw.write(b"xmax?" + ending)
        assert raw.read_until(b">") == echoed(echo, b"xmax?", ending) + b"100.50\r>"
        raw.write(b"xmin?\r")
        assert raw.read_until(b">") == echoed(echo, b"xmin?", b"\r") + b"0.00\r>"
        assert sim.received == ["", "xmax?", "xmin?"]


@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
@pytest.mark.parametrize("pair", [b"\n\r", b"\r\n"], ids=["LF-CR", "CR-LF"])
def test_a_terminator_pair_split_across_two_writes_is_still_one_ending(echo, pair):
    with unit(echo=echo) as sim, serial.Serial(sim.port, 115200, timeout=HEALTHY_TIMEOUT_S) as raw:
        raw.write(b"xmax?" + pair[:1])
        assert raw.read_until(b">") == echoed(echo, b"xmax?", pair) + b"100.50\r>"  # answered at the first byte
        raw.write(pair[1:])  # the companion, read by the unit on its own
        raw.write(b"xmin?\r")
        assert raw.read_until(b">") == echoed(echo, b"xmin?", b"\r") + b"0.00\r>"
        assert sim.received == ["xmax?", "xmin?"]


@pytest.mark.parametrize("echo", ECHO, ids=["echo-on", "echo-off"])
@pytest.mark.parametrize(
    "between, blanks",
    [
        (b"\r\r", [b"\r"]),  # the same byte twice: a command, then a blank line
        (b"\n\n", [b"\n"]),
        (b"\r\n\r\n", [b"\r"]),  # two pairs: a command and a blank line, each with its own ending
        (b"\n\r\n\r", [b"\n"]),
        (b"\r\n\n", [b"\n"]),  # a pair absorbs one companion, not a run of them
        (b"\r\r\r", [b"\r", b"\r"]),
        (b"\r\n", []),
    ],
    ids=["CR-CR", "LF-LF", "CRLF-CRLF", "LFCR-LFCR", "CRLF-LF", "CR-CR-CR", "CRLF"],
)
def test_a_blank_line_between_commands_is_a_command_of_its_own(echo, between, blanks):
    """A blank line is how a driver resynchronises (this one sends a bare CR), so it stays a
    command, answered CMD_NOT_DEFINED>; only the other byte right after an ending is its pair."""
    with unit(echo=echo) as sim, serial.Serial(sim.port, 115200, timeout=HEALTHY_TIMEOUT_S) as raw:
        raw.write(b"xmax?" + between + b"xmin?\r")
        assert raw.read_until(b">") == echoed(echo, b"xmax?", between) + b"100.50\r>"
        for ending in blanks:
            assert raw.read_until(b">") == echoed(echo, b"", ending) + b"CMD_NOT_DEFINED>"
        assert raw.read_until(b">") == echoed(echo, b"xmin?", b"\r") + b"0.00\r>"
        assert sim.received == ["xmax?", *[""] * len(blanks), "xmin?"]


def test_commands_are_split_the_same_however_the_bytes_arrive():
    stream = b"id?\r\nxmax?\n\r\rxmin?\n\n\recho=0\r" + b"x" * 300 + b"\n\r"
    whole = CommandSplitter().feed(stream)
    assert [line for line, _ in whole] == [b"id?", b"xmax?", b"", b"xmin?", b"", b"echo=0", b"x" * 257]
    assert [end for _, end in whole] == [b"\r", b"\n", b"\r", b"\n", b"\n", b"\r", b"\n"]
    for size in (1, 2, 3, 7):
        splitter = CommandSplitter()
        assert [cmd for i in range(0, len(stream), size) for cmd in splitter.feed(stream[i : i + size])] == whole


# -- discovery and the stand-alone simulator ---------------------------------------------------------


def test_the_driver_is_found_through_its_entry_point():
    assert "mdt69x" in available_amplifiers()
    cls = amplifier_class("mdt69x")
    assert cls is Mdt69xAmplifier and cls.Simulator is SimulatedMdt69x
    with pytest.raises(DriverNotFoundError, match="registered: .*mdt69x"):
        amplifier_class("nope")


@pytest.mark.parametrize("echo", ["on", "off"])
def test_the_stand_alone_simulator_prints_its_pty_and_serves_until_sigterm(echo):
    """What `stagehil sim-amplifier --echo ...` runs (stagehil.runtime.amplifier.run_simulator), in a
    subprocess: the first stdout line is the pty, any serial client can use it."""
    code = "import sys; from stagehil.runtime.amplifier import run_simulator; sys.exit(run_simulator('mdt69x', sys.argv[1:]))"
    proc = subprocess.Popen([sys.executable, "-c", code, "--echo", echo, "--model", "694B"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 60.0)  # a bound on a hang, not a measurement
        assert ready, "the simulator printed no pty path"
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/pts/"), proc.stderr.read() if proc.poll() is not None else port
        with serial.Serial(port, 115200, timeout=HEALTHY_TIMEOUT_S) as raw:  # a plain serial client
            raw.write(b"xmax?\r\n")  # CRLF is one terminator, not a command and a blank line
            reply = raw.read_until(b">")
            assert reply == (b"xmax?\r" if echo == "on" else b"") + b"100.50\r>"  # its default switch: 100 V
        amp = create_amplifier("mdt69x", {"port": port, "timeout_s": HEALTHY_TIMEOUT_S})
        with amp:
            assert amp.echo_at_connect is (echo == "on") and amp.identity["model"] == "MDT694B"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
        assert "xmax?" in proc.stderr.read()  # the commands it received, on stderr
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


# -- the protocol, sans I/O -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "raw, command, lines, echoed, prompt",
    [
        (b"150.50\r>", "xmax?", ("150.50",), False, ">"),
        (b"xmax?\r150.50\r>", "xmax?", ("150.50",), True, ">"),
        (b"XMAX?\r150.50\r>", "xmax?", ("150.50",), True, ">"),
        (b"echo=0\r>", "echo=0", (), True, ">"),
        (b"CMD_NOT_DEFINED>", "foo?", ("CMD_NOT_DEFINED",), False, ">"),
        (b"vlimit?\r[ 100]\r*", "vlimit?", ("[ 100]",), True, "*"),
        (b"Model MDT693B Piezo Control Module\rFirmware Version: 1.10\r\r>", "id?",
         ("Model MDT693B Piezo Control Module", "Firmware Version: 1.10"), False, ">"),
    ],
)
def test_split_reply(raw, command, lines, echoed, prompt):
    reply = P.split_reply(raw, command)
    assert (reply.lines, reply.echoed, reply.prompt) == (lines, echoed, prompt)


def test_values_in_every_form_the_units_send():
    def r(*lines):
        return P.Reply("cmd?", lines, ">", False)

    assert P.parse_floats(r("150.50")) == [150.5]
    assert P.parse_floats(r("[  50.3]")) == [50.3]
    assert P.parse_floats(r("[  0.24,  0.21,  0.22]"), count=3) == [0.24, 0.21, 0.22]
    assert [P.parse_vlimit(r(t)) for t in ("0", "1", "2", "[  75]", "[ 100]", "[ 150]")] == [75, 100, 150, 75, 100, 150]
    assert P.parse_flag(r("1")) is True and P.parse_flag(r("[0]")) is False
    for bad, fn in ((r("abc"), P.parse_floats), (r("[ 120]"), P.parse_vlimit), (r("2"), P.parse_flag)):
        with pytest.raises(AmplifierProtocolError, match="reply to 'cmd\\?'"):
            fn(bad)
    with pytest.raises(AmplifierCommandError, match="refused 'cmd\\?' \\(CMD_NOT_DEFINED\\)"):
        P.check_refusal(r("CMD_NOT_DEFINED"))
    with pytest.raises(AmplifierCommandError):
        P.check_refusal(r("!"))
    with pytest.raises(AmplifierProtocolError, match="garbled reply.*not printable ASCII"):
        P.split_reply(b"\x9a\xf1\x83>", "xvoltage?")
    with pytest.raises(AmplifierProtocolError, match="did not name an MDT693/MDT694"):
        P.parse_id(r("Keithley 2400"))
    assert P.parse_id(r("Model MDT694B Piezo Control Module", "Serial#:", "Friendly Name:MDT694B")) == {
        "model": "MDT694B", "firmware": None, "voltage_range": None, "serial_number": None, "friendly_name": "MDT694B"}


def test_resync_waits_for_the_reply_to_the_blank_line_itself():
    assert P.resync_complete(b"77.00\r>CMD_NOT_DEFINED>")
    assert P.resync_complete(b"\rCMD_NOT_DEFINED>")
    assert not P.resync_complete(b"77.00\r>")  # a late reply: ours is still to come
    assert P.resync_complete(b"!\r*")


def test_a_voltage_command_cut_short_can_only_ask_for_less():
    for volts in (0.0, 0.5, 7.25, 99.999, 100.0, 150.0):
        text = P.format_volts(volts)
        assert float(text) == pytest.approx(volts, abs=5e-4)
        for n in range(1, len(text)):
            prefix = text[:n].rstrip(".")
            assert not prefix or float(prefix) <= volts + 5e-4
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            P.format_volts(bad)
    assert P.command_key("XVoltage=12.5") == "xvoltage=" and P.command_key(" xmax? ") == "xmax?"
    assert P.encode_command("xmax?") == b"xmax?\r"
    with pytest.raises(ValueError):
        P.encode_command("xvoltage=1\rxvoltage=100")
