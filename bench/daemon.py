"""The daemon under the requests that used to stall or kill it, measured on a real `stagehil run`.

    .venv/bin/python bench/daemon.py [--config config/sim.toml] [--out bench/results/daemon.json]
                                     [--only NAME ...]

Each scenario starts its own daemon (a subprocess, free loopback ports, the config's own
real-time settings: as root the loop process gets SCHED_FIFO on its CPU, the benchmark and
the service stay ordinary processes, kept off the loop's CPU) and talks to it as a client
would:

- ``identify``: status latency (p50, p99, max over every request, one every 20 ms) and the
  telemetry a subscriber receives (rows missing by ``k0``, batches missing by ``seq``) while
  an identification job collects, fits and reloads the model;
- ``cold_cache``: an empty ``NUMBA_CACHE_DIR``: time until the daemon answers, the latency
  of load, start, status and set_controller, the loop's overruns in each second of a 10 s
  run (second 1 against second 10) and its longest cycle in the first second; then the same
  on the warm cache, as the baseline of what a run's first seconds look like;
- ``refused_identify``: identify after an estop: the error code, and the shared-memory
  blocks and the job before and after;
- ``append``: 4 M samples appended in 100 k chunks while running, five times: the loop's
  overruns in the seconds the appends take, in as many seconds of the same runs without
  appends, and a bare spin loop's over as long (the machine's floor, measured just after,
  same real-time settings);
- ``second_daemon``: a second `stagehil run` on the same config: its exit code, time to
  exit and message; the first daemon's overruns per second and jitter before and after;
- ``kill_9``: SIGKILL to the main process: the time until none of its children is left;
- ``load``: paper-triangle running, first 10 s alone (the baseline), then 10 s with 8
  telemetry subscribers (each its own process, counting rows and gaps) and 50 clients
  polling ``status`` at 100 Hz each (5 processes of 10 clients): the loop's overruns per
  second and its jitter and compute percentiles in each window (from the daemon's own
  histograms: the difference of the cumulative counts is not kept, so the percentiles are
  those of the whole run at the end of each window), the status latency the pollers see
  and the requests they got answered, and the rows each subscriber lost.

Never asserted in tests; the numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq

from _out import emit
from stagehil.wire import commands, errors, telemetry
from stagehil.wire.client import Client
from stagehil.config import load_config

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Daemon:
    """`stagehil run` on a copy of the config with free ports (and the model path made absolute)."""

    def __init__(self, config: Path, workdir: Path, *, env: dict | None = None, seed: int | None = None):
        self.cmd_port, self.pub_port = free_port(), free_port()
        text = config.read_text()
        text = text.replace('bind = "tcp://127.0.0.1:5556"', f'bind = "tcp://127.0.0.1:{self.cmd_port}"')
        text = text.replace('pub = "tcp://127.0.0.1:5555"', f'pub = "tcp://127.0.0.1:{self.pub_port}"')
        text = text.replace('path = "../models/sim-kp.json"', f'path = "{(config.parent / "../models/sim-kp.json").resolve()}"')
        if seed is not None:
            text = text.replace("seed = 0\n", f"seed = {seed}\n", 1)
        self.config = workdir / f"bench-{self.cmd_port}.toml"
        self.config.write_text(text)
        self.env = env
        self.proc = None
        self.client = None

    def start(self) -> float:
        """Start it; returns the seconds until it answered status."""
        t0 = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "stagehil.cli", "run", "--config", str(self.config)],
                                     cwd=ROOT, env=self.env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        while True:
            probe = Client(f"tcp://127.0.0.1:{self.cmd_port}", timeout_s=0.5)
            try:
                probe.status()
                break
            except Exception:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"the daemon exited: {self.proc.stderr.read()}")
                time.sleep(0.1)
            finally:
                probe.close()
        self.client = Client(f"tcp://127.0.0.1:{self.cmd_port}", f"tcp://127.0.0.1:{self.pub_port}", timeout_s=10.0)
        return time.monotonic() - t0

    def timed(self, fn, *args, **kw) -> tuple[float, object]:
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        return (time.perf_counter() - t0) * 1e3, out

    def overruns(self) -> int:
        return self.client.status().loop.overruns

    def stop(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def percentiles_ms(values: list[float]) -> dict:
    v = np.asarray(values)
    return {"n": int(v.size), "p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "max": float(v.max())}


def subscriber(pub_port: int):
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.RCVHWM, 100_000)
    sub.setsockopt(zmq.SUBSCRIBE, telemetry.TOPIC_TEL)
    sub.connect(f"tcp://127.0.0.1:{pub_port}")
    return sub


def drain(sub, headers: list) -> None:
    while True:
        try:
            msg = sub.recv_multipart(flags=zmq.NOBLOCK)
        except zmq.Again:
            return
        if msg[0] == telemetry.TOPIC_TEL:
            headers.append(telemetry.decode_telemetry(msg).header)


def gaps(headers: list) -> dict:
    rows = sum(telemetry.gap_between(a, b) for a, b in zip(headers, headers[1:]))
    batches = sum(telemetry.batches_missed(a, b) for a, b in zip(headers, headers[1:]))
    return {"batches": len(headers), "rows_missing": int(rows), "batches_missing": int(batches)}


def scenario_identify(config: Path, work: Path) -> dict:
    d = Daemon(config, work)
    d.start()
    try:
        sub = subscriber(d.pub_port)
        time.sleep(0.5)
        headers: list = []
        latencies, states, by_phase = [], [], {}
        c = d.client
        c.request("identify", {"out": str(work / "bench-kp.json")})
        while True:
            ms, s = d.timed(c.status)
            latencies.append(ms)
            state = s.job_result.state
            by_phase.setdefault(state, []).append(ms)
            if not states or states[-1][0] != state:
                states.append((state, len(latencies)))
            drain(sub, headers)
            if state in ("done", "failed", "aborted"):
                break
            time.sleep(0.02)
        sub.close(0)
        return {"job": s.job_result.state, "model_loaded": s.job_result.model_loaded,
                "status_ms": percentiles_ms(latencies), "phases": [{"state": a, "from_request": b} for a, b in states],
                "status_ms_by_phase": {k: percentiles_ms(v) for k, v in by_phase.items()},
                "telemetry": gaps(headers)}
    finally:
        d.stop()


def _first_seconds(d: "Daemon", seconds: int = 10) -> dict:
    """Load paper-triangle, start, and read the overruns in each second of the run, and the
    longest cycle of the first second (a compile inside the loop would be 100s of ms)."""
    c = d.client
    out = {"ms": {}}
    out["ms"]["load_reference"], _ = d.timed(c.load_builtin, "paper-triangle", duration_s=seconds + 2.0)
    out["ms"]["start"], _ = d.timed(c.start)
    out["ms"]["status"], s = d.timed(c.status)
    marks, longest = [s.loop.overruns], []
    t_next = time.monotonic() + 1.0
    for _ in range(seconds):
        time.sleep(max(0.0, t_next - time.monotonic()))
        loop = c.status().loop
        marks.append(loop.overruns)
        longest.append(loop.compute_us.max)
        t_next += 1.0
    out["overruns_per_second"] = [b - a for a, b in zip(marks, marks[1:])]
    out["longest_cycle_us_by_second_1"] = longest[0]
    c.stop()
    while c.status().state != "idle":
        time.sleep(0.05)
    return out


def scenario_cold_cache(config: Path, work: Path) -> dict:
    """The same run twice: on an empty numba cache, then on the cache the first one filled
    (the baseline: what the first seconds of a run look like when nothing compiles)."""
    cache = Path(tempfile.mkdtemp(prefix="numba-cache-", dir=work))
    out = {}
    for name in ("cold", "warm"):
        d = Daemon(config, work, env={**os.environ, "NUMBA_CACHE_DIR": str(cache)})
        up_s = d.start()
        try:
            run = {"up_s": up_s, **_first_seconds(d)}
            for ctl in ("smc", "pid", "adaptive-kp", "adaptive-kp-inverse"):
                run["ms"][f"set_controller {ctl}"], _ = d.timed(d.client.set_controller, ctl)
            run["compiled_files"] = len(list(cache.rglob("*.nbi")))
            out[name] = run
        finally:
            d.stop()
    return out


def shm_blocks() -> list[str]:
    return sorted(os.listdir("/dev/shm")) if os.path.isdir("/dev/shm") else []


def scenario_refused_identify(config: Path, work: Path) -> dict:
    d = Daemon(config, work)
    d.start()
    try:
        c = d.client
        c.estop()
        before = shm_blocks()
        try:
            c.request("identify", {})
            code = None
        except errors.CommandError as exc:
            code = exc.code
        after = shm_blocks()
        s = c.status()
        return {"code": code, "shm_before": len(before), "shm_after": len(after), "new_blocks": sorted(set(after) - set(before)),
                "job": s.job, "job_result": s.job_result}
    finally:
        d.stop()


BARE_SPIN = """
import json, sys
from stagehil.config import load_config
from stagehil.runtime.loop import LoopEngine, TimingStats, realtime_restore, realtime_setup
cfg = load_config(sys.argv[1]); seconds = float(sys.argv[2])
rt = realtime_setup(cfg.loop.realtime, cfg.loop.cpu, cfg.loop.priority)
e = LoopEngine(lambda k: None, period_s=cfg.period_s, stats=TimingStats(cfg.period_s), overrun_fault_after=None)
e.run(int(seconds * cfg.loop.rate_hz))
realtime_restore()
print(json.dumps({"overruns": e.stats.overruns, "scheduler": rt["scheduler"], "jitter_us": e.stats.summary("jitter")}))
"""


def scenario_append(config: Path, work: Path, *, chunks: int = 40, chunk: int = 100_000, repeats: int = 5) -> dict:
    """``repeats`` times: load one chunk, start, append ``chunks`` more while running; the
    overruns of those windows, of as many quiet seconds of the same runs, and of a bare spin
    as long (all summed: one window is a fraction of a second, and the floor is noisy)."""
    d = Daemon(config, work)
    d.start()
    busy = quiet = 0
    window = 0.0
    ms = []
    try:
        c = d.client
        dt = c.status().loop.dt
        t = np.arange(chunk) * dt
        piece = 25.0 + 10.0 * np.sin(2 * np.pi * 1.0 * t)  # whole periods: chunks join smoothly
        for _ in range(repeats):
            c.load_setpoints(piece, dt)
            c.start()
            time.sleep(1.0)
            t0, o0 = time.monotonic(), d.overruns()
            for _ in range(chunks):
                took, _ = d.timed(c.load_setpoints, piece, dt, append=True)
                ms.append(took)
            t1, o1 = time.monotonic(), d.overruns()
            samples = c.status().reference.samples
            time.sleep(0.5)  # then a quiet window as long as the busy one
            o2a = d.overruns()
            time.sleep(t1 - t0)
            o2b = d.overruns()
            busy, quiet, window = busy + o1 - o0, quiet + o2b - o2a, window + t1 - t0
            c.stop()
            while c.status().state != "idle":
                time.sleep(0.05)
    finally:
        d.stop()
    bare = json.loads(subprocess.run([sys.executable, "-c", BARE_SPIN, str(d.config), str(window)], capture_output=True,
                                     text=True, check=True, cwd=ROOT).stdout)
    return {"repeats": repeats, "chunks": chunks, "chunk_samples": chunk, "samples_loaded": samples,
            "append_ms": percentiles_ms(ms), "window_s": window, "overruns_while_appending": busy,
            "overruns_same_runs_no_appends": quiet, "overruns_bare_spin_same_length": bare["overruns"],
            "bare_spin_scheduler": bare["scheduler"]}


def scenario_second_daemon(config: Path, work: Path) -> dict:
    d = Daemon(config, work)
    d.start()
    try:
        c = d.client
        c.load_builtin("paper-triangle", duration_s=60.0)
        c.start()
        time.sleep(1.0)

        def window(seconds: float) -> dict:
            a = c.status().loop
            time.sleep(seconds)
            b = c.status().loop
            return {"overruns_per_s": (b.overruns - a.overruns) / seconds, "jitter_p99_us_cumulative": b.jitter_us.p99}

        before = window(5.0)
        t0 = time.monotonic()
        second = subprocess.run([sys.executable, "-m", "stagehil.cli", "run", "--config", str(d.config)], cwd=ROOT,
                                capture_output=True, text=True, timeout=60)
        took = time.monotonic() - t0
        after = window(5.0)
        c.stop()
        return {"exit_code": second.returncode, "exit_s": took, "message": second.stderr.strip(),
                "first_before": before, "first_after": after}
    finally:
        d.stop()


def scenario_kill_9(config: Path, work: Path) -> dict:
    d = Daemon(config, work)
    d.start()
    main = d.proc.pid
    children = {}
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                stat = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
                if int(stat[1]) == main:
                    children[int(p)] = Path(f"/proc/{p}/cmdline").read_text().replace("\0", " ").strip()[:100]
            except (OSError, ValueError):
                pass
    d.proc.send_signal(signal.SIGKILL)
    d.proc.wait()
    t0 = time.monotonic()

    def alive(pid):
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False

    gone = {}
    while len(gone) < len(children) and time.monotonic() - t0 < 10:
        for pid in children:
            if pid not in gone and not alive(pid):
                gone[pid] = time.monotonic() - t0
        time.sleep(0.005)
    d.client.close()
    return {"children": list(children.values()), "gone_after_s": [gone.get(p) for p in children],
            "all_gone_s": max(gone.values()) if len(gone) == len(children) else None}


def _poller_main(cmd_port: int, clients: int, rate_hz: float, seconds: float, conn) -> None:
    """``clients`` REQ clients in one process, each sending ``status`` at ``rate_hz``; the
    latencies of the answered requests and the count of unanswered ones go back on ``conn``."""
    socks = []
    ctx = zmq.Context()
    for _ in range(clients):
        s = ctx.socket(zmq.REQ)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(f"tcp://127.0.0.1:{cmd_port}")
        socks.append([s, 0.0, None])  # socket, next send time, send time of the request in flight
    request = commands.encode_request("status")
    period = 1.0 / rate_hz
    lat, sent = [], 0
    end = time.monotonic() + seconds
    poller = zmq.Poller()
    for s, *_ in socks:
        poller.register(s, zmq.POLLIN)
    while time.monotonic() < end:
        now = time.monotonic()
        for entry in socks:
            if entry[2] is None and now >= entry[1]:
                entry[0].send_multipart(request)
                entry[2], entry[1] = now, max(entry[1] + period, now)
                sent += 1
        wait_ms = min(((e[1] - time.monotonic()) * 1e3 for e in socks if e[2] is None), default=10.0)
        for sock, _ in poller.poll(timeout=max(1, int(wait_ms))):  # sleeps until a reply or the next send
            sock.recv()
            for entry in socks:
                if entry[0] is sock:
                    lat.append((time.monotonic() - entry[2]) * 1e3)
                    entry[2] = None
    conn.send({"sent": sent, "answered": len(lat), "latency_ms": lat})
    ctx.destroy(0)


def _subscriber_main(pub_port: int, seconds: float, conn) -> None:
    sub = subscriber(pub_port)
    headers: list = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        drain(sub, headers)
        time.sleep(0.005)
    conn.send(gaps(headers))


def scenario_load(config: Path, work: Path, *, seconds: float = 10.0, subscribers: int = 8,
                  clients: int = 50, rate_hz: float = 100.0) -> dict:
    import multiprocessing as mp

    d = Daemon(config, work, seed=23)  # a stage of its own: another daemon on the default one does not block it
    d.start()
    try:
        c = d.client
        c.load_builtin("paper-triangle", duration_s=3 * seconds + 20)
        c.start()
        time.sleep(1.0)

        def window(fn) -> dict:
            a = c.status().loop
            extra = fn()
            b = c.status().loop
            return {"overruns_per_s": (b.overruns - a.overruns) / seconds, "jitter_us": b.jitter_us,
                    "compute_us": b.compute_us, **extra}

        alone = window(lambda: time.sleep(seconds) or {})
        ctx = mp.get_context("spawn")

        def loaded() -> dict:
            procs, pipes = [], []
            for i in range(subscribers):
                a, b = ctx.Pipe()
                procs.append(ctx.Process(target=_subscriber_main, args=(d.pub_port, seconds, b)))
                pipes.append(("sub", a))
            per = clients // 5
            for i in range(5):
                a, b = ctx.Pipe()
                procs.append(ctx.Process(target=_poller_main, args=(d.cmd_port, per, rate_hz, seconds, b)))
                pipes.append(("poll", a))
            for p in procs:
                p.start()
            got = [(kind, conn.recv()) for kind, conn in pipes]
            for p in procs:
                p.join(30)
            polls = [g for kind, g in got if kind == "poll"]
            lat = [x for g in polls for x in g["latency_ms"]]
            return {"subscribers": [g for kind, g in got if kind == "sub"],
                    "status_requests": {"sent": sum(g["sent"] for g in polls), "answered": sum(g["answered"] for g in polls),
                                        "asked_per_s": clients * rate_hz, "answered_per_s": len(lat) / seconds},
                    "status_ms": percentiles_ms(lat) if lat else None}

        under_load = window(loaded)
        after = window(lambda: time.sleep(seconds) or {})
        c.stop()
        return {"seconds": seconds, "alone": alone, "loaded": under_load, "after": after}
    finally:
        d.stop()


SCENARIOS = {
    "identify": scenario_identify,
    "cold_cache": scenario_cold_cache,
    "refused_identify": scenario_refused_identify,
    "append": scenario_append,
    "second_daemon": scenario_second_daemon,
    "kill_9": scenario_kill_9,
    "load": scenario_load,
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "sim.toml")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--only", nargs="*", choices=list(SCENARIOS))
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="stagehil-bench-daemon-"))
    cpu = load_config(args.config).loop.cpu
    if cpu is not None and len(os.sched_getaffinity(0)) > 1:  # a client keeps off the loop's CPU, as the service does
        os.sched_setaffinity(0, os.sched_getaffinity(0) - {cpu})
    results = {}
    for name in args.only or SCENARIOS:
        print(f"{name} ...", file=sys.stderr, flush=True)
        results[name] = SCENARIOS[name](args.config.resolve(), work)
    shown = args.config.resolve()
    shown = shown.relative_to(ROOT) if shown.is_relative_to(ROOT) else shown
    emit({"config": str(shown), "cpus": os.cpu_count(), "load_avg": os.getloadavg(), **results}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
