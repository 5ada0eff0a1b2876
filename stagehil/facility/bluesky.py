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

A plain client of the daemon (docs/protocol.md), the same as ``stagehil ioc`` but without
Channel Access: it never touches the loop. As ophyd-async devices are, it is declarative: its
signals, and a connector (:class:`_StagehilConnector`) that connects a
:class:`~stagehil.facility.session.Session` (the command and e-stop threads, the status cache,
the telemetry tap) and keeps the signals in step with it; what a move, a fly and a stop do is
the logic's (:class:`StagehilLogic`, the ``MovableLogic`` and ``FlyableLogic`` that
``StandardMovable`` and ``StandardFlyable`` drive).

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

Every request to the daemon runs in the session's command thread (a REQ socket is used by one
thread), with the client's receive timeout, so the RunEngine's event loop never waits on the
daemon.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncGenerator, AsyncIterator, Callable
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
        SignalR,
        SignalRW,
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

from stagehil.errors import ParameterError, StagehilError
from stagehil.facility.moves import (ERROR_RMS_S, READBACK_S, SETTLE_GIVE_UP_S, MoveError, MoveFeed, NotSettledError,
                                     error_rms_nm, move_trajectory, readback_um, remaining, wait_settled)
from stagehil.facility.session import Session, StateTimeout, Subscription
from stagehil.wire import commands, errors, telemetry
from stagehil.wire.auth import CurveKeys
from stagehil.wire.client import Client, DaemonTimeout
from stagehil.wire.replies import Status
from stagehil.wire.states import State
from stagehil.wire.telemetry import INTEGER_FIELDS, Rows

__all__ = ["FlyError", "MoveError", "NotSettledError", "StageFaultError", "StageLimitError", "StageState",
           "StagehilLogic", "StagehilStage", "TelemetryGapError", "Trajectory"]

REQUEST_TIMEOUT_S = 2.0
"""How long one request waits for the daemon's reply (s); then :class:`~stagehil.wire.client.DaemonTimeout`."""
STATUS_POLL_S = 0.2
"""How often the state, fault and controller signals are refreshed from ``status`` (s)."""
READBACK_POLL_S = 0.05
"""How often the readback is refreshed from the telemetry (s); ``error_rms_nm`` every fourth time."""
SUBSCRIBE_TIMEOUT_S = 5.0
"""How long ``kickoff()`` waits for a telemetry batch after it subscribed (s)."""
FLY_STALL_S = 5.0
"""``complete()`` fails when no new row of the run has arrived for this long (wall clock): the
telemetry stopped. A loop slower than its rate (no real-time scheduling on a loaded machine)
plays the trajectory slower than the wall clock, so there is no bound on the whole."""
FLY_PROGRESS_S = 0.05
"""``complete()`` reports its progress at least this often (s), and at every batch."""
STATE_WAIT_S = 5.0
"""The longest a ``stop`` (the output's ramp to the safe value) may take to reach ``idle`` (s)."""
RUN_FILE_WAIT_S = 2.0
"""How long ``kickoff()`` waits for the daemon's recorder to name the run's file (s)."""
PAGE_ROWS = 10_000
"""Rows per event page of ``collect_pages()`` (1 s at 10 kHz)."""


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


StageState = StrictEnum("StageState", {state.name: state.value for state in State} | {"DISCONNECTED": "disconnected"},
                        module=__name__)
StageState.__doc__ = """The daemon's state (``stagehil.wire.states.State``: docs/protocol.md, States), or
``disconnected`` while it does not answer: the five of the IOC's ``{P}State``
(``stagehil.facility.moves.STATES``)."""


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


# -- the rows of a fly ------------------------------------------------------------------------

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
    """One kicked-off trajectory: its subscription to the session's telemetry tap and the rows
    that belong to it (every field), taken from the subscription as they come."""

    subscription: Subscription
    k_start: int
    samples: int
    dt_s: float
    t_start: float  # wall clock (s since the epoch) at the start reply: the row stamps' origin
    units: dict[str, str]  # each field's unit, from the daemon's schema at the start
    fields: tuple[str, ...] = ()
    chunks: list[Rows] = field(default_factory=list)
    k_next: int | None = None  # the cycle after the newest row received
    fault_k: int | None = None  # the first row of the run with a fault_code (a trip, an estop)
    playing: bool = True  # kicked off, not yet finished: stop() must end the daemon's run
    collected_to_k: int = -1  # the last cycle collect_pages() gave out

    @property
    def k_end(self) -> int:
        """The cycle of the trajectory's last sample."""
        return self.k_start + self.samples - 1

    def take(self) -> None:
        """The batches the subscription brought since: the run's rows kept, the progress and
        the first faulted row noted. The columns changing (``set_controller``) or the telemetry
        starting over (a daemon that restarted) is a :class:`FlyError`."""
        for arrival in self.subscription.take():
            batch = arrival.batch
            if self.fields and batch.fields != self.fields:
                raise FlyError(f"the telemetry fields changed during the fly ({list(self.fields)} -> "
                               f"{list(batch.fields)}): the controller was switched; fly again")
            if self.fields and arrival.restarted:
                raise FlyError("the telemetry started over during the fly (the daemon restarted?); fly again")
            self.fields = batch.fields
            self.k_next = batch.header.k_end
            k = batch["k"]
            mine = (k >= self.k_start) & (k <= self.k_end)
            if not mine.any():
                continue
            rows = batch.where(mine)
            self.chunks.append(rows)
            if self.fault_k is None:
                tripped = np.flatnonzero(rows["fault_code"] != 0)
                if len(tripped):
                    self.fault_k = int(rows["k"][tripped[0]])

    def run_rows(self) -> Rows:
        """The rows received so far that belong to the trajectory (``k_start .. k_end``)."""
        self.take()
        return Rows.concat(self.chunks, self.fields)

    def close(self) -> None:
        """Receive no more (what was received is kept, for ``collect_pages()``)."""
        self.subscription.close()


def _data_keys(name: str, source: str, fields, units: dict[str, str]) -> dict[str, dict]:
    """The event-page data keys of the telemetry ``fields``: ``<name>-<field>``, integers for
    ``k`` and ``fault_code``, each field's unit from the daemon's schema."""
    keys = {}
    for f in fields:
        integer = f in INTEGER_FIELDS
        key: dict[str, Any] = {"source": f"stagehil:{source}/tel/{f}", "dtype": "integer" if integer else "number",
                               "shape": [], "dtype_numpy": "<i8" if integer else "<f8"}
        if units.get(f):
            key["units"] = units[f]
        keys[f"{name}-{f}"] = key
    return keys


def _schema_units(status: Status | None) -> dict[str, str]:
    """Each telemetry field's unit, as the daemon's ``status.telemetry.columns`` says ("" for a pure number)."""
    return {} if status is None else {f: status.telemetry.unit(f) for f in status.telemetry.fields}


# -- the logic that StandardMovable and StandardFlyable drive ---------------------------------

@dataclass
class StagehilLogic(MovableLogic[float], FlyableLogic[Trajectory, _FlightPlan]):
    """How :class:`StagehilStage` moves, flies and stops, over its session.

    A move is :mod:`stagehil.facility.moves`' (the IOC's too), fed through the session's
    command thread and judged settled on its telemetry tap; a fly subscribes to the tap,
    loads and starts the trajectory and takes every row of it. The signals are the device's;
    what the logic shows of its own (the setpoint, the readback at the end of a move, the
    run's file) goes through their setters.
    """

    session: Session = field(repr=False)
    velocity_um_s: SignalRW[float] = field(repr=False)
    tolerance_um: SignalRW[float] = field(repr=False)
    settle_s: SignalRW[float] = field(repr=False)
    low_limit_um: SignalR[float] = field(repr=False)
    high_limit_um: SignalR[float] = field(repr=False)
    dt_s: SignalR[float] = field(repr=False)
    set_setpoint: Callable[[float], None] = field(repr=False)
    set_readback: Callable[[float], None] = field(repr=False)
    set_run_file: Callable[[str], None] = field(repr=False)
    margin_um: float = 1.0
    own_limits: tuple[float, float] | None = None
    mock: bool = False  # connected with mock=True: no daemon
    moves: MoveFeed = field(default_factory=MoveFeed, repr=False)
    flight: _Flight | None = field(default=None, repr=False)
    move_lock: asyncio.Lock = field(default_factory=asyncio.Lock, repr=False)

    @property
    def name(self) -> str:
        """The device's name (its readback's, as StandardMovable names it)."""
        return self.readback.name

    # -- the status --------------------------------------------------------------------------
    def _fault_error(self, status: Status, what: str) -> StageFaultError:
        """The error for the daemon found in fault; ``what`` says what that stopped."""
        return StageFaultError(f"{self.name}: {what}: the daemon is in fault ({status.fault}); see what "
                               "tripped it, then clear it with Client.reset_fault() or `stagehil client reset-fault`",
                               fault=status.fault, fault_cause=status.fault_cause)

    def _check_running(self, what: str, status: Status) -> None:
        if status.state == State.FAULT:
            raise self._fault_error(status, f"{what} failed")

    async def _wait_state(self, state: State) -> Status:
        try:
            return await self.session.wait_state(state, timeout_s=STATE_WAIT_S,
                                                 fault=partial(self._check_running, f"waiting for {state}"))
        except StateTimeout as exc:
            raise MoveError(f"{self.name}: {exc}") from None

    # -- moves -----------------------------------------------------------------------------------
    async def check_move(self, new_position: float) -> None:
        lo, hi = await self.low_limit_um.get_value(), await self.high_limit_um.get_value()
        if not (isinstance(new_position, (int, float, np.floating, np.integer)) and math.isfinite(new_position)):
            raise StageLimitError(f"{self.name}: the target must be a finite number of um, got {new_position!r}")
        if not lo <= new_position <= hi:
            raise StageLimitError(
                f"{self.name}: {new_position} um is outside the soft limits {lo:g}..{hi:g} um (the daemon's [safety] "
                f"y_min_um..y_max_um, {self.margin_um:g} um inside{', and limits_um' if self.own_limits else ''}); "
                "nothing was sent: choose a target inside them")
        if self.mock:
            return
        status = await self.session.refresh()
        if status.state == State.FAULT:
            raise self._fault_error(status, f"the move to {new_position} um was refused, nothing was sent")

    async def calculate_timeout(self, old_position: float, new_position: float) -> float:
        """The bound of a ``set()`` without a timeout of its own: the ramp, the settle time and
        the settle check's give-up, plus ophyd-async's default timeout for everything else."""
        velocity, settle = await self.velocity_um_s.get_value(), await self.settle_s.get_value()
        lo, hi = await self.low_limit_um.get_value(), await self.high_limit_um.get_value()
        distance = abs(new_position - old_position) if math.isfinite(old_position) else abs(hi - lo)
        if not math.isfinite(distance):
            distance = 0.0
        return 2.0 * distance / velocity + settle + SETTLE_GIVE_UP_S + DEFAULT_TIMEOUT

    async def get_units_precision(self) -> tuple[str | None, int | None]:
        return "um", 4

    async def move(self, new_position: float, timeout: TimeoutCalculator) -> None:
        """Feed the move, then wait until it has settled; the readback then shows the rows
        that settled it (so that a read right after ``set()`` agrees with the telemetry that
        ended it; the readback's poll goes on from newer rows)."""
        target = float(new_position)
        velocity, settle = await self.velocity_um_s.get_value(), await self.settle_s.get_value()
        tolerance = await self.tolerance_um.get_value()
        for what, value in (("velocity_um_s", velocity), ("tolerance_um", tolerance), ("settle_s", settle)):
            if not (math.isfinite(value) and value > 0):
                raise ParameterError(f"{self.name}-{what} must be > 0, got {value!r}: set it again")
        self.set_setpoint(target)
        if self.mock:
            self.set_readback(target)
            return
        limit_s = timeout()
        try:
            async with asyncio.timeout(limit_s):
                async with self.move_lock:
                    end_um, since_k = await self._feed_move(target, velocity, settle)
                settled = await self._settle(end_um, since_k, tolerance_um=tolerance, settle_s=settle)
        except TimeoutError as exc:
            if isinstance(exc, StagehilError):
                raise
            raise NotSettledError(f"{self.name}: the move to {target} um did not settle within {limit_s:g} s "
                                  "(the set()'s timeout)") from None
        rbv = readback_um(settled.last(round(READBACK_S / await self.dt_s.get_value())))
        if rbv is not None:
            self.set_readback(rbv)

    async def _feed_move(self, target: float, velocity_um_s: float, settle_s: float) -> tuple[float, float]:
        """Send the move in chunks (:class:`stagehil.facility.moves.MoveFeed`), one ahead of the loop;
        returns where it ends (``target``, or where a ``stop()`` left it) and the newest cycle
        before it was sent."""
        dt = await self.dt_s.get_value()
        status = await self.session.refresh()
        if status.state == State.STOPPING:
            status = await self._wait_state(State.IDLE)
        if status.state == State.FAULT:
            raise self._fault_error(status, f"the move to {target} um was not sent")
        if self.flight is not None and self.flight.playing:
            raise MoveError(f"{self.name}: a fly is playing; wait for complete(), or stop() it, before a move")
        last = self.session.tap.last(READBACK_S)
        if not len(last):
            raise MoveError(f"{self.name}: no telemetry from {self.session.telemetry_addr} lately: the position is "
                            "not known")
        try:
            start_um = self.moves.start_um(status, last)
            trajectory = move_trajectory(start_um, target, velocity_um_s=velocity_um_s, settle_s=settle_s, dt=dt)
            end_um = await self.moves.feed(trajectory, dt, idle=status.state == State.IDLE, session=self.session,
                                           check=partial(self._check_running, f"the move to {target} um"))
        except MoveError as exc:
            raise MoveError(f"{self.name}: {exc}") from None
        return end_um, float(last["k"][-1])

    async def _settle(self, target: float, since_k: float, *, tolerance_um: float, settle_s: float) -> Rows:
        """Wait until the setpoint has reached ``target`` and ``y`` has stayed within
        ``tolerance_um`` of it for ``settle_s`` of loop time (:func:`stagehil.facility.moves.wait_settled`)."""
        try:
            return await wait_settled(self.session, target, since_k, dt=await self.dt_s.get_value(),
                                      tolerance_um=tolerance_um, settle_s=settle_s,
                                      check=partial(self._check_running, f"the move to {target} um"))
        except NotSettledError as exc:
            raise NotSettledError(f"{self.name}: {exc}") from None
        except MoveError as exc:
            raise MoveError(f"{self.name}: {exc}") from None

    async def ensure_stopped(self) -> None:
        """What ``stop()`` (and ``unstage()``) does to the hardware: a playing fly ends (the
        daemon's ``stop``); a move is fed no further and the stage holds where the loaded part
        ends; a stage that is holding stays as it is (bluesky calls stop() at every run's end)."""
        if self.mock or not self.session.connected:
            return
        flight = self.flight
        if flight is not None and flight.playing:
            flight.playing = False
            status = await self.session.refresh()
            if status.state in (State.RUNNING, State.STOPPING):
                await self.session.run(lambda client: client.stop())
                await self._wait_state(State.IDLE)
            return
        if self.moves.feeding:
            await self.moves.halt(STATE_WAIT_S)
            try:  # what was sent plays out (at most two chunks) and is held
                await self.session.wait_for(lambda s: s.state != State.RUNNING or remaining(s) == 0,
                                            timeout_s=STATE_WAIT_S, what="the loaded part played out")
            except StateTimeout:
                pass

    # -- flying ----------------------------------------------------------------------------------
    async def prepare_to_fly(self, name: str, value: Trajectory | str, previous_ctx: _FlightPlan | None
                             ) -> AsyncGenerator[_FlightPlan | WatcherUpdate, None]:
        """Check what is to be flown against the daemon; nothing is sent."""
        if isinstance(value, str):
            value = Trajectory(builtin=value)
        if not isinstance(value, Trajectory):
            raise ParameterError(f"{self.name}: prepare() takes a Trajectory (or a builtin REF such as "
                                 f"'paper-triangle'), got {type(value).__name__}")
        if self.mock:
            raise NotConnectedError(f"{self.name}: connected with mock=True: there is no daemon to fly")
        status = await self.session.refresh()
        if status.state == State.FAULT:
            raise self._fault_error(status, "prepare() was refused")
        dt = await self.dt_s.get_value()
        if value.builtin is not None:
            # The name here; its parameters and range are the daemon's to check, when it loads it.
            builtin = value.builtin.split(":", 1)[0].strip()
            if builtin not in status.builtins:
                raise ParameterError(f"{self.name}: the daemon has no built-in reference {builtin!r}; it has "
                                     f"{', '.join(status.builtins)} (or fly setpoints: Trajectory(setpoints_um=..., "
                                     "dt_s=...))")
        else:
            lo, hi = await self.low_limit_um.get_value(), await self.high_limit_um.get_value()
            try:
                commands.check_trajectory(value.setpoints_um, value.dt_s, y_min_um=lo, y_max_um=hi,
                                          max_samples=status.limits.max_samples, loop_dt_s=dt)
            except errors.ProtocolError as exc:
                if exc.code != "outside_limits":
                    raise
                arr = value.setpoints_um
                i = int(np.flatnonzero((arr < lo) | (arr > hi))[0])
                raise StageLimitError(f"{self.name}: setpoint {i} (t = {i * value.dt_s:g} s) is {arr[i]:g} um, outside "
                                      f"the soft limits {lo:g}..{hi:g} um; scale or clip the trajectory") from None
        yield _FlightPlan(value, dt)

    async def fly(self, ctx: _FlightPlan) -> AsyncGenerator[Any, None]:
        """``kickoff()`` up to the KICKED_OFF (the run started), then ``complete()`` (every row
        of the trajectory arrived)."""
        trajectory = ctx.trajectory
        tap = self.session.tap
        async with self.move_lock:
            status = await self.session.refresh()
            if status.state == State.FAULT:
                raise self._fault_error(status, "kickoff() was refused, nothing was sent")
            if status.state == State.RUNNING:
                if remaining(status) > 0 and not self.moves.ours(status):
                    reference = status.reference
                    raise MoveError(f"{self.name}: the daemon is playing a trajectory this device did not load "
                                    f"({reference.name if reference else None}, {remaining(status)} samples left): "
                                    "wait for its end, or stop it")
                await self.session.run(lambda client: client.stop())  # held: a new run begins from idle
            if status.state in (State.RUNNING, State.STOPPING):
                await self._wait_state(State.IDLE)
            if self.flight is not None:
                self.flight.close()
            # Subscribe BEFORE start, and see a batch come after: the tap's subscription is
            # live, so every row of the run reaches this one.
            version = tap.changes.version
            subscription = tap.subscribe()
            try:
                if not await tap.changes.wait_async(version, SUBSCRIBE_TIMEOUT_S):
                    raise FlyError(f"{self.name}: no telemetry from {self.session.telemetry_addr} within "
                                   f"{SUBSCRIBE_TIMEOUT_S:g} s of subscribing; nothing was started")
                chunk = max(1, status.limits.max_bytes // 16)  # setpoints per request: half the size limit
                requests = 2 if trajectory.builtin is not None else 1 + math.ceil(trajectory.setpoints_um.size / chunk)
                k_start, samples, t_start = await self.session.run(
                    partial(self._load_and_start, trajectory=trajectory, dt_s=ctx.dt_s, chunk=chunk), requests=requests)
            except BaseException:
                subscription.close()
                raise
            flight = self.flight = _Flight(subscription=subscription, k_start=k_start, samples=samples,
                                           dt_s=ctx.dt_s, t_start=t_start, units=_schema_units(status))
        await self._show_run_file()
        yield KICKED_OFF

        duration_s = samples * ctx.dt_s
        t0 = time.monotonic()
        progress_k, progress_t = -1, t0
        try:
            while True:
                version = tap.changes.version
                flight.take()
                k_next = flight.k_next or k_start
                if k_next != progress_k:
                    progress_k, progress_t = k_next, time.monotonic()
                if flight.fault_k is not None:
                    status = await self.session.refresh()
                    raise self._fault_error(status, f"the fly of {trajectory.name} tripped at cycle {flight.fault_k}")
                if k_next > flight.k_end:
                    break
                status = self.session.status  # the cache: polled, and newer than the start's
                if status is None:
                    raise DaemonTimeout(f"{self.name}: no daemon answers at {self.session.command_addr} during the fly",
                                        endpoint=self.session.command_addr, timeout_s=self.session.timeout_s)
                if status.state == State.FAULT:
                    raise self._fault_error(status, f"the fly of {trajectory.name} failed")
                if status.state != State.RUNNING:
                    raise FlyError(f"{self.name}: the daemon went {status.state} at cycle ~{k_next}, before the "
                                   f"trajectory's last sample (cycle {flight.k_end}): a stop from elsewhere?")
                if time.monotonic() - progress_t > FLY_STALL_S:
                    raise FlyError(f"{self.name}: no telemetry from {self.session.telemetry_addr} for {FLY_STALL_S:g} s "
                                   f"during the fly (rows up to cycle {k_next - 1}, the last sample's is {flight.k_end})")
                played_s = min(duration_s, max(0.0, (k_next - k_start) * ctx.dt_s))
                yield WatcherUpdate(current=played_s, initial=0.0, target=duration_s, name=self.name, unit="s",
                                    precision=2, fraction=played_s / duration_s if duration_s else 1.0,
                                    time_elapsed=time.monotonic() - t0)
                await tap.changes.wait_async(version, FLY_PROGRESS_S)
            _check_rows(flight.run_rows()["k"].astype(np.int64), flight.k_start, flight.k_end)
            flight.playing = False
            if not trajectory.hold_at_end:
                await self.session.run(lambda client: client.stop())
                await self._wait_state(State.IDLE)
        finally:
            flight.close()

    def _load_and_start(self, client: Client, *, trajectory: Trajectory, dt_s: float, chunk: int
                        ) -> tuple[int, int, float]:
        """In the session's command thread: load the trajectory (in chunks under the daemon's
        size limit), start it; returns ``(k_start, samples, wall clock at the start reply)``."""
        if trajectory.builtin is not None:
            result = client.load_builtin(trajectory.builtin, duration_s=trajectory.duration_s)
        else:
            arr = trajectory.setpoints_um
            result = client.load_setpoints(arr[:chunk], dt_s)
            for i in range(chunk, arr.size, chunk):
                result = client.load_setpoints(arr[i:i + chunk], dt_s, append=True)
        samples = result.reference.samples
        self.moves.forget()  # not a move's: a move after it starts from the hold
        started = client.start()
        return started.k_start, samples, time.time()

    async def _show_run_file(self) -> None:
        """``run_file``: the daemon's recording of the run just started. The daemon names it at
        its next drain of the loop's rows, a few ms after the ``start`` reply; without
        ``[recorder]`` (or with a recorder that is down) there is none."""
        try:
            status = await self.session.wait_for(
                lambda s: s.recorder is None or bool(s.recorder.file) or not s.recorder.alive,
                timeout_s=RUN_FILE_WAIT_S, what="the recorder naming the run's file")
        except StateTimeout as exc:
            status = exc.status
        recorder = status.recorder if status is not None else None
        self.set_run_file((recorder.file if recorder is not None else None) or "")


class _StagehilMock(DeviceMock["StagehilStage"]):
    """``connect(mock=True)``: no daemon; ``set()`` arrives at once, flying is refused."""


class _StagehilConnector(DeviceConnector):
    """Connects the soft signals, then the session (real) or nothing (mock), and keeps the
    signals in step with the session: the state, fault and controller with each status the
    session polls; the readback and the error figure from its telemetry tap."""

    def __init__(self) -> None:
        super().__init__()
        self._tasks: list[asyncio.Task] = []

    async def connect_mock(self, device: StagehilStage, mock: DeviceMock) -> None:
        await super().connect_mock(device, mock)
        await self.disconnect(device)
        logic = device.logic
        logic.mock = True
        lo, hi = logic.own_limits or (-math.inf, math.inf)
        device._set_low_limit_um(float(lo))
        device._set_high_limit_um(float(hi))
        device._set_state(StageState.IDLE)
        device._set_y_um(0.0)

    async def connect_real(self, device: StagehilStage, timeout: float, force_reconnect: bool) -> None:
        await super().connect_real(device, timeout, force_reconnect)
        await self.disconnect(device)
        logic, session = device.logic, device.logic.session
        logic.mock = False
        session.connect()
        try:
            status = await session.refresh()
        except DaemonTimeout as exc:
            await self.disconnect(device)
            raise NotConnectedError(f"{device.name}: no stagehil daemon answers at {session.command_addr} ({exc}); "
                                    "start one (`stagehil run --config ...`) or give its [command] bind") from None
        device._set_dt_s(float(status.loop.dt))
        limits = status.limits
        lo, hi = limits.y_min_um + logic.margin_um, limits.y_max_um - logic.margin_um
        if logic.own_limits is not None:
            lo, hi = max(lo, float(logic.own_limits[0])), min(hi, float(logic.own_limits[1]))
        if not lo < hi:
            await self.disconnect(device)
            raise NotConnectedError(f"{device.name}: no travel is left inside the soft limits: the daemon's [safety] "
                                    f"{limits.y_min_um}..{limits.y_max_um} um, margin_um={logic.margin_um}, "
                                    f"limits_um={logic.own_limits}; give a smaller margin or wider limits_um")
        device._set_low_limit_um(lo)
        device._set_high_limit_um(hi)
        if not await session.tap.wait_live(timeout):
            await self.disconnect(device)
            raise NotConnectedError(f"{device.name}: the daemon at {session.command_addr} answers, but no telemetry "
                                    f"came from {session.telemetry_addr} within {timeout:g} s; check its [telemetry] pub")
        self._show_rows(device, error_rms=True)
        self._tasks = [asyncio.create_task(self._follow_status(device)),
                       asyncio.create_task(self._follow_rows(device))]

    async def disconnect(self, device: StagehilStage) -> None:
        """End the tasks, the fly's subscription and the session (its threads end in an executor:
        the event loop does not wait on them)."""
        for task in self._tasks:
            task.cancel()
        self._tasks = []
        logic = device.logic
        if logic.flight is not None:
            logic.flight.close()
        if logic.session.connected:
            await asyncio.get_running_loop().run_in_executor(None, logic.session.close)

    @staticmethod
    def _show_status(device: StagehilStage, status: Status | None) -> None:
        if status is None:
            device._set_state(StageState.DISCONNECTED)
            return
        device._set_state(StageState(status.state.value))
        device._set_fault(status.fault or "")
        device._set_controller(status.controller.name)

    async def _follow_status(self, device: StagehilStage) -> None:
        async for status in device.logic.session.statuses():
            self._show_status(device, status)

    @staticmethod
    def _show_rows(device: StagehilStage, *, error_rms: bool) -> None:
        tap = device.logic.session.tap
        rbv = readback_um(tap.last(READBACK_S))
        if rbv is not None:
            device._set_y_um(rbv)
        if error_rms:
            device._set_error_rms_nm(error_rms_nm(tap.last(ERROR_RMS_S)))

    async def _follow_rows(self, device: StagehilStage) -> None:
        """The readback 20 times a second, the error figure 5 times."""
        polls = 0
        while True:
            await asyncio.sleep(READBACK_POLL_S)
            polls += 1
            self._show_rows(device, error_rms=polls % 4 == 0)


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
        of its config; defaults those of :mod:`stagehil.wire.commands` and :mod:`stagehil.wire.telemetry`).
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

    Constructing it does no I/O (the session is made, not connected); ``connect()`` connects,
    :meth:`close` lets go.
    """

    def __init__(
        self,
        command: str = commands.COMMAND_ENDPOINT,
        telemetry: str = telemetry.TELEMETRY_ENDPOINT,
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
        self._session = Session(command, telemetry, curve=curve, timeout_s=request_timeout_s, poll_s=STATUS_POLL_S,
                                name=f"stagehil-bluesky-{name or 'stage'}")
        self._margin_um, self._own_limits = float(margin_um), limits_um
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
        super().__init__(name=name, connector=_StagehilConnector())

    @cached_property
    def logic(self) -> StagehilLogic:
        return StagehilLogic(
            setpoint=self.setpoint_um, readback=self.y_um,  # type: ignore[arg-type]  # set through its setter
            session=self._session, velocity_um_s=self.velocity_um_s, tolerance_um=self.tolerance_um,
            settle_s=self.settle_s, low_limit_um=self.low_limit_um, high_limit_um=self.high_limit_um, dt_s=self.dt_s,
            set_setpoint=self._set_setpoint_um, set_readback=self._set_y_um, set_run_file=self._set_run_file,
            margin_um=self._margin_um, own_limits=self._own_limits)

    async def close(self) -> None:
        """Let go of the daemon: the threads and sockets end, the stage stays as it is (a move
        or a fly in progress goes on in the daemon). ``connect()`` again to use it."""
        await self._connector.disconnect(self)
        self._set_state(StageState.DISCONNECTED)

    # -- collecting ------------------------------------------------------------------------------

    @property
    def _stream(self) -> str:
        return self._stream_name or f"{self.name}_telemetry"

    async def describe_collect(self) -> dict[str, dict[str, dict]]:
        """``{stream: {"<name>-<field>": DataKey}}``: one stream (``stream_name``) of every field
        of the ``tel`` rows, in their order (``k`` and ``fault_code`` integers), each with its
        unit from the daemon's schema (``status.telemetry.columns``)."""
        flight, status = self.logic.flight, self._session.status
        if flight is not None:
            flight.take()  # the fields, once a batch came
        if flight is not None and flight.fields:
            fields, units = flight.fields, flight.units
        else:
            fields, units = (status.telemetry.fields if status else ()), _schema_units(status)
        if not fields:
            raise FlyError(f"{self.name}: no telemetry fields known yet: connect() and fly first")
        return {self._stream: _data_keys(self.name, self._session.telemetry_addr, fields, units)}

    async def collect_pages(self) -> AsyncIterator[dict]:
        """The rows of the flown trajectory not yet collected, as partial event pages of at most
        :data:`PAGE_ROWS` rows: ``data`` and ``timestamps`` per ``<name>-<field>``, ``time``.
        While it still plays (``collect_while_completing``) the rows so far; a gap raises
        :class:`TelemetryGapError`."""
        flight = self.logic.flight
        if flight is None:
            return
        rows = flight.run_rows()
        if not len(rows):
            return
        rows = rows.where(rows["k"] > flight.collected_to_k)
        if not len(rows):
            return
        k = rows["k"].astype(np.int64)
        _check_rows(k, max(flight.k_start, flight.collected_to_k + 1), int(k[-1]))
        stamps = flight.t_start + (k - flight.k_start) * flight.dt_s
        names = {f: f"{self.name}-{f}" for f in flight.fields}
        for i0 in range(0, len(rows), PAGE_ROWS):
            block, t = rows.where(slice(i0, i0 + PAGE_ROWS)), stamps[i0:i0 + PAGE_ROWS].tolist()
            data = {names[f]: (block[f].astype(np.int64) if f in INTEGER_FIELDS else block[f]).tolist()
                    for f in flight.fields}
            flight.collected_to_k = int(block["k"][-1])
            yield {"data": data, "timestamps": {name: t for name in names.values()}, "time": t}
