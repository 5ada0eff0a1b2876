"""The ``status`` reply, built in the service process without a call to the loop: the loop's
state and counters from the shared snapshot (``loopproc.LoopSnapshot``), the percentiles from
the shared histograms, the controller's values from the newest telemetry row, and what the
service keeps itself (the controller's description, the fault's text, the job, the telemetry
counters, the limits, the amplifier, the recorder, the last run). An encoded reply is reused
for :data:`STATUS_REUSE_S`."""

from __future__ import annotations

import datetime
import os
import time

from stagehil import __version__
from stagehil.config import Config
from stagehil.numerics.reference import BUILTINS
from stagehil.wire.commands import DEFAULT_MAX_BYTES
from stagehil.wire.replies import Status
from stagehil.wire.states import State

from stagehil.daemon.jobs import IdentifyJob
from stagehil.daemon.link import LoopLink
from stagehil.daemon.publisher import Publisher

# A status reply is reused for this long (s): 50 clients polling at 100 Hz then cost one status
# build a millisecond, not 5000 a second (bench/daemon.py, scenario load). Any other command
# drops it, so a client always sees the effect of its own command.
STATUS_REUSE_S = 0.001
_EMPTY_TIMING = {"p50": None, "p99": None, "p999": None, "max": None}
_BUILTIN_NAMES = list(BUILTINS)


def public_controller(info: dict) -> dict:
    """``status.controller`` without the service's bookkeeping (``rev``, ``layout``, ...)."""
    return {k: info[k] for k in ("name", "params", "fields", "safe_keys")}


class StatusBuilder:
    """Builds :class:`~stagehil.wire.replies.Status` from the link's shared memory and view,
    the publisher's counters and the service's other parts; keeps the last encoded reply."""

    def __init__(self, cfg: Config, link: LoopLink, publisher: Publisher, *, model_path, auth=None, amplifier=None):
        self.cfg = cfg
        self.link = link
        self.publisher = publisher
        self.auth = auth
        self.amplifier = amplifier
        # what a recording of this daemon says it came from (status.daemon)
        self.identity = {"version": __version__, "pid": os.getpid(),
                         "config": None if cfg.source is None else str(cfg.source),
                         "model": model_path, "driver": cfg.driver.name,
                         "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        self._reply: tuple[float, list[bytes]] | None = None  # (when built, the encoded reply)

    # -- the reuse of an encoded reply -----------------------------------------------------

    def reusable(self) -> list[bytes] | None:
        """The reply built less than :data:`STATUS_REUSE_S` ago, if any."""
        if self._reply is not None and time.monotonic() - self._reply[0] < STATUS_REUSE_S:
            return self._reply[1]
        return None

    def keep(self, reply: list[bytes]) -> None:
        self._reply = (time.monotonic(), reply)

    def drop(self) -> None:
        """Another command came: the next status is built afresh."""
        self._reply = None

    # -- the reply -------------------------------------------------------------------------

    def build(self, snap: dict, *, job: IdentifyJob | None, job_result: dict | None, recorder=None,
              learning=None) -> Status:
        """The ``status`` result for the snapshot ``snap`` (``LoopSnapshot.read``)."""
        link, view, pub = self.link, self.link.view, self.publisher
        dt = link.dt
        info, state = view.controller, snap["state"]
        n, j = snap["ref_n"], snap["ref_j"]
        reference = None
        if n:
            reference = {"name": view.reference_name, "samples": n, "dt": dt, "duration_s": n * dt,
                         "remaining": max(0, n - 1 - j) if state == State.RUNNING else 0}
        job_info = None
        if job is not None and snap["job_i"] >= 0:
            i = snap["job_i"]
            job_info = {"name": "identify", "progress": i / job.n, "done": i >= job.n or job.aborted,
                        "aborted": job.aborted}
        stats = link.stats
        cycles = snap["cycles"]
        loop = {"rate_hz": self.cfg.loop.rate_hz, "dt": dt, "cycles": cycles, "overruns": snap["overruns"],
                "overruns_late_start": snap["overruns_late_start"],
                "max_consecutive_overruns": snap["max_consecutive_overruns"],
                "jitter_us": stats.summary("jitter", max_ns=snap["jitter_max_ns"]) if cycles else dict(_EMPTY_TIMING),
                "compute_us": stats.summary("compute", max_ns=snap["compute_max_ns"]) if cycles else dict(_EMPTY_TIMING)}
        if job is not None:
            job_result = {**job.result, "progress": job_info["progress"] if job_info else 1.0}
        t, s = self.cfg.telemetry, self.cfg.safety
        return Status.model_validate({
            "state": state,
            "controller": {**public_controller(info), "values": self._controller_values(info)},
            "reference": reference,
            "fault": view.fault if state == State.FAULT else None,
            "fault_cause": view.fault_cause if state == State.FAULT else None,
            "job": job_info,
            "job_result": job_result,
            "loop": loop,
            "telemetry": {"pub": pub.endpoint, "fields": list(info["layout"]), "columns": info["columns"],
                          "seq": pub.seq, "batch_hz": t.batch_hz, "json_hz": t.json_hz, "dropped": pub.dropped,
                          "curve": t.curve},
            "auth": {"curve": False} if self.auth is None else self.auth.snapshot(),
            "limits": {"y_min_um": s.y_min_um, "y_max_um": s.y_max_um, "u_min_v": s.u_min_v, "u_max_v": s.u_max_v,
                       "max_bytes": DEFAULT_MAX_BYTES, "max_samples": link.trajectory.capacity},
            "amplifier": None if self.amplifier is None else self.amplifier.snapshot(),
            "daemon": self.identity,
            "recorder": None if recorder is None else recorder.snapshot(),
            "last_run": pub.last_run,
            "builtins": _BUILTIN_NAMES,
            "learning": None if learning is None else learning.status(),
        })

    def _controller_values(self, info: dict) -> dict:
        """The controller's own telemetry values in the newest row of the ring (zeros while
        the newest row still predates the controller)."""
        ring = self.link.ring
        names = info["fields"]
        k = ring.rows_written - 1
        if k < info["from_k"] or not names:
            return {name: 0.0 for name in names}
        row = ring.array[k % ring.capacity]
        first = len(info["layout"]) - len(names)
        return dict(zip(names, row[first : first + len(names)].tolist()))
