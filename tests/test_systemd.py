"""sd_notify over a real AF_UNIX datagram socket, watchdog parsing, and the unit files.

The unit files are checked with ``systemd-analyze verify`` where it is installed (Debian's
``systemd`` package); elsewhere those tests skip and say so.
"""

from __future__ import annotations

import grp
import os
import pwd
import re
import shutil
import socket
import subprocess
import uuid
from pathlib import Path

import pytest

from stagehil import systemd
from stagehil.errors import ParameterError

ROOT = Path(__file__).resolve().parents[1]
UNITS = ROOT / "systemd"
INSTALLED_COMMAND = "/opt/stagehil/.venv/bin/stagehil"


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    """Each test starts outside systemd, whatever the environment running pytest has."""
    for name in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        monkeypatch.delenv(name, raising=False)


def _receiver(sock: socket.socket):
    sock.settimeout(2.0)

    def recv() -> bytes:
        return sock.recv(4096)

    def nothing_pending() -> bool:
        sock.setblocking(False)
        try:
            sock.recv(4096)
        except BlockingIOError:
            return True
        finally:
            sock.settimeout(2.0)
        return False

    return recv, nothing_pending


@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    """A datagram socket bound in tmp_path, named by $NOTIFY_SOCKET as systemd does."""
    path = tmp_path / "notify.sock"
    if len(os.fsencode(path)) >= 108:  # sun_path limit
        pytest.skip(f"tmp_path too long for an AF_UNIX address: {path}")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    yield _receiver(sock)
    sock.close()


@pytest.fixture
def abstract_notify_socket(monkeypatch):
    """The same in Linux's abstract namespace: $NOTIFY_SOCKET=@name, bound to "\\0name"."""
    name = f"stagehil-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
    yield _receiver(sock)
    sock.close()


# --- the protocol ---------------------------------------------------------------------------


def test_ready_with_status_is_one_datagram(notify_socket):
    recv, nothing_pending = notify_socket
    assert systemd.ready("running sim at 10000 Hz") is True
    assert recv() == b"READY=1\nSTATUS=running sim at 10000 Hz"
    assert nothing_pending()


def test_each_helper_sends_its_exact_datagram(notify_socket):
    recv, nothing_pending = notify_socket
    assert systemd.ready() is True
    assert recv() == b"READY=1"
    assert systemd.watchdog() is True
    assert recv() == b"WATCHDOG=1"
    assert systemd.status("fault: overrun storm") is True
    assert recv() == b"STATUS=fault: overrun storm"
    assert systemd.stopping() is True
    assert recv() == b"STOPPING=1"
    assert systemd.stopping("SIGTERM: ramping to safe state") is True
    assert recv() == b"STOPPING=1\nSTATUS=SIGTERM: ramping to safe state"
    assert systemd.extend_timeout(30) is True
    assert recv() == b"EXTEND_TIMEOUT_USEC=30000000"
    assert nothing_pending()


def test_notify_keeps_field_order_and_converts_values(notify_socket):
    recv, _ = notify_socket
    assert systemd.notify(STATUS="x", READY=True, MAINPID=1234) is True
    assert recv() == b"STATUS=x\nREADY=1\nMAINPID=1234"


def test_status_text_is_folded_into_one_line(notify_socket):
    recv, _ = notify_socket
    assert systemd.status("driver error:\n  FIFO overrun\n") is True
    assert recv() == b"STATUS=driver error: FIFO overrun"


def test_abstract_namespace_socket(abstract_notify_socket):
    recv, nothing_pending = abstract_notify_socket
    assert systemd.ready("up") is True
    assert recv() == b"READY=1\nSTATUS=up"
    assert systemd.watchdog() is True
    assert recv() == b"WATCHDOG=1"
    assert systemd.stopping() is True
    assert recv() == b"STOPPING=1"
    assert nothing_pending()


# --- outside systemd, and failures ------------------------------------------------------------


@pytest.mark.parametrize("value", [None, "", "relative/notify.sock", "@", "vsock:2:1234"])
def test_no_op_without_a_usable_notify_socket(monkeypatch, value):
    if value is not None:
        monkeypatch.setenv("NOTIFY_SOCKET", value)
    assert systemd.under_systemd() is False
    assert systemd.notify(READY=1) is False
    assert systemd.ready("x") is False
    assert systemd.status("x") is False
    assert systemd.stopping() is False
    assert systemd.watchdog() is False


def test_a_vanished_socket_returns_false_and_does_not_raise(tmp_path, monkeypatch):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "gone.sock"))
    assert systemd.under_systemd() is True
    assert systemd.watchdog() is False


def test_a_socket_nobody_reads_any_more_returns_false(tmp_path, monkeypatch):
    path = tmp_path / "closed.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.close()  # the file stays, the receiver is gone: ECONNREFUSED
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    assert systemd.watchdog() is False


@pytest.mark.parametrize(
    "fields",
    [{}, {"ready": 1}, {"STATUS": "two\nlines"}, {"STATUS": "nul\0byte"}, {"1X": 1}],
)
def test_malformed_fields_are_refused_even_outside_systemd(fields):
    with pytest.raises(ParameterError):
        systemd.notify(**fields)


def test_extend_timeout_needs_a_positive_duration():
    with pytest.raises(ParameterError):
        systemd.extend_timeout(0)


# --- the watchdog interval --------------------------------------------------------------------


def test_no_watchdog_without_watchdog_usec():
    assert systemd.watchdog_interval_s() is None


def test_watchdog_interval_from_watchdog_usec(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    assert systemd.watchdog_interval_s() == pytest.approx(2.0)
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert systemd.watchdog_interval_s() == pytest.approx(2.0)


def test_watchdog_for_another_pid_is_not_ours(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))
    assert systemd.watchdog_interval_s() is None


@pytest.mark.parametrize(
    ("usec", "pid"),
    [("0", None), ("-5", None), ("abc", None), ("", None), (" 100", None), ("1_000", None),
     ("2000000", "abc"), ("2000000", "-1")],
)
def test_malformed_watchdog_variables_mean_no_watchdog(monkeypatch, usec, pid):
    monkeypatch.setenv("WATCHDOG_USEC", usec)
    if pid is not None:
        monkeypatch.setenv("WATCHDOG_PID", pid)
    assert systemd.watchdog_interval_s() is None


# --- the unit files -------------------------------------------------------------------------


def _setting_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line and not line.startswith("#")]


def test_plain_unit_is_the_template_with_its_config_path():
    template = (UNITS / "stagehil@.service").read_text()
    plain = (UNITS / "stagehil.service").read_text()
    expected = (
        template.replace("/etc/stagehil/%i.toml", "/etc/stagehil/stagehil.toml")
        .replace(" (stage %i)", "")
    )
    assert _setting_lines(plain) == _setting_lines(expected)


@pytest.mark.parametrize("unit", ["stagehil.service", "stagehil@.service"])
def test_unit_carries_the_agreed_settings(unit):
    text = (UNITS / unit).read_text()
    settings = {}
    for line in _setting_lines(text):
        if "=" in line:
            key, _, value = line.partition("=")
            settings.setdefault(key, []).append(value)
    config = "/etc/stagehil/%i.toml" if "@" in unit else "/etc/stagehil/stagehil.toml"
    assert settings["ExecStart"] == [f"{INSTALLED_COMMAND} run --config {config}"]
    assert settings["ExecStopPost"] == [f"{INSTALLED_COMMAND} safe-state --config {config}"]
    for key, value in {
        "Type": "notify", "NotifyAccess": "main", "WatchdogSec": "2s", "Restart": "on-failure",
        "TimeoutStopSec": "5s", "KillSignal": "SIGTERM", "User": "stagehil", "Group": "stagehil",
        "LimitRTPRIO": "95", "LimitMEMLOCK": "infinity", "NoNewPrivileges": "yes",
        "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes",
        "MemoryDenyWriteExecute": "no", "LockPersonality": "yes",
        "SystemCallArchitectures": "native", "StateDirectory": "stagehil",
        "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6",
        "CapabilityBoundingSet": "CAP_SYS_NICE CAP_IPC_LOCK",
        "AmbientCapabilities": "CAP_SYS_NICE CAP_IPC_LOCK",
    }.items():
        assert settings.get(key) == [value], key
    assert "CPUSchedulingPolicy" not in settings  # the daemon sets SCHED_FIFO for its loop only


def test_the_ioc_unit_serves_its_instance_after_its_daemon_without_binding_to_it():
    settings: dict = {}
    for line in _setting_lines((UNITS / "stagehil-ioc@.service").read_text()):
        if "=" in line:
            key, _, value = line.partition("=")
            settings.setdefault(key, []).append(value)
    assert settings["ExecStart"] == [f"{INSTALLED_COMMAND} ioc --config /etc/stagehil/%i.toml "
                                     "--prefix ${STAGEHIL_IOC_PREFIX}"]
    assert "stagehil@%i.service" in settings["After"][0].split()
    assert "stagehil@%i.service" in settings["Wants"][0].split()
    assert "Requires" not in settings and "BindsTo" not in settings and "PartOf" not in settings
    assert settings["Environment"][0] == "STAGEHIL_IOC_PREFIX=STAGEHIL:%i:"  # one prefix per instance
    assert settings["EnvironmentFile"] == ["-/etc/stagehil/%i.ioc.env"]
    for key, value in {"Type": "notify", "User": "stagehil", "Restart": "always", "NoNewPrivileges": "yes",
                       "ProtectSystem": "strict", "CapabilityBoundingSet": "", "RestrictRealtime": "yes"}.items():
        assert settings.get(key) == [value], key


def _analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze not installed (Debian package 'systemd'): unit files not verified")
    return exe


def _verifiable_copy(src: Path, dest: Path, stub: Path) -> None:
    """Copy a unit (or drop-in) for `systemd-analyze verify` on a machine where stagehil is not installed.

    Two things in the real units depend on the target machine, not on the unit's syntax:
    - `verify` fails when ExecStart=/ExecStopPost= name a missing executable (systemd 252:
      "Command ... is not executable"), and /opt/stagehil is not where the tests run. The copy
      points them at a stub script with the same arguments. (`--root=DIR` would resolve them
      inside DIR instead, but then verify wants a whole unit tree there: sysinit.target...)
    - `verify` on systemd 252 does not resolve User=/Group=, but to stay independent of the
      test machine's accounts and of future systemd versions the copy names the user running
      the tests; that `stagehil` is the user is asserted above, on the real files.
    Everything else (every sandboxing and real-time option, the drop-in) is verified as is.
    """
    text = src.read_text().replace(INSTALLED_COMMAND, str(stub))
    me, my_group = pwd.getpwuid(os.getuid()).pw_name, grp.getgrgid(os.getgid()).gr_name
    text = re.sub(r"(?m)^User=stagehil$", f"User={me}", text)
    text = re.sub(r"(?m)^Group=stagehil$", f"Group={my_group}", text)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(text)


def _verify(exe: str, unit: Path) -> None:
    # verify exits 0 on unknown keys and unparsable values (it only warns), so any output
    # about the unit counts as a failure too.
    proc = subprocess.run(
        [exe, "verify", "--man=no", str(unit)],
        capture_output=True, text=True, timeout=60, cwd=unit.parent,
    )
    output = (proc.stdout + proc.stderr).strip()
    assert proc.returncode == 0 and output == "", output


@pytest.fixture
def stub(tmp_path) -> Path:
    path = tmp_path / "bin" / "stagehil"
    path.parent.mkdir()
    path.write_text("#!/bin/sh\nexit 0\n")
    path.chmod(0o755)
    return path


@pytest.mark.parametrize(
    ("unit", "as_name"),
    [("stagehil.service", "stagehil.service"), ("stagehil@.service", "stagehil@.service"),
     ("stagehil@.service", "stagehil@sim.service"), ("stagehil-ioc@.service", "stagehil-ioc@sim.service")],
)
def test_systemd_analyze_verify(tmp_path, stub, unit, as_name):
    exe = _analyze()
    dest = tmp_path / "units" / as_name
    _verifiable_copy(UNITS / unit, dest, stub)
    _verify(exe, dest)


@pytest.mark.parametrize("drop_ins", [("pci1710",), ("mdt69x",), ("pci1710", "mdt69x")])
def test_systemd_analyze_verify_with_the_hardware_drop_ins(tmp_path, stub, drop_ins):
    """verify reads drop-ins from NAME.service.d/ beside the unit file it is given; the card's
    and the amplifier's combine."""
    exe = _analyze()
    units = tmp_path / "units"
    _verifiable_copy(UNITS / "stagehil@.service", units / "stagehil@lab.service", stub)
    for name in drop_ins:
        _verifiable_copy(UNITS / f"{name}.conf.example", units / "stagehil@lab.service.d" / f"{name}.conf", stub)
    _verify(exe, units / "stagehil@lab.service")
    # and the check has teeth: a bad line in a drop-in is reported
    drop_in = units / "stagehil@lab.service.d" / f"{drop_ins[-1]}.conf"
    drop_in.write_text(drop_in.read_text() + "\nProtectKernelTunables=maybe\n")
    with pytest.raises(AssertionError, match=rf"{drop_ins[-1]}.conf:\d+: Failed to parse boolean"):
        _verify(exe, units / "stagehil@lab.service")
