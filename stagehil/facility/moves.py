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

Requests, the status and the telemetry go through the positioner's
:class:`~stagehil.facility.session.Session` (its command thread, its status cache, its
telemetry tap), off the event loop; the caller's ``check`` turns a status into its own errors
(a fault, say) before this module's :class:`MoveError`. The settle check hands back the rows
that showed the move settled, and each positioner shows its readback from those before it
says the move is done: its readback after a move is the telemetry that ended it.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from functools import partial

import numpy as np

from stagehil.errors import ParameterError, StagehilError
from stagehil.facility.session import Session
from stagehil.numerics.metrics import tracking_metrics
from stagehil.wire.client import Client
from stagehil.wire.replies import CommandResult, Status
from stagehil.wire.states import State
from stagehil.wire.telemetry import Rows

CHUNK_S = 0.1
"""Length of one trajectory chunk (s of loop time); the next one is appended when less than
this is left to play."""
STATES = (*(state.value for state in State), "disconnected")
"""What a positioner shows of the daemon: its states, and ``disconnected`` when it does not answer."""
STATUS_CHECK_S = 0.1
"""While it waits for rows, the settle check looks at the status at least this often (s)."""
SETTLE_GIVE_UP_S = 2.0
"""A move fails (:class:`NotSettledError`) when ``y`` has not settled this long (loop time)
plus the settle time after the setpoint reached the target."""
READBACK_S = 0.005
"""A positioner's readback: the mean of ``y_um`` over the last 5 ms of rows."""
ERROR_RMS_S = 1.0
"""A positioner's tracking error figure: the RMS of ``e_um`` over the last second of rows."""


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
    in a row (by ``k``: a gap in the rows restarts the count), or None.

    A run of rows starts at a row within the tolerance whose predecessor is not, or is not
    the cycle before it; row ``i`` of a run that started at row ``s`` has held for
    ``k[i] - k[s] + 1`` cycles.
    """
    k = np.asarray(k, dtype=np.float64)
    ok = np.abs(np.asarray(y, dtype=np.float64) - target) <= tolerance
    if not ok.any():
        return None
    begins = ok & np.r_[True, ~ok[:-1] | (np.diff(k) != 1)]
    run_start = np.maximum.accumulate(np.where(begins, np.arange(k.size), 0))
    held = np.flatnonzero(ok & (k - k[run_start] + 1 >= settle_n))
    return int(held[0]) if held.size else None


def move_trajectory(start_um: float, target_um: float, *, velocity_um_s: float, settle_s: float,
                    dt: float) -> np.ndarray:
    """The setpoints of a move: :func:`ramp` from ``start_um`` to ``target_um``, then a hold
    of the target for the settle time plus one chunk (the settle check's rows come from it)."""
    path = ramp(start_um, target_um, velocity_um_s=velocity_um_s, dt=dt)
    hold = np.full(int(math.ceil((settle_s + CHUNK_S) / dt)), target_um)
    return np.concatenate([path, hold])


def readback_um(rows: Rows) -> float | None:
    """A positioner's readback: the mean of the finite ``y_um`` of ``rows``, or None."""
    if not len(rows):
        return None
    y = rows["y_um"]
    y = y[np.isfinite(y)]
    return float(np.mean(y)) if len(y) else None


def error_rms_nm(rows: Rows) -> float:
    """A positioner's tracking error figure: the RMS of ``e_um`` over the tracked rows of
    ``rows`` (:func:`stagehil.numerics.metrics.tracked`: finite ``e_um`` and ``yd_um``,
    ``fault_code`` 0), in nm; NaN when none is tracked."""
    if not len(rows):
        return math.nan
    return tracking_metrics(rows["e_um"], rows["yd_um"], fault_code=rows["fault_code"])["rms_error_um"] * 1000.0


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
        self._fed: asyncio.Event | None = None  # set when the feeding ends

    def ours(self, status: Status) -> bool:
        """The daemon's loaded trajectory is this feed's last move."""
        reference = status.reference
        return self.loaded_end_um is not None and reference is not None and reference.samples == self.loaded_samples

    def forget(self) -> None:
        """What is loaded is no move of this feed's (a trajectory, a reset fault)."""
        self.loaded_end_um = self.loaded_samples = None

    def foreign_motion(self, status: Status) -> bool:
        """The daemon plays (or winds down) a trajectory that is not this feed's move."""
        if status.state == State.STOPPING:
            return True
        return status.state == State.RUNNING and remaining(status) > 0 and not self.ours(status)

    def start_um(self, status: Status, last_rows: Rows) -> float:
        """Where a move starts: idle, from the measured position; running this feed's move,
        from its end; held at the end of another trajectory, from the held setpoint. Another
        trajectory still playing is a :class:`MoveError`."""
        if status.state == State.IDLE:
            y = readback_um(last_rows)
            if y is None:
                raise MoveError("no telemetry lately: the position is not known")
            return y
        if status.state == State.RUNNING and self.ours(status):
            return self.loaded_end_um
        if status.state == State.RUNNING and remaining(status) == 0 and len(last_rows):
            return float(last_rows["yd_um"][-1])
        reference = status.reference
        raise MoveError(f"the daemon is {status.state}, playing a trajectory this positioner did not load "
                        f"({reference.name if reference else None}, {remaining(status)} samples left): wait for "
                        "its end, or stop it")

    def send_piece(self, client: Client, piece: np.ndarray, dt: float, *, start: bool) -> CommandResult:
        """In the session's command thread: load and start, or append, one chunk, and note what
        is loaded there, in request order (a move cancelled mid-request is still accounted for)."""
        result: CommandResult = client.load_setpoints(piece, dt, append=not start)
        if start:
            result = client.start()
        self.loaded_end_um = float(piece[-1])
        self.loaded_samples = result.reference.samples if result.reference is not None else None
        return result

    async def feed(self, trajectory: np.ndarray, dt: float, *, idle: bool, session: Session,
                   check: Callable[[Status], None] = lambda status: None) -> float:
        """Send ``trajectory`` in chunks, one ahead of the loop, until it is all sent or a stop
        is requested; returns the last setpoint sent (where the move ends)."""
        chunk = max(1, int(round(CHUNK_S / dt)))
        sent = 0
        end_um = math.nan
        self.stop_requested = False
        self.feeding = True
        self._fed = asyncio.Event()

        def next_chunk_due(status: Status) -> bool:
            check(status)
            if status.state != State.RUNNING:
                raise MoveError(f"the daemon went {status.state} during the move (a stop from elsewhere?)")
            return self.stop_requested or remaining(status) < chunk

        try:
            while sent < len(trajectory) and not self.stop_requested:
                piece = trajectory[sent:sent + chunk]
                result = await session.run(partial(self.send_piece, piece=piece, dt=dt, start=idle), requests=2)
                idle = False
                if result.state != State.RUNNING:
                    raise MoveError(f"the daemon went {result.state} during the move")
                sent += len(piece)
                end_um = float(piece[-1])
                if sent < len(trajectory) and not self.stop_requested:
                    await session.wait_for(next_chunk_due, what="less than a chunk left to play")
        finally:
            self.feeding = False
            self._fed.set()
        return end_um

    async def halt(self, timeout_s: float) -> None:
        """Stop feeding, and wait (at most ``timeout_s``) for the feed to have sent its last chunk."""
        self.stop_requested = True
        if self.feeding and self._fed is not None:
            try:
                await asyncio.wait_for(self._fed.wait(), timeout_s)
            except TimeoutError:
                pass


def remaining(status: Status) -> int:
    """The samples of the loaded trajectory not yet played (0 without one)."""
    return status.reference.remaining if status.reference is not None else 0


async def wait_settled(session: Session, target_um: float, since_k: float, *, dt: float, tolerance_um: float,
                       settle_s: float, check: Callable[[Status], None] = lambda status: None) -> Rows:
    """Return once the setpoint has reached ``target_um`` and ``y`` has stayed within
    ``tolerance_um`` of it for ``settle_s`` of loop time (the tap's rows after cycle
    ``since_k``): the rows that showed it (``k``, ``yd_um``, ``y_um``, the last ``settle_s``).
    :class:`NotSettledError` after :data:`SETTLE_GIVE_UP_S` more, :class:`MoveError` when the
    daemon leaves ``running`` or does not answer (the session's status cache)."""
    settle_n = max(1, int(round(settle_s / dt)))
    give_up_n = int(round((SETTLE_GIVE_UP_S + settle_s) / dt))
    tap = session.tap
    chunks: list[Rows] = []
    last_k, k_reached = since_k, None
    while True:
        version = tap.changes.version  # before the rows: a batch cannot slip between
        new = tap.since(last_k)
        if len(new):
            last_k = float(new["k"][-1])
            if k_reached is None:
                at = np.flatnonzero(new["yd_um"] == target_um)
                new = new.where(slice(at[0], None)) if len(at) else new.where(slice(0))
                k_reached = float(new["k"][0]) if len(new) else None
        if len(new):
            chunks.append(new.select(("k", "yd_um", "y_um")))
            rows = Rows.concat(chunks)
            i = settle_index(rows["k"], rows["y_um"], target=target_um, tolerance=tolerance_um, settle_n=settle_n)
            if i is not None:
                return rows.where(slice(i + 1 - settle_n, i + 1))
            if rows["k"][-1] - k_reached > give_up_n:
                y = rows["y_um"][-settle_n:]
                raise NotSettledError(
                    f"y did not stay within {tolerance_um:g} um of {target_um} um for {settle_s:g} s in the "
                    f"{SETTLE_GIVE_UP_S + settle_s:g} s after the setpoint got there (the last {settle_s:g} s: "
                    f"y {np.nanmin(y):.4f}..{np.nanmax(y):.4f} um); raise the tolerance, or look at the controller")
        status = session.status
        if status is None:
            raise MoveError(f"no daemon answers at {session.command_addr}: the move to {target_um} um did not settle")
        check(status)
        if status.state != State.RUNNING:
            raise MoveError(f"the daemon went {status.state} before the move to {target_um} um settled "
                            "(a stop from elsewhere?)")
        await tap.changes.wait_async(version, STATUS_CHECK_S)
