"""`stagehil scope`: a live plot of a running daemon's telemetry, with its buttons (docs/scope.md).

The scope is a client like any other (docs/protocol.md), through a facility
:class:`~stagehil.facility.session.Session`: its telemetry tap brings the ``tel`` batches, its
command thread asks for ``status`` twice a second and sends the buttons' commands. Three rules
shape it:

- **Every row is kept.** The last ``--seconds-shown`` seconds of rows (10 kHz: 100 000 of
  them for 10 s) sit in a :class:`RowRing`; decimation happens when a curve is drawn
  (:func:`minmax_decimate`, :func:`stride_decimate`), never in the buffer, so zooming into the
  recent past shows each cycle, and a one-cycle spike still reaches the screen as the
  extreme of its pixel column.
- **The GUI never waits for the daemon.** The session's threads do every request (with a
  short timeout) and drain the telemetry socket; on a timer the GUI takes what has arrived
  (the batches of its :class:`~stagehil.facility.session.Subscription`, the replies of the
  requests it submitted, the newest status), so a daemon that is gone costs the GUI nothing
  and the status line says so.
- **Qt is optional.** Nothing here imports Qt or pyqtgraph at module level: ``stagehil.cli``
  imports this module to build its parser on machines without Qt, and only
  :class:`Scope` (through :func:`import_qt`) needs the ``scope`` extra.

The numeric helpers (:class:`RowRing`, the decimators, :func:`display_unit`, :func:`status_text`)
are plain functions over numpy and the reply models, testable without a display. A column's
unit is the daemon's (``status.telemetry.columns``); :func:`display_unit` is how the scope
writes it.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import Future
from pathlib import Path

import numpy as np
import zmq

from stagehil.errors import ParameterError, StagehilError, UnavailableError
from stagehil.facility.session import Arrival, Session
from stagehil.wire import commands, errors, telemetry
from stagehil.wire.client import Client, DaemonTimeout
from stagehil.wire.replies import Status

DEFAULT_SECONDS_SHOWN = 10.0
"""How much telemetry the scope keeps and shows (s): every row of it."""

HYSTERESIS_S = 2.0
"""The hysteresis plot shows the last this many seconds (two periods of ``paper-triangle``)."""

STATUS_PERIOD_S = 0.5
"""How often the status line asks the daemon for ``status`` (s): 2 Hz."""

CLIENT_TIMEOUT_S = 1.0
"""How long a command or status request waits for the daemon before the scope says it is gone (s)."""

RECEIVE_PERIOD_MS = 10
"""The telemetry socket is drained this often (ms); at 100 batches/s that is about one per tick."""

REDRAW_PERIOD_MS = 50
"""Curves are redrawn this often (ms), 20 frames a second; receiving does not wait for drawing."""

MAX_BATCHES_PER_TICK = 500
"""A receive tick stops after this many batches, so a backlog cannot freeze the GUI."""

MIN_BUCKETS = 500
"""Fewest min/max buckets per curve; more when the plot is wider (one per pixel column)."""

MAX_XY_POINTS = 4000
"""Most points of the hysteresis curve (stride decimation of the last :data:`HYSTERESIS_S`)."""

NM_PER_UM = 1000.0

WINDOW_SIZE = (1440, 900)
"""The window's initial size (px), and so the screenshot's."""

PNG_QUALITY = 0
"""Qt's PNG "quality" is the compression effort: 0, the smallest file (lossless either way)."""

STANDARD_FIELDS = ("t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v", "fault_code")
"""The columns every ``tel`` batch carries; the ones after them are the controller's own."""

NO_DAEMON_HINT = "no daemon at {addr}: is it running? (make run / stagehil run --config ...)"

INSTALL_HINT = "pip install 'stagehil[scope]'"

# How the scope writes the schema's units: the micro sign where the wire spells "u" (ASCII).
_DISPLAY_UNITS = {"um": "µm", "us": "µs", "um/V": "µm/V", "um/s": "µm/s"}

# One palette for the dark theme, chosen to stay apart for colour-blind readers (Okabe-Ito).
THEME = {
    "background": "#14171c",
    "foreground": "#d6dae0",
    "grid_alpha": 0.25,
    "yd_um": "#e6e6e6",
    "y_um": "#56b4e9",
    "e_um": "#e69f00",
    "u_v": "#009e73",
    "loop": "#cc79a7",
    "loop_head": "#f0e442",
    "controller": ("#56b4e9", "#e69f00", "#009e73", "#cc79a7", "#f0e442", "#d55e00", "#0072b2", "#999999"),
    "fault": "#ff5c5c",
    "estop": "#c62828",
}


# ---------------------------------------------------------------------------------------------
# Qt, on demand


def import_qt():
    """``(pyqtgraph, QtCore, QtGui, QtWidgets)``, or :class:`~stagehil.errors.UnavailableError`
    saying how to install them (chained to the ImportError)."""
    try:
        import pyqtgraph as pg
        from pyqtgraph.Qt import QtCore, QtGui, QtWidgets
    except ImportError as exc:
        raise UnavailableError(
            f"stagehil scope needs pyqtgraph and Qt, which are not installed ({exc}): {INSTALL_HINT}"
        ) from exc
    return pg, QtCore, QtGui, QtWidgets


# ---------------------------------------------------------------------------------------------
# The buffer and the decimators (numpy only)


class RowRing:
    """The last ``capacity`` telemetry rows, every one of them; read oldest first.

    Stored column by column, ``(len(fields), capacity)``, because a redraw reads a few whole
    columns and a batch writes a hundred rows: reads are contiguous, writes are small.

    Parameters
    ----------
    fields : sequence of str
        The column names of the ``tel`` header the rows come with.
    capacity : int
        Rows kept (>= 1), e.g. ``ceil(seconds_shown / dt)``.
    """

    def __init__(self, fields, capacity: int):
        if int(capacity) < 1:
            raise ParameterError(f"capacity must be at least 1 row, got {capacity!r}")
        self.fields = list(fields)
        self.capacity = int(capacity)
        self._col = {name: j for j, name in enumerate(self.fields)}
        self._buf = np.full((len(self.fields), self.capacity), np.nan)
        self.total = 0  # rows ever added; the newest row is number total - 1

    def __len__(self) -> int:
        return min(self.total, self.capacity)

    def extend(self, rows: np.ndarray) -> None:
        """Append ``(n, len(fields))`` rows; the oldest fall out once ``capacity`` is reached."""
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] != len(self.fields):
            raise ParameterError(f"rows must have shape (n, {len(self.fields)}), got {rows.shape}")
        n = rows.shape[0]
        if n > self.capacity:  # only the newest capacity rows can stay
            self.total += n - self.capacity
            rows, n = rows[-self.capacity:], self.capacity
        start = self.total % self.capacity
        first = min(n, self.capacity - start)
        self._buf[:, start:start + first] = rows[:first].T
        self._buf[:, :n - first] = rows[first:].T
        self.total += n

    def column(self, name: str, last: int | None = None) -> np.ndarray:
        """A copy of column ``name``, oldest row first; ``last``: only the newest ``last`` rows."""
        j = self._col[name]
        size = len(self)
        count = size if last is None else max(0, min(int(last), size))
        end = self.total % self.capacity if self.total >= self.capacity else size
        begin = end - count
        if begin >= 0:
            return self._buf[j, begin:end].copy()
        return np.concatenate((self._buf[j, begin:], self._buf[j, :end]))

    def has(self, name: str) -> bool:
        return name in self._col


def minmax_decimate(x: np.ndarray, y: np.ndarray, buckets: int, *, phase: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """At most about ``2 * buckets`` points that draw like all of ``(x, y)``.

    The samples are cut into buckets of ``b = ceil(n / buckets)`` consecutive samples; each
    bucket gives its minimum and its maximum, in their time order, at their own ``x``. Drawn
    one bucket per pixel column, this is the curve itself: every extreme is on screen, only
    points that would fall on pixels already lit are left out. The first and the last sample
    are always kept, so the curve spans the data and ends at the newest row.

    Parameters
    ----------
    x, y : numpy.ndarray
        ``(n,)`` abscissa (s) and values. NaN (a tripped cycle's row) makes its bucket NaN: a
        gap in the curve, which is what happened.
    buckets : int
        Number of buckets (>= 1), about the plot's width in pixels.
    phase : int
        Index of ``x[0]`` in the whole stream (e.g. the ring's row number): buckets start on
        multiples of ``b`` of it, so they do not shift as new rows arrive and the envelope
        does not shimmer while scrolling. The samples before the first boundary and after
        the last full bucket are kept as they are (fewer than ``b`` each).

    Returns
    -------
    (x_out, y_out) : tuple of numpy.ndarray
        Copies; all of ``(x, y)`` when ``n <= 2 * buckets``.
    """
    x, y = np.asarray(x), np.asarray(y)
    if x.shape != y.shape or x.ndim != 1:
        raise ParameterError(f"x and y must be 1-D arrays of one length, got {x.shape} and {y.shape}")
    if int(buckets) < 1:
        raise ParameterError(f"buckets must be >= 1, got {buckets!r}")
    n = y.size
    if n <= 2 * int(buckets):
        return x.copy(), y.copy()
    b = math.ceil(n / int(buckets))
    head = (-int(phase)) % b
    nb = (n - head) // b
    body = y[head:head + nb * b].reshape(nb, b)
    base = head + np.arange(nb) * b
    with np.errstate(invalid="ignore"):
        lo, hi = base + np.argmin(body, axis=1), base + np.argmax(body, axis=1)
    pairs = np.empty(2 * nb, dtype=np.intp)
    pairs[0::2], pairs[1::2] = np.minimum(lo, hi), np.maximum(lo, hi)
    idx = np.concatenate((np.arange(head), pairs, np.arange(head + nb * b, n)))
    if idx[0] != 0:
        idx = np.concatenate(([0], idx))
    if idx[-1] != n - 1:
        idx = np.concatenate((idx, [n - 1]))
    return x[idx], y[idx]


def stride_decimate(x: np.ndarray, y: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Every ``ceil(n / max_points)``-th point of a parametric curve ``(x, y)``, counted back
    from the newest one, which is always kept (the head of the loop as it forms).

    Min/max buckets have no meaning for an XY curve; at 10 kHz a triangle loop moves a small
    fraction of a pixel per sample, so a stride of a few samples loses nothing visible.
    """
    x, y = np.asarray(x), np.asarray(y)
    n = y.size
    if n <= max_points:
        return x.copy(), y.copy()
    step = math.ceil(n / max_points)
    idx = np.arange(n - 1, -1, -step)[::-1]
    return x[idx], y[idx]


def display_unit(unit: str) -> str:
    """A unit of the daemon's schema as the scope shows it (``"um"`` -> ``"µm"``; ``""``, a
    pure number, stays empty)."""
    return _DISPLAY_UNITS.get(unit, unit)


def column_units(status: Status | None) -> dict[str, str]:
    """Each telemetry column's unit as the scope shows it, from ``status.telemetry.columns``."""
    if status is None:
        return {}
    return {name: display_unit(status.telemetry.unit(name)) for name in status.telemetry.fields}


def controller_fields(fields) -> list[str]:
    """The controller's own columns of a ``tel`` header: those after the standard ones."""
    return [f for f in fields if f not in STANDARD_FIELDS]


def _fmt_us(value) -> str:
    return "–" if value is None else f"{value:.1f} µs"


def status_text(status: Status) -> str:
    """The status line for a daemon's ``status`` result: state, controller, reference, loop
    jitter p99, overruns, telemetry drops, and the fault if one is latched."""
    reference = (status.reference.name if status.reference is not None else None) or "none loaded"
    parts = [
        f"state {status.state}",
        f"controller {status.controller.name}",
        f"reference {reference}",
        f"jitter p99 {_fmt_us(status.loop.jitter_us.p99)}",
        f"overruns {status.loop.overruns}",
    ]
    if status.telemetry.dropped:
        parts.append(f"telemetry dropped {status.telemetry.dropped} rows")
    parts.append(f"FAULT: {status.fault} (Reset fault to clear)" if status.fault else "no fault")
    return "  |  ".join(parts)


# ---------------------------------------------------------------------------------------------
# The window


def _check_endpoint(option: str, addr: str) -> None:
    """A ParameterError naming the option for an endpoint ZeroMQ cannot connect to
    (``tcp://host:port``, ``ipc://path``), before any thread or window depends on it."""
    ctx = zmq.Context.instance()
    sock = ctx.socket(zmq.SUB)
    try:
        sock.connect(addr)
    except zmq.ZMQError as exc:
        raise ParameterError(f"--{option} {addr!r} is not an endpoint ZeroMQ can connect to ({exc}); "
                             "give one such as tcp://127.0.0.1:5556") from None
    finally:
        sock.close(0)


class Scope:
    """The scope's window: plots, buttons and status line, fed by the sockets.

    Composition rather than a QMainWindow subclass, so that the Qt classes are only
    touched when a Scope is made (this module imports without Qt). :attr:`window` is the
    QMainWindow; :attr:`curves` maps a name (``"yd_um"``, ``"y_um"``, ``"e_nm"``, ``"u_v"``,
    ``"loop"``, and each controller field) to its PlotDataItem.

    Parameters
    ----------
    command, telemetry : str
        The daemon's endpoints.
    seconds_shown : float
        Telemetry kept and shown (s).
    curve : CurveKeys, optional
        CURVE keys for a daemon with authentication (``--key``, ``--server-key``).
    telemetry_curve : bool, optional
        Subscribe with CURVE; None: as the daemon's ``status.telemetry.curve`` says when
        ``curve`` is given, else no.
    status_period_s, client_timeout_s : float
        Status poll period and request timeout (s).
    """

    def __init__(
        self,
        command: str = commands.COMMAND_ENDPOINT,
        telemetry: str = telemetry.TELEMETRY_ENDPOINT,
        *,
        seconds_shown: float = DEFAULT_SECONDS_SHOWN,
        curve=None,
        telemetry_curve: bool | None = None,
        status_period_s: float = STATUS_PERIOD_S,
        client_timeout_s: float = CLIENT_TIMEOUT_S,
    ):
        if not (math.isfinite(seconds_shown) and seconds_shown > 0):
            raise ParameterError(f"seconds_shown must be a finite time > 0 s, got {seconds_shown!r}")
        if telemetry_curve and curve is None:
            raise ParameterError("telemetry_curve=True needs CURVE keys (--key and --server-key)")
        for option, addr in (("command", command), ("telemetry", telemetry)):
            _check_endpoint(option, addr)
        self.pg, self.QtCore, self.QtGui, self.QtWidgets = import_qt()
        self.command_addr, self.telemetry_addr = command, telemetry
        self.seconds_shown = float(seconds_shown)
        self._curve, self._telemetry_curve = curve, (False if curve is None else telemetry_curve)

        self.ring: RowRing | None = None
        self.dt: float | None = None
        self.rows_received = 0
        self.missed_rows = 0
        self.t_first: float | None = None  # loop time of the first row received (s)
        self.paused = False
        self.last_status: Status | None = None
        self.daemon_answers: bool | None = None  # None until the first status reply or timeout
        self._status_seq = -1  # the status cache's entry shown last
        self._units: dict[str, str] = {}  # each column's unit, from the daemon's schema
        self._pending: list[tuple[str, Future]] = []  # the buttons' requests, in the order sent
        # The scope keeps every row itself (RowRing): the tap's own ring is not read.
        self.session = Session(command, telemetry, curve=curve, telemetry_curve=telemetry_curve,
                               timeout_s=client_timeout_s, poll_s=status_period_s, retry_s=status_period_s,
                               ring_s=0.1, name="stagehil-scope")
        self._subscription = None
        self._build_window()
        self._rx_timer = self._timer(RECEIVE_PERIOD_MS, self.poll)
        self._draw_timer = self._timer(REDRAW_PERIOD_MS, self.redraw)

    # -- the session -----------------------------------------------------------------------------
    def start(self) -> None:
        """Connect the session, start the timers and show the window."""
        self._subscription = self.session.tap.subscribe()
        self.session.connect()
        self._rx_timer.start()
        self._draw_timer.start()
        self.window.show()

    def close(self) -> None:
        """Stop the timers and the session (its threads and sockets), close the window."""
        self._rx_timer.stop()
        self._draw_timer.stop()
        if self._subscription is not None:
            self._subscription.close()
        self.session.close()
        self.window.close()

    def submit(self, what: str, request: Callable[[Client], object]) -> None:
        """Send ``request(client)`` (a button's command) through the session; its outcome shows
        in the message line as ``what: ok, ...`` or ``what refused: ...``."""
        self._pending.append((what, self.session.submit(request)))

    def estop(self) -> None:
        """The E-STOP button: ``estop`` through the session's e-stop thread, never behind a
        command that is still waiting for its reply."""
        self._pending.append(("estop", self.session.submit_estop()))

    def poll(self) -> int:
        """One receive tick: the batches that arrived into the ring, the newest status into the
        status line, the commands' outcomes into the message line; never blocks. Returns the
        number of batches taken."""
        self._take_replies()
        seq, status = self.session.cache.snapshot()
        if seq != self._status_seq and self.session.answers is not None:
            self._status_seq = seq
            self._on_status(status, self.session.cache.error)
        if self._subscription is None:
            return 0
        arrivals = self._subscription.take(MAX_BATCHES_PER_TICK)
        for arrival in arrivals:
            self._add_batch(arrival)
        return len(arrivals)

    def _add_batch(self, arrival: Arrival) -> None:
        batch = arrival.batch
        fields, dt = list(batch.fields), float(batch.header.dt)
        if arrival.restarted:
            why = self.session.tap.error
            self.message(f"the telemetry started over ({why.message if isinstance(why, errors.ProtocolError) else why})",
                         error=True)
        if self.ring is None or fields != self.ring.fields or dt != self.dt or arrival.restarted:
            self._new_layout(fields, dt)  # first batch, set_controller, another loop rate, a restart
        else:
            self.missed_rows += arrival.gap
        if len(batch):
            if self.t_first is None:
                self.t_first = float(batch["t"][0])
            self.ring.extend(batch.array)
            self.rows_received += len(batch)

    def _new_layout(self, fields, dt: float) -> None:
        """Start the buffer over for a new column layout or loop period: rows of two layouts
        never share a curve."""
        self.dt = dt
        self.ring = RowRing(fields, math.ceil(self.seconds_shown / dt))
        self.t_first = None
        self._build_controller_plots(controller_fields(fields))

    def _take_replies(self) -> None:
        """The outcome of each finished request, in the order they were sent."""
        while self._pending and self._pending[0][1].done():
            what, future = self._pending.pop(0)
            error = future.exception()
            if error is None:
                self.message(f"{what}: ok, state {getattr(future.result(), 'state', '?')}")
            elif isinstance(error, errors.CommandError):
                self.message(f"{what} refused: {error.code}: {error.message}", error=True)
            elif isinstance(error, DaemonTimeout):
                self.message(f"{what}: " + NO_DAEMON_HINT.format(addr=self.command_addr), error=True)
            else:
                self.message(f"{what} failed: {error}", error=True)

    def _on_status(self, status: Status | None, error: BaseException | None) -> None:
        if status is not None:
            self.daemon_answers, self.last_status = True, status
            text, fault = status_text(status), bool(status.fault)
            self._take_schema(status)
        elif isinstance(error, DaemonTimeout):
            self.daemon_answers, self.last_status = False, None
            text, fault = NO_DAEMON_HINT.format(addr=self.command_addr), True
        else:
            text, fault = f"status failed: {error}", True
        self.status_label.setText(text)
        self.status_label.setStyleSheet(f"color: {THEME['fault'] if fault else THEME['foreground']};")

    def _take_schema(self, status: Status) -> None:
        """The daemon's built-in references into the reference box, and its columns' units into
        the controller plots' titles, when they changed."""
        box = self.reference_box
        builtins = list(status.builtins)
        if [box.itemText(i) for i in range(box.count())] != builtins:
            text = box.currentText()  # what the user typed or chose stays
            box.clear()
            box.addItems(builtins)
            box.setCurrentText(text)
        units = column_units(status)
        if units != self._units:
            self._units = units
            self._title_controller_plots()

    def message(self, text: str, *, error: bool = False) -> None:
        """Show the outcome of the last button in the message line."""
        self.message_label.setText(text)
        self.message_label.setStyleSheet(f"color: {THEME['fault'] if error else THEME['foreground']};")

    # -- drawing -------------------------------------------------------------------------------
    def redraw(self) -> None:
        """Decimate the ring onto the curves (nothing while paused: the curves keep what they
        show, the ring keeps filling). The x range follows the data unless the user zoomed."""
        self._update_data_label()
        if self.paused or self.ring is None or len(self.ring) == 0:
            return
        ring = self.ring
        t = ring.column("t")
        lo, hi = 0, t.size
        view = self.plot_position.getViewBox()
        if not view.autoRangeEnabled()[0]:  # zoomed in x: decimate only what is in view
            x0, x1 = view.viewRange()[0]
            lo = max(0, int(np.searchsorted(t, x0)) - 1)
            hi = min(t.size, int(np.searchsorted(t, x1)) + 1)
        phase = ring.total - len(ring) + lo  # row number of t[lo] in the stream
        buckets = max(MIN_BUCKETS, int(view.width()))
        tv = t[lo:hi]

        def draw(name: str, values: np.ndarray, scale: float = 1.0) -> None:
            xs, ys = minmax_decimate(tv, values[lo:hi] * scale, buckets, phase=phase)
            self.curves[name].setData(xs, ys, connect="finite")

        for name in ("yd_um", "y_um", "u_v"):
            draw(name, ring.column(name))
        draw("e_nm", ring.column("e_um"), NM_PER_UM)
        for name in self._controller_names:
            draw(name, ring.column(name))

        n_loop = math.ceil(min(HYSTERESIS_S, self.seconds_shown) / self.dt)
        u, y = stride_decimate(ring.column("u_v", n_loop), ring.column("y_um", n_loop), MAX_XY_POINTS)
        self.curves["loop"].setData(u, y, connect="finite")
        self.loop_head.setData(u[-1:], y[-1:])

    def _update_data_label(self) -> None:
        if self.ring is None:
            self.data_label.setText(f"waiting for telemetry from {self.telemetry_addr}")
            return
        span = len(self.ring) * self.dt
        text = f"{self.rows_received} rows received, {len(self.ring)} kept ({span:.1f} s), {self.missed_rows} missed"
        self.data_label.setText(text + ("  |  PAUSED (receiving)" if self.paused else ""))

    def seconds_of_data(self) -> float:
        """Loop time covered since the first row received (s): what ``--after`` waits for."""
        if self.ring is None or self.t_first is None or len(self.ring) == 0:
            return 0.0
        return float(self.ring.column("t", 1)[0]) - self.t_first

    def set_paused(self, paused: bool) -> None:
        """Freeze the curves (receiving goes on) or let them follow the data again."""
        self.paused = bool(paused)
        self.pause_button.setChecked(self.paused)
        self._update_data_label()

    # -- building ------------------------------------------------------------------------------
    def _timer(self, period_ms: int, slot):
        timer = self.QtCore.QTimer()
        timer.setInterval(period_ms)
        timer.timeout.connect(slot)
        return timer

    def _plot(self, layout, *, title: str, left: str, bottom: str | None = None, row: int | None = None, col: int = 0):
        plot = layout.addPlot(row=row, col=col, title=title)
        plot.showGrid(x=True, y=True, alpha=THEME["grid_alpha"])
        plot.setLabel("left", left)
        if bottom:
            plot.setLabel("bottom", bottom)
        plot.getAxis("left").setWidth(62)  # aligned y axes in the stacked column
        return plot

    def _pen(self, color: str, *, dashed: bool = False):
        """A one-pixel cosmetic pen: Qt's raster engine draws wider ones about ten times slower,
        and the error trace is a dense min/max envelope."""
        pen = self.pg.mkPen(color, width=1)
        if dashed:
            pen.setStyle(self.QtCore.Qt.PenStyle.DashLine)
        return pen

    def _build_window(self) -> None:
        pg, QtCore, QtWidgets = self.pg, self.QtCore, self.QtWidgets
        pg.setConfigOptions(background=THEME["background"], foreground=THEME["foreground"], antialias=True)
        self.window = QtWidgets.QMainWindow()
        self.window.setWindowTitle(f"stagehil scope: {self.command_addr}")
        central = QtWidgets.QWidget()
        central.setStyleSheet(f"background: {THEME['background']}; color: {THEME['foreground']};")
        outer = QtWidgets.QVBoxLayout(central)
        outer.addLayout(self._build_buttons())

        plots = QtWidgets.QHBoxLayout()
        left = pg.GraphicsLayoutWidget()
        self.plot_position = self._plot(left, title="reference and position", left="position (µm)", row=0)
        self.plot_error = self._plot(left, title="tracking error e = y − y<sub>d</sub>", left="error (nm)", row=1)
        self.plot_voltage = self._plot(left, title="control voltage (piezo)", left="u (V)", bottom="t (s)", row=2)
        for plot in (self.plot_error, self.plot_voltage):
            plot.setXLink(self.plot_position)
        legend = self.plot_position.addLegend(offset=(8, 4), colCount=2)
        self.curves = {
            "yd_um": self.plot_position.plot(name="y<sub>d</sub> reference (µm)", pen=self._pen(THEME["yd_um"], dashed=True)),
            "y_um": self.plot_position.plot(name="y position (µm)", pen=self._pen(THEME["y_um"])),
            "e_nm": self.plot_error.plot(name="e (nm)", pen=self._pen(THEME["e_um"])),
            "u_v": self.plot_voltage.plot(name="u (V)", pen=self._pen(THEME["u_v"])),
        }
        legend.setBrush(pg.mkBrush(THEME["background"] + "e6"))
        plots.addWidget(left, stretch=3)

        right = QtWidgets.QVBoxLayout()
        loop = pg.GraphicsLayoutWidget()
        self.plot_loop = self._plot(loop, title=f"hysteresis: y against u, last {min(HYSTERESIS_S, self.seconds_shown):g} s",
                                    left="y position (µm)", bottom="u piezo voltage (V)")
        self.curves["loop"] = self.plot_loop.plot(pen=self._pen(THEME["loop"]))
        self.loop_head = self.plot_loop.plot(pen=None, symbol="o", symbolSize=8, symbolBrush=THEME["loop_head"],
                                             symbolPen=None)
        right.addWidget(loop, stretch=4)
        self.controller_layout = pg.GraphicsLayoutWidget()
        right.addWidget(self.controller_layout, stretch=5)
        self._controller_names: list[str] = []
        self._build_controller_plots([])
        plots.addLayout(right, stretch=2)
        outer.addLayout(plots, stretch=1)

        self.message_label = QtWidgets.QLabel("")
        self.data_label = QtWidgets.QLabel("")
        self.status_label = QtWidgets.QLabel(f"asking {self.command_addr} for status ...")
        for label in (self.message_label, self.data_label, self.status_label):
            label.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
            outer.addWidget(label)
        self.window.setCentralWidget(central)
        self.window.resize(*WINDOW_SIZE)
        self._update_data_label()

    def _build_controller_plots(self, names: list[str]) -> None:
        """One small plot per controller value (their scales differ by orders of magnitude),
        two columns, x linked to the main plots; rebuilt when the header's fields change."""
        layout = self.controller_layout
        for name in self._controller_names:
            self.curves.pop(name, None)
        layout.clear()
        self._controller_plots: dict = {}
        self._controller_names = list(names)
        if not names:
            layout.addLabel("controller values: none in the telemetry (yet)")
            return
        layout.addLabel("the controller's own values", colspan=2)
        for i, name in enumerate(names):
            plot = self._plot(layout, title=name, left="", row=1 + i // 2, col=i % 2)
            plot.getAxis("left").setWidth(48)
            plot.setXLink(self.plot_position)
            color = THEME["controller"][i % len(THEME["controller"])]
            self.curves[name] = plot.plot(pen=self._pen(color))
            self._controller_plots[name] = plot
        self._title_controller_plots()

    def _title_controller_plots(self) -> None:
        """Each controller plot's title: the column's name and its unit (the daemon's schema)."""
        for name, plot in self._controller_plots.items():
            unit = self._units.get(name, "")
            plot.setTitle(name + (f" ({unit})" if unit else ""))

    def _build_buttons(self):
        QtWidgets = self.QtWidgets
        row = QtWidgets.QHBoxLayout()
        row.addWidget(QtWidgets.QLabel("reference"))
        self.reference_box = QtWidgets.QComboBox()
        self.reference_box.setEditable(True)  # name:key=value,... parameters may be typed
        self.reference_box.setCurrentText("paper-triangle")  # the daemon's builtins come with its status
        self.reference_box.setMinimumWidth(260)
        self.reference_box.setToolTip("a built-in REF, with name:key=value,... parameters (docs/protocol.md)")
        row.addWidget(self.reference_box)
        row.addWidget(QtWidgets.QLabel("duration"))
        self.duration_box = QtWidgets.QDoubleSpinBox()
        self.duration_box.setRange(0.1, 100_000.0)
        self.duration_box.setDecimals(1)
        self.duration_box.setValue(commands.DEFAULT_BUILTIN_DURATION_S)
        self.duration_box.setSuffix(" s")
        row.addWidget(self.duration_box)

        def button(text: str, slot, *, tip: str, style: str = ""):
            b = QtWidgets.QPushButton(text)
            b.setToolTip(tip)
            b.clicked.connect(slot)
            if style:
                b.setStyleSheet(style)
            row.addWidget(b)
            return b

        self.load_button = button("Load", self._load, tip="load_reference: the reference above, this long")
        self.start_button = button("Start", lambda: self.submit("start", lambda c: c.start()),
                                   tip="start: run the loaded reference")
        self.stop_button = button("Stop", lambda: self.submit("stop", lambda c: c.stop()), tip="stop: ramp down, then idle")
        self.reset_button = button("Reset fault", lambda: self.submit("reset_fault", lambda c: c.reset_fault()),
                                   tip="reset_fault: clear a latched fault (state idle)")
        self.pause_button = button("Pause", lambda checked: self.set_paused(checked),
                                   tip="freeze the plots; telemetry is still received and kept")
        self.pause_button.setCheckable(True)
        row.addStretch(1)
        self.estop_button = button(
            "E-STOP", self.estop,
            tip="estop: outputs to the safe state at once, fault latched (its own thread and socket)",
            style=f"background: {THEME['estop']}; color: white; font-weight: bold; padding: 4px 18px;")
        return row

    def _load(self) -> None:
        ref, duration_s = self.reference_box.currentText().strip(), float(self.duration_box.value())
        self.submit("load_builtin", lambda c: c.load_builtin(ref, duration_s=duration_s))


# ---------------------------------------------------------------------------------------------
# The command line


def add_scope_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``stagehil scope`` (the client's connection options, and the scope's own)."""
    p.add_argument("--command", default=commands.COMMAND_ENDPOINT,
                   help=f"the daemon's command endpoint (default {commands.COMMAND_ENDPOINT})")
    p.add_argument("--telemetry", default=telemetry.TELEMETRY_ENDPOINT,
                   help=f"the daemon's telemetry endpoint (default {telemetry.TELEMETRY_ENDPOINT})")
    p.add_argument("--key", type=Path, metavar="FILE",
                   help="this client's secret certificate (NAME.key_secret of `stagehil keys generate`), for a daemon "
                        "with CURVE; with --server-key")
    p.add_argument("--server-key", type=Path, metavar="FILE", help="the daemon's public certificate (its .key file)")
    p.add_argument("--telemetry-curve", action="store_true", default=None,
                   help="subscribe with CURVE too (default: as the daemon's status says)")
    p.add_argument("--seconds-shown", type=float, default=DEFAULT_SECONDS_SHOWN, metavar="S",
                   help=f"seconds of telemetry kept, every row, and shown (default {DEFAULT_SECONDS_SHOWN:g})")
    p.add_argument("--screenshot", type=Path, metavar="FILE",
                   help="save the window as a PNG once --after seconds of data have arrived, then exit")
    p.add_argument("--after", type=float, default=4.0, metavar="S",
                   help="with --screenshot: seconds of telemetry (loop time) to show first (default 4)")
    p.add_argument("--wait", type=float, default=30.0, metavar="S",
                   help="with --screenshot: give up when that much data has not come within --after plus this, s "
                        "(default 30)")


def run(args) -> dict:
    """``stagehil scope``: open the window and run until it is closed; with ``--screenshot``,
    grab it after ``--after`` seconds of data and exit. Returns what the command line prints."""
    from stagehil.wire.client import CurveKeys

    curve = CurveKeys.from_options(args.key, args.server_key)
    if args.screenshot is not None and not (math.isfinite(args.after) and args.after >= 0):
        raise ParameterError(f"--after must be a time >= 0 s, got {args.after!r}")
    _require_display()
    pg, QtCore, _, QtWidgets = import_qt()
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(["stagehil scope"])
    scope = Scope(args.command, args.telemetry, seconds_shown=args.seconds_shown, curve=curve,
                  telemetry_curve=args.telemetry_curve)
    scope.start()
    try:
        if args.screenshot is None:
            app.exec()
            return {"rows": scope.rows_received, "missed_rows": scope.missed_rows}
        return _screenshot(app, scope, args)
    finally:
        scope.close()


def _require_display() -> None:
    """An UnavailableError instead of Qt aborting the process when there is no display
    (Linux without X11 or Wayland, and no QT_QPA_PLATFORM chosen)."""
    if not sys.platform.startswith("linux"):
        return
    if not any(os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")):
        raise UnavailableError("no display to open the scope's window on (DISPLAY and WAYLAND_DISPLAY are unset): "
                               "run it in a desktop session or over ssh -X; for --screenshot without a display, "
                               "set QT_QPA_PLATFORM=offscreen")


def _screenshot(app, scope: Scope, args) -> dict:
    """Wait (processing events) for ``args.after`` seconds of data, draw once more, save."""
    deadline = time.monotonic() + args.after + args.wait  # a bound against a daemon that sends nothing
    while scope.seconds_of_data() < args.after or scope.last_status is None:
        if time.monotonic() > deadline:
            if scope.ring is None:
                raise UnavailableError(f"no telemetry from {scope.telemetry_addr} within {args.after + args.wait:g} s: "
                                       + NO_DAEMON_HINT.format(addr=scope.command_addr) + "; no screenshot written")
            break  # the status line stays as it is, but the data is there
        app.processEvents()
        time.sleep(0.005)
    scope.poll()
    scope.redraw()
    app.processEvents()
    args.screenshot.parent.mkdir(parents=True, exist_ok=True)
    if not scope.window.grab().save(str(args.screenshot), "PNG", PNG_QUALITY):
        raise StagehilError(f"could not write {args.screenshot} (a PNG)")
    return {"screenshot": str(args.screenshot), "rows": scope.rows_received, "missed_rows": scope.missed_rows,
            "seconds_of_data": round(scope.seconds_of_data(), 3)}


def print_result(result: dict) -> None:
    """What ``stagehil scope`` prints when it ends: the screenshot written, the rows seen."""
    if "screenshot" in result:
        print(f"{result['screenshot']}: {result['seconds_of_data']:g} s of data, {result['rows']} rows "
              f"({result['missed_rows']} missed)")
    else:
        print(f"{result['rows']} rows received ({result['missed_rows']} missed)")
