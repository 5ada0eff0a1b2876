"""One facility session: what the IOC, the Bluesky device and the scope share to talk to a daemon.

    session = Session("tcp://127.0.0.1:5556", "tcp://127.0.0.1:5555")   # nothing runs yet
    session.connect()                                  # its threads start (ZeroMQ connects lazily)
    status = await session.refresh()                   # a fresh status (DaemonTimeout when none comes)
    result = await session.run(lambda c: c.start())    # any request, in order, off the event loop
    await session.estop()                              # a thread and a socket of its own
    await session.wait_state(State.IDLE, timeout_s=5)  # on the status cache, polled fast meanwhile
    rows = session.tap.last(1.0)                       # the last second of telemetry, columns by name
    session.close()

A client of the wire only (:class:`stagehil.wire.client.Client`); it never touches the loop.

**Lifecycle**, as an ophyd-async backend's: constructing does no I/O and starts nothing;
:meth:`Session.connect` starts three threads (the commands, the e-stop, the telemetry tap),
each with its own :class:`~stagehil.wire.client.Client`, since a ZeroMQ socket is used by one
thread; whether a daemon answers shows in the status cache (:attr:`Session.answers`), not in
``connect``, so a client may start before its daemon. :meth:`Session.close` ends the threads
(each closes its own sockets) and fails the requests still queued; ``connect`` may follow
again. None of it blocks an event loop but ``close``, for at most a request's timeout (run it
in an executor from asyncio).

**Commands** run one after another in one thread, in the order they were submitted: from
asyncio with ``await session.run(fn)``, from any other thread with ``session.submit(fn)`` (a
:class:`concurrent.futures.Future`); ``fn`` gets the thread's client, so a piece of work of
several requests (a move's chunk: load, then start) stays together. Between commands the same
thread asks for ``status`` every ``poll_s`` (``retry_s`` while the daemon is silent, and at
once after a command, so that its effect shows). An e-stop has its own thread and socket: it
never queues behind a slow request.

**The status cache** (:class:`StatusCache`) keeps the newest status by the sequence number of
its request: a reply never overwrites that of a later request. Waiting for a state
(:meth:`Session.wait_for`, :meth:`Session.wait_state`) is waiting on the cache, with a
deadline; while someone waits the poll runs every :data:`FAST_POLL_S`.

**The telemetry tap** (:class:`TelemetryTap`) is the session's one subscriber: a thread that
decodes every ``tel`` batch with the wire and keeps the last ``ring_s`` seconds of rows, every
column, by name; it tells gaps (rows missing between batches) and restarts (a daemon whose
``seq`` or ``k0`` went back: the rows kept start over). Consumers ask it for the rows since a
cycle (:meth:`TelemetryTap.since`), the last seconds (:meth:`TelemetryTap.last`), or take
every batch from a moment on (:meth:`TelemetryTap.subscribe`: a fly's rows, the scope's ring).
A thread and not a socket in an event loop: it drains the socket while the loop is busy
elsewhere (a RunEngine validating an event page, Qt drawing), so batches never pile up to the
socket's high-water mark, where they would be dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import queue
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from stagehil import log
from stagehil.errors import ParameterError, StagehilError
from stagehil.wire.auth import CurveKeys
from stagehil.wire.client import Client, DaemonTimeout
from stagehil.wire.commands import COMMAND_ENDPOINT
from stagehil.wire.errors import ProtocolError
from stagehil.wire.replies import CommandResult, Status
from stagehil.wire.states import State
from stagehil.wire.telemetry import TELEMETRY_ENDPOINT, Batch, Rows

T = TypeVar("T")

REQUEST_TIMEOUT_S = 2.0
"""How long one request waits for the daemon's reply (s); then ``DaemonTimeout``."""
POLL_S = 0.2
"""How often the status is asked for between commands (s)."""
RETRY_S = 1.0
"""... while the daemon does not answer (s)."""
FAST_POLL_S = 0.02
"""... while someone waits for a state (s)."""
RING_S = 4.0
"""Telemetry the tap keeps (s of loop time): the IOC's waveforms' second and a settle check's rows."""
IDLE_S = 0.2
"""The tap looks up from its socket at least this often (s): how long :meth:`TelemetryTap.close` may take."""

_log = log.get_logger("stagehil.facility.session")


class SessionClosed(StagehilError, RuntimeError):
    """A request of a session that is not connected, or was closed before it ran: connect() first."""


class StateTimeout(StagehilError, TimeoutError):
    """The daemon's status did not show what was waited for within the deadline. ``status`` is
    the last one seen."""

    def __init__(self, message: str, *, status: Status | None = None):
        super().__init__(message)
        self.status = status


# ---------------------------------------------------------------------------------------------
# Change notification, for threads and event loops alike


class Changes:
    """A version number that one thread bumps and others wait on: threads with :meth:`wait`,
    asyncio tasks (of any event loop) with :meth:`wait_async`, which never blocks the loop."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.version = 0
        self._futures: list[tuple[asyncio.AbstractEventLoop, asyncio.Future]] = []

    def bump(self) -> None:
        with self._cond:
            self.version += 1
            self._cond.notify_all()
            futures, self._futures = self._futures, []
        for loop, future in futures:
            try:
                loop.call_soon_threadsafe(_resolve, future)
            except RuntimeError:  # that loop is closed: nobody waits there any more
                pass

    def wait(self, version: int, timeout_s: float | None = None) -> bool:
        """Block until the version is not ``version``; False when ``timeout_s`` ran out first."""
        with self._cond:
            return self._cond.wait_for(lambda: self.version != version, timeout_s)

    async def wait_async(self, version: int, timeout_s: float | None = None) -> bool:
        """:meth:`wait` for an asyncio task."""
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        with self._cond:
            if self.version != version:
                return True
            self._futures.append((loop, future))
        try:
            await asyncio.wait_for(future, timeout_s)
            return True
        except TimeoutError:
            return False
        finally:
            with self._cond:
                if (loop, future) in self._futures:
                    self._futures.remove((loop, future))


def _resolve(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


# ---------------------------------------------------------------------------------------------
# The status cache


class StatusCache:
    """The newest ``status`` a session has seen, by the sequence number of its request.

    :meth:`offer` keeps a reply only if its request is newer than the kept one's, so an older
    reply never overwrites a newer one, whichever thread or task hands it in last.
    ``status`` is None before the first reply and while the daemon does not answer; then
    ``error`` says why (a ``DaemonTimeout``, or a reply that does not fit the protocol) and
    ``answers`` is False (None before the first request ended). ``changes`` is bumped at
    every accepted offer.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.seq = -1
        self.status: Status | None = None
        self.error: BaseException | None = None
        self.answers: bool | None = None
        self.changes = Changes()

    def offer(self, seq: int, status: Status | None, *, error: BaseException | None = None) -> bool:
        """The reply to request ``seq``: ``status``, or None and the ``error`` it ended in.
        True when kept (the newest so far)."""
        with self._lock:
            if seq <= self.seq:
                return False
            self.seq, self.status, self.error = seq, status, error
            self.answers = status is not None
        self.changes.bump()
        return True

    def snapshot(self) -> tuple[int, Status | None]:
        """``(seq, status)`` of the kept reply, read together."""
        with self._lock:
            return self.seq, self.status


# ---------------------------------------------------------------------------------------------
# The command threads


_POLL = object()


class _Worker(threading.Thread):
    """One thread and its own client: runs submitted work in order; with ``poll``, asks for
    the status between (``poll(client)``, every ``period()`` s)."""

    def __init__(self, name: str, make_client: Callable[[], Client], *,
                 poll: Callable[[Client], Any] | None = None, period: Callable[[], float] | None = None):
        super().__init__(name=name, daemon=True)
        self._make_client, self._poll, self._period = make_client, poll, period
        self._queue: queue.Queue = queue.Queue()
        self._closing = threading.Event()

    def submit(self, fn: Callable[[Client], T], *, poll_after: bool) -> Future:
        future: Future = Future()
        if self._closing.is_set():
            future.set_exception(SessionClosed("the session was closed: connect() it again"))
        else:
            self._queue.put((future, fn, poll_after))
        return future

    def close(self) -> None:
        self._closing.set()
        self._queue.put(None)  # wakes the thread if it waits for work

    def run(self) -> None:
        client = self._make_client()
        next_poll = 0.0  # at once: the first status
        try:
            while not self._closing.is_set():
                timeout = None if self._poll is None else max(0.0, next_poll - time.monotonic())
                try:
                    item = self._queue.get(timeout=timeout)
                except queue.Empty:
                    item = _POLL
                if item is None:
                    continue
                if self._closing.is_set():
                    self._fail(item)
                    continue
                if item is _POLL:
                    try:
                        self._poll(client)
                    except Exception:  # noqa: BLE001 - in the cache, for whoever looks
                        pass
                    next_poll = time.monotonic() + self._period()
                    continue
                future, fn, poll_after = item
                if not future.set_running_or_notify_cancel():
                    continue  # its caller gave up before it ran
                try:
                    future.set_result(fn(client))
                except BaseException as exc:  # noqa: BLE001 - handed to the caller
                    future.set_exception(exc)
                if poll_after and self._poll is not None:
                    next_poll = time.monotonic()  # what the command changed shows at once
        finally:
            client.close()
            while True:
                try:
                    self._fail(self._queue.get_nowait())
                except queue.Empty:
                    break

    @staticmethod
    def _fail(item) -> None:
        """A request that will not be sent: the session is closing."""
        if item is not None and item is not _POLL and item[0].set_running_or_notify_cancel():
            item[0].set_exception(SessionClosed("the session was closed before this request was sent"))


# ---------------------------------------------------------------------------------------------
# The telemetry tap


@dataclass(frozen=True)
class Arrival:
    """One batch as the tap received it: ``batch`` (its header and its rows by name, a copy
    of the frame, read-only), ``gap`` the rows missing between the previous batch and this
    one (:func:`~stagehil.wire.telemetry.gap_between`), ``restarted`` True when the tap
    started over just before it (a daemon that restarted, a malformed batch): the rows before
    it are of another stream, and its gap is unknown (0)."""

    batch: Batch
    gap: int
    restarted: bool


class Subscription:
    """Every batch the tap receives from the moment of :meth:`TelemetryTap.subscribe` on, for
    one consumer; :meth:`take` them regularly (they are kept until then), :meth:`close` at the end."""

    def __init__(self, tap: "TelemetryTap"):
        self._tap = tap
        self._lock = threading.Lock()
        self._arrivals: deque[Arrival] = deque()

    def _put(self, arrival: Arrival) -> None:
        with self._lock:
            self._arrivals.append(arrival)

    def take(self, most: int | None = None) -> list[Arrival]:
        """The batches received since the last take, oldest first (at most ``most``)."""
        with self._lock:
            n = len(self._arrivals) if most is None else min(int(most), len(self._arrivals))
            return [self._arrivals.popleft() for _ in range(n)]

    def close(self) -> None:
        self._tap._unsubscribe(self)


class TelemetryTap:
    """The session's one telemetry subscriber: a thread, its own client, the last ``ring_s``
    seconds of rows (every column, by name).

    What it knows: ``fields`` and ``dt`` of the newest batch, ``batches`` and ``rows_received``
    since the start, ``missed_rows`` (gaps), ``restarts``, ``error`` (the last thing that went
    wrong, or None); ``changes`` is bumped at every batch. A change of the columns
    (``set_controller``) or of ``dt``, and a restart, start the kept rows over.
    """

    def __init__(self, make_client: Callable[[], Client], *, ring_s: float = RING_S, idle_s: float = IDLE_S,
                 name: str = "stagehil-telemetry"):
        if not (math.isfinite(ring_s) and ring_s > 0):
            raise ParameterError(f"ring_s must be > 0 s, got {ring_s!r}")
        self._make_client, self.ring_s, self.idle_s, self.name = make_client, float(ring_s), float(idle_s), name
        self._lock = threading.Lock()
        self._chunks: deque[Batch] = deque()
        self._held = 0
        self._subscriptions: list[Subscription] = []
        self.fields: tuple[str, ...] | None = None
        self.dt: float | None = None
        self.batches = self.rows_received = self.missed_rows = self.restarts = 0
        self.last_arrival: float | None = None  # monotonic time of the newest batch
        self.error: BaseException | None = None
        self.changes = Changes()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def close(self, timeout_s: float | None = None) -> None:
        """End the thread (it looks up every ``idle_s``) and forget the rows kept."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(self.idle_s * 5 if timeout_s is None else timeout_s)
            self._thread = None
        with self._lock:
            self._chunks.clear()
            self._held = 0

    def _run(self) -> None:
        client = None
        restarted = False
        try:
            while not self._stop.is_set():
                try:
                    client = client or self._make_client()
                    # closing(): the subscription's socket is closed before its client's context
                    with contextlib.closing(client.batches(idle_s=self.idle_s)) as batches:
                        for batch, gap in batches:
                            if self._stop.is_set():
                                return
                            if batch is not None:
                                self._take(batch, gap, restarted)
                                restarted = False
                except ProtocolError as exc:  # seq or k0 went back (a daemon restarted), or a malformed batch
                    self._start_over(exc)
                    restarted = True
                except DaemonTimeout as exc:  # with CURVE keys: the daemon's status says how to subscribe
                    self.error = exc
                    self._stop.wait(1.0)
                except Exception as exc:  # noqa: BLE001 - the tap must go on; say what happened
                    _log.warning("session.telemetry_error", error=f"{type(exc).__name__}: {exc}")
                    self.error = exc
                    self._stop.wait(0.5)
        finally:
            if client is not None:
                client.close()

    def _start_over(self, exc: ProtocolError) -> None:
        _log.info("session.telemetry_restarted", why=exc.message)
        with self._lock:
            self.error = exc
            self.restarts += 1
            self._chunks.clear()
            self._held = 0

    def _take(self, batch: Batch, gap: int, restarted: bool) -> None:
        kept = Batch(batch.header, np.array(batch.array))  # a copy: the frame's buffer is not ours
        kept.array.flags.writeable = False  # shared by the ring and every subscription
        header = kept.header
        with self._lock:
            if header.fields != self.fields or header.dt != self.dt:
                self._chunks.clear()
                self._held = 0
                self.fields, self.dt = header.fields, header.dt
            self._chunks.append(kept)
            self._held += len(kept)
            keep = max(1, int(math.ceil(self.ring_s / header.dt)))
            while self._chunks and self._held - len(self._chunks[0]) >= keep:
                self._held -= len(self._chunks.popleft())
            self.batches += 1
            self.rows_received += len(kept)
            self.missed_rows += gap
            self.last_arrival = time.monotonic()
            arrival = Arrival(kept, gap, restarted)
            for subscription in self._subscriptions:
                subscription._put(arrival)
        self.changes.bump()

    # -- what consumers ask ----------------------------------------------------------------------
    def subscribe(self) -> Subscription:
        """Every batch from now on, for one consumer (close it when done)."""
        subscription = Subscription(self)
        with self._lock:
            self._subscriptions.append(subscription)
        return subscription

    def _unsubscribe(self, subscription: Subscription) -> None:
        with self._lock:
            if subscription in self._subscriptions:
                self._subscriptions.remove(subscription)

    def _kept(self) -> tuple[list[Batch], tuple[str, ...]]:
        with self._lock:
            return list(self._chunks), self.fields or ()

    def last(self, seconds: float) -> Rows:
        """The newest rows kept, ``seconds`` of loop time of them (at least one row; none
        when nothing has come yet)."""
        chunks, fields = self._kept()
        if not chunks:
            return Rows.empty(fields)
        want = max(1, round(seconds / chunks[-1].header.dt))
        picked, n = [], 0
        for chunk in reversed(chunks):
            picked.append(chunk)
            n += len(chunk)
            if n >= want:
                break
        return Rows.concat(picked[::-1], fields).last(want)

    def since(self, k: float) -> Rows:
        """The rows kept after cycle ``k`` (their ``k`` greater), oldest first."""
        chunks, fields = self._kept()
        picked = []
        for chunk in reversed(chunks):
            picked.append(chunk)
            if chunk.header.k0 <= k:
                break
        rows = Rows.concat(picked[::-1], fields)
        return rows.where(rows["k"] > k) if len(rows) else rows

    async def wait_live(self, timeout_s: float) -> bool:
        """Wait until a first batch has come (the subscription is live); False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            version = self.changes.version
            if self.batches:
                return True
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            await self.changes.wait_async(version, remaining)


# ---------------------------------------------------------------------------------------------
# The session


class Session:
    """One link to a daemon for a facility client: the command client and the e-stop's, the
    status cache and its poll, waiting for a state, and the telemetry tap (see the module).

    Parameters
    ----------
    command, telemetry : str
        The daemon's command and telemetry endpoints (``[command] bind``, ``[telemetry] pub``).
    curve : CurveKeys, optional
        This client's CURVE keys and the daemon's public key, for a daemon with CURVE.
    telemetry_curve : bool, optional
        Subscribe with CURVE; None: as the daemon's ``status.telemetry.curve`` says when
        ``curve`` is given, else no.
    timeout_s : float
        How long one request waits for its reply (s).
    poll_s, retry_s : float
        The status poll's period while the daemon answers, and while it does not (s).
    ring_s : float
        Telemetry the tap keeps (s of loop time).
    name : str
        The threads' names begin with it.
    """

    def __init__(self, command: str = COMMAND_ENDPOINT, telemetry: str = TELEMETRY_ENDPOINT, *,
                 curve: CurveKeys | None = None, telemetry_curve: bool | None = None,
                 timeout_s: float = REQUEST_TIMEOUT_S, poll_s: float = POLL_S, retry_s: float = RETRY_S,
                 ring_s: float = RING_S, name: str = "stagehil"):
        for what, value in (("timeout_s", timeout_s), ("poll_s", poll_s), ("retry_s", retry_s)):
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"{what} must be > 0 s, got {value!r}")
        if telemetry_curve and curve is None:
            raise ParameterError("telemetry_curve=True needs curve=CurveKeys(...): the keys to subscribe with")
        self.command_addr, self.telemetry_addr = command, telemetry
        self.curve, self.telemetry_curve = curve, telemetry_curve
        self.timeout_s, self.poll_s, self.retry_s = float(timeout_s), float(poll_s), float(retry_s)
        self.name = name
        self.cache = StatusCache()
        self.tap = TelemetryTap(self._client, ring_s=ring_s, name=f"{name}-telemetry")
        self._seq = itertools.count()
        self._waiting = 0
        self._waiting_lock = threading.Lock()
        self._commands: _Worker | None = None
        self._estop: _Worker | None = None

    def _client(self) -> Client:
        """A client for one of the session's threads (each makes its own, in that thread)."""
        return Client(self.command_addr, self.telemetry_addr, timeout_s=self.timeout_s, curve=self.curve,
                      telemetry_curve=False if self.curve is None else self.telemetry_curve)

    # -- lifecycle -------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._commands is not None

    def connect(self) -> None:
        """Start the threads (a no-op when connected); the first status is asked for at once."""
        if self._commands is not None:
            return
        self._commands = _Worker(f"{self.name}-commands", self._client, poll=self._poll_status,
                                 period=self._poll_period)
        self._estop = _Worker(f"{self.name}-estop", self._client)
        self._commands.start()
        self._estop.start()
        self.tap.start()

    def close(self) -> None:
        """End the threads and close their sockets; requests still queued fail with
        :class:`SessionClosed`. Waits at most a request's timeout (a request in flight ends
        first): from asyncio, run it in an executor."""
        workers = [w for w in (self._commands, self._estop) if w is not None]
        for worker in workers:
            worker.close()
        self._commands = self._estop = None
        self.tap.close()
        for worker in workers:
            worker.join(self.timeout_s + 1.0)

    # -- the status ------------------------------------------------------------------------------
    @property
    def status(self) -> Status | None:
        """The newest status seen (None before the first and while the daemon is silent)."""
        return self.cache.status

    @property
    def answers(self) -> bool | None:
        """Whether the daemon answered the last status request (None before the first ended)."""
        return self.cache.answers

    def _poll_status(self, client: Client) -> Status:
        """In the command thread: one status request, its reply into the cache."""
        seq = next(self._seq)
        try:
            status = client.status()
        except Exception as exc:
            self.cache.offer(seq, None, error=exc)
            raise
        self.cache.offer(seq, status)
        return status

    def _poll_period(self) -> float:
        if self._waiting:
            return FAST_POLL_S
        return self.poll_s if self.cache.answers is not False else self.retry_s

    async def refresh(self) -> Status:
        """A fresh status, also into the cache; ``DaemonTimeout`` when none comes."""
        return await self._await(self._submit(self._poll_status, poll_after=False), 1)

    async def statuses(self) -> AsyncIterator[Status | None]:
        """Each new status the cache keeps (None while the daemon is silent), from the first on;
        a consumer that is slower than the poll sees the newest, not every one."""
        shown = 0
        while True:
            version = self.cache.changes.version
            if version != shown and self.cache.answers is not None:
                shown = version
                yield self.cache.status
            await self.cache.changes.wait_async(version)

    async def wait_for(self, predicate: Callable[[Status], bool], *, timeout_s: float | None = None,
                       what: str = "the state waited for") -> Status:
        """The first status (fresh ones, asked every :data:`FAST_POLL_S` meanwhile) for which
        ``predicate`` is true; ``predicate`` may raise to give up (a fault, say).

        Raises :class:`StateTimeout` after ``timeout_s`` (None: no deadline) and
        ``DaemonTimeout`` when the daemon does not answer.
        """
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._waiting_lock:
            self._waiting += 1
        try:
            await self.refresh()
            while True:
                version = self.cache.changes.version  # before the status: no change can slip between
                status = self.cache.status
                if status is None:
                    error = self.cache.error
                    raise error if isinstance(error, Exception) else DaemonTimeout(
                        f"no reply from {self.command_addr}", endpoint=self.command_addr, timeout_s=self.timeout_s)
                if predicate(status):
                    return status
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    raise StateTimeout(f"the daemon is {status.state} after {timeout_s:g} s, not {what}",
                                       status=status)
                await self.cache.changes.wait_async(version, remaining)
        finally:
            with self._waiting_lock:
                self._waiting -= 1

    async def wait_state(self, state: State, *, timeout_s: float, fault: Callable[[Status], None] | None = None
                         ) -> Status:
        """:meth:`wait_for` the daemon to be in ``state``; ``fault(status)`` is called (to
        raise) when it is in fault while another state is waited for."""

        def reached(status: Status) -> bool:
            if status.state == State.FAULT and state != State.FAULT and fault is not None:
                fault(status)
            return status.state == state

        return await self.wait_for(reached, timeout_s=timeout_s, what=str(state))

    # -- requests --------------------------------------------------------------------------------
    def _submit(self, fn: Callable[[Client], T], *, poll_after: bool = True, estop: bool = False) -> Future:
        worker = self._estop if estop else self._commands
        if worker is None:
            future: Future = Future()
            future.set_exception(SessionClosed(f"the session with {self.command_addr} is not connected: "
                                               "connect() it first"))
            return future
        return worker.submit(fn, poll_after=poll_after)

    def submit(self, fn: Callable[[Client], T]) -> "Future[T]":
        """``fn(client)`` in the command thread, after what was submitted before; from any
        thread. The future holds its result or what it raised (``CommandError`` when the daemon
        refused, ``DaemonTimeout`` when it did not answer)."""
        return self._submit(fn)

    def submit_estop(self) -> "Future[CommandResult]":
        """``estop`` in the e-stop's own thread and socket: never behind another request."""
        return self._submit(lambda client: client.estop(), poll_after=False, estop=True)

    async def run(self, fn: Callable[[Client], T], *, requests: int = 1) -> T:
        """:meth:`submit` from asyncio: the event loop goes on meanwhile. ``requests``: how many
        requests ``fn`` makes; the client's timeout bounds each, and the wait here is bounded
        too (should the thread be stuck; its late result is then dropped)."""
        return await self._await(self._submit(fn), requests)

    async def estop(self) -> CommandResult:
        """:meth:`submit_estop` from asyncio."""
        return await self._await(self.submit_estop(), 1)

    async def _await(self, future: Future, requests: int):
        try:
            return await asyncio.wait_for(asyncio.wrap_future(future), self.timeout_s * (requests + 1) + 1.0)
        except TimeoutError:
            raise DaemonTimeout(f"the request to {self.command_addr} did not come back", endpoint=self.command_addr,
                                timeout_s=self.timeout_s) from None
