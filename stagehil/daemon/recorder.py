"""The daemon's own recorder (``[recorder]``): every run into a file of its own.

    service.publish()  --PUSH, ipc-->  recorder process: StreamRecorder -> {dir}/{run}.h5
        run     (the run's metadata: controller, parameters, reference, model, config, ...)
        tel     (the same batches the telemetry socket publishes)
        end     (how the run ended, and the cycle it ended at)
        quit    (daemon shutdown)

Writing HDF5 holds the GIL for the whole write, and a slow or full disk would make it hold
it for as long as the disk takes: so the files are written in a process of their own, never
in the service process, which must answer every request within milliseconds. The service's
send never blocks: a batch the recorder has no room for is dropped, counted
(``status.recorder.dropped``) and shows in the run's file as a gap in ``/gaps``, the same
way a client's recording shows one (``stagehil.workflows.record.StreamRecorder``, the one writer of
both). A run's file keeps recording ``tail_s`` past the run's end, so the ramp to the safe
value after a fault is in it.

The process dies with the service (``PR_SET_PDEATHSIG``). A run it cannot write (a full
disk) it gives up and says so (``status.recorder.error``); if it dies on its own, the service
logs it once, shows it in ``status.recorder.error`` and starts a new process without waiting
for it (at most every ``RESTART_EVERY_S``). A killed recorder leaves a readable file
(``read_recording`` opens it, SWMR) with every row up to its last flush.
"""

from __future__ import annotations

import collections
import datetime
import json
import os
import re
import signal
import tempfile
import time
from pathlib import Path

import zmq

from stagehil.config import Config
from stagehil.daemon.startup import die_with_parent, keep_off_cpus
from stagehil.wire.telemetry import TOPIC_TEL, Batch, decode_telemetry
from stagehil.workflows.record import RecordingError, StreamRecorder

TOPIC_RUN, TOPIC_END, TOPIC_QUIT = b"run", b"end", b"quit"
RECORDER_NICE = 5  # below the service, above batch work: its queue must keep draining
CONTEXT_S = 1.0  # the batches the recorder keeps between runs, s of loop time
SEND_HWM = 2_000  # batches queued for the recorder (20 s at the default 100 batches a second)
START_TIMEOUT_S = 30.0
RESTART_EVERY_S = 5.0  # a process that keeps dying is not restarted in a tight loop  # the process imports numpy, h5py and zmq before it says it is ready


def run_file_name(started: datetime.datetime, controller: str | None, reference: str | None) -> str:
    """``20261220T101502Z-adaptive-kp-inverse-paper-triangle.h5``: sortable by time, and
    saying what ran; characters a file name should not have become ``_``."""
    parts = [started.strftime("%Y%m%dT%H%M%SZ"), controller or "controller", (reference or "reference").split(":")[0]]
    return re.sub(r"[^A-Za-z0-9_.+-]", "_", "-".join(parts)) + ".h5"


class RecorderLink:
    """The service's end of the recorder: the PUSH socket, the process, its counters.

    Parameters
    ----------
    zctx : zmq.Context
        The service's context.
    cfg : Config
        The daemon's config (``[recorder]`` must be set).
    logger
        The service's logger (a death is logged once).
    """

    def __init__(self, zctx, cfg: Config, logger):
        self.cfg = cfg
        self.dir = cfg.recorder_dir
        self.log = logger
        self._sockdir = tempfile.mkdtemp(prefix="stagehil-rec-")  # mode 700: only this user connects
        self.endpoint = f"ipc://{self._sockdir}/recorder"
        self.push = zctx.socket(zmq.PUSH)
        self.push.setsockopt(zmq.LINGER, 0)
        self.push.setsockopt(zmq.SNDHWM, SEND_HWM)
        self.push.bind(self.endpoint)
        self.proc = None
        self._pipe = None  # the process's messages: ("ready", None), ("error", text)
        self.ready = False
        self._pending: tuple | None = None  # a run begun while the process was coming up
        self._restart_at = 0.0
        self.file: str | None = None
        self.runs = 0
        self.dropped = 0
        self.error: str | None = None
        self._reported_exit = False

    def start(self, *, wait: bool = True) -> None:
        """Spawn the recorder process. ``wait``: until it is connected (raises ``OSError``
        when it does not come up: at the daemon's start, where that is a config error);
        otherwise return at once and let :meth:`poll` see it come up (a restart while the
        service runs: the service never waits for a process to import numpy)."""
        import multiprocessing as mp

        self.dir.mkdir(parents=True, exist_ok=True)
        ctx = mp.get_context("spawn")
        self._pipe, child = ctx.Pipe(duplex=False)
        self.proc = ctx.Process(target=recorder_main, name="stagehil-recorder", daemon=True,
                                args=(self.endpoint, self.cfg.period_s, self.cfg.recorder.tail_s,
                                      self.cfg.loop.cpu, child, os.getpid()))
        self.proc.start()
        child.close()
        self.ready = False
        self._reported_exit = False
        if wait:
            if not self._pipe.poll(START_TIMEOUT_S):
                self.proc.kill()
                raise OSError(f"the recorder process did not start within {START_TIMEOUT_S:g} s")
            self.poll()

    @property
    def recording(self) -> bool:
        """A run's file is open, or about to be (the process coming up)."""
        return self.file is not None or self._pending is not None

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    def poll(self) -> None:
        """What the process said (ready, a run it could not write), and whether it died; a
        dead one is started again, at most every ``RESTART_EVERY_S``. Called at every drain."""
        if self.proc is None:
            return
        try:
            while self._pipe.poll(0):
                kind, text = self._pipe.recv()
                if kind == "ready":
                    self.ready = True
                    if self._pending is not None:
                        pending, self._pending = self._pending, None
                        self._begin(*pending)
                else:
                    self.error = text
                    self.log.error("recorder.write_failed", error=text)
        except (EOFError, OSError):
            pass
        if not self.proc.is_alive():
            if not self._reported_exit:
                self._reported_exit = True
                self.error = (f"the recorder process exited (code {self.proc.exitcode}) while recording "
                              f"{self.file}; the file holds the rows up to its last flush; a new process was started")
                self.log.error("recorder.died", exit_code=self.proc.exitcode, file=self.file)
                self.file, self.ready = None, False
            if time.monotonic() >= self._restart_at:
                self._restart_at = time.monotonic() + RESTART_EVERY_S
                try:
                    self.start(wait=False)
                except OSError as exc:
                    self.error = f"the recorder could not be started again: {exc}"
                    self.log.error("recorder.failed", error=str(exc))

    def _send(self, frames) -> bool:
        try:
            self.push.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
            return True
        except zmq.Again:
            if self.file is not None:  # between runs nothing is lost: the recorder only keeps context
                self.dropped += 1
            return False

    def run_started(self, meta: dict, k_start: int) -> None:
        """A run began at cycle ``k_start``: its file is named, and opened by the recorder
        (which still holds the batches since ``k_start``). A recorder still coming up gets it
        when it is ready; rows it never saw are a gap in the file."""
        started = datetime.datetime.now(datetime.timezone.utc)
        ref = (meta.get("reference") or {}).get("name")
        name = run_file_name(started, meta.get("controller"), ref)
        path, n = self.dir / name, 2
        while path.exists() or str(path) == self.file:
            path, n = self.dir / f"{name[:-3]}-{n}.h5", n + 1
        if self.ready:
            self._begin(path, meta, k_start)
        else:
            self._pending = (path, meta, k_start)

    def _begin(self, path: Path, meta: dict, k_start: int) -> None:
        if self._send([TOPIC_RUN, json.dumps({"path": str(path), "k_start": int(k_start), "meta": meta}).encode()]):
            self.file, self.runs = str(path), self.runs + 1
            self.log.info("recorder.run", file=str(path))

    def batch(self, frames) -> None:
        """One ``tel`` batch, as published: between runs too, so that the recorder holds the
        last ``CONTEXT_S`` and a run's first rows are in its file even when they were
        published before the service saw the loop's reply to ``start``."""
        self._send(frames)

    def run_ended(self, state: str, k_end: int, fault: str | None, fault_cause: str | None) -> None:
        """The run ended (``state`` idle or fault) at cycle ``k_end``."""
        self._pending = None
        if self.file is not None:
            self._send([TOPIC_END, json.dumps({"k_end": int(k_end), "state": state, "fault": fault,
                                               "fault_cause": fault_cause}).encode()])
            self.file = None

    def snapshot(self) -> dict:
        return {"dir": str(self.dir), "alive": self.alive and self.ready, "pid": self.proc.pid if self.alive else None,
                "file": self.file, "runs": self.runs,
                "dropped": self.dropped, "error": self.error}

    def close(self) -> None:
        """Ask the recorder to close its file and end; kill it if it does not within 3 s."""
        if self.alive:
            self._send([TOPIC_QUIT, b"{}"])
            self.proc.join(timeout=3.0)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join(1.0)
        self.push.close(0)
        try:
            os.unlink(f"{self._sockdir}/recorder")
        except OSError:
            pass
        try:
            os.rmdir(self._sockdir)
        except OSError:
            pass


def recorder_main(endpoint: str, dt_s: float, tail_s: float, loop_cpu: int | None, ready, parent_pid: int) -> None:
    """Entry point of the recorder process: PULL the service's messages, write each run's
    file with ``StreamRecorder``. SIGTERM and the parent's death close the open file."""
    if not die_with_parent(parent_pid, signal.SIGTERM):
        return

    try:
        os.setpriority(os.PRIO_PROCESS, 0, RECORDER_NICE)
    except OSError:
        pass
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C of `stagehil run` is the service's to handle
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    pull.setsockopt(zmq.RCVHWM, SEND_HWM)
    pull.connect(endpoint)
    if loop_cpu is not None:
        keep_off_cpus({loop_cpu})
    ready.send(("ready", None))
    tail_rows = int(round(tail_s / dt_s))
    context_rows = int(round(CONTEXT_S / dt_s))
    recent: collections.deque = collections.deque()  # the batches of the last CONTEXT_S, between runs
    run: StreamRecorder | None = None
    k_next = 0  # the cycle the run's next row should have
    end: dict | None = None  # how the run ended, once the service said so

    def take(batch: Batch) -> None:
        """One batch into the run's file (the part from the run's first cycle on)."""
        nonlocal k_next
        k0 = batch.header.k0
        if batch.header.k_end <= k_next:
            return  # before the run began
        if k0 < k_next:  # the run began inside this batch: keep the batch whole (context)
            k_next = k0
        if not run.add(batch, gap=k0 - k_next):
            finish("the telemetry fields changed")
            return
        k_next = batch.header.k_end
        if end is not None and k_next >= end["k_end"] + tail_rows:
            finish("")

    def finish(reason: str) -> None:
        """Close the run's file: as the service said the run ended, else for ``reason``."""
        nonlocal run, end
        if run is not None and run.started:  # no row came: no file
            final = {"ended_by": reason} if end is None else {
                "ended_by": "the run's end", "end_state": end["state"], "fault": end["fault"],
                "fault_cause": end["fault_cause"]}
            try:
                run.close(**final)
            except (OSError, RecordingError) as exc:
                failed(exc)
        run, end = None, None

    def failed(exc: Exception) -> None:
        """A run that cannot be written (a full disk, the directory gone): said to the
        service, and the run given up; the next one is tried afresh."""
        nonlocal run
        where = run.path if run is not None else "?"
        try:
            ready.send(("error", f"{where}: {exc}; the rest of this run is not recorded"))
        except OSError:
            pass
        run = None

    try:
        while not stop:
            if not pull.poll(int(1000 * (run.flush_s if run is not None else 0.5))):
                if run is not None:
                    try:
                        run.tick()
                    except (OSError, RecordingError) as exc:
                        failed(exc)
                continue
            frames = pull.recv_multipart()
            topic = frames[0]
            if topic == TOPIC_TEL:
                batch = decode_telemetry(frames)
                if run is not None:
                    try:
                        take(batch)
                    except (OSError, RecordingError) as exc:
                        failed(exc)
                else:
                    recent.append(Batch(batch.header, batch.array.copy()))  # the frame's buffer is reused by zmq
                    while recent and recent[-1].header.k0 - recent[0].header.k0 > context_rows:
                        recent.popleft()
            elif topic == TOPIC_RUN:
                msg = json.loads(frames[1])
                finish("a new run began before this one's end was seen")
                run = StreamRecorder(Path(msg["path"]), {**msg["meta"], "recorded_by": "daemon"}, overwrite=False)
                k_next = int(msg["k_start"])
                while recent and run is not None:
                    take(recent.popleft())
                recent.clear()
            elif topic == TOPIC_END:
                end = json.loads(frames[1])
                if run is not None and k_next >= end["k_end"] + tail_rows:
                    finish("")
            elif topic == TOPIC_QUIT:
                break
    finally:
        finish("daemon shutdown")
        pull.close(0)
        ctx.term()
