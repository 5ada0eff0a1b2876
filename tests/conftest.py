"""Shared fixtures: the repository's own files, a way to run the real command line, the
session's stage model (made in the background while the modules that do not need it run), and
a guard that no test changes the test process's own scheduling."""

from __future__ import annotations

import ctypes
import json
import os
import shlex
import signal
import subprocess
import sys
import time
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


# -- the session's stage model ----------------------------------------------------------------
# `stagehil identify` (about 20 s at L = 60) then `stagehil tune` (about 80 s) on config/sim.toml, of one
# CPU each, which most modules need and the rest do not. So they run in the background from the
# session's first test on (one shell, started then, runs the two commands in turn, their output
# into files: nothing in this process runs meanwhile), and the modules run in the order of what
# they need of it (pytest_collection_modifyitems): first those that need nothing of it, then
# those that need only the identified model, then the others. On two cores the commands and the
# first modules overlap. The fixtures wait for their step.

STAGES = {"kp_identified": 1, "kp_config": 2}  # the fixture, and the step it waits for


def stage_needed(item) -> int:
    """0: the test needs nothing of the stage model; 1: the identified model; 2: the tuned one."""
    return max((STAGES.get(name, 0) for name in getattr(item, "fixturenames", ())), default=0)


@pytest.hookimpl(trylast=True)  # after -k, -m and --deselect have taken their items out
def pytest_collection_modifyitems(session, config, items):
    """Whole modules, ordered by the stage the most demanding of their tests needs; within each
    stage the modules' order, and within a module the tests' order, unchanged."""
    needed: dict = {}
    for item in items:
        needed[item.path] = max(needed.get(item.path, 0), stage_needed(item))
    items.sort(key=lambda item: needed[item.path])  # stable


class StageModel:
    """The session's stage model, made by a background shell: identify into a directory of its
    own, then tune a copy of its files (the model and its Bode plot) in another.

    Each command's stdout (its one JSON object), stderr and exit code go to files of its step;
    ``identified()`` and ``tuned()`` wait for their step's exit code and return what the fixtures
    of the same names return, or fail in every test that needs a step that failed.
    """

    def __init__(self, base: Path, *, tune: bool = True):
        """``tune``: tune in the background too (else only when ``tuned()`` is first called)."""
        self.identified_dir, self.tuned_dir = base / "stagehil-kp-identified", base / "stagehil-kp-model"
        self.identified_dir.mkdir()
        self.tuned_dir.mkdir()
        self.tune = tune
        text = SIM_CONFIG.read_text()
        line = 'path = "../models/sim-kp.json"'
        assert text.count(line) == 1, f"{SIM_CONFIG} no longer has the line {line!r}; update conftest.StageModel"
        (self.tuned_dir / "sim.toml").write_text(text.replace(line, f'path = "{self.tuned_dir / "kp.json"}"'))
        script = self._step("identify", self.identified_dir, "--config", SIM_CONFIG, "--out", self.identified_dir / "kp.json")
        if tune:
            script += " && " + self._tune_script()
        self._proc = subprocess.Popen(["sh", "-c", script], cwd=ROOT, start_new_session=True)

    @staticmethod
    def _step(name: str, directory: Path, *args) -> str:
        """The shell command of one step: ``stagehil NAME ARGS --json``, its output into files."""
        cmd = shlex.join([sys.executable, "-m", "stagehil.cli", name, *map(str, args), "--json"])
        out = {kind: shlex.quote(str(directory / f"{name}.{kind}")) for kind in ("json", "log", "exit")}
        return f"{{ {cmd} > {out['json']} 2> {out['log']}; echo $? > {out['exit']}; [ \"$(cat {out['exit']})\" = 0 ]; }}"

    def _tune_script(self) -> str:
        copies = " && ".join(f"cp {shlex.quote(str(self.identified_dir / name))} {shlex.quote(str(self.tuned_dir / name))}"
                             for name in ("kp.json", "kp.bode.png"))
        return copies + " && " + self._step("tune", self.tuned_dir, "--config", self.tuned_dir / "sim.toml")

    def _wait(self, name: str, directory: Path, timeout_s: float = 1200.0) -> dict:
        exit_file, deadline = directory / f"{name}.exit", time.monotonic() + timeout_s  # a bound against a hang
        while not (exit_file.exists() and exit_file.read_text().strip()):
            if self._proc.poll() is not None and not exit_file.exists():
                raise RuntimeError(f"the stage model's background shell ended (exit {self._proc.returncode}) "
                                   f"before `stagehil {name}` did")
            assert time.monotonic() < deadline, f"`stagehil {name}` for the session's stage model: no end in {timeout_s:g} s"
            time.sleep(0.1)
        code = int(exit_file.read_text())
        log = (directory / f"{name}.log").read_text()
        assert code == 0, f"`stagehil {name}` for the session's stage model: exit {code}\n{log[-4000:]}"
        return json.loads((directory / f"{name}.json").read_text())  # exactly one JSON object

    def identified(self) -> tuple[dict, Path]:
        return self._wait("identify", self.identified_dir), self.identified_dir / "kp.json"

    def tuned(self) -> tuple[Path, Path]:
        self.identified()  # its failure, if it failed, rather than that tune never ran
        if not self.tune:  # not tuned in the background: now, then (once)
            self.tune = True
            self._proc = subprocess.Popen(["sh", "-c", self._tune_script()], cwd=ROOT, start_new_session=True)
        self._wait("tune", self.tuned_dir)
        return self.tuned_dir / "kp.json", self.tuned_dir / "sim.toml"

    def stop(self) -> None:
        """End the shell and its command if still running (a session that ended early)."""
        if self._proc.poll() is None:
            os.killpg(self._proc.pid, signal.SIGKILL)
        self._proc.wait()


@pytest.fixture(scope="session")
def _stage_model(request, tmp_path_factory):
    # tuned in the background if a test of the session needs it (tests/test_identify.py alone: not)
    needed = max((stage_needed(item) for item in request.session.items), default=2)
    model = StageModel(tmp_path_factory.getbasetemp(), tune=needed >= 2)
    yield model
    model.stop()


@pytest.fixture(scope="session", autouse=True)
def _stage_model_in_the_background(request):
    """Start making the stage model at the session's first test, if any test of it needs it."""
    if any(stage_needed(item) for item in request.session.items):
        request.getfixturevalue("_stage_model")


@pytest.fixture(scope="session")
def kp_identified(_stage_model):
    """The real `stagehil identify --config config/sim.toml --json`, once per session, into a
    directory of its own that nothing writes to afterwards (``kp_config`` tunes a copy).

    Returns ``(identify's JSON result, the model file it wrote)``.
    """
    return _stage_model.identified()


@pytest.fixture(scope="session")
def kp_config(_stage_model):
    """One stage model (the real `stagehil identify`, then `stagehil tune`) and a copy of sim.toml
    pointing at it, per session.

    Returns ``(model_path, config_path)``.
    """
    return _stage_model.tuned()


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
