"""The service's link to the loop process: the process itself, the shared memory the two share,
the calls through the mailboxes, the loop's events, and what its replies and events said.

- :class:`LoopLink` spawns the loop process (``loopproc.loop_main``) on the shared memory it
  creates (the telemetry ring, the trajectory buffer, the timing histograms, the two mailboxes,
  the snapshot), waits for its hello, and frees it all at the end;
- :meth:`LoopLink.call` posts one :class:`~stagehil.daemon.messages.Call` with a fresh id and
  waits for the reply with that id, at most :data:`CALL_TIMEOUT_S` of the loop's own running
  time (and :data:`CALL_LIMIT_S` of wall clock): a reply to an earlier call that had timed out
  is recognised by its id, counted (``stale_replies``) and dropped;
- :meth:`LoopLink.drain_events` hands the loop's events (its pipe) to the service in order;
- :class:`LoopView` is what the service knows of the loop beyond the snapshot: its state as
  the replies and events said it, the latched fault's text and cause, the controller's
  description, the loaded trajectory's name and length.

Nothing here knows the sockets or the telemetry's encoding.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing import shared_memory

from stagehil import systemd
from stagehil.config import Config
from stagehil.errors import StagehilError, UnavailableError
from stagehil.runtime.loop import TelemetryRing, TimingStats

from stagehil.daemon.loopproc import MAX_FIELDS, LoopSnapshot, loop_main
from stagehil.daemon.messages import Call, Event, Internal, Mailbox, Reply
from stagehil.daemon.trajectory import LearnTables, TrajectoryBuffer

CALL_TIMEOUT_S = 2.0  # of the loop's own CPU time: a healthy loop answers within a millisecond or two of it
CALL_LIMIT_S = 30.0  # of wall clock, whatever the loop's CPU time: a loop that is stopped (SIGSTOP, D state)
CPU_POLL_S = 0.05  # past CALL_TIMEOUT_S, how often the loop's CPU time is read again
HELLO_TIMEOUT_S = 120.0  # the loop process's start: imports, driver open, warm-up (a cold JIT cache)
RING_SECONDS = 5.0  # telemetry the ring holds: the publisher must drain it within this
REPLY_POLL_S = 0.0001  # how often a waiting call looks in the reply mailbox


class LoopProcessError(StagehilError, RuntimeError):
    """The loop process failed to start or died: a runtime failure (restarting may help)."""


class LoopTimeout(StagehilError, TimeoutError):
    """The loop did not answer a call in time (the daemon goes on; the call is an ``internal`` error)."""


@dataclass
class LoopView:
    """What the service knows of the loop from its hello, replies and events (``status`` reads
    the rest, its counters, from the shared snapshot)."""

    state: str = "idle"  # as the last reply or event said
    state_k: int = 0  # the first cycle of ``state``, as the loop said (its ``state_k``)
    controller: dict = field(default_factory=dict)  # the loop's controller description (by revision)
    fault: str | None = None  # what latched the fault
    fault_cause: str | None = None  # and its cause (stagehil.runtime.safety.FAULT_CAUSES)
    reference_name: str | None = None
    n_src: int | None = 0  # samples the loop holds, as its replies said (None: ask it)


class LoopLink:
    """The loop process, the shared memory, the calls with ids and the events."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.dt = cfg.period_s
        self.view = LoopView()
        self.proc = None
        self.conn = None
        self.ring: TelemetryRing | None = None
        self.trajectory: TrajectoryBuffer | None = None
        self.learn_tables: LearnTables | None = None
        self.stats: TimingStats | None = None  # a reader of the loop's histograms
        self.stats_shm: shared_memory.SharedMemory | None = None
        self.calls = self.replies = self.snapshot = None
        self._box_shm: list = []
        self._next_id = 0
        self._reply_seen = 0
        self.stale_replies = 0  # late replies dropped
        self._wd = systemd.watchdog_interval_s()
        self._next_wd = time.monotonic()
        self._wd_rows = -1

    # -- start-up --------------------------------------------------------------------------

    def create_shared(self, *, max_samples: int) -> dict:
        """The shared memory the loop attaches to: the telemetry ring, the trajectory buffer,
        the timing histograms, the mailboxes and the snapshot. Returns their names (what
        ``loop_main`` takes)."""
        ring_capacity = int(RING_SECONDS * self.cfg.loop.rate_hz)
        self.ring = TelemetryRing.create(capacity=ring_capacity, n_fields=MAX_FIELDS)
        self.trajectory = TrajectoryBuffer.create(max_samples)
        self.learn_tables = LearnTables.create()
        self.stats_shm = shared_memory.SharedMemory(create=True, size=TimingStats(self.dt).nbytes)
        self.stats = TimingStats(self.dt, buffer=self.stats_shm.buf)
        self._box_shm = [shared_memory.SharedMemory(create=True, size=size)
                         for size in (Mailbox.SIZE, Mailbox.SIZE, LoopSnapshot.NBYTES)]
        self.calls, self.replies = (Mailbox(b.buf) for b in self._box_shm[:2])
        self.snapshot = LoopSnapshot(self._box_shm[2].buf)
        return {"ring": self.ring.name, "ring_capacity": ring_capacity, "trajectory": self.trajectory.name,
                "trajectory_capacity": self.trajectory.capacity, "learn_tables": self.learn_tables.name,
                "stats": self.stats_shm.name,
                "calls": self._box_shm[0].name, "replies": self._box_shm[1].name, "snapshot": self._box_shm[2].name}

    def spawn(self, names: dict, stop_requested: Callable[[], bool]) -> dict | None:
        """Spawn the loop process on the shared memory ``names`` and wait for its hello.

        Returns the hello, or None when ``stop_requested()`` became true meanwhile. Raises
        ``UnavailableError`` when the loop cannot run this config on this machine (restarting
        cannot help) and :class:`LoopProcessError` otherwise."""
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=loop_main, args=(self.cfg, child, names, os.getpid()), name="stagehil-loop")
        self.proc.start()
        child.close()
        deadline = time.monotonic() + HELLO_TIMEOUT_S
        while not self.conn.poll(0.1):
            if stop_requested():
                return None
            if not self.proc.is_alive():
                raise LoopProcessError(f"the loop process exited (code {self.proc.exitcode}) before it was ready")
            if time.monotonic() > deadline:
                raise LoopProcessError(f"the loop process was not ready within {HELLO_TIMEOUT_S:g} s")
        hello = self.conn.recv()
        if not hello["ready"]:
            raise (UnavailableError if hello["restart_cannot_fix"] else LoopProcessError)(
                f"the loop cannot run: {hello['error']}")
        self.view.controller = hello["controller"]
        self.view.state = self.snapshot.read()["state"]
        return hello

    # -- calls and events ------------------------------------------------------------------

    def call(self, cmd: str, args: dict | None = None, *, timeout_s: float | None = None,
             waiting: Callable[[], None] = lambda: None) -> Reply:
        """Post one call and wait for *its* reply, calling ``waiting()`` meanwhile (the
        publisher); others are dropped.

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
            waiting()
            time.sleep(REPLY_POLL_S)

    def drain_events(self, on_event: Callable[[Event], None]) -> None:
        """``on_event(event)`` for each event the loop sent, in its order."""
        try:
            while self.conn.poll(0):
                on_event(self.conn.recv())
        except (EOFError, OSError):
            pass  # the liveness check reports it

    def check_alive(self) -> None:
        """Raises :class:`LoopProcessError` if the loop process has died."""
        if not self.proc.is_alive():
            raise LoopProcessError(f"the loop process died (exit code {self.proc.exitcode})")

    def pet_watchdog(self, now: float) -> None:
        """systemd's watchdog, petted every half interval, and only while the loop advances."""
        if self._wd and now >= self._next_wd:
            rows = self.ring.rows_written
            if rows > self._wd_rows and self.proc.is_alive():
                systemd.watchdog()
            self._wd_rows, self._next_wd = rows, now + self._wd / 2

    # -- the end ---------------------------------------------------------------------------

    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    def end_process(self, logger) -> None:
        """The loop process ended, by force if it has not ended itself, and the journal told
        what the outputs were left at. (Its ordered end is the ``shutdown`` call first.)"""
        proc = self.proc
        if proc is None:
            return
        if proc.is_alive():
            proc.terminate()
            proc.join(1.0)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
        code = proc.exitcode
        if code == 0:  # the loop ramped (or was faulted, hence safe already) and wrote the safe state
            logger.info("daemon.safe_state", outputs="safe", u_v=self.cfg.safety.u_min_v, ao_v=0.0)
        else:
            logger.error("daemon.safe_state", outputs="unknown", loop_exit_code=code,
                         fix="the unit's ExecStopPost=stagehil safe-state puts them safe; run it by hand otherwise")

    def close(self) -> None:
        """Free the shared memory (after the loop process has ended)."""
        self.stats = None
        for box in (self.calls, self.replies, self.snapshot):
            if box is not None:
                box.release()
        for block in self._box_shm:
            block.close()
            block.unlink()
        for block in (self.ring, self.trajectory, self.learn_tables):
            if block is not None:
                block.close()
                block.unlink()
        if self.stats_shm is not None:
            try:
                self.stats_shm.close()
            except BufferError:
                pass
            self.stats_shm.unlink()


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
