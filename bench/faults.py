"""Faults survived, counted: the daemon on a simulated stage that misbehaves, fault after fault.

    .venv/bin/python bench/faults.py [--repeat 5] [--out bench/results/faults.json]

For each scenario (the fault options of the simulated stage, as tests/test_faults.py uses
them) one daemon (`stagehil run`, a real subprocess, realtime off) on config/sim.toml with
those options, and ``--repeat`` times: load paper-triangle, start, wait for the fault, check
that the rows after it (past the 10 ms ramp) hold the piezo at ``u_min_v`` and the DAQ
output at 0 V, that ``status`` answers, then ``reset_fault``. A subscriber counts every
telemetry row and every gap in ``seq``/``k0`` for the whole session. At the end SIGTERM, and
the exit code. Reported per scenario: faults latched and their causes, outputs safe after
each, status replies, rows received and lost, the exit code.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zmq

from _out import emit
from daemon import Daemon
from stagehil.wire import telemetry
from stagehil.wire.client import Client
from stagehil.wire.errors import CommandError

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = {
    "read errors": ({"fault_read_error_rate": 1e-3}, "error"),
    "write errors": ({"fault_write_error_rate": 1e-3}, "error"),
    "read timeouts": ({"fault_timeout_rate": 5e-4, "fault_timeout_s": 0.005}, "error"),
    "dropouts": ({"fault_dropout_rate": 1e-3}, "position_range"),
    "a stuck sensor": ({"fault_stuck_after_s": 6.0}, "following_error"),
    "slow calls (overruns)": ({"fault_slow_rate": 1.0, "fault_slow_us": 400.0, "fault_start_s": 6.0}, "overrun"),
}


def base_config(scratch: Path, name: str, options: dict, overruns: int) -> Path:
    """config/sim.toml with the fault options, realtime off and the overrun limit, as the
    base that ``daemon.Daemon`` puts on free ports (with the model path made absolute)."""
    text = (ROOT / "config" / "sim.toml").read_text()
    for old, new in (('realtime = "auto"', f'realtime = "off"\nmax_consecutive_overruns = {overruns}'),
                     ("seed = 0\n", "seed = 0\n" + "".join(f"{k} = {v!r}\n" for k, v in options.items()))):
        assert text.count(old) == 1, old
        text = text.replace(old, new, 1)
    text = text.replace('path = "../models/sim-kp.json"', f'path = "{(ROOT / "models" / "sim-kp.json").resolve()}"')
    path = scratch / f"{name.replace(' ', '-')}-base.toml"
    path.write_text(text)
    return path


class Counter(threading.Thread):
    """Every telemetry row of the session: count, gaps, and the newest rows."""

    def __init__(self, addr: str):
        super().__init__(daemon=True)
        self.addr, self.rows, self.missed, self.batches = addr, 0, 0, 0
        self.last = None
        self.stop = False

    def run(self):
        sub = zmq.Context.instance().socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, telemetry.TOPIC_TEL)
        sub.setsockopt(zmq.RCVTIMEO, 200)
        sub.setsockopt(zmq.RCVHWM, 100_000)
        sub.connect(self.addr)
        prev = None
        while not self.stop:
            try:
                frames = sub.recv_multipart()
            except zmq.Again:
                continue
            if frames[0] != telemetry.TOPIC_TEL:
                continue
            batch = telemetry.decode_telemetry(frames)
            if prev is not None:
                self.missed += telemetry.gap_between(prev, batch.header)
            prev = batch.header
            self.rows += len(batch)
            self.batches += 1
            self.last = batch.where(slice(None))  # a copy: the frame is not ours to keep
        sub.close(0)


def run_scenario(name: str, options: dict, cause: str, repeat: int, scratch: Path) -> dict:
    d = Daemon(base_config(scratch, name, options, 50 if cause == "overrun" else 1_000_000), scratch)
    d.start()
    c = Client(d.client.command_addr, f"tcp://127.0.0.1:{d.pub_port}", timeout_s=20.0)
    counter = Counter(c.telemetry_addr)
    counter.start()
    time.sleep(0.5)
    faults, safe_after, replies = [], 0, 0
    for _ in range(repeat):
        try:
            c.load_builtin("paper-triangle", duration_s=60.0)
            c.start()
        except CommandError:
            pass  # latched meanwhile, while idle: that fault is the one counted
        t0 = time.monotonic()
        status = c.status()
        while status.state != "fault" and time.monotonic() - t0 < 120:
            time.sleep(0.05)
            status = c.status()
        faults.append(status.fault_cause)
        time.sleep(0.3)  # past the ramp, a few batches
        rows = counter.last
        later = rows.where(~np.isnan(rows["u_v"]))
        if len(later) and np.all(later["u_v"] == status.limits.u_min_v) and np.all(later["ao_v"] == 0.0):
            safe_after += 1
        c.status()
        replies += 2
        c.reset_fault()
    d.proc.send_signal(signal.SIGTERM)
    code = d.proc.wait(30)
    counter.stop = True
    counter.join(5)
    c.close()
    d.stop()
    return {"scenario": name, "options": options, "expected_cause": cause, "tried": repeat,
            "faults": {k: faults.count(k) for k in sorted(set(map(str, faults)))},
            "outputs_safe_after": safe_after, "status_replies": replies, "rows_received": counter.rows,
            "rows_lost": counter.missed, "exit_code_after_sigterm": code}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    if not (ROOT / "models" / "sim-kp.json").exists():
        p.error("models/sim-kp.json: no stage model; run `stagehil identify` and `stagehil tune` on config/sim.toml first")
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    with tempfile.TemporaryDirectory() as scratch:
        results = [run_scenario(n, o, c, args.repeat, Path(scratch)) for n, (o, c) in SCENARIOS.items()]
    emit({"benchmark": "faults", "repeat": args.repeat, "scenarios": results}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
