"""The PVs of `stagehil ioc` (caproto's asyncio server): imported only when the IOC runs, so
that ``stagehil`` works without the ``epics`` extra. The behaviour is described in
:mod:`stagehil.facility.ioc` and docs/epics.md."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Callable
from typing import TypeVar

import numpy as np
from caproto import AlarmSeverity, AlarmStatus, ChannelType
from caproto._data import CannotExceedLimits
from caproto.asyncio.server import Context
from caproto.server import (PVGroup, PvpropertyChar, PvpropertyDouble, PvpropertyInteger, PvpropertyString,
                            pvproperty)
from caproto._utils import get_server_address_list

from stagehil import log, systemd
from stagehil.facility.ioc import REF_MAX_POINTS, WAVEFORM_POINTS, WAVEFORM_S, resample
from stagehil.facility.moves import (ERROR_RMS_S, READBACK_S, STATES, MoveFeed, NotSettledError, error_rms_nm,
                                     move_trajectory, readback_um, wait_settled)
from stagehil.facility.session import Session
from stagehil.wire.client import Client, DaemonTimeout
from stagehil.wire.errors import CommandError
from stagehil.wire.replies import Status
from stagehil.wire.states import State

_log = log.get_logger("stagehil.facility.ioc")
T = TypeVar("T")

REQUEST_TIMEOUT_S = 1.0
"""How long one request waits for the daemon (s): a put that waits longer is refused (COMM)."""


class Refused(Exception):
    """A put the IOC refuses: the client's put fails, and the PV shows ``status``/``severity``."""

    def __init__(self, message: str, status=AlarmStatus.STATE):
        super().__init__(message)
        self.status = status


def _num(value, default=math.nan) -> float:
    return default if value is None else float(value)


class _RefusalAlarm:
    """A writable PV whose refused puts leave an alarm on it: a value caproto cannot convert to
    the PV's type or one outside its control limits (status WRITE, SOFT for a limit), and one
    the IOC or the daemon refuses (:class:`Refused`'s status). The client's put fails too, and
    nothing changes. The alarm stays until the PV's next accepted put."""

    async def write_from_dbr(self, *args, **kwargs):
        try:
            return await super().write_from_dbr(*args, **kwargs)
        except Exception as exc:
            await self.group.refused(self, exc)
            raise


class _Double(_RefusalAlarm, PvpropertyDouble):
    pass


class _Integer(_RefusalAlarm, PvpropertyInteger):
    pass


class _String(_RefusalAlarm, PvpropertyString):
    pass


class _Char(_RefusalAlarm, PvpropertyChar):
    pass


class StageIOC(PVGroup):
    """The PVs of one stage (docs/epics.md has the table)."""

    pos = pvproperty(value=0.0, name="pos", record="motor", dtype=_Double, precision=4, units="um",
                     alarm_group="pos", doc="the stage's position (motor record)")
    settle_time = pvproperty(value=0.02, name="pos:SettleTime", dtype=_Double, units="s", precision=3,
                             alarm_group="settle", doc="time within .RDBD after the ramp before .DMOV=1 (s of loop time)")
    state = pvproperty(value="disconnected", name="State", dtype=ChannelType.ENUM, enum_strings=list(STATES),
                       read_only=True, alarm_group="state")
    # Long text is a CHAR waveform (read it as a string with `caget -S`, pyepics `as_string=True`).
    fault = pvproperty(value="", name="Fault", dtype=ChannelType.CHAR, max_length=1024, read_only=True,
                       alarm_group="fault")
    fault_cause = pvproperty(value="", name="Fault:Cause", dtype=ChannelType.STRING, read_only=True,
                             alarm_group="fault")
    reset_fault = pvproperty(value=0, name="ResetFault", dtype=_Integer, alarm_group="reset")
    estop = pvproperty(value=0, name="Estop", dtype=_Integer, alarm_group="estop")
    controller = pvproperty(value="", name="Controller", dtype=_String, alarm_group="controller")
    controller_params = pvproperty(value="{}", name="Controller:Params", dtype=_Char, max_length=4096,
                                   alarm_group="params",
                                   doc="the controller's parameters as JSON; put a JSON object of those to change")
    # The loaded reference: a waveform of setpoints with its dt, or a built-in; start and stop.
    ref_setpoints = pvproperty(value=[0.0], name="Ref:Setpoints_um", dtype=_Double, max_length=REF_MAX_POINTS,
                               units="um", alarm_group="ref", doc="put: load these setpoints, Ref:Dt_s apart")
    ref_dt = pvproperty(value=1e-4, name="Ref:Dt_s", dtype=_Double, units="s", precision=6, alarm_group="ref_dt",
                        doc="the period of Ref:Setpoints_um (resampled to the loop's when it differs)")
    ref_builtin = pvproperty(value="", name="Ref:Builtin", dtype=_String, alarm_group="ref",
                             doc="put: load this built-in reference (NAME or NAME:key=value,...)")
    ref_duration = pvproperty(value=10.0, name="Ref:Duration_s", dtype=_Double, units="s", precision=3,
                              alarm_group="ref_dt", doc="the length of the next Ref:Builtin")
    ref_name = pvproperty(value="", name="Ref:Name", dtype=ChannelType.STRING, read_only=True, alarm_group="ref_ro")
    ref_samples = pvproperty(value=0, name="Ref:Samples", read_only=True, alarm_group="ref_ro")
    ref_remaining = pvproperty(value=0, name="Ref:Remaining", read_only=True, alarm_group="ref_ro")
    ref_start = pvproperty(value=0, name="Ref:Start", dtype=_Integer, alarm_group="ref_cmd")
    ref_stop = pvproperty(value=0, name="Ref:Stop", dtype=_Integer, alarm_group="ref_cmd")
    # The last completed run (the daemon's status.last_run).
    last_reference = pvproperty(value="", name="LastRun:Reference", dtype=ChannelType.STRING, read_only=True,
                                alarm_group="last")
    last_controller = pvproperty(value="", name="LastRun:Controller", dtype=ChannelType.STRING, read_only=True,
                                 alarm_group="last")
    last_ended_by = pvproperty(value="", name="LastRun:EndedBy", dtype=ChannelType.STRING, read_only=True,
                               alarm_group="last")
    last_rms_nm = pvproperty(value=0.0, name="LastRun:RMS_nm", units="nm", precision=2, read_only=True,
                             alarm_group="last")
    last_max_nm = pvproperty(value=0.0, name="LastRun:MaxAbs_nm", units="nm", precision=2, read_only=True,
                             alarm_group="last")
    last_samples = pvproperty(value=0, name="LastRun:Samples", read_only=True, alarm_group="last")
    last_json = pvproperty(value="", name="LastRun:Json", dtype=ChannelType.CHAR, max_length=4096, read_only=True,
                           alarm_group="last")
    error_rms_nm = pvproperty(value=0.0, name="Error:RMS_nm", units="nm", precision=2, read_only=True,
                              alarm_group="tel")
    jitter_p99_us = pvproperty(value=0.0, name="Loop:JitterP99_us", units="us", precision=2, read_only=True,
                               alarm_group="loop")
    jitter_max_us = pvproperty(value=0.0, name="Loop:JitterMax_us", units="us", precision=2, read_only=True,
                               alarm_group="loop")
    compute_p99_us = pvproperty(value=0.0, name="Loop:ComputeP99_us", units="us", precision=2, read_only=True,
                                alarm_group="loop")
    rate_hz = pvproperty(value=0.0, name="Loop:Rate_Hz", units="Hz", precision=1, read_only=True, alarm_group="loop")
    overruns = pvproperty(value=0, name="Loop:Overruns", read_only=True, alarm_group="loop")
    tel_t = pvproperty(value=[0.0], name="Tel:T_s", max_length=WAVEFORM_POINTS, units="s", read_only=True,
                       alarm_group="tel")
    tel_y = pvproperty(value=[0.0], name="Tel:Y_um", max_length=WAVEFORM_POINTS, units="um", read_only=True,
                       alarm_group="tel")
    tel_yd = pvproperty(value=[0.0], name="Tel:Yd_um", max_length=WAVEFORM_POINTS, units="um", read_only=True,
                        alarm_group="tel")
    tel_e = pvproperty(value=[0.0], name="Tel:E_nm", max_length=WAVEFORM_POINTS, units="nm", read_only=True,
                       alarm_group="tel")
    tel_u = pvproperty(value=[0.0], name="Tel:U_V", max_length=WAVEFORM_POINTS, units="V", read_only=True,
                       alarm_group="tel")

    def __init__(self, *, command: str, telemetry: str, curve, limits, velocity: float, tolerance: float,
                 settle_s: float, **kwargs):
        super().__init__(**kwargs)
        self.command_addr, self.telemetry_addr, self.curve = command, telemetry, curve
        self.limits, self.velocity0, self.tolerance0, self.settle0 = limits, velocity, tolerance, settle_s
        self.limits0 = limits  # from [safety] and --margin: .HLM/.LLM may narrow, never widen past these
        # The daemon link: the command and e-stop threads, the status cache and the telemetry
        # tap (connected at startup, in the server's event loop).
        self.session = Session(command, telemetry, curve=curve, timeout_s=REQUEST_TIMEOUT_S, name="stagehil-ioc")
        self.connected = False
        self.move_task: asyncio.Task | None = None
        self.feed = MoveFeed()  # what this IOC loaded for its moves, and the feeding of one
        # The alarm of the last refused put or failed move, (status, severity): it stays on {P}pos
        # until the next accepted put, as a record's alarm stays until it is processed again.
        self.put_alarm: tuple | None = None
        self.val_synced = False  # VAL set from the daemon since the last (re)connection
        self.on_bound = None  # called once the server's sockets are bound: returns {"ca_port", "tcp_port"}

    # -- the daemon's status ---------------------------------------------------------------------
    @property
    def status(self) -> Status | None:
        """The newest status the session has seen (None while the daemon is silent)."""
        return self.session.status

    async def refresh_status(self) -> Status | None:
        """A fresh status, shown in the PVs; None when the daemon does not answer."""
        try:
            await self.session.refresh()
        except DaemonTimeout:
            pass
        await self.show_status()
        return self.status

    async def show_status(self) -> None:
        """The PVs of the newest status (a reply never overwrites a newer one's: the cache is by
        request order)."""
        s = self.status
        if s is None:
            if self.connected or self.state.value != "disconnected":
                _log.warning("ioc.disconnected", command=self.command_addr)
                systemd.status(f"no daemon answers at {self.command_addr}")
            self.connected = False
            await self.state.write("disconnected", status=AlarmStatus.COMM, severity=AlarmSeverity.INVALID_ALARM)
            return
        if not self.connected:
            _log.info("ioc.connected", command=self.command_addr, state=s.state.value)
            systemd.status(f"serving {self.prefix}pos; daemon at {self.command_addr} {s.state}")
        self.connected = True
        fault = s.state == State.FAULT
        await _write_if(self.state, s.state.value, status=AlarmStatus.STATE if fault else AlarmStatus.NO_ALARM,
                        severity=AlarmSeverity.MAJOR_ALARM if fault else AlarmSeverity.NO_ALARM)
        await _write_if(self.fault, s.fault or "")
        await _write_if(self.fault_cause, (s.fault_cause or "")[:39])
        await _write_if(self.controller, s.controller.name[:39])
        await _write_if(self.controller_params, _params_json(s.controller.params))
        lp = s.loop
        await _write_if(self.jitter_p99_us, _num(lp.jitter_us.p99))
        await _write_if(self.jitter_max_us, _num(lp.jitter_us.max))
        await _write_if(self.compute_p99_us, _num(lp.compute_us.p99))
        await _write_if(self.rate_hz, float(lp.rate_hz))
        await _write_if(self.overruns, int(lp.overruns))
        ref = s.reference
        await _write_if(self.ref_name, ((ref.name if ref else None) or "")[:39])
        await _write_if(self.ref_samples, ref.samples if ref else 0)
        await _write_if(self.ref_remaining, ref.remaining if ref else 0)
        await self._show_motion(s)
        last = s.last_run
        if last is not None:
            await _write_if(self.last_reference, (last.reference or "")[:39])
            await _write_if(self.last_controller, (last.controller or "")[:39])
            await _write_if(self.last_ended_by, last.ended_by if last.end_state != State.FAULT
                            else f"fault: {last.fault_cause}"[:39])
            await _write_if(self.last_rms_nm, _num(last.rms_error_um) * 1000.0)
            await _write_if(self.last_max_nm, _num(last.max_abs_error_um) * 1000.0)
            await _write_if(self.last_samples, last.tracked_samples)
            await _write_if(self.last_json, json.dumps(last.to_json(), sort_keys=True)[:4095])

    async def _show_motion(self, s: Status) -> None:
        """.DMOV/.MOVN while no move of this IOC runs: moving while the daemon plays a trajectory
        of another origin, done otherwise (what a restarted IOC shows of a run it did not start)."""
        if self.move_task is not None and not self.move_task.done():
            return
        f = self.pos.field_inst
        moving = self.feed.foreign_motion(s)
        await _write_if(f.motor_is_moving, int(moving))
        await _write_if(f.done_moving_to_value, int(not moving))

    # -- background tasks ------------------------------------------------------------------------
    @pos.startup
    async def pos(self, instance, async_lib):
        f = self.pos.field_inst
        lo, hi = self.limits
        await self.pos.write_metadata(lower_ctrl_limit=lo, upper_ctrl_limit=hi, units="um", precision=4)
        for readback in (f.user_readback_value, f.dial_readback_value):  # what ophyd's EpicsMotor reads
            await readback.write_metadata(units="um", precision=4)  # no limits: a readback is never refused
        for field, value in ((f.user_low_limit, lo), (f.user_high_limit, hi), (f.dial_low_limit, lo),
                             (f.dial_high_limit, hi), (f.velocity, self.velocity0), (f.max_velocity, 10 * self.velocity0),
                             (f.retry_deadband, self.tolerance0), (f.engineering_units, "um"),
                             (f.display_precision, 4), (f.done_moving_to_value, 1), (f.motor_is_moving, 0),
                             (f.motor_step_size, 1e-4)):
            await field.write(value)
        await self.settle_time.write(self.settle0)
        self.session.connect()
        ports = self.on_bound() if self.on_bound is not None else {}
        _log.info("ioc.ready", prefix=self.prefix, command=self.command_addr, **ports)
        where = f" on CA port {ports['ca_port']}" if ports else ""
        systemd.ready(status=f"serving {self.prefix}pos{where}; connecting to the daemon at {self.command_addr}")
        asyncio.create_task(self._status_loop())
        asyncio.create_task(self._readback_loop())
        asyncio.create_task(self._waveform_loop())

    async def _status_loop(self):
        """Every status the session's poll brings (5 a second; once a second while the daemon
        is silent), into the PVs."""
        async for _ in self.session.statuses():
            await self.show_status()

    async def _readback_loop(self):
        """RBV (the mean of the last 5 ms of y) at 20 Hz, and its alarm: COMM while the daemon
        is silent, STATE in fault."""
        while True:
            await asyncio.sleep(0.05)
            rows = self.session.tap.last(READBACK_S)
            rbv = readback_um(rows) if self.connected else None
            if rbv is not None:
                await self._show_readback(rbv)
                if not self.val_synced and self.status is not None:
                    # (Re)connected: VAL shows where the stage is sent (the setpoint it holds,
                    # or where it rests when idle), not this IOC's last put or its default.
                    running = self.status.state in (State.RUNNING, State.STOPPING)
                    await self.pos.write(float(rows["yd_um"][-1]) if running else rbv, verify_value=False)
                    self.val_synced = True
            elif not self.connected:
                self.val_synced = False
            severity = AlarmSeverity.NO_ALARM
            status = AlarmStatus.NO_ALARM
            if not self.connected:
                severity, status = AlarmSeverity.INVALID_ALARM, AlarmStatus.COMM
            elif self.status and self.status.state == State.FAULT:
                severity, status = AlarmSeverity.MAJOR_ALARM, AlarmStatus.STATE
            elif self.put_alarm is not None:
                status, severity = self.put_alarm
            alarm = self.pos.alarm
            if (alarm.severity, alarm.status) != (severity, status):
                await alarm.write(status=status, severity=severity)

    async def _show_readback(self, rbv: float | None) -> None:
        """.RBV and .DRBV (what ophyd's EpicsMotor reads)."""
        f = self.pos.field_inst
        if rbv is not None and rbv != f.user_readback_value.value:
            await f.user_readback_value.write(rbv)
            await f.dial_readback_value.write(rbv)

    async def _waveform_loop(self):
        """The last second of telemetry as waveforms at 5 Hz, and Error:RMS_nm (0 while no row
        of the last second is tracked: a fault's)."""
        tap = self.session.tap
        while True:
            await asyncio.sleep(0.2)
            rows = tap.last(max(WAVEFORM_S, ERROR_RMS_S))
            if len(rows) == 0:
                continue
            shown = rows.last(round(WAVEFORM_S / tap.dt))
            step = max(1, int(math.ceil(len(shown) / WAVEFORM_POINTS)))
            d = shown.where(slice(None, None, step)).last(WAVEFORM_POINTS)
            await self.tel_t.write(d["t"].tolist())
            await self.tel_yd.write(d["yd_um"].tolist())
            await self.tel_y.write(d["y_um"].tolist())
            await self.tel_e.write((d["e_um"] * 1000.0).tolist())
            await self.tel_u.write(d["u_v"].tolist())
            rms_nm = error_rms_nm(rows.last(round(ERROR_RMS_S / tap.dt)))
            await self.error_rms_nm.write(rms_nm if math.isfinite(rms_nm) else 0.0)

    # -- refused and accepted puts ---------------------------------------------------------------
    async def refused(self, instance, exc: Exception) -> None:
        """A put to ``instance`` was refused (see :class:`_RefusalAlarm`): its alarm says why
        until its next accepted put (on ``{P}pos`` the readback loop keeps it: :attr:`put_alarm`)."""
        if isinstance(exc, Refused):
            status = exc.status
        elif isinstance(exc, CannotExceedLimits):
            status = AlarmStatus.SOFT
        else:  # a value that does not convert to the PV's type
            status = AlarmStatus.WRITE
        _log.warning("ioc.put_refused", pv=getattr(instance, "pvname", instance.name), error=str(exc))
        if instance is self.pos:
            self.put_alarm = (status, AlarmSeverity.MINOR_ALARM)
        await instance.alarm.write(status=status, severity=AlarmSeverity.MINOR_ALARM)

    async def accepted(self, instance) -> None:
        """A put to ``instance`` was accepted: the alarm of an earlier refusal goes."""
        if instance is self.pos:
            self.put_alarm = None
        if instance.alarm.severity != AlarmSeverity.NO_ALARM:
            await instance.alarm.write(status=AlarmStatus.NO_ALARM, severity=AlarmSeverity.NO_ALARM)

    # -- the positioner --------------------------------------------------------------------------
    @pos.putter
    async def pos(self, instance, value):
        value = float(value)
        lo, hi = self.limits
        f = self.pos.field_inst
        if not math.isfinite(value) or not lo <= value <= hi:
            raise Refused(f"{value} um is outside the soft limits {lo}..{hi} um", AlarmStatus.SOFT)
        status = await self.refresh_status()
        if status is None:
            raise Refused(f"no daemon answers at {self.command_addr}", AlarmStatus.COMM)
        if status.state == State.FAULT:
            raise Refused(f"the daemon is in fault ({status.fault}): put 1 to ResetFault first")
        if status.state == State.STOPPING:
            raise Refused("the daemon is stopping: wait for idle")
        if self.feed.foreign_motion(status):
            raise Refused("the daemon is playing a trajectory this IOC did not load: wait for its end, "
                          "or put 1 to Ref:Stop")
        previous = self.move_task
        if previous is not None and not previous.done():
            self.feed.stop_requested = True  # the running move stops feeding; this one goes on from its end
            await asyncio.wait([previous])
        # The task first, with no await before it: from here on the status loop sees a move
        # under way and leaves .DMOV alone (it would set it back to 1 in the gap otherwise).
        self.move_task = asyncio.create_task(self._move(value))
        self.val_synced = True
        await f.done_moving_to_value.write(0)
        await f.motor_is_moving.write(1)
        await f.direction_of_travel.write(1 if value >= f.user_readback_value.value else 0)
        await self.accepted(instance)
        return value

    @pos.fields.user_high_limit.putter
    async def _hlm_put(fields, instance, value):
        await fields.parent.group.narrow_limits(high=float(value))
        return value

    @pos.fields.user_low_limit.putter
    async def _llm_put(fields, instance, value):
        await fields.parent.group.narrow_limits(low=float(value))
        return value

    async def narrow_limits(self, *, low: float | None = None, high: float | None = None) -> None:
        """.HLM/.LLM puts: the soft limits may be narrowed (or widened back) within those from
        ``[safety]`` and ``--margin``, never past them."""
        lo, hi = self.limits
        lo = lo if low is None else low
        hi = hi if high is None else high
        lo0, hi0 = self.limits0
        if not (math.isfinite(lo) and math.isfinite(hi) and lo0 <= lo < hi <= hi0):
            raise Refused(f"soft limits {lo}..{hi} um: they must satisfy {lo0} <= LLM < HLM <= {hi0} um "
                          "([safety] and --margin)", AlarmStatus.SOFT)
        self.limits = (lo, hi)
        f = self.pos.field_inst
        await self.pos.write_metadata(lower_ctrl_limit=lo, upper_ctrl_limit=hi)
        await f.dial_low_limit.write(lo)
        await f.dial_high_limit.write(hi)

    @pos.fields.velocity.putter
    async def _velo_put(fields, instance, value):
        return _positive("pos.VELO", value, "um/s")

    @pos.fields.retry_deadband.putter
    async def _rdbd_put(fields, instance, value):
        return _positive("pos.RDBD", value, "um")

    @settle_time.putter
    async def settle_time(self, instance, value):
        value = _positive("pos:SettleTime", value, "s")
        await self.accepted(instance)
        return value

    @pos.fields.stop.putter
    async def _stop_put(fields, instance, value):
        ioc = fields.parent.group
        if value:
            ioc.feed.stop_requested = True
        return 0

    async def _move(self, target: float) -> None:
        f = self.pos.field_inst
        ok = False
        try:
            ok = await self._drive(target)
        except Exception as exc:  # noqa: BLE001 - a move that fails ends with DMOV=1 and an alarm
            _log.warning("ioc.move_failed", target=target, error=f"{type(exc).__name__}: {exc}")
        finally:
            await f.motor_is_moving.write(0)
            if not ok:
                self.put_alarm = (AlarmStatus.STATE, AlarmSeverity.MAJOR_ALARM)
                await self.pos.alarm.write(status=AlarmStatus.STATE, severity=AlarmSeverity.MAJOR_ALARM)
            await f.done_moving_to_value.write(1)

    async def _drive(self, target: float) -> bool:
        """Feed the move (:class:`stagehil.facility.moves.MoveFeed`), then wait for it to settle; True
        when it did. A stopped move ends where its feed stopped: VAL says so. Before .DMOV goes
        back to 1, .RBV shows the rows that settled it (the readback loop goes on from newer ones)."""
        f = self.pos.field_inst
        status = await self.session.refresh()
        dt = status.loop.dt
        last = self.session.tap.last(READBACK_S)
        start_um = self.feed.start_um(status, last)
        settle_s = float(self.settle_time.value)
        trajectory = move_trajectory(start_um, target, velocity_um_s=float(f.velocity.value), settle_s=settle_s, dt=dt)
        since_k = float(last["k"][-1]) if len(last) else -1.0
        end_um = await self.feed.feed(trajectory, dt, idle=status.state == State.IDLE, session=self.session)
        if end_um != target:
            await self.pos.write(end_um, verify_value=False)
        try:
            settled = await wait_settled(self.session, end_um, since_k, dt=dt,
                                         tolerance_um=float(f.retry_deadband.value), settle_s=settle_s)
        except NotSettledError as exc:
            _log.warning("ioc.not_settled", target=end_um, why=str(exc))
            return False
        await self._show_readback(readback_um(settled.last(round(READBACK_S / dt))))
        return True

    # -- the daemon's other verbs ----------------------------------------------------------------
    @estop.putter
    async def estop(self, instance, value):
        if value:
            try:
                await self.session.estop()
            except DaemonTimeout as exc:
                raise Refused(str(exc), AlarmStatus.COMM) from None
            self.feed.stop_requested = True
            await self.accepted(instance)
            await self.refresh_status()
        return 0

    @reset_fault.putter
    async def reset_fault(self, instance, value):
        if value:
            await self._command(instance, lambda c: c.reset_fault())
            self.feed.forget()  # the daemon is idle, at its safe output
        return 0

    @controller.putter
    async def controller(self, instance, value):
        await self._command(instance, lambda c: c.set_controller(str(value)))
        return str(value)

    @controller_params.putter
    async def controller_params(self, instance, value):
        try:
            params = json.loads(value)
        except ValueError as exc:
            raise Refused(f"Controller:Params takes a JSON object, e.g. {{\"surface_hz\": 150}}: {exc}",
                          AlarmStatus.WRITE) from None
        if not isinstance(params, dict) or not params:
            raise Refused("Controller:Params takes a JSON object of at least one parameter", AlarmStatus.WRITE)
        result = await self._command(instance, lambda c: c.set_params(params))
        return _params_json(result.controller.params)

    @ref_setpoints.putter
    async def ref_setpoints(self, instance, value):
        y_um = np.asarray(value, dtype=np.float64)
        status = self.status
        if status is None:
            raise Refused(f"no daemon answers at {self.command_addr}", AlarmStatus.COMM)
        loop_dt = float(status.loop.dt)
        try:
            setpoints = resample(y_um, dt_s=float(self.ref_dt.value), to_dt_s=loop_dt)
        except ValueError as exc:
            raise Refused(str(exc), AlarmStatus.WRITE) from None
        await self._command(instance, lambda c: c.load_setpoints(setpoints, loop_dt))
        self.feed.forget()  # a trajectory, not a move of this IOC
        return value

    @ref_dt.putter
    async def ref_dt(self, instance, value):
        value = _positive("Ref:Dt_s", value, "s")
        await self.accepted(instance)
        return value

    @ref_duration.putter
    async def ref_duration(self, instance, value):
        value = _positive("Ref:Duration_s", value, "s")
        await self.accepted(instance)
        return value

    @ref_builtin.putter
    async def ref_builtin(self, instance, value):
        duration_s = float(self.ref_duration.value)
        await self._command(instance, lambda c: c.load_builtin(str(value), duration_s=duration_s))
        self.feed.forget()
        return str(value)

    @ref_start.putter
    async def ref_start(self, instance, value):
        if value:
            if self.move_task is not None and not self.move_task.done():
                raise Refused("a move of {P}pos is under way: wait for .DMOV=1, or put 1 to .STOP")
            await self._command(instance, lambda c: c.start())
            self.feed.forget()
        return 0

    @ref_stop.putter
    async def ref_stop(self, instance, value):
        if value:
            self.feed.stop_requested = True  # a move of this IOC stops feeding too
            await self._command(instance, lambda c: c.stop())
            self.feed.forget()
        return 0

    async def _command(self, instance, request: Callable[[Client], T]) -> T:
        """``request(client)`` in the session's command thread, for a put to ``instance``: a
        refusal (the daemon's error, or no daemon) is a :class:`Refused` with the daemon's
        message; then the status is read anew."""
        try:
            result = await self.session.run(request)
        except CommandError as exc:
            raise Refused(str(exc)) from None
        except DaemonTimeout as exc:
            raise Refused(str(exc), AlarmStatus.COMM) from None
        await self.accepted(instance)
        await self.refresh_status()
        return result


def _positive(name: str, value, unit: str) -> float:
    """A put that must be a finite number > 0 (a move's velocity, tolerance, settle time)."""
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise Refused(f"{name} must be > 0 {unit}, got {value}", AlarmStatus.WRITE)
    return value


def _params_json(params: dict) -> str:
    return json.dumps(params, sort_keys=True)


async def _write_if(prop, value, **alarm) -> None:
    """Write ``value`` (and the alarm) only when it changed: no monitor traffic for nothing."""
    same = prop.value == value or (isinstance(value, float) and isinstance(prop.value, float)
                                   and math.isnan(value) and math.isnan(prop.value))
    if same and (not alarm or (prop.alarm.status, prop.alarm.severity) == (alarm["status"], alarm["severity"])):
        return
    await prop.write(value, verify_value=False, **alarm)  # not through the putter: no command


def _reserve_a_free_port(ctx: Context):
    """With ``EPICS_CA_SERVER_PORT=0``: a UDP port no one else holds, for the server's searches
    (and its first TCP try), held by a socket of ours until caproto's own is bound beside it
    (both with ``SO_REUSEADDR``), so that the port is never free in between; None otherwise.

    Channel Access finds a server by a UDP search to its port, and servers on one host share
    the port (``SO_REUSEPORT``), each datagram going to one of them: two IOCs on one port, one
    of them the IOC a user runs, would each miss the other's searches. A port the system picks
    is no one else's. The port is in the ``ioc.ready`` log line (``ca_port``)."""
    import socket

    if ctx.ca_server_port != 0:
        return None
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("0.0.0.0", 0))
    ctx.ca_server_port = sock.getsockname()[1]
    return sock


def serve(*, prefix: str, command: str, telemetry: str, curve, limits, velocity: float, tolerance: float,
          settle_s: float) -> None:
    """Run the IOC until interrupted (caproto's asyncio server, interfaces from
    ``EPICS_CAS_INTF_ADDR_LIST``, port from ``EPICS_CA_SERVER_PORT``; 0: a free one, logged)."""
    ioc = StageIOC(prefix=prefix, command=command, telemetry=telemetry, curve=curve, limits=limits,
                   velocity=velocity, tolerance=tolerance, settle_s=settle_s)
    _log.info("ioc.start", prefix=prefix, command=command, telemetry=telemetry, pvs=len(ioc.pvdb))
    reservation = None

    async def main() -> None:
        nonlocal reservation
        ctx = Context(ioc.pvdb, get_server_address_list())  # in the loop it runs in (caproto's queues)
        reservation = _reserve_a_free_port(ctx)

        def bound() -> dict:
            if reservation is not None:  # caproto's own UDP socket now holds the port
                reservation.close()
            return {"ca_port": ctx.ca_server_port, "tcp_port": ctx.port}

        ioc.on_bound = bound
        await ctx.run()

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        pass
    finally:
        if reservation is not None:
            reservation.close()
        ioc.session.close()
