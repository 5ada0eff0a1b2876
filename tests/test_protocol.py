"""The wire protocol, sans-I/O: bytes fed by hand, no sockets (stagehil.wire, docs/protocol.md).

A request's errors are those the daemon replies with before the loop sees it: the wire's
decoding (``commands.decode_request``), then the daemon's own checks of controller
parameters and built-in references (``stagehil.daemon.requests.check_request``)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_array_equal

from stagehil.wire import commands, errors, replies, states, telemetry
from stagehil.daemon.requests import check_request
from stagehil.errors import StagehilError


def req(cmd, args=None, *extra: bytes) -> list[bytes]:
    """A request built by hand: JSON frame 0 and optional raw frames after it."""
    doc = {"cmd": cmd} if args is None else {"cmd": cmd, "args": args}
    return [json.dumps(doc).encode(), *extra]


def f64(*values) -> bytes:
    return np.asarray(values, dtype="<f8").tobytes()


def error_of(frames, **kw) -> errors.ProtocolError:
    with pytest.raises(errors.ProtocolError) as info:
        check_request(commands.decode_request(frames, **kw))
    return info.value


# ---------------------------------------------------------------------------------------------
# Every command decodes


@pytest.mark.parametrize(
    "cmd, args, check",
    [
        ("status", {}, lambda a: True),
        ("status", None, lambda a: True),  # "args" may be left out
        ("load_reference", {"builtin": "paper-triangle"}, lambda a: a.builtin == "paper-triangle" and not a.append),
        ("load_reference", {"builtin": "triangle:low=5,high=20,freq=2", "duration": 3}, lambda a: a.duration == 3.0),
        ("start", {}, lambda a: True),
        ("stop", {}, lambda a: True),
        ("set_controller", {"name": "pid"}, lambda a: a.name == "pid" and a.params == {}),
        ("set_controller", {"name": "pid", "params": {"ki_per_s": 100.0}}, lambda a: a.params == {"ki_per_s": 100.0}),
        ("set_params", {"params": {"ki_per_s": 10}}, lambda a: a.params == {"ki_per_s": 10}),
        ("estop", {}, lambda a: True),
        ("reset_fault", {}, lambda a: True),
        ("identify", {}, lambda a: a.method is None and a.out is None),
        ("identify", {"method": "lms", "out": "models/kp.json"}, lambda a: a.method == "lms" and a.out == "models/kp.json"),
    ],
)
def test_every_command_decodes(cmd, args, check):
    r = commands.decode_request(req(cmd, args))
    assert r.cmd == cmd
    assert isinstance(r.args, commands.ARG_MODELS[cmd])
    assert r.setpoints is None
    assert check(r.args)


def test_every_command_is_covered_above():
    assert set(states.COMMANDS) == {
        "status", "load_reference", "start", "stop", "set_controller", "set_params", "estop", "reset_fault", "identify",
    }


@pytest.mark.parametrize("append", [False, True])
def test_load_reference_binary_frame_is_a_zero_copy_float64_view(append):
    payload = f64(2.0, 3.5, 50.0)
    r = commands.decode_request(req("load_reference", {"dt": 1e-4, "append": append}, payload))
    assert r.args.dt == 1e-4 and r.args.append is append
    assert r.setpoints.dtype == np.dtype("<f8")
    assert_array_equal(r.setpoints, [2.0, 3.5, 50.0])
    assert not r.setpoints.flags.writeable  # a view of the received frame


def test_frames_may_be_memoryviews_and_bytearrays():
    r = commands.decode_request([memoryview(req("load_reference", {"dt": 1e-3})[0]), bytearray(f64(1.0))])
    assert_array_equal(r.setpoints, [1.0])


def test_encode_request_round_trip():
    frames = commands.encode_request("load_reference", {"dt": 1e-4}, [1.0, 2.0])
    assert len(frames) == 2 and frames[1] == f64(1.0, 2.0)
    r = commands.decode_request(frames)
    assert_array_equal(r.setpoints, [1.0, 2.0])
    assert commands.decode_request(commands.encode_request("status")).cmd == "status"


# ---------------------------------------------------------------------------------------------
# Every error code, from a crafted bad input


@pytest.mark.parametrize(
    "frames, match",
    [
        ([b"not json"], "not JSON"),
        ([b'{"cmd": "status"'], "not JSON"),
        ([b"\xff\xfe{}"], "not UTF-8"),
        ([b""], "not JSON"),
    ],
)
def test_bad_json(frames, match):
    err = error_of(frames)
    assert err.code == "bad_json"
    assert match in err.message


@pytest.mark.parametrize(
    "frames, match",
    [
        ([], "empty message"),
        ([b"[1, 2]"], "JSON object"),
        ([b'"status"'], "JSON object"),
        (req("status", {}, b"", b""), "3 frames"),
        ([b'{"args": {}}'], "cmd: required"),
        ([b'{"cmd": 5}'], "cmd: must be a string"),
        ([b'{"cmd": "status", "id": 3}'], "id: unknown key"),
        ([b'{"cmd": "status", "args": []}'], "args: must be a JSON object"),
        (req("status", {"verbose": True}), r"args\.verbose: unknown key"),
        (req("load_reference", {"dt": "0.001"}, f64(1.0)), r"args\.dt: Input should be a valid number"),
        (req("load_reference", {"dt": True}, f64(1.0)), r"args\.dt"),
        (req("load_reference", {"dt": 1e-4, "append": "yes"}, f64(1.0)), r"args\.append: Input should be a valid boolean"),
        (req("load_reference", {"builtin": 7}), r"args\.builtin: Input should be a valid string"),
        (req("load_reference", {}), "exactly one of"),
        (req("load_reference", {"builtin": "sine", "dt": 1e-4}, f64(1.0)), "exactly one of"),
        (req("load_reference", {"builtin": "sine", "append": True}), "append"),
        (req("load_reference", {"dt": 1e-4, "duration": 2.0}, f64(1.0)), "duration"),
        (req("load_reference", {"dt": 1e-4}), "second frame"),
        (req("load_reference", {"dt": 1e-4}, b"\x00" * 12), "12 bytes, not a whole number of float64"),
        (req("status", {}, f64(1.0)), "status takes no binary frame"),
        (req("load_reference", {"builtin": "sine"}, f64(1.0)), "takes no binary frame"),
        (req("set_controller", {}), r"args\.name: required field missing"),
        (req("set_controller", {"name": ["pid"]}), r"args\.name: Input should be a valid string"),
        (req("set_controller", {"name": "pid", "params": {"no_such_gain": 1}}), r"args\.params\.no_such_gain: unknown key"),
        (req("set_controller", {"name": "pid", "params": {"ki_per_s": "lots"}}), r"args\.params\.ki_per_s"),
        (req("set_params", {}), r"args\.params: required field missing"),
        (req("set_params", {"params": [1]}), r"args\.params: Input should be a valid dictionary"),
        (req("identify", {"method": 1}), r"args\.method"),
        (req("identify", {"out": 3}), r"args\.out: Input should be a valid string"),
        (req("start", {"now": True}), r"args\.now: unknown key"),
    ],
)
def test_bad_request_names_the_field(frames, match):
    err = error_of(frames)
    assert err.code == "bad_request", err
    assert re.search(match, err.message), err.message


def test_bad_request_wins_over_bad_value_and_lists_every_field():
    err = error_of(req("load_reference", {"dt": -1.0, "append": "no"}, f64(1.0)))
    assert err.code == "bad_request"
    assert "args.dt" in err.message and "args.append" in err.message


@pytest.mark.parametrize("cmd", ["bogus", "Status", "", "load-reference"])
def test_unknown_command(cmd):
    err = error_of(req(cmd, {}))
    assert err.code == "unknown_command"
    assert "status" in err.message and "load_reference" in err.message  # lists the commands


@pytest.mark.parametrize(
    "frames, match",
    [
        ([b'{"cmd": "load_reference", "args": {"dt": NaN}}', f64(1.0)], r"args\.dt: .*finite"),
        ([b'{"cmd": "load_reference", "args": {"dt": Infinity}}', f64(1.0)], r"args\.dt: .*finite"),
        (req("load_reference", {"dt": 0.0}, f64(1.0)), r"args\.dt: .*greater than 0"),
        (req("load_reference", {"dt": -1e-4}, f64(1.0)), r"args\.dt"),
        (req("load_reference", {"builtin": "sine", "duration": -1}), r"args\.duration"),
        (req("load_reference", {"builtin": ""}), r"args\.builtin"),
        (req("load_reference", {"builtin": "nope"}), "unknown reference 'nope'; built-ins: paper-triangle"),
        (req("load_reference", {"builtin": "triangle:bogus=1"}), "unknown parameter 'bogus'"),
        (req("load_reference", {"builtin": "triangle:low=abc"}), "not a finite number"),
        (req("load_reference", {"builtin": "triangle:low"}), "not key=value"),
        (req("load_reference", {"builtin": "/tmp/traj.csv"}), "CSV files are not read"),
        (req("set_controller", {"name": "no-such-controller"}), r"args\.name: unknown controller .* pid"),
        (req("set_controller", {"name": "pid", "params": {"ki_per_s": -1.0}}), r"args\.params\.ki_per_s"),
        ([b'{"cmd": "set_controller", "args": {"name": "pid", "params": {"ki_per_s": NaN}}}'], r"args\.params\.ki_per_s"),
        (req("set_params", {"params": {}}), r"args\.params"),
        (req("identify", {"method": "svd"}), r"args\.method: Input should be 'nnls' or 'lms'"),
        (req("identify", {"out": ""}), r"args\.out"),
    ],
)
def test_bad_value(frames, match):
    err = error_of(frames)
    assert err.code == "bad_value", err
    assert re.search(match, err.message), err.message


def test_oversized_message_is_refused_before_parsing():
    # Not JSON at all, yet too_large: the size is checked first.
    err = error_of([b"x" * 101], max_bytes=100)
    assert err.code == "too_large"
    assert "101 bytes" in err.message and "100" in err.message and "append" in err.message
    # The binary frame counts too, and exactly max_bytes passes.
    frames = req("load_reference", {"dt": 1e-4}, f64(*range(10)))
    size = sum(len(f) for f in frames)
    assert commands.decode_request(frames, max_bytes=size).setpoints.size == 10
    assert error_of(frames, max_bytes=size - 1).code == "too_large"
    assert commands.DEFAULT_MAX_BYTES >= 8 * 1_000_000


# ---------------------------------------------------------------------------------------------
# Trajectory checks


LIMITS = dict(y_min_um=-5.0, y_max_um=105.0, max_samples=1000)


def test_check_trajectory_accepts_and_returns_float64():
    out = commands.check_trajectory(np.frombuffer(f64(-5.0, 0.0, 105.0), "<f8"), 1e-4, **LIMITS)
    assert out.dtype == np.float64 and out.shape == (3,)


@pytest.mark.parametrize(
    "setpoints, dt, code, match",
    [
        ([1.0, np.nan, 2.0], 1e-4, "bad_value", "setpoint 1 is nan"),
        ([1.0, 2.0, np.inf], 1e-4, "bad_value", "setpoint 2 is inf"),
        ([-np.inf], 1e-4, "bad_value", "setpoint 0"),
        ([], 1e-4, "bad_value", "empty"),
        ([[1.0, 2.0]], 1e-4, "bad_value", "1-D"),
        ([1.0], 0.0, "bad_value", "dt"),
        ([1.0], float("nan"), "bad_value", "dt"),
        ([1.0], True, "bad_value", "dt"),
        ([10.0, 20.0, 106.0, 200.0], 1e-4, "outside_limits", r"setpoint 2 .* 106 um, outside the safety range \[-5, 105\] um \(2 samples"),
        ([-5.5], 1e-4, "outside_limits", "setpoint 0"),
        (np.zeros(1001), 1e-4, "too_large", "1001 samples, over the limit of 1000"),
    ],
)
def test_check_trajectory_errors(setpoints, dt, code, match):
    with pytest.raises(errors.ProtocolError, match=match) as info:
        commands.check_trajectory(np.asarray(setpoints, dtype=float), dt, **LIMITS)
    assert info.value.code == code


def test_check_trajectory_from_the_wire_nan_in_the_binary_frame():
    r = commands.decode_request(req("load_reference", {"dt": 1e-4}, f64(1.0, float("nan"))))
    with pytest.raises(errors.ProtocolError, match="setpoint 1 is nan") as info:
        commands.check_trajectory(r.setpoints, r.args.dt, **LIMITS)
    assert info.value.code == "bad_value"


def test_check_trajectory_dt_must_be_the_loop_period():
    commands.check_trajectory(np.ones(3), 1e-4, loop_dt_s=1.0 / 10_000, **LIMITS)
    with pytest.raises(errors.ProtocolError, match="not the loop period") as info:
        commands.check_trajectory(np.ones(3), 1e-3, loop_dt_s=1e-4, **LIMITS)
    assert info.value.code == "bad_value"


# ---------------------------------------------------------------------------------------------
# Replies


def test_reply_ok_round_trip_and_json_safety():
    frames = replies.encode_reply_ok({"state": "idle", "x": np.float64(1.5), "n": np.int64(3), "a": np.arange(2.0), "bad": float("nan")})
    assert len(frames) == 1
    doc = replies.decode_reply(frames)
    assert doc == {"ok": True, "result": {"state": "idle", "x": 1.5, "n": 3, "a": [0.0, 1.0], "bad": None}}
    assert replies.reply_result(frames)["state"] == "idle"
    assert replies.decode_reply(replies.encode_reply_ok()) == {"ok": True, "result": None}
    with pytest.raises(TypeError):
        replies.encode_reply_ok({"obj": object()})


@pytest.mark.parametrize("code", sorted(errors.ERROR_CODES))
def test_reply_error_round_trip(code):
    frames = replies.encode_reply_error(code, "what and how to fix")
    assert json.loads(frames[0]) == {"ok": False, "error": {"code": code, "message": "what and how to fix"}}
    with pytest.raises(errors.CommandError) as info:
        replies.reply_result(frames)
    assert info.value.code == code and info.value.message == "what and how to fix"


def test_protocol_error_is_a_value_error_and_becomes_a_reply():
    err = error_of([b"{"])
    assert isinstance(err, ValueError) and isinstance(err, StagehilError)
    assert replies.decode_reply(replies.encode_reply_error(err.code, err.message))["error"]["code"] == "bad_json"
    with pytest.raises(ValueError):
        replies.encode_reply_error("no_such_code", "x")
    with pytest.raises(ValueError):
        errors.ProtocolError("no_such_code", "x")


@pytest.mark.parametrize(
    "frames",
    [[], [b"{}", b"{}"], [b"nope"], [b"[]"], [b'{"ok": 1}'], [b'{"ok": true}'], [b'{"ok": false}'], [b'{"ok": false, "error": {"code": 1}}']],
)
def test_decode_reply_rejects_malformed(frames):
    with pytest.raises(errors.ProtocolError) as info:
        replies.decode_reply(frames)
    assert info.value.code == "bad_reply"


def test_unknown_error_code_from_a_newer_daemon_is_internal():
    frames = [b'{"ok": false, "error": {"code": "future_code", "message": "m"}}']
    with pytest.raises(errors.CommandError, match=r"\[future_code\] m") as info:
        replies.reply_result(frames)
    assert info.value.code == "internal"


# ---------------------------------------------------------------------------------------------
# The state machine


EXPECTED = {
    # Spelled out independently of the table, from docs/protocol.md.
    "idle": {"status": "idle", "load_reference": "idle", "start": "running", "set_controller": "idle",
             "set_params": "idle", "estop": "fault", "identify": "idle"},
    "running": {"status": "running", "load_reference": "running", "stop": "stopping", "set_params": "running",
                "estop": "fault"},
    "stopping": {"status": "stopping", "stop": "stopping", "estop": "fault"},
    "fault": {"status": "fault", "estop": "fault", "reset_fault": "idle"},
}


@pytest.mark.parametrize("state", states.STATES)
@pytest.mark.parametrize("cmd", states.COMMANDS)
def test_every_state_command_pair_maps_or_is_refused(state, cmd):
    kw = {"append": True, "keys": ["kp"], "safe_keys": {"kp"}}
    want = EXPECTED[state].get(cmd)
    assert states.TRANSITIONS.get((state, cmd)) == want
    if want is not None:
        assert states.next_state(state, cmd, **kw) == want
        assert cmd in states.ALLOWED[state]
        return
    assert cmd not in states.ALLOWED[state]
    with pytest.raises(errors.ProtocolError) as info:
        states.next_state(state, cmd, **kw)
    err = info.value
    # A latched fault says so; everywhere else it is bad_state. Both name state and command.
    assert err.code == ("fault" if state == "fault" else "bad_state")
    assert f"in state {state}: command {cmd} not allowed" in err.message
    assert "status" in err.message  # lists what is allowed


def test_refusals_say_how_to_fix():
    with pytest.raises(errors.ProtocolError, match="send stop and wait"):
        states.next_state("running", "set_controller")
    with pytest.raises(errors.ProtocolError, match="reset_fault"):
        states.next_state("fault", "start")
    with pytest.raises(errors.ProtocolError, match="wait until status says idle"):
        states.next_state("stopping", "start")


def test_status_and_estop_are_always_allowed():
    for s in states.STATES:
        assert states.next_state(s, "status") == s
        assert states.next_state(s, "estop") == "fault"


def test_load_reference_while_running_only_appends():
    assert states.next_state("idle", "load_reference") == "idle"
    assert states.next_state("idle", "load_reference", append=True) == "idle"
    assert states.next_state("running", "load_reference", append=True) == "running"
    with pytest.raises(errors.ProtocolError, match='"append": true') as info:
        states.next_state("running", "load_reference")
    assert info.value.code == "bad_state"
    # From a decoded request the flag comes from its arguments.
    chunk = commands.decode_request(req("load_reference", {"dt": 1e-4, "append": True}, f64(1.0)))
    whole = commands.decode_request(req("load_reference", {"dt": 1e-4}, f64(1.0)))
    assert chunk.next_state("running") == "running"
    with pytest.raises(errors.ProtocolError):
        whole.next_state("running")


def test_set_params_while_running_only_for_safe_keys():
    safe = {"ki_per_s", "kd_s"}
    assert states.next_state("idle", "set_params", keys=["anything"]) == "idle"
    assert states.next_state("running", "set_params", keys=["ki_per_s"], safe_keys=safe) == "running"
    with pytest.raises(errors.ProtocolError, match=r"keys \['kp_v_per_um'\] cannot change while running; safe while running: kd_s, ki_per_s"):
        states.next_state("running", "set_params", keys=["ki_per_s", "kp_v_per_um"], safe_keys=safe)
    with pytest.raises(errors.ProtocolError, match="safe while running: none"):
        states.next_state("running", "set_params", keys=["ki_per_s"])
    with pytest.raises(errors.ProtocolError, match="keys to change are needed"):
        states.next_state("running", "set_params", safe_keys=safe)
    r = commands.decode_request(req("set_params", {"params": {"ki_per_s": 5.0}}))
    assert r.next_state("running", safe_keys=safe) == "running"


def test_stop_completes_on_the_loop_event_and_faults_latch():
    s = states.next_state("idle", "start")
    s = states.next_state(s, "stop")
    assert s == "stopping"
    assert states.after_event(s, "done") == "idle"
    for st_ in states.STATES:
        assert states.after_event(st_, "fault") == "fault"
    with pytest.raises(errors.ProtocolError) as info:
        states.after_event("running", "done")
    assert info.value.code == "bad_state"
    assert states.next_state("fault", "reset_fault") == "idle"


def test_state_machine_rejects_unknown_names():
    with pytest.raises(errors.ProtocolError) as info:
        states.next_state("idle", "bogus")
    assert info.value.code == "unknown_command"
    with pytest.raises(ValueError, match="unknown state"):
        states.next_state("paused", "status")


# ---------------------------------------------------------------------------------------------
# Telemetry

BASE = ["t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v"]


def batch(k0: int, n: int, fields=BASE, dt=1e-4) -> np.ndarray:
    rows = np.zeros((n, len(fields)))
    k = np.arange(k0, k0 + n)
    rows[:, 0] = k * dt
    rows[:, 1] = k
    if len(fields) > 2:
        rows[:, 2:] = np.sin(k)[:, None] * np.arange(1, len(fields) - 1)
    return rows


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(0, 40),
    extra=st.integers(0, 5),
    seq=st.integers(0, 2**53),
    k0=st.integers(0, 2**53),
    dt=st.floats(1e-6, 1.0),
    fortran=st.booleans(),
    data=st.data(),
)
def test_telemetry_round_trip(n, extra, seq, k0, dt, fortran, data):
    fields = BASE[:2] + [f"c{i}" for i in range(extra)]
    values = data.draw(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=n * len(fields), max_size=n * len(fields)))
    rows = np.array(values, dtype=np.float64).reshape(n, len(fields))
    if fortran:
        rows = np.asfortranarray(rows)
    frames = telemetry.encode_telemetry(seq, k0, dt, k0 * dt, fields, rows)
    assert frames[0] == b"tel" and len(frames) == 3
    # Through bytes, as a socket would deliver them.
    got = telemetry.decode_telemetry([bytes(f) for f in frames])
    assert got.header == telemetry.TelemetryHeader(seq=seq, k0=k0, n=n, dt=dt, t0=k0 * dt, fields=tuple(fields))
    assert got.header.k_end == k0 + n
    assert got.array.shape == (n, len(fields)) and len(got) == n
    assert_array_equal(got.array, rows)  # NaN compares equal here: bit-exact payload
    for j, name in enumerate(fields):  # every column by its name
        assert_array_equal(got[name], rows[:, j])
    assert len(frames[2]) == n * len(fields) * 8


def test_telemetry_payload_is_zero_copy_row_major_little_endian():
    rows = batch(100, 4)
    frames = telemetry.encode_telemetry(7, 100, 1e-4, 0.01, BASE, rows)
    assert isinstance(frames[2], memoryview)
    assert np.shares_memory(np.frombuffer(frames[2], dtype="<f8"), rows)
    assert bytes(frames[2]) == rows.astype("<f8").tobytes(order="C")
    big = rows.astype(">f8")  # another byte order is converted, not sent as is
    assert bytes(telemetry.encode_telemetry(7, 100, 1e-4, 0.01, BASE, big)[2]) == rows.astype("<f8").tobytes()
    header = json.loads(frames[1])
    assert list(header) == ["seq", "k0", "n", "dt", "t0", "fields", "dtype"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(seq=-1), "seq"),
        (dict(seq=1.5), "seq"),
        (dict(k0=-3), "k0"),
        (dict(dt=0.0), "dt"),
        (dict(t0=float("nan")), "t0"),
        (dict(fields=["t", "k", "t"]), "unique"),
        (dict(fields=[]), "non-empty"),
        (dict(rows=np.zeros((3, 2))), r"shape \(n, 7\)"),
        (dict(rows=np.zeros(7)), "shape"),
    ],
)
def test_encode_telemetry_rejects_bad_input(kwargs, match):
    args = dict(seq=0, k0=0, dt=1e-4, t0=0.0, fields=BASE, rows=batch(0, 3))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        telemetry.encode_telemetry(**args)


@pytest.mark.parametrize(
    "frames, match",
    [
        ([b"tel", b"{}"], "3 frames"),
        ([b"tel.json", b"{}", b""], "topic"),
        ([b"tel", b"nope", b""], "not UTF-8 JSON"),
        ([b"tel", b"[]", b""], "JSON object"),
        ([b"tel", b'{"seq": 0}', b""], "lacks"),
        ([b"tel", json.dumps({"seq": 0, "k0": 0, "n": 1, "dt": 1, "t0": 0, "fields": ["t"], "dtype": ">f8"}).encode(), f64(1)], "dtype"),
        ([b"tel", json.dumps({"seq": 0, "k0": 0, "n": 2, "dt": 1, "t0": 0, "fields": ["t"], "dtype": "<f8"}).encode(), f64(1)], "payload is 8 bytes"),
        ([b"tel", json.dumps({"seq": "0", "k0": 0, "n": 1, "dt": 1, "t0": 0, "fields": ["t"], "dtype": "<f8"}).encode(), f64(1)], "malformed"),
    ],
)
def test_decode_telemetry_rejects_malformed(frames, match):
    with pytest.raises(errors.ProtocolError, match=match) as info:
        telemetry.decode_telemetry(frames)
    assert info.value.code == "bad_telemetry"


def headers_of(batches):
    return [telemetry.TelemetryHeader.from_json(telemetry.encode_telemetry(seq, k0, 1e-4, k0 * 1e-4, BASE, batch(k0, n))[1])
            for seq, k0, n in batches]


def test_gap_detection():
    a, b, c, d = headers_of([(0, 0, 100), (1, 100, 100), (3, 300, 50), (4, 400, 10)])
    assert telemetry.gap_between(a, b) == 0 and telemetry.batches_missed(a, b) == 0  # contiguous
    assert telemetry.gap_between(b, c) == 100 and telemetry.batches_missed(b, c) == 1  # one batch lost on the way
    assert telemetry.gap_between(c, d) == 50 and telemetry.batches_missed(c, d) == 0  # rows lost before publishing


@pytest.mark.parametrize("later", [(0, 0, 10), (5, 0, 10)])
def test_gap_detection_sees_a_restart(later):
    first, = headers_of([(4, 500, 10)])
    again, = headers_of([later])
    with pytest.raises(errors.ProtocolError, match="restarted") as info:
        telemetry.gap_between(first, again)
    assert info.value.code == "bad_telemetry"


@settings(max_examples=40, deadline=None)
@given(sizes=st.lists(st.integers(0, 30), min_size=2, max_size=12), drop=st.data())
def test_gap_counts_every_lost_row(sizes, drop):
    """Cut a run into batches, lose some, and the gaps add up to the rows lost."""
    heads, k0 = [], 0
    for seq, n in enumerate(sizes):
        heads.append(telemetry.TelemetryHeader(seq=seq, k0=k0, n=n, dt=1e-4, t0=k0 * 1e-4, fields=("t",)))
        k0 += n
    kept = [heads[0]] + [h for h in heads[1:-1] if drop.draw(st.booleans())] + [heads[-1]]
    lost_rows = sum(h.n for h in heads if h not in kept)
    lost_batches = len(heads) - len(kept)
    assert sum(telemetry.gap_between(x, y) for x, y in zip(kept, kept[1:])) == lost_rows
    assert sum(telemetry.batches_missed(x, y) for x, y in zip(kept, kept[1:])) == lost_batches


def test_telemetry_json_one_row_per_message_for_plotjuggler():
    fields = BASE + ["g0_hat"]
    rows = batch(95, 20, fields)
    rows[5, 3] = np.nan  # k = 100: a failed read
    msgs = telemetry.encode_telemetry_json(fields, rows, 10)
    assert [m[0] for m in msgs] == [b"tel.json", b"tel.json"]
    objs = [telemetry.decode_telemetry_json(m) for m in msgs]
    assert [o["k"] for o in objs] == [100, 110]  # decimated on k, not on the position in the batch
    assert isinstance(objs[0]["k"], int)
    assert objs[0]["y_um"] is None  # NaN -> null: plain JSON
    assert objs[1]["t"] == pytest.approx(110 * 1e-4)
    assert set(objs[0]) == set(fields)
    for m in msgs:
        assert isinstance(json.loads(m[1]), dict)  # an object at the top level: the timestamp "t" is found


def test_telemetry_json_decimation_is_regular_across_batches():
    fields = ["t", "k", "y_um"]
    ks = []
    for k0, n in [(0, 7), (7, 3), (10, 15), (25, 1), (26, 40)]:
        ks += [telemetry.decode_telemetry_json(m)["k"] for m in telemetry.encode_telemetry_json(fields, batch(k0, n, fields), 4)]
    assert ks == list(range(0, 66, 4))


def test_telemetry_json_without_k_and_bad_input():
    rows = np.array([[0.0, 1.0], [0.1, 2.0], [0.2, 3.0]])
    assert [telemetry.decode_telemetry_json(m)["x"] for m in telemetry.encode_telemetry_json(["t", "x"], rows, 2)] == [1.0, 3.0]
    assert telemetry.encode_telemetry_json(["t", "x"], np.zeros((0, 2)), 1) == []
    with pytest.raises(ValueError, match="'t'"):
        telemetry.encode_telemetry_json(["k", "x"], rows, 1)
    with pytest.raises(ValueError, match="decimate"):
        telemetry.encode_telemetry_json(["t", "x"], rows, 0)
    with pytest.raises(errors.ProtocolError):
        telemetry.decode_telemetry_json([b"tel.json", b"[]"])


def test_rows_are_read_by_name_and_kept_by_copy():
    fields = BASE + ["g0_hat"]
    got = telemetry.decode_telemetry(telemetry.encode_telemetry(0, 95, 1e-4, 95e-4, fields, batch(95, 20, fields)))
    assert_array_equal(got["k"], np.arange(95, 115))
    assert "g0_hat" in got and "nope" not in got
    with pytest.raises(KeyError, match="no telemetry column 'nope'; the columns are"):
        got["nope"]
    kept = got.select(["k", "y_um"])  # a copy of two columns, in that order
    assert kept.fields == ("k", "y_um") and not np.shares_memory(kept.array, got.array)
    assert_array_equal(kept["y_um"], got["y_um"])
    late = got.where(got["k"] >= 110)
    assert len(late) == 5 and late.row(0)["k"] == 110.0 and len(got.last(3)) == 3
    both = telemetry.Rows.concat([kept, kept.where(slice(0, 2))])
    assert len(both) == 22 and both.fields == kept.fields
    with pytest.raises(StagehilError, match="other columns"):
        telemetry.Rows.concat([kept, got])
    assert len(telemetry.Rows.concat([], fields=("k",))) == 0


def test_the_status_model_reads_todays_documented_reply_and_keeps_what_it_does_not_know():
    """A reply as docs/protocol.md shows it (plus a key of a newer daemon) is read typed, and
    dumps back to the same JSON: the wire's JSON is unchanged by the models."""
    doc = STATUS_EXAMPLE | {"from_a_newer_daemon": {"x": 1}}
    status = replies.Status.model_validate(doc)
    assert status.state is states.State.IDLE and status.state == "idle"
    assert status.controller.name == "adaptive-kp-inverse" and status.loop.jitter_us.p99 is None
    assert status.telemetry.unit("y_um") == "um" and status.telemetry.unit("k") == ""
    assert status.unknown_keys() == ["from_a_newer_daemon"]
    assert json.loads(json.dumps(status.to_json())) == doc
    assert replies.decode_reply(replies.encode_reply_ok(status))["result"] == doc
    assert replies.parse_result("status", doc) == status
    with pytest.raises(errors.ProtocolError, match="the status result does not fit the protocol: loop") as info:
        replies.parse_result("status", {k: v for k, v in doc.items() if k != "loop"})
    assert info.value.code == "bad_reply"
    meta = status.run_meta()
    assert meta["controller"] == "adaptive-kp-inverse" and meta["stagehil_version"] == "0.1.0"
    assert meta["rate_hz"] == 10000.0 and "reference" not in meta


def test_every_command_has_a_result_model_and_docs_protocol_md_has_its_tables():
    assert set(replies.RESULTS) == set(states.COMMANDS)
    committed = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    assert replies.generated_part(committed) == replies.reply_tables(), (
        "docs/protocol.md's reply tables are not what stagehil.wire.replies generates: run "
        "`python -m stagehil.wire.replies docs/protocol.md`")


STATUS_EXAMPLE = json.loads((Path(__file__).parent / "fixtures" / "status.json").read_text())
"""A ``status`` result as docs/protocol.md describes it (every key, short lists)."""


def test_nothing_is_pickled():
    import inspect

    src = "".join(inspect.getsource(m) for m in (commands, errors, replies, states, telemetry))
    for word in ("import pickle", "from pickle", "pyobj", "marshal", "cloudpickle"):
        assert word not in src
