"""What the tests share: the repository's files, the real command line, and the daemon as a user
runs it (`stagehil run` in a real subprocess, real ZeroMQ sockets), on ports the system picks.

No test picks a port by binding one, closing it and handing its number on (another process can
take it in between). The daemon binds ``tcp://127.0.0.1:0`` and says in its ``daemon.ready``
log line what it bound; :func:`start_daemon` reads that line from the daemon's log file. A
socket of the test's own binds port 0 too and reads ``zmq.LAST_ENDPOINT``
(:func:`bind_any`); an address where nothing answers is a listening socket held for the test
(:func:`silent_endpoint`).

Config changes go through ``--set KEY=VALUE`` (``stagehil.config.load_config``'s overrides),
never through editing a config file's text. The test session's simulated stages are claimed in
a scope of their own (``$STAGEHIL_SIM_SCOPE``, set by conftest), so its daemons never collide
with the one ``make run`` serves on config/sim.toml's stage.

Every wait here waits for something (a line in a log, a state, a reply) with a deadline that
only bounds a hang: generous enough for a machine several times slower than a quiet one.
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import zmq

from stagehil.config import load_config
from stagehil.facility.ioc import client_endpoint
from stagehil.wire import telemetry
from stagehil.wire.client import Client
from stagehil.wire.replies import Status

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "config" / "sim.toml"
FIXTURES = Path(__file__).resolve().parent / "fixtures"

# Generous on purpose: these bound a hang, they do not measure anything (a shared 2-core
# machine can be slow); latencies are measured in bench/daemon.py.
REPLY_TIMEOUT_S = 20.0
START_TIMEOUT_S = 240.0
STATE_TIMEOUT_S = 60.0
ANY_PORT = "tcp://127.0.0.1:0"
"""A loopback address on a port the system picks when it binds."""


# -- the command line -------------------------------------------------------------------------

def run_cli(*args: str, timeout: float = 300.0, env: Mapping[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run ``stagehil ARGS`` in a subprocess, as a user would."""
    return subprocess.run([sys.executable, "-m", "stagehil.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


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


CTRL_C_EXIT_BOUND_S = 120.0
"""How long a CLI process may take to end after Ctrl-C: a bound against a hang, generous for a
machine whose cores are busy (a fresh clone under two busy loops and a SCHED_FIFO `make run`
took more than 30 s here), not a timing claim."""


def ctrl_c(proc: subprocess.Popen) -> tuple[str, str]:
    """Press Ctrl-C on ``proc`` (SIGINT, as a terminal sends it) and wait for it to end; returns
    its (stdout, stderr). One that has not ended within ``CTRL_C_EXIT_BOUND_S`` is killed (a test
    that fails leaves no process behind) and fails the test with what it wrote."""
    proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=CTRL_C_EXIT_BOUND_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"still running {CTRL_C_EXIT_BOUND_S:g} s after Ctrl-C (killed); stderr:\n{err}") from None


def run_cli_json(*args: str) -> dict:
    proc = run_cli(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)  # exactly one JSON object, nothing else on stdout


# -- config overrides -------------------------------------------------------------------------

def toml_value(value: Any) -> str:
    """``value`` as a TOML literal, for ``--set KEY=VALUE`` (strings quoted, so that ``"5556"``
    stays a string)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)) and math.isfinite(value):
        return repr(value)
    if isinstance(value, (str, Path)):
        return json.dumps(str(value))  # a TOML basic string: JSON's escapes are TOML's
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML literal for {value!r}")


def set_args(overrides: Mapping[str, Any]) -> list[str]:
    """``["--set", "KEY=VALUE", ...]`` for a command line that takes ``--config``."""
    return [arg for key, value in overrides.items() for arg in ("--set", f"{key}={toml_value(value)}")]


def daemon_settings(*, seed: int = 0, **more: Any) -> dict[str, Any]:
    """The overrides of a test daemon: ports the system picks, realtime off, a short
    identification; ``seed`` is the simulated stage's (another seed is another stage, another
    device lock); ``more``: further overrides (``**{"recorder.dir": ...}``)."""
    return {
        "command.bind": ANY_PORT,
        "telemetry.pub": ANY_PORT,
        # No SCHED_FIFO in the suite: a spinning real-time loop on a 2-core CI machine would starve
        # it. And without it a loaded machine may hold the loop back for many periods in a row,
        # which must not latch an overrun fault in the middle of a test of something else.
        "loop.realtime": "off",
        "loop.max_consecutive_overruns": 1_000_000,
        "driver.options.seed": seed,
        # A shorter identification, for the daemon-job test: an excitation the loop plays in real
        # time with fewer reversals, a shorter validation wave, and the small-signal dynamics test
        # at one operating point for the fewest periods (2 x 1.6 s, not 3 x 3 x 1.6 s; the KP fit
        # and its validation use only the samples before it), and a coarser mesh, whose fit the
        # worker (at nice 10) finishes in a fraction of the CPU time on a busy machine.
        "identify.levels": 20,
        "identify.reversals": 10,
        "identify.validation_s": 1.0,
        "identify.dynamics_levels": 1,
        "identify.dynamics_periods": 2,
        **more,
    }


def private_config(directory: Path, source: Path = SIM_CONFIG) -> tuple[Path, Path]:
    """A verbatim copy of ``source`` in ``directory``, at the same depth below it as ``source``
    is below the repository, so that its relative paths (the stage model's, a recorder's)
    resolve inside ``directory`` and never to the repository's own files (models/sim-kp.json is
    `make run`'s). Returns ``(the copy, the model path it names)``."""
    copy = directory / source.relative_to(ROOT)
    copy.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, copy)
    model = load_config(copy).model_path
    assert model.is_relative_to(directory.resolve()), (
        f"{source}'s [model] path {model} is not relative to the file: a copy of it would use the same model; "
        "update conftest.private_config")
    model.parent.mkdir(parents=True, exist_ok=True)
    return copy, model


# -- the daemon -------------------------------------------------------------------------------

def read_log(path: Path) -> list[dict]:
    """The JSON lines of a log file written so far (a last line still being written is left out)."""
    events = []
    text = path.read_text() if path.exists() else ""
    for line in text.splitlines(keepends=True):
        if line.startswith("{") and line.endswith("\n"):
            try:
                events.append(json.loads(line))
            except ValueError:
                pass
    return events


def wait_log_event(proc: subprocess.Popen, log: Path, event: str, *, timeout_s: float = START_TIMEOUT_S) -> dict:
    """The first ``event`` line in the JSON log ``log`` of ``proc``, once written; fails (and
    kills ``proc``) when ``proc`` ends first or none comes within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        for line in read_log(log):
            if line.get("event") == event:
                return line
        if proc.poll() is not None or time.monotonic() > deadline:
            gone = proc.poll() is not None
            proc.kill()
            proc.wait(30)
            why = f"exited with code {proc.returncode}" if gone else f"did not log {event} within {timeout_s:g} s"
            raise RuntimeError(f"{' '.join(map(str, proc.args[2:4]))} {why}: {log.read_text()[-4000:]}")
        time.sleep(0.05)


def start_daemon(config: Path, directory: Path, settings: Mapping[str, Any] | None = None, *, env=None,
                 curve=None, name: str = "daemon") -> dict:
    """`stagehil run --config CONFIG --set ...` in a subprocess, its log in ``directory``;
    returns once it has logged ``daemon.ready`` (its sockets bound, its loop cycling).

    ``settings``: the overrides (default :func:`daemon_settings`); ``curve``: the
    ``CurveKeys`` of an allowed client, for a daemon with CURVE. Returns a dict: ``proc``,
    ``client`` (on the bound endpoints), ``cmd`` and ``pub`` (the endpoints it bound, as a
    client here reaches them),
    ``config`` and ``settings`` (``args``: ``--config`` and the ``--set`` options, for any
    other command on the same config), ``log``, ``initial`` (its first status).
    Use the ``spawn_daemon`` fixture in tests: it marks them as daemon tests and stops what
    they leave running.
    """
    settings = dict(daemon_settings() if settings is None else settings)
    args = ["--config", str(config), *set_args(settings)]
    # The daemon's log goes to a file, not a pipe nobody drains (a full pipe would block the
    # daemon's writes); stop_daemon prints its tail, which pytest shows when a test fails.
    directory.mkdir(parents=True, exist_ok=True)
    log = directory / f"{name}.log"
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "stagehil.cli", "run", *args], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=err, text=True, env=env)
    ready = wait_log_event(proc, log, "daemon.ready")
    # Where this machine reaches what it bound (a wildcard bind on the loopback address).
    cmd, pub = client_endpoint(ready["command"]), client_endpoint(ready["telemetry"])
    client = Client(cmd, pub, timeout_s=REPLY_TIMEOUT_S, curve=curve)
    d = {"proc": proc, "client": client, "config": config, "settings": settings, "args": args, "log": log,
         "cmd": cmd, "pub": pub, "ready": ready}
    d["initial"] = client.status()
    return d


def stop_daemon(d: dict) -> None:
    d["client"].close()
    if d["proc"].poll() is None:
        d["proc"].kill()
        d["proc"].wait(30)
    print(f"--- the daemon's log ({d['log']}), last 4000 characters:\n{d['log'].read_text()[-4000:]}")


def wait_state(client: Client, state: str, timeout_s: float = STATE_TIMEOUT_S) -> Status:
    """The daemon's status once its state is ``state``; fails after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        status = client.status()
        if status.state == state:
            return status
        if time.monotonic() > deadline:
            raise AssertionError(f"state {status.state!r}, expected {state!r}")
        time.sleep(0.05)


def reset_daemon(d: dict) -> Status:
    """Put a module's shared daemon back as it started: no job, no run, no fault, idle, the
    controller and parameters of its first status. A test that failed half-way then leaves
    nothing behind for the next one. Returns the status."""
    if d["proc"].poll() is not None:
        raise AssertionError(f"the module's daemon has exited (code {d['proc'].returncode}); its log:\n"
                             f"{d['log'].read_text()[-4000:]}")
    c = d["client"]
    status = c.status()
    if status.job is not None:
        c.estop()  # aborts an identification job; reset below
        deadline = time.monotonic() + STATE_TIMEOUT_S
        while c.status().job is not None:
            assert time.monotonic() < deadline, "the identification job did not end after an estop"
            time.sleep(0.05)
        status = c.status()
    if status.state == "running":
        c.stop()
        status = c.status()
    if status.state == "stopping":
        status = wait_until_not(c, "stopping")
    if status.state == "fault":
        c.reset_fault()
    status = wait_state(c, "idle")
    first = d["initial"].controller
    if (status.controller.name, status.controller.params) != (first.name, first.params):
        c.set_controller(first.name, first.params)
        status = c.status()
        assert status.controller.params == first.params, (status.controller, first)
    return status


def wait_until_not(client: Client, state: str, timeout_s: float = STATE_TIMEOUT_S) -> Status:
    deadline = time.monotonic() + timeout_s
    while True:
        status = client.status()
        if status.state != state:
            return status
        if time.monotonic() > deadline:
            raise AssertionError(f"still {state!r} after {timeout_s:g} s")
        time.sleep(0.05)


def drain_headers(sub, headers: list) -> None:
    """Append the header of every ``tel`` batch waiting on ``sub`` (without blocking)."""
    while True:
        try:
            msg = sub.recv_multipart(flags=zmq.NOBLOCK)
        except zmq.Again:
            return
        if msg[0] == telemetry.TOPIC_TEL:
            headers.append(telemetry.decode_telemetry(msg).header)


def subscribed(sub, *, timeout_s: float = REPLY_TIMEOUT_S) -> list:
    """Wait until ``sub`` (connected, subscribed to ``tel``) receives a batch: its subscription
    has reached the publisher (ZeroMQ's slow joiner), so nothing published from now on is
    missed. Returns the headers received."""
    poller = zmq.Poller()
    poller.register(sub, zmq.POLLIN)
    deadline = time.monotonic() + timeout_s
    headers: list = []
    while not headers:
        left = deadline - time.monotonic()
        assert left > 0, f"no telemetry batch within {timeout_s:g} s of subscribing"
        if poller.poll(timeout=left * 1000):
            drain_headers(sub, headers)
    return headers


# -- sockets of the test's own ---------------------------------------------------------------

def bind_any(sock, host: str = "127.0.0.1") -> str:
    """Bind the ZeroMQ socket ``sock`` to a port the system picks on ``host``; its endpoint."""
    sock.bind(f"tcp://{host}:0")
    return sock.getsockopt_string(zmq.LAST_ENDPOINT)


@contextlib.contextmanager
def silent_endpoint() -> Iterator[str]:
    """``tcp://127.0.0.1:PORT`` where nothing answers, for as long as the ``with`` lasts: a
    listening socket of this process that never speaks ZeroMQ (a client connects, and waits for
    a greeting or a reply that never comes). Held, so no daemon can bind the port meanwhile."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(64)
        yield f"tcp://127.0.0.1:{s.getsockname()[1]}"
