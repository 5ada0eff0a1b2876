"""``status.last_run``: the last completed run's result (docs/protocol.md, status).

The streaming tally against ``tracking_metrics``; the service's run book-keeping (which rows
a run tracks, rows held while a call is in flight, drops); and a real daemon: a run stopped,
a run ended by an estop, checked against the telemetry a client received."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stagehil.wire import errors
from stagehil.wire.telemetry import Rows
from stagehil.daemon.runs import Run, RunLog
from stagehil.numerics.metrics import METRIC_KEYS, TrackingTally, tracking_metrics
from harness import daemon_settings, reset_daemon, stop_daemon, wait_state

FIELDS = ("t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v", "fault_code")


# -- the tally -------------------------------------------------------------------------------


def _close(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for key in a:
        np.testing.assert_allclose(a[key], b[key], rtol=1e-12, atol=0.0, err_msg=key)


def test_the_tally_over_arbitrary_batches_equals_tracking_metrics_of_the_whole():
    rng = np.random.default_rng(63)
    for trial in range(20):
        n = int(rng.integers(1, 5000))
        e = rng.normal(0.0, rng.uniform(0.01, 2.0), n)
        yd = rng.uniform(-5.0, 60.0, n)
        cuts = np.sort(rng.integers(0, n + 1, int(rng.integers(0, 12))))
        tally = TrackingTally()
        for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, n]):  # empty batches among them
            tally.add(e[lo:hi], yd[lo:hi])
        m = tally.metrics()
        assert m.pop("samples") == n
        _close(m, tracking_metrics(e, yd))
        # and against the definitions themselves
        ref = {"mean_abs_error_um": np.mean(np.abs(e)), "rms_error_um": np.sqrt(np.mean(e * e)),
               "max_abs_error_um": np.max(np.abs(e)), "reference_range_um": np.ptp(yd)}
        ref["rms_error_pct"] = 100.0 * ref["rms_error_um"] / ref["reference_range_um"]
        _close(m, ref)


def test_non_finite_rows_are_skipped_not_propagated():
    rng = np.random.default_rng(64)
    e, yd = rng.normal(0.0, 0.1, 1000), rng.uniform(2.0, 50.0, 1000)
    bad = rng.choice(1000, 40, replace=False)
    e_nan, yd_nan = e.copy(), yd.copy()
    e_nan[bad[:20]] = np.nan
    e_nan[bad[20:30]] = np.inf
    yd_nan[bad[30:]] = np.nan
    keep = np.ones(1000, bool)
    keep[bad] = False
    tally = TrackingTally()
    tally.add(e_nan[:500], yd_nan[:500])
    tally.add(e_nan[500:], yd_nan[500:])
    m = tally.metrics()
    assert m.pop("samples") == 960
    _close(m, tracking_metrics(e[keep], yd[keep]))
    _close(tracking_metrics(e_nan, yd_nan), tracking_metrics(e[keep], yd[keep]))


def test_an_empty_tally_gives_nan_figures_and_zero_samples_without_raising():
    tally = TrackingTally()
    tally.add(np.array([np.nan, np.nan]), np.array([1.0, 2.0]))  # only rows that are skipped
    tally.add(np.empty(0), np.empty(0))
    m = tally.metrics()
    assert m["samples"] == 0 and set(m) == {*METRIC_KEYS, "samples"}
    assert all(math.isnan(m[key]) for key in METRIC_KEYS)
    assert all(math.isnan(v) for v in tracking_metrics(np.empty(0), np.empty(0)).values())
    flat = tracking_metrics(np.array([0.1, -0.1]), np.array([5.0, 5.0]))  # no range: no percentage
    assert flat["reference_range_um"] == 0.0 and math.isnan(flat["rms_error_pct"])
    assert flat["rms_error_um"] == pytest.approx(0.1, rel=1e-12)


# -- the service's runs, without a daemon ------------------------------------------------------


def _rows(k0: int, n: int, *, fault_from: int | None = None) -> np.ndarray:
    """Rows ``k0 ..`` as the loop writes them: e = 0.5 and yd = k / 1000, the fault code
    from cycle ``fault_from`` on (the tripping row NaN)."""
    k = np.arange(k0, k0 + n, dtype=float)
    rows = np.zeros((n, len(FIELDS)))
    rows[:, 1], rows[:, 2], rows[:, 4] = k, k / 1000.0, 0.5
    if fault_from is not None:
        rows[k >= fault_from, 7] = 5.0
        rows[k == fault_from, 2:7] = np.nan
    return rows


def test_a_run_tracks_from_k_start_to_k_stop_and_holds_what_a_call_may_have_changed():
    log = RunLog()
    log.feed(0, _rows(0, 100), FIELDS)  # before any run: nothing to do
    log.hold(100)  # a start in flight: its reply comes after rows 100.. were drained
    log.feed(100, _rows(100, 50), FIELDS)
    run = Run(k_start=120, reference="r", controller="c")
    log.begin(run)  # the reply taken in
    assert log.complete(150) == []
    log.release()
    assert run.tally.samples == 30  # 120 .. 149
    log.feed(150, _rows(150, 50), FIELDS)
    log.hold(200)  # a stop in flight; its ramp from 210 on (hold rows: e = 0)
    block = _rows(200, 30)
    block[10:, 4] = 0.0
    log.feed(200, block, FIELDS)
    log.dropped(230, 240)  # past the tracked span: not missing from it
    run.k_stop = 210
    log.release()
    run.end("idle", 400, None, None)
    assert log.complete(399) == []  # not all of its rows drained yet
    (done,) = log.complete(400)
    report = done.report()
    assert report["tracked_samples"] == 210 - 120 and report["rows_missing"] == 0
    assert report["k_start"] == 120 and report["k_stop"] == 210 and report["k_end"] == 400
    assert report["ended_by"] == "stop" and report["end_state"] == "idle" and report["fault_cause"] is None
    assert report["rms_error_um"] == pytest.approx(0.5, rel=1e-12)
    assert report["reference_range_um"] == pytest.approx(0.209 - 0.120, rel=1e-9)
    assert log.runs == []


def test_a_run_a_fault_ended_counts_its_dropped_rows_and_none_with_a_fault_code():
    log = RunLog()
    run = Run(k_start=0, reference=None, controller="c")
    log.begin(run)
    log.feed(0, _rows(0, 100, fault_from=300), FIELDS)
    log.dropped(100, 120)
    log.feed(120, _rows(120, 280, fault_from=300), FIELDS)  # the fault's rows, tripping one first
    run.end("fault", 300, "an oscillation", "oscillation")
    (done,) = log.complete(400)
    report = done.report()
    assert report["tracked_samples"] == 280 and report["rows_missing"] == 20  # 280 + 20 = k_end - k_start
    assert report["ended_by"] == "fault" and report["fault_cause"] == "oscillation" and report["k_stop"] is None
    json.dumps(report, allow_nan=False)  # no NaN in it, ever
    empty = Run(k_start=5, reference=None, controller="c")
    empty.end("fault", 5, "estop", "estop")
    report = empty.report()
    assert report["tracked_samples"] == 0 and report["rms_error_um"] is None
    json.dumps(report, allow_nan=False)


# -- a real daemon -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def module_daemon(kp_config, spawn_daemon, tmp_path_factory):
    """A daemon of its own (seed 63: its own simulated stage, so its own device lock)."""
    d = spawn_daemon(kp_config[1], tmp_path_factory.mktemp("last-run"), daemon_settings(seed=63))
    yield d
    stop_daemon(d)


@pytest.fixture
def daemon(module_daemon):
    reset_daemon(module_daemon)  # idle, no fault, as it started (its last_run stays)
    return module_daemon


class Telemetry:
    """The ``tel`` batches a client received, subscribed before the run starts."""

    def __init__(self, client):
        self.gen = client.batches(seconds=120.0, idle_s=1.0)
        self.chunks, self.gaps, self.fields, self.k_next = [], 0, None, None
        self.until(None)  # the subscription delivers: no run row can be missed from here on

    def until(self, k: int | None) -> None:
        """Take batches until one ending at or past cycle ``k`` (None: the first batch)."""
        for batch, gap in self.gen:
            if batch is None:
                continue
            self.gaps += gap
            self.chunks.append(batch.where(slice(None)))  # a copy: the frame is not ours to keep
            self.k_next = batch.header.k_end
            if k is None or self.k_next >= k:
                return
        raise AssertionError(f"no telemetry up to cycle {k} within the time allowed")

    def rows(self) -> Rows:
        self.gen.close()
        return Rows.concat(self.chunks)


def test_last_run_reports_a_stopped_run_as_the_telemetry_shows_it(daemon):
    c = daemon["client"]
    assert daemon["initial"].last_run is None  # its first status: no run had ended yet
    c.load_builtin("paper-triangle", duration_s=1.0)
    tel = Telemetry(c)
    started = c.start()
    k_start = started.k_start
    tel.until(k_start + 3000)  # 0.3 s of the run
    assert c.status().last_run is None  # still running: not a completed run
    stopped = c.stop()
    assert stopped.state == "stopping" and stopped.k_stop > k_start
    k_stop = stopped.k_stop
    try:
        again = c.stop()
    except errors.CommandError:  # the 0.2 s ramp already ended (a slow machine): nothing to compare
        pass
    else:
        assert again.k_stop == k_stop  # a repeated stop waits for the same ramp
    s = wait_state(c, "idle")
    last = s.last_run  # the status that shows idle shows the run
    assert last is not None
    tel.until(last.k_end)
    rows = tel.rows()
    assert last.reference == "paper-triangle" and last.controller == s.controller.name
    assert last.k_start == k_start and last.k_stop == k_stop and last.k_end > k_stop
    assert last.end_state == "idle" and last.ended_by == "stop" and last.fault_cause is None
    assert last.tracked_samples + last.rows_missing == k_stop - k_start
    assert isinstance(last.ended_utc, str) and "T" in last.ended_utc
    k, code = rows["k"], rows["fault_code"]
    tracked = rows.where((k >= k_start) & (k < k_stop) & (code == 0))
    if tel.gaps == 0:  # the client saw every row the daemon published (the usual case)
        assert len(tracked) == last.tracked_samples
        expect = tracking_metrics(tracked["e_um"], tracked["yd_um"])
        for key in METRIC_KEYS:
            np.testing.assert_allclose(getattr(last, key), expect[key], rtol=1e-9, err_msg=key)
    else:  # a subscriber that fell behind: at least no more rows than the daemon's
        assert len(tracked) <= last.tracked_samples
    assert 0.0 < last.rms_error_um < 1.0 and last.max_abs_error_um >= last.rms_error_um
    assert last.reference_range_um > 10.0
    # the stop ramp's rows (after k_stop) held e = 0: not in the figures
    ramp = rows.where((k >= k_stop) & (k < last.k_end))
    assert len(ramp) == 0 or np.all(ramp["e_um"] == 0.0)


def test_an_estop_during_a_run_ends_it_by_fault_and_a_running_run_keeps_the_last_one(daemon):
    c = daemon["client"]
    c.load_builtin("paper-triangle", duration_s=1.0)  # a run stopped first: the last one, kept below
    c.start()
    c.stop()
    previous = wait_state(c, "idle").last_run
    assert previous is not None and previous.ended_by == "stop"
    c.load_builtin("paper-triangle", duration_s=1.0)
    tel = Telemetry(c)
    k_start = c.start().k_start
    tel.until(k_start + 1000)
    assert c.status().last_run == previous  # a run in progress is not a completed one
    assert c.estop().state == "fault"
    s = c.status()
    last = s.last_run
    assert s.state == "fault" and last.k_start == k_start
    assert last.end_state == "fault" and last.ended_by == "fault" and last.fault_cause == "estop"
    assert last.k_stop is None and last.k_end > k_start + 1000
    assert last.tracked_samples + last.rows_missing == last.k_end - k_start
    tel.until(last.k_end + 1)
    rows = tel.rows()
    k, code = rows["k"], rows["fault_code"]
    assert np.all(code[k >= last.k_end] == 5.0) and np.all(code[(k >= k_start) & (k < last.k_end)] == 0.0)
    if tel.gaps == 0:
        tracked = rows.where((k >= k_start) & (k < last.k_end) & (code == 0))
        assert len(tracked) == last.tracked_samples
        np.testing.assert_allclose(last.rms_error_um, tracking_metrics(tracked["e_um"], tracked["yd_um"])["rms_error_um"],
                                   rtol=1e-9)
    c.reset_fault()
    assert c.status().last_run == last  # a reset changes nothing of it
