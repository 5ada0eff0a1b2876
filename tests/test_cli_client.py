"""`stagehil client` as a user runs it: one line per verb saying what changed, `--json` one
object, a hint when no daemon answers. Against one real daemon (module fixture), and for
`client identify`, whose job takes minutes, against a scripted command socket."""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zmq

from harness import ROOT, ctrl_c, run_cli
from stagehil import __version__
from stagehil.wire import commands, replies, states
from stagehil.cli import CLIENT_VERB_OF_COMMAND, _cli_words, build_parser
from harness import bind_any, daemon_settings, reset_daemon, silent_endpoint, stop_daemon, wait_state


NO_DAEMON_HINT = "is it running? start it with `make run` or `stagehil run --config FILE`"


@pytest.fixture(scope="module")
def module_daemon(kp_config, spawn_daemon, tmp_path_factory):
    d = spawn_daemon(kp_config[1], tmp_path_factory.mktemp("cli-client"), daemon_settings(seed=53))
    yield d
    stop_daemon(d)


@pytest.fixture
def daemon(module_daemon):
    reset_daemon(module_daemon)  # idle, no fault, its first controller: what each test starts from
    return module_daemon


def client(daemon, *args: str) -> subprocess.CompletedProcess:
    return run_cli("client", "--command", daemon["cmd"], "--telemetry", daemon["pub"], *args, timeout=120)


def one_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1, proc.stdout
    return lines[0]


def one_object(proc: subprocess.CompletedProcess) -> dict:
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)  # the whole of stdout: one JSON object and nothing else


# -- the command line itself --------------------------------------------------------------


def test_version():
    proc = run_cli("--version")
    assert proc.returncode == 0 and proc.stdout == f"stagehil {__version__}\n"


def client_verbs() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The ``client`` parser and its verbs' parsers, as ``build_parser`` makes them."""
    (client_parser,) = [a.choices["client"] for a in build_parser()._subparsers._group_actions]
    (verbs,) = [a for a in client_parser._actions if a.dest == "verb"]
    return client_parser, verbs.choices


def test_every_client_verb_and_option_has_help_and_every_command_a_verb():
    client_parser, verbs = client_verbs()
    for name, parser in [("client", client_parser), *verbs.items()]:
        for action in parser._actions:
            assert action.help, f"client {name}: {action.option_strings or action.dest} has no help"
    assert set(verbs) == {CLIENT_VERB_OF_COMMAND.get(cmd, cmd) for cmd in states.COMMANDS} | {"stream", "record"}


def test_a_daemon_message_is_shown_in_the_cli_verbs():
    message = "in state fault: command load_reference not allowed; allowed in fault: status, estop, reset_fault"
    assert _cli_words(message) == \
        "in state fault: command load not allowed; allowed in fault: status, estop, reset-fault"
    assert _cli_words("set_params: args.params.ki_per_s") == "set-params: args.params.ki_per_s"


def test_with_no_daemon_every_verb_fails_with_the_hint():
    verbs = [["status"], ["load", "paper-triangle"], ["start"], ["stop"], ["estop"], ["reset-fault"],
             ["set-controller", "pid"], ["set-params", "ki_per_s=900"], ["identify"], ["stream", "--wait", "0.3"]]
    with silent_endpoint() as command, silent_endpoint() as telemetry:  # nothing answers there
        nobody = ["client", "--command", command, "--telemetry", telemetry, "--timeout", "0.3"]
        procs = [subprocess.Popen([sys.executable, "-m", "stagehil.cli", *nobody, *verb], cwd=ROOT, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE) for verb in verbs]  # at once: 10 startups
        done = [(verb, *proc.communicate(timeout=120), proc.returncode) for verb, proc in zip(verbs, procs)]
    for verb, out, err, returncode in done:
        assert returncode != 0 and out == "", (verb, out, err)
        assert "no daemon answers at tcp://127.0.0.1:" in err and "(--command) within 0.3 s" in err, (verb, err)
        assert NO_DAEMON_HINT in err and "systemctl status stagehil@NAME" in err, (verb, err)


# -- against the daemon --------------------------------------------------------------------


def test_load_start_stream_stop_each_say_what_changed(daemon):
    assert one_line(client(daemon, "load", "paper-triangle", "--duration", "5")).startswith(
        "loaded paper-triangle: 50000 samples, 5.0 s at 10 kHz; idle")
    line = one_line(client(daemon, "start"))
    assert line.startswith("started at cycle ") and "(inverse-feedforward+pid): running paper-triangle" in line
    # a key safe while running (status.controller.safe_keys) changes in the run
    assert one_line(client(daemon, "set-params", "ki_per_s=300")) == "inverse-feedforward+pid: ki_per_s=300; running"

    proc = client(daemon, "stream", "--seconds", "1")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "# running paper-triangle (inverse-feedforward+pid)"
    assert lines[-1].startswith("# ") and " missed; tracking error RMS " in lines[-1]
    rows = np.loadtxt(io.StringIO(proc.stdout), ndmin=2)  # the rows; every other line is a comment
    # a row per 0.1 s of loop time (how many in a second of wall time depends on how busy the machine is)
    assert rows.shape[1] == 5 and rows.shape[0] >= 1
    assert np.allclose(rows[:, 0] * 10, np.round(rows[:, 0] * 10))  # regular: at multiples of 0.1 s
    assert np.all((rows[:, 1] >= 2.0 - 1e-9) & (rows[:, 1] <= 50.0 + 1e-9))  # yd of the paper's triangle

    assert one_line(client(daemon, "stop")) == "stopping: ramping to 0 V, then idle"
    wait_state(daemon["client"], "idle")


def test_set_controller_and_set_params_and_a_bad_value(daemon):
    line = one_line(client(daemon, "set-controller", "pid", "--param", "ki_per_s=1200"))
    assert line.startswith("pid: ") and "ki_per_s=1200" in line and line.endswith("; idle")
    assert one_line(client(daemon, "set-params", "ki_per_s=900")) == "pid: ki_per_s=900; idle"

    before = daemon["client"].status()
    proc = client(daemon, "set-params", "ki_per_s=-1")
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.startswith("stagehil: bad_value: set-params refused: ") and "ki_per_s" in proc.stderr
    after = daemon["client"].status()
    assert after.state == before.state == "idle"
    assert after.controller.name == "pid" and after.controller.params == before.controller.params

    result = one_object(client(daemon, "set-controller", "adaptive-kp-inverse", "--json"))  # the daemon's reply
    assert result["state"] == "idle" and result["controller"]["name"] == "adaptive-kp-inverse"


def test_estop_and_reset_fault_and_a_refusal_in_the_cli_words(daemon):
    assert one_line(client(daemon, "estop")) == \
        "e-stop: fault latched (outputs safe); clear with: stagehil client reset-fault"
    proc = client(daemon, "start")
    assert proc.returncode == 2 and proc.stderr.startswith("stagehil: fault: start refused: in state fault")
    assert "reset-fault" in proc.stderr and "reset_fault" not in proc.stderr
    assert one_line(client(daemon, "reset-fault")).startswith("fault cleared: idle")


def test_status_is_a_short_summary_and_json_the_whole_reply(daemon):
    proc = client(daemon, "status")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert 3 <= len(lines) <= 8, proc.stdout
    assert lines[0].startswith("state       idle") and lines[1].startswith("controller  inverse-feedforward+pid: ")
    assert any(line.startswith("loop        10 kHz, ") and "p99 jitter" in line for line in lines)
    status = one_object(client(daemon, "--json", "status"))
    assert status["state"] == "idle" and status["controller"]["name"] == "inverse-feedforward+pid" and "loop" in status


def test_stream_without_telemetry_fails_with_the_hint(daemon):
    with silent_endpoint() as nothing:
        proc = run_cli("client", "--command", daemon["cmd"], "--telemetry", nothing, "--json", "stream", "--wait", "0.5")
    assert proc.returncode != 0 and proc.stdout == ""
    assert "no telemetry from tcp://127.0.0.1:" in proc.stderr and "(--telemetry) within 0.5 s" in proc.stderr
    assert "is the daemon running" in proc.stderr and "stagehil run --config FILE" in proc.stderr


# -- client identify, against a scripted command socket --------------------------------------
# The daemon's identification job takes minutes (tests/test_daemon.py runs it once); here a
# REP socket answers `identify` and `status` as docs/protocol.md says a daemon does.

DONE = {"state": "done", "method": "nnls", "levels": 40, "kernels": 861, "samples": 273859,
        "model_path": "models/stage-kp.json", "model_loaded": True,
        "validation": {"signal": "paper complex wave", "max_error_pct": 0.435, "rms_error_pct": 0.16, "samples": 30000,
                       "max_error_um": 0.21, "rms_error_um": 0.08, "output_range_um": 48.0},
        "dynamics": {"resonance_hz": 800.0, "damping_ratio": 0.1}}


STATUS = json.loads((ROOT / "tests" / "fixtures" / "status.json").read_text())  # a whole status result


def job_status(job_result: dict, progress: float | None = None) -> dict:
    job = None if progress is None else {"name": "identify", "progress": progress, "done": False, "aborted": False}
    return {**STATUS, "state": "idle", "job": job, "job_result": job_result,
            "daemon": {**STATUS["daemon"], "config": "lab/stage.toml"}}


def collecting(progress: float) -> dict:
    result = {"state": "collecting", "samples": DONE["samples"], "progress": progress, "model_path": DONE["model_path"]}
    return job_status(result, progress)


class ScriptedDaemon(threading.Thread):
    """Answers ``identify`` with the first status of ``script``, each ``status`` with the next
    (the last one for ever after); records the commands it got."""

    def __init__(self, script: list[dict]):
        super().__init__(daemon=True)
        self.script, self.commands, self.stop = list(script), [], False
        self.sock = zmq.Context.instance().socket(zmq.REP)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.addr = bind_any(self.sock)

    def run(self):
        while not self.stop:
            if not self.sock.poll(50):
                continue
            cmd = commands.decode_request(self.sock.recv_multipart()).cmd
            self.commands.append(cmd)
            status = self.script.pop(0) if len(self.script) > 1 else self.script[0]
            self.sock.send_multipart(replies.encode_reply_ok(status))
        self.sock.close(0)


@pytest.fixture
def scripted():
    daemons = []

    def make(script):
        d = ScriptedDaemon(script)
        d.start()
        daemons.append(d)
        return d

    yield make
    for d in daemons:
        d.stop = True
        d.join(5)


def test_identify_shows_progress_then_the_fit_in_a_line(scripted):
    fitting = job_status({"state": "fitting", "progress": 1.0, "model_path": DONE["model_path"]})
    d = scripted([collecting(0.0), collecting(0.5), collecting(1.0), fitting, job_status(DONE)])
    proc = run_cli("client", "--command", d.addr, "identify")
    assert one_line(proc) == (
        "identified: nnls KP model, 861 kernels, validation max 0.435 % rms 0.160 %; 800.0 Hz, damping 0.100; "
        "written to models/stage-kp.json (the daemon's machine), now in use; "
        "`stagehil tune --config lab/stage.toml` designs the controllers for it")
    assert "identify: collecting: 136930/273859" in proc.stderr and "identify: fitting: 0/1" in proc.stderr
    assert d.commands[0] == "identify" and set(d.commands[1:]) == {"status"}


def test_identify_json_is_the_job_result_and_a_failed_fit_is_an_error(scripted):
    d = scripted([collecting(0.0), job_status(DONE)])
    assert one_object(run_cli("client", "--command", d.addr, "--json", "identify")) == DONE
    failed = {"state": "failed", "error": "the sensor read at its rails", "model_path": DONE["model_path"]}
    d = scripted([collecting(0.0), job_status(failed)])
    proc = run_cli("client", "--command", d.addr, "identify")
    assert proc.returncode == 1 and proc.stdout == ""
    assert "the identification failed in the daemon: the sensor read at its rails" in proc.stderr


def test_ctrl_c_stops_watching_and_leaves_the_job_running(scripted):
    d = scripted([collecting(0.0), collecting(0.1)])  # a job that never ends
    proc = subprocess.Popen([sys.executable, "-m", "stagehil.cli", "client", "--command", d.addr, "identify"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60  # a bound against a hang, not a timing claim
    while d.commands.count("status") < 3:
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read() if proc.poll() else "no polls"
        time.sleep(0.05)
    out, err = ctrl_c(proc)
    assert proc.returncode == 130 and out == "" and "Traceback" not in err
    assert "the identification goes on in the daemon" in err and "`stagehil client estop` aborts it" in err
    assert "estop" not in d.commands
