"""systemd service notification (the sd_notify protocol) with the standard library only.

Under a ``Type=notify`` unit systemd puts the path of a datagram socket in ``$NOTIFY_SOCKET``;
the service sends it newline-separated ``KEY=VALUE`` assignments, one message per datagram
(see sd_notify(3)):

    READY=1           start-up finished (systemd then runs units ordered after this one)
    STATUS=...        one line of free text shown by ``systemctl status``
    WATCHDOG=1        keep-alive; with ``WatchdogSec=`` set, a missed one gets the service
                      killed with SIGABRT and (``Restart=on-failure``) restarted
    STOPPING=1        shutdown has begun
    EXTEND_TIMEOUT_USEC=...  more time for the current start-up or shutdown step

A path starting with ``@`` names a socket in Linux's abstract namespace (the ``@`` stands for
the leading NUL byte). Every function here is a no-op returning ``False`` when the process is
not under systemd (``$NOTIFY_SOCKET`` unset or empty), so the daemon calls them
unconditionally. Send failures are reported by the return value, never raised: losing a
notification must not take the control loop down.

Call these from the supervising code, never from the control loop's hot path: each call makes
a socket and a system call or three. ``python-systemd`` is not needed.
"""

from __future__ import annotations

import os
import re
import socket

from stagehil.errors import ParameterError

__all__ = [
    "notify",
    "ready",
    "status",
    "stopping",
    "watchdog",
    "extend_timeout",
    "watchdog_interval_s",
    "under_systemd",
]

_KEY = re.compile(r"[A-Z][A-Z0-9_]*\Z")
_DIGITS = re.compile(r"[0-9]+\Z")  # what systemd writes; int() alone would take " 1_0 "


def _socket_address() -> str | None:
    """The address to send to, from ``$NOTIFY_SOCKET``; None when there is none we can use.

    Absolute paths and ``@abstract`` names are AF_UNIX sockets. Other forms (systemd 254's
    ``vsock:CID:PORT``, for a service inside a VM) are not supported and count as absent.
    """
    path = os.environ.get("NOTIFY_SOCKET", "")
    if path.startswith("@") and len(path) > 1:
        return "\0" + path[1:]
    if path.startswith("/"):
        return path
    return None


def under_systemd() -> bool:
    """True when ``$NOTIFY_SOCKET`` names a socket this module can notify."""
    return _socket_address() is not None


def _format(fields: dict[str, object]) -> bytes:
    if not fields:
        raise ParameterError("notify() needs at least one field, e.g. notify(READY=1)")
    lines = []
    for key, value in fields.items():
        if not _KEY.match(key):
            raise ParameterError(f"notify field {key!r}: sd_notify keys are upper-case letters, digits and '_'")
        if isinstance(value, bool):
            value = int(value)
        text = str(value)
        if "\n" in text or "\0" in text:
            raise ParameterError(f"notify field {key}: a value cannot contain a newline or NUL byte")
        lines.append(f"{key}={text}")
    return "\n".join(lines).encode("utf-8")


def notify(**fields: object) -> bool:
    """Send one sd_notify message made of ``fields``, in the order given.

    ``notify(READY=1, STATUS="running")`` sends the datagram ``b"READY=1\\nSTATUS=running"``.
    Values are converted with ``str()`` (``True`` becomes ``1``); keys must be upper-case and
    values must be single lines (``ParameterError`` otherwise, checked even outside systemd so
    that a bad call shows up in tests). Returns True when the datagram was sent, False when
    not under systemd or when sending failed (socket gone, refused, address too long).
    """
    message = _format(fields)
    address = _socket_address()
    if address is None:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sent = sock.sendto(message, address)
    except OSError:
        return False
    return sent == len(message)


def _one_line(text: str) -> str:
    """Status text from anywhere (an exception message, say) folded into one line."""
    return " ".join(str(text).replace("\0", " ").split())


def ready(status: str | None = None) -> bool:
    """Start-up finished: ``READY=1``, with ``STATUS=`` when given, in one datagram."""
    if status is None:
        return notify(READY=1)
    return notify(READY=1, STATUS=_one_line(status))


def status(text: str) -> bool:
    """Set the one-line status ``systemctl status`` shows (newlines folded into spaces)."""
    return notify(STATUS=_one_line(text))


def stopping(status: str | None = None) -> bool:
    """Shutdown has begun: ``STOPPING=1`` (with ``STATUS=`` when given)."""
    if status is None:
        return notify(STOPPING=1)
    return notify(STOPPING=1, STATUS=_one_line(status))


def watchdog() -> bool:
    """Pet the watchdog: ``WATCHDOG=1``. Send it only while the loop is known to be healthy."""
    return notify(WATCHDOG=1)


def extend_timeout(seconds: float) -> bool:
    """Ask for ``seconds`` more for the current start-up or shutdown step (e.g. a cold JIT)."""
    if not seconds > 0:
        raise ParameterError(f"extend_timeout({seconds!r}): needs a positive number of seconds")
    return notify(EXTEND_TIMEOUT_USEC=int(seconds * 1e6))


def watchdog_interval_s() -> float | None:
    """The watchdog timeout systemd enforces on this process, in seconds; None when there is none.

    From ``$WATCHDOG_USEC`` (a positive integer of microseconds). ``$WATCHDOG_PID``, when
    set, names the process the watchdog is for: any other process (a child that inherited
    the environment) gets None. Malformed values count as no watchdog. Pet at half this
    interval or more often, as sd_watchdog_enabled(3) advises.
    """
    usec = os.environ.get("WATCHDOG_USEC", "")
    if not _DIGITS.match(usec) or int(usec) == 0:
        return None
    pid = os.environ.get("WATCHDOG_PID", "")
    if pid and (not _DIGITS.match(pid) or int(pid) != os.getpid()):
        return None
    return int(usec) / 1e6
