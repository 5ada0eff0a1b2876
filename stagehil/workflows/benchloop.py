"""`stagehil bench loop`: the real-time loop with telemetry streaming, and its timing statistics.

What it does, in one command:

1. **Baseline** (the machine's floor): a bare spin loop, the same :class:`~stagehil.runtime.loop.LoopEngine`
   and clock with a cycle that does nothing, for the same duration, under the same real-time
   setup. Its jitter and overruns are what this machine gives an empty loop.
2. **The real loop**: the daemon's :class:`~stagehil.runtime.cycle.Cycle`, built exactly as
   ``stagehil simulate`` builds it (simulated driver, controller context, safety limits,
   ``paper-triangle`` with ramp-in, held after its end), paced by the engine in real time, one
   telemetry row per cycle into a shared-memory :class:`~stagehil.runtime.loop.TelemetryRing`.

Telemetry (``subscribers > 0``): a publisher in *another process* (multiprocessing, spawn) attaches
to the ring and publishes batches at ``[telemetry] batch_hz`` on a ZeroMQ PUB socket on a free
port of 127.0.0.1, framed by the daemon's own :func:`stagehil.wire.telemetry.encode_telemetry` and sent
without a copy as the daemon sends them. ``subscribers`` SUB client processes decode each batch
with :func:`~stagehil.wire.telemetry.decode_telemetry` (a batch it refuses counts as ``malformed``)
and count the rows they receive and the gaps in ``seq`` and ``k0``
(:func:`~stagehil.wire.telemetry.batches_missed`, :func:`~stagehil.wire.telemetry.gap_between`).
``telemetry_dropped`` = rows the publisher could not read before the loop overwrote them + rows
published that a subscriber never received. Two control topics of the benchmark's own,
:data:`TOPIC_HELLO` and :data:`TOPIC_END`, share the ``tel`` subscription (a prefix match);
the daemon sends neither, and this publisher does not send the daemon's ``tel.json``.
The loop's process does no socket or serialisation work and runs no other thread (the GIL);
the helpers are started before the real-time setup, so they stay ordinary processes, and are
moved off the loop's CPU when the loop is pinned to one.

Nothing here asserts timing; the figures are reported (``--json``: one object on stdout).
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from stagehil.config import DEFAULT_CONFIG, add_override_option, config_of
from stagehil.errors import ParameterError, StagehilError
from stagehil.runtime.loop import (
    DEFAULT_OVERRUN_FAULT_AFTER,
    LoopEngine,
    LoopOverrunFault,
    MonotonicClock,
    TelemetryRing,
    TimingStats,
    realtime_restore,
    realtime_setup,
)
from stagehil.wire import errors, telemetry
from stagehil.wire.telemetry import TelemetryHeader

REFERENCE = "paper-triangle"
WARMUP_CYCLES = 2000  # unpaced cycles holding the start position: JIT code loaded, caches warm
HELPER_TIMEOUT_S = 30.0  # spawn + imports of a helper process, and the subscribers' handshake

TOPIC_HELLO = b"tel.hello"
"""The benchmark's own: ``[TOPIC_HELLO, b"{}"]``, sent until the parent says go, so that a
subscriber can confirm its subscription is live before any row is published."""

TOPIC_END = b"tel.end"
"""The benchmark's own: ``[TOPIC_END, {"seq", "rows"}]`` (JSON), after the last batch."""


class BenchError(StagehilError, RuntimeError):
    """A helper process of the benchmark (publisher, subscriber) failed or did not answer."""


# ---------------------------------------------------------------------------------------------
# Helper processes (spawned: they import this module, which keeps its imports light)


def _parent_gone(parent_pid: int) -> bool:
    return os.getppid() != parent_pid


def _publisher_main(conn, ring_name: str, fields: list[str], dt_s: float, batch_hz: float, json_decimate: int,
                    parent_pid: int) -> None:
    try:
        _publish(conn, ring_name, fields, dt_s, batch_hz, json_decimate, parent_pid)
    except (EOFError, BrokenPipeError, ConnectionResetError):  # the parent went away: just end
        pass


def _subscriber_main(conn, endpoint: str, parent_pid: int) -> None:
    try:
        _subscribe(conn, endpoint, parent_pid)
    except (EOFError, BrokenPipeError, ConnectionResetError):
        pass


def _publish(conn, ring_name: str, fields: list[str], dt_s: float, batch_hz: float, json_decimate: int,
             parent_pid: int) -> None:
    """Drain the ring at ``batch_hz`` and publish each batch on a PUB socket (a helper process).

    Each batch is ``telemetry.encode_batch``'s messages (the ``tel`` batch and its decimated
    ``tel.json`` rows), sent with ``copy=False``: the daemon's publisher path. Protocol with the parent over ``conn``: sends ``{"endpoint": ...}`` once
    bound; publishes :data:`TOPIC_HELLO` until the parent says ``"go"``; after the ring's
    writer finishes and every row is out, publishes :data:`TOPIC_END` and sends its counts to
    the parent.
    """
    import zmq

    ring = TelemetryRing.attach(ring_name)
    zctx = zmq.Context()
    pub = zctx.socket(zmq.PUB)
    pub.setsockopt(zmq.SNDHWM, 100_000)
    pub.setsockopt(zmq.LINGER, 5000)
    try:
        pub.bind("tcp://127.0.0.1:*")
        conn.send({"endpoint": pub.getsockopt_string(zmq.LAST_ENDPOINT)})
        while not conn.poll(0.02):
            pub.send_multipart([TOPIC_HELLO, b"{}"])
            if _parent_gone(parent_pid):
                return
        if conn.recv() != "go":
            return
        period = 1.0 / batch_hz
        count = seq = rows_out = ring_dropped = 0
        max_batch = 0
        fields = list(fields)
        t_next = time.monotonic()
        while True:
            done = ring.finished  # read before the rows: after it, nothing more is coming
            got = ring.read_since(count)
            ring_dropped += got.dropped
            n = len(got.rows)
            if n:
                for msg in telemetry.encode_batch(seq, got.start, dt_s, fields, got.rows, json_decimate=json_decimate):
                    pub.send_multipart(msg, copy=False)
                seq += 1
                rows_out += n
                max_batch = max(max_batch, n)
            count = got.start + n
            if done and count >= ring.rows_written:
                break
            if _parent_gone(parent_pid):
                return
            t_next += period
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                t_next = time.monotonic()
        pub.send_multipart([TOPIC_END, json.dumps({"seq": seq, "rows": rows_out}).encode()])
        conn.send({"published_rows": rows_out, "batches": seq, "ring_dropped": ring_dropped,
                   "max_batch_rows": max_batch, "rows_written": ring.rows_written})
        conn.poll(HELPER_TIMEOUT_S)  # keep the socket up until the parent has the subscribers' counts
    finally:
        pub.close()
        zctx.term()
        ring.close()


def _count_batch(counts: dict, prev: TelemetryHeader | None, frames) -> TelemetryHeader | None:
    """Count one ``tel`` message into a subscriber's ``counts``; returns the header the next
    batch is compared with (``prev`` again when this one is refused)."""
    try:
        batch = telemetry.decode_telemetry(frames)
    except errors.ProtocolError:
        counts["malformed"] += 1
        return prev
    header = batch.header
    try:
        if prev is None:  # the subscription was live before the first row: k0 should be 0
            counts["missing_rows"] += header.k0
        else:
            counts["seq_gaps"] += telemetry.batches_missed(prev, header)
            counts["missing_rows"] += telemetry.gap_between(prev, header)
    except errors.ProtocolError:  # seq or k0 went back: count it, start over from this batch
        counts["malformed"] += 1
    counts["received_rows"] += len(batch)
    counts["batches"] += 1
    return header


def _subscribe(conn, endpoint: str, parent_pid: int) -> None:
    """A SUB client (a helper process): decode each batch as a daemon client does, count rows
    and gaps by ``seq`` and ``k0``.

    ``seq_gaps`` are batches missed (``telemetry.batches_missed``), ``missing_rows`` the rows
    before the first batch received plus those between batches (``telemetry.gap_between``), and
    ``malformed`` the batches ``telemetry.decode_telemetry`` refuses or whose ``seq``/``k0`` went
    back (counting starts over from such a batch). Tells the parent ``"ready"`` on its first
    :data:`TOPIC_HELLO` (its subscription is live), and sends its counts on :data:`TOPIC_END`
    or when the parent says ``"finish"``.
    """
    import zmq

    zctx = zmq.Context()
    sub = zctx.socket(zmq.SUB)
    sub.setsockopt(zmq.RCVHWM, 100_000)
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(endpoint)
    sub.setsockopt(zmq.SUBSCRIBE, telemetry.TOPIC_TEL)  # also delivers TOPIC_HELLO and TOPIC_END
    counts = {"received_rows": 0, "batches": 0, "seq_gaps": 0, "missing_rows": 0, "malformed": 0, "end_seen": False}
    try:
        ready = False
        prev = None  # the header of the last batch received
        while True:
            if sub.poll(100):
                frames = sub.recv_multipart()
                topic = frames[0]
                if topic == telemetry.TOPIC_TEL:
                    prev = _count_batch(counts, prev, frames)
                elif topic == TOPIC_HELLO:
                    if not ready:
                        conn.send("ready")
                        ready = True
                elif topic == TOPIC_END:
                    end = json.loads(frames[1])
                    counts["end_seen"] = True
                    counts["published_rows"] = end["rows"]
                    break
            if conn.poll(0) and conn.recv() == "finish":
                break
            if _parent_gone(parent_pid):
                return
        conn.send(counts)
    finally:
        sub.close()
        zctx.term()


class _Helpers:
    """The publisher and subscriber processes of one benchmark run, and their pipes."""

    def __init__(self):
        import multiprocessing as mp

        self._mp = mp.get_context("spawn")
        self.procs: list = []
        self.pub_conn = None
        self.sub_conns: list = []
        self.endpoint = None

    def start(self, ring: TelemetryRing, fields, dt_s: float, batch_hz: float, json_decimate: int, subscribers: int) -> None:
        """Spawn the publisher, then the subscribers; return once every subscription is live."""
        me = os.getpid()
        parent, child = self._mp.Pipe()
        p = self._mp.Process(target=_publisher_main, name="stagehil-bench-publisher",
                             args=(child, ring.name, list(fields), dt_s, batch_hz, json_decimate, me), daemon=True)
        p.start()
        child.close()
        self.procs.append(p)
        self.pub_conn = parent
        endpoint = self._expect(parent, "publisher endpoint")["endpoint"]
        self.endpoint = endpoint
        for i in range(subscribers):
            parent, child = self._mp.Pipe()
            s = self._mp.Process(target=_subscriber_main, name=f"stagehil-bench-subscriber-{i}",
                                 args=(child, endpoint, me), daemon=True)
            s.start()
            child.close()
            self.procs.append(s)
            self.sub_conns.append(parent)
        for conn in self.sub_conns:
            if self._expect(conn, "subscriber handshake") != "ready":
                raise BenchError("a subscriber answered its handshake with something else than 'ready'")
        self.pub_conn.send("go")

    def _expect(self, conn, what: str, timeout: float = HELPER_TIMEOUT_S):
        if not conn.poll(timeout):
            dead = [p.name for p in self.procs if not p.is_alive()]
            raise BenchError(f"no {what} within {timeout:g} s" + (f" ({', '.join(dead)} exited)" if dead else ""))
        try:
            return conn.recv()
        except EOFError:
            raise BenchError(f"{what}: the helper process exited without answering") from None

    def pin(self, cpus: set[int]) -> None:
        """Move every helper onto ``cpus`` (not the loop's)."""
        for p in self.procs:
            try:
                os.sched_setaffinity(p.pid, cpus)
            except OSError:
                pass

    def collect(self) -> dict:
        """After ``ring.finish()``: the publisher's counts, then each subscriber's."""
        pub = self._expect(self.pub_conn, "publisher result")
        subs = []
        for conn in self.sub_conns:
            if conn.poll(5.0):
                subs.append(conn.recv())
            else:  # never saw tel.end: ask for what it has
                conn.send("finish")
                subs.append(self._expect(conn, "subscriber result"))
        self.pub_conn.send("exit")
        return {"publisher": pub, "subscribers": subs}

    def close(self) -> None:
        """Close the pipes (a helper still waiting on one ends), join, terminate stragglers."""
        for conn in [self.pub_conn, *self.sub_conns]:
            if conn is not None:
                conn.close()
        self.pub_conn, self.sub_conns = None, []
        for p in self.procs:
            p.join(timeout=5.0)
        for p in self.procs:
            if p.is_alive():
                p.terminate()
                p.join(timeout=2.0)


# ---------------------------------------------------------------------------------------------
# The benchmark


def _ring_capacity(rate_hz: float) -> int:
    """A power of two holding at least 2 s of rows (the publisher drains it every 10 ms)."""
    return 1 << max(10, math.ceil(math.log2(2.0 * rate_hz)))


def _bare_cycle(k: int) -> None:
    """The baseline's cycle: no work at all."""


def run_bench_loop(
    cfg,
    *,
    rate_hz: float | None = None,
    duration_s: float = 10.0,
    subscribers: int = 1,
    controller: str | None = None,
    overrun_fault_after: int | None | str = "config",
) -> dict[str, Any]:
    """Time the bare spin loop, then the real loop with telemetry streaming; return the figures.

    Parameters
    ----------
    cfg : stagehil.config.Config
        The configuration (``[loop] realtime, cpu, priority`` apply; ``[driver]`` must be a
        simulated stage).
    rate_hz : float, optional
        Loop rate, Hz (default ``[loop] rate_hz``).
    duration_s : float
        Length of each of the two runs, s: ``round(duration_s * rate_hz)`` cycles.
    subscribers : int
        SUB clients (0: no publisher at all, and nothing can be dropped).
    controller : str, optional
        Controller name (default ``[controller] name``, with its ``params``).
    overrun_fault_after : int, None or "config"
        Consecutive overruns the real loop tolerates, as the daemon would (default: the
        config's ``[loop] max_consecutive_overruns``, else
        :data:`~stagehil.runtime.loop.DEFAULT_OVERRUN_FAULT_AFTER`); one more is a
        :class:`~stagehil.runtime.loop.LoopOverrunFault`. The benchmark records it (``overrun_faults``,
        the first one's message under ``fault``) and carries on with the next cycle on a new
        deadline grid, so that the figures cover the whole duration; the daemon would stop.

    Returns
    -------
    dict
        The `bench loop --json` contract: ``rate_hz``, ``duration_s``, ``controller``,
        ``cycles``, ``overruns``, ``jitter_us`` and ``compute_us`` (``p50``, ``p99``, ``p999``,
        ``max``; jitter is ``|start - deadline|``, compute the cycle's own time),
        ``telemetry_dropped``, ``realtime`` (what the process actually got), ``baseline`` (the
        same timing figures of the bare spin loop), plus ``max_consecutive_overruns``,
        ``overruns_late_start`` and ``overruns_long_compute`` (what made the overruns, see
        :meth:`~stagehil.runtime.loop.TimingStats.report`; the baseline has them too),
        ``missed_deadlines``, ``telemetry`` (the breakdown), ``overrun_fault_after``,
        ``overrun_faults`` and ``fault``.

    Spawns helper processes (multiprocessing, spawn): a script that calls this must guard its
    top level with ``if __name__ == "__main__":`` (``python -c`` and the CLI need nothing).
    """
    from stagehil.errors import ConfigError
    from stagehil.numerics.reference import parse_reference
    from stagehil.runtime.rig import Rig

    rate = float(cfg.loop.rate_hz if rate_hz is None else rate_hz)
    if not (math.isfinite(rate) and 0 < rate <= 100_000):
        raise ParameterError(f"rate must be > 0 and <= 100000 Hz, got {rate_hz!r}")
    if not (isinstance(duration_s, (int, float)) and math.isfinite(duration_s) and 0 < duration_s <= 3600):
        raise ParameterError(f"duration must be > 0 and <= 3600 s, got {duration_s!r}")
    if isinstance(subscribers, bool) or not isinstance(subscribers, int) or not 0 <= subscribers <= 64:
        raise ParameterError(f"subscribers must be an integer 0..64, got {subscribers!r}")
    if overrun_fault_after == "config":
        overrun_fault_after = getattr(cfg.loop, "max_consecutive_overruns", DEFAULT_OVERRUN_FAULT_AFTER)
    n = int(round(duration_s * rate))
    if n < 2:
        raise ParameterError(f"duration {duration_s} s at {rate:g} Hz is fewer than 2 cycles")
    cfg = cfg.model_copy(update={"loop": cfg.loop.model_copy(update={"rate_hz": rate})})
    dt = cfg.period_s
    name = controller or cfg.controller.name

    # Everything validated and built before anything runs (as `simulate` does), by the rig
    # builder the daemon's loop uses.
    ref = parse_reference(REFERENCE, dt_s=dt, duration_s=duration_s)
    rig = Rig.build(cfg, name)
    if not rig.caps.simulated:
        raise ConfigError(
            f"bench loop runs the simulated stage; [driver] name = {cfg.driver.name!r} is real hardware"
        )
    driver, cycle = rig.driver, rig.cycle
    fields = cycle.fields

    ring = TelemetryRing.create(capacity=_ring_capacity(rate), n_fields=len(fields))
    helpers = None
    rt_on = False
    fault = None
    faults = 0
    try:
        rig.open()
        yd = rig.ramp_in(ref, n)
        # Warm-up, unpaced: hold the start position (yd'(0) = y0) so compiled kernels are
        # loaded and caches warm before the first timed cycle.
        hold = np.full(3, yd[0])
        scratch = np.zeros(len(fields))
        for k in range(WARMUP_CYCLES):
            cycle.step(k, hold, scratch)

        if subscribers > 0:  # before the real-time setup: the helpers stay ordinary processes
            helpers = _Helpers()
            json_decimate = max(1, int(round(rate / cfg.telemetry.json_hz)))  # as the daemon decimates
            helpers.start(ring, fields, dt, cfg.telemetry.batch_hz, json_decimate, subscribers)

        rt = realtime_setup(cfg.loop.realtime, cfg.loop.cpu, cfg.loop.priority)
        rt_on = True
        loop_cpus = set(rt["cpu_affinity"])
        others = set(range(os.cpu_count() or 1)) - loop_cpus
        if helpers is not None and others:
            helpers.pin(others)
            rt["helper_cpus"] = sorted(others)

        clock = MonotonicClock()
        # 1. the machine's floor: the same engine and clock, no work
        base = LoopEngine(_bare_cycle, period_s=dt, clock=clock, stats=TimingStats(dt), overrun_fault_after=None)
        base.run(n)
        baseline = {**base.stats.report(), "missed_deadlines": base.missed_deadlines}

        # 2. the real loop
        step, row, commit = cycle.step, ring.row, ring.commit

        def real_cycle(k: int) -> None:
            step(k, yd[k : k + 3], row(k))
            commit(k)

        engine = LoopEngine(real_cycle, period_s=dt, clock=clock, stats=TimingStats(dt),
                            overrun_fault_after=overrun_fault_after)
        done = missed = 0
        while done < n:  # a fault is recorded and the run carries on, so the figures cover it all
            try:
                engine.run(n - done, first_k=done)
            except LoopOverrunFault as exc:
                faults += 1
                fault = fault or str(exc)
            done += engine.cycles
            missed += engine.missed_deadlines
        ring.finish()
        driver.safe_state()
        realtime_restore()
        rt_on = False
        # A register-level driver also reports its accesses per cycle and the time of one A/D
        # read + D/A write, measured now, outside the paced loop, with the outputs at 0 V.
        io_report = getattr(driver, "io_report", None)
        driver_io = io_report() if callable(io_report) else None
        tel = helpers.collect() if helpers is not None else None
    finally:
        if rt_on:
            realtime_restore()
        try:
            rig.close()
        finally:
            ring.finish()
            if helpers is not None:
                helpers.close()
            ring.close()
            ring.unlink()

    real = engine.stats.report()
    written = done
    if tel is not None:
        pub = tel["publisher"]
        per_sub = []
        for s in tel["subscribers"]:
            lost = max(0, pub["published_rows"] - s["received_rows"])
            per_sub.append({**s, "lost_rows": lost})
        dropped = pub["ring_dropped"] + sum(s["lost_rows"] for s in per_sub)
        telemetry = {"subscribers": subscribers, "endpoint": helpers.endpoint, "rows_written": written,
                     "ring_capacity": ring.capacity, "batch_hz": cfg.telemetry.batch_hz, **pub, "clients": per_sub}
    else:
        dropped = 0
        telemetry = {"subscribers": 0, "rows_written": written, "ring_capacity": ring.capacity,
                     "note": "no publisher (subscribers = 0): rows stayed in the ring"}
    return {
        "rate_hz": rate,
        "duration_s": float(duration_s),
        "controller": name,
        "reference": REFERENCE,
        "cycles": real["cycles"],
        "overruns": real["overruns"],
        "overruns_late_start": real["overruns_late_start"],
        "overruns_long_compute": real["overruns_long_compute"],
        "max_consecutive_overruns": real["max_consecutive_overruns"],
        "missed_deadlines": missed,
        "jitter_us": real["jitter_us"],
        "compute_us": real["compute_us"],
        "telemetry_dropped": int(dropped),
        "telemetry": telemetry,
        "realtime": rt,
        "baseline": baseline,
        "overrun_fault_after": overrun_fault_after,
        "overrun_faults": faults,
        "fault": fault,
        "driver_io": driver_io,
    }


# ---------------------------------------------------------------------------------------------
# Command line (the lead registers this in stagehil.cli)


def _cmd_bench_loop(args) -> dict:
    cfg = config_of(args)
    return run_bench_loop(cfg, rate_hz=args.rate, duration_s=args.duration, subscribers=args.subscribers,
                          controller=args.controller)


def _fmt(t: dict) -> str:
    return f"p50 {t['p50']:7.2f}  p99 {t['p99']:7.2f}  p99.9 {t['p999']:7.2f}  max {t['max']:8.2f} us"


def _print_bench_loop(r: dict) -> None:
    """A human summary of :func:`run_bench_loop`'s result."""
    rt = r["realtime"]
    b = r["baseline"]
    print(f"bench loop: {r['controller']} on {r['reference']} at {r['rate_hz']:g} Hz for {r['duration_s']:g} s")
    print(f"  realtime: {rt['scheduler']} priority {rt['priority']}, CPUs {rt['cpu_affinity']}, "
          f"memory {'locked' if rt['memory_locked'] else 'not locked'}, gc {'frozen' if rt['gc_frozen'] else 'on'}, "
          f"{rt['threads']} thread(s)" + (f"; refused: {'; '.join(rt['refused'])}" if rt["refused"] else ""))
    print(f"  loop     {r['cycles']:>9} cycles, {r['overruns']} overruns ({r['overruns_late_start']} started late, "
          f"{r['overruns_long_compute']} ran long; max run {r['max_consecutive_overruns']}), "
          f"{r['missed_deadlines']} missed deadlines")
    print(f"    jitter   {_fmt(r['jitter_us'])}")
    print(f"    compute  {_fmt(r['compute_us'])}")
    print(f"  baseline {b['cycles']:>9} cycles, {b['overruns']} overruns ({b['overruns_late_start']} started late; "
          "bare spin loop, the machine's floor)")
    print(f"    jitter   {_fmt(b['jitter_us'])}")
    for w in rt.get("warnings", []):
        print(f"  warning: {w}")
    t = r["telemetry"]
    print(f"  telemetry: {r['telemetry_dropped']} rows dropped, {t['subscribers']} subscriber(s)"
          + (f", {t['batches']} batches on {t['endpoint']}" if t.get("batches") is not None else ""))
    io = r.get("driver_io")
    if io:
        ex = io["exchange_us"]
        print(f"  driver ({io['backend']}): {io['accesses_per_cycle']} register accesses a cycle "
              f"({io['status_polls_per_cycle']} of them status polls); one A/D read + D/A write "
              f"p50 {ex['p50']:.1f} us, p99 {ex['p99']:.1f} us over {ex['n']}")
    if r["fault"]:
        print(f"  {r['overrun_faults']} overrun fault(s) (more than {r['overrun_fault_after']} consecutive overruns; "
              f"the daemon would have stopped), the first: {r['fault']}")


def add_bench_parser(sub):
    """Register ``bench`` and its ``loop`` sub-command on the CLI's subparsers; returns the
    ``bench`` sub-subparsers so that other benchmarks can be added beside ``loop``."""
    bench = sub.add_parser("bench", help="benchmarks (JSON out with --json; never asserted in tests)")
    bench_sub = bench.add_subparsers(dest="bench_command", required=True)
    lp = bench_sub.add_parser("loop", help="the real-time loop with telemetry streaming, and its timing statistics")
    lp.add_argument("--config", type=Path, default=DEFAULT_CONFIG, metavar="PATH",
                    help=f"the config file (TOML, docs/config.md; default {DEFAULT_CONFIG})")
    add_override_option(lp)
    lp.add_argument("--rate", type=float, help="loop rate, Hz (default: [loop] rate_hz)")
    lp.add_argument("--duration", type=float, default=10.0, help="seconds, for the baseline and for the loop (default 10)")
    lp.add_argument("--subscribers", type=int, default=1, help="telemetry SUB clients (default 1; 0: no publisher)")
    lp.add_argument("--controller", help="controller name (default: [controller] name)")
    lp.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    lp.set_defaults(func=_cmd_bench_loop, show=_print_bench_loop)
    return bench_sub
