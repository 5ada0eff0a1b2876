"""Shared fixtures: a private config file, the daemons a test spawns, the session's stage model
(made in the background while the modules that do not need it run) and the small committed one,
the tiers tests are marked into, and a guard that no test changes the test process's own
scheduling. What tests import (the command line, the daemon harness) is in tests/harness.py.

Tiers. A test is marked by what it needs, derived from its fixtures wherever possible, so that a
new test lands in the right tier without anyone remembering to mark it:

- ``model``: it uses ``kp_identified`` or ``kp_config``, the stage model this session identifies
  and tunes (about 100 s in the background);
- ``daemon``: it uses ``spawn_daemon`` (every daemon a test starts goes through it, directly or
  through a fixture of its module);
- ``slow``: it runs some other long subprocess (an identification, a benchmark); marked by hand
  (``pytestmark`` or ``@pytest.mark.slow``).

``make check`` runs the others (``-m "not model and not daemon and not slow"``): the numeric
core, the wire, the in-process daemon on the committed small model (``tiny_model``), the
clients against scripted sockets. ``make test`` runs everything.
"""

from __future__ import annotations

import ctypes
import fcntl
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from harness import FIXTURES, ROOT, SIM_CONFIG, private_config, start_daemon, stop_daemon
from stagehil.config import load_config
from stagehil.daemon.startup import SIM_SCOPE_ENV

# Hypothesis: no per-example deadline and no "input generation is slow" health check, both
# wall-clock bounds that a loaded machine can exceed. Tests' own @settings add to this.
settings.register_profile("stagehil", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("stagehil")


def pytest_configure(config):
    # The simulated stages of this session (and of the daemons it starts: they inherit the
    # environment) are claimed in a scope of its own: a daemon the user runs on config/sim.toml
    # (`make run`) holds the machine-wide claim on that stage, and the suite's daemons on it
    # must not be refused for that, nor refuse it. Real hardware ignores the scope.
    os.environ[SIM_SCOPE_ENV] = f"pytest-{os.getpid()}"
    # A suite started in the background of a script (`make test &`) inherits SIGINT ignored, and
    # so would the CLI processes that the Ctrl-C tests interrupt: they would run on. A handler
    # set here is the default again in a child (exec resets handlers and keeps ignores), so the
    # children take Ctrl-C as they do from a user's shell.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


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


TIER_FIXTURES = {"kp_identified": "model", "kp_config": "model", "spawn_daemon": "daemon"}
"""A test that uses one of these fixtures, directly or through others, gets its marker."""


def pytest_itemcollected(item):
    """Mark each test by what it needs, from its fixtures (before ``-m`` selects on the marks)."""
    for marker in sorted({TIER_FIXTURES[name] for name in getattr(item, "fixturenames", ()) if name in TIER_FIXTURES}):
        item.add_marker(marker)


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
        """``tune``: tune in the background too (else only when ``tuned()`` is first called).

        With several workers (``pytest -n``) ``base`` is the directory they share, and the
        first worker here starts the shell; the others find its files (``started``) and wait
        for the same steps: one stage model per session, however many workers.
        """
        self.identified_dir, self.tuned_dir = base / "stagehil-kp-identified", base / "stagehil-kp-model"
        self.tune, self._proc = tune, None
        base.mkdir(parents=True, exist_ok=True)
        with open(base / "stagehil-kp.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            started = base / "stagehil-kp.started"
            if started.exists():  # another worker of this session started it
                self.tune = started.read_text() == "tune"
                self.identified_config, self.identified_model = self._paths(self.identified_dir)
                self.tuned_config, self.tuned_model = self._paths(self.tuned_dir)
                return
            # Copies of config/sim.toml whose [model] path is a file of their own directory: identify
            # writes there, tune works on a copy of what it wrote (models/sim-kp.json is untouched).
            self.identified_config, self.identified_model = private_config(self.identified_dir)
            self.tuned_config, self.tuned_model = private_config(self.tuned_dir)
            script = self._step("identify", self.identified_dir, "--config", self.identified_config)
            if tune:
                script += " && " + self._tune_script()
            self._proc = subprocess.Popen(["sh", "-c", script], cwd=ROOT, start_new_session=True)
            started.write_text("tune" if tune else "identify")

    @staticmethod
    def _paths(directory: Path) -> tuple[Path, Path]:
        """Where ``private_config(directory)`` put the config and its model: read, not made again."""
        config = directory / SIM_CONFIG.relative_to(ROOT)
        return config, load_config(config).model_path

    @staticmethod
    def _step(name: str, directory: Path, *args) -> str:
        """The shell command of one step: ``stagehil NAME ARGS --json``, its output into files."""
        cmd = shlex.join([sys.executable, "-m", "stagehil.cli", name, *map(str, args), "--json"])
        out = {kind: shlex.quote(str(directory / f"{name}.{kind}")) for kind in ("json", "log", "exit")}
        return f"{{ {cmd} > {out['json']} 2> {out['log']}; echo $? > {out['exit']}; [ \"$(cat {out['exit']})\" = 0 ]; }}"

    def _tune_script(self) -> str:
        """Copy the identified model and its Bode figure beside the tuned config, then tune there."""
        copies = " && ".join(f"cp {shlex.quote(str(src))} {shlex.quote(str(dst))}" for src, dst in (
            (self.identified_model, self.tuned_model),
            (self.identified_model.with_suffix(".bode.png"), self.tuned_model.with_suffix(".bode.png"))))
        return copies + " && " + self._step("tune", self.tuned_dir, "--config", self.tuned_config)

    def _wait(self, name: str, directory: Path, timeout_s: float = 1200.0) -> dict:
        exit_file, deadline = directory / f"{name}.exit", time.monotonic() + timeout_s  # a bound against a hang
        while not (exit_file.exists() and exit_file.read_text().strip()):
            if self._proc is not None and self._proc.poll() is not None and not exit_file.exists():
                raise RuntimeError(f"the stage model's background shell ended (exit {self._proc.returncode}) "
                                   f"before `stagehil {name}` did")
            assert time.monotonic() < deadline, f"`stagehil {name}` for the session's stage model: no end in {timeout_s:g} s"
            time.sleep(0.1)
        code = int(exit_file.read_text())
        log = (directory / f"{name}.log").read_text()
        assert code == 0, f"`stagehil {name}` for the session's stage model: exit {code}\n{log[-4000:]}"
        return json.loads((directory / f"{name}.json").read_text())  # exactly one JSON object

    def identified(self) -> tuple[dict, Path]:
        return self._wait("identify", self.identified_dir), self.identified_model

    def tuned(self) -> tuple[Path, Path]:
        self.identified()  # its failure, if it failed, rather than that tune never ran
        if not self.tune:  # not tuned in the background: now, then (once; only a worker that needs it asks)
            self.tune = True
            self._proc = subprocess.Popen(["sh", "-c", self._tune_script()], cwd=ROOT, start_new_session=True)
        self._wait("tune", self.tuned_dir)
        return self.tuned_model, self.tuned_config

    def stop(self, *, interrupted: bool) -> None:
        """The shell this worker started: ended at once if the session was interrupted, else
        waited for (another worker may still be waiting for its steps)."""
        if self._proc is None:
            return
        if interrupted and self._proc.poll() is None:
            os.killpg(self._proc.pid, signal.SIGKILL)
        self._proc.wait()


@pytest.fixture(scope="session")
def _stage_model(request, tmp_path_factory):
    # tuned in the background if a test of the session needs it (tests/test_identify.py alone: not)
    needed = max((stage_needed(item) for item in request.session.items), default=2)
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # each worker's basetemp is below the session's
        base = base.parent / "shared"
    model = StageModel(base, tune=needed >= 2)
    yield model
    model.stop(interrupted=bool(request.session.shouldstop or request.session.shouldfail or _INTERRUPTED))


_INTERRUPTED: list[bool] = []


def pytest_keyboard_interrupt(excinfo):
    _INTERRUPTED.append(True)  # Ctrl-C: the stage model's shell is ended, not waited for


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


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory) -> tuple[Path, Path]:
    """The committed small stage model (tests/fixtures/sim-kp-tiny.json: a coarse KP mesh
    identified and tuned on config/sim.toml by the real commands, tests/fixtures/make_models.py),
    for the tests that need *a* stage model rather than this session's: copied with a copy of
    config/sim.toml that points at it (nothing a test does can change the committed file).

    Returns ``(model_path, config_path)``, as ``kp_config`` does.
    """
    config, model = private_config(tmp_path_factory.mktemp("tiny-model"))
    shutil.copyfile(FIXTURES / "sim-kp-tiny.json", model)
    return model, config


@pytest.fixture(scope="session")
def spawn_daemon(tmp_path_factory):
    """``spawn_daemon(config, directory=None, settings=None, **options)``: a daemon in a
    subprocess (``harness.start_daemon``), stopped at the latest when the session ends. Every
    test that starts a daemon does it through this fixture (or a fixture that uses it), which
    marks it ``daemon``."""
    started: list[dict] = []

    def spawn(config: Path, directory: Path | None = None, settings=None, **options) -> dict:
        d = start_daemon(config, directory or tmp_path_factory.mktemp("daemon"), settings, **options)
        started.append(d)
        return d

    yield spawn
    for d in started:
        if d["proc"].poll() is None:
            stop_daemon(d)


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
