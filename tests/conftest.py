"""Shared fixtures: the repository's own files, a way to run the real command line, and a
guard that no test changes the test process's own scheduling."""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# Hypothesis: no per-example deadline and no "input generation is slow" health check, both
# wall-clock bounds that a loaded machine can exceed. Tests' own @settings add to this.
settings.register_profile("stagehil", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("stagehil")

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "config" / "sim.toml"


def run_cli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """Run ``stagehil ARGS`` in a subprocess, as a user would."""
    return subprocess.run(
        [sys.executable, "-m", "stagehil.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def run_cli_at_once(*commands: tuple[str, ...], timeout: float = 300.0) -> list[subprocess.CompletedProcess]:
    """Run each ``stagehil ARGS`` of ``commands`` as :func:`run_cli` does, all of them started
    together (independent runs that need not wait for each other); their results, in order."""
    procs = [subprocess.Popen([sys.executable, "-m", "stagehil.cli", *args], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=ROOT) for args in commands]
    try:
        done = []
        for proc in procs:
            out, err = proc.communicate(timeout=timeout)  # one finished or blocked on its pipe waits its turn
            done.append(subprocess.CompletedProcess(proc.args, proc.returncode, out, err))
        return done
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()


def run_cli_json(*args: str) -> dict:
    proc = run_cli(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)  # exactly one JSON object, nothing else on stdout


@pytest.fixture
def config_file(tmp_path):
    """Write a config file next to a private model path; returns a function(text) -> Path."""

    def write(text: str, name: str = "stage.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


@pytest.fixture(scope="session")
def kp_identified(tmp_path_factory):
    """The real `stagehil identify --config config/sim.toml --json`, once per session, into a
    directory of its own that nothing writes to afterwards (``kp_config`` tunes a copy).

    Returns ``(identify's JSON result, the model file it wrote)``.
    """
    base = tmp_path_factory.getbasetemp() / "stagehil-kp-identified"
    model_path, result_path = base / "kp.json", base / "identify-result.json"
    if not result_path.exists():
        base.mkdir(exist_ok=True)
        result = run_cli_json("identify", "--config", str(SIM_CONFIG), "--out", str(model_path))
        result_path.write_text(json.dumps(result))
    return json.loads(result_path.read_text()), model_path


@pytest.fixture(scope="session")
def kp_config(kp_identified, tmp_path_factory):
    """One stage model (the real `stagehil identify`, then `stagehil tune`) and a copy of sim.toml
    pointing at it, per session.

    Returns ``(model_path, config_path)``.
    """
    _, identified = kp_identified
    base = tmp_path_factory.getbasetemp() / "stagehil-kp-model"
    model_path, config_path = base / "kp.json", base / "sim.toml"
    if not config_path.exists():
        base.mkdir(exist_ok=True)
        # identify's files as it wrote them (the model and its Bode plot), then tuned in place
        shutil.copyfile(identified, model_path)
        shutil.copyfile(identified.with_suffix(".bode.png"), model_path.with_suffix(".bode.png"))
        text = SIM_CONFIG.read_text()
        line = 'path = "../models/sim-kp.json"'
        assert text.count(line) == 1, f"{SIM_CONFIG} no longer has the line {line!r}; update this fixture"
        config_path.write_text(text.replace(line, f'path = "{model_path}"'))
        run_cli_json("tune", "--config", str(config_path))  # a stage as a user has it: identified, then tuned
    return model_path, config_path


def _scheduling() -> dict:
    """What a test must leave as it found it in the test process: scheduler, priority, CPU
    affinity and locked memory (Linux; empty where the OS has no such calls)."""
    view: dict = {}
    if hasattr(os, "sched_getscheduler"):
        view["policy"] = os.sched_getscheduler(0)
        view["priority"] = os.sched_getparam(0).sched_priority
        view["cpus"] = sorted(os.sched_getaffinity(0))
    try:
        with open("/proc/self/status") as f:
            view["locked_kb"] = next(int(line.split()[1]) for line in f if line.startswith("VmLck:"))
    except (OSError, StopIteration):
        pass
    return view


@pytest.fixture(scope="session")
def _scheduling_at_start() -> dict:
    return _scheduling()


@pytest.fixture(autouse=True)
def _the_test_process_keeps_its_scheduling(_scheduling_at_start):
    """Fail the test after which pytest itself is no longer scheduled as it started.

    A test process under SCHED_FIFO, pinned to one CPU or with its memory locked can starve,
    or be starved by, everything else on a small CI machine, so tests never do that to it:
    real-time setup is tested in a child interpreter (tests/test_loop.py) or with realtime
    "off". Whatever changed is put back, so that the rest of the session runs as it should.
    """
    yield
    now = _scheduling()
    if now == _scheduling_at_start:
        return
    start = _scheduling_at_start
    try:
        if "policy" in start:
            os.sched_setscheduler(0, start["policy"], os.sched_param(start["priority"]))
            os.sched_setaffinity(0, start["cpus"])
        if start.get("locked_kb") == 0 and now.get("locked_kb"):
            ctypes.CDLL(None).munlockall()
    except (OSError, AttributeError):
        pass
    pytest.fail(f"the test process's scheduling changed during this test: {now}, was {start}; "
                "run real-time setup in a subprocess, or with realtime = \"off\"")
