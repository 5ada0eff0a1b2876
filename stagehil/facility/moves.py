"""Point-to-point moves of the stage, for the daemon's clients that offer a positioner: the
EPICS IOC (``stagehil ioc``, :mod:`stagehil.facility._ioc_server`) and the ophyd-async device
(:mod:`stagehil.facility.bluesky`). One way for both to plan a move, to feed it to the daemon and to
tell when it has settled; neither imports the other's framework.

A move to ``y_1`` is a trajectory computed here, :func:`ramp` from where the stage is (or is
sent) and then a hold of ``y_1``, fed to the daemon in chunks of :data:`CHUNK_S` kept one chunk
ahead of the loop (``load_reference {"dt"}`` and ``start`` from idle, ``append`` while
running; docs/protocol.md, Chunked streaming). When it ends the daemon holds its last setpoint
(still ``running``), so the stage stays where it was sent. Stopping a move stops the feed: the
stage stops at the end of what is loaded (at most two chunks of travel) and holds there; the
daemon's ``stop`` is not sent, since it ramps the output to the safe value and the stage would
fall back to rest. A move has settled when the telemetry has shown ``|y - y_1| <= tolerance``
for the settle time of loop time after the setpoint reached ``y_1`` (:func:`settle_index`).

Requests go through the caller's ``in_thread`` (each client runs its command socket in a worker
thread of its own, off its event loop) and ``refresh_status``; the caller's ``check`` turns a
status into its own errors (a fault, say) before this module's :class:`MoveError`.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np

from stagehil import log
from stagehil.errors import ParameterError, StagehilError

CHUNK_S = 0.1
"""Length of one trajectory chunk (s of loop time); the next one is appended when less than
this is left to play."""
RING_S = 4.0
"""Telemetry kept by :class:`TelemetryRing` (s of loop time): the IOC's waveforms' second and
a settle check's rows."""
STATES = ("idle", "running", "stopping", "fault", "disconnected")
"""What a positioner shows of the daemon: its four states, and ``disconnected`` when it does not answer."""
REQUEST_TIMEOUT_S = 1.0
SETTLE_GIVE_UP_S = 2.0
"""A move fails (:class:`NotSettledError`) when ``y`` has not settled this long (loop time)
plus the settle time after the setpoint reached the target."""
READBACK_S = 0.005
"""A positioner's readback: the mean of ``y_um`` over the last 5 ms of rows."""

_log = log.get_logger("stagehil.facility.moves")


class MoveError(StagehilError, RuntimeError):
    """A move that could not be made or did not finish: the message says why."""


class NotSettledError(MoveError, TimeoutError):
    """The setpoint reached the target but ``y`` did not stay within the tolerance long enough."""


def ramp(y0: float, y1: float, *, velocity_um_s: float, dt: float, min_s: float = 0.01) -> np.ndarray:
    """The setpoints (um) of a move from ``y0`` to ``y1``, one per loop period ``dt`` (s).

    .. math:: y_d(\\tau) = y_0 + (y_1 - y_0)(\\tau - \\sin(2\\pi\\tau)/(2\\pi))

    over ``T = max(2 |y1 - y0| / velocity_um_s, min_s)`` seconds: the peak velocity is
    ``velocity_um_s``, velocity and acceleration are zero at both ends. The first sample is one
    period after ``y0``, the last is exactly ``y1``.
    """
    if not (velocity_um_s > 0 and math.isfinite(velocity_um_s)):
        raise ParameterError(f"velocity_um_s must be > 0, got {velocity_um_s!r}")
    duration = max(2.0 * abs(y1 - y0) / velocity_um_s, min_s)
    n = max(1, int(math.ceil(duration / dt)))
    tau = np.arange(1, n + 1) / n
    out = y0 + (y1 - y0) * (tau - np.sin(2 * np.pi * tau) / (2 * np.pi))
    out[-1] = y1
    return out


def settle_index(k: np.ndarray, y: np.ndarray, *, target: float, tolerance: float, settle_n: int) -> int | None:
    """The first row at which ``|y - target| <= tolerance`` has held for ``settle_n`` cycles
    in a row (by ``k``: a gap in the rows restarts the count), or None."""
    ok = np.abs(y - target) <= tolerance
    run_start = None
    for i in range(len(k)):
        if not ok[i] or (i > 0 and k[i] != k[i - 1] + 1):
            run_start = i if ok[i] else None
            if run_start is None:
                continue
        if run_start is None:
            run_start = i
        if k[i] - k[run_start] + 1 >= settle_n:
            return i
    return None


def move_trajectory(start_um: float, target_um: float, *, velocity_um_s: float, settle_s: float,
                    dt: float) -> np.ndarray:
    """The setpoints of a move: :func:`ramp` from ``start_um`` to ``target_um``, then a hold
    of the target for the settle time plus one chunk (the settle check's rows come from it)."""
    path = ramp(start_um, target_um, velocity_um_s=velocity_um_s, dt=dt)
    hold = np.full(int(math.ceil((settle_s + CHUNK_S) / dt)), target_um)
    return np.concatenate([path, hold])


def readback_um(rows: np.ndarray) -> float | None:
    """The mean of the finite ``y_um`` of ``rows`` (:class:`TelemetryRing` columns), or None."""
    if not len(rows):
        return None
    y = rows[:, 2]
    y = y[np.isfinite(y)]
    return float(np.mean(y)) if len(y) else None


class MoveFeed:
    """The moves of one positioner: what it loaded last (so that a move goes on from the end of
    its own previous one, and a trajectory of another origin is told apart), and the feeding of
    one move in chunks.

    "Ours" is the reference's sample count at this feed's last chunk: a trajectory loaded by
    anyone else since has another count.
    """

    def __init__(self) -> None:
        self.loaded_end_um: float | None = None
        self.loaded_samples: int | None = None
        self.stop_requested = False  # set by a STOP: the feed sends no further chunk
        self.feeding = False  # chunks of a move are being sent

    def ours(self, status: dict) -> bool:
        """The daemon's loaded trajectory is this feed's last move."""
        reference = status.get("reference") or {}
        return self.loaded_end_um is not None and reference.get("samples") == self.loaded_samples

    def forget(self) -> None:
        """What is loaded is no move of this feed's (a trajectory, a reset fault)."""
        self.loaded_end_um = self.loaded_samples = None

    def foreign_motion(self, status: dict) -> bool:
        """The daemon plays (or winds down) a trajectory that is not this feed's move."""
        if status["state"] == "stopping":
            return True
        reference = status.get("reference") or {}
        return status["state"] == "running" and reference.get("remaining", 0) > 0 and not self.ours(status)

    def start_um(self, status: dict, last_rows: np.ndarray) -> float:
        """Where a move starts: idle, from the measured position; running this feed's move,
        from its end; held at the end of another trajectory, from the held setpoint. Another
        trajectory still playing is a :class:`MoveError`."""
        reference = status.get("reference") or {}
        if status["state"] == "idle":
            y = readback_um(last_rows)
            if y is None:
                raise MoveError("no telemetry lately: the position is not known")
            return y
        if status["state"] == "running" and self.ours(status):
            return self.loaded_end_um
        if status["state"] == "running" and reference.get("remaining") == 0 and len(last_rows):
            return float(last_rows[-1, 1])
        raise MoveError(f"the daemon is {status['state']}, playing a trajectory this positioner did not load "
                        f"({reference.get('name')}, {reference.get('remaining')} samples left): wait for its end, "
                        "or stop it")

    def send_piece(self, client, piece: np.ndarray, dt: float, *, start: bool) -> dict:
        """In the caller's worker thread: load and start, or append, one chunk, and note what is
        loaded there, in request order (a move cancelled mid-request is still accounted for)."""
        if start:
            result = client.load_setpoints(piece, dt)
            result = {**result, **client.start()}
        else:
            result = client.load_setpoints(piece, dt, append=True)
        self.loaded_end_um = float(piece[-1])
        self.loaded_samples = int(result["reference"]["samples"])
        return result

    async def feed(self, trajectory: np.ndarray, dt: float, *, idle: bool, client,
                   in_thread: Callable[[Callable[[], Any]], Awaitable[Any]],
                   refresh_status: Callable[[], Awaitable[dict]],
                   check: Callable[[dict], None] = lambda status: None) -> float:
        """Send ``trajectory`` in chunks, one ahead of the loop, until it is all sent or a stop
        is requested; returns the last setpoint sent (where the move ends)."""
        chunk = max(1, int(round(CHUNK_S / dt)))
        sent = 0
        end_um = math.nan
        self.stop_requested = False
        self.feeding = True
        try:
            while sent < len(trajectory) and not self.stop_requested:
                piece = trajectory[sent:sent + chunk]
                result = await in_thread(lambda piece=piece, start=idle: self.send_piece(client, piece, dt, start=start))
                idle = False
                if result["state"] != "running":
                    raise MoveError(f"the daemon went {result['state']} during the move")
                sent += len(piece)
                end_um = float(piece[-1])
                while sent < len(trajectory) and not self.stop_requested:
                    status = await refresh_status()
                    check(status)
                    if status["state"] != "running":
                        raise MoveError(f"the daemon went {status['state']} during the move (a stop from elsewhere?)")
                    if status["reference"]["remaining"] < chunk:
                        break
                    await asyncio.sleep(0.02)
        finally:
            self.feeding = False
        return end_um


async def wait_settled(ring: "TelemetryRing", target_um: float, since_k: float, *, dt: float, tolerance_um: float,
                       settle_s: float, refresh_status: Callable[[], Awaitable[dict]],
                       check: Callable[[dict], None] = lambda status: None) -> None:
    """Return once the setpoint has reached ``target_um`` and ``y`` has stayed within
    ``tolerance_um`` of it for ``settle_s`` of loop time (the ring's rows after ``since_k``);
    :class:`NotSettledError` after :data:`SETTLE_GIVE_UP_S` more, :class:`MoveError` when the
    daemon leaves ``running``."""
    settle_n = max(1, int(round(settle_s / dt)))
    give_up_n = int(round((SETTLE_GIVE_UP_S + settle_s) / dt))
    chunks: list[np.ndarray] = []
    last_k, k_reached = since_k, None
    polls = 0
    while True:
        await asyncio.sleep(0.02)
        polls += 1
        if polls % 5 == 0:
            status = await refresh_status()
            check(status)
            if status["state"] != "running":
                raise MoveError(f"the daemon went {status['state']} before the move to {target_um} um settled "
                                "(a stop from elsewhere?)")
        new = ring.rows(since_k=last_k)
        if not len(new):
            continue
        last_k = float(new[-1, 0])
        if k_reached is None:
            at = np.nonzero(new[:, 1] == target_um)[0]
            if not len(at):
                continue
            k_reached = float(new[at[0], 0])
            new = new[at[0]:]
        chunks.append(new)
        rows = np.vstack(chunks)
        if settle_index(rows[:, 0], rows[:, 2], target=target_um, tolerance=tolerance_um,
                        settle_n=settle_n) is not None:
            return
        if rows[-1, 0] - k_reached > give_up_n:
            y = rows[-settle_n:, 2]
            raise NotSettledError(
                f"y did not stay within {tolerance_um:g} um of {target_um} um for {settle_s:g} s in the "
                f"{SETTLE_GIVE_UP_S + settle_s:g} s after the setpoint got there (the last {settle_s:g} s: "
                f"y {np.nanmin(y):.4f}..{np.nanmax(y):.4f} um); raise the tolerance, or look at the controller")


class TelemetryRing:
    """The last :data:`RING_S` seconds of the columns the IOC uses, filled by a thread that
    subscribes with its own :class:`~stagehil.wire.client.Client` (a socket is used by one thread)."""

    COLUMNS = ("k", "yd_um", "y_um", "e_um", "u_v")

    def __init__(self, command: str, telemetry: str, curve=None):
        self.command, self.telemetry, self.curve = command, telemetry, curve
        self.lock = threading.Lock()
        self.chunks: deque = deque()
        self.rows_held = 0
        self.dt: float | None = None
        self.last_arrival = None  # monotonic time of the last batch
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="stagehil-positioner-telemetry", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=3.0)

    def _run(self) -> None:
        from stagehil.wire.client import Client
        from stagehil.wire.errors import ProtocolError

        while not self._stop.is_set():
            with Client(self.command, self.telemetry, timeout_s=REQUEST_TIMEOUT_S, curve=self.curve,
                        telemetry_curve=False if self.curve is None else None) as client:
                try:
                    for header, rows, _gap in client.batches(idle_s=0.5):
                        if self._stop.is_set():
                            return
                        if header is None:
                            continue
                        self._add(header, rows)
                except ProtocolError:  # a daemon that restarted (k going back): start afresh
                    with self.lock:
                        self.chunks.clear()
                        self.rows_held = 0
                except Exception as exc:  # noqa: BLE001 - never let the thread die; try again
                    _log.warning("moves.telemetry_error", error=str(exc))
                    time.sleep(0.5)

    def _add(self, header: dict, rows: np.ndarray) -> None:
        fields = header["fields"]
        try:
            cols = [fields.index(c) for c in self.COLUMNS]
        except ValueError:
            return
        block = np.ascontiguousarray(rows[:, cols])
        keep = int(RING_S / header["dt"])
        with self.lock:
            self.dt = header["dt"]
            self.last_arrival = time.monotonic()
            self.chunks.append(block)
            self.rows_held += len(block)
            while self.chunks and self.rows_held - len(self.chunks[0]) >= keep:
                self.rows_held -= len(self.chunks.popleft())

    def rows(self, *, since_k: float = -1, last_s: float | None = None) -> np.ndarray:
        """The rows held (columns :attr:`COLUMNS`) with ``k > since_k``, or only the last
        ``last_s`` seconds."""
        with self.lock:
            chunks = list(self.chunks)
            dt = self.dt
        if not chunks:
            return np.empty((0, len(self.COLUMNS)))
        rows = np.vstack(chunks)
        if last_s is not None and dt:
            rows = rows[-max(1, int(last_s / dt)):]
        return rows[rows[:, 0] > since_k]
