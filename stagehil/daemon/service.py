"""The service process: request handling, and the composition of its parts around the loop
process.

It answers every request within milliseconds and drains the telemetry ring without pause,
whatever a request contains and whatever the loop is doing:

- each request is decoded and checked here (``stagehil.wire.commands``) before the loop sees it;
  anything that goes wrong while handling it becomes an error reply with a code, logged once
  (:meth:`Service.handle_request` never raises);
- a call to the loop carries an id and waits at most ``link.CALL_TIMEOUT_S`` of the loop's
  running time (a busy machine that holds the loop back does not fail the command), publishing
  telemetry while it waits; a late reply is recognised by its id and dropped (``link``: calls and
  replies go through shared-memory mailboxes, events through the pipe: ``messages``);
- the telemetry ring is drained into batches on the PUB socket, the runs and the recorder fed
  (``publisher``);
- trajectories are written into shared memory here, so the loop is told only their length;
- ``status`` is built from what the loop keeps in shared memory (``status``: a snapshot of its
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

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from stagehil import log, systemd
from stagehil.errors import ConfigError, ParameterError, StagehilError, UnavailableError
from stagehil.numerics.reach import ReachLimits, ReferenceUnreachable, check_reach
from stagehil.numerics.reference import parse_reference
from stagehil.wire import auth
from stagehil.wire.auth import AuthServer
from stagehil.wire.commands import (DEFAULT_BUILTIN_DURATION_S, DEFAULT_MAX_BYTES, DEFAULT_MAX_SAMPLES, Request,
                                    check_trajectory, decode_request)
from stagehil.wire.errors import ProtocolError
from stagehil.wire.replies import RESULTS, Status, encode_reply_error, encode_reply_ok
from stagehil.wire.states import next_state
from stagehil.workflows.identify import identification_signal  # imported before READY, not at the first identify

from stagehil.daemon.amplifier import AmplifierSupervisor
from stagehil.daemon.jobs import IdentifyJob
from stagehil.daemon.learning import LearningSession
from stagehil.daemon.link import LoopLink, LoopProcessError, LoopTimeout
from stagehil.daemon.messages import Event, EventKind, Internal, JobBeginArgs, LatchFaultArgs, LoadArgs, Reply, \
    ReloadModelArgs
from stagehil.daemon.publisher import Publisher
from stagehil.daemon.recorder import RecorderLink
from stagehil.daemon.requests import check_request
from stagehil.daemon.runs import Run
from stagehil.daemon.startup import CheckedConfig, keep_off_cpus
from stagehil.daemon.status import StatusBuilder, public_controller

__all__ = ["Service", "LoopProcessError", "LoopTimeout"]

JOB_POLL_S = 0.1
PUBLISH_SLICE_S = 0.005  # while waiting for the loop, publish at least this often
MAXMSGSIZE_SLACK = 1 << 20  # bytes past the protocol's max_bytes at which libzmq drops the peer
_LOOP_BOOKKEEPING = frozenset({"fields", "fields_from_k", "state_k"})  # what a loop result tells the service only


class Service:
    """The command socket and the requests, around its parts: the loop link (``link``), the
    telemetry publisher (``publisher``), the status builder (``status_builder``), the
    identification job, the amplifier, the recorder and the ZAP handler;
    :meth:`start_loop` spawns the loop process."""

    def __init__(self, checked: CheckedConfig):
        self.cfg = cfg = checked.cfg
        self.log = log.get_logger("daemon")
        self.stop_requested = False
        self.zctx = zmq.Context()
        self.rep = self.zctx.socket(zmq.REP)
        pub = self.zctx.socket(zmq.PUB)
        for s in (self.rep, pub):
            s.setsockopt(zmq.LINGER, 0)
        pub.setsockopt(zmq.SNDHWM, 10_000)
        # libzmq itself refuses (and disconnects) a frame far past the protocol's limit, before
        # it is in memory whole; one just past it is still read and answered with too_large.
        self.rep.setsockopt(zmq.MAXMSGSIZE, DEFAULT_MAX_BYTES + MAXMSGSIZE_SLACK)
        self.command_endpoint = cfg.command.bind  # until bound
        self.link = LoopLink(cfg)
        self.publisher = Publisher(cfg, pub, self.log, run_meta=lambda: self.status().run_meta())
        self.amplifier = None if cfg.amplifier is None else AmplifierSupervisor(cfg, logger=self.log)
        self._amp_losses_latched = 0  # the supervisor's link losses the loop has latched a fault for
        self.recorder: RecorderLink | None = None  # the daemon's own recorder, made in start_loop
        self.auth = None if checked.curve is None else AuthServer(self.zctx, checked.curve, logger=self.log)
        self.status_builder = StatusBuilder(cfg, self.link, self.publisher, model_path=checked.model_path,
                                            auth=self.auth, amplifier=self.amplifier)
        self.job: IdentifyJob | None = None
        self.job_result: dict | None = None
        self._signal = None  # the identification excitation, made at the first identify
        self._next_job = time.monotonic()

    @property
    def telemetry_endpoint(self) -> str:
        """The PUB socket's address: as bound once bound (a port 0 is the one the system picked)."""
        return self.publisher.endpoint

    # -- start-up --------------------------------------------------------------------------

    def bind(self) -> None:
        """Bind the command and telemetry sockets; an address in use is an ``UnavailableError``.

        With CURVE, the ZAP handler starts first and the sockets are CURVE servers before they
        bind; without it, a command socket on a non-loopback address is refused
        (``ConfigError``, as ``check_config`` does), before anything binds."""
        pub = self.publisher.sock
        auth.check_exposure(self.cfg)
        if self.cfg.command.curve and self.auth is None:
            raise ConfigError("[command] curve_secret_key is set but its keys were not loaded (build the service "
                              "from check_config)")
        if self.auth is not None:
            self.auth.start()
            self.auth.secure(self.rep, auth.COMMAND_DOMAIN)
            if self.cfg.telemetry.curve:
                self.auth.secure(pub, auth.TELEMETRY_DOMAIN)
        if auth.telemetry_exposed(self.cfg):
            self.log.warning("telemetry.unauthenticated", pub=self.cfg.telemetry.pub,
                             hint="not a loopback address and [telemetry] curve is off: anyone who can reach it can "
                                  "read the telemetry (not send commands)")
        for sock, address, key in ((self.rep, self.cfg.command.bind, "command.bind"),
                                   (pub, self.cfg.telemetry.pub, "telemetry.pub")):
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
        self.publisher.endpoint = pub.getsockopt_string(zmq.LAST_ENDPOINT)

    def create_shared(self, *, max_samples: int = DEFAULT_MAX_SAMPLES) -> dict:
        """The shared memory the loop attaches to (``LoopLink.create_shared``); the publisher
        drains its ring. Returns the blocks' names (what ``loop_main`` takes)."""
        names = self.link.create_shared(max_samples=max_samples)
        self.publisher.attach(self.link.ring, [])
        return names

    def start_loop(self) -> dict | None:
        """Connect the amplifier if there is one, create the shared memory, spawn the loop
        process and wait for its hello.

        Returns the hello, or None when a stop was requested meanwhile. Raises
        ``UnavailableError``/``ConfigError`` when the loop cannot run this config on this
        machine (restarting cannot help), the amplifier driver's error when it cannot be
        brought to its checked, safe state, and :class:`LoopProcessError` otherwise.
        """
        cfg = self.cfg
        if self.amplifier is not None:  # before anything drives the DAQ output
            self.amplifier.start()
        names = self.create_shared()
        hello = self.link.spawn(names, lambda: self.stop_requested)
        if hello is None:
            return None
        self._keep_off(set(hello["realtime"]["cpu_affinity"]))
        self.publisher.attach(self.link.ring, self.link.view.controller["layout"])
        if cfg.recorder is not None:  # after the loop: its outputs are safe before anything else starts
            self.recorder = self.publisher.recorder = RecorderLink(self.zctx, cfg, self.log)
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
        """One call to the loop (``LoopLink.call``), publishing while it waits; the rows drained
        meanwhile wait for its reply before the runs get them (``Publisher.call_in_flight``)."""
        with self.publisher.call_in_flight():
            return self.link.call(cmd, args, timeout_s=timeout_s, waiting=self._publish_if_due)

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
        view, runs = self.link.view, self.publisher.runs
        state_k = result.get("state_k")
        stale = state_k is not None and 0 <= state_k < view.state_k
        if "controller" in result:
            view.controller = result["controller"]
            if self.publisher.learning is not None and "learn_iter" not in view.controller.get("layout", ()):
                self.publisher.learning = None  # the loop stopped learning (another controller)
        if "reference" in result:
            view.n_src = (result["reference"] or {}).get("samples", 0)
            view.reference_name = (result["reference"] or {}).get("name")
        if "fault" in result and not stale:
            view.fault = result["fault"]
            view.fault_cause = result.get("fault_cause")
        if "fields_from_k" in result and "fields" in result:
            self.publisher.new_layout(result["fields_from_k"], result["fields"])
        state = result.get("state")
        if state is not None and state != view.state and not stale:
            self._set_state(state, state_k)
            ctl = (result.get("controller") or {}).get("name")
            systemd.status(f"{state}: controller {ctl}" if ctl else state)
        if "k_start" in result:  # a run began (and any run before it ended: _set_state)
            run = runs.current
            if run is not None:  # its end was never reported (cannot happen: events are drained first)
                run.end("idle", int(result["k_start"]), None, None)
            run = Run(k_start=int(result["k_start"]), reference=view.reference_name,
                      controller=view.controller.get("name"))
            runs.begin(run)
            if self.publisher.learning is not None:
                self.publisher.learning.run_started(run.k_start)
            if stale and view.state in ("idle", "fault"):  # a fault event came in before this reply
                run.end(view.state, view.state_k, view.fault, view.fault_cause)
        if "k_stop" in result and runs.runs:  # the latest run's, even if a fault ended it meanwhile
            run = runs.runs[-1]
            if run.k_stop is None and run.k_start <= result["k_stop"]:
                run.k_stop = int(result["k_stop"])

    def _set_state(self, state: str, state_k: int | None) -> None:
        """The loop is in ``state`` from cycle ``state_k`` on (None or -1: not said), as a reply
        or an event says; an older report than the one taken in already is ignored. A run
        that leaves running/stopping for idle or fault ends here, at ``state_k``."""
        view = self.link.view
        if state == view.state:
            return
        if state_k is not None and state_k >= 0:
            if state_k < view.state_k:
                return
            view.state_k = int(state_k)
        else:  # every row written so far precedes the new state's effect, or is its first
            state_k = self.link.ring.rows_written
        old, view.state = view.state, state
        run = self.publisher.runs.current
        if run is not None and old in ("running", "stopping") and state in ("idle", "fault"):
            run.end(state, int(state_k), view.fault, view.fault_cause)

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
            self._forward(Internal.LATCH_FAULT, asdict(LatchFaultArgs(cause="amplifier", message=message)))
        except LoopTimeout as exc:
            self.log.warning("amplifier.fault_not_latched", error=str(exc), hint="asked again at the service's next turn")
            return
        self._amp_losses_latched = losses

    def _drain_events(self) -> None:
        self.link.drain_events(self._on_event)

    def _on_event(self, event: Event) -> None:
        view = self.link.view
        if event.kind == EventKind.FAULT:
            view.fault, view.fault_cause = event.message, event.cause or "error"
            self.log.warning("loop.fault", fault=event.message, cause=view.fault_cause)
            systemd.status(f"fault: {event.message}")
            # An estop asked already; a lost link is put safe by the reconnect (open() zeroes the
            # setpoints), and asking now would only time out on it.
            if self.amplifier is not None and view.fault_cause not in ("estop", "amplifier"):
                self.amplifier.request_safe_state(f"loop fault ({view.fault_cause})")
        elif event.kind == EventKind.DONE:
            self.log.info("loop.stopped")
            if self.amplifier is not None:
                self.amplifier.request_safe_state("run stopped")
        elif event.kind == EventKind.JOB_DONE and self.job is not None:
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
                self.status_builder.drop()
            else:
                reused = self.status_builder.reusable()
                if reused is not None:
                    return reused
            reply = encode_reply_ok(self._dispatch(req))
            if cmd == "status":
                self.status_builder.keep(reply)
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
            result["controller"] = public_controller(result["controller"])
        return RESULTS[cmd].model_validate({k: v for k, v in result.items() if k not in _LOOP_BOOKKEEPING})

    def status(self) -> Status:
        """The ``status`` result, built without a call to the loop (``status.StatusBuilder``):
        the events are taken in first, the controller's description asked for only when its
        revision changed behind a timed-out call, and a run that ended drained first, so
        ``last_run`` shows it with the state."""
        self._drain_events()
        snap = self.link.snapshot.read()
        if snap["controller_rev"] != self.link.view.controller.get("rev"):  # changed behind a timed-out call
            self.link.view.controller = self._forward(Internal.CONTROLLER)
        if not self.publisher.publishing and any(run.k_end is not None for run in self.publisher.runs.runs):
            self.publisher.publish()
        return self.status_builder.build(snap, job=self.job, job_result=self.job_result, recorder=self.recorder,
                                         learning=self.publisher.learning)

    def _load_reference(self, req: Request, args: dict) -> dict:
        """Check the trajectory, check the loop can take it, write it to shared memory, tell
        the loop its length. Nothing changes when any step refuses."""
        dt, trajectory, view = self.link.dt, self.link.trajectory, self.link.view
        s = self.cfg.safety
        limits = {"y_min_um": s.y_min_um, "y_max_um": s.y_max_um, "loop_dt_s": dt, "max_samples": trajectory.capacity}
        append = bool(args.get("append"))
        if "builtin" in args:
            duration = args.get("duration", DEFAULT_BUILTIN_DURATION_S)
            if duration / dt > trajectory.capacity:
                raise ProtocolError(
                    "too_large", f"args.duration: {duration:g} s is {duration / dt:.0f} samples, over the limit "
                    f"of {trajectory.capacity} (limits.max_samples)")
            try:
                ref = parse_reference(args["builtin"], dt_s=dt, duration_s=duration)
            except ParameterError as exc:
                raise ProtocolError("bad_value", f"args.builtin: {exc}") from None
            yd = check_trajectory(np.asarray(ref.yd_um), dt, **limits)
            name, period = args["builtin"], ref.period_s
        else:
            yd = check_trajectory(req.setpoints, args["dt"], **limits)
            name, period = "binary", args.get("period")
        reach = view.controller.get("reach")
        if reach is not None:  # what the stage cannot follow, judged from its model (an appended chunk alone)
            try:
                check_reach(yd, ReachLimits.from_dict(reach), name=f"the trajectory {name!r}", period_s=period)
            except ReferenceUnreachable as exc:
                raise ProtocolError("cannot_follow", str(exc)) from None
        if append and view.n_src is not None:
            # Past the last sample the loop holds, which it never reads (trajectory module doc);
            # the loop checks `at` and refuses a chunk that would not follow its last sample.
            at = view.n_src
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
        if at + yd.size > trajectory.capacity:
            raise ProtocolError(
                "too_large", f"{at} samples loaded + {yd.size} is over the limit of {trajectory.capacity}")
        learning = None
        if args.get("learn"):  # refused here, before anything is written, if it cannot be learned
            learning = LearningSession(yd_um=yd, period_s=period, cfg=self.cfg, controller=view.controller,
                                       tables=self.link.learn_tables, name=name)
        trajectory.write(at, yd)
        if learning is not None:
            learning.post_first()
        load = LoadArgs(samples=int(yd.size), name=name, append=append, at=at,
                        learn_frame=0 if learning is None else learning.n_frame,
                        learn_settle=0 if learning is None else learning.settings.settle_frames)
        try:
            result = self._forward(Internal.LOAD, asdict(load))
        except LoopTimeout:
            view.n_src = None  # it may still take effect: ask before the next append
            raise
        if not append:
            self.publisher.learning = learning
        return result

    # -- the identification job ------------------------------------------------------------

    def _identify(self, args: dict) -> Status:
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
            self._signal = identification_signal(self.cfg)
        job = IdentifyJob(self.cfg, self._signal, args.get("method"), path)
        try:
            reply = self._call(Internal.JOB_BEGIN, asdict(JobBeginArgs(shm=job.shm_name, samples=job.n)))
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
                reply = self._call(Internal.RELOAD_MODEL, asdict(ReloadModelArgs(path=str(job.path))))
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

    # -- the service loop ------------------------------------------------------------------

    def _publish_if_due(self) -> None:
        now = time.monotonic()
        self.publisher.publish_if_due(now)
        self.link.pet_watchdog(now)

    def publish(self) -> None:
        """Drain the ring now (``Publisher.publish``)."""
        self.publisher.publish()

    def serve(self) -> None:
        """Answer requests and publish until a stop is requested; raises
        :class:`LoopProcessError` if the loop process dies."""
        poller = zmq.Poller()
        poller.register(self.rep, zmq.POLLIN)
        monitors = list(self.auth.monitors) if self.auth is not None else []
        for mon in monitors:
            poller.register(mon, zmq.POLLIN)
        while not self.stop_requested:
            wait_ms = max(0.0, min(self.publisher.next_batch - time.monotonic(), PUBLISH_SLICE_S) * 1000.0)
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
            self.link.check_alive()

    def shutdown(self) -> None:
        """Stop the loop in order (it ramps the output to the safe value), free everything.
        Safe to call at any point of start-up."""
        systemd.stopping()
        try:
            if self.job is not None:
                self.job.close()
                self.job = None
            if self.link.alive():
                try:
                    self._call(Internal.SHUTDOWN, timeout_s=3.0)
                except StagehilError:
                    pass
                self.link.proc.join(timeout=3.0)
        finally:
            self.link.end_process(self.log)  # by force if it did not end; the journal says what the outputs were left at
            if self.amplifier is not None:  # after the loop's ramp: the whole output then at 0 V
                self.amplifier.close("daemon shutdown")
            if self.recorder is not None:  # after the last publish: the run's file has its end
                self.recorder.close()
            if self.auth is not None:  # its sockets, before the context is terminated
                self.auth.stop()
            self.rep.close(0)
            self.publisher.close()
            self.zctx.term()
            self.link.close()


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
