"""`stagehil.facility.bluesky`: the stage as an ophyd-async device on the ZeroMQ protocol, for Bluesky
without EPICS (docs/bluesky.md).

    from bluesky import RunEngine
    import bluesky.plans as bp, bluesky.plan_stubs as bps, bluesky.preprocessors as bpp
    from ophyd_async.core import init_devices
    from stagehil.facility.bluesky import StagehilStage, Trajectory

    RE = RunEngine()
    with init_devices():
        stage = StagehilStage("tcp://127.0.0.1:5556", "tcp://127.0.0.1:5555")

    RE(bps.mv(stage, 20.0))  # move, and wait until y has settled within tolerance_um

    @bpp.stage_decorator([stage])
    def fly_triangle():
        yield from bps.prepare(stage, Trajectory("paper-triangle", duration_s=2.0), wait=True)
        yield from bp.fly([stage])  # kickoff, complete, collect: every row of the run

    RE(fly_triangle())

A plain client of the daemon (docs/protocol.md, through :class:`stagehil.wire.client.Client`), the
same as ``stagehil ioc`` but without Channel Access: it never touches the loop.

**Moves** are made as :mod:`stagehil.facility.moves` makes every positioner's (the IOC's too): a
ramp at peak velocity ``velocity_um_s`` and a hold of the target, fed in chunks one ahead of
the loop; ``set()`` finishes when ``|y - target| <= tolerance_um`` has held for ``settle_s``
of loop time. At the end the daemon holds the last setpoint (still ``running``).
``stop()`` stops the feed: the stage holds where the loaded part ends; the daemon's ``stop``,
which would ramp the output to the safe value, is not sent.

**Flying**: ``prepare(Trajectory(...))`` checks a built-in reference or an array of setpoints;
``kickoff()`` subscribes to the telemetry, loads the trajectory and starts it; ``complete()``
finishes when the row of the trajectory's last sample has arrived and every row from the run's
first cycle ``k_start`` to it has (a missing ``k`` is a :class:`TelemetryGapError`, never
skipped); ``collect_pages()`` gives those rows as event pages, every field of the ``tel``
topic, stamped ``t_start + (k - k_start) dt`` (``t_start``: the wall clock at the ``start``
reply).

Every request to the daemon runs in one worker thread (a REQ socket is used by one thread),
with the client's receive timeout, so the RunEngine's event loop never waits on the daemon.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import AsyncGenerator, AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import cached_property, partial
from typing import Any

import numpy as np

try:
    from bluesky.protocols import EventPageCollectable
    from ophyd_async.core import (
        DEFAULT_TIMEOUT,
        KICKED_OFF,
        DeviceConnector,
        DeviceMock,
        FlyableLogic,
        MovableLogic,
        NotConnectedError,
        StandardFlyable,
        StandardMovable,
        StandardReadable,
        StrictEnum,
        TimeoutCalculator,
        WatcherUpdate,
        default_mock_class,
        soft_signal_r_and_setter,
        soft_signal_rw,
    )
    from ophyd_async.core import StandardReadableFormat as Format
except ImportError as exc:  # an optional extra: say which one
    raise ImportError(f"stagehil.facility.bluesky needs ophyd-async and bluesky ({exc}): "
                      "pip install 'stagehil[bluesky]'") from exc

from stagehil.wire import protocol
from stagehil.wire.auth import CurveKeys
from stagehil.wire.client import Client, DaemonTimeout
from stagehil.errors import ParameterError, StagehilError
from stagehil.facility.moves import (READBACK_S, SETTLE_GIVE_UP_S, MoveError, MoveFeed, NotSettledError, TelemetryRing,
                            move_trajectory, wait_settled)

__all__ = ["FlyError", "MoveError", "NotSettledError", "StageFaultError", "StageLimitError", "StageState",
           "StagehilStage", "TelemetryGapError", "Trajectory"]

REQUEST_TIMEOUT_S = 2.0
"""How long one request waits for the daemon's reply (s); then :class:`~stagehil.wire.client.DaemonTimeout`."""
STATUS_POLL_S = 0.2
"""How often the state, fault and controller signals are refreshed from ``status`` (s)."""
READBACK_POLL_S = 0.05
ERROR_RMS_S = 1.0
"""``error_rms_nm`` is the RMS of ``e_um`` over the last second of rows (the IOC's Error:RMS_nm)."""
SUBSCRIBE_TIMEOUT_S = 5.0
"""How long ``kickoff()`` waits for the first telemetry batch of its subscription (s)."""
FLY_STALL_S = 5.0
"""``complete()`` fails when no new row of the run has arrived for this long (wall clock): the
telemetry stopped. A loop slower than its rate (no real-time scheduling on a loaded machine)
plays the trajectory slower than the wall clock, so there is no bound on the whole."""
STATE_WAIT_S = 5.0
"""The longest a ``stop`` (the output's ramp to the safe value) may take to reach ``idle`` (s)."""
RUN_FILE_WAIT_S = 2.0
"""How long ``kickoff()`` waits for the daemon's recorder to name the run's file (s)."""
PAGE_ROWS = 10_000
"""Rows per event page of ``collect_pages()`` (1 s at 10 kHz)."""
INT_FIELDS = frozenset({"k", "fault_code"})
"""Telemetry fields that hold integers (as float64 on the wire): integers in the event pages."""


# -- errors ----------------------------------------------------------------------------------

class StageLimitError(ParameterError):
    """A target or a trajectory outside the device's soft limits (``low_limit_um`` ..
    ``high_limit_um``): nothing was sent to the daemon."""


class StageFaultError(StagehilError, RuntimeError):
    """The daemon is in fault (or went into fault during a move or a fly). ``fault`` and
    ``fault_cause`` are the daemon's (``status.fault``, ``status.fault_cause``)."""

    def __init__(self, message: str, *, fault: str | None = None, fault_cause: str | None = None):
        super().__init__(message)
        self.fault, self.fault_cause = fault, fault_cause


class FlyError(StagehilError, RuntimeError):
    """A fly did not play to its last sample: the run ended early (a ``stop`` from elsewhere),
    or its last row did not come in time."""


class TelemetryGapError(FlyError):
    """Rows of the flown trajectory never arrived (the subscriber fell behind, or the daemon's
    publisher dropped them): ``missing`` is ``[(k, rows), ...]``, each a stretch of cycles."""

    def __init__(self, message: str, *, missing: list[tuple[int, int]]):
        super().__init__(message)
        self.missing = missing


class StageState(StrictEnum):
    """The daemon's state (docs/protocol.md, States), or ``disconnected`` while it does not
    answer: the five of the IOC's ``{P}State`` (``stagehil.facility.moves.STATES``)."""

    IDLE = "idle"
    RUNNING = "running"
    STOPPING = "stopping"
    FAULT = "fault"
    DISCONNECTED = "disconnected"



# -- what to fly -----------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Trajectory:
    """What ``prepare()`` takes: a built-in reference or setpoints, and what happens at its end.

    Parameters
    ----------
    builtin : str, optional
        A REF as on the command line (``"paper-triangle"``, ``"triangle:low=5,high=20,freq=2"``),
        generated by the daemon; ``duration_s`` long (default: the daemon's, 10 s).
    setpoints_um : array, optional
        Setpoints (um), one per loop period from the start: ``dt_s`` must be the loop period
        (``status.loop.dt``; resample on the client). Exactly one of ``builtin`` and ``setpoints_um``.
    hold_at_end : bool
        True (default): at the end the daemon holds the last setpoint (still ``running``), as
        after a move. False: ``complete()`` then sends ``stop`` (the output ramps to the safe
        value) and waits for ``idle``; the run, and the daemon's recording of it, ends.

    The first 0.2 s are blended from where the stage is (the daemon's ramp-in); the collected
    ``yd_um`` is the setpoint the loop used.
    """

    builtin: str | None = None
    duration_s: float | None = None
    setpoints_um: Any = field(default=None, repr=False)
    dt_s: float | None = None
    hold_at_end: bool = True

    def __post_init__(self):
        if (self.builtin is None) == (self.setpoints_um is None):
            raise ParameterError("give exactly one of builtin= (a REF such as 'paper-triangle') and "
                                 "setpoints_um= (with dt_s=)")
        if self.builtin is not None:
            if self.dt_s is not None:
                raise ParameterError("dt_s goes with setpoints_um; a builtin reference is generated on the loop's grid")
            if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
                raise ParameterError(f"duration_s must be > 0, got {self.duration_s!r}")
        else:
            if self.duration_s is not None:
                raise ParameterError("duration_s goes with builtin; the setpoints' duration is their number times dt_s")
            if self.dt_s is None or not (math.isfinite(self.dt_s) and self.dt_s > 0):
                raise ParameterError(f"setpoints_um needs dt_s > 0 (the loop period), got {self.dt_s!r}")
            object.__setattr__(self, "setpoints_um", np.asarray(self.setpoints_um, dtype=np.float64))

    @property
    def name(self) -> str:
        """What the daemon calls it (``status.reference.name``)."""
        return self.builtin if self.builtin is not None else "binary"


@dataclass
class _FlightPlan:
    """A checked trajectory, and the loop period it was checked against (prepare -> fly)."""

    trajectory: Trajectory
    dt_s: float


# -- telemetry -------------------------------------------------------------------------------

class _TelemetryTap:
    """Every ``tel`` batch from its subscription on, kept whole (all fields), for one fly.

    A thread, not a ``zmq.asyncio`` socket in the RunEngine's loop: it drains the SUB socket
    while the event loop is busy elsewhere (a plan's callbacks, other devices), so a fly's
    100 batches a second never pile up behind them to the socket's high-water mark, where they
    would be dropped; and it reuses :meth:`Client.batches` (decoding, gaps) as it is. Its own
    :class:`~stagehil.wire.client.Client`: a ZeroMQ socket is used by one thread.
    """

    def __init__(self, command: str, telemetry: str, curve: CurveKeys | None):
        self.command, self.telemetry, self.curve = command, telemetry, curve
        self.lock = threading.Lock()
        self.chunks: list[np.ndarray] = []  # rows, in arrival order
        self.fields: list[str] | None = None
        self.k_next: int | None = None  # the cycle after the newest row
        self.fault_k: int | None = None  # the first row with a fault_code (a trip, an estop)
        self.error: BaseException | None = None
        self.subscribed = threading.Event()  # a first batch came: the subscription is live
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="stagehil-bluesky-fly", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            with Client(self.command, self.telemetry, timeout_s=REQUEST_TIMEOUT_S, curve=self.curve,
                        telemetry_curve=False if self.curve is None else None) as client:
                for header, rows, _gap in client.batches(idle_s=0.2):
                    if self._stop.is_set():
                        return
                    if header is None:
                        continue
                    with self.lock:
                        if self.fields is None:
                            self.fields = list(header["fields"])
                        elif list(header["fields"]) != self.fields:
                            raise FlyError(f"the telemetry fields changed during the fly ({self.fields} -> "
                                           f"{header['fields']}): the controller was switched; fly again")
                        # The gap is seen again in k at the end (_check_rows); rows are copied:
                        # the frame's buffer is not ours to keep.
                        block = np.array(rows, dtype=np.float64, copy=True)
                        self.chunks.append(block)
                        self.k_next = int(header["k0"]) + int(header["n"])
                        if self.fault_k is None and "fault_code" in self.fields and len(block):
                            tripped = np.flatnonzero(block[:, self.fields.index("fault_code")] != 0)
                            if len(tripped):
                                self.fault_k = int(block[tripped[0], self.fields.index("k")])
                    self.subscribed.set()
        except BaseException as exc:  # noqa: BLE001 - handed to the fly, which raises it
            self.error = exc
            self.subscribed.set()

    def close(self) -> None:
        """End the subscription without waiting: the thread sees it within 0.2 s, closes its
        socket and ends (the event loop must not wait on it)."""
        self._stop.set()

    def rows(self) -> np.ndarray:
        with self.lock:
            chunks, width = list(self.chunks), len(self.fields or ())
        return np.vstack(chunks) if chunks else np.empty((0, width))


def _check_rows(k: np.ndarray, k_first: int, k_last: int) -> None:
    """Raise :class:`TelemetryGapError` unless ``k`` is exactly ``k_first .. k_last``, each once, in order."""
    expected = np.arange(k_first, k_last + 1)
    if k.size == expected.size and np.array_equal(k, expected):
        return
    have = np.unique(k[(k >= k_first) & (k <= k_last)]).astype(np.int64)
    edges = np.concatenate([[k_first - 1], have, [k_last + 1]])
    missing = [(int(a + 1), int(b - a - 1)) for a, b in zip(edges[:-1], edges[1:]) if b - a > 1]
    rows = sum(n for _, n in missing)
    shown = ", ".join(f"{k0}..{k0 + n - 1}" for k0, n in missing[:5]) + (" ..." if len(missing) > 5 else "")
    raise TelemetryGapError(
        f"{rows} rows of cycles {k_first}..{k_last} never arrived (k {shown}): the subscriber fell behind or the "
        "daemon's publisher dropped them (status.telemetry.dropped). The fly's data is incomplete; fly again, with "
        "fewer subscribers or a less loaded machine", missing=missing)


@dataclass
class _Flight:
    """One kicked-off trajectory: its tap and the rows that belong to it."""

    tap: _TelemetryTap
    k_start: int
    samples: int
    dt_s: float
    t_start: float  # wall clock (s since the epoch) at the start reply: the row stamps' origin
    fields: list[str] = field(default_factory=list)
    playing: bool = True  # kicked off, not yet finished: stop() must end the daemon's run
    collected_to_k: int = -1  # the last cycle collect_pages() gave out

    @property
    def k_end(self) -> int:
        """The cycle of the trajectory's last sample."""
        return self.k_start + self.samples - 1

    def run_rows(self) -> np.ndarray:
        """The rows received so far that belong to the trajectory (``k_start .. k_end``)."""
        rows = self.tap.rows()
        if not self.fields and self.tap.fields:
            self.fields = list(self.tap.fields)
        if not len(rows):
            return rows
        k = rows[:, self.fields.index("k")]
        return rows[(k >= self.k_start) & (k <= self.k_end)]


# -- the logic that StandardMovable and StandardFlyable drive ---------------------------------

@dataclass
class StagehilLogic(MovableLogic[float], FlyableLogic[Trajectory, _FlightPlan]):
    """How :class:`StagehilStage` moves, flies and stops: each hook is the device's."""

    device: StagehilStage = field(repr=False, default=None)  # type: ignore[assignment]

    async def ensure_stopped(self) -> None:
        await self.device._ensure_stopped()

    async def check_move(self, new_position: float) -> None:
        await self.device._check_move(new_position)

    async def calculate_timeout(self, old_position: float, new_position: float) -> float | None:
        return await self.device._move_timeout_s(old_position, new_position)

    async def get_units_precision(self) -> tuple[str | None, int | None]:
        return "um", 4

    async def move(self, new_position: float, timeout: TimeoutCalculator) -> None:
        await self.device._move(new_position, timeout)

    async def prepare_to_fly(self, name: str, value: Trajectory | str, previous_ctx: _FlightPlan | None
                             ) -> AsyncGenerator[_FlightPlan | WatcherUpdate, None]:
        yield await self.device._plan_flight(value)

    async def fly(self, ctx: _FlightPlan) -> AsyncGenerator[Any, None]:
        async for update in self.device._fly_run(ctx):
            yield update


class _StagehilMock(DeviceMock["StagehilStage"]):
    """``connect(mock=True)``: no daemon; ``set()`` arrives at once, flying is refused."""


class _StagehilConnector(DeviceConnector):
    """Connects the soft signals, then the daemon (real) or nothing (mock)."""

    async def connect_mock(self, device: StagehilStage, mock: DeviceMock) -> None:
        await super().connect_mock(device, mock)
        await device._disconnect()
        device._connect_mock()

    async def connect_real(self, device: StagehilStage, timeout: float, force_reconnect: bool) -> None:
        await super().connect_real(device, timeout, force_reconnect)
        await device._disconnect()
        await device._connect_daemon(timeout)


# -- the device ------------------------------------------------------------------------------

@default_mock_class(_StagehilMock)
class StagehilStage(StandardReadable, StandardMovable[float], StandardFlyable[Trajectory, _FlightPlan],
                    EventPageCollectable):
    """A stagehil daemon's stage: Movable (``set``, ``stop``, ``locate``), Flyable (``prepare``,
    ``kickoff``, ``complete``) and EventPageCollectable (``describe_collect``, ``collect_pages``).

    Parameters
    ----------
    command, telemetry : str
        The daemon's command and telemetry endpoints (``[command] bind``, ``[telemetry] pub``
        of its config; defaults those of :mod:`stagehil.wire.protocol`).
    name : str
        The device's name (``init_devices()`` gives the variable's).
    curve : CurveKeys, optional
        This client's keys and the daemon's public key, for a daemon with CURVE.
    velocity_um_s, tolerance_um, settle_s : float
        Initial values of the configuration signals: a move's peak velocity (um/s); it is done
        when ``|y - target| <= tolerance_um`` has held for ``settle_s`` (s of loop time).
    margin_um : float
        The soft limits are the daemon's ``[safety] y_min_um .. y_max_um`` (``status.limits``),
        moved inwards by this (the IOC's default too).
    limits_um : (float, float), optional
        Narrower soft limits of your own (intersected with those).
    request_timeout_s : float
        How long one request waits for the daemon's reply.
    stream_name : str, optional
        The event stream of the collected rows (default ``"<name>_telemetry"``).

    Readings: ``<name>`` (the readback, um, hinted), ``-setpoint_um``, ``-state``, ``-controller``,
    ``-fault``, ``-error_rms_nm``. Configuration: ``-velocity_um_s``, ``-tolerance_um``,
    ``-settle_s``, ``-low_limit_um``, ``-high_limit_um``, ``-dt_s`` (the loop period),
    ``-run_file`` (the daemon's recording of the last flown run, if it records).
    """

    def __init__(
        self,
        command: str = protocol.COMMAND_ENDPOINT,
        telemetry: str = protocol.TELEMETRY_ENDPOINT,
        *,
        name: str = "",
        curve: CurveKeys | None = None,
        velocity_um_s: float = 100.0,
        tolerance_um: float = 0.1,
        settle_s: float = 0.02,
        margin_um: float = 1.0,
        limits_um: tuple[float, float] | None = None,
        request_timeout_s: float = REQUEST_TIMEOUT_S,
        stream_name: str | None = None,
    ):
        for what, value in (("velocity_um_s", velocity_um_s), ("tolerance_um", tolerance_um),
                            ("settle_s", settle_s), ("request_timeout_s", request_timeout_s)):
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"{what} must be > 0, got {value!r}")
        if not (math.isfinite(margin_um) and margin_um >= 0):
            raise ParameterError(f"margin_um must be >= 0, got {margin_um!r}")
        if limits_um is not None and not (len(limits_um) == 2 and limits_um[0] < limits_um[1]):
            raise ParameterError(f"limits_um must be (low, high) with low < high, got {limits_um!r}")
        self._command, self._telemetry, self._curve = command, telemetry, curve
        self._margin_um, self._own_limits = float(margin_um), limits_um
        self._request_timeout_s = float(request_timeout_s)
        self._stream_name = stream_name
        with self.add_children_as_readables(Format.HINTED_SIGNAL):
            self.y_um, self._set_y_um = soft_signal_r_and_setter(float, math.nan, units="um", precision=4)
        with self.add_children_as_readables():
            self.setpoint_um, self._set_setpoint_um = soft_signal_r_and_setter(float, math.nan, units="um",
                                                                               precision=4)
            self.state, self._set_state = soft_signal_r_and_setter(StageState, StageState.DISCONNECTED)
            self.controller, self._set_controller = soft_signal_r_and_setter(str, "")
            self.fault, self._set_fault = soft_signal_r_and_setter(str, "")
            self.error_rms_nm, self._set_error_rms_nm = soft_signal_r_and_setter(float, math.nan, units="nm",
                                                                                 precision=2)
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.velocity_um_s = soft_signal_rw(float, float(velocity_um_s), units="um/s", precision=1)
            self.tolerance_um = soft_signal_rw(float, float(tolerance_um), units="um", precision=4)
            self.settle_s = soft_signal_rw(float, float(settle_s), units="s", precision=4)
            self.low_limit_um, self._set_low_limit_um = soft_signal_r_and_setter(float, math.nan, units="um",
                                                                                 precision=4)
            self.high_limit_um, self._set_high_limit_um = soft_signal_r_and_setter(float, math.nan, units="um",
                                                                                   precision=4)
            self.dt_s, self._set_dt_s = soft_signal_r_and_setter(float, math.nan, units="s")
            self.run_file, self._set_run_file = soft_signal_r_and_setter(str, "")
        # The daemon link (set by connect): the command client, its one thread, the ring.
        self._client: Client | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._ring: TelemetryRing | None = None
        self._tasks: list[asyncio.Task] = []
        self._mock_mode = False
        self._status: dict | None = None
        self._status_seq = 0  # numbered in the worker thread: an older reply never overwrites a newer one
        self._status_applied = -1
        self._limits: tuple[float, float] = (-math.inf, math.inf)
        self._dt: float | None = None
        self._limits_meta: dict = {}
        self._moves = MoveFeed()  # what this device last loaded for a move, and the feeding of one
        self._move_lock = asyncio.Lock()
        self._flight: _Flight | None = None
        super().__init__(name=name, connector=_StagehilConnector())

    @cached_property
    def logic(self) -> StagehilLogic:
        return StagehilLogic(setpoint=self.setpoint_um, readback=self.y_um, device=self)  # type: ignore[arg-type]

    # -- connecting --------------------------------------------------------------------------

    def _connect_mock(self) -> None:
        self._mock_mode = True
        lo, hi = self._own_limits or (-math.inf, math.inf)
        self._limits = (float(lo), float(hi))
        self._set_low_limit_um(self._limits[0])
        self._set_high_limit_um(self._limits[1])
        self._set_state(StageState.IDLE)
        self._set_y_um(0.0)

    async def _connect_daemon(self, timeout: float) -> None:
        self._mock_mode = False
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=f"stagehil-bluesky-{self.name or 'stage'}")
        self._client = Client(self._command, self._telemetry, timeout_s=self._request_timeout_s, curve=self._curve)
        try:
            status = await self._refresh_status()
        except DaemonTimeout as exc:
            await self._disconnect()
            raise NotConnectedError(f"{self.name}: no stagehil daemon answers at {self._command} ({exc}); start one "
                                    "(`stagehil run --config ...`) or give its [command] bind") from None
        self._dt = float(status["loop"]["dt"])
        self._set_dt_s(self._dt)
        limits = status["limits"]
        lo, hi = limits["y_min_um"] + self._margin_um, limits["y_max_um"] - self._margin_um
        if self._own_limits is not None:
            lo, hi = max(lo, float(self._own_limits[0])), min(hi, float(self._own_limits[1]))
        if not lo < hi:
            await self._disconnect()
            raise NotConnectedError(f"{self.name}: no travel is left inside the soft limits: the daemon's [safety] "
                                    f"{limits['y_min_um']}..{limits['y_max_um']} um, margin_um={self._margin_um}, "
                                    f"limits_um={self._own_limits}; give a smaller margin or wider limits_um")
        self._limits, self._limits_meta = (lo, hi), limits
        self._set_low_limit_um(lo)
        self._set_high_limit_um(hi)
        self._ring = TelemetryRing(self._command, self._telemetry, self._curve)
        self._ring.start()
        deadline = time.monotonic() + timeout
        while not len(self._ring.rows(last_s=READBACK_S)):
            if time.monotonic() > deadline:
                await self._disconnect()
                raise NotConnectedError(f"{self.name}: the daemon at {self._command} answers, but no telemetry came "
                                        f"from {self._telemetry} within {timeout:g} s; check its [telemetry] pub")
            await asyncio.sleep(0.02)
        self._update_readback()
        self._tasks = [asyncio.create_task(self._poll_status()), asyncio.create_task(self._poll_readback())]

    async def _disconnect(self) -> None:
        for task in self._tasks:
            task.cancel()
        self._tasks = []
        if self._ring is not None:
            ring, self._ring = self._ring, None
            await asyncio.get_running_loop().run_in_executor(None, ring.close)
        if self._flight is not None:
            self._flight.tap.close()
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        if self._client is not None:
            client, self._client = self._client, None
            client.close()

    async def close(self) -> None:
        """Let go of the daemon: the threads and sockets end, the stage stays as it is (a move
        or a fly in progress goes on in the daemon). ``connect()`` again to use it."""
        await self._disconnect()
        self._set_state(StageState.DISCONNECTED)

    # -- requests, off the event loop ----------------------------------------------------------

    async def _in_thread(self, fn: Callable[[], Any], *, requests: int = 1) -> Any:
        """``fn()`` in the worker thread that owns the command socket. The client's receive
        timeout bounds each of its ``requests``; a second bound here, should the thread be stuck
        (cancelling the wait cannot stop the thread: its late reply is dropped)."""
        if self._client is None or self._pool is None:
            raise NotConnectedError(f"{self.name}: not connected to a daemon: connect() first (mock=True has none)")
        future = asyncio.get_running_loop().run_in_executor(self._pool, fn)
        try:
            return await asyncio.wait_for(future, self._request_timeout_s * (requests + 1) + 1.0)
        except asyncio.TimeoutError:
            raise DaemonTimeout(f"{self.name}: the request to {self._command} did not come back",
                                endpoint=self._command, timeout_s=self._request_timeout_s) from None

    async def _call(self, method: str, *args, **kwargs) -> Any:
        """``Client.method(*args, **kwargs)`` in the worker thread."""
        client = self._client
        return await self._in_thread(lambda: getattr(client, method)(*args, **kwargs))

    async def _refresh_status(self) -> dict:
        """A fresh ``status`` (shown in the signals); raises ``DaemonTimeout``."""
        client = self._client

        def ask() -> tuple[int, dict]:
            status = client.status()
            self._status_seq += 1
            return self._status_seq, status

        seq, status = await self._in_thread(ask)
        if seq > self._status_applied:
            self._status_applied, self._status = seq, status
            self._show_status(status)
        return status

    def _show_status(self, status: dict | None) -> None:
        if status is None:
            self._set_state(StageState.DISCONNECTED)
            return
        self._set_state(StageState(status["state"]))
        self._set_fault(status.get("fault") or "")
        self._set_controller((status.get("controller") or {}).get("name", ""))

    async def _poll_status(self) -> None:
        while True:
            try:
                await self._refresh_status()
            except DaemonTimeout:
                self._status = None
                self._show_status(None)
            except Exception as exc:  # noqa: BLE001 - the poll must go on; say what happened
                self.log.warning("status poll failed: %s", exc)
            await asyncio.sleep(STATUS_POLL_S if self._status is not None else 1.0)

    def _update_readback(self, *, error_rms: bool = True) -> None:
        ring = self._ring
        if ring is None:
            return
        rows = ring.rows(last_s=READBACK_S)
        if len(rows):
            y = rows[:, 2]
            y = y[np.isfinite(y)]
            if len(y):
                self._set_y_um(float(np.mean(y)))
        if not error_rms:
            return
        e = ring.rows(last_s=ERROR_RMS_S)[:, 3]
        e = e[np.isfinite(e)]
        if len(e):
            self._set_error_rms_nm(float(np.sqrt(np.mean(e ** 2)) * 1000.0))

    async def _poll_readback(self) -> None:
        polls = 0
        while True:
            await asyncio.sleep(READBACK_POLL_S)
            polls += 1
            self._update_readback(error_rms=polls % 4 == 0)

    async def _wait_state(self, wanted: str, timeout_s: float = STATE_WAIT_S) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            status = await self._refresh_status()
            if status["state"] == wanted:
                return status
            if status["state"] == "fault" and wanted != "fault":
                raise self._fault_error(status, f"waiting for {wanted}")
            if time.monotonic() > deadline:
                raise MoveError(f"{self.name}: the daemon is {status['state']} after {timeout_s:g} s, not {wanted}")
            await asyncio.sleep(0.02)

    def _fault_error(self, status: dict, what: str) -> StageFaultError:
        """The error for the daemon found in fault; ``what`` says what that stopped."""
        return StageFaultError(f"{self.name}: {what}: the daemon is in fault ({status.get('fault')}); see what "
                               "tripped it, then clear it with Client.reset_fault() or `stagehil client reset-fault`",
                               fault=status.get("fault"), fault_cause=status.get("fault_cause"))

    # -- moves -----------------------------------------------------------------------------------

    async def _check_move(self, target: float) -> None:
        lo, hi = self._limits
        if not (isinstance(target, (int, float, np.floating, np.integer)) and math.isfinite(target)):
            raise StageLimitError(f"{self.name}: the target must be a finite number of um, got {target!r}")
        if not lo <= target <= hi:
            raise StageLimitError(
                f"{self.name}: {target} um is outside the soft limits {lo:g}..{hi:g} um (the daemon's [safety] "
                f"y_min_um..y_max_um, {self._margin_um:g} um inside{', and limits_um' if self._own_limits else ''}); "
                "nothing was sent: choose a target inside them")
        if self._mock_mode:
            return
        status = await self._refresh_status()
        if status["state"] == "fault":
            raise self._fault_error(status, f"the move to {target} um was refused, nothing was sent")

    async def _move_timeout_s(self, old_um: float, new_um: float) -> float:
        """The bound of a ``set()`` without a timeout of its own: the ramp, the settle time and
        the settle check's give-up, plus ophyd-async's default timeout for everything else."""
        velocity, settle = await self.velocity_um_s.get_value(), await self.settle_s.get_value()
        distance = abs(new_um - old_um) if math.isfinite(old_um) else abs(self._limits[1] - self._limits[0])
        if not math.isfinite(distance):
            distance = 0.0
        return 2.0 * distance / velocity + settle + SETTLE_GIVE_UP_S + DEFAULT_TIMEOUT

    async def _move(self, target: float, timeout: TimeoutCalculator) -> None:
        velocity, settle = await self.velocity_um_s.get_value(), await self.settle_s.get_value()
        tolerance = await self.tolerance_um.get_value()
        for what, value in (("velocity_um_s", velocity), ("tolerance_um", tolerance), ("settle_s", settle)):
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"{self.name}-{what} must be > 0, got {value!r}: set it again")
        self._set_setpoint_um(float(target))
        if self._mock_mode:
            self._set_y_um(float(target))
            return
        limit_s = timeout()
        try:
            async with asyncio.timeout(limit_s):
                async with self._move_lock:
                    end_um, since_k = await self._feed_move(float(target), velocity, settle)
                await self._settle(end_um, since_k, tolerance_um=tolerance, settle_s=settle)
                # The readback from the rows that settled, before the status completes: a plan
                # reads the device right after a set (list_scan's trigger_and_read), sooner
                # than the next readback poll.
                self._update_readback(error_rms=False)
        except TimeoutError as exc:
            if isinstance(exc, StagehilError):
                raise
            raise NotSettledError(f"{self.name}: the move to {target} um did not settle within {limit_s:g} s "
                                  "(the set()'s timeout)") from None

    async def _feed_move(self, target: float, velocity_um_s: float, settle_s: float) -> tuple[float, float]:
        """Send the move in chunks (:class:`stagehil.facility.moves.MoveFeed`), one ahead of the loop;
        returns where it ends (``target``, or where a ``stop()`` left it) and the newest cycle
        before it was sent."""
        dt = self._dt
        status = await self._refresh_status()
        if status["state"] == "stopping":
            status = await self._wait_state("idle")
        if status["state"] == "fault":
            raise self._fault_error(status, f"the move to {target} um was not sent")
        if self._flight is not None and self._flight.playing:
            raise MoveError(f"{self.name}: a fly is playing; wait for complete(), or stop() it, before a move")
        last = self._ring.rows(last_s=READBACK_S)
        if not len(last):
            raise MoveError(f"{self.name}: no telemetry from {self._telemetry} lately: the position is not known")
        try:
            start_um = self._moves.start_um(status, last)
            trajectory = move_trajectory(start_um, target, velocity_um_s=velocity_um_s, settle_s=settle_s, dt=dt)
            end_um = await self._moves.feed(trajectory, dt, idle=status["state"] == "idle", client=self._client,
                                            in_thread=partial(self._in_thread, requests=2),
                                            refresh_status=self._refresh_status,
                                            check=partial(self._check_running, f"the move to {target} um"))
        except MoveError as exc:
            if isinstance(exc, StagehilError) and str(exc).startswith(self.name):
                raise
            raise MoveError(f"{self.name}: {exc}") from None
        return end_um, float(last[-1, 0])

    def _check_running(self, what: str, status: dict) -> None:
        if status["state"] == "fault":
            raise self._fault_error(status, f"{what} failed")

    async def _settle(self, target: float, since_k: float, *, tolerance_um: float, settle_s: float) -> None:
        """Wait until the setpoint has reached ``target`` and ``y`` has stayed within
        ``tolerance_um`` of it for ``settle_s`` of loop time (:func:`stagehil.facility.moves.wait_settled`)."""
        try:
            await wait_settled(self._ring, target, since_k, dt=self._dt, tolerance_um=tolerance_um, settle_s=settle_s,
                               refresh_status=self._refresh_status,
                               check=partial(self._check_running, f"the move to {target} um"))
        except NotSettledError as exc:
            raise NotSettledError(f"{self.name}: {exc}") from None
        except MoveError as exc:
            raise MoveError(f"{self.name}: {exc}") from None

    async def _ensure_stopped(self) -> None:
        """What ``stop()`` (and ``unstage()``) does to the hardware: a playing fly ends (the
        daemon's ``stop``); a move is fed no further and the stage holds where the loaded part
        ends; a stage that is holding stays as it is (bluesky calls stop() at every run's end)."""
        if self._client is None:
            return
        flight = self._flight
        if flight is not None and flight.playing:
            flight.playing = False
            status = await self._refresh_status()
            if status["state"] in ("running", "stopping"):
                await self._call("stop")
                await self._wait_state("idle")
            return
        if self._moves.feeding:
            self._moves.stop_requested = True
            deadline = time.monotonic() + STATE_WAIT_S
            while self._moves.feeding and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            # What was sent plays out (at most two chunks) and is held.
            while time.monotonic() < deadline:
                status = await self._refresh_status()
                if status["state"] != "running" or (status.get("reference") or {}).get("remaining", 0) == 0:
                    break
                await asyncio.sleep(0.02)

    # -- flying ----------------------------------------------------------------------------------

    async def _plan_flight(self, value: Trajectory | str) -> _FlightPlan:
        """``prepare()``: check what is to be flown against the daemon; nothing is sent."""
        if isinstance(value, str):
            value = Trajectory(builtin=value)
        if not isinstance(value, Trajectory):
            raise ParameterError(f"{self.name}: prepare() takes a Trajectory (or a builtin REF such as "
                                 f"'paper-triangle'), got {type(value).__name__}")
        if self._mock_mode:
            raise NotConnectedError(f"{self.name}: connected with mock=True: there is no daemon to fly")
        status = await self._refresh_status()
        if status["state"] == "fault":
            raise self._fault_error(status, "prepare() was refused")
        if value.builtin is not None:
            protocol.check_builtin(value.builtin)
        else:
            lo, hi = self._limits
            try:
                protocol.check_trajectory(value.setpoints_um, value.dt_s, y_min_um=lo, y_max_um=hi,
                                          max_samples=int(status["limits"]["max_samples"]), loop_dt_s=self._dt)
            except protocol.ProtocolError as exc:
                if exc.code != "outside_limits":
                    raise
                arr = value.setpoints_um
                i = int(np.flatnonzero((arr < lo) | (arr > hi))[0])
                raise StageLimitError(f"{self.name}: setpoint {i} (t = {i * value.dt_s:g} s) is {arr[i]:g} um, outside "
                                      f"the soft limits {lo:g}..{hi:g} um; scale or clip the trajectory") from None
        return _FlightPlan(value, self._dt)

    async def _fly_run(self, plan: _FlightPlan) -> AsyncGenerator[Any, None]:
        """``kickoff()`` up to the KICKED_OFF, then ``complete()``."""
        trajectory = plan.trajectory
        async with self._move_lock:
            status = await self._refresh_status()
            if status["state"] == "fault":
                raise self._fault_error(status, "kickoff() was refused, nothing was sent")
            if status["state"] == "running":
                reference = status.get("reference") or {}
                if reference.get("remaining", 0) > 0 and not self._moves.ours(status):
                    raise MoveError(f"{self.name}: the daemon is playing a trajectory this device did not load "
                                    f"({reference.get('name')}, {reference.get('remaining')} samples left): wait for "
                                    "its end, or stop it")
                await self._call("stop")  # held after a move or a fly: a new run begins from idle
            if status["state"] in ("running", "stopping"):
                await self._wait_state("idle")
            if self._flight is not None:
                self._flight.tap.close()
            # Subscribe BEFORE start, and wait for a first batch: the subscription is live, so
            # no row of the run can be published before it.
            tap = _TelemetryTap(self._command, self._telemetry, self._curve)
            try:
                ok = await asyncio.get_running_loop().run_in_executor(None, tap.subscribed.wait, SUBSCRIBE_TIMEOUT_S)
                if tap.error is not None:
                    raise tap.error
                if not ok:
                    raise FlyError(f"{self.name}: no telemetry from {self._telemetry} within {SUBSCRIBE_TIMEOUT_S:g} s "
                                   "of subscribing; nothing was started")
                k_start, samples, t_start = await self._in_thread(partial(self._load_and_start, trajectory, plan.dt_s),
                                                                  requests=self._load_requests(trajectory))
            except BaseException:
                tap.close()
                raise
            self._flight = _Flight(tap=tap, k_start=k_start, samples=samples, dt_s=plan.dt_s, t_start=t_start)
        duration_s = samples * plan.dt_s
        await self._show_run_file()
        yield KICKED_OFF

        flight = self._flight
        t0 = time.monotonic()
        progress_k, progress_t = -1, t0
        try:
            polls = 0
            while True:
                await asyncio.sleep(0.05)
                polls += 1
                if tap.error is not None:
                    raise tap.error
                k_next = tap.k_next or k_start
                if k_next != progress_k:
                    progress_k, progress_t = k_next, time.monotonic()
                if tap.fault_k is not None and k_start <= tap.fault_k <= flight.k_end:
                    status = await self._refresh_status()
                    raise self._fault_error(status, f"the fly of {trajectory.name} tripped at cycle {tap.fault_k}")
                if k_next > flight.k_end:
                    break
                if polls % 4 == 0:
                    status = await self._refresh_status()
                    if status["state"] == "fault":
                        raise self._fault_error(status, f"the fly of {trajectory.name} failed")
                    if status["state"] != "running":
                        raise FlyError(f"{self.name}: the daemon went {status['state']} at cycle ~{k_next}, before the "
                                       f"trajectory's last sample (cycle {flight.k_end}): a stop from elsewhere?")
                if time.monotonic() - progress_t > FLY_STALL_S:
                    raise FlyError(f"{self.name}: no telemetry from {self._telemetry} for {FLY_STALL_S:g} s during the "
                                   f"fly (rows up to cycle {k_next - 1}, the last sample's is {flight.k_end})")
                played_s = min(duration_s, max(0.0, (k_next - k_start) * plan.dt_s))
                yield WatcherUpdate(current=played_s, initial=0.0, target=duration_s, name=self.name, unit="s",
                                    precision=2, fraction=played_s / duration_s if duration_s else 1.0,
                                    time_elapsed=time.monotonic() - t0)
            rows = flight.run_rows()
            _check_rows(rows[:, flight.fields.index("k")].astype(np.int64), flight.k_start, flight.k_end)
            flight.playing = False
            if not trajectory.hold_at_end:
                await self._call("stop")
                await self._wait_state("idle")
        finally:
            tap.close()

    def _chunk_samples(self) -> int:
        """Setpoints per ``load_reference`` request: half the daemon's request size limit."""
        return max(1, int(self._limits_meta.get("max_bytes", protocol.DEFAULT_MAX_BYTES)) // 16)

    def _load_requests(self, trajectory: Trajectory) -> int:
        if trajectory.builtin is not None:
            return 2
        return 1 + math.ceil(trajectory.setpoints_um.size / self._chunk_samples())

    async def _show_run_file(self) -> None:
        """``run_file``: the daemon's recording of the run just started. The daemon names it at
        its next drain of the loop's rows, a few ms after the ``start`` reply; without
        ``[recorder]`` (or with a recorder that is down) there is none."""
        deadline = time.monotonic() + RUN_FILE_WAIT_S
        while True:
            recorder = (await self._refresh_status()).get("recorder")
            if not recorder or recorder.get("file") or not recorder.get("alive") or time.monotonic() > deadline:
                self._set_run_file((recorder or {}).get("file") or "")
                return
            await asyncio.sleep(0.01)

    def _load_and_start(self, trajectory: Trajectory, dt_s: float) -> tuple[int, int, float]:
        """In the worker thread: load the trajectory (in chunks under the daemon's size limit),
        start it; returns ``(k_start, samples, wall clock at the start reply)``."""
        client = self._client
        if trajectory.builtin is not None:
            result = client.load_builtin(trajectory.builtin, duration_s=trajectory.duration_s)
        else:
            arr = trajectory.setpoints_um
            chunk = self._chunk_samples()
            result = client.load_setpoints(arr[:chunk], dt_s)
            for i in range(chunk, arr.size, chunk):
                result = client.load_setpoints(arr[i:i + chunk], dt_s, append=True)
        samples = int(result["reference"]["samples"])
        self._moves.forget()  # not a move's: a move after it starts from the hold
        started = client.start()
        return int(started["k_start"]), samples, time.time()

    # -- collecting ------------------------------------------------------------------------------

    @property
    def _stream(self) -> str:
        return self._stream_name or f"{self.name}_telemetry"

    def _field_keys(self, fields: list[str]) -> dict[str, dict]:
        units = _field_units(fields, (self._status or {}).get("controller", {}).get("name"))
        keys = {}
        for f in fields:
            integer = f in INT_FIELDS
            key: dict[str, Any] = {"source": f"stagehil:{self._telemetry}/tel/{f}", "dtype": "integer" if integer
                                   else "number", "shape": [], "dtype_numpy": "<i8" if integer else "<f8"}
            if units.get(f):
                key["units"] = units[f]
            keys[f"{self.name}-{f}"] = key
        return keys

    async def describe_collect(self) -> dict[str, dict[str, dict]]:
        """``{stream: {"<name>-<field>": DataKey}}``: one stream (``stream_name``) of every field
        of the ``tel`` rows, in their order (``k`` and ``fault_code`` integers)."""
        flight = self._flight
        if flight is not None:
            flight.run_rows()  # the fields, once a batch came
        fields = (flight.fields if flight is not None and flight.fields else
                  list(((self._status or {}).get("telemetry") or {}).get("fields") or []))
        if not fields:
            raise FlyError(f"{self.name}: no telemetry fields known yet: connect() and fly first")
        return {self._stream: self._field_keys(fields)}

    async def collect_pages(self) -> AsyncIterator[dict]:
        """The rows of the flown trajectory not yet collected, as partial event pages of at most
        :data:`PAGE_ROWS` rows: ``data`` and ``timestamps`` per ``<name>-<field>``, ``time``.
        While it still plays (``collect_while_completing``) the rows so far; a gap raises
        :class:`TelemetryGapError`."""
        flight = self._flight
        if flight is None:
            return
        rows = flight.run_rows()
        if not len(rows):
            return
        ik = flight.fields.index("k")
        rows = rows[rows[:, ik] > flight.collected_to_k]
        if not len(rows):
            return
        k = rows[:, ik].astype(np.int64)
        _check_rows(k, max(flight.k_start, flight.collected_to_k + 1), int(k[-1]))
        stamps = flight.t_start + (k - flight.k_start) * flight.dt_s
        names = [f"{self.name}-{f}" for f in flight.fields]
        for i0 in range(0, len(rows), PAGE_ROWS):
            block, t = rows[i0:i0 + PAGE_ROWS], stamps[i0:i0 + PAGE_ROWS].tolist()
            data = {name: (block[:, j].astype(np.int64) if f in INT_FIELDS else block[:, j]).tolist()
                    for j, (name, f) in enumerate(zip(names, flight.fields))}
            flight.collected_to_k = int(block[-1, ik])
            yield {"data": data, "timestamps": {name: t for name in names}, "time": t}


def _field_units(fields: list[str], controller: str | None) -> dict[str, str]:
    """The unit of each telemetry field: as the loop and the controller declare them
    (``stagehil.runtime.cycle.row_signals``), else as the name says (``stagehil.config.unit_of``)."""
    from stagehil.config import unit_of
    from stagehil.runtime.cycle import row_signals
    from stagehil.control import controller_class

    declared: dict = {}
    try:
        declared = row_signals(controller_class(str(controller)))
    except ParameterError:  # a controller this stagehil does not have: the base fields still are
        from stagehil.runtime.cycle import BASE_SIGNALS

        declared = {s.name: s for s in BASE_SIGNALS}
    units = {}
    for f in fields:
        unit = declared[f].unit if f in declared else unit_of(f)
        units[f] = "" if unit in ("1", "?") else unit
    return units
