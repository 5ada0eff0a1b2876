"""The loop process: the driver, the controller and the fixed-rate cycle, and nothing else.

It runs :class:`~stagehil.runtime.loop.LoopEngine` under the real-time set-up, with no socket, no
serialisation of telemetry, no logging and no other Python thread. Each cycle writes one row
into the shared :class:`~stagehil.runtime.loop.TelemetryRing`; once a millisecond it looks in its
mailbox (shared memory: no system call) for a :class:`~stagehil.daemon.messages.Call` from
the service and answers it between two cycles, into another mailbox. The timing histograms live in shared memory too, so the service reads percentiles
without asking.

:class:`LoopState` is the loop's state and its command handler (:meth:`LoopState.dispatch`,
through :data:`HANDLERS`: one handler a command, with its typed arguments), a plain object
that the tests drive in-process. The loop's states are
``stagehil.wire.states.TRANSITIONS``: idle (output held) -> running (the trajectory, blended in from
where the stage is; at its end the last setpoint is held) -> stopping (a ramp to the safe
value over ``STOP_RAMP_S``) -> idle; any -> fault on estop, a safety trip, a driver error or
an overrun fault, latched until ``reset_fault``, the output held at the safe value.

Nothing that goes wrong here ends the process with the stage live: a failed command is an
error reply, a failed cycle a latched fault. The process ends when the service says so, when
its pipe closes, or on SIGTERM, which the kernel also sends when the service process dies
(``PR_SET_PDEATHSIG``); each way it ramps the output to the safe value first.
"""

from __future__ import annotations

import gc
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Any

import numpy as np
import pydantic

from stagehil.jit import compile_lock
from stagehil.config import Config
from stagehil.control import validate_params
from stagehil.errors import StagehilError, restart_cannot_fix
from stagehil.runtime.cycle import SLOT
from stagehil.runtime.learnplay import LEARN_SIGNALS
from stagehil.runtime.loop import (LoopEngine, LoopOverrunFault, MonotonicClock, TelemetryRing, TimingStats,
                                   realtime_restore, realtime_setup)
from stagehil.runtime.rig import Rig
from stagehil.runtime.safety import FAULT_CAUSES, SafetyFault
from stagehil.runtime.stagefile import load_stage_model
from stagehil.wire.commands import (ARG_MODELS, EstopArgs, ResetFaultArgs, SetControllerArgs, SetParamsArgs,
                                    StartArgs, StatusArgs, StopArgs)
from stagehil.wire.errors import ProtocolError, short
from stagehil.wire.states import COMMANDS, STATES, State, after_event, next_state

from stagehil.daemon.messages import (INTERNAL_ARGS, Call, Event, EventKind, Internal, JobBeginArgs, LatchFaultArgs,
                                      LoadArgs, Mailbox, NoArgs, ReloadModelArgs, Reply)
from stagehil.daemon.startup import die_with_parent
from stagehil.daemon.trajectory import LearnTables, Playback, TrajectoryBuffer

STOP_RAMP_S = 0.2  # from the last output to the safe value, at stop and at shutdown
COMMAND_POLL_HZ = 1000.0
MAX_FIELDS = 24  # ring width: the base fields plus any controller's own
_U, _Y = SLOT["u_v"], SLOT["y_um"]  # what a tracking cycle leaves the loop to hold: its output, its position
_E = SLOT["e_um"]


@dataclass(frozen=True, slots=True)
class Ramp:
    """The output ramped from ``from_v`` to ``to_v`` over ``n`` cycles from cycle ``k_start``
    (a stop's ramp-down, a fault's ramp to the safe value)."""

    k_start: int
    n: int
    from_v: float
    to_v: float


class LoopJob:
    """An identification excitation being played: ``buf[0]`` the piezo volts to apply, one a
    cycle, ``buf[1]`` the position read before each (NaN until measured)."""

    def __init__(self, shm_name: str, n: int):
        self.shm = shared_memory.SharedMemory(name=shm_name)
        self.buf = np.ndarray((2, n), dtype=np.float64, buffer=self.shm.buf)
        self.n = n
        self.i = 0
        self.done = False
        self.aborted = False

    def info(self) -> dict:
        return {"name": "identify", "progress": self.i / self.n, "done": self.done, "aborted": self.aborted}

    def close(self) -> None:
        self.buf = None
        try:
            self.shm.close()
        except BufferError:
            pass


class LoopSnapshot:
    """The loop's counters and state, in shared memory, for ``status`` without a call.

    The loop writes them after every command and every :data:`SNAPSHOT_EVERY` cycles (a dozen
    int64 stores); the service builds ``status`` from them, the shared histograms and the
    newest telemetry row, so ``status`` never waits for the loop (which the kernel's RT
    throttling stops for 50 ms a second). Each slot is one aligned store: a reader may see
    one slot a few cycles newer than another, never a torn value.
    """

    SLOTS = ("k", "cycles", "overruns", "overruns_late_start", "max_consecutive_overruns", "jitter_max_ns",
             "compute_max_ns", "state", "job_i", "controller_rev", "ref_j", "ref_n")
    NBYTES = 8 * len(SLOTS)
    _STATE = {s: i for i, s in enumerate(STATES)}

    def __init__(self, buf):
        self._v = memoryview(buf)[: self.NBYTES].cast("q")

    def write(self, st: "LoopState") -> None:
        v, stats = self._v, st.stats
        v[0] = st.k_now
        if stats is not None:
            v[1], v[2], v[3] = stats.cycles, stats.overruns, stats.overruns_late_start
            v[4], v[5], v[6] = stats.max_consecutive_overruns, stats.jitter_max_ns, stats.compute_max_ns
        v[7] = self._STATE[st.state]
        v[8] = -1 if st.job is None else st.job.i
        v[9] = st.controller_rev
        v[10], v[11] = st.playback.j, st.playback.n

    def read(self) -> dict:
        out = dict(zip(self.SLOTS, self._v.tolist()))
        out["state"] = STATES[out["state"]]
        return out

    def release(self) -> None:
        self._v.release()


SNAPSHOT_EVERY = 100  # cycles between snapshots while no command comes (10 ms at 10 kHz)


class LoopState:
    """The loop process's state: driver, controller, trajectory, job, and the command handler.

    Parameters
    ----------
    cfg : Config
        The daemon's configuration, already checked by ``startup.check_config``.
    ring : TelemetryRing
        Where each cycle's row goes (``MAX_FIELDS`` wide).
    trajectory : numpy.ndarray
        The shared trajectory buffer (``TrajectoryBuffer.array``), written by the service.
    send_event : callable, optional
        ``send_event(Event)`` for what the loop does by itself (the pipe in the daemon).
    learn_tables : LearnTables, optional
        Learning control's tables, written by the service (none: no learning).
    """

    def __init__(self, cfg: Config, ring, trajectory: np.ndarray, *, send_event=None,
                 learn_tables: LearnTables | None = None):
        self.cfg = cfg
        self.dt = cfg.period_s
        self.ring = ring
        self.u_safe = cfg.safety.u_min_v
        self.send_event = send_event or (lambda event: None)
        self.controller_name = cfg.controller.name
        self.controller_params = dict(cfg.controller.params)
        self.playback = Playback(trajectory, self.dt, learn_tables)
        self._period_acc = self._period_rms = 0.0  # the measured error's square sum over the frame, its last RMS
        self.state = "idle"
        self.state_k = 0  # the first cycle of the state: results and events carry it (``state_k``)
        self.fault: str | None = None
        self.fault_cause: str | None = None  # FAULT_CAUSES' key of the latched fault
        self.fault_ramp: Ramp | None = None  # while a fault ramps the output out
        self.hold_u = self.u_safe
        self.ramp: Ramp | None = None  # while stopping
        self.k_now = -1  # the cycle index, continuous over the daemon's life
        self.fields_from_k = 0  # first cycle whose row has the current controller's fields
        self.job: LoopJob | None = None
        self.stats = None  # the engine's TimingStats, once it runs
        # Everything built before the driver is opened: a controller that cannot be built
        # never opens it.
        self.rig = Rig.build(cfg, self.controller_name, self.controller_params, max_fields=MAX_FIELDS)
        self.driver, self.caps = self.rig.driver, self.rig.caps
        self._took_controller()
        self.rig.open()
        try:
            self.y_last = self.rig.read_position()
        except BaseException:
            self.rig.close()
            raise

    # -- controller ------------------------------------------------------------------------

    @property
    def model(self):
        """The stage model the controller is built on (``StageModel``), or None."""
        return self.rig.stage

    def _build_controller(self, new_model=None) -> None:
        """The controller ``controller_name`` with ``controller_params`` and its cycle, on the
        rig (``Rig.use``: the slew limit and a latched fault's code go on), on ``new_model``
        (a ``StageModel``) if given. Raises (changing nothing) when it cannot be built."""
        if new_model is None:
            self.rig.use(self.controller_name, self.controller_params)
        else:
            self.rig.use(self.controller_name, self.controller_params, stage=new_model)
        self._took_controller()

    def _took_controller(self) -> None:
        """The rig's new controller and cycle in the loop, from the next cycle on. A table
        learned with the old one does not apply: learning stops (load the reference again
        with ``learn`` to learn for this one)."""
        self.controller, self.cycle = self.rig.controller, self.rig.cycle
        self.playback.stop_learning()
        self._new_layout()

    def _new_layout(self) -> None:
        """The row's columns from the next cycle on: the cycle's, then learning's while it is on."""
        learning = self.playback.learning
        self.signals = tuple(self.cycle.signals) + (LEARN_SIGNALS if learning else ())
        self.fields = tuple(s.name for s in self.signals)
        self.n_fields = len(self.fields)
        self._n_cycle_fields = len(self.cycle.fields)
        self._learn_cols = learning
        self.fields_from_k = self.k_now + 1
        self._describe_controller()

    def _describe_controller(self) -> None:
        """The controller's description, built once per change (``status`` sends only a
        revision number, and the service asks for the description when it changed)."""
        self.controller_rev = getattr(self, "controller_rev", 0) + 1
        ctl = self.controller
        self._controller_info = {"name": self.controller_name, "params": ctl.params.model_dump(),
                                 "fields": list(ctl.fields), "safe_keys": sorted(ctl.safe_keys),
                                 "rev": self.controller_rev, "layout": list(self.fields), "from_k": self.fields_from_k,
                                 "columns": [s._asdict() for s in self.signals], "reach": self._reach()}

    def _reach(self) -> dict | None:
        """What the stage model says the stage can follow, for the service to check each loaded
        trajectory with (``stagehil.numerics.reach``); None without a model to judge by."""
        reach = self.rig.reach_limits()
        return None if reach is None else reach.as_dict()

    def warm_up(self) -> None:
        """Step every controller this loop could be switched to, on copies, before the loop is
        ready (``Rig.warm_up``): their compiled kernels are then loaded (or compiled, on a fresh
        cache) now, not inside a timed cycle at the first ``start`` or ``set_controller``. Also
        the safety supervisor's kernel, and two hold cycles (the driver's own kernels), which
        write the hold value the loop would."""
        self.rig.warm_up(self.y_last, self.hold_u)

    # -- the cycle -------------------------------------------------------------------------

    def cycle_fn(self, k: int) -> None:
        """Cycle ``k``: called by the engine once per period. No allocation beyond two row
        views, no logging; whatever fails becomes a latched fault, never an exception."""
        self.k_now = k
        row = self.ring.row(k)[: self.n_fields]
        try:
            self._cycle(k, row)
            if self._learn_cols:
                self._learn_row(row)
        except SafetyFault as exc:  # a trip: outputs safe (at once, or ramped with the controller out)
            self.enter_fault(str(exc), cause=exc.cause, ramp_from_v=exc.ramp_from_v, at_k=k)
            self.cycle.failed_row(k, row)
        except Exception as exc:  # a driver error, a bug: outputs safe, fault latched
            self.enter_fault(f"{type(exc).__name__}: {exc}", cause="error", at_k=k)
            self.cycle.failed_row(k, row)
        self.ring.commit(k)

    def _learn_row(self, row: np.ndarray) -> None:
        """Learning's columns (``LEARN_SIGNALS``): the correction played, the table, and the RMS
        of the measured error over the last whole frame."""
        pb, n = self.playback, self._n_cycle_fields
        track = pb.track
        if self.state == "running" and track is not None:
            j = pb.j_now
            if j < track.end_at - pb.learn_frame:  # the frames learning measures: not the falling last one, nor the hold
                e = row[_E]
                self._period_acc += e * e
                if (j + 1) % pb.learn_frame == 0:
                    self._period_rms, self._period_acc = (self._period_acc / pb.learn_frame) ** 0.5, 0.0
            row[n] = pb.correction_now
            row[n + 1] = track.table_id
        else:
            row[n] = 0.0
            row[n + 1] = -1.0 if track is None else track.table_id
        row[n + 2] = self._period_rms

    def _cycle(self, k: int, row: np.ndarray) -> None:
        if self.state == "running":
            pb = self.playback
            w = pb.window()
            if pb.track is None:
                self.cycle.step(k, w, row)
            else:
                self.cycle.step(k, w, row[: self._n_cycle_fields], pb.yd_now)
            self.hold_u = row[_U]
            self.y_last = row[_Y]
            return
        job = self.job
        if job is not None and not job.done:
            i = job.i
            job.buf[1, i] = self.cycle.hold(k, job.buf[0, i], row)  # y read before u[i] is written
            job.i = i + 1
            if i + 1 == job.n:
                job.done = True
                self.hold_u = job.buf[0, i]
                self.send_event(Event(EventKind.JOB_DONE, state=self.state, k=self.state_k))
            return
        u = self.hold_u
        ramp = self.fault_ramp
        if ramp is not None:  # a fault's ramp to the safe value, the controller out
            x = (k - ramp.k_start + 1) / ramp.n
            if x >= 1.0:
                self.fault_ramp = None
                self.cycle.hold(k, self.u_safe, row)
                self.driver.safe_state()
                return
            u = ramp.from_v + (ramp.to_v - ramp.from_v) * x
        elif self.state == "stopping":
            ramp = self.ramp
            x = (k - ramp.k_start) / ramp.n
            if x >= 1.0:
                self.state, self.state_k = after_event("stopping", EventKind.DONE), k
                u = self.hold_u = self.u_safe
                self.send_event(Event(EventKind.DONE, state=self.state, k=k))
            else:
                u = ramp.from_v + (ramp.to_v - ramp.from_v) * x
        self.y_last = self.cycle.hold(k, u, row)

    def enter_fault(self, why: str, *, cause: str = "error", ramp_from_v: float | None = None,
                    at_k: int | None = None) -> None:
        """Outputs to the safe state and the fault latched (once: a fault already latched stays
        the first cause). ``cause`` is a key of ``FAULT_CAUSES``. With ``ramp_from_v`` (a first
        fault that asks for it, e.g. an oscillation) the output, still at ``ramp_from_v``, ramps
        to the safe value over ``[safety] fault_ramp_s`` in the following hold cycles, the
        controller out of the loop; anything else, a later fault included, cuts at once.
        ``at_k``: the first cycle in fault, the failing cycle's own when it failed (its row
        carries the fault code); by default the next cycle (a command, an overrun, between
        cycles)."""
        if self.state != "fault":
            self.state_k = self.k_now + 1 if at_k is None else at_k
        ramp = ramp_from_v is not None and self.state != "fault"
        if ramp:
            self.fault_ramp = Ramp(self.k_now + 1, max(1, self.cycle.safety.fault_ramp_n), ramp_from_v, self.u_safe)
        else:
            self.fault_ramp = None
            try:
                self.driver.safe_state()
            except Exception as exc:  # the driver cannot even do that: say so in the fault
                why = f"{why}; safe_state failed too ({type(exc).__name__}: {exc})"
        self.hold_u = self.u_safe
        if self.job is not None and not self.job.done:
            self.job.done = self.job.aborted = True
            self.send_event(Event(EventKind.JOB_DONE, message="aborted", state="fault", k=self.state_k))
        if self.state != "fault":
            self.state, self.fault, self.fault_cause = after_event(self.state, EventKind.FAULT), why, cause
            self.cycle.fault_code = float(FAULT_CAUSES.get(cause, FAULT_CAUSES["error"]))
            self.send_event(Event(EventKind.FAULT, message=why, state="fault", cause=cause, k=self.state_k))

    def _latch_from_service(self, why: str, cause: str) -> None:
        """A fault the service saw outside the loop (the amplifier's link lost): latched as a
        supervisor's trip is, the controller out and the output ramped from where it is to the
        safe value over ``[safety] fault_ramp_s`` (cut at once when that is 0). Not cut as an
        estop is: the DAQ's path to the piezo still works, the fault was seen a status poll
        late anyway, and a step of tens of volts would ring the stage."""
        if cause not in FAULT_CAUSES:
            raise StagehilError(f"unknown fault cause {cause!r} (stagehil.runtime.safety.FAULT_CAUSES)")
        safety = self.cycle.safety
        self.enter_fault(why, cause=cause, ramp_from_v=safety.u_last if safety.fault_ramp_n > 0 else None)

    # -- commands --------------------------------------------------------------------------

    def dispatch(self, call: Call) -> Reply:
        """One call from the service -> its reply. Never raises: a refusal or a failure is an
        error reply and leaves the state as it was."""
        try:
            return Reply(call.id, True, self.handle(call.cmd, call.args))
        except ProtocolError as exc:
            return Reply(call.id, False, code=exc.code, message=exc.message)
        except StagehilError as exc:
            return Reply(call.id, False, code="bad_value", message=str(exc))
        except Exception as exc:  # a bug: reported, and the loop goes on
            return Reply(call.id, False, code="internal", message=f"{call.cmd}: {type(exc).__name__}: {exc}")

    def handle(self, cmd: str, args: dict) -> Any:
        """Carry out one command; returns its result, raises ``ProtocolError`` to refuse it.

        ``cmd`` is looked up in :data:`HANDLERS`, ``args`` made its handler's typed arguments;
        a handler that follows the state table has its command checked against it first
        (``next_state``), and its result carries the state after it."""
        handler = HANDLERS.get(cmd)
        if handler is None:
            raise ProtocolError("unknown_command", f"the loop takes no command {short(cmd)}; it takes: "
                                f"{', '.join(HANDLERS)}")
        typed = handler.args.model_validate(args) if issubclass(handler.args, pydantic.BaseModel) \
            else handler.args(**args)
        if self.job is not None and not self.job.done and not handler.while_job:
            raise ProtocolError(
                "bad_state", f"identification in progress ({100 * self.job.i / self.job.n:.0f} %): "
                f"command {cmd} must wait until it is done (status.job_result.state)")
        if handler.transition is None:
            return handler.run(self, typed)
        # the state table's conditions: a load's append, the keys set_params changes
        after = next_state(self.state, handler.transition, append=getattr(typed, "append", False),
                           keys=list(getattr(typed, "params", ())), safe_keys=frozenset(self.controller.safe_keys))
        result = handler.run(self, typed)
        if after != self.state:
            self.state, self.state_k = after, self.k_now + 1
        return {"state": self.state, "state_k": self.state_k, "fault": self.fault, "fault_cause": self.fault_cause,
                "reference": self.playback.info(playing=self.state == "running"), **result}

    # The handlers of HANDLERS, one a command. Those that follow the state table return what
    # their command adds to the state (handle adds it); the others return their whole result.

    def _peek(self, args: NoArgs) -> dict:
        return {"state": self.state, "state_k": self.state_k, "samples": self.playback.n,
                "job": None if self.job is None else self.job.info()}

    def _controller(self, args: NoArgs) -> dict:
        return self._controller_info

    def _shutdown(self, args: NoArgs) -> None:
        return None  # loop_main stops after the reply

    def _job_end(self, args: NoArgs) -> dict:
        self._close_job()
        return {"state": self.state, "state_k": self.state_k}

    def _latch_fault(self, args: LatchFaultArgs) -> dict:
        """In any state, as estop; a fault already latched keeps its first cause."""
        self._latch_from_service(args.message, args.cause)
        return {"state": self.state, "state_k": self.state_k, "fault": self.fault, "fault_cause": self.fault_cause}

    def _reload_model(self, args: ReloadModelArgs) -> dict:
        """After an identify job: the new model, and the controller rebuilt on it (idle or fault only)."""
        if self.state not in ("idle", "fault"):
            raise ProtocolError("bad_state", f"in state {self.state}: the new model is used from the next idle")
        self._build_controller(load_stage_model(args.path))  # the model stays the old one if either fails
        return {"state": self.state, "state_k": self.state_k, "fields": list(self.fields),
                "fields_from_k": self.fields_from_k, "controller": self._controller_info}

    def _status(self, args: StatusArgs) -> dict:
        return {}

    def _load(self, args: LoadArgs) -> dict:
        if args.append:
            if self.playback.n == 0:
                raise ProtocolError("bad_state", "append with nothing loaded: load the first chunk without append")
            if args.at != self.playback.n:  # the service wrote the chunk where it believed the end was
                raise ProtocolError(
                    "bad_state", f"the trajectory changed while this chunk was on its way ({self.playback.n} samples "
                    "loaded now); send the chunk again")
            self.playback.extend(args.samples)
        else:
            was = self.playback.learning
            self.playback.load(args.samples, args.name, learn_frame=args.learn_frame, learn_settle=args.learn_settle)
            if was or self.playback.learning:
                self._new_layout()
                return {"appended": int(args.samples), "fields": list(self.fields), "fields_from_k": self.fields_from_k,
                        "controller": self._controller_info}
        return {"appended": int(args.samples)}

    def _start(self, args: StartArgs) -> dict:
        if self.playback.n == 0:
            raise ProtocolError("bad_state", "no reference loaded: send load_reference first")
        self.playback.start(self.y_last)
        self._period_acc = self._period_rms = 0.0
        self.controller.reset()
        self.cycle.safety.reset(self.hold_u)
        return {"k_start": self.k_now + 1}

    def _stop(self, args: StopArgs) -> dict:
        if self.state == "running":  # a second stop waits for the same ramp
            self.ramp = Ramp(self.k_now + 1, max(1, int(STOP_RAMP_S / self.dt)), self.hold_u, self.u_safe)
        return {"k_stop": self.ramp.k_start}

    def _estop(self, args: EstopArgs) -> dict:
        self.enter_fault("estop: outputs in the safe state; send reset_fault to clear", cause="estop")
        return {}

    def _reset_fault(self, args: ResetFaultArgs) -> dict:
        if self.fault_ramp is not None:  # cleared before the ramp ended: the rest of it at once
            self.fault_ramp = None
            self.driver.safe_state()
        self.fault = self.fault_cause = None
        self.cycle.fault_code = 0.0
        return {}

    def _set_controller(self, args: SetControllerArgs) -> dict:
        self._switch_controller(args.name, dict(args.params))
        return {"fields": list(self.fields), "fields_from_k": self.fields_from_k, "controller": self._controller_info}

    def _set_params(self, args: SetParamsArgs) -> dict:
        if self.state == "running":  # next_state let through safe keys only: changed live
            self._set_live_params(args.params)
            return {"controller": self._controller_info}
        self._switch_controller(self.controller_name, {**self.controller_params, **args.params})
        return {"fields": list(self.fields), "fields_from_k": self.fields_from_k, "controller": self._controller_info}

    def _job_begin(self, args: JobBeginArgs) -> dict:
        if self.job is not None:
            raise ProtocolError("bad_state", "an identification job is already running")
        self.job = LoopJob(args.shm, int(args.samples))
        return {}

    def _set_live_params(self, new: dict) -> None:
        params = {**self.controller_params, **new}
        try:
            self.controller.apply_live(validate_params(self.controller_name, params, where="args.params"))
        except StagehilError as exc:
            raise ProtocolError("bad_value", str(exc)) from None
        self.controller_params = params
        self._describe_controller()

    def _switch_controller(self, name: str, params: dict) -> None:
        old = (self.controller_name, self.controller_params)
        self.controller_name, self.controller_params = name, params
        try:
            self._build_controller()
        except StagehilError as exc:
            self.controller_name, self.controller_params = old
            raise ProtocolError("bad_value", str(exc)) from None

    def _close_job(self) -> None:
        if self.job is not None:
            self.job.close()
            self.job = None

    def close(self) -> None:
        """Outputs ramped to the safe value (not a step: the stage would ring), through the
        same hold cycle and limits as a stop, then the driver closed. Always closes."""
        try:
            n = max(1, int(STOP_RAMP_S / self.dt))
            row = np.empty(self.n_fields)
            u0 = self.hold_u
            if self.state != "fault":
                t0 = time.monotonic_ns()
                period_ns = self.dt * 1e9
                for j in range(1, n + 1):  # at the loop's own rate, on the clock (a sleep per sample would drag)
                    self.cycle.hold(self.k_now + j, u0 + (self.u_safe - u0) * j / n, row)
                    due = t0 + j * period_ns
                    while time.monotonic_ns() < due:
                        pass
        except Exception:  # the ramp failed (safety trip, driver): straight to the safe state below
            pass
        finally:
            try:
                self.rig.close()  # the safe state, then the driver closed
            finally:
                self._close_job()


@dataclass(frozen=True, slots=True)
class Handler:
    """How the loop carries out one command (:data:`HANDLERS`)."""

    args: type
    """Its typed arguments: the protocol's model (``stagehil.wire.commands.ARG_MODELS``) or the
    internal command's dataclass (``messages.INTERNAL_ARGS``), built from the call's dict."""
    run: Callable[[LoopState, Any], Any]
    """``run(state, args)``: does it; raises ``ProtocolError`` to refuse it, changing nothing."""
    transition: str | None = None
    """The protocol command whose row of the state table it follows (``next_state`` before it
    runs, the state after it in its result); None: it changes no state by the table."""
    while_job: bool = False
    """Accepted while an identification excitation plays."""


def _protocol(cmd: str, run, *, while_job: bool = False) -> Handler:
    return Handler(ARG_MODELS[cmd], run, transition=cmd, while_job=while_job)


def _internal(cmd: Internal, run, *, transition: str | None = None, while_job: bool = False) -> Handler:
    return Handler(INTERNAL_ARGS[cmd], run, transition=transition, while_job=while_job)


HANDLERS: dict[str, Handler] = {
    Internal.PEEK: _internal(Internal.PEEK, LoopState._peek, while_job=True),
    Internal.CONTROLLER: _internal(Internal.CONTROLLER, LoopState._controller, while_job=True),
    Internal.SHUTDOWN: _internal(Internal.SHUTDOWN, LoopState._shutdown, while_job=True),
    Internal.JOB_END: _internal(Internal.JOB_END, LoopState._job_end, while_job=True),
    Internal.LATCH_FAULT: _internal(Internal.LATCH_FAULT, LoopState._latch_fault, while_job=True),
    Internal.RELOAD_MODEL: _internal(Internal.RELOAD_MODEL, LoopState._reload_model),
    # the internal commands that stand for a protocol command in the state table
    Internal.LOAD: _internal(Internal.LOAD, LoopState._load, transition="load_reference"),
    Internal.JOB_BEGIN: _internal(Internal.JOB_BEGIN, LoopState._job_begin, transition="identify"),
    # the protocol's commands that reach the loop (load_reference and identify reach it as load
    # and job_begin: the service writes the shared memory first)
    "status": _protocol("status", LoopState._status),
    "start": _protocol("start", LoopState._start),
    "stop": _protocol("stop", LoopState._stop),
    "set_controller": _protocol("set_controller", LoopState._set_controller),
    "set_params": _protocol("set_params", LoopState._set_params),
    "estop": _protocol("estop", LoopState._estop, while_job=True),
    "reset_fault": _protocol("reset_fault", LoopState._reset_fault),
}
"""Command -> its handler: every command the loop takes."""

if not set(HANDLERS) <= set(COMMANDS) | set(Internal):
    raise AssertionError(f"HANDLERS names commands that are neither the protocol's nor internal: "
                         f"{sorted(set(HANDLERS) - set(COMMANDS) - set(Internal))}")


def loop_main(cfg: Config, conn, names: dict, parent_pid: int) -> None:
    """Entry point of the loop process (spawned by the service).

    ``names``: the shared-memory blocks (``ring``, ``ring_capacity``, ``trajectory``,
    ``trajectory_capacity``, ``stats``, the ``calls`` and ``replies`` mailboxes, the
    ``snapshot``). Sends
    one hello over ``conn`` (``{"ready": True, ...}`` or the reason it cannot run), then
    serves calls between cycles until told to stop; ``conn`` then carries only events.
    """
    stop = [False]

    def on_term(signum, frame):
        stop[0] = True

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C goes to the service, which stops us in order
    signal.signal(signal.SIGTERM, on_term)
    if not die_with_parent(parent_pid, signal.SIGTERM):
        return
    ring = TelemetryRing.attach(names["ring"], capacity=names["ring_capacity"], n_fields=MAX_FIELDS)
    traj = TrajectoryBuffer.attach(names["trajectory"], names["trajectory_capacity"])
    tables = LearnTables.attach(names["learn_tables"])
    stats_shm = shared_memory.SharedMemory(name=names["stats"])
    box_shm = [shared_memory.SharedMemory(name=names[key]) for key in ("calls", "replies", "snapshot")]
    calls, replies = (Mailbox(b.buf) for b in box_shm[:2])
    snapshot = LoopSnapshot(box_shm[2].buf)
    st = None
    try:
        with compile_lock():  # another daemon compiling into the same cache waits, or we do
            st = LoopState(cfg, ring, traj.array, send_event=conn.send, learn_tables=tables)
            st.warm_up()
        # Compiling leaves a large heap behind; collect it now and move what survives out of
        # the collector's reach, so no collection inside the loop walks it (realtime "auto"
        # also disables the collector; with "off" it stays on for what the loop allocates).
        gc.collect()
        gc.freeze()
        stats = TimingStats(st.dt, buffer=stats_shm.buf)
        st.stats = stats
        rt = realtime_setup(cfg.loop.realtime, cfg.loop.cpu, cfg.loop.priority)
    except Exception as exc:  # reported to the service, which exits with the code it calls for
        conn.send({"ready": False, "error": f"{type(exc).__name__}: {exc}", "restart_cannot_fix": restart_cannot_fix(exc)})
        if st is not None:
            st.close()
        for box in (calls, replies, snapshot):
            box.release()
        for block in (ring, traj, tables, *box_shm):
            block.close()
        stats_shm.close()
        return
    snapshot.write(st)
    conn.send({"ready": True, "realtime": rt, "controller": st._controller_info})

    every = max(1, int(round(1.0 / (COMMAND_POLL_HZ * st.dt))))
    cycle = st.cycle_fn
    pending = calls._hdr  # seq of the last call posted: one memory read to see a new one
    last = [calls.seq]
    base = [0]  # cycles run before the last restart of the engine (after an overrun fault)

    def cycle_fn(j: int) -> None:
        k = j + base[0]
        cycle(k)
        # A command is handled after this cycle's output is written, in what is left of the
        # period (typically 15-30 us of Python: the read and write of the next cycle stay on time).
        if k % every == 0 and pending[0] != last[0] and pending[0] != 0:
            seq, call = calls.take()
            last[0] = seq
            reply = st.dispatch(call)
            snapshot.write(st)  # before the reply: a status right after it sees what the command did
            replies.post(call.id, reply)
            if call.cmd == Internal.SHUTDOWN:
                stop[0] = True
        elif k % SNAPSHOT_EVERY == 0:
            snapshot.write(st)

    engine = LoopEngine(cycle_fn, period_s=st.dt, clock=MonotonicClock(), stats=stats,
                        overrun_fault_after=cfg.loop.max_consecutive_overruns)
    try:
        while not stop[0]:
            try:
                engine.run(until=lambda: stop[0], first_k=0)
            except LoopOverrunFault as exc:  # latch the fault, keep cycling with the outputs safe
                base[0] += engine.cycles
                st.enter_fault(f"overrun: {exc}", cause="overrun")
            else:
                base[0] += engine.cycles
    finally:
        realtime_restore()
        try:
            st.close()
        finally:
            ring.finish()
            stats.jitter_hist = stats.compute_hist = stats._jmv = stats._cmv = None
            for box in (calls, replies, snapshot):
                box.release()
            for block in (ring, traj, tables, *box_shm):
                block.close()
            try:
                stats_shm.close()
            except BufferError:
                pass
    # Everything this process holds is released above. Skipping the interpreter's teardown
    # (compiled-code and module finalisers: about 0.3 s) lets the process be gone within a
    # few hundred milliseconds of its parent, however the parent ended.
    os._exit(0)
