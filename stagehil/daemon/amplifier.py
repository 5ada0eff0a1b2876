"""The daemon's side of a serial amplifier (``[amplifier]``): one thread in the service process.

A serial command takes milliseconds and a dead link a timeout (a second, typically, and as
long again to resynchronise), so nothing here may run where a request is answered or
telemetry is drained, and nothing runs in the loop process at all. :class:`AmplifierSupervisor`
owns the amplifier driver and the only thread that talks to it:

- at start (:meth:`~AmplifierSupervisor.start`, before the loop process is spawned, so
  before anything drives the DAQ output): ``open`` (link, identity, limits, setpoints 0 V)
  and ``prepare_for_run`` (gain and range checked against the config, the clamp set, the
  offset verified at 0 V), in the calling thread; a failure is the daemon's start-up error;
- then, from its thread: ``status`` at ``status_hz`` (a failure marks the amplifier
  ``lost``, and each later poll tries a full reconnect until one succeeds), and the safe
  state whenever :meth:`~AmplifierSupervisor.request_safe_state` asks (a loop fault, an
  estop, a run's stop), before the next poll;
- a link lost (the first failure after it was ``ok``: a status read or a safe state that
  failed, after the driver's own recovery within its ``timeout_s``) is counted, and with
  ``[amplifier] on_link_lost = "fault"`` (the default) the service, which alone talks to
  the loop, latches fault ``amplifier`` when it sees the count grow
  (:meth:`~AmplifierSupervisor.link_losses`) and refuses ``reset_fault`` while the state is
  ``lost`` (:meth:`~AmplifierSupervisor.link_down`); with ``"warn"`` it is only logged;
- at shutdown (:meth:`~AmplifierSupervisor.close`): the thread stopped, the safe state, the
  port closed, each bounded in time.

The service reads :meth:`~AmplifierSupervisor.snapshot` for ``status``: a copy under a lock
that no serial call holds, so a silent amplifier shows there (``busy`` names the call in
flight) and never delays a reply. Each event is logged once: ``amplifier.ready``,
``amplifier.safe_state`` (with its reason) or ``amplifier.safe_state_failed``,
``amplifier.lost`` (with ``on_link_lost``), ``amplifier.reconnected``, ``amplifier.warning``.
"""

from __future__ import annotations

import threading
import time

from stagehil import log
from stagehil.runtime.amplifier import RunLimits, check_amplifier_config
from stagehil.config import Config

#: Joining the thread, and waiting for the driver at shutdown, in units of the driver's
#: timeout: a call in flight takes at most its timeout and one more to resynchronise.
SHUTDOWN_TIMEOUTS = 3.0
_LOST_HINT = {
    "fault": "the loop latches fault amplifier; reset_fault is accepted once the link is back (amplifier.reconnected)",
    "warn": "the loop goes on with nobody supervising the amplifier until it reconnects ([amplifier] on_link_lost = "
            "\"warn\")",
}


class AmplifierSupervisor:
    """The configured amplifier, its status poll and its safe state, off the request path.

    Constructing it validates ``[amplifier.options]`` (no I/O). Call :meth:`start` once,
    :meth:`close` always.
    """

    def __init__(self, cfg: Config, *, logger=None):
        self.name = cfg.amplifier.name
        self.on_link_lost = cfg.amplifier.on_link_lost
        self.amp = check_amplifier_config(cfg)
        self.limits = RunLimits.from_config(cfg)
        options = getattr(self.amp, "options", None)
        self.status_hz = float(getattr(options, "status_hz", 1.0))
        self._timeout_s = float(getattr(options, "timeout_s", 1.0))
        self.log = logger or log.get_logger("daemon")
        self._io = threading.Lock()  # one caller of the driver at a time
        self._lock = threading.Lock()  # what snapshot() reads; never held during I/O
        self._wake = threading.Event()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._started = False
        self._pending_safe: str | None = None
        self._state = "unconnected"
        self._status: dict | None = None
        self._status_t: float | None = None
        self._error: str | None = None
        self._error_t: float | None = None
        self._safe: dict | None = None
        self._busy: tuple[str, float] | None = None
        self._counts = {"polls": 0, "errors": 0, "reconnects": 0, "safe_states": 0}
        self._losses = 0  # times the link went from ok to lost
        self._loss_error: str | None = None  # the failure that lost it the last time (not a later reconnect's)
        self._warned: set[str] = set()

    # -- the service's calls ---------------------------------------------------------------

    def start(self) -> dict:
        """Connect, check and prepare the amplifier in this thread, then poll from another.

        Raises the driver's typed error (its message says what to fix); the amplifier is
        then left as the driver left it (its setpoints at 0 V if the link came up), and
        :meth:`close` only closes the port.
        """
        with self._io:
            self._set_busy("connect")
            try:
                self.amp.open()
                status = self.amp.prepare_for_run(self.limits, verify_output=True)
            finally:
                self._set_busy(None)
        self._started = True
        self._record_ok(status)
        chans = {ch: {"output_v": c["output_v"], "max_v": c["max_v"]} for ch, c in status.get("channels", {}).items()}
        self.log.info("amplifier.ready", name=self.name, port=self.amp.device_id(), model=status.get("model"),
                      firmware=status.get("firmware"), limit_v=status.get("limit_v"), clamp_v=status.get("clamp_v"),
                      echo_at_connect=status.get("echo_at_connect"),
                      compat_mode_at_connect=status.get("compat_mode_at_connect"), channels=chans)
        self._thread = threading.Thread(target=self._run, name="stagehil-amplifier", daemon=True)
        self._thread.start()
        return status

    def request_safe_state(self, reason: str) -> None:
        """Ask the thread to put the amplifier safe; returns at once. Requests made while one
        is pending are one (the first reason is the one logged)."""
        if not self._started:
            return
        with self._lock:
            if self._pending_safe is None:
                self._pending_safe = reason
        self._wake.set()

    def link_losses(self) -> tuple[int, str | None]:
        """``(losses, error)``: how many times the link was lost so far, and the failure that
        lost it the last time. The service compares the count with the one it last acted on
        (a loss is never missed, even when the link came back before the service looked); no
        I/O, no wait."""
        with self._lock:
            return self._losses, self._loss_error

    def link_down(self) -> str | None:
        """The error while the link is lost (the thread is reconnecting), else None."""
        with self._lock:
            return self._error if self._state == "lost" else None

    def snapshot(self) -> dict:
        """``status.amplifier``: what the thread last saw, without waiting for it."""
        now = time.monotonic()

        def age(t):
            return None if t is None else round(now - t, 3)

        with self._lock:
            busy = None if self._busy is None else {"operation": self._busy[0], "for_s": age(self._busy[1])}
            return {
                "name": self.name, "port": self.amp.device_id(), "state": self._state, "status_hz": self.status_hz,
                "on_link_lost": self.on_link_lost,
                "status": self._status, "status_age_s": age(self._status_t),
                "error": self._error if self._state == "lost" else None,
                "last_error": self._error, "last_error_age_s": age(self._error_t),
                "safe_state": None if self._safe is None else {**{k: v for k, v in self._safe.items() if k != "t"},
                                                               "age_s": age(self._safe["t"])},
                "busy": busy, **self._counts,
            }

    def close(self, reason: str = "daemon shutdown") -> None:
        """Stop the thread, put the amplifier safe (if :meth:`start` succeeded), close the
        port. Never raises; bounded by a few driver timeouts even on a dead link."""
        self._stopping = True
        self._wake.set()
        bound_s = SHUTDOWN_TIMEOUTS * self._timeout_s + 1.0
        if self._thread is not None:
            self._thread.join(bound_s)
        try:
            if self._started:
                if self._io.acquire(timeout=bound_s):
                    try:
                        self._safe_state(reason)
                    finally:
                        self._io.release()
                else:  # the thread is stuck in a call the driver does not bound: say so, close anyway
                    self.log.error("amplifier.safe_state_failed", reason=reason,
                                   error=f"the amplifier thread did not let go of the driver within {bound_s:g} s")
        finally:
            try:
                self.amp.close()
            except Exception as exc:  # close() must not raise; if a driver's does, say so and go on
                self.log.warning("amplifier.close_failed", error=f"{type(exc).__name__}: {exc}")
            with self._lock:
                self._state = "closed"

    # -- the thread ------------------------------------------------------------------------

    def _run(self) -> None:
        period_s = 1.0 / self.status_hz
        next_poll = time.monotonic() + period_s
        while not self._stopping:
            with self._lock:
                reason, self._pending_safe = self._pending_safe, None
            if reason is not None:
                with self._io:
                    self._safe_state(reason)
            elif time.monotonic() >= next_poll:
                self._poll()
                next_poll = time.monotonic() + period_s
            self._wake.wait(max(0.0, next_poll - time.monotonic()))
            self._wake.clear()

    def _poll(self) -> None:
        """One status read; after a failure, a full reconnect instead (``open`` and
        ``prepare_for_run`` without the output check, which a running loop's EXT would fail)."""
        with self._io:
            reconnect = self._state == "lost"
            self._set_busy("reconnect" if reconnect else "status")
            try:
                if reconnect:
                    self.amp.open()
                    status = self.amp.prepare_for_run(self.limits, verify_output=False)
                else:
                    status = self.amp.status()
            except Exception as exc:  # every failure of the driver, typed or not: the amplifier is lost
                self._record_error(exc)
                return
            finally:
                self._set_busy(None)
        self._record_ok(status, reconnected=reconnect)

    def _safe_state(self, reason: str) -> None:
        """The driver's safe state, recorded and logged once (the caller holds ``_io``)."""
        self._set_busy("safe_state")
        try:
            self.amp.safe_state()
        except Exception as exc:
            error = f"{type(exc).__name__}: {exc}"
            with self._lock:
                self._safe = {"reason": reason, "ok": False, "error": error, "t": time.monotonic()}
                self._counts["safe_states"] += 1
            self.log.error("amplifier.safe_state_failed", reason=reason, error=error)
            self._record_error(exc, quiet=True)
            return
        finally:
            self._set_busy(None)
        with self._lock:
            self._safe = {"reason": reason, "ok": True, "error": None, "t": time.monotonic()}
            self._counts["safe_states"] += 1
        self.log.info("amplifier.safe_state", reason=reason, port=self.amp.device_id())

    # -- bookkeeping -----------------------------------------------------------------------

    def _set_busy(self, operation: str | None) -> None:
        with self._lock:
            self._busy = None if operation is None else (operation, time.monotonic())

    def _record_ok(self, status: dict, *, reconnected: bool = False) -> None:
        with self._lock:
            self._state, self._status, self._status_t = "ok", status, time.monotonic()
            self._counts["polls"] += 1
            if reconnected:
                self._counts["reconnects"] += 1
        if reconnected:
            self.log.info("amplifier.reconnected", port=self.amp.device_id(), model=status.get("model"))
        warnings = set(status.get("warnings") or ())
        for text in sorted(warnings - self._warned):
            self.log.warning("amplifier.warning", warning=text)
        self._warned = warnings

    def _record_error(self, exc: Exception, *, quiet: bool = False) -> None:
        error = f"{type(exc).__name__}: {exc}"
        with self._lock:
            first = self._state != "lost"
            self._state, self._error, self._error_t = "lost", error, time.monotonic()
            self._counts["errors"] += 1
            if first:
                self._losses, self._loss_error = self._losses + 1, error
        if first and not quiet:  # quiet: amplifier.safe_state_failed said it already
            self.log.warning("amplifier.lost", port=self.amp.device_id(), error=error, on_link_lost=self.on_link_lost,
                             hint=_LOST_HINT[self.on_link_lost])
