"""`stagehil ioc`: the stage on EPICS Channel Access (docs/epics.md).

A separate process and a plain client of the daemon (docs/protocol.md, through
:class:`stagehil.client.Client`): it never touches the loop, and killing it leaves a run as it
is. It serves, under a prefix (default ``STAGEHIL:``), a motor record ``{P}pos`` that ophyd's
``EpicsMotor`` drives, the daemon's state, fault, e-stop, controller, the error and loop-timing
figures, and the last second of telemetry as waveforms. The server is caproto's asyncio one.

A move (a put to ``{P}pos``, i.e. ``.VAL``) is a trajectory the IOC computes,

.. math:: y_d(\\tau) = y_0 + (y_1 - y_0)\\,\\bigl(\\tau - \\sin(2\\pi\\tau)/(2\\pi)\\bigr),
          \\quad \\tau = t / T \\in [0, 1], \\quad T = 2\\,|y_1 - y_0| / \\mathrm{VELO}

(zero velocity and acceleration at both ends, peak velocity VELO um/s), then a hold of
``y_1``. It is sent in chunks of :data:`CHUNK_S` (``load_reference {"dt"}`` and
``start`` from idle, ``append`` while running), kept one chunk ahead of the loop. When the
trajectory ends the daemon holds its last setpoint (still ``running``), so the stage stays
where it was sent. ``.STOP`` stops appending: the stage stops at the end of what is already
loaded (at most two chunks of travel) and holds there; it does not send the daemon's ``stop``,
which would ramp the output to the safe value (0 V: the stage would fall back to its rest
position). ``.DMOV`` returns to 1 when the telemetry has shown ``|y - y_1| <= RDBD`` for
``{P}pos:SettleTime`` seconds of loop time after the ramp ended.

Every daemon request runs in a worker thread with a short timeout, so the event loop never
waits on the daemon; e-stop has a thread and a socket of its own. A daemon that does not
answer makes ``{P}State`` ``disconnected`` (alarm COMM/INVALID); the IOC keeps trying.
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from stagehil import log
from stagehil.config import DEFAULT_CONFIG, load_config
from stagehil.errors import ParameterError, UnavailableError

DEFAULT_PREFIX = "STAGEHIL:"
CHUNK_S = 0.1
"""Length of one trajectory chunk (s of loop time); the next one is appended when less than
this is left to play."""
WAVEFORM_POINTS = 1000
WAVEFORM_S = 1.0
RING_S = 4.0
"""Telemetry kept in the IOC (s of loop time): the waveforms' second and the settle check's rows."""
STATES = ("idle", "running", "stopping", "fault", "disconnected")
REF_MAX_POINTS = 1_000_000
"""The longest ``{P}Ref:Setpoints_um`` (100 s at 10 kHz, 8 MB: a CA client sends it only with
``EPICS_CA_MAX_ARRAY_BYTES`` above that)."""
REQUEST_TIMEOUT_S = 1.0

_log = log.get_logger("stagehil.ioc")


def client_endpoint(bind: str) -> str:
    """Where a client on this machine connects for a daemon bound at ``bind``
    (``tcp://*:5556`` and ``tcp://0.0.0.0:5556`` are reached on the loopback address)."""
    for wildcard in ("tcp://*:", "tcp://0.0.0.0:"):
        if bind.startswith(wildcard):
            return "tcp://127.0.0.1:" + bind[len(wildcard):]
    return bind


def ramp(y0: float, y1: float, *, velocity_um_s: float, dt: float, min_s: float = 0.01) -> np.ndarray:
    """The setpoints (um) of a move from ``y0`` to ``y1``, one per loop period ``dt`` (s).

    .. math:: y_d(\\tau) = y_0 + (y_1 - y_0)(\\tau - \\sin(2\\pi\\tau)/(2\\pi))

    over ``T = max(2 |y1 - y0| / velocity_um_s, min_s)`` seconds: the peak velocity is
    ``velocity_um_s``, velocity and acceleration are zero at both ends. The first sample is one
    period after ``y0``, the last is exactly ``y1``.
    """
    if not (velocity_um_s > 0 and math.isfinite(velocity_um_s)):
        raise ParameterError(f"velocity_um_s must be > 0, got {velocity_um_s!r}")
    duration = max(2.0 * abs(y1 - y0) / velocity_um_s, min_s)
    n = max(1, int(math.ceil(duration / dt)))
    tau = np.arange(1, n + 1) / n
    out = y0 + (y1 - y0) * (tau - np.sin(2 * np.pi * tau) / (2 * np.pi))
    out[-1] = y1
    return out


def resample(y_um: np.ndarray, *, dt_s: float, to_dt_s: float) -> np.ndarray:
    """Setpoints ``y_um``, ``dt_s`` apart, on the loop's grid ``to_dt_s`` (linear interpolation
    over the same span; the last sample is kept). The daemon takes trajectories only on its
    own period (docs/protocol.md), so a waveform written at another period is resampled here."""
    y = np.asarray(y_um, dtype=np.float64).ravel()
    if y.size == 0:
        raise ValueError("an empty trajectory: write at least one setpoint")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"setpoint {int(np.argmin(np.isfinite(y)))} is not finite")
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise ValueError(f"the setpoints' period must be > 0 s, got {dt_s!r}")
    if math.isclose(dt_s, to_dt_s, rel_tol=1e-9) or y.size == 1:
        return y
    span_s = (y.size - 1) * dt_s
    t_new = np.arange(int(math.floor(span_s / to_dt_s + 1e-9)) + 1) * to_dt_s
    out = np.interp(t_new, np.arange(y.size) * dt_s, y)
    if span_s - t_new[-1] > 1e-6 * to_dt_s:  # the span is not a whole number of loop periods
        out = np.append(out, y[-1])
    return out


def settle_index(k: np.ndarray, y: np.ndarray, *, target: float, tolerance: float, settle_n: int) -> int | None:
    """The first row at which ``|y - target| <= tolerance`` has held for ``settle_n`` cycles
    in a row (by ``k``: a gap in the rows restarts the count), or None."""
    ok = np.abs(y - target) <= tolerance
    run_start = None
    for i in range(len(k)):
        if not ok[i] or (i > 0 and k[i] != k[i - 1] + 1):
            run_start = i if ok[i] else None
            if run_start is None:
                continue
        if run_start is None:
            run_start = i
        if k[i] - k[run_start] + 1 >= settle_n:
            return i
    return None


class TelemetryRing:
    """The last :data:`RING_S` seconds of the columns the IOC uses, filled by a thread that
    subscribes with its own :class:`~stagehil.client.Client` (a socket is used by one thread)."""

    COLUMNS = ("k", "yd_um", "y_um", "e_um", "u_v")

    def __init__(self, command: str, telemetry: str, curve=None):
        self.command, self.telemetry, self.curve = command, telemetry, curve
        self.lock = threading.Lock()
        self.chunks: deque = deque()
        self.rows_held = 0
        self.dt: float | None = None
        self.last_arrival = None  # monotonic time of the last batch
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="stagehil-ioc-telemetry", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=3.0)

    def _run(self) -> None:
        from stagehil.client import Client
        from stagehil.protocol import ProtocolError

        while not self._stop.is_set():
            with Client(self.command, self.telemetry, timeout_s=REQUEST_TIMEOUT_S, curve=self.curve,
                        telemetry_curve=False if self.curve is None else None) as client:
                try:
                    for header, rows, _gap in client.batches(idle_s=0.5):
                        if self._stop.is_set():
                            return
                        if header is None:
                            continue
                        self._add(header, rows)
                except ProtocolError:  # a daemon that restarted (k going back): start afresh
                    with self.lock:
                        self.chunks.clear()
                        self.rows_held = 0
                except Exception as exc:  # noqa: BLE001 - never let the thread die; try again
                    _log.warning("ioc.telemetry_error", error=str(exc))
                    time.sleep(0.5)

    def _add(self, header: dict, rows: np.ndarray) -> None:
        fields = header["fields"]
        try:
            cols = [fields.index(c) for c in self.COLUMNS]
        except ValueError:
            return
        block = np.ascontiguousarray(rows[:, cols])
        keep = int(RING_S / header["dt"])
        with self.lock:
            self.dt = header["dt"]
            self.last_arrival = time.monotonic()
            self.chunks.append(block)
            self.rows_held += len(block)
            while self.chunks and self.rows_held - len(self.chunks[0]) >= keep:
                self.rows_held -= len(self.chunks.popleft())

    def rows(self, *, since_k: float = -1, last_s: float | None = None) -> np.ndarray:
        """The rows held (columns :attr:`COLUMNS`) with ``k > since_k``, or only the last
        ``last_s`` seconds."""
        with self.lock:
            chunks = list(self.chunks)
            dt = self.dt
        if not chunks:
            return np.empty((0, len(self.COLUMNS)))
        rows = np.vstack(chunks)
        if last_s is not None and dt:
            rows = rows[-max(1, int(last_s / dt)):]
        return rows[rows[:, 0] > since_k]


def add_ioc_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``stagehil ioc``."""
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, metavar="PATH",
                   help="the daemon's config: its [command] bind and [telemetry] pub are where the IOC connects, "
                        "its [safety] y_min_um/y_max_um the soft limits")
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"the PV name prefix (default {DEFAULT_PREFIX})")
    p.add_argument("--velocity", type=float, default=100.0, metavar="UM_PER_S",
                   help="initial .VELO: the peak velocity of a move, um/s (default 100)")
    p.add_argument("--tolerance", type=float, default=0.1, metavar="UM",
                   help="initial .RDBD: a move is done when |y - target| stays within this, um (default 0.1)")
    p.add_argument("--settle", type=float, default=0.02, metavar="S",
                   help="initial {P}pos:SettleTime: how long it must stay within .RDBD, s of loop time (default 0.02)")
    p.add_argument("--margin", type=float, default=1.0, metavar="UM",
                   help="the soft limits .HLM/.LLM are [safety] y_max_um/y_min_um moved inwards by this, um (default 1)")
    p.add_argument("--key", type=Path, metavar="FILE",
                   help="this client's secret certificate, for a daemon with CURVE; with --server-key")
    p.add_argument("--server-key", type=Path, metavar="FILE", help="the daemon's public certificate (its .key file)")


def run(args) -> dict:
    """``stagehil ioc``: serve until SIGINT/SIGTERM."""
    try:
        import caproto  # noqa: F401
    except ImportError as exc:
        raise UnavailableError("stagehil ioc needs caproto: pip install 'stagehil[epics]'") from exc
    from stagehil.auth import CurveKeys

    config = load_config(args.config)
    curve = CurveKeys.from_options(args.key, args.server_key)
    margin = float(args.margin)
    lo, hi = config.safety.y_min_um + margin, config.safety.y_max_um - margin
    if not lo < hi:
        raise ParameterError(f"--margin {margin} um leaves no travel inside [safety] "
                             f"{config.safety.y_min_um}..{config.safety.y_max_um} um")
    for name, value in (("--velocity", args.velocity), ("--tolerance", args.tolerance), ("--settle", args.settle)):
        if not (math.isfinite(value) and value > 0):
            raise ParameterError(f"{name} must be > 0, got {value!r}")
    # EPICS base: EPICS_CAS_SERVER_PORT, when set, is the server's port (overriding
    # EPICS_CA_SERVER_PORT); caproto's server reads only the latter, so pass it on.
    if os.environ.get("EPICS_CAS_SERVER_PORT"):
        os.environ["EPICS_CA_SERVER_PORT"] = os.environ["EPICS_CAS_SERVER_PORT"]
    from stagehil import _ioc_server

    _ioc_server.serve(
        prefix=args.prefix,
        command=client_endpoint(config.command.bind),
        telemetry=client_endpoint(config.telemetry.pub),
        curve=curve,
        limits=(lo, hi),
        velocity=args.velocity,
        tolerance=args.tolerance,
        settle_s=args.settle,
    )
    return {}


def print_result(result: dict) -> None:
    pass
