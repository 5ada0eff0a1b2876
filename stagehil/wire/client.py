"""`stagehil.wire.client.Client`: talk to a running daemon (docs/protocol.md) from Python.

    with Client() as c:
        c.load_builtin("paper-triangle")
        k_start = c.start().k_start
        rows, missed = c.telemetry(seconds=1.0)
        print(rows["e_um"].std(), c.status().state)

A REQ socket with a receive timeout: a daemon that does not answer is an error
(``DaemonTimeout``), never a hang, and the socket is rebuilt so the next call works. Every
command returns its result as its reply model (``stagehil.wire.replies``: ``Status``,
``StartResult``, ...), read by attribute; telemetry comes as batches whose columns are read by
name (``stagehil.wire.telemetry``). The framing, the endpoints and the error a refused request
raises (:class:`stagehil.wire.errors.CommandError`, with the protocol's error code) are the
wire's; this module adds only the sockets. A daemon with CURVE (docs/protocol.md,
Authentication) takes a client whose keys are allow-listed:

    keys = CurveKeys.load("keys/lab-pc.key_secret", "keys/daemon.key")
    with Client("tcp://stage-pc:5556", "tcp://stage-pc:5555", curve=keys) as c:
        c.status()

The `stagehil client` command is in ``stagehil.cli`` (its ``record`` verb writes with
``stagehil.workflows.record``, which the wire does not import).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import zmq

from stagehil.errors import ParameterError, StagehilError
from stagehil.wire.auth import CurveKeys
from stagehil.wire.commands import COMMAND_ENDPOINT, encode_request
from stagehil.wire.replies import (CommandResult, ControllerResult, JobResult, LoadResult, StartResult, Status,
                                   StopResult, parse_result, reply_result)
from stagehil.wire.telemetry import TELEMETRY_ENDPOINT, TOPIC_TEL, Batch, Rows, decode_telemetry, gap_between

__all__ = ["Client", "CurveKeys", "DaemonTimeout", "JobError"]


class DaemonTimeout(StagehilError, TimeoutError):
    """No answer from the daemon in time (is `stagehil run` running, on this address?).

    ``endpoint`` is the address that stayed silent (the command or the telemetry socket),
    ``timeout_s`` how long it was given.
    """

    def __init__(self, message: str, *, endpoint: str = "", timeout_s: float | None = None):
        super().__init__(message)
        self.endpoint, self.timeout_s = endpoint, timeout_s


class JobError(StagehilError, RuntimeError):
    """A job of the daemon (the identification) failed or was aborted; the message says why."""


JOB_ENDS = ("done", "failed", "aborted")
"""The states of ``status.job_result`` after which a job runs no more."""


class Client:
    """A connection to a daemon's command socket (REQ), and on demand to its telemetry (SUB).

    Parameters
    ----------
    command, telemetry : str
        The daemon's command and telemetry endpoints (defaults
        :data:`~stagehil.wire.commands.COMMAND_ENDPOINT`,
        :data:`~stagehil.wire.telemetry.TELEMETRY_ENDPOINT`;
        ``[command] bind`` and ``[telemetry] pub`` in the daemon's config).
    timeout_s : float
        How long a request waits for its reply before :class:`DaemonTimeout` (s).
    curve : CurveKeys, optional
        This client's CURVE key pair and the daemon's public key, for a daemon with
        ``[command] curve_secret_key``. A daemon refuses a client whose key is not in its
        allow-list, or one without CURVE, at the handshake: its requests get no reply, so
        they end in :class:`DaemonTimeout`.
    telemetry_curve : bool, optional
        Whether the telemetry socket uses CURVE (with the same keys). None (default): when
        ``curve`` is given, as the daemon's ``status.telemetry.curve`` says (asked once, at
        the first :meth:`telemetry`); without ``curve``, no. Give True for a client that may
        only subscribe (its key in ``[telemetry] curve_allowed_clients``: no status for it).

    Every command method returns the reply's ``result`` as its model
    (:data:`stagehil.wire.replies.RESULTS`) and raises :class:`~stagehil.wire.errors.CommandError`
    (``code`` one of ``stagehil.wire.errors.ERROR_CODES``) when the daemon refuses it. Constructing connects (ZeroMQ connects lazily: no daemon needs to
    be up yet); use it as a context manager, or call :meth:`close`.
    """

    def __init__(
        self,
        command: str = COMMAND_ENDPOINT,
        telemetry: str = TELEMETRY_ENDPOINT,
        *,
        timeout_s: float = 5.0,
        curve: CurveKeys | None = None,
        telemetry_curve: bool | None = None,
    ):
        if telemetry_curve and curve is None:
            raise ParameterError("telemetry_curve=True needs curve=CurveKeys(...): the keys to subscribe with")
        self.command_addr, self.telemetry_addr, self.timeout_s = command, telemetry, timeout_s
        self.curve, self.telemetry_curve = curve, telemetry_curve
        self.ctx = zmq.Context()
        self._req = None
        self._connect()

    def _connect(self) -> None:
        if self._req is not None:
            self._req.close(0)
        self._req = self.ctx.socket(zmq.REQ)
        self._req.setsockopt(zmq.LINGER, 0)
        self._req.setsockopt(zmq.RCVTIMEO, int(self.timeout_s * 1000))
        if self.curve is not None:
            self.curve.apply(self._req)
        self._req.connect(self.command_addr)

    def close(self) -> None:
        """Close the sockets (unsent requests are dropped: linger 0)."""
        self._req.close(0)
        self.ctx.term()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, cmd: str, args: dict | None = None, setpoints=None) -> Any:
        """Send one command (:func:`~stagehil.wire.commands.encode_request`) and return its
        result as sent (JSON: dicts and lists); the command methods below return it typed.

        Raises :class:`~stagehil.wire.errors.CommandError` for an error reply,
        :class:`~stagehil.wire.errors.ProtocolError` (``bad_reply``) for a reply that does not fit
        the protocol, and :class:`DaemonTimeout` when none comes within ``timeout_s``.
        """
        self._req.send_multipart(encode_request(cmd, args, setpoints))
        try:
            frames = self._req.recv_multipart()
        except zmq.Again:
            self._connect()  # a REQ socket that missed its reply cannot send again
            raise DaemonTimeout(f"no reply from {self.command_addr} within {self.timeout_s} s",
                                endpoint=self.command_addr, timeout_s=self.timeout_s) from None
        return reply_result(frames)

    def call(self, cmd: str, args: dict | None = None, setpoints=None):
        """:meth:`request`, its result parsed into the command's reply model
        (ProtocolError ``bad_reply`` when it does not fit)."""
        return parse_result(cmd, self.request(cmd, args, setpoints))

    # the commands
    def status(self) -> Status:
        """The loop's state, controller, reference, fault, timing and telemetry schema."""
        return self.call("status")

    def load_builtin(self, ref: str, *, duration_s: float | None = None, learn: bool = False) -> LoadResult:
        """Load a built-in REF (``"paper-triangle"``, ``"triangle:low=5,high=20"``), ``duration_s`` long;
        ``learn``: with learning control on its period (``status.learning``)."""
        args = {"builtin": ref} | ({"duration": duration_s} if duration_s else {}) | ({"learn": True} if learn else {})
        return self.call("load_reference", args)

    def load_setpoints(self, setpoints_um, dt_s: float, *, append: bool = False, learn_period_s: float | None = None
                       ) -> LoadResult:
        """Load setpoints (um) sampled every ``dt_s`` (the loop period); ``append``: add them to
        the end of the loaded trajectory (also while running) instead of replacing it;
        ``learn_period_s``: they repeat with this period, and are learned (``status.learning``)."""
        args = {"dt": dt_s, "append": append}
        if learn_period_s is not None:
            args |= {"learn": True, "period": learn_period_s}
        return self.call("load_reference", args, setpoints_um)

    def start(self) -> StartResult:
        """Run the loaded reference from its first sample (``k_start``: the run's first cycle)."""
        return self.call("start")

    def stop(self) -> StopResult:
        """Ramp the output down; the state goes through ``stopping`` to ``idle``."""
        return self.call("stop")

    def estop(self) -> CommandResult:
        """Outputs to the safe state at once; a fault stays latched until :meth:`reset_fault`."""
        return self.call("estop")

    def reset_fault(self) -> CommandResult:
        """Clear a latched fault (state ``idle``)."""
        return self.call("reset_fault")

    def set_controller(self, name: str, params: dict | None = None) -> ControllerResult:
        """Switch to the controller ``name`` with ``params`` (while idle)."""
        return self.call("set_controller", {"name": name, "params": params or {}})

    def set_params(self, params: dict) -> ControllerResult:
        """Change some parameters of the current controller (while running: its safe keys only)."""
        return self.call("set_params", {"params": params})

    def identify(self, *, method: str | None = None, out: str | None = None) -> Status:
        """Start the daemon's identification job (``method`` ``"nnls"`` or ``"lms"``, ``out`` the
        model file, a path on the daemon's machine; defaults: its config's). Replies at once
        with the status; follow the job with :meth:`wait_identify`."""
        args = {key: value for key, value in (("method", method), ("out", out)) if value is not None}
        return self.call("identify", args)

    def wait_identify(self, *, poll_s: float = 0.25, on_status=None) -> JobResult:
        """Poll ``status`` every ``poll_s`` until the identification job ends, calling
        ``on_status(status)`` after each poll; returns ``status.job_result`` when it is done
        (the ``stagehil identify --json`` object, with ``model_loaded``).

        Raises :class:`JobError` when the job failed, was aborted (``estop``), or none was
        started. Interrupting the wait (Ctrl-C) leaves the job running in the daemon.
        """
        while True:
            status = self.status()
            if on_status is not None:
                on_status(status)
            result = status.job_result
            if result is None:
                raise JobError("the daemon has run no identification job: `identify` starts one")
            if result.state == "done":
                return result
            if result.state == "failed":
                raise JobError(f"the identification failed in the daemon: {result.error or 'no reason given'}")
            if result.state == "aborted":
                raise JobError("the identification was aborted (an estop, or a fault): no model was written, "
                               "the daemon goes on with the one it had")
            time.sleep(poll_s)

    def batches(self, *, seconds: float | None = None, until_k: int | None = None, idle_s: float = 1.0):
        """Telemetry as it arrives: yields ``(batch, gap)`` per ``tel`` batch, ``batch`` a
        :class:`~stagehil.wire.telemetry.Batch` (its columns by name, a view of the received
        frame: copy what you keep) and ``gap`` the rows missing between the previous batch and
        this one (:func:`~stagehil.wire.telemetry.gap_between`), for ``seconds`` of wall clock
        (None: until the caller stops), or until a row of cycle ``until_k`` or later has
        arrived. ``tel.json`` messages are skipped. Every ``idle_s`` without a batch it yields
        ``(None, 0)``, so that a caller can give up or say so. A daemon that restarted (``k0``
        going back) raises ``ProtocolError`` ``bad_telemetry``.
        """
        if self.telemetry_curve is None:
            self.telemetry_curve = self.curve is not None and self.status().telemetry.curve
        sub = self.ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.SUBSCRIBE, TOPIC_TEL)
        sub.setsockopt(zmq.RCVTIMEO, int(idle_s * 1000))
        if self.telemetry_curve:
            self.curve.apply(sub)
        sub.connect(self.telemetry_addr)
        prev = None
        t_end = None if seconds is None else time.monotonic() + seconds
        try:
            while t_end is None or time.monotonic() < t_end:
                try:
                    frames = sub.recv_multipart()
                except zmq.Again:
                    yield None, 0
                    continue
                if frames[0] != TOPIC_TEL:  # the prefix subscription also brings tel.json
                    continue
                batch = decode_telemetry(frames)
                gap = 0 if prev is None else gap_between(prev, batch.header)
                prev = batch.header
                yield batch, gap
                if until_k is not None and batch.header.k_end > until_k:
                    return
        finally:
            sub.close(0)

    def telemetry(self, *, seconds: float, until_k: int | None = None) -> tuple[Rows, int]:
        """Subscribe for ``seconds`` (wall clock), or until a row of cycle ``until_k`` or later
        has arrived if that comes first; returns (the rows, by name; rows missed by k0 gaps).

        The batches of :meth:`batches`, stacked. If the fields change on the way
        (``set_controller``), the rows returned are those of the newest layout.
        """
        chunks: list[Rows] = []
        missed, fields = 0, ()
        for batch, gap in self.batches(seconds=seconds, until_k=until_k):
            if batch is None:
                continue
            missed += gap
            if batch.fields != fields:
                chunks = []
            fields = batch.fields
            chunks.append(Rows(batch.fields, np.array(batch.array)))  # a copy: the frame is not ours
        return Rows.concat(chunks, fields), missed
