"""The telemetry publisher: drains the loop's telemetry ring into ``tel`` and ``tel.json``
batches on the PUB socket (``stagehil.wire.telemetry``), counts them (``seq``) and the rows
the ring overwrote before they were read (``dropped``), feeds the same rows to the runs
(``runs.RunLog``), the daemon's recorder and learning control (``learning``), and turns a run whose rows are all drained into
``status.last_run``."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from stagehil.config import Config
from stagehil.runtime.loop import TelemetryRing
from stagehil.wire.telemetry import TOPIC_TEL, encode_batch

from stagehil.daemon.runs import Run, RunLog


class Publisher:
    """The PUB socket's side of the service: one batch per telemetry layout, at ``batch_hz``.

    Parameters
    ----------
    cfg : Config
        The daemon's configuration (``[telemetry]``, the loop rate).
    sock : zmq.Socket
        The PUB socket, bound (or to be bound) by the service.
    logger :
        The daemon's structlog logger (``run.ended``).
    run_meta : callable
        ``run_meta()``: what the recorder writes at a run's start (``Status.run_meta``).
    """

    def __init__(self, cfg: Config, sock, logger, run_meta: Callable[[], dict]):
        self.sock = sock
        self.log = logger
        self.dt = cfg.period_s
        self._run_meta = run_meta
        self._json_every = max(1, int(round(cfg.loop.rate_hz / cfg.telemetry.json_hz)))
        self._batch_s = 1.0 / cfg.telemetry.batch_hz
        self.next_batch = time.monotonic()
        self.endpoint = cfg.telemetry.pub  # until bound
        self.ring: TelemetryRing | None = None
        self.recorder = None  # the daemon's own recorder (stagehil.daemon.recorder), if any
        self.learning = None  # learning control on the loaded reference (stagehil.daemon.learning), if any
        self.read_count = 0
        self.seq = 0
        self.dropped = 0
        self.fields: list[str] = []
        self._layouts: list[tuple[int, list[str]]] = []  # (first cycle, fields) of layouts still to come
        self.runs = RunLog()  # the runs followed until their rows are all drained (runs.Run)
        self.last_run: dict | None = None  # status.last_run: the last completed run's result
        self._recording_run: Run | None = None  # the run the recorder was told began (and not yet ended)
        self._in_call = False  # a call to the loop is in flight: drained rows are held (RunLog.hold)
        self._publishing = False

    def attach(self, ring: TelemetryRing, fields: list[str]) -> None:
        """Drain ``ring`` from its next row on, whose columns are ``fields``."""
        self.ring = ring
        self.fields = list(fields)
        self.read_count = ring.rows_written

    def new_layout(self, from_k: int, fields: list[str]) -> None:
        """The rows have the columns ``fields`` from cycle ``from_k`` on (a controller switch);
        a layout equal to the one in force, or to the one last announced, is no change."""
        if list(fields) != (self._layouts[-1][1] if self._layouts else self.fields):
            self._layouts.append((from_k, list(fields)))

    @property
    def publishing(self) -> bool:
        return self._publishing

    @contextmanager
    def call_in_flight(self) -> Iterator[None]:
        """While a call to the loop is in flight: rows from here on may already be its command's
        (a start's first, a stop's ramp), so the runs get them once its reply is taken in (at
        the next publish outside a call)."""
        self.runs.hold(self.ring.rows_written)
        self._in_call = True
        try:
            yield
        finally:
            self._in_call = False

    def publish_if_due(self, now: float) -> None:
        if now >= self.next_batch:
            self.publish()
            self.next_batch = now + self._batch_s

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
                    rec.run_started(self._run_meta(), k_start=run.k_start)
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
            if self.learning is not None:
                self.learning.feed(k0, part, self.fields)
            for msg in encode_batch(self.seq, k0, self.dt, self.fields, part, json_decimate=self._json_every):
                self.sock.send_multipart(msg, copy=False)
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
        if self.learning is not None:
            self.learning.run_ended()
        if self.recorder is not None and self._recording_run is run:
            self._recording_run = None
            self.recorder.run_ended(run.end_state, run.k_end, run.fault, run.fault_cause)
        last = self.last_run
        self.log.info("run.ended", **{key: last[key] for key in (
            "reference", "controller", "k_start", "k_end", "end_state", "fault_cause", "tracked_samples", "rows_missing",
            "rms_error_um", "max_abs_error_um")})

    def close(self) -> None:
        self.sock.close(0)
