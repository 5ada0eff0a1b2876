"""10 000 random and malformed requests to a running daemon: none ends or wedges it, every one
is answered with an error code or a valid result, a refused one changes nothing, and the
telemetry has no gap meanwhile.

The cases come from the structure of what a request is: a multipart message (1 to 4 frames)
whose first frame is a JSON object ``{"cmd", "args"}`` and whose second may be float64
setpoints. So the strategies draw: raw bytes; bytes that are almost JSON (cut, doubled,
wrong encodings, invalid UTF-8, lone surrogates, BOMs); JSON values of every type, nested
deep and wide; numbers at and past the float range (1e308, 1e309, -0, 5e-324, huge
integers, NaN/Infinity tokens); every command name, near misses of them and random names,
with arguments of every type; binary frames of every length (not multiples of 8, empty,
NaN-filled, past the limits); extra frames. Valid requests are limited to those that change
nothing (``status``) or whose change is known (none is drawn that starts the stage).
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
import zmq
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stagehil.wire import commands, errors, states, telemetry
from harness import REPLY_TIMEOUT_S, daemon_settings, drain_headers, stop_daemon

COMMANDS = sorted(states.COMMANDS)
# Requests that would legitimately change the state are kept out of the valid ones drawn:
# the point is that a refused request changes nothing, which needs a daemon that stays put.
CHANGING = {"start", "stop", "estop", "reset_fault", "identify", "set_controller", "set_params", "load_reference"}
N_REQUESTS = 10_000

NUMBERS = st.sampled_from([0, -0.0, 1, -1, 1e308, -1e308, 5e-324, 2**53 + 1, 2**64, 10**400, 1e-4, 1e-12, 1e6])
WEIRD_NUMBER_TEXT = st.sampled_from([b"1e309", b"-1e309", b"NaN", b"Infinity", b"-Infinity", b"1e-400", b"0x10",
                                     b"1_000", b"+1", b"01", b".5", b"1.", b"9" * 5000])
scalars = st.none() | st.booleans() | NUMBERS | st.integers() | st.floats(allow_nan=False, allow_infinity=False) \
    | st.text(max_size=40) | st.text(alphabet="\ud7ff\ue000\uffff\U0010ffff\x00\n\"\\", max_size=10)
json_values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6),
                           max_leaves=8)
names = st.sampled_from(COMMANDS) | st.sampled_from(["Status", "status ", "load-reference", "", "cmd", "__class__", "STATUS"]) \
    | st.text(max_size=20)
arg_keys = st.sampled_from(["builtin", "dt", "duration_s", "name", "params", "append", "controller", "method", "x"]) | st.text(max_size=10)


@st.composite
def requests(draw) -> list[bytes]:
    kind = draw(st.integers(0, 9))
    if kind == 0:  # raw bytes
        first = draw(st.binary(max_size=300))
    elif kind == 1:  # almost JSON
        text = json.dumps({"cmd": draw(names), "args": draw(st.dictionaries(arg_keys, json_values, max_size=4))})
        cut = draw(st.integers(0, len(text)))
        mangle = draw(st.sampled_from(["cut", "double", "utf16", "bom", "invalid-utf8", "surrogate", "number"]))
        raw = text.encode()
        first = {
            "cut": raw[:cut], "double": raw + raw, "utf16": text.encode("utf-16"), "bom": b"\xef\xbb\xbf" + raw,
            "invalid-utf8": raw[:cut] + b"\xff\xfe\xc3" + raw[cut:], "surrogate": raw[:cut] + b'"\xed\xa0\x80"' + raw[cut:],
            "number": b'{"cmd": "load_reference", "args": {"dt": ' + draw(WEIRD_NUMBER_TEXT) + b'}}',
        }[mangle]
    elif kind == 2:  # any JSON value, not necessarily an object
        first = json.dumps(draw(json_values)).encode()
    elif kind == 3:  # deep nesting
        depth = draw(st.integers(50, 5000))
        first = b'{"cmd": "status", "args": ' + b"[" * depth + b"]" * depth + b"}"
    else:  # well-formed objects with wrong or odd content
        args = draw(st.dictionaries(arg_keys, json_values, max_size=5) | json_values)
        doc = {"cmd": draw(names), "args": args}
        if draw(st.booleans()):
            doc[draw(st.text(max_size=8))] = draw(json_values)
        first = json.dumps(doc, allow_nan=draw(st.booleans())).encode()
    frames = [first]
    for _ in range(draw(st.integers(0, 3))):
        kind = draw(st.integers(0, 3))
        if kind == 0:
            frames.append(draw(st.binary(max_size=100)))
        elif kind == 1:
            frames.append(np.full(draw(st.integers(0, 50)), draw(st.sampled_from([math.nan, math.inf, 1e308, 10.0, -5.0]))).tobytes())
        elif kind == 2:
            frames.append(struct.pack("<d", 1.0) * draw(st.integers(0, 20)) + b"\x00" * draw(st.integers(0, 7)))
        else:
            frames.append(b"")
    return frames


def is_harmless_valid(frames: list[bytes]) -> bool:
    """True for a request the daemon may accept without any state change (status)."""
    try:
        req = commands.decode_request(frames)
    except errors.ProtocolError:
        return False
    return req.cmd not in CHANGING


@pytest.fixture(scope="module")
def fuzz_daemon(kp_config, spawn_daemon, tmp_path_factory):
    d = spawn_daemon(kp_config[1], tmp_path_factory.mktemp("fuzz"), daemon_settings(seed=7))
    yield d
    stop_daemon(d)


def view(status) -> tuple:
    """What no refused request may change (of a typed ``Status``)."""
    c = status.controller
    reference = None if status.reference is None else status.reference.model_dump()
    job = None if status.job is None else status.job.model_dump()
    return (status.state, json.dumps(reference, sort_keys=True), c.name, json.dumps(c.params, sort_keys=True),
            status.fault, json.dumps(job, sort_keys=True))


def test_ten_thousand_bad_requests_end_nothing_and_change_nothing(fuzz_daemon):
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    sock.setsockopt(zmq.RCVTIMEO, int(REPLY_TIMEOUT_S * 1000))
    sock.connect(fuzz_daemon["cmd"])
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RCVHWM, 1_000_000)
    sub.setsockopt(zmq.SUBSCRIBE, telemetry.TOPIC_TEL)
    sub.connect(fuzz_daemon["pub"])
    client = fuzz_daemon["client"]
    before = view(client.status())
    counts = {"error": 0, "ok": 0}
    codes: dict[str, int] = {}
    headers: list[dict] = []

    def drain():
        drain_headers(sub, headers)

    @settings(max_examples=N_REQUESTS, database=None, suppress_health_check=list(HealthCheck))
    @given(requests())
    def one(frames):
        if not is_harmless_valid(frames):
            try:
                if commands.decode_request(frames).cmd in CHANGING:
                    return  # a valid request that would change the state: not drawn (see the module)
            except errors.ProtocolError:
                pass
        sock.send_multipart(frames)
        reply = json.loads(sock.recv())  # a reply always comes (RCVTIMEO bounds a wedge) and is JSON
        assert isinstance(reply, dict) and reply.get("ok") in (True, False), reply
        if reply["ok"]:
            counts["ok"] += 1
        else:
            counts["error"] += 1
            code = reply["error"]["code"]
            assert code in errors.ERROR_CODES and reply["error"]["message"], reply
            codes[code] = codes.get(code, 0) + 1
        if (counts["ok"] + counts["error"]) % 200 == 0:
            drain()
            assert view(client.status()) == before

    one()
    drain()
    after = view(client.status())
    assert after == before
    sent = counts["ok"] + counts["error"]
    print(f"fuzz: {sent} requests, {counts['error']} refused by code {codes}, {counts['ok']} accepted (status)")
    assert sent >= 0.9 * N_REQUESTS
    assert len(headers) > 10 and sum(telemetry.gap_between(a, b) for a, b in zip(headers, headers[1:])) == 0
    sock.close(0)
    sub.close(0)
