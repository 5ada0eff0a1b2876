"""The loop engine (stagehil.runtime.loop) and `bench loop` (stagehil.workflows.benchloop).

Timing is never asserted: deadline arithmetic, overruns and faults are tested on a FakeClock;
the real-clock tests check only structure and consistency, and wait on the real clock only as
a guard against hanging. The test process itself never goes real-time: real-time setup is
tested in a child interpreter, and `bench loop` runs with ``realtime = "off"``.
"""

from __future__ import annotations

import argparse
import gc
import inspect
import json
import multiprocessing as mp
import os
import subprocess
import sys
import textwrap
import threading
import time
import tracemalloc

import numpy as np
import pytest

from stagehil.errors import ParameterError, StagehilError
from stagehil.runtime.loop import (
    Clock,
    FakeClock,
    LoopEngine,
    LoopOverrunFault,
    MonotonicClock,
    TelemetryRing,
    TimingStats,
    realtime_restore,
    realtime_setup,
)

P = 100_000  # 10 kHz period, ns
#: How long a real-clock test or a child process may take before it is taken to hang. A guard
#: that turns a hang into a failure, never a bound on how fast anything runs: the work guarded
#: takes milliseconds to a few seconds even on a loaded machine.
HANG_GUARD_S = 300.0


def engine_on_fake(cycle, *, period_s=1e-4, fault_after=None, **kw):
    clock = FakeClock(start_ns=1_000_000_007)
    eng = LoopEngine(cycle, period_s=period_s, clock=clock, overrun_fault_after=fault_after, **kw)
    return eng, clock


# ---------------------------------------------------------------------------------------------
# Clocks


def test_clocks_satisfy_the_protocol():
    assert isinstance(MonotonicClock(), Clock)
    assert isinstance(FakeClock(), Clock)
    with pytest.raises(ParameterError):
        MonotonicClock(spin_ns=-1)


def test_monotonic_clock_never_returns_before_the_deadline():
    clock = MonotonicClock(spin_ns=50_000)
    for ahead in (0, 10_000, 200_000, 1_000_000):
        t = clock.now_ns() + ahead
        clock.sleep_until_ns(t)
        assert clock.now_ns() >= t


def test_fake_clock_moves_only_on_sleep_and_advance():
    c = FakeClock(start_ns=5)
    assert c.now_ns() == 5
    c.sleep_until_ns(3)  # in the past: no jump back
    assert c.now_ns() == 5
    c.sleep_until_ns(100)
    c.advance(7)
    assert c.now_ns() == 107
    c.delay_next_wake(20)
    c.sleep_until_ns(200)
    assert c.now_ns() == 220
    c.sleep_until_ns(300)
    assert c.now_ns() == 300  # the injected delay was used once


# ---------------------------------------------------------------------------------------------
# Engine: deadlines, overruns, faults, stop


def test_deadlines_are_absolute_a_slow_cycle_does_not_shift_later_ones():
    starts = []
    clock_box = {}

    def cycle(k):
        c = clock_box["c"]
        starts.append(c.now_ns())
        c.advance(10_000)
        if k == 3:
            c.advance(70_000)  # slow, but ends before the next deadline: no overrun

    eng, clock = engine_on_fake(cycle)
    clock_box["c"] = clock
    eng.run(20)
    t0 = eng.t0_ns
    assert starts == [t0 + k * P for k in range(20)]
    assert eng.stats.overruns == 0 and eng.missed_deadlines == 0
    assert eng.stats.summary("jitter")["max"] == 0.0


def test_overrun_skips_passed_deadlines_and_keeps_the_grid():
    starts = []
    box = {}

    def cycle(k):
        c = box["c"]
        starts.append(c.now_ns())
        c.advance(5_000)
        if k in (4, 9):
            c.advance(150_000)  # ends 1.55 periods after its start: the next deadline has passed

    eng, clock = engine_on_fake(cycle)
    box["c"] = clock
    n = eng.run(15)
    assert n == 15 == eng.cycles
    t0 = eng.t0_ns
    offsets = [s - t0 for s in starts]
    assert all(o % P == 0 for o in offsets)  # every start on the grid t0 + j * period
    slots = [o // P for o in offsets]
    # one slot skipped after each slow cycle, none otherwise
    assert slots == list(range(5)) + list(range(6, 11)) + list(range(12, 17))
    st = eng.stats
    assert st.cycles == 15 and st.overruns == 2 and st.max_consecutive_overruns == 1
    assert eng.missed_deadlines == 2
    assert st.summary("compute")["max"] == pytest.approx(155.0)


def test_no_drift_over_a_million_cycles_even_with_a_non_integer_period():
    # 3 kHz: 333333.33... ns, which an integer-ns period would round and drift by
    last = {}
    box = {}

    def cycle(k):
        last["k"] = k
        last["t"] = box["c"].now_ns()

    eng, clock = engine_on_fake(cycle, period_s=1 / 3000)
    box["c"] = clock
    n = 1_000_000
    eng.run(n)
    assert last["k"] == n - 1
    assert last["t"] - eng.t0_ns == (n - 1) * 10**9 // 3000  # exact, no accumulated rounding
    assert eng.deadline_ns(3000) - eng.t0_ns == 10**9
    assert eng.stats.overruns == 0


def test_late_wakeup_is_jitter_not_an_overrun():
    box = {}

    def cycle(k):
        c = box["c"]
        c.advance(20_000)
        if k == 2:
            c.delay_next_wake(30_000)  # the wait before cycle 3 ends 30 us late

    eng, clock = engine_on_fake(cycle)
    box["c"] = clock
    eng.run(6)
    j = eng.stats.summary("jitter")
    assert j["max"] == 30.0
    assert eng.stats.overruns == 0
    assert eng.stats.jitter_hist.sum() == 6


def test_consecutive_overruns_beyond_the_limit_are_a_fault():
    box = {}
    calls = []

    def cycle(k):
        calls.append(k)
        box["c"].advance(120_000)  # every cycle overruns

    eng, clock = engine_on_fake(cycle, fault_after=3)
    box["c"] = clock
    with pytest.raises(LoopOverrunFault, match="4 consecutive cycles overran") as info:
        eng.run(100)
    assert isinstance(info.value, StagehilError)
    assert calls == [0, 1, 2, 3]  # raised right after the 4th overrun, nothing more run
    assert eng.cycles == 4 and eng.stats.overruns == 4
    # a new run starts a new run of overruns, and numbering can carry on
    calls.clear()
    with pytest.raises(LoopOverrunFault):
        eng.run(100, first_k=4)
    assert calls == [4, 5, 6, 7]
    assert eng.stats.cycles == 8


def test_interrupted_overruns_do_not_fault_and_none_never_faults():
    box = {}

    def cycle(k):
        box["c"].advance(120_000 if k % 3 else 1_000)  # two overruns, one good, repeated

    eng, clock = engine_on_fake(cycle, fault_after=2)
    box["c"] = clock
    eng.run(30)
    assert eng.stats.max_consecutive_overruns == 2 and eng.stats.overruns == 20

    def always(k):
        box["c"].advance(250_000)

    eng2, clock2 = engine_on_fake(always, fault_after=None)
    box["c"] = clock2
    eng2.run(50)
    assert eng2.stats.overruns == 50 and eng2.stats.max_consecutive_overruns == 50
    assert eng2.missed_deadlines == 100  # 2.5 periods each: two slots passed per cycle


def test_fault_after_zero_faults_on_the_first_overrun():
    box = {}
    eng, clock = engine_on_fake(lambda k: box["c"].advance(200_000) if k == 2 else None, fault_after=0)
    box["c"] = clock
    with pytest.raises(LoopOverrunFault):
        eng.run(10)
    assert eng.cycles == 3


def test_stop_and_until():
    box = {}

    def cycle(k):
        if k == 5:
            box["e"].stop()

    eng, clock = engine_on_fake(cycle)
    box["e"] = eng
    assert eng.run(100) == 6
    assert eng.run(3) == 3  # the flag is cleared when a run ends
    eng.stop()
    assert eng.run(3) == 0  # a stop requested before the run: no cycle
    seen = []
    eng2, _ = engine_on_fake(seen.append)
    assert eng2.run(until=lambda: len(seen) >= 7) == 7
    with pytest.raises(ParameterError):
        eng2.run(-1)


def test_stop_from_another_thread_on_the_real_clock():
    started = threading.Event()
    count = []

    def cycle(k):
        count.append(k)
        if k == 50:
            started.set()

    eng = LoopEngine(cycle, period_s=1e-4, overrun_fault_after=None)
    # The thread stops the loop once cycle 50 has run, however long that takes on a busy
    # machine; the guard only keeps a broken engine from hanging the suite.
    t = threading.Thread(target=lambda: (started.wait(HANG_GUARD_S), eng.stop()), daemon=True)
    t.start()
    n = eng.run()  # no limit: only stop() ends it
    t.join(HANG_GUARD_S)
    assert started.is_set() and not t.is_alive()
    assert n >= 51 and n == len(count) == eng.stats.cycles


def test_engine_rejects_bad_arguments():
    for bad in (0, -1e-3, float("nan")):
        with pytest.raises(ParameterError):
            LoopEngine(lambda k: None, period_s=bad)
    with pytest.raises(ParameterError):
        LoopEngine(lambda k: None, period_s=1e-3, overrun_fault_after=-1)


# ---------------------------------------------------------------------------------------------
# Timing statistics


def test_timing_stats_percentiles_against_numpy():
    rng = np.random.default_rng(3)
    period_s = 1e-4
    st = TimingStats(period_s)  # 100 ns bins over [0, 1 ms)
    # Random data, but what the assertions below rely on is made certain, not likely, so that
    # they hold for any random stream (numpy does not promise its streams across versions):
    # exactly 30 values in the jitter histogram's overflow bin, overruns of both kinds.
    below_1ms = rng.lognormal(7.0, 1.2, 20_000).clip(max=999_999)
    jit = np.concatenate([below_1ms, rng.uniform(1.2e6, 3e6, 30)]).astype(np.int64)
    comp = rng.normal(15_000, 2_000, jit.size).clip(0).astype(np.int64)
    over = rng.random(jit.size) < 0.01
    over[-30:] = True  # the 30 huge jitters overran: started late
    jit[0], comp[0], over[0] = 1_000, 150_000, True  # one cycle whose own time ran long
    for j, c, o in zip(jit.tolist(), comp.tolist(), over.tolist()):
        st.record(j, c, o)
    for which, data in (("jitter", jit), ("compute", comp)):
        s = st.summary(which)
        assert set(s) == {"p50", "p99", "p999", "max"}
        assert s["max"] == data.max() / 1000.0  # exact
        for key, q in (("p50", 50), ("p99", 99), ("p999", 99.9)):
            true = np.percentile(data, q, method="inverted_cdf") / 1000.0
            if true * 1000 >= st.n_bins * st.bin_ns:  # in the overflow bin: the exact max bounds it
                assert true <= s[key] == s["max"], (which, key, s[key], true)
            else:  # never below the true quantile, at most one bin (0.1 us) above it
                assert true - 1e-9 <= s[key] <= true + st.bin_ns / 1000.0 + 1e-9, (which, key, s[key], true)
    assert st.cycles == jit.size
    assert st.overruns == int(over.sum())
    runs = max((len(r) for r in "".join("1" if o else "0" for o in over).split("0")), default=0)
    assert st.max_consecutive_overruns == runs
    assert st.jitter_hist[-1] == 30  # the overflow bin
    rep = st.report()
    assert rep["cycles"] == jit.size and rep["jitter_us"] == st.summary("jitter")
    late = int((over & (jit > comp)).sum())  # started later than the cycle took
    assert (rep["overruns_late_start"], rep["overruns_long_compute"]) == (late, int(over.sum()) - late)
    assert 0 < late < int(over.sum())  # the data has both kinds


def test_timing_stats_record_retains_no_memory_and_reset():
    st = TimingStats(5e-5)
    st.record(100, 100)  # warm any lazy attribute
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for i in range(20_000):
        st.record(i * 37 % 700_000, i * 11 % 90_000, i % 97 == 0)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    # What this thread's calls kept, by where it was allocated: the process-wide total would
    # count another thread's (a test before this one may leave an event loop running).
    ours = [tracemalloc.Filter(True, TimingStats.record.__code__.co_filename)]
    kept = sum(d.size_diff for d in after.filter_traces(ours).compare_to(before.filter_traces(ours), "filename"))
    assert kept < 2048
    st.reset()
    assert st.cycles == 0 and st.jitter_hist.sum() == 0 and st.summary()["max"] == 0.0


def test_timing_stats_empty_and_slow_loops():
    assert TimingStats(1e-3).summary("compute") == {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    slow = TimingStats(1.0)  # 1 Hz: the bins widen instead of allocating 1e8 of them
    assert slow.n_bins <= 200_000 and slow.bin_ns * slow.n_bins >= 10 * 10**9
    with pytest.raises(ParameterError):
        TimingStats(1e-3).summary("latency")
    with pytest.raises(ParameterError):
        TimingStats(0.0)


# ---------------------------------------------------------------------------------------------
# Telemetry ring


def fill(ring, k0, k1):
    for k in range(k0, k1):
        ring.row(k)[:] = (k, 2 * k, -k)
        ring.commit(k)


def test_ring_wraparound_read_since_and_dropped():
    ring = TelemetryRing(8, 3)
    assert ring.rows_written == 0
    got = ring.read_since(0)
    assert got.start == 0 and got.rows.shape == (0, 3) and got.dropped == 0
    fill(ring, 0, 5)
    got = ring.read_since(0)
    assert got.start == 0 and got.dropped == 0
    np.testing.assert_array_equal(got.rows[:, 0], np.arange(5))
    fill(ring, 5, 20)
    assert ring.rows_written == 20
    # at most capacity - 1 rows readable: the writer may be filling the slot of the oldest
    got = ring.read_since(5)
    assert got.start == 13 and got.dropped == 8
    np.testing.assert_array_equal(got.rows, [[k, 2 * k, -k] for k in range(13, 20)])
    got = ring.read_since(16)
    assert got.start == 16 and got.dropped == 0 and len(got.rows) == 4
    got.rows[:] = 0  # a copy
    assert ring.array[16 % 8, 0] == 16
    assert ring.read_since(20).rows.shape == (0, 3)
    with pytest.raises(ParameterError):
        ring.read_since(21)
    with pytest.raises(ParameterError):
        TelemetryRing(1, 3)


def test_ring_consumer_that_keeps_up_drops_nothing():
    ring = TelemetryRing(16, 2)
    count, seen = 0, []
    for k in range(1000):
        ring.write(k, (k, k * 0.5))
        if k % 7 == 0:
            got = ring.read_since(count)
            assert got.dropped == 0
            seen.extend(got.rows[:, 0].astype(int).tolist())
            count = got.start + len(got.rows)
    got = ring.read_since(count)
    seen.extend(got.rows[:, 0].astype(int).tolist())
    assert seen == list(range(1000))


def _ring_writer(name: str, n: int) -> None:
    """A spawned process: attach to the ring and write n rows, then say it is done."""
    ring = TelemetryRing.attach(name)
    for k in range(n):
        ring.row(k)[:] = (k, k * 0.25, 7.0)
        ring.commit(k)
    ring.finish()
    ring.close()


def test_shared_ring_across_a_spawned_process():
    n = 200_000
    ring = TelemetryRing.create(capacity=4096, n_fields=3)
    name = ring.name
    try:
        with pytest.raises(ParameterError):
            TelemetryRing.attach(name, capacity=1024)
        proc = mp.get_context("spawn").Process(target=_ring_writer, args=(name, n))
        proc.start()
        give_up = time.monotonic() + HANG_GUARD_S
        count = received = dropped = 0
        while True:
            done = ring.finished
            got = ring.read_since(count)
            k = np.arange(got.start, got.start + len(got.rows))
            np.testing.assert_array_equal(got.rows[:, 0], k)  # no torn or stale row
            np.testing.assert_array_equal(got.rows[:, 1], k * 0.25)
            received += len(got.rows)
            dropped += got.dropped
            count = got.start + len(got.rows)
            if done and count == ring.rows_written:
                break
            if not proc.is_alive() and not ring.finished:
                pytest.fail(f"writer exited with {proc.exitcode} before finishing")
            if time.monotonic() > give_up:
                proc.kill()
                pytest.fail(f"writer still not finished after {HANG_GUARD_S:g} s ({count} of {n} rows)")
        proc.join(HANG_GUARD_S)
        assert proc.exitcode == 0
        assert ring.rows_written == n and received + dropped == n
    finally:
        ring.close()
        ring.unlink()
    with pytest.raises(FileNotFoundError):
        TelemetryRing.attach(name)


# ---------------------------------------------------------------------------------------------
# Real-time setup: whatever the OS grants, the report must say what it is


def _os_view() -> dict:
    reset = getattr(os, "SCHED_RESET_ON_FORK", 0x40000000)
    policy = os.sched_getscheduler(0) & ~reset
    names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
    with open("/proc/self/status") as f:
        locked = next(int(line.split()[1]) for line in f if line.startswith("VmLck:"))
    return {
        "scheduler": names.get(policy, f"policy-{policy}"),
        "priority": os.sched_getparam(0).sched_priority,
        "cpu_affinity": sorted(os.sched_getaffinity(0)),
        "memory_locked": locked > 0,
        "gc_enabled": gc.isenabled(),
    }


def assert_honest(report: dict, os_view: dict, gc_frozen: bool) -> None:
    """``report`` says what the OS says (``os_view``, read in the same process at the same time)."""
    for key, value in os_view.items():
        assert report[key] == value, (key, report[key], value)
    assert report["gc_frozen"] == gc_frozen
    assert isinstance(report["refused"], list) and isinstance(report["warnings"], list)
    assert report["threads"] >= 1 and report["python_threads"] >= 1


def _gc_frozen() -> bool:
    return gc.get_freeze_count() > 0 and not gc.isenabled()


def in_a_child(body: str) -> dict:
    """Run ``body`` in a fresh interpreter and return the JSON object it prints last.

    Real-time setup changes the scheduler, CPU affinity and memory lock of the process that
    calls it. The test process must never get them (a SCHED_FIFO pytest pinned to a CPU can
    starve, or be starved by, everything else on a 2-core CI machine), so the setup runs in a
    child, which can do what it likes with its own scheduling: a few milliseconds of work, no
    spinning, then it restores and exits. ``_os_view`` and ``_gc_frozen`` are defined there too.
    """
    helpers = [inspect.getsource(_os_view), inspect.getsource(_gc_frozen)]
    code = "\n".join(["import gc, json, os", *helpers, textwrap.dedent(body)])
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def assert_restored(child: dict) -> None:
    """After ``realtime_restore`` the child is back where it started."""
    restored, before, after = child["restored"], child["before"], child["after"]
    assert restored["scheduler"] == after["scheduler"] == before["scheduler"]
    assert restored["priority"] == after["priority"] == before["priority"]
    assert restored["cpu_affinity"] == after["cpu_affinity"] == before["cpu_affinity"]
    assert restored["memory_locked"] == after["memory_locked"]
    assert restored["gc_enabled"] and not restored["gc_frozen"] and after["gc_enabled"]


@pytest.fixture
def restore_realtime():
    before = _os_view()
    yield
    after_restore = realtime_restore()
    assert after_restore["scheduler"] == before["scheduler"]
    assert after_restore["cpu_affinity"] == before["cpu_affinity"]
    assert gc.isenabled()


def test_realtime_off_changes_nothing_and_reports_the_os(restore_realtime):
    # "off" touches nothing, so this one may run in the test process itself.
    before = _os_view()
    rep = realtime_setup("off", None, 80)
    assert_honest(rep, _os_view(), _gc_frozen())
    assert rep["refused"] == [] and rep["mode"] == "off"
    assert _os_view() == before


def test_realtime_auto_takes_what_it_can_and_says_so():
    child = in_a_child("""
        from stagehil.runtime.loop import realtime_restore, realtime_setup
        before = _os_view()
        cpu = min(os.sched_getaffinity(0))
        rep = realtime_setup("auto", cpu, 10)
        during, frozen = _os_view(), _gc_frozen()
        restored = realtime_restore()
        print(json.dumps({"cpu": cpu, "rep": rep, "during": during, "gc_frozen": frozen,
                          "restored": restored, "before": before, "after": _os_view()}))
    """)
    rep, cpu = child["rep"], child["cpu"]
    assert_honest(rep, child["during"], child["gc_frozen"])
    assert rep["gc_frozen"] and not child["during"]["gc_enabled"]
    # every step either took effect or is listed as refused
    fifo_ok = rep["scheduler"] == "SCHED_FIFO" and rep["priority"] == 10
    assert fifo_ok or any("SCHED_FIFO" in r for r in rep["refused"])
    assert rep["cpu_affinity"] == [cpu] or any("affinity" in r for r in rep["refused"])
    assert rep["memory_locked"] or any("mlockall" in r for r in rep["refused"])
    assert_restored(child)


def test_realtime_require_succeeds_or_says_what_was_refused():
    child = in_a_child("""
        from stagehil.runtime.loop import RealtimeError, realtime_restore, realtime_setup
        out = {"before": _os_view()}
        try:
            out["rep"] = realtime_setup("require", None, 10)
        except RealtimeError as exc:
            out["error"] = str(exc)
        out["during"], out["gc_frozen"] = _os_view(), _gc_frozen()
        out["restored"] = realtime_restore()
        out["after"] = _os_view()
        print(json.dumps(out))
    """)
    if "error" in child:
        msg = child["error"]
        assert "refused" in msg
        assert any(h in msg for h in ("LimitRTPRIO", "LimitMEMLOCK", "CAP_SYS_NICE", "CAP_IPC_LOCK", "cpu"))
        assert child["during"]["gc_enabled"]  # the collector is given back on failure
        fifo = child["during"]["scheduler"] == "SCHED_FIFO"
        assert fifo != ("SCHED_FIFO" in msg)  # it names exactly what the OS refused
    else:
        rep = child["rep"]
        assert_honest(rep, child["during"], child["gc_frozen"])
        assert rep["refused"] == []
        assert rep["scheduler"] == "SCHED_FIFO" and rep["priority"] == 10 and rep["memory_locked"]
    assert_restored(child)


def test_realtime_rejects_bad_arguments():
    child = in_a_child("""
        from stagehil.errors import ParameterError
        from stagehil.runtime.loop import realtime_setup
        before, raised = _os_view(), []
        for args in (("sometimes",), ("auto", None, 0), ("auto", -1, 50)):
            try:
                realtime_setup(*args)
            except ParameterError:
                raised.append(True)
            else:
                raised.append(False)
        print(json.dumps({"raised": raised, "before": before, "after": _os_view()}))
    """)
    assert child["raised"] == [True, True, True]
    assert child["after"] == child["before"]  # refused before anything was changed


# ---------------------------------------------------------------------------------------------
# bench loop: a short real run (figures reported, never asserted as timing)


CONTRACT = ("rate_hz", "cycles", "overruns", "jitter_us", "compute_us", "telemetry_dropped", "realtime", "baseline")


RATE = 2000


@pytest.fixture(scope="module")
def bench_result(tmp_path_factory):
    """One short real run: sim.toml with no model file (so no identification is needed) and
    the PID controller (the engine and telemetry path do not depend on the controller).

    ``realtime = "off"``: the benchmark runs its loop in the calling process, here pytest's,
    which must never go SCHED_FIFO or be pinned (its timing is not asserted anyway; the
    figures with real-time setup are what ``stagehil bench loop`` reports, see bench/).
    """
    from stagehil.workflows.benchloop import run_bench_loop
    from stagehil.config import load_config

    from harness import SIM_CONFIG

    cfg = load_config(SIM_CONFIG, overrides={"model.path": str(tmp_path_factory.mktemp("bench") / "no-model-here.json"),
                                             "loop.realtime": "off"})
    before = _os_view()
    result = run_bench_loop(cfg, rate_hz=RATE, duration_s=1.0, subscribers=1, controller="pid")
    assert _os_view() == before  # the test process's scheduling, affinity, memory lock, collector
    return result


def test_bench_loop_returns_the_contract(bench_result):
    r = bench_result
    for key in CONTRACT + ("duration_s", "controller"):
        assert key in r, key
    assert r["rate_hz"] == RATE and r["duration_s"] == 1.0 and r["controller"] == "pid"
    # Cycles are counted, not timed: rate x duration of them, exactly, however busy the
    # machine (an overrun skips deadline slots, not cycles).
    for part in (r, r["baseline"]):
        assert part["cycles"] == RATE
        assert isinstance(part["overruns"], int) and 0 <= part["overruns"] <= part["cycles"]
        assert part["overruns_late_start"] + part["overruns_long_compute"] == part["overruns"]
        assert min(part["overruns_late_start"], part["overruns_long_compute"]) >= 0
        for fig in ("jitter_us", "compute_us"):
            s = part[fig]
            assert set(s) >= {"p50", "p99", "p999", "max"}
            assert 0 <= s["p50"] <= s["p99"] <= s["p999"] <= s["max"]
    assert isinstance(r["telemetry_dropped"], int) and r["telemetry_dropped"] >= 0
    tel = r["telemetry"]
    # The real loop does work, shown by what it wrote rather than by how long it took: one
    # telemetry row per cycle (the baseline's cycle writes none). The ring holds more rows
    # than the run writes, so the publisher cannot be lapped however late it runs: every row
    # is published.
    assert tel["rows_written"] == r["cycles"]
    assert tel["ring_capacity"] > r["cycles"]
    assert tel["ring_dropped"] == 0 and tel["published_rows"] == tel["rows_written"]
    (client,) = tel["clients"]
    assert client["malformed"] == 0 and client["received_rows"] <= tel["published_rows"]
    rt = r["realtime"]
    for key in ("scheduler", "priority", "cpu_affinity", "memory_locked", "gc_frozen", "refused"):
        assert key in rt
    assert rt["mode"] == "off" and rt["refused"] == [] and not rt["gc_frozen"]
    assert gc.isenabled()  # restored after the run
    print(f"bench loop {RATE} Hz x 1 s:", {k: r[k] for k in ("cycles", "overruns", "telemetry_dropped")},
          "jitter", r["jitter_us"], "baseline jitter", r["baseline"]["jitter_us"])


def test_bench_parser_and_summary(bench_result, capsys):
    from stagehil.workflows.benchloop import add_bench_parser

    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command", required=True)
    add_bench_parser(sub)
    args = p.parse_args(["bench", "loop", "--rate", "20000", "--duration", "30", "--subscribers", "2", "--json"])
    assert (args.rate, args.duration, args.subscribers, args.json, args.controller) == (20000.0, 30.0, 2, True, None)
    assert callable(args.func) and callable(args.show)
    args.show(bench_result)
    out = capsys.readouterr().out
    assert "baseline" in out and "jitter" in out


def test_bench_rejects_bad_arguments():
    from stagehil.workflows.benchloop import run_bench_loop
    from stagehil.config import Config

    with pytest.raises(ParameterError):
        run_bench_loop(Config(), rate_hz=0, duration_s=1)
    with pytest.raises(ParameterError):
        run_bench_loop(Config(), rate_hz=1000, duration_s=-1)
    with pytest.raises(ParameterError):
        run_bench_loop(Config(), rate_hz=1000, duration_s=1, subscribers=-1)
