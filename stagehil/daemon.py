"""`stagehil run`: the daemon, as two processes.

- The **loop process** owns the driver, the controller and the trajectory. It runs the
  fixed-rate ``LoopEngine`` with real-time set-up and does nothing else: no sockets, no
  serialisation, no logging while it runs. Every cycle writes one telemetry row into a
  shared-memory ``TelemetryRing``. Each millisecond it polls a pipe for a command.
- The **service process** (the one systemd starts) owns the ZeroMQ command socket (REP),
  the telemetry publisher (PUB: ``tel`` batches and ``tel.json``), systemd notification and
  the logs. It validates every request (``stagehil.protocol``) before the loop sees it, so
  bad input never costs the loop a cycle.

The loop's states are ``protocol.TRANSITIONS``: idle (outputs held) -> running (tracking,
with a ramp-in from where the stage is; at the end it holds the last setpoint) -> stopping
(ramp-out over ``STOP_RAMP_S``) -> idle; any -> fault on estop, a safety fault or an overrun
fault, latched until ``reset_fault``. SIGTERM: outputs ramped to the safe value, sockets
closed, exit 0.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np

from stagehil import log, protocol, systemd
from stagehil.config import Config, load_config
from stagehil.errors import StagehilError
from stagehil.safety import SafetyFault

STOP_RAMP_S = 0.2  # ramp from the last setpoint's voltage to the hold voltage
COMMAND_POLL_HZ = 1000.0
RING_SECONDS = 5.0  # telemetry the ring holds: the publisher must drain it within this
MAX_FIELDS = 24  # ring width: the base fields plus any controller's own
SHUTDOWN = "__shutdown__"
RELOAD_MODEL = "__reload_model__"  # internal: after an identify job, use the new model
JOB_BUSY_OK = frozenset({"status", "estop", SHUTDOWN})


# -- the loop process ---------------------------------------------------------------------


class LoopState:
    """The loop process's state: trajectory, controller, and the command handler."""

    def __init__(self, cfg: Config, ring):
        from stagehil.cycle import Cycle
        from stagehil.daq import create_driver
        from stagehil.control import ControllerContext
        from stagehil.hysteresis import load_model_if_any

        self.cfg = cfg
        self.dt = cfg.period_s
        self.ring = ring
        self.driver = create_driver(cfg.driver.name, cfg.driver.options)
        self.caps = self.driver.capabilities()
        self.model = load_model_if_any(cfg.model_path)
        self._context = lambda: ControllerContext.from_config(cfg, self.model, self.caps)
        self._Cycle = Cycle
        self.controller_name = cfg.controller.name
        self.controller_params = dict(cfg.controller.params)
        self.driver.open(self.dt, (cfg.io.ai_channel,), (cfg.io.ao_channel,))
        self._build_controller()
        self.state = "idle"
        self.fault = None
        self.reference_name = None
        self.traj = None  # padded setpoints of the loaded reference
        self.k_ref = 0
        self.n_ref = 0
        self.hold_u = cfg.safety.u_min_v
        self.y_last = self.cycle.read_position()
        self.ramp = None  # (k_start, n, u_from) while stopping
        self.engine = None
        self.k_now = -1  # the cycle index, continuous over the daemon's life
        self.job = None  # an identification job: plays buf[0] open loop, records buf[1]

    def _build_controller(self) -> None:
        from stagehil.control import create_controller

        self.controller = create_controller(self.controller_name, self.controller_params, self._context())
        self.cycle = self._Cycle.from_config(self.cfg, driver=self.driver, controller=self.controller)
        self.fields = self.cycle.fields
        self.n_fields = len(self.fields)
        if self.n_fields > MAX_FIELDS:
            raise StagehilError(f"controller {self.controller_name!r} has too many telemetry fields")

    # The cycle: called by the engine once per period. Allocation-light, no logging.
    def cycle_fn(self, k: int) -> None:
        self.k_now = k
        row = self.ring.row(k)[: self.n_fields]
        try:
            self._cycle(k, row)
        except SafetyFault as exc:  # outputs are already in the safe state (Cycle did it)
            self.enter_fault(str(exc))
            row[:] = np.nan
            row[0], row[1] = k * self.dt, k
        self.ring.commit(k)

    def _cycle(self, k: int, row: np.ndarray) -> None:
        if self.state == "running":
            j = self.k_ref
            self.cycle.step(k, self.traj[j : j + 3], row)
            if j < self.n_ref - 1:
                self.k_ref = j + 1
            self.hold_u = row[5]
            self.y_last = row[3]
        elif self.job is not None and not self.job["done"]:
            job = self.job
            i = job["i"]
            buf = job["buf"]
            buf[1, i] = self.cycle.hold(k, buf[0, i], row)  # y read before u[i] is written
            job["i"] = i + 1
            if i + 1 == job["n"]:
                job["done"] = True
                self.hold_u = buf[0, i]
        else:
            u = self.hold_u
            if self.state == "stopping":
                k0, n, u_from = self.ramp
                x = (k - k0) / n
                if x >= 1.0:
                    self.state = protocol.after_event("stopping", "done")
                    u = self.hold_u = self.cfg.safety.u_min_v
                else:
                    u = u_from + (self.cfg.safety.u_min_v - u_from) * x
            self.y_last = self.cycle.hold(k, u, row)

    def handle(self, cmd: str, args: dict, setpoints) -> Any:
        """One validated command from the service process; returns the result or raises ProtocolError."""
        if cmd == "status":
            return self.status()
        if cmd == SHUTDOWN:
            return None
        if self.job is not None and not self.job["done"] and cmd not in JOB_BUSY_OK and not cmd.startswith("__"):
            raise protocol.ProtocolError(
                "bad_state", f"identification in progress ({100 * self.job['i'] / self.job['n']:.0f} %): "
                f"command {cmd} must wait until status.job.done"
            )
        if cmd == "__job_clear__":
            self._close_job()
            return self.status()
        if cmd == RELOAD_MODEL:
            from stagehil.hysteresis import KPModel

            self._close_job()
            self.model = KPModel.load(args["path"])
            self._build_controller()
            return self.status()
        after = protocol.next_state(self.state, cmd, append=args.get("append"), keys=list(args.get("params", {})),
                                    safe_keys=frozenset(self.controller.safe_keys))
        extra: dict[str, Any] = {}
        if cmd == "load_reference":
            extra["appended"] = self._load(args, setpoints)
        elif cmd == "start":
            if self.traj is None:
                raise protocol.ProtocolError("bad_state", "no reference loaded: send load_reference first")
            self._start()
            extra["k_start"] = self.k_now + 1
        elif cmd == "stop":
            self.ramp = (self.k_now + 1, max(1, int(STOP_RAMP_S / self.dt)), self.hold_u)
        elif cmd == "estop":
            if self.job is not None:
                self.job["done"], self.job["aborted"] = True, True
            self.driver.safe_state()
            self.hold_u = self.cfg.safety.u_min_v
            self.fault = "estop: outputs in the safe state; send reset_fault to clear"
        elif cmd == "reset_fault":
            self.fault = None
        elif cmd == "set_params" and self.state == "running":  # next_state allowed only safe keys
            from stagehil.control import validate_params

            params = {**self.controller_params, **args["params"]}
            try:
                self.controller.apply_live(validate_params(self.controller_name, params, where="args.params"))
            except StagehilError as exc:
                raise protocol.ProtocolError("bad_value", str(exc)) from None
            self.controller_params = params
        elif cmd in ("set_controller", "set_params"):
            name = args.get("name", self.controller_name)
            params = args.get("params", {}) if cmd == "set_controller" else {**self.controller_params, **args["params"]}
            old = (self.controller_name, self.controller_params)
            self.controller_name, self.controller_params = name, params
            try:
                self._build_controller()
            except StagehilError as exc:
                self.controller_name, self.controller_params = old
                raise protocol.ProtocolError("bad_value", str(exc)) from None
        elif cmd == "identify":
            self._start_job(args)
        self.state = after
        return self.status() | extra

    def _load(self, args: dict, setpoints) -> int:
        """Replace or extend the trajectory; returns the samples added. Nothing changes on error."""
        from stagehil.reference import Reference, parse_reference

        limits = dict(y_min_um=self.cfg.safety.y_min_um, y_max_um=self.cfg.safety.y_max_um)
        if args.get("builtin"):
            ref = parse_reference(args["builtin"], dt_s=self.dt, duration_s=args.get("duration") or 10.0)
            yd = np.asarray(ref.yd_um)
            protocol.check_trajectory(yd, self.dt, **limits, loop_dt_s=self.dt)
            name = args["builtin"]
        else:
            protocol.check_trajectory(setpoints, args["dt"], **limits, loop_dt_s=self.dt)
            yd = np.asarray(setpoints, dtype=np.float64)
            name = "binary"
            if args.get("append") and self.traj is not None:
                # Running: the new samples follow the last one loaded (the padding is replaced).
                whole = np.concatenate((self.traj[: self.n_ref], yd))
                self.traj, self.n_ref = np.concatenate((whole, np.full(2, whole[-1]))), whole.size
                self._ref = Reference(name=self._ref.name, dt_s=self.dt, yd_um=whole, params={})
                return int(yd.size)
        self._ref = Reference(name=name, dt_s=self.dt, yd_um=yd, params={})
        self.reference_name = name
        self.traj = np.concatenate((yd, np.full(2, yd[-1])))
        self.n_ref = yd.size
        self.k_ref = 0
        return int(yd.size)

    def _start(self) -> None:
        from stagehil.reference import with_ramp_in

        ref = with_ramp_in(self._ref, float(self.y_last), ramp_s=min(0.2, 0.5 * self._ref.duration_s))
        self.traj = ref.padded(2)
        self.n_ref = ref.yd_um.size
        self.k_ref = 0
        self.controller.reset()
        self.cycle.safety.reset(self.hold_u)

    def _start_job(self, args: dict) -> None:
        from multiprocessing import shared_memory

        shm = shared_memory.SharedMemory(name=args["_shm"])
        buf = np.ndarray((2, args["_n"]), dtype=np.float64, buffer=shm.buf)
        self.job = {"name": "identify", "shm": shm, "buf": buf, "i": 0, "n": int(args["_n"]), "done": False, "aborted": False}

    def _close_job(self) -> None:
        if self.job is not None:
            self.job["buf"] = None
            self.job["shm"].close()
            self.job = None

    def enter_fault(self, why: str) -> None:
        self.driver.safe_state()
        self.state, self.fault = "fault", why
        self.hold_u = self.cfg.safety.u_min_v

    def status(self) -> dict:
        """The `status` result of docs/protocol.md (the service adds `telemetry` and `limits`)."""
        engine = self.engine
        stats = engine.stats if engine else None
        empty = {"p50": None, "p99": None, "p999": None, "max": None}
        reference = None
        if self.traj is not None:
            remaining = self.n_ref - 1 - self.k_ref if self.state == "running" else 0
            reference = {"name": self.reference_name, "samples": self.n_ref, "dt": self.dt,
                         "duration_s": self.n_ref * self.dt, "remaining": max(0, remaining)}
        return {
            "state": self.state,
            "controller": {"name": self.controller_name, "params": self.controller.params.model_dump(),
                           "fields": list(self.controller.fields), "safe_keys": sorted(self.controller.safe_keys),
                           "values": self.controller.telemetry()},
            "reference": reference,
            "fault": self.fault,
            "job": None if self.job is None else {
                "name": self.job["name"], "progress": self.job["i"] / self.job["n"],
                "done": self.job["done"], "aborted": self.job["aborted"],
            },
            "loop": {"rate_hz": self.cfg.loop.rate_hz, "dt": self.dt,
                     "cycles": engine.cycles if engine else 0,
                     "overruns": stats.overruns if stats else 0,
                     "jitter_us": stats.summary("jitter") if stats and stats.cycles else empty,
                     "compute_us": stats.summary("compute") if stats and stats.cycles else empty},
            "fields": list(self.fields),
        }


def loop_main(config_path: str, conn, ring_name: str, capacity: int) -> None:
    """Entry point of the loop process (spawned)."""
    from stagehil.loop import (
        LoopEngine, LoopOverrunFault, MonotonicClock, TelemetryRing, TimingStats, realtime_restore, realtime_setup,
    )

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service process decides when to stop
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    ring = TelemetryRing.attach(ring_name, capacity=capacity, n_fields=MAX_FIELDS)
    try:
        cfg = load_config(config_path)
        st = LoopState(cfg, ring)
        rt = realtime_setup(cfg.loop.realtime, cfg.loop.cpu, cfg.loop.priority)
    except Exception as exc:  # reported to the service process, which exits 2 or 1
        conn.send({"ready": False, "error": f"{type(exc).__name__}: {exc}", "usage": isinstance(exc, ValueError)})
        ring.close()
        return
    conn.send({"ready": True, "realtime": rt, "fields": list(st.fields), "status": st.status()})
    every = max(1, int(round(1.0 / (COMMAND_POLL_HZ * st.dt))))
    stopping = [False]
    cycle = st.cycle_fn
    poll, recv, send = conn.poll, conn.recv, conn.send
    base = [0]  # cycles run before the last restart of the engine (after an overrun fault)

    def cycle_fn(j: int) -> None:
        k = j + base[0]
        if k % every == 0 and poll():
            msg = recv()
            try:
                result = st.handle(msg["cmd"], msg["args"], msg.get("setpoints"))
                send({"ok": True, "result": result})
            except protocol.ProtocolError as exc:
                send({"ok": False, "code": exc.code, "message": exc.message})
            except StagehilError as exc:
                send({"ok": False, "code": "bad_value", "message": str(exc)})
            if msg["cmd"] == SHUTDOWN:
                stopping[0] = True
        cycle(k)

    engine = LoopEngine(cycle_fn, period_s=st.dt, clock=MonotonicClock(), stats=TimingStats(st.dt),
                        overrun_fault_after=cfg.loop.max_consecutive_overruns)
    st.engine = engine
    try:
        while not stopping[0]:
            try:
                engine.run(until=lambda: stopping[0])
            except LoopOverrunFault as exc:  # latch the fault, keep cycling with the outputs safe
                base[0] += engine.cycles
                st.enter_fault(f"overrun: {exc}")
    finally:
        realtime_restore()
        try:
            _ramp_to_safe(st)
        finally:
            st.driver.safe_state()
            st.driver.close()
            ring.finish()
            ring.close()


def _ramp_to_safe(st: LoopState) -> None:
    """Outputs ramped to the safe value over STOP_RAMP_S (not a step: the stage would ring),
    through the same hold cycle, limits and position check as the loop's own stop."""
    n = max(1, int(STOP_RAMP_S / st.dt))
    row = np.empty(st.n_fields)
    u0, u1 = st.hold_u, st.cfg.safety.u_min_v
    for j in range(1, n + 1):
        try:
            st.cycle.hold(st.k_now + j, u0 + (u1 - u0) * j / n, row)
        except SafetyFault:
            return  # the cycle already put the outputs in the safe state
        time.sleep(st.dt)


# -- the service process ------------------------------------------------------------------


class Service:
    """ZeroMQ sockets, the telemetry publisher and systemd notification around the loop process."""

    def __init__(self, cfg: Config, config_path: Path):
        import zmq

        from stagehil.loop import TelemetryRing

        self.cfg = cfg
        self.log = log.get_logger("daemon")
        self.capacity = int(RING_SECONDS * cfg.loop.rate_hz)
        self.ring = TelemetryRing.create(capacity=self.capacity, n_fields=MAX_FIELDS)
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=loop_main, args=(str(config_path), child, self.ring.name, self.capacity),
                                name="stagehil-loop", daemon=False)
        self.zctx = zmq.Context()
        self.rep = self.zctx.socket(zmq.REP)
        self.pub = self.zctx.socket(zmq.PUB)
        for s in (self.rep, self.pub):
            s.setsockopt(zmq.LINGER, 0)
        self.pub.setsockopt(zmq.SNDHWM, 10_000)
        self.zmq = zmq
        self.stop_requested = False
        self.read_count = 0
        self.seq = 0
        self.dropped = 0
        self.fields: list[str] = []
        self.last_state = "idle"
        self.job = None  # (signal, shared memory, method, out path, fitting thread, result holder)
        self.job_result = None

    def start(self) -> dict:
        self.proc.start()
        if not self.conn.poll(120.0):  # the first start compiles numba kernels
            raise StagehilError("the loop process did not come up within 120 s")
        hello = self.conn.recv()
        if not hello["ready"]:
            raise (ValueError if hello.get("usage") else RuntimeError)(hello["error"])
        self.fields = hello["fields"]
        self.rep.bind(self.cfg.command.bind)
        self.pub.bind(self.cfg.telemetry.pub)
        self.read_count = self.ring.rows_written
        return hello

    def _forward(self, cmd: str, args: dict, setpoints=None) -> dict:
        self.conn.send({"cmd": cmd, "args": args, "setpoints": setpoints})
        if not self.conn.poll(2.0):
            raise protocol.ProtocolError("internal", "the loop did not answer within 2 s")
        return self.conn.recv()

    def handle_request(self, frames: list[bytes]) -> list[bytes]:
        try:
            req = protocol.decode_request(frames)
        except protocol.ProtocolError as exc:
            return protocol.encode_reply_error(exc.code, exc.message)
        args = req.args.model_dump(exclude_none=True)
        if req.cmd == "identify":
            if self.job is not None:
                return protocol.encode_reply_error("bad_state", "an identification job is already running")
            args = self._prepare_job(args)
        reply = self._forward(req.cmd, args, None if req.setpoints is None else np.array(req.setpoints))
        if not reply["ok"]:
            return protocol.encode_reply_error(reply["code"], reply["message"])
        result = reply["result"]
        if isinstance(result, dict) and result.get("state") != self.last_state:
            self.last_state = result.get("state")
            systemd.status(f"{self.last_state}: controller {result['controller']['name']}, reference {(result.get('reference') or {}).get('name')}")
        if isinstance(result, dict) and "fields" in result:
            result["job_result"] = self.job_result
            self.fields = result.pop("fields")
            t, s = self.cfg.telemetry, self.cfg.safety
            result["telemetry"] = {"pub": t.pub, "fields": self.fields, "seq": self.seq, "batch_hz": t.batch_hz,
                                   "json_hz": t.json_hz, "dropped": self.dropped}
            result["limits"] = {"y_min_um": s.y_min_um, "y_max_um": s.y_max_um, "u_min_v": s.u_min_v, "u_max_v": s.u_max_v,
                                "max_bytes": protocol.DEFAULT_MAX_BYTES, "max_samples": protocol.DEFAULT_MAX_SAMPLES}
        return protocol.encode_reply_ok(result)

    def _prepare_job(self, args: dict) -> dict:
        """The excitation goes to the loop through shared memory; the fit happens here, later."""
        from multiprocessing import shared_memory

        from stagehil.identify import identification_signal

        signal_ = identification_signal(self.cfg)
        n = signal_.u_v.size
        shm = shared_memory.SharedMemory(create=True, size=16 * n)
        buf = np.ndarray((2, n), dtype=np.float64, buffer=shm.buf)
        buf[0] = signal_.u_v
        buf[1] = np.nan
        out = args.get("out")
        path = Path(out) if out and Path(out).is_absolute() else (self.cfg._resolve(Path(out)) if out else self.cfg.model_path)
        self.job = {"signal": signal_, "shm": shm, "buf": buf, "method": args.get("method"), "path": path, "thread": None, "holder": {}}
        self.job_result = {"state": "collecting", "samples": n, "duration_s": n * self.cfg.period_s, "model_path": str(path)}
        return {"_shm": shm.name, "_n": n}

    def poll_job(self) -> None:
        """Advance the identification job: collecting (loop) -> fitting (thread here) -> reload."""
        import threading

        from stagehil.identify import fit_identification

        job = self.job
        if job["thread"] is None:
            reply = self._forward("status", {})
            info = reply["result"]["job"] if reply["ok"] else None
            if info is None or not info["done"]:
                if info is not None:
                    self.job_result["progress"] = info["progress"]
                return
            if info["aborted"]:
                self.job_result = {"state": "aborted", "model_path": str(job["path"])}
                self._end_job(reload=False)
                return
            y = job["buf"][1].copy()

            def fit():
                try:
                    job["holder"]["result"] = fit_identification(self.cfg, job["signal"], y, method=job["method"], out_path=job["path"])
                except Exception as exc:  # reported in status.job_result, never kills the service
                    job["holder"]["error"] = f"{type(exc).__name__}: {exc}"

            job["thread"] = threading.Thread(target=fit, name="identify-fit", daemon=True)
            job["thread"].start()
            self.job_result["state"] = "fitting"
        elif not job["thread"].is_alive():
            holder = job["holder"]
            if "error" in holder:
                self.job_result = {"state": "failed", "error": holder["error"]}
                self._end_job(reload=False)
            else:
                self.job_result = {"state": "done", **holder["result"]}
                self.log.info("identify.done", model=holder["result"]["model_path"],
                              validation_max_error_pct=holder["result"]["validation"]["max_error_pct"])
                self._end_job(reload=True)

    def _end_job(self, *, reload: bool) -> None:
        job, self.job = self.job, None
        self._forward(RELOAD_MODEL, {"path": str(job["path"])}) if reload else self._forward("__job_clear__", {})
        job["shm"].close()
        job["shm"].unlink()

    def publish(self, json_every: int) -> None:
        got = self.ring.read_since(self.read_count)
        self.dropped += got.dropped
        n = got.rows.shape[0]
        if n == 0:
            return
        rows = got.rows[:, : len(self.fields)]
        dt = self.cfg.period_s
        for frames in (protocol.encode_telemetry(self.seq, got.start, dt, got.start * dt, self.fields, rows),):
            self.pub.send_multipart(frames, copy=False)
        self.seq += 1
        for msg in protocol.encode_telemetry_json(self.fields, rows, json_every):
            self.pub.send_multipart(msg)
        self.read_count = got.start + n

    def serve(self) -> None:
        zmq = self.zmq
        poller = zmq.Poller()
        poller.register(self.rep, zmq.POLLIN)
        batch_s = 1.0 / self.cfg.telemetry.batch_hz
        json_every = max(1, int(round(self.cfg.loop.rate_hz / self.cfg.telemetry.json_hz)))
        wd = systemd.watchdog_interval_s()
        next_batch = next_wd = next_job = time.monotonic()
        last_rows = self.ring.rows_written
        while not self.stop_requested:
            if poller.poll(timeout=max(0.0, (next_batch - time.monotonic()) * 1000.0)):
                self.rep.send_multipart(self.handle_request(self.rep.recv_multipart()))
            now = time.monotonic()
            if now >= next_batch:
                self.publish(json_every)
                next_batch = now + batch_s
            if wd and now >= next_wd:
                rows = self.ring.rows_written
                if rows > last_rows and self.proc.is_alive():  # pet only while the loop advances
                    systemd.watchdog()
                last_rows, next_wd = rows, now + wd / 2
            if self.job is not None and now >= next_job:
                self.poll_job()
                next_job = now + 0.25
            if not self.proc.is_alive():
                raise StagehilError("the loop process died")

    def shutdown(self) -> None:
        systemd.stopping()
        try:
            if self.proc.is_alive():
                self._forward(SHUTDOWN, {})
                self.proc.join(timeout=3.0)
        finally:
            if self.proc.is_alive():
                self.proc.terminate()
                self.proc.join(1.0)
            self.rep.close(0)
            self.pub.close(0)
            self.zctx.term()
            self.ring.close()
            self.ring.unlink()


def run_daemon(config_path: Path) -> int:
    """The foreground daemon; returns the exit code (0 after SIGTERM)."""
    cfg = load_config(config_path)
    service = Service(cfg, config_path)
    logger = service.log

    def on_signal(signum, frame):
        service.stop_requested = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        hello = service.start()
        logger.info("daemon.ready", command=cfg.command.bind, telemetry=cfg.telemetry.pub,
                    driver=cfg.driver.name, controller=cfg.controller.name, realtime=hello["realtime"])
        systemd.ready(f"loop at {cfg.loop.rate_hz:g} Hz on {cfg.driver.name}, controller {cfg.controller.name}")
        service.serve()
    finally:
        service.shutdown()
        logger.info("daemon.stopped")
    return 0

