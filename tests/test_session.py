"""The facility session (stagehil.facility.session) on real loopback sockets: a scripted command
socket (REP) that answers ``status`` from a script and records every request, and a PUB socket
that sends batches in the daemon's framing (``telemetry.encode_telemetry``). Both bind port 0.

What is checked: its lifecycle (nothing runs before connect, queued requests fail at close,
it connects again), the status cache by request order, waiting for a state with a deadline,
an e-stop that does not queue behind a slow request, and the one telemetry tap: every
consumer served by one thread, gaps and restarts told.

No test asserts a time: every wait is bounded and fails instead of hanging.
"""

from __future__ import annotations

import asyncio
import json
import random
import threading
import time

import numpy as np
import pytest
import zmq

from harness import ROOT
from stagehil.facility.session import Session, SessionClosed, StateTimeout, StatusCache
from stagehil.wire import commands, replies, telemetry
from stagehil.wire.client import DaemonTimeout
from stagehil.wire.errors import CommandError
from stagehil.wire.states import State

BOUND_S = 30.0  # bounds a wait against a hang; never a timing claim
FIELDS = ("t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v", "fault_code")
DT = 1e-4
OLD_K = 10**6
STATUS = json.loads((ROOT / "tests" / "fixtures" / "status.json").read_text())


RESULT_KEYS = {"start": {"k_start": 5000}, "stop": {"k_stop": 6000}}
"""What a start's and a stop's results have beside the state (docs/protocol.md)."""


def status_with(state: str = "idle", cycles: int = 0) -> dict:
    return {**STATUS, "state": state, "loop": {**STATUS["loop"], "cycles": cycles}}


def bound(kind: int):
    """A socket of ``kind`` bound to a loopback port the system picks (none to race for),
    linger 0; and the endpoint it bound."""
    sock = zmq.Context.instance().socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind("tcp://127.0.0.1:*")
    return sock, sock.getsockopt(zmq.LAST_ENDPOINT).decode()


class CommandSocket(threading.Thread):
    """A REP socket on a loopback port of its own: ``status`` answered by ``answer(n)`` (n the
    status requests so far), every other command ok with the state, or by ``refuse``; every
    command recorded in :attr:`commands`."""

    def __init__(self, answer=lambda n: status_with()):
        super().__init__(daemon=True)
        self.answer, self.refuse = answer, {}
        self.commands: list[str] = []
        self.statuses = 0
        self.stop = False
        self.sock, self.addr = bound(zmq.REP)

    def reply(self, cmd: str) -> list[bytes]:
        if cmd in self.refuse:
            return replies.encode_reply_error(*self.refuse[cmd])
        if cmd == "status":
            self.statuses += 1
            return replies.encode_reply_ok(self.answer(self.statuses))
        result = {"state": "fault" if cmd == "estop" else "idle", "fault": None, "fault_cause": None, "reference": None}
        return replies.encode_reply_ok(result | RESULT_KEYS.get(cmd, {}))

    def run(self):
        while not self.stop:
            if self.sock.poll(20):
                cmd = commands.decode_request(self.sock.recv_multipart()).cmd
                self.commands.append(cmd)
                self.sock.send_multipart(self.reply(cmd))
        self.sock.close(0)


class Publisher:
    """A PUB socket on a loopback port of its own, sending batches of ``n`` rows from cycle ``k``."""

    def __init__(self):
        self.sock, self.addr = bound(zmq.PUB)
        self.seq, self.k = 0, 1000

    def send(self, n: int = 100, *, skip: int = 0) -> None:
        """One batch, ``skip`` rows after the previous one's end (rows the publisher "dropped")."""
        self.k += skip
        k = np.arange(self.k, self.k + n, dtype=float)
        rows = np.column_stack([k * DT, k, 10 + 0 * k, 10 + 0.001 * np.sin(k), 0.001 * np.sin(k), 0 * k, 0 * k, 0 * k])
        self.sock.send_multipart(telemetry.encode_telemetry(self.seq, self.k, DT, self.k * DT, FIELDS, rows))
        self.seq += 1
        self.k += n

    def close(self):
        self.sock.close(0)


@pytest.fixture
def daemon():
    """A scripted command socket and a publisher; the session's test closes its own session."""
    cmd, pub = CommandSocket(), Publisher()
    cmd.start()
    yield cmd, pub
    cmd.stop = True
    cmd.join(5)
    pub.close()


def until(condition, what: str) -> None:
    deadline = time.monotonic() + BOUND_S
    while not condition():
        assert time.monotonic() < deadline, f"waited {BOUND_S} s for {what}"
        time.sleep(0.005)


def live(session: Session, pub: Publisher) -> None:
    """Publish until the tap has a batch (the slow joiner: batches before the subscription are lost)."""
    deadline = time.monotonic() + BOUND_S
    while not session.tap.batches:
        assert time.monotonic() < deadline, "the tap never received a batch"
        pub.send()
        time.sleep(0.02)


def session_threads(session: Session) -> list[str]:
    return sorted(t.name for t in threading.enumerate() if t.name.startswith(session.name + "-"))


# -- lifecycle --------------------------------------------------------------------------------


def test_nothing_runs_before_connect_and_a_closed_session_connects_again(daemon):
    cmd, pub = daemon
    session = Session(cmd.addr, pub.addr, name="test-lifecycle")
    assert session_threads(session) == [] and not session.connected
    with pytest.raises(SessionClosed, match="connect"):
        session.submit(lambda c: c.status()).result(BOUND_S)
    time.sleep(0.1)
    assert cmd.commands == []  # constructed: no request was sent
    session.connect()
    try:
        assert session_threads(session) == ["test-lifecycle-commands", "test-lifecycle-estop",
                                            "test-lifecycle-telemetry"]
        until(lambda: session.answers, "the first status, asked at once")
        assert session.status.state == State.IDLE
    finally:
        session.close()
    until(lambda: session_threads(session) == [], "the threads to end")
    with pytest.raises(SessionClosed):
        session.submit(lambda c: c.status()).result(BOUND_S)
    session.connect()  # and again
    try:
        assert session.submit(lambda c: c.status()).result(BOUND_S).state == State.IDLE
    finally:
        session.close()


def test_requests_still_queued_at_close_fail_and_are_never_sent(daemon):
    cmd, pub = daemon
    session = Session(cmd.addr, pub.addr, name="test-close")
    session.connect()
    running, release = threading.Event(), threading.Event()
    try:
        busy = session.submit(lambda c: (running.set(), release.wait(BOUND_S))[1])  # holds the command thread
        assert running.wait(BOUND_S)
        queued = [session.submit(lambda c: c.start()) for _ in range(3)]
    finally:
        closing = threading.Thread(target=session.close)
        closing.start()
        until(lambda: not session.connected, "close() to begin")  # the threads are told before it waits
        release.set()
        closing.join(BOUND_S)
    assert busy.result(BOUND_S) is True
    for future in queued:
        with pytest.raises(SessionClosed):
            future.result(BOUND_S)
    assert "start" not in cmd.commands


# -- the status cache ---------------------------------------------------------------------------


def test_the_cache_keeps_the_reply_of_the_newest_request_whoever_hands_it_in_last():
    cache = StatusCache()
    statuses = {seq: replies.Status.model_validate(status_with(cycles=seq)) for seq in range(200)}
    order = list(statuses)
    random.Random(22).shuffle(order)  # replies handed in out of order, from several threads
    threads = [threading.Thread(target=lambda part=order[i::4]: [cache.offer(seq, statuses[seq]) for seq in part])
               for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(BOUND_S)
    assert cache.seq == 199 and cache.status.loop.cycles == 199
    assert not cache.offer(150, statuses[150]) and cache.status.loop.cycles == 199
    assert cache.offer(200, None, error=DaemonTimeout("silent")) and cache.status is None and cache.answers is False


def test_refreshes_from_an_event_loop_leave_the_newest_status_in_the_cache(daemon):
    cmd, pub = daemon
    cmd.answer = lambda n: status_with(cycles=n)  # each reply says which status request it was
    session = Session(cmd.addr, pub.addr, name="test-order")
    session.connect()

    async def many():
        return await asyncio.gather(*(session.refresh() for _ in range(20)))

    try:
        got = asyncio.run(many())
        assert sorted(s.loop.cycles for s in got) == [s.loop.cycles for s in got]  # answered in order
        assert session.status.loop.cycles >= max(s.loop.cycles for s in got)  # none older kept after a newer
    finally:
        session.close()


# -- waiting for a state -------------------------------------------------------------------------


def test_waiting_for_a_state_returns_the_status_that_shows_it(daemon):
    cmd, pub = daemon
    session = Session(cmd.addr, pub.addr, poll_s=5.0, name="test-wait")  # a slow poll: the wait polls fast
    session.connect()
    try:
        until(lambda: session.answers, "the first status")
        first = cmd.statuses
        cmd.answer = lambda n: status_with("stopping" if n < first + 6 else "idle", cycles=n)
        status = asyncio.run(session.wait_state(State.IDLE, timeout_s=BOUND_S))
        assert status.state == State.IDLE and status.loop.cycles >= first + 6
        assert session.status.state == State.IDLE
    finally:
        session.close()


def test_a_wait_past_its_deadline_or_on_a_fault_raises_and_one_without_a_daemon_says_so(daemon):
    cmd, pub = daemon
    cmd.answer = lambda n: status_with("running", cycles=n)
    session = Session(cmd.addr, pub.addr, name="test-deadline")
    session.connect()
    try:
        with pytest.raises(StateTimeout, match="the daemon is running after 0.3 s, not idle") as info:
            asyncio.run(session.wait_state(State.IDLE, timeout_s=0.3))
        assert info.value.status.state == State.RUNNING
        cmd.answer = lambda n: status_with("fault")

        def fault(status):
            raise RuntimeError(f"in fault: {status.state}")

        with pytest.raises(RuntimeError, match="in fault: fault"):
            asyncio.run(session.wait_state(State.IDLE, timeout_s=BOUND_S, fault=fault))
    finally:
        session.close()
    nobody = Session(f"tcp://127.0.0.1:{_closed_port()}", pub.addr, timeout_s=0.2, name="test-nobody")
    nobody.connect()
    try:
        with pytest.raises(DaemonTimeout):
            asyncio.run(nobody.wait_state(State.IDLE, timeout_s=BOUND_S))
        until(lambda: nobody.answers is False, "the poll to find no daemon")
        assert nobody.status is None and isinstance(nobody.cache.error, DaemonTimeout)
    finally:
        nobody.close()


def _closed_port() -> int:
    """A loopback port nothing listens on (bound, then closed: a request there gets no reply)."""
    sock, addr = bound(zmq.REP)
    sock.close(0)
    return int(addr.rsplit(":", 1)[1])


# -- commands ----------------------------------------------------------------------------------


def test_an_estop_never_queues_behind_a_slow_request(daemon):
    cmd, pub = daemon
    session = Session(cmd.addr, pub.addr, name="test-estop")
    session.connect()
    release = threading.Event()
    try:
        slow = session.submit(lambda c: (release.wait(BOUND_S), c.start())[1])  # the command thread is busy
        result = session.submit_estop().result(BOUND_S)
        assert result.state == State.FAULT and not slow.done()
        release.set()
        assert slow.result(BOUND_S).state == State.IDLE
        assert cmd.commands.index("estop") < cmd.commands.index("start")
    finally:
        release.set()
        session.close()


def test_a_refused_command_raises_the_daemons_error_and_the_session_goes_on(daemon):
    cmd, pub = daemon
    cmd.refuse["start"] = ("bad_state", "start is not allowed in state fault")
    session = Session(cmd.addr, pub.addr, name="test-refused")
    session.connect()
    try:
        with pytest.raises(CommandError, match="not allowed") as info:
            asyncio.run(session.run(lambda c: c.start()))
        assert info.value.code == "bad_state"
        assert asyncio.run(session.run(lambda c: c.stop())).state == State.IDLE
    finally:
        session.close()


# -- the telemetry tap -----------------------------------------------------------------------------


def test_one_tap_thread_serves_every_consumer_the_same_rows_by_name(daemon):
    cmd, pub = daemon
    session = Session(cmd.addr, pub.addr, ring_s=0.05, name="test-tap")
    session.connect()
    try:
        live(session, pub)
        subscriptions = [session.tap.subscribe() for _ in range(3)]
        k_first = pub.k
        for _ in range(10):
            pub.send()
        until(lambda: session.tap.last(DT)["k"][-1] == pub.k - 1, "the batches")
        assert session_threads(session).count("test-tap-telemetry") == 1  # one subscriber for all
        taken = [sub.take() for sub in subscriptions]
        for arrivals in taken:
            rows = np.concatenate([a.batch["k"] for a in arrivals])
            np.testing.assert_array_equal(rows, np.arange(k_first, pub.k))
            assert all(a.gap == 0 and not a.restarted for a in arrivals)
            assert arrivals[0].batch.fields == FIELDS
        # the ring: the last 0.05 s (500 rows), by name, and the rows after a cycle
        last = session.tap.last(0.05)
        np.testing.assert_array_equal(last["k"], np.arange(pub.k - 500, pub.k))
        np.testing.assert_array_equal(last["t"], last["k"] * DT)
        since = session.tap.since(pub.k - 151)
        np.testing.assert_array_equal(since["k"], np.arange(pub.k - 150, pub.k))
        assert len(session.tap.since(pub.k)) == 0
        subscriptions[0].close()
        pub.send()
        until(lambda: session.tap.last(DT)["k"][-1] == pub.k - 1, "one more batch")
        assert subscriptions[0].take() == [] and len(subscriptions[1].take()) == 1
    finally:
        session.close()


def test_the_tap_tells_a_gap_and_starts_over_after_a_restart(daemon):
    cmd, pub = daemon
    session = Session(cmd.addr, pub.addr, name="test-restart")
    pub.k = OLD_K
    session.connect()
    try:
        live(session, pub)
        sub = session.tap.subscribe()
        pub.send()
        pub.send(skip=37)  # 37 rows the publisher could not drain
        until(lambda: session.tap.last(DT)["k"][-1] == pub.k - 1, "the batch after the gap")
        arrivals = sub.take()
        assert [a.gap for a in arrivals] == [0, 37] and session.tap.missed_rows == 37
        # the daemon restarts: seq and k start again from 0 (the old stream's rows are all past 10^6)
        pub.seq, pub.k = 0, 0
        deadline = time.monotonic() + BOUND_S
        while session.tap.restarts == 0 or not len(session.tap.last(DT)) or session.tap.last(DT)["k"][-1] >= OLD_K:
            assert time.monotonic() < deadline, "the tap did not start over"
            pub.send()  # the restarted daemon's stream goes on (the tap subscribes again meanwhile)
            time.sleep(0.02)
        assert session.tap.restarts == 1 and "restarted" in session.tap.error.message
        new = [a for a in sub.take() if a.batch.header.k0 < OLD_K]
        assert new[0].restarted and new[0].gap == 0 and not any(a.restarted for a in new[1:])
        assert session.tap.last(1.0)["k"].max() < OLD_K  # the rows of before are gone
    finally:
        session.close()
