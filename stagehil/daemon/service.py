"""The service process: the ZeroMQ sockets, the telemetry publisher, jobs and systemd
notification, around the loop process.

It answers every request within milliseconds and drains the telemetry ring without pause,
whatever a request contains and whatever the loop is doing:

- each request is decoded and checked here (``stagehil.wire.protocol``) before the loop sees it;
  anything that goes wrong while handling it becomes an error reply with a code, logged once
  (:meth:`Service.handle_request` never raises);
- a call to the loop carries an id and waits at most :data:`CALL_TIMEOUT_S` of the loop's
  running time (a busy machine that holds the loop back does not fail the command), publishing
  telemetry while it waits; a late reply is recognised by its id and dropped (calls and
  replies go through shared-memory mailboxes, events through the pipe: ``messages``);
- trajectories are written into shared memory here, so the loop is told only their length;
- ``status`` is built here from what the loop keeps in shared memory (a snapshot of its
  state and counters, its timing histograms, the telemetry ring): it never waits for the
  loop, which the kernel's RT throttling can stop for 50 ms;
- the identification fit runs in a worker process (``jobs``);
- a serial amplifier (``[amplifier]``) is talked to from its own thread (``amplifier``):
  connected and checked before the loop starts, put safe on a loop fault, an estop, a
  run's stop and at shutdown, its status polled; a silent one never delays a reply; its
  link lost latches fault ``amplifier`` in the loop (``[amplifier] on_link_lost``, default
  ``"fault"``: :meth:`Service._watch_amplifier`);
- with CURVE (``[command] curve_secret_key``), pyzmq's ZAP handler runs in a thread of this
  process (``stagehil.wire.auth.AuthServer``), started before the sockets bind: only allow-listed
  client keys complete a handshake, so a refused client's request never reaches
  :meth:`Service.handle_request`; refusals are logged once per key, rate-limited.

The process ends when asked to (SIGTERM, SIGINT) or when the loop process has died, which
is a runtime failure (exit 1, systemd restarts it).
"""

from __future__ import annotations

import datetime
import os
import time
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any

import numpy as np

from stagehil import log, systemd
from stagehil.errors import ConfigError, StagehilError, UnavailableError
from stagehil.numerics.reference import BUILTINS
from stagehil.wire.commands import (DEFAULT_BUILTIN_DURATION_S, DEFAULT_MAX_BYTES, DEFAULT_MAX_SAMPLES, Request,
                                    check_trajectory, decode_request)
from stagehil.wire.errors import ProtocolError
from stagehil.wire.replies import RESULTS, Status, encode_reply_error, encode_reply_ok
from stagehil.wire.states import State, next_state
from stagehil.wire.telemetry import TOPIC_TEL, encode_batch

from stagehil.daemon.jobs import IdentifyJob
from stagehil.daemon.loopproc import MAX_FIELDS, LoopSnapshot, loop_main
from stagehil.daemon.messages import Call, Event, Internal, Mailbox, Reply
from stagehil.daemon.requests import check_request
from stagehil.daemon.runs import Run, RunLog
from stagehil.daemon.startup import CheckedConfig, keep_off_cpus
from stagehil.daemon.trajectory import TrajectoryBuffer

CALL_TIMEOUT_S = 2.0  # of the loop's own CPU time: a healthy loop answers within a millisecond or two of it
CALL_LIMIT_S = 30.0  # of wall clock, whatever the loop's CPU time: a loop that is stopped (SIGSTOP, D state)
CPU_POLL_S = 0.05  # past CALL_TIMEOUT_S, how often the loop's CPU time is read again
HELLO_TIMEOUT_S = 120.0  # the loop process's start: imports, driver open, warm-up (a cold JIT cache)
RING_SECONDS = 5.0  # telemetry the ring holds: the publisher must drain it within this
JOB_POLL_S = 0.1
PUBLISH_SLICE_S = 0.005  # while waiting for the loop, publish at least this often
# A status reply is reused for this long (s): 50 clients polling at 100 Hz then cost one status
# build a millisecond, not 5000 a second (bench/daemon.py, scenario load). Any other command
# drops it, so a client always sees the effect of its own command.
STATUS_REUSE_S = 0.001
MAXMSGSIZE_SLACK = 1 << 20  # bytes past the protocol's max_bytes at which libzmq drops the peer
REPLY_POLL_S = 0.0001  # how often a waiting call looks in the reply mailbox
_EMPTY_TIMING = {"p50": None, "p99": None, "p999": None, "max": None}
_LOOP_BOOKKEEPING = frozenset({"fields", "fields_from_k", "state_k"})  # what a loop result tells the service only
_BUILTIN_NAMES = list(BUILTINS)


class LoopProcessError(StagehilError, RuntimeError):
    """The loop process failed to start or died: a runtime failure (restarting may help)."""


class LoopTimeout(StagehilError, TimeoutError):
    """The loop did not answer a call in time (the daemon goes on; the call is an ``internal`` error)."""


class Service:
    """The sockets, the publisher, the jobs; :meth:`start_loop` spawns the loop process."""

    def __init__(self, checked: CheckedConfig):
        import zmq

        from stagehil.workflows.identify import identification_signal  # imported before READY, not at the first identify
        from stagehil.runtime.loop import TimingStats

        self._identification_signal = identification_signal
        self._TimingStats = TimingStats
        self.cfg = cfg = checked.cfg
        self.log = log.get_logger("daemon")
        from stagehil import __version__

        # what a recording of this daemon says it came from (status.daemon)
        self.identity = {"version": __version__, "pid": os.getpid(),
                         "config": None if cfg.source is None else str(cfg.source),
                         "model": checked.model_path, "driver": cfg.driver.name,
                         "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        self.zmq = zmq
        self.zctx = zmq.Context()
        self.rep = self.zctx.socket(zmq.REP)
        self.pub = self.zctx.socket(zmq.PUB)
        for s in (self.rep, self.pub):
            s.setsockopt(zmq.LINGER, 0)
        self.pub.setsockopt(zmq.SNDHWM, 10_000)
        # libzmq itself refuses (and disconnects) a frame far past the protocol's limit, before
        # it is in memory whole; one just past it is still read and answered with too_large.
        self.rep.setsockopt(zmq.MAXMSGSIZE, DEFAULT_MAX_BYTES + MAXMSGSIZE_SLACK)
        self.dt = cfg.period_s
        self.stop_requested = False
        self.proc = None
        self.conn = None
        self.ring = self.trajectory = self.stats = self._stats_shm = None
        self.calls = self.replies = self.snapshot = None
        self._box_shm: list = []
        self._reply_seen = 0
        self._next_id = 0
        self.stale_replies = 0
        self.fields: list[str] = []
        self._layouts: list[tuple[int, list[str]]] = []  # (first cycle, fields) of layouts still to come
        self.read_count = 0
        self.seq = 0
        self.dropped = 0
        self.last_state = "idle"
        self.command_endpoint, self.telemetry_endpoint = cfg.command.bind, cfg.telemetry.pub  # until bound
        self._state_k = 0  # the first cycle of last_state, as the loop said (its state_k)
        self.controller_info: dict = {}  # the loop's controller description (by revision)
        self.fault_text: str | None = None  # what latched the fault, from the loop's replies and events
        self.fault_cause: str | None = None  # and its cause (stagehil.runtime.safety.FAULT_CAUSES)
        self.reference_name: str | None = None
        self._n_src: int | None = 0  # samples the loop holds, as its replies said (None: ask it)
        self.job: IdentifyJob | None = None
        self.job_result: dict | None = None
        self._signal = None
        self._json_every = max(1, int(round(cfg.loop.rate_hz / cfg.telemetry.json_hz)))
        self._batch_s = 1.0 / cfg.telemetry.batch_hz
        self._next_batch = self._next_job = time.monotonic()
        self._status_reply: tuple[float, list[bytes]] | None = None  # (when built, the encoded reply)
        self._wd = systemd.watchdog_interval_s()
        self._next_wd = time.monotonic()
        self._wd_rows = -1
        self.amplifier = None
        self._amp_losses_latched = 0  # the supervisor's link losses the loop has latched a fault for
        if cfg.amplifier is not None:
            from stagehil.daemon.amplifier import AmplifierSupervisor

            self.amplifier = AmplifierSupervisor(cfg, logger=self.log)
        self.recorder = None  # the daemon's own recorder (stagehil.daemon.recorder), made in start_loop
        self.runs = RunLog()  # the runs followed until their rows are all drained (runs.Run)
        self.last_run: dict | None = None  # status.last_run: the last completed run's result
        self._recording_run: Run | None = None  # the run the recorder was told began (and not yet ended)
        self._in_call = False  # a call to the loop is in flight: drained rows are held (RunLog.hold)
        self._publishing = False
        self.auth = None
        if checked.curve is not None:
            from stagehil.wire.auth import AuthServer

            self.auth = AuthServer(self.zctx, checked.curve, logger=self.log)

    # -- start-up --------------------------------------------------------------------------

    def bind(self) -> None:
        """Bind the command and telemetry sockets; an address in use is an ``UnavailableError``.

        With CURVE, the ZAP handler starts first and the sockets are CURVE servers before they
        bind; without it, a command socket on a non-loopback address is refused
        (``ConfigError``, as ``check_config`` does), before anything binds."""
        from stagehil.wire import auth

        zmq = self.zmq
        auth.check_exposure(self.cfg)
        if self.cfg.command.curve and self.auth is None:
            raise ConfigError("[command] curve_secret_key is set but its keys were not loaded (build the service "
                              "from check_config)")
        if self.auth is not None:
            self.auth.start()
            self.auth.secure(self.rep, auth.COMMAND_DOMAIN)
            if self.cfg.telemetry.curve:
                self.auth.secure(self.pub, auth.TELEMETRY_DOMAIN)
        if auth.telemetry_exposed(self.cfg):
            self.log.warning("telemetry.unauthenticated", pub=self.cfg.telemetry.pub,
                             hint="not a loopback address and [telemetry] curve is off: anyone who can reach it can "
                                  "read the telemetry (not send commands)")
        for sock, address, key in ((self.rep, self.cfg.command.bind, "command.bind"),
                                   (self.pub, self.cfg.telemetry.pub, "telemetry.pub")):
            try:
                sock.bind(address)
            except zmq.ZMQError as exc:
                if exc.errno == zmq.EADDRINUSE:
                    raise UnavailableError(
                        f"{key} = {address!r}: address already in use (another stagehil daemon or another "
                        "program holds it); stop that one or give this config another address"
                    ) from None
                raise ConfigError(f"{key} = {address!r}: cannot bind it ({exc})") from None
        # What was bound, which is what clients reach: port 0 (or *) in the config is the port the
        # system picked, a wildcard host reads as 0.0.0.0.
        self.command_endpoint = self.rep.getsockopt_string(zmq.LAST_ENDPOINT)
        self.telemetry_endpoint = self.pub.getsockopt_string(zmq.LAST_ENDPOINT)

    def create_shared(self, *, max_samples: int = DEFAULT_MAX_SAMPLES) -> dict:
        """The shared memory the loop attaches to: the telemetry ring, the trajectory buffer,
        the timing histograms. Returns their names (what ``loop_main`` takes)."""
        from stagehil.runtime.loop import TelemetryRing

        ring_capacity = int(RING_SECONDS * self.cfg.loop.rate_hz)
        self.ring = TelemetryRing.create(capacity=ring_capacity, n_fields=MAX_FIELDS)
        self.trajectory = TrajectoryBuffer.create(max_samples)
        self._stats_shm = shared_memory.SharedMemory(create=True, size=self._TimingStats(self.dt).nbytes)
        self.stats = self._TimingStats(self.dt, buffer=self._stats_shm.buf)  # a reader of the loop's histograms
        self._box_shm = [shared_memory.SharedMemory(create=True, size=size)
                         for size in (Mailbox.SIZE, Mailbox.SIZE, LoopSnapshot.NBYTES)]
        self.calls, self.replies = (Mailbox(b.buf) for b in self._box_shm[:2])
        self.snapshot = LoopSnapshot(self._box_shm[2].buf)
        return {"ring": self.ring.name, "ring_capacity": ring_capacity, "trajectory": self.trajectory.name,
                "trajectory_capacity": self.trajectory.capacity, "stats": self._stats_shm.name,
                "calls": self._box_shm[0].name, "replies": self._box_shm[1].name, "snapshot": self._box_shm[2].name}

    def start_loop(self) -> dict | None:
        """Connect the amplifier if there is one, create the shared memory, spawn the loop
        process and wait for its hello.

        Returns the hello, or None when a stop was requested meanwhile. Raises
        ``UnavailableError``/``ConfigError`` when the loop cannot run this config on this
        machine (restarting cannot help), the amplifier driver's error when it cannot be
        brought to its checked, safe state, and :class:`LoopProcessError` otherwise.
        """
        import multiprocessing as mp

        cfg = self.cfg
        if self.amplifier is not None:  # before anything drives the DAQ output
            self.amplifier.start()
        names = self.create_shared()
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=loop_main, args=(cfg, child, names, os.getpid()), name="stagehil-loop")
        self.proc.start()
        child.close()
        deadline = time.monotonic() + HELLO_TIMEOUT_S
        while not self.conn.poll(0.1):
            if self.stop_requested:
                return None
            if not self.proc.is_alive():
                raise LoopProcessError(f"the loop process exited (code {self.proc.exitcode}) before it was ready")
            if time.monotonic() > deadline:
                raise LoopProcessError(f"the loop process was not ready within {HELLO_TIMEOUT_S:g} s")
        hello = self.conn.recv()
        if not hello["ready"]:
            raise (UnavailableError if hello["restart_cannot_fix"] else LoopProcessError)(
                f"the loop cannot run: {hello['error']}")
        self._keep_off(set(hello["realtime"]["cpu_affinity"]))
        self.controller_info = hello["controller"]
        self.fields = list(self.controller_info["layout"])
        self.last_state = self.snapshot.read()["state"]
        self.read_count = self.ring.rows_written
        if cfg.recorder is not None:  # after the loop: its outputs are safe before anything else starts
            from stagehil.daemon.recorder import RecorderLink

            self.recorder = RecorderLink(self.zctx, cfg, self.log)
            try:
                self.recorder.start()
            except OSError as exc:
                raise ConfigError(f"[recorder] dir = {cfg.recorder.dir}: the daemon's recorder cannot start ({exc}); "
                                  "give a directory this service may write, or remove [recorder]") from None
        return hello

    def _keep_off(self, loop_cpus: set[int]) -> None:
        """Every thread of this process off the loop's CPUs (``startup.keep_off_cpus``). Measured:
        a service sharing the loop's CPU in the slices RT throttling leaves it doubled the loop's
        overruns while it worked."""
        cpus = keep_off_cpus(loop_cpus)
        if cpus is not None:
            self.log.info("daemon.cpus", service=sorted(cpus), loop=sorted(loop_cpus))

    # -- talking to the loop ---------------------------------------------------------------

    def _call(self, cmd: str, args: dict | None = None, *, timeout_s: float | None = None) -> Reply:
        """Post one call and wait for *its* reply (publishing meanwhile); others are dropped.

        The wait is bounded by ``timeout_s`` (default :data:`CALL_TIMEOUT_S`) of the loop
        process's own CPU time, not of the wall clock, and by :data:`CALL_LIMIT_S` of wall clock
        in any case. A loop that has run that long since the call without answering it is stuck;
        one that a busy machine has not let run (realtime "off" beside other work, a page fault
        on a swapping machine) has not had its chance, and its command must not fail for that.
        Where the loop's CPU time cannot be read (not Linux, no loop process) the wall clock
        counts."""
        timeout_s = CALL_TIMEOUT_S if timeout_s is None else timeout_s
        self._next_id += 1
        cid = self._next_id
        # Rows from here on may already be this command's (a start's first, a stop's ramp): the
        # runs get them once its reply is taken in (at the next publish outside a call).
        self.runs.hold(self.ring.rows_written)
        self._in_call = True
        try:
            pid = self.proc.pid if self.proc is not None else None
            cpu0 = process_cpu_s(pid)
            self.calls.post(cid, Call(cid, str(cmd.value if isinstance(cmd, Internal) else cmd), dict(args or {})))
            t0 = time.monotonic()
            deadline = t0 + timeout_s
            replies = self.replies
            while True:
                seq = replies.seq
                if seq == cid:
                    self._reply_seen = cid
                    return replies.take()[1]
                if seq not in (0, self._reply_seen):  # the answer to a call that had timed out
                    self._reply_seen = seq
                    self.stale_replies += 1
                now = time.monotonic()
                if now > deadline:
                    cpu = process_cpu_s(pid)
                    ran_s = now - t0 if cpu is None or cpu0 is None else cpu - cpu0
                    if ran_s >= timeout_s or now - t0 >= CALL_LIMIT_S:
                        raise LoopTimeout(
                            f"the loop did not answer {cmd} within {timeout_s:g} s of its own running time "
                            f"({now - t0:.1f} s here; status.loop.cycles shows whether it still cycles); the command "
                            "may still take effect")
                    deadline = now + CPU_POLL_S  # the machine held the loop back: give it its time
                if self.proc is not None and not self.proc.is_alive():
                    raise LoopProcessError(f"the loop process died (exit code {self.proc.exitcode})")
                self._publish_if_due()
                time.sleep(REPLY_POLL_S)
        finally:
            self._in_call = False

    def _forward(self, cmd: str, args: dict | None = None) -> dict:
        """The result of a call, or its refusal raised as a ``ProtocolError``."""
        reply = self._call(cmd, args)
        self._drain_events()  # what the loop did before it answered is taken in first, in its order
        if not reply.ok:
            raise ProtocolError(reply.code, reply.message)
        result = reply.result
        if isinstance(result, dict):
            self._adopt(result)
        return result

    def _adopt(self, result: dict) -> None:
        """Take what a loop result says about the state, the controller, the trajectory and the
        telemetry layout. A result older than an event taken in already (``state_k``: the events
        the loop sent around its reply are drained first) says nothing of the state and fault."""
        state_k = result.get("state_k")
        stale = state_k is not None and 0 <= state_k < self._state_k
        if "controller" in result:
            self.controller_info = result["controller"]
        if "reference" in result:
            self._n_src = (result["reference"] or {}).get("samples", 0)
            self.reference_name = (result["reference"] or {}).get("name")
        if "fault" in result and not stale:
            self.fault_text = result["fault"]
            self.fault_cause = result.get("fault_cause")
        if "fields_from_k" in result and "fields" in result and \
                list(result["fields"]) != (self._layouts[-1][1] if self._layouts else self.fields):
            self._layouts.append((result["fields_from_k"], list(result["fields"])))
        state = result.get("state")
        if state is not None and state != self.last_state and not stale:
            self._set_state(state, state_k)
            ctl = (result.get("controller") or {}).get("name")
            systemd.status(f"{state}: controller {ctl}" if ctl else state)
        if "k_start" in result:  # a run began (and any run before it ended: _set_state)
            run = self.runs.current
            if run is not None:  # its end was never reported (cannot happen: events are drained first)
                run.end("idle", int(result["k_start"]), None, None)
            run = Run(k_start=int(result["k_start"]), reference=self.reference_name,
                      controller=self.controller_info.get("name"))
            self.runs.begin(run)
            if stale and self.last_state in ("idle", "fault"):  # a fault event came in before this reply
                run.end(self.last_state, self._state_k, self.fault_text, self.fault_cause)
        if "k_stop" in result and self.runs.runs:  # the latest run's, even if a fault ended it meanwhile
            run = self.runs.runs[-1]
            if run.k_stop is None and run.k_start <= result["k_stop"]:
                run.k_stop = int(result["k_stop"])

    def _set_state(self, state: str, state_k: int | None) -> None:
        """The loop is in ``state`` from cycle ``state_k`` on (None or -1: not said), as a reply
        or an event says; an older report than the one taken in already is ignored. A run
        that leaves running/stopping for idle or fault ends here, at ``state_k``."""
        if state == self.last_state:
            return
        if state_k is not None and state_k >= 0:
            if state_k < self._state_k:
                return
            self._state_k = int(state_k)
        else:  # every row written so far precedes the new state's effect, or is its first
            state_k = self.ring.rows_written
        old, self.last_state = self.last_state, state
        run = self.runs.current
        if run is not None and old in ("running", "stopping") and state in ("idle", "fault"):
            run.end(state, int(state_k), self.fault_text, self.fault_cause)

    def _watch_amplifier(self) -> None:
        """With ``[amplifier] on_link_lost = "fault"``: a link loss the supervisor counted and
        the loop has not latched yet becomes fault ``amplifier`` (``Internal.LATCH_FAULT``). Reads a
        counter under a lock no serial call holds; the call to the loop is one like any other.
        A loop that does not answer is asked again at the next turn of the service loop."""
        amp = self.amplifier
        if amp is None or amp.on_link_lost != "fault":
            return
        losses, error = amp.link_losses()
        if losses <= self._amp_losses_latched:
            return
        message = (f"amplifier: the link to {amp.name} on {amp.amp.device_id()} was lost ({error}); the outputs went to "
                   "the safe state. Reconnect it (status.amplifier.state ok), then send reset_fault")
        try:
            self._forward(Internal.LATCH_FAULT, {"cause": "amplifier", "message": message})
        except LoopTimeout as exc:
            self.log.warning("amplifier.fault_not_latched", error=str(exc), hint="asked again at the service's next turn")
            return
        self._amp_losses_latched = losses

    def _on_event(self, event: Event) -> None:
        if event.kind == "fault":
            self.fault_text, self.fault_cause = event.message, event.cause or "error"
            self.log.warning("loop.fault", fault=event.message, cause=self.fault_cause)
            systemd.status(f"fault: {event.message}")
            # An estop asked already; a lost link is put safe by the reconnect (open() zeroes the
            # setpoints), and asking now would only time out on it.
            if self.amplifier is not None and self.fault_cause not in ("estop", "amplifier"):
                self.amplifier.request_safe_state(f"loop fault ({self.fault_cause})")
        elif event.kind == "done":
            self.log.info("loop.stopped")
            if self.amplifier is not None:
                self.amplifier.request_safe_state("run stopped")
        elif event.kind == "job_done" and self.job is not None:
            self.job.collected = True
            self.job.aborted = event.message == "aborted"
        if event.state:
            self._set_state(event.state, event.k)

    # -- requests --------------------------------------------------------------------------

    def handle_request(self, frames: list) -> list[bytes]:
        """The reply frames for one request's frames. Never raises: whatever goes wrong is an
        error reply with its code (``internal`` for a failure of the daemon, logged once).
        A command that changes the state is logged once when it succeeds, with its origin
        (``_origin``: read from the received frame then, not for every status poll)."""
        cmd = "?"
        try:
            req = decode_request(frames)
            cmd = req.cmd
            if cmd != "status":
                self._status_reply = None
            elif self._status_reply is not None and time.monotonic() - self._status_reply[0] < STATUS_REUSE_S:
                return self._status_reply[1]
            reply = encode_reply_ok(self._dispatch(req))
            if cmd == "status":
                self._status_reply = (time.monotonic(), reply)
            else:
                extra = {} if req.setpoints is None else {"samples": int(req.setpoints.shape[0])}
                self.log.info("command", cmd=cmd, origin=_origin(frames[0]), args=req.args.model_dump(exclude_none=True),
                              **extra)
            return reply
        except ProtocolError as exc:
            return encode_reply_error(exc.code, exc.message)
        except LoopTimeout as exc:
            self.log.warning("request.timeout", cmd=cmd, error=str(exc))
            return encode_reply_error("internal", str(exc))
        except Exception as exc:
            self.log.error("request.failed", cmd=cmd, error=f"{type(exc).__name__}: {exc}", exc_info=True)
            return encode_reply_error("internal", f"{cmd} failed in the daemon: {type(exc).__name__}: {exc}")

    def _dispatch(self, req: Request) -> Any:
        """The result of ``req`` as its reply model (``stagehil.wire.replies.RESULTS``)."""
        cmd = req.cmd
        args = req.args.model_dump(exclude_none=True)
        if self.job is not None and cmd not in ("status", "estop"):
            raise ProtocolError(
                "bad_state", f"identification in progress ({self.job.state}): command {cmd} must wait until "
                "status.job_result.state is done, failed or aborted (estop aborts it)")
        check_request(req)
        if cmd == "status":
            return self.status()
        if self.amplifier is not None:
            if cmd != "estop":  # a link lost is latched before the command; an estop never waits for that
                self._watch_amplifier()
            down = self.amplifier.link_down() if self.amplifier.on_link_lost == "fault" else None
            if cmd == "reset_fault" and down is not None:
                # Refused rather than let through and latched again at the next turn: the state
                # stays fault throughout (no idle in between for a client to act on or a run to
                # start in), and the reply says what to do.
                raise ProtocolError(
                    "bad_state", f"the amplifier's link is still lost ({down}): reset_fault is accepted once it "
                    "reconnects (status.amplifier.state ok; the daemon retries at every status poll); or set "
                    "[amplifier] on_link_lost = \"warn\" to run without it supervised")
        if cmd == "load_reference":
            return self._load_reference(req, args)
        if cmd == "estop" and self.amplifier is not None:  # first, whatever the loop answers
            self.amplifier.request_safe_state("estop")
        if cmd == "identify":
            return self._identify(args)
        result = self._forward(cmd, args)
        if "controller" in result:
            result["controller"] = self._public_controller(result["controller"])
        return RESULTS[cmd].model_validate({k: v for k, v in result.items() if k not in _LOOP_BOOKKEEPING})

    @staticmethod
    def _public_controller(info: dict) -> dict:
        """``status.controller`` without the service's bookkeeping (``rev``, ``layout``, ...)."""
        return {k: info[k] for k in ("name", "params", "fields", "safe_keys")}

    def status(self) -> Status:
        """The ``status`` result, built here without a call to the loop: its state and counters
        from the shared snapshot, the percentiles from the shared histograms, the controller's
        values from the newest telemetry row, and what the service keeps itself (the
        controller's description, the fault's text, the job, ``telemetry``, ``limits``)."""
        self._drain_events()
        snap = self.snapshot.read()
        if snap["controller_rev"] != self.controller_info.get("rev"):  # changed behind a timed-out call
            self.controller_info = self._forward(Internal.CONTROLLER)
        if not self._publishing and any(run.k_end is not None for run in self.runs.runs):
            self.publish()  # a run that ended: its rows drained, so last_run shows it with the state
        info, state = self.controller_info, snap["state"]
        n, j = snap["ref_n"], snap["ref_j"]
        reference = None
        if n:
            reference = {"name": self.reference_name, "samples": n, "dt": self.dt, "duration_s": n * self.dt,
                         "remaining": max(0, n - 1 - j) if state == State.RUNNING else 0}
        job = None
        if self.job is not None and snap["job_i"] >= 0:
            i = snap["job_i"]
            job = {"name": "identify", "progress": i / self.job.n, "done": i >= self.job.n or self.job.aborted,
                   "aborted": self.job.aborted}
        stats = self.stats
        cycles = snap["cycles"]
        loop = {"rate_hz": self.cfg.loop.rate_hz, "dt": self.dt, "cycles": cycles, "overruns": snap["overruns"],
                "overruns_late_start": snap["overruns_late_start"],
                "max_consecutive_overruns": snap["max_consecutive_overruns"],
                "jitter_us": stats.summary("jitter", max_ns=snap["jitter_max_ns"]) if cycles else dict(_EMPTY_TIMING),
                "compute_us": stats.summary("compute", max_ns=snap["compute_max_ns"]) if cycles else dict(_EMPTY_TIMING)}
        if self.job is not None:
            job_result = {**self.job.result, "progress": job["progress"] if job else 1.0}
        else:
            job_result = self.job_result
        t, s = self.cfg.telemetry, self.cfg.safety
        return Status.model_validate({
            "state": state,
            "controller": {**self._public_controller(info), "values": self._controller_values(info)},
            "reference": reference,
            "fault": self.fault_text if state == State.FAULT else None,
            "fault_cause": self.fault_cause if state == State.FAULT else None,
            "job": job,
            "job_result": job_result,
            "loop": loop,
            "telemetry": {"pub": self.telemetry_endpoint, "fields": list(info["layout"]), "columns": info["columns"], "seq": self.seq,
                          "batch_hz": t.batch_hz, "json_hz": t.json_hz, "dropped": self.dropped, "curve": t.curve},
            "auth": {"curve": False} if self.auth is None else self.auth.snapshot(),
            "limits": {"y_min_um": s.y_min_um, "y_max_um": s.y_max_um, "u_min_v": s.u_min_v, "u_max_v": s.u_max_v,
                       "max_bytes": DEFAULT_MAX_BYTES, "max_samples": self.trajectory.capacity},
            "amplifier": None if self.amplifier is None else self.amplifier.snapshot(),
            "daemon": self.identity,
            "recorder": None if self.recorder is None else self.recorder.snapshot(),
            "last_run": self.last_run,
            "builtins": _BUILTIN_NAMES,
        })

    def _controller_values(self, info: dict) -> dict:
        """The controller's own telemetry values in the newest row of the ring (zeros while
        the newest row still predates the controller)."""
        names = info["fields"]
        k = self.ring.rows_written - 1
        if k < info["from_k"] or not names:
            return {name: 0.0 for name in names}
        row = self.ring.array[k % self.ring.capacity]
        first = len(info["layout"]) - len(names)
        return dict(zip(names, row[first : first + len(names)].tolist()))

    def _load_reference(self, req: Request, args: dict) -> dict:
        """Check the trajectory, check the loop can take it, write it to shared memory, tell
        the loop its length. Nothing changes when any step refuses."""
        from stagehil.errors import ParameterError
        from stagehil.numerics.reference import parse_reference

        s = self.cfg.safety
        limits = {"y_min_um": s.y_min_um, "y_max_um": s.y_max_um, "loop_dt_s": self.dt,
                  "max_samples": self.trajectory.capacity}
        append = bool(args.get("append"))
        if "builtin" in args:
            duration = args.get("duration", DEFAULT_BUILTIN_DURATION_S)
            if duration / self.dt > self.trajectory.capacity:
                raise ProtocolError(
                    "too_large", f"args.duration: {duration:g} s is {duration / self.dt:.0f} samples, over the limit "
                    f"of {self.trajectory.capacity} (limits.max_samples)")
            try:
                ref = parse_reference(args["builtin"], dt_s=self.dt, duration_s=duration)
            except ParameterError as exc:
                raise ProtocolError("bad_value", f"args.builtin: {exc}") from None
            yd = check_trajectory(np.asarray(ref.yd_um), self.dt, **limits)
            name = args["builtin"]
        else:
            yd = check_trajectory(req.setpoints, args["dt"], **limits)
            name = "binary"
        if append and self._n_src is not None:
            # Past the last sample the loop holds, which it never reads (trajectory module doc);
            # the loop checks `at` and refuses a chunk that would not follow its last sample.
            at = self._n_src
            if at == 0:
                raise ProtocolError("bad_state", "append with nothing loaded: load the first chunk without append")
        else:
            # A replacing load writes where the loop may read while it runs: ask it first. (A
            # loop that is not running cannot start without a command, and only we send those.)
            peek = self._forward(Internal.PEEK)
            next_state(peek["state"], "load_reference", append=append)
            at = peek["samples"] if append else 0
            if append and at == 0:
                raise ProtocolError("bad_state", "append with nothing loaded: load the first chunk without append")
        if at + yd.size > self.trajectory.capacity:
            raise ProtocolError(
                "too_large", f"{at} samples loaded + {yd.size} is over the limit of {self.trajectory.capacity}")
        self.trajectory.write(at, yd)
        try:
            return self._forward(Internal.LOAD, {"samples": int(yd.size), "name": name, "append": append, "at": at})
        except LoopTimeout:
            self._n_src = None  # it may still take effect: ask before the next append
            raise

    def _identify(self, args: dict) -> dict:
        """Start an identification job: the loop accepts first, then the buffer is made."""
        peek = self._forward(Internal.PEEK)
        next_state(peek["state"], "identify")
        if peek["job"] is not None:
            raise ProtocolError("bad_state", "an identification job is already running")
        out = args.get("out")
        path = Path(out) if out and Path(out).is_absolute() else (self.cfg._resolve(Path(out)) if out else self.cfg.model_path)
        if not path.parent.is_dir():
            raise ProtocolError("bad_value", f"args.out: {path.parent} is not a directory on the daemon's machine")
        if self._signal is None:
            self._signal = self._identification_signal(self.cfg)
        job = IdentifyJob(self.cfg, self._signal, args.get("method"), path)
        try:
            reply = self._call(Internal.JOB_BEGIN, {"shm": job.shm_name, "samples": job.n})
        except BaseException:
            job.close()
            raise
        if not reply.ok:
            job.close()
            raise ProtocolError(reply.code, reply.message)
        self.job = job
        self.log.info("identify.start", samples=job.n, model=str(path))
        return self.status()

    def _poll_job(self) -> None:
        """Advance the job: collected -> fitting (worker) -> the loop reloads the model."""
        job = self.job
        if job.state == "collecting":
            if not job.collected:
                return
            self._call(Internal.JOB_END)  # the loop lets go of the buffer
            if job.aborted:
                job.abort()
                self._end_job()
                return
            job.begin_fit()
        elif job.state == "fitting" and job.poll_fit():
            if job.state == "done":
                reply = self._call(Internal.RELOAD_MODEL, {"path": str(job.path)})
                if reply.ok:
                    self._adopt(reply.result)
                    job.result["model_loaded"] = True
                    self.log.info("identify.done", model=str(job.path),
                                  validation_max_error_pct=job.result["validation"]["max_error_pct"])
                else:
                    job.result.update(model_loaded=False, reload_error=reply.message)
                    self.log.warning("identify.model_not_loaded", error=reply.message)
            else:
                self.log.warning("identify.failed", error=job.result.get("error"))
            self._end_job()

    def _end_job(self) -> None:
        job, self.job = self.job, None
        self.job_result = job.result
        job.close()

    # -- telemetry -------------------------------------------------------------------------

    def _publish_if_due(self) -> None:
        now = time.monotonic()
        if now >= self._next_batch:
            self.publish()
            self._next_batch = now + self._batch_s
        if self._wd and now >= self._next_wd:
            rows = self.ring.rows_written
            if rows > self._wd_rows and self.proc.is_alive():  # pet only while the loop advances
                systemd.watchdog()
            self._wd_rows, self._next_wd = rows, now + self._wd / 2

    def publish(self) -> None:
        """Drain the ring: one ``tel`` batch per telemetry layout (a controller switch changes
        the fields from a known cycle on), and the decimated ``tel.json`` rows. The runs
        (``runs.RunLog``) get the same rows, and a run whose rows are all drained becomes
        ``last_run``. The daemon's recorder, if any, gets the same batches (between runs too: it
        keeps the last second, so a run's first rows are in its file), and a run's begin and end."""
        if self._publishing:
            return
        self._publishing = True
        try:
            self._publish()
        finally:
            self._publishing = False

    def _publish(self) -> None:
        rec = self.recorder
        if rec is not None:
            rec.poll()
            for run in self.runs.runs:
                if not run.recorded:
                    run.recorded, self._recording_run = True, run
                    rec.run_started(self.status().run_meta(), k_start=run.k_start)
        runs = self.runs
        if not self._in_call:
            runs.release()  # the replies of the calls they waited for are taken in
        got = self.ring.read_since(self.read_count)
        self.dropped += got.dropped
        runs.dropped(self.read_count, got.start)
        rows, k0 = got.rows, got.start
        while rows.shape[0]:
            if self._layouts and self._layouts[0][0] <= k0:
                self.fields = self._layouts.pop(0)[1]
                continue
            cut = rows.shape[0] if not self._layouts else min(rows.shape[0], self._layouts[0][0] - k0)
            part = rows[:cut, : len(self.fields)]
            runs.feed(k0, part, self.fields)
            for msg in encode_batch(self.seq, k0, self.dt, self.fields, part, json_decimate=self._json_every):
                self.pub.send_multipart(msg, copy=False)
                if rec is not None and msg[0] == TOPIC_TEL:
                    rec.batch(msg)
            self.seq += 1
            rows, k0 = rows[cut:], k0 + cut
        self.read_count = got.start + got.rows.shape[0]
        for run in runs.complete(self.read_count):
            self._run_completed(run)

    def _run_completed(self, run: Run) -> None:
        """A run ended and its rows are all drained: ``last_run``, the recorder's end, a log line."""
        self.last_run = run.report()
        if self.recorder is not None and self._recording_run is run:
            self._recording_run = None
            self.recorder.run_ended(run.end_state, run.k_end, run.fault, run.fault_cause)
        last = self.last_run
        self.log.info("run.ended", **{key: last[key] for key in (
            "reference", "controller", "k_start", "k_end", "end_state", "fault_cause", "tracked_samples", "rows_missing",
            "rms_error_um", "max_abs_error_um")})

    # -- the service loop ------------------------------------------------------------------

    def serve(self) -> None:
        """Answer requests and publish until a stop is requested; raises
        :class:`LoopProcessError` if the loop process dies."""
        zmq = self.zmq
        poller = zmq.Poller()
        poller.register(self.rep, zmq.POLLIN)
        monitors = list(self.auth.monitors) if self.auth is not None else []
        for mon in monitors:
            poller.register(mon, zmq.POLLIN)
        while not self.stop_requested:
            wait_ms = max(0.0, min(self._next_batch - time.monotonic(), PUBLISH_SLICE_S) * 1000.0)
            ready = dict(poller.poll(timeout=wait_ms))
            if self.rep in ready:
                self.rep.send_multipart(self.handle_request(self.rep.recv_multipart(copy=False)))
            if self.auth is not None:
                for mon in monitors:
                    if mon in ready:
                        self.auth.drain(mon)
                self.auth.check()
            self._publish_if_due()
            self._drain_events()
            self._watch_amplifier()
            now = time.monotonic()
            if self.job is not None and now >= self._next_job:
                try:
                    self._poll_job()
                except LoopTimeout as exc:  # tried again at the next poll
                    self.log.warning("identify.loop_timeout", error=str(exc))
                self._next_job = now + JOB_POLL_S
            if not self.proc.is_alive():
                raise LoopProcessError(f"the loop process died (exit code {self.proc.exitcode})")

    def _drain_events(self) -> None:
        try:
            while self.conn.poll(0):
                self._on_event(self.conn.recv())
        except (EOFError, OSError):
            pass  # the liveness check reports it

    def shutdown(self) -> None:
        """Stop the loop in order (it ramps the output to the safe value), free everything.
        Safe to call at any point of start-up."""
        systemd.stopping()
        try:
            if self.job is not None:
                self.job.close()
                self.job = None
            if self.proc is not None and self.proc.is_alive():
                try:
                    self._call(Internal.SHUTDOWN, timeout_s=3.0)
                except StagehilError:
                    pass
                self.proc.join(timeout=3.0)
        finally:
            if self.proc is not None and self.proc.is_alive():
                self.proc.terminate()
                self.proc.join(1.0)
                if self.proc.is_alive():
                    self.proc.kill()
                    self.proc.join(1.0)
            if self.proc is not None:  # the journal says what the outputs were left at
                code = self.proc.exitcode
                if code == 0:  # the loop ramped (or was faulted, hence safe already) and wrote the safe state
                    self.log.info("daemon.safe_state", outputs="safe", u_v=self.cfg.safety.u_min_v, ao_v=0.0)
                else:
                    self.log.error("daemon.safe_state", outputs="unknown", loop_exit_code=code,
                                   fix="the unit's ExecStopPost=stagehil safe-state puts them safe; run it by hand otherwise")
            if self.amplifier is not None:  # after the loop's ramp: the whole output then at 0 V
                self.amplifier.close("daemon shutdown")
            if self.recorder is not None:  # after the last publish: the run's file has its end
                self.recorder.close()
            if self.auth is not None:  # its sockets, before the context is terminated
                self.auth.stop()
            self.rep.close(0)
            self.pub.close(0)
            self.zctx.term()
            self.stats = None
            for box in (self.calls, self.replies, self.snapshot):
                if box is not None:
                    box.release()
            for block in self._box_shm:
                block.close()
                block.unlink()
            for block in (self.ring, self.trajectory):
                if block is not None:
                    block.close()
                    block.unlink()
            if self._stats_shm is not None:
                try:
                    self._stats_shm.close()
                except BufferError:
                    pass
                self._stats_shm.unlink()


def process_cpu_s(pid: int | None) -> float | None:
    """The CPU time (user + system, s) process ``pid`` has used, from Linux's
    ``/proc/PID/stat`` (fields 14 and 15, in clock ticks); None where it cannot be read."""
    if pid is None:
        return None
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()  # after the command name, which may hold spaces
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _origin(frame) -> str | None:
    """Who sent a request frame, as libzmq knows it: ``key:<z85>`` when a CURVE handshake set the
    user id, and the peer's address (``Peer-Address``: TCP and IPC peers); None for plain bytes."""
    parts = []
    for prop, label in (("User-Id", "key:"), ("Peer-Address", "")):
        try:
            value = frame.get(prop)
        except Exception:  # a property this transport or libzmq does not have
            value = None
        if value:
            parts.append(f"{label}{value}")
    return " ".join(parts) or None

