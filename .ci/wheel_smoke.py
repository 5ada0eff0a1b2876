"""The installed wheel, tried as a lab uses it: `make wheel-smoke` runs this with the Python of a
fresh virtual environment into which the wheel (built from the clean checkout) was installed
non-editable, with the `epics` extra, and from a directory outside the checkout, so that
nothing of the source tree can stand in for a file the wheel lacks.

It checks, in order: `stagehil --version`; a short `stagehil identify` of the simulated stage
of config/sim.toml; `stagehil config check` of that config; the daemon (`stagehil run`) on it,
answering `status`, loading and tracking paper-triangle; the IOC's command (`stagehil ioc
--help`, caproto from the extra). Each step prints one line; the first that fails ends it
with exit code 1 and what it saw.

    python wheel_smoke.py CHECKOUT WORKDIR
"""

from __future__ import annotations

import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

START_TIMEOUT_S = 300.0  # a fresh numba cache compiles every kernel before the daemon is ready
REPLY_TIMEOUT_S = 20.0


def fail(what: str, detail: str = "") -> None:
    print(f"wheel smoke: FAILED: {what}\n{detail[-4000:]}", flush=True)
    sys.exit(1)


def run_stagehil(*args: str, work: Path, timeout_s: float = 600.0) -> subprocess.CompletedProcess:
    """The installed console script, run in ``work`` (outside the checkout)."""
    exe = Path(sys.executable).with_name("stagehil")
    return subprocess.run([str(exe), *args], cwd=work, capture_output=True, text=True, timeout=timeout_s)


def ok(what: str) -> None:
    print(f"wheel smoke: ok: {what}", flush=True)


def main(checkout: Path, work: Path) -> None:
    import stagehil

    import sysconfig

    here = Path(stagehil.__file__).resolve()
    site = Path(sysconfig.get_paths()["purelib"]).resolve()
    if site not in here.parents:
        fail(f"stagehil was imported from {here}, not from the installed wheel in {site}")
    ok(f"stagehil {stagehil.__version__} imported from {here.parent}")

    proc = run_stagehil("--version", work=work)
    if proc.returncode != 0 or proc.stdout.strip() != f"stagehil {stagehil.__version__}":
        fail("stagehil --version", proc.stdout + proc.stderr)
    ok(proc.stdout.strip())

    config = work / "sim.toml"
    shutil.copy(checkout / "config" / "sim.toml", config)
    model = work / "kp.json"
    short = ["--set", "identify.levels=8", "--set", "identify.reversals=10", "--set", "identify.validation_s=0.5",
             "--set", "identify.dynamics_levels=1", "--set", "identify.dynamics_periods=2"]
    proc = run_stagehil("identify", "--config", str(config), *short, "--out", str(model), "--json", work=work)
    if proc.returncode != 0:
        fail("stagehil identify", proc.stderr)
    result = json.loads(proc.stdout)
    ok(f"identify: {result['kernels']} kernels, validation rms {result['validation']['rms_error_pct']:.3f} %")

    at = ["--set", f"model.path={json.dumps(str(model))}", "--set", 'command.bind="tcp://127.0.0.1:0"',
          "--set", 'telemetry.pub="tcp://127.0.0.1:0"', "--set", 'loop.realtime="off"']
    proc = run_stagehil("config", "check", str(config), *at, "--json", work=work)
    if proc.returncode != 0:
        fail("stagehil config check", proc.stderr)
    ok(f"config check: {json.loads(proc.stdout)['controller']}")

    run_daemon(config, at, work)

    proc = run_stagehil("ioc", "--help", work=work)
    if proc.returncode != 0 or "--prefix" not in proc.stdout:
        fail("stagehil ioc --help", proc.stdout + proc.stderr)
    import caproto  # noqa: F401  (the epics extra)

    ok("stagehil ioc --help, caproto importable")
    print("wheel smoke: passed", flush=True)


def run_daemon(config: Path, at: list[str], work: Path) -> None:
    """``stagehil run`` in a subprocess: its bound endpoints from its ready line, then status,
    a short paper-triangle and its tracking error, stop, and SIGTERM."""
    import numpy as np

    from stagehil.client import Client

    log = work / "daemon.log"
    exe = Path(sys.executable).with_name("stagehil")
    env = {**os.environ, "STAGEHIL_SIM_SCOPE": f"wheel-smoke-{os.getpid()}"}
    proc = subprocess.Popen([str(exe), "run", "--config", str(config), *at], cwd=work, stdout=subprocess.DEVNULL,
                            stderr=log.open("w"), env=env)
    try:
        ready = wait_ready(proc, log)
        with Client(ready["command"], ready["telemetry"], timeout_s=REPLY_TIMEOUT_S) as c:
            status = c.status()
            if status.state != "idle" or status.unknown_keys():
                fail(f"status: state {status.state}, unknown keys {status.unknown_keys()}")
            ok(f"daemon at {ready['command']}: status {status.state}, controller {status.controller.name}")
            c.load_builtin("paper-triangle", duration_s=2.0)
            k_start = c.start().k_start
            rows, missed = c.telemetry(seconds=120.0, until_k=k_start + 15_000)
            c.stop()
            tracked = rows.where((rows["k"] >= k_start + 5_000) & (rows["k"] < k_start + 15_000))
            rms_um = float(np.sqrt(np.mean(tracked["e_um"] ** 2))) if len(tracked) else math.nan
            if not (len(tracked) == 10_000 and missed == 0 and rms_um < 1.0):
                fail(f"paper-triangle: {len(tracked)} rows, {missed} missed, rms {rms_um} um", log.read_text())
            ok(f"paper-triangle tracked: rms {rms_um * 1e3:.1f} nm over {len(tracked)} rows")
            deadline = time.monotonic() + 60.0
            while c.status().state != "idle":
                if time.monotonic() > deadline:
                    fail("the daemon did not come back to idle after stop", log.read_text())
                time.sleep(0.05)
        proc.terminate()
        if proc.wait(timeout=30) != 0:
            fail(f"the daemon exited {proc.returncode} on SIGTERM", log.read_text())
        ok("daemon stopped on SIGTERM, exit 0")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def wait_ready(proc: subprocess.Popen, log: Path) -> dict:
    """The daemon's ``daemon.ready`` log line (JSON on stderr): the endpoints it bound."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline:
        for line in log.read_text().splitlines():
            if '"daemon.ready"' in line:
                return json.loads(line)
        if proc.poll() is not None:
            fail(f"the daemon exited {proc.returncode} before it was ready", log.read_text())
        time.sleep(0.2)
    fail(f"the daemon was not ready within {START_TIMEOUT_S:g} s", log.read_text())


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
