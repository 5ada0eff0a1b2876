"""`stagehil scope` headless (Qt's offscreen platform), fed by real sockets: a PUB socket
sending the daemon's framing (``telemetry.encode_batch``, as tests/test_record_stream.py's
Publisher does) and a fake command socket (REP) that records what it is asked and answers
``status``. The curves must hold what was received (the min/max envelope keeps every extreme,
the last point is the newest row), be drawn where the data says, stand still while paused;
the buttons must send their commands and the status line show the daemon's state, or that
there is none. And the PlotJuggler layout may plot only what ``tel.json`` carries.

No test asserts a time: waits are bounded loops that fail instead of hanging.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import zmq

from harness import ROOT, bind_any, silent_endpoint
from stagehil.wire import commands, replies, telemetry
from stagehil.facility import scope
from stagehil.runtime.cycle import BASE_FIELDS, BASE_SIGNALS
from stagehil.errors import UnavailableError

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")  # before Qt is imported (below, lazily)

CONTROLLER = ("f0_hat", "sigma_um", "p_i_v")
FIELDS = [*BASE_FIELDS, *CONTROLLER]
UNITS = {s.name: s.unit for s in BASE_SIGNALS} | {"f0_hat": "1", "sigma_um": "um", "p_i_v": "V"}
DT = 1e-4
N = 100  # rows per batch, as the daemon's 100 Hz batches at 10 kHz
BOUND_S = 30.0  # bounds a wait against a hang; never a timing claim
LAYOUT = ROOT / "config" / "plotjuggler" / "stagehil-tel-json.xml"


def daemon_status(**changes) -> dict:
    """A whole ``status`` result (tests/fixtures/status.json) with these rows' schema and ``changes``."""
    status = json.loads((ROOT / "tests" / "fixtures" / "status.json").read_text())
    status["telemetry"] |= {"fields": FIELDS, "columns": [{"name": f, "unit": UNITS[f], "meaning": f} for f in FIELDS]}
    status |= {"state": "running", "reference": {"name": "paper-triangle", "samples": 100_000, "dt": DT,
                                                 "duration_s": 10.0, "remaining": 50_000},
               "builtins": ["paper-triangle", "paper-complex", "sine", "triangle"]}
    status["loop"] |= {"overruns": 7, "jitter_us": {"p50": 3.0, "p99": 21.5, "p999": 30.0, "max": 40.0}}
    return status | changes


def wait_for(condition, app, what: str) -> None:
    """Run Qt's event loop until ``condition()``; fail after BOUND_S."""
    deadline = time.monotonic() + BOUND_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {BOUND_S} s for {what}")
        app.processEvents()
        time.sleep(0.002)


# ---------------------------------------------------------------------------------------------
# The pure parts


def test_the_standard_fields_are_the_cycles():
    assert scope.STANDARD_FIELDS == BASE_FIELDS
    assert scope.controller_fields(FIELDS) == list(CONTROLLER)


def test_the_units_are_the_daemons_schema_written_with_the_micro_sign():
    units = scope.column_units(replies.Status.model_validate(daemon_status()))
    assert units["sigma_um"] == units["y_um"] == "µm" and units["p_i_v"] == "V" and units["t"] == "s"
    assert units["f0_hat"] == units["k"] == ""  # a pure number shows no unit
    assert [scope.display_unit(u) for u in ("um", "us", "V", "um/V", "")] == ["µm", "µs", "V", "µm/V", ""]


def test_the_ring_keeps_every_row_in_order():
    ring = scope.RowRing(["t", "k"], capacity=250)
    sent = []
    k = 0
    for n in (0, 1, 99, 100, 7, 300, 60):  # across the wrap, and one chunk larger than the ring
        rows = np.column_stack([np.arange(k, k + n) * DT, np.arange(k, k + n)])
        ring.extend(rows)
        sent.append(rows)
        k += n
        everything = np.vstack(sent)
        np.testing.assert_array_equal(ring.column("k"), everything[-250:, 1])
        np.testing.assert_array_equal(ring.column("t", last=3), everything[-3:, 0])
    assert ring.total == k and len(ring) == 250


def test_minmax_envelope_keeps_every_extreme():
    rng = np.random.default_rng(3)
    n, buckets, phase = 100_003, 700, 12_345
    x = np.arange(n) * DT
    y = np.cumsum(rng.normal(size=n))
    y[[17, 50_000, n - 2]] += [400.0, -400.0, 300.0]  # one-cycle spikes
    xs, ys = scope.minmax_decimate(x, y, buckets, phase=phase)
    b = math.ceil(n / buckets)
    assert ys.size <= 2 * (n // b) + 2 * b + 2  # a few thousand points, not n
    assert xs[0] == x[0] and xs[-1] == x[-1] and ys[-1] == y[-1]
    assert np.all(np.diff(xs) > 0)
    assert ys.max() == y.max() and ys.min() == y.min()
    # every full bucket (aligned on the stream's row number) gives its own extrema
    head = (-phase) % b
    for start in range(head, n - b + 1, b):
        seg = y[start:start + b]
        inside = (xs >= x[start]) & (xs <= x[start + b - 1])
        assert ys[inside].max() == seg.max() and ys[inside].min() == seg.min()
    # the buckets stay where they are when the same rows are decimated as part of a later window
    xs2, ys2 = scope.minmax_decimate(x[b:], y[b:], buckets, phase=phase + b)
    common = (xs > x[b + head + b]) & (xs < x[-b])
    np.testing.assert_array_equal(xs[common], xs2[(xs2 > x[b + head + b]) & (xs2 < x[-b])])


def test_stride_decimation_keeps_the_newest_point():
    x, y = np.arange(10_001.0), np.arange(10_001.0) ** 2
    xs, ys = scope.stride_decimate(x, y, 1000)
    assert xs.size <= 1001 and xs[-1] == x[-1] and ys[-1] == y[-1]


def test_status_text_says_state_controller_timing_and_fault():
    status = daemon_status(state="fault", fault="estop: outputs safe; reset_fault")
    status["controller"]["name"], status["reference"]["name"] = "pid", "sine"
    status["loop"] |= {"overruns": 3, "jitter_us": {**status["loop"]["jitter_us"], "p99": 12.34}}
    text = scope.status_text(replies.Status.model_validate(status))
    for part in ("state fault", "controller pid", "reference sine", "jitter p99 12.3 µs", "overruns 3",
                 "FAULT: estop: outputs safe; reset_fault"):
        assert part in text


# ---------------------------------------------------------------------------------------------
# The window, on real sockets


class Publisher:
    """A PUB socket sending batches in the daemon's framing, on demand; keeps what it sent."""

    def __init__(self):
        self.sock = zmq.Context.instance().socket(zmq.PUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.addr = bind_any(self.sock)
        self.k, self.seq, self.sent = 10_000, 0, []

    def rows(self, n: int) -> np.ndarray:
        k = np.arange(self.k, self.k + n, dtype=float)
        t = k * DT
        yd = 26.0 + 24.0 * np.sin(2 * np.pi * t)
        y = yd + 0.01 * np.cos(40 * t)
        cols = {"t": t, "k": k, "yd_um": yd, "y_um": y, "e_um": y - yd, "u_v": 1.4 * y, "ao_v": 0.14 * y,
                "fault_code": 0 * t, "f0_hat": 0.75 + 0 * t, "sigma_um": 0.001 * np.sin(t), "p_i_v": 0.1 * t}
        return np.column_stack([cols[f] for f in FIELDS])

    def send(self, rows: np.ndarray) -> None:
        for frames in telemetry.encode_batch(self.seq, self.k, DT, FIELDS, rows, json_decimate=200):
            self.sock.send_multipart(frames)
        self.sent.append(rows)
        self.seq += 1
        self.k += rows.shape[0]

    def close(self):
        self.sock.close(0)


class FakeDaemon(threading.Thread):
    """A REP socket answering like the daemon: ``status`` with :attr:`status`, any other
    command ok with the state (or the error in :attr:`refuse`), every request recorded in
    :attr:`requests`."""

    def __init__(self):
        super().__init__(daemon=True)
        self.sock = zmq.Context.instance().socket(zmq.REP)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVTIMEO, 50)
        self.addr = bind_any(self.sock)
        self.requests: list[tuple[str, dict]] = []
        self.refuse: dict[str, tuple[str, str]] = {}
        self.status = daemon_status()
        self.stop = False

    def run(self):
        while not self.stop:
            try:
                frames = self.sock.recv_multipart()
            except zmq.Again:
                continue
            req = commands.decode_request(frames)
            args = req.args.model_dump(exclude_unset=True)
            self.requests.append((req.cmd, args))
            if req.cmd in self.refuse:
                self.sock.send_multipart(replies.encode_reply_error(*self.refuse[req.cmd]))
            elif req.cmd == "status":
                self.sock.send_multipart(replies.encode_reply_ok(self.status))
            else:
                result = {key: self.status[key] for key in ("state", "fault", "fault_cause", "reference")}
                result |= {"start": {"k_start": 10_000}, "stop": {"k_stop": 20_000},
                           "load_reference": {"appended": 1000}}.get(req.cmd, {})
                self.sock.send_multipart(replies.encode_reply_ok(result))
        self.sock.close(0)

    def commands(self) -> list[tuple[str, dict]]:
        return [r for r in self.requests if r[0] != "status"]


@pytest.fixture(scope="module")
def app():
    pytest.importorskip("pyqtgraph")
    pytest.importorskip("PySide6")
    _, _, _, QtWidgets = scope.import_qt()
    return QtWidgets.QApplication.instance() or QtWidgets.QApplication(["test_scope"])


@pytest.fixture
def rig(app):
    """A running scope between a Publisher and a FakeDaemon, subscribed and answered."""
    pub, fake = Publisher(), FakeDaemon()
    fake.start()
    sc = scope.Scope(fake.addr, pub.addr, seconds_shown=1.0,
                     status_period_s=0.1)
    sc.start()
    # The slow joiner: batches sent before the subscription reaches the PUB socket are lost.
    # Send until one arrives, then start over on a clean buffer.
    deadline = time.monotonic() + BOUND_S
    while sc.rows_received == 0:
        assert time.monotonic() < deadline, "the scope never received a batch"
        pub.send(pub.rows(N))
        wait_until = time.monotonic() + 0.05
        while time.monotonic() < wait_until:
            app.processEvents()
    wait_for(lambda: sc.ring.column("k", 1)[0] == pub.k - 1, app, "the warm-up batches")
    yield sc, pub, fake, app
    sc.close()
    fake.stop = True
    fake.join(5)
    pub.close()


def send_and_receive(sc, pub, app, batches: int) -> np.ndarray:
    """Send ``batches`` batches; return every row sent so far once the scope has them all."""
    for _ in range(batches):
        pub.send(pub.rows(N))
    last_k = pub.k - 1
    wait_for(lambda: sc.ring is not None and sc.ring.column("k", 1)[0] == last_k, app, "the batches")
    return np.vstack(pub.sent)


def test_the_curves_hold_the_rows_received(rig):
    sc, pub, _, app = rig
    pub.sent.clear()  # compare with what follows; the ring holds 1 s = 10 000 rows
    sent = send_and_receive(sc, pub, app, 150)  # 1.5 s: the ring wrapped
    # every row is kept, none lost, in order: the last second of what was sent
    assert sc.missed_rows == 0
    for j, field in enumerate(FIELDS):
        np.testing.assert_array_equal(sc.ring.column(field), sent[-10_000:, j])
    # a one-cycle spike sent now still reaches the screen through the decimation
    spike_rows = pub.rows(N)
    spike_rows[37, FIELDS.index("y_um")] = 80.0
    pub.send(spike_rows)
    kept = np.vstack(pub.sent)[-10_000:]
    wait_for(lambda: sc.ring.column("k", 1)[0] == pub.k - 1, app, "the spike's batch")
    sc.redraw()
    t = kept[:, 0]
    for curve, field, scale in (("yd_um", "yd_um", 1.0), ("y_um", "y_um", 1.0), ("u_v", "u_v", 1.0),
                                ("e_nm", "e_um", 1000.0), ("sigma_um", "sigma_um", 1.0), ("p_i_v", "p_i_v", 1.0)):
        x, y = sc.curves[curve].getData()
        values = kept[:, FIELDS.index(field)] * scale
        assert x.size < 5_000, curve  # decimated for display
        assert x[0] == t[0] and x[-1] == t[-1] and y[-1] == values[-1], curve
        assert y.max() == values.max() and y.min() == values.min(), curve
        # every point drawn is a row received, at its own time
        idx = np.searchsorted(t, x)
        np.testing.assert_array_equal(values[idx], y)
    assert sc.curves["y_um"].getData()[1].max() == 80.0
    # the hysteresis loop: u against y over the last HYSTERESIS_S (here the whole second kept), newest last
    u, y = sc.curves["loop"].getData()
    assert u[-1] == kept[-1, FIELDS.index("u_v")] and y[-1] == kept[-1, FIELDS.index("y_um")]
    assert u.size <= scope.MAX_XY_POINTS + 1
    assert sc.loop_head.getData()[0][0] == u[-1]


def _rgb(color) -> np.ndarray:
    return np.array([color.red(), color.green(), color.blue()], dtype=float)


def test_the_frame_shows_the_curve_where_the_data_is(rig):
    sc, pub, _, app = rig
    from pyqtgraph.Qt import QtCore, QtGui

    sent = send_and_receive(sc, pub, app, 20)
    sc.redraw()
    app.processEvents()
    view = sc.plot_position.getViewBox()
    widget = sc.plot_position.getViewWidget()  # the GraphicsView the position plot is in
    sc.plot_position.legend.setVisible(False)  # it covers the curve's top left corner
    app.processEvents()
    image = widget.grab().toImage()
    colour = _rgb(QtGui.QColor(scope.THEME["y_um"]))

    def has_curve_colour(px: int, py: int, radius: int = 2) -> bool:
        for dx in range(-radius, radius + 1):
            for dy in range(-radius, radius + 1):
                if np.abs(_rgb(image.pixelColor(px + dx, py + dy)) - colour).sum() < 120:  # antialiased: >~70% cover
                    return True
        return False

    def pixel_of(t: float, y: float) -> tuple[int, int]:
        p = widget.mapFromScene(view.mapViewToScene(QtCore.QPointF(t, y)))
        return p.x(), p.y()

    y_col, t_col = FIELDS.index("y_um"), FIELDS.index("t")
    kept = sent[-len(sc.ring):]
    x_lo, x_hi = view.viewRange()[0]
    picks = [i for i in np.linspace(len(kept) * 0.1, len(kept) * 0.9, 7).astype(int)]
    hits = [has_curve_colour(*pixel_of(kept[i, t_col], kept[i, y_col])) for i in picks]
    assert all(hits), hits
    assert x_lo <= kept[0, t_col] and kept[-1, t_col] <= x_hi
    # and not where there is no data: 20 um above the curve at the same times (the
    # reference curve lies under y, so it cannot be confused with the y colour there either)
    misses = [has_curve_colour(*pixel_of(kept[i, t_col], kept[i, y_col] + 20.0)) for i in picks]
    assert not any(misses), misses


def test_pause_freezes_the_curves_and_keeps_receiving(rig):
    sc, pub, _, app = rig
    send_and_receive(sc, pub, app, 10)
    sc.redraw()
    before = [c.copy() for c in sc.curves["y_um"].getData()]
    sc.pause_button.click()  # the button, as a user would
    assert sc.paused
    received = sc.rows_received
    sent = send_and_receive(sc, pub, app, 10)
    sc.redraw()
    assert sc.rows_received == received + 10 * N  # still receiving into the ring
    assert sc.ring.column("t", 1)[0] == sent[-1, 0]
    for a, b in zip(before, sc.curves["y_um"].getData()):
        np.testing.assert_array_equal(a, b)  # but the curve stands still
    assert "PAUSED" in sc.data_label.text()
    sc.pause_button.click()
    assert not sc.paused
    sc.redraw()
    assert sc.curves["y_um"].getData()[0][-1] == sent[-1, 0]


def test_the_buttons_send_their_commands(rig):
    sc, _, fake, app = rig
    sc.reference_box.setCurrentText("triangle:low=5,high=20")
    sc.duration_box.setValue(3.5)
    for button in (sc.load_button, sc.start_button, sc.stop_button, sc.estop_button, sc.reset_button):
        button.click()
    wait_for(lambda: len(fake.commands()) >= 5, app, "five commands")
    # the e-stop has a socket of its own (it never queues behind a command): the others in order
    assert [c for c in fake.commands() if c[0] != "estop"] == [
        ("load_reference", {"builtin": "triangle:low=5,high=20", "duration": 3.5}),
        ("start", {}), ("stop", {}), ("reset_fault", {}),
    ]
    assert fake.commands().count(("estop", {})) == 1
    wait_for(lambda: "reset_fault: ok" in sc.message_label.text(), app, "the last command's reply")


def test_a_refused_command_says_why(rig):
    sc, _, fake, app = rig
    fake.refuse["start"] = ("bad_state", "start is not allowed in state running: stop first")
    sc.start_button.click()
    wait_for(lambda: "refused" in sc.message_label.text(), app, "the refusal")
    assert sc.message_label.text() == "start refused: bad_state: start is not allowed in state running: stop first"


def test_the_status_line_shows_the_daemons_state(rig):
    sc, _, fake, app = rig
    wait_for(lambda: "state running" in sc.status_label.text(), app, "a status")
    text = sc.status_label.text()
    assert "controller adaptive-kp-inverse" in text and "jitter p99 21.5 µs" in text and "overruns 7" in text
    fake.status = {**fake.status, "state": "fault", "fault": "position 107 um outside [-5, 105] um"}
    wait_for(lambda: "state fault" in sc.status_label.text(), app, "the fault in the status")
    assert "FAULT: position 107 um outside [-5, 105] um" in sc.status_label.text()


def test_the_reference_list_and_the_units_come_from_the_daemons_status(rig):
    sc, _, fake, app = rig
    builtins = fake.status["builtins"]
    wait_for(lambda: sc.reference_box.count() == len(builtins), app, "the daemon's builtins in the box")
    assert [sc.reference_box.itemText(i) for i in range(len(builtins))] == builtins
    assert sc.reference_box.currentText() == "paper-triangle"  # what was there stays
    titles = {name: plot.titleLabel.text for name, plot in sc._controller_plots.items()}
    assert titles == {"f0_hat": "f0_hat", "sigma_um": "sigma_um (µm)", "p_i_v": "p_i_v (V)"}


def test_no_daemon_is_said_so(app):
    with silent_endpoint() as command, silent_endpoint() as telemetry:  # nothing answers there
        sc = scope.Scope(command, telemetry, seconds_shown=1.0, client_timeout_s=0.2)
        sc.start()
        try:
            wait_for(lambda: sc.daemon_answers is False, app, "the status request to time out")
            assert sc.status_label.text() == scope.NO_DAEMON_HINT.format(addr=command)
            assert "is it running? (make run / stagehil run --config ...)" in sc.status_label.text()
            assert sc.ring is None and "waiting for telemetry" in sc.data_label.text()
        finally:
            sc.close()


def test_the_screenshot_is_the_window_after_that_much_data(app, tmp_path):
    pub, fake = Publisher(), FakeDaemon()
    fake.start()
    stop = threading.Event()

    def publish():  # about the daemon's 100 batches a second, until the scope is done
        while not stop.is_set():
            pub.send(pub.rows(N))
            time.sleep(0.01)

    sender = threading.Thread(target=publish, daemon=True)
    sender.start()
    out = tmp_path / "shots" / "scope.png"
    args = build_args("scope", "--command", fake.addr, "--telemetry", pub.addr,
                      "--seconds-shown", "2", "--screenshot", str(out), "--after", "0.5")
    try:
        result = args.func(args)
    finally:
        stop.set()
        sender.join(5)
        fake.stop = True
        fake.join(5)
        pub.close()
    assert result["screenshot"] == str(out) and result["seconds_of_data"] >= 0.5 and result["rows"] > 0
    from pyqtgraph.Qt import QtGui

    image = QtGui.QImage(str(out))
    assert (image.width(), image.height()) == scope.WINDOW_SIZE


def test_without_qt_the_error_says_what_to_install(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pyqtgraph", None)  # what an absent package looks like to import
    with pytest.raises(UnavailableError, match=r"pip install 'stagehil\[scope\]'"):
        scope.import_qt()


def build_args(*argv: str):
    from stagehil.cli import build_parser

    return build_parser().parse_args(list(argv))


def test_the_cli_needs_no_qt_to_build_its_parser():
    import subprocess
    import sys

    code = ("import sys, stagehil.cli as c; p = c.build_parser(); a = p.parse_args(['scope', '--seconds-shown', '5']); "
            "assert a.func.__module__ == 'stagehil.facility.scope' and a.seconds_shown == 5.0; "
            "assert not [m for m in sys.modules if m.startswith(('PySide6', 'pyqtgraph'))], 'Qt imported'")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr


# ---------------------------------------------------------------------------------------------
# The PlotJuggler layout


def tel_json_series(fields) -> set[str]:
    """The series PlotJuggler's JSON parser makes of the daemon's tel.json messages on topic
    tel.json: ``tel.json/<key>`` for every key of the row object."""
    rows = np.zeros((1, len(fields)))
    (_, (topic, payload)) = telemetry.encode_batch(0, 0, DT, fields, rows, json_decimate=1)
    obj = telemetry.decode_telemetry_json([topic, payload])
    return {f"{topic.decode()}/{key}" for key in obj}


def test_the_plotjuggler_layout_plots_only_what_tel_json_publishes():
    from stagehil.control import controller_class

    root = ET.parse(LAYOUT).getroot()
    assert root.tag == "root"
    # the daemon's default controller's rows: the series a user of config/sim.toml gets
    published = tel_json_series([*BASE_FIELDS, *controller_class("adaptive-kp-inverse").fields])
    plots = root.findall("./tabbed_widget[@parent='main_window']/Tab/Container//DockArea/plot")
    assert len(plots) == 4
    plotted, modes = [], []
    for plot in plots:
        modes.append(plot.get("mode"))
        for curve in plot.findall("curve"):
            if plot.get("mode") == "XYPlot":
                plotted += [curve.get("curve_x"), curve.get("curve_y")]
            else:
                plotted.append(curve.get("name"))
    assert set(plotted) <= published, set(plotted) - published
    assert {"tel.json/yd_um", "tel.json/y_um", "tel.json/e_um", "tel.json/u_v"} <= set(plotted)
    assert modes.count("XYPlot") == 1
    xy = root.find(".//plot[@mode='XYPlot']/curve")
    assert (xy.get("curve_x"), xy.get("curve_y")) == ("tel.json/u_v", "tel.json/y_um")
    assert root.find("previouslyLoaded_Streamer").get("name") == "ZMQ Subscriber"
    assert root.find("Plugins/plugin").get("ID") == "ZMQ Subscriber"
