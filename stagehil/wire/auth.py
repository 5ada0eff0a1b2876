"""ZeroMQ CURVE authentication: key files, allow-lists, and the daemon's ZAP handler.

CURVE (RFC 26, CurveZMQ) encrypts a connection and proves each side holds the secret key
of its public key; ZAP (RFC 27) lets the server decide, per connection, whether that client
key may connect. The daemon uses pyzmq's documented pieces: certificates in the ZeroMQ
format (``NAME.key`` holds a public key, ``NAME.key_secret`` the pair; what
``zmq.auth.create_certificates`` writes and czmq and other ZeroMQ tools read), and
``zmq.auth.thread.ThreadAuthenticator`` answering ZAP requests from a thread of the service
process, with an allow-list callback per socket (ZAP domain). What this module adds:

- **file checks, as sshd's StrictModes**: a secret key readable by group or other, or owned
  by another user, is refused (``chmod 600 FILE``); an allow-list directory or key file that
  group or other can write is refused (``chmod go-w``), since whoever can write there can
  let themselves in; a secret certificate inside an allow-list is refused too;
- **fail closed**: the server sockets set a ZAP domain with ``ZMQ_ZAP_ENFORCE_DOMAIN``, so
  without a running handler libzmq refuses every client instead of admitting any that knows
  the server key (its default); the service also ends (exit 1) if the handler thread dies;
- **the loopback rule**: a command socket on an address other than loopback (127.0.0.0/8,
  ``::1``, ``ipc://``) needs CURVE (:func:`check_exposure`);
- **refusals logged once**: per client key (or kind of failed handshake), at most a few
  lines a minute and one summary line of repeats (:class:`RefusalLog`): a ZeroMQ client
  retries about ten times a second, forever;
- two allow-lists: ``[command] curve_allowed_clients`` may command and subscribe,
  ``[telemetry] curve_allowed_clients`` may only subscribe (the telemetry socket is PUB: a
  subscriber cannot send commands on it, and holding a telemetry key opens no command socket).

Nothing here runs per cycle; the loop process never imports it.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import re
import socket as _socket
import stat
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Callable, Mapping

from stagehil.errors import ConfigError, ParameterError, StagehilError

COMMAND_DOMAIN = "stagehil.command"  # the ZAP domains: which socket a handshake is for
TELEMETRY_DOMAIN = "stagehil.telemetry"
SOCKET_OF_DOMAIN = {COMMAND_DOMAIN: "command", TELEMETRY_DOMAIN: "telemetry"}
PUBLIC_SUFFIX = ".key"
SECRET_SUFFIX = ".key_secret"
_Z85_KEY = re.compile(rb"[0-9a-zA-Z.\-:+=^!/*?&<>()\[\]{}@%$#]{40}\Z")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}\Z")


class AuthenticatorDied(StagehilError, RuntimeError):
    """The ZAP handler thread ended: no client can connect (a runtime failure, exit 1)."""


# -- where a socket listens ---------------------------------------------------------------


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for a bind address no other machine can reach: ``ipc://`` and ``inproc://``, and
    ``tcp://`` on a literal loopback address (127.0.0.0/8, ``[::1]``). Anything else is
    treated as reachable: ``*``, ``0.0.0.0``, an interface or host name (resolved by libzmq
    at bind time, so not known here), another address."""
    if endpoint.startswith(("ipc://", "inproc://")):
        return True
    if not endpoint.startswith("tcp://"):
        return False
    host = endpoint[len("tcp://"):].rpartition(":")[0]
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        return False
    mapped = getattr(addr, "ipv4_mapped", None)
    return (mapped or addr).is_loopback


def check_exposure(cfg) -> None:
    """Refuse a command socket other machines can reach without CURVE (``ConfigError``)."""
    bind = cfg.command.bind
    if cfg.command.curve or is_loopback_endpoint(bind):
        return
    where = f"{cfg.source}: " if cfg.source else ""
    raise ConfigError(
        f"{where}command.bind = {bind!r} is not a loopback address and the command socket has no authentication: "
        "set [command] curve_secret_key and curve_allowed_clients (`stagehil keys generate`; docs/protocol.md, "
        "Authentication), or bind to tcp://127.0.0.1:PORT or ipc://PATH"
    )


def telemetry_exposed(cfg) -> bool:
    """True when anyone who can reach ``[telemetry] pub`` can read it (not loopback, no CURVE)."""
    return not cfg.telemetry.curve and not is_loopback_endpoint(cfg.telemetry.pub)


# -- key files ------------------------------------------------------------------------------


def _stat(path: Path, key: str, *, what: str) -> os.stat_result:
    try:
        return path.stat()
    except FileNotFoundError:
        raise ConfigError(f"{key} = {str(path)!r}: no such {what} (`stagehil keys generate --out DIR` writes "
                          "key pairs)") from None
    except OSError as exc:
        raise ConfigError(f"{key} = {str(path)!r}: cannot read it ({exc.strerror})") from None


def _check_owner(path: Path, st: os.stat_result, key: str) -> None:
    if st.st_uid not in (os.geteuid(), 0):
        raise ConfigError(f"{key} = {str(path)!r}: owned by uid {st.st_uid}, not by this user (uid {os.geteuid()}) "
                          f"or root: `chown {os.geteuid()} {path}`")


def _z85(text: bytes | None, path: Path, key: str, *, what: str) -> bytes:
    """A Z85 CURVE key (40 characters encoding 32 bytes), checked."""
    if text is None or not _Z85_KEY.match(text):
        raise ConfigError(f"{key} = {str(path)!r}: its {what} is not a CURVE key (40 Z85 characters); "
                          "use a certificate that `stagehil keys generate` or zmq.auth.create_certificates wrote")
    return text


def _read_certificate(path: Path, key: str) -> tuple[bytes, bytes | None]:
    from zmq.auth import load_certificate

    try:
        public, secret = load_certificate(path)
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{key} = {str(path)!r}: not a ZeroMQ certificate ({exc})") from None
    return _z85(public, path, key, what="public-key"), secret


def load_secret_certificate(path: str | Path, *, key: str) -> tuple[bytes, bytes]:
    """``(public, secret)`` Z85 keys of a secret certificate (``NAME.key_secret``).

    Refused, with ``ConfigError`` naming ``key`` (the config key or option that gave the path)
    and the fix: a file group or other may read or write (``chmod 600``), one owned by another
    user than this one or root, one that is not a certificate, and one whose public key is
    not that of its secret key.
    """
    import zmq

    path = Path(path)
    st = _stat(path, key, what="secret key file")
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{key} = {str(path)!r}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise ConfigError(f"{key} = {str(path)!r}: the secret key can be read or changed by others (mode "
                          f"{mode:03o}): run `chmod 600 {path}`")
    _check_owner(path, st, key)
    public, secret = _read_certificate(path, key)
    secret = _z85(secret, path, key, what="secret-key")
    if zmq.curve_public(secret) != public:
        raise ConfigError(f"{key} = {str(path)!r}: its public-key is not the one of its secret-key "
                          "(an edited file?); generate a new pair")
    return public, secret


def load_public_certificate(path: str | Path, *, key: str) -> bytes:
    """The Z85 public key of a certificate (``NAME.key``; a ``.key_secret`` has one too)."""
    path = Path(path)
    st = _stat(path, key, what="public key file")
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{key} = {str(path)!r}: not a regular file")
    return _read_certificate(path, key)[0]


def load_allow_list(directory: str | Path, *, key: str, allow_empty: bool = False) -> dict[bytes, str]:
    """The allowed client keys: the public key of every ``*.key`` file in ``directory``
    (zmq.auth's convention, as ``load_certificates``), mapped to the file's stem (a name
    for the logs).

    Refused, with ``ConfigError``: a directory, or a key file in it, that group or other can
    write, or owned by another user than this one or root (``chmod go-w``); a secret
    certificate in the directory (the allow-list holds the clients' public keys only);
    a malformed key; an empty allow-list unless ``allow_empty``.
    """
    directory = Path(directory)
    st = _stat(directory, key, what="directory")
    if not stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{key} = {str(directory)!r}: not a directory (the allow-list is a directory of the "
                          "clients' public .key files)")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        raise ConfigError(f"{key} = {str(directory)!r}: others can add keys to the allow-list (mode {mode:03o}): "
                          f"run `chmod go-w {directory}`")
    _check_owner(directory, st, key)
    allowed: dict[bytes, str] = {}
    for path in sorted(directory.iterdir()):
        if path.name.endswith(SECRET_SUFFIX):
            raise ConfigError(f"{key} = {str(directory)!r}: holds the secret certificate {path.name}: an allow-list "
                              "holds only the clients' public .key files; move the secret away (and, if others "
                              "could read it, generate a new pair)")
        if path.suffix != PUBLIC_SUFFIX:
            continue
        fst = _stat(path, key, what="key file")
        fmode = stat.S_IMODE(fst.st_mode)
        if fmode & 0o022:
            raise ConfigError(f"{key}: {path} can be changed by others (mode {fmode:03o}): run `chmod go-w {path}`")
        _check_owner(path, fst, key)
        allowed.setdefault(load_public_certificate(path, key=key), path.stem)
    if not allowed and not allow_empty:
        raise ConfigError(f"{key} = {str(directory)!r}: no client key (*.key) in it, so no client could connect: "
                          "copy the clients' public NAME.key files there (`stagehil keys generate` on each client)")
    return allowed


@dataclass(frozen=True)
class ServerCurve:
    """The daemon's CURVE keys and allow-lists, as loaded and checked at start."""

    public_key: bytes
    secret_key: bytes = field(repr=False)
    command_clients: Mapping[bytes, str]  # Z85 public key -> name (the .key file's stem)
    telemetry_clients: Mapping[bytes, str] | None  # None: the telemetry socket has no CURVE

    def clients_of(self, domain: str) -> Mapping[bytes, str]:
        if domain == COMMAND_DOMAIN:
            return self.command_clients
        if domain == TELEMETRY_DOMAIN and self.telemetry_clients is not None:
            return self.telemetry_clients
        return {}


def load_server_curve(cfg) -> ServerCurve | None:
    """The keys of ``[command]`` and ``[telemetry]`` (paths relative to the config file),
    read and checked; None when the command socket has no CURVE.

    The telemetry allow-list is ``[telemetry] curve_allowed_clients`` (may be empty) plus
    every command client: a client that may command may also watch, and not the reverse.
    """
    if not cfg.command.curve:
        return None
    where = f"{cfg.source}: " if cfg.source else ""
    try:
        public, secret = load_secret_certificate(cfg._resolve(cfg.command.curve_secret_key),
                                                 key="command.curve_secret_key")
        command = load_allow_list(cfg._resolve(cfg.command.curve_allowed_clients), key="command.curve_allowed_clients")
        telemetry = None
        if cfg.telemetry.curve:
            telemetry = {}
            if cfg.telemetry.curve_allowed_clients is not None:
                telemetry = load_allow_list(cfg._resolve(cfg.telemetry.curve_allowed_clients),
                                            key="telemetry.curve_allowed_clients", allow_empty=True)
            telemetry = {**telemetry, **command}
    except ConfigError as exc:
        raise ConfigError(where + str(exc)) from None
    return ServerCurve(public_key=public, secret_key=secret, command_clients=command, telemetry_clients=telemetry)


@dataclass(frozen=True)
class CurveKeys:
    """A client's CURVE keys: its own pair and the daemon's public key (all Z85).

    ``CurveKeys.load("lab-pc.key_secret", "daemon.key")`` reads them from certificate files
    (the secret one checked as the daemon checks its own: mode 600); :meth:`apply` sets them
    on a socket before it connects.
    """

    public_key: bytes
    secret_key: bytes = field(repr=False)
    server_key: bytes

    @classmethod
    def load(cls, key: str | Path, server_key: str | Path) -> "CurveKeys":
        public, secret = load_secret_certificate(key, key="--key")
        return cls(public_key=public, secret_key=secret, server_key=load_public_certificate(server_key, key="--server-key"))

    @classmethod
    def from_options(cls, key: str | Path | None, server_key: str | Path | None) -> "CurveKeys | None":
        """The keys of the command line's ``--key``/``--server-key`` (None without either;
        ``ParameterError`` with one alone)."""
        if key is None and server_key is None:
            return None
        if key is None or server_key is None:
            raise ParameterError("--key and --server-key go together: this client's NAME.key_secret and the "
                                 "daemon's public .key file")
        return cls.load(key, server_key)

    def apply(self, sock) -> None:
        """Make ``sock`` (not yet connected) a CURVE client of the daemon."""
        import zmq

        sock.setsockopt(zmq.CURVE_SERVERKEY, self.server_key)
        sock.setsockopt(zmq.CURVE_PUBLICKEY, self.public_key)
        sock.setsockopt(zmq.CURVE_SECRETKEY, self.secret_key)


# -- generating keys ------------------------------------------------------------------------

_SECRET_BANNER = """#   ****  Generated on {0} by stagehil (pyzmq's certificate format)  ****
#   ZeroMQ CURVE **Secret** Certificate
#   DO NOT PROVIDE THIS FILE TO OTHER USERS nor change its permissions.

"""
_PUBLIC_BANNER = """#   ****  Generated on {0} by stagehil (pyzmq's certificate format)  ****
#   ZeroMQ CURVE Public Certificate
#   Exchange securely, or use a secure mechanism to verify the contents
#   of this file after exchange.

"""


def default_key_name() -> str:
    """This machine's short host name, as a key name (``client`` if it is not a usable one)."""
    name = _socket.gethostname().split(".")[0]
    return name if _NAME.match(name) else "client"


def _write_certificate(path: Path, banner: str, public: bytes, secret: bytes | None, mode: int) -> None:
    """One certificate file in zmq.auth's format, created with ``mode`` (never wider, not
    even for an instant) and never over an existing file."""
    text = banner.format(datetime.now()) + "metadata\ncurve\n" + f'    public-key = "{public.decode()}"\n'
    if secret is not None:
        text += f'    secret-key = "{secret.decode()}"\n'
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, mode)
    try:
        os.fchmod(fd, mode)  # the umask may have narrowed it: a public key is meant to be readable
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def generate_keypair(directory: str | Path, name: str) -> dict[str, Any]:
    """Write a new CURVE key pair as ``DIRECTORY/NAME.key`` (public, mode 644: give it out)
    and ``DIRECTORY/NAME.key_secret`` (both keys, mode 600: keep it), in the ZeroMQ
    certificate format. ``directory`` is created (mode 700) if missing; an existing pair is
    never overwritten (``ParameterError``). Returns ``{"name", "public_key", "public_file",
    "secret_file"}``."""
    import zmq

    if not _NAME.match(name):
        raise ParameterError(f"--name {name!r}: use letters, digits, '.', '_' and '-' (a file name stem, no '/')")
    directory = Path(directory)
    if directory.exists() and not directory.is_dir():
        raise ParameterError(f"--out {directory}: not a directory")
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    public_file, secret_file = directory / f"{name}{PUBLIC_SUFFIX}", directory / f"{name}{SECRET_SUFFIX}"
    for path in (public_file, secret_file):
        if path.exists():
            raise ParameterError(f"{path} exists: a key in use is never overwritten; remove the pair first or "
                                 "choose another --name")
    public, secret = zmq.curve_keypair()
    _write_certificate(secret_file, _SECRET_BANNER, public, secret, 0o600)
    _write_certificate(public_file, _PUBLIC_BANNER, public, None, 0o644)
    return {"name": name, "public_key": public.decode(), "public_file": str(public_file), "secret_file": str(secret_file)}


# -- the daemon's side ---------------------------------------------------------------------


class RefusalLog:
    """Log refused connections without letting a flood fill the journal.

    Each ``(socket, reason, client key)`` is logged once (a warning ``auth.refused``), at most
    ``burst`` new ones per ``interval_s``, and at most ``max_tracked`` remembered; everything
    else is counted, and reported as one ``auth.refused_repeats`` line per interval while
    refusals go on. Called from the ZAP thread and the service's main thread (a lock);
    ``clock`` is replaceable for tests.
    """

    def __init__(self, logger, *, interval_s: float = 60.0, burst: int = 10, max_tracked: int = 1024,
                 clock: Callable[[], float] = time.monotonic):
        self.log, self.interval_s, self.burst, self.max_tracked, self.clock = logger, interval_s, burst, max_tracked, clock
        self._lock = threading.Lock()
        self._seen: set[tuple] = set()
        self.total = 0
        self._suppressed = 0
        self._lines = 0
        self._window_end: float | None = None

    def refused(self, socket: str, reason: str, *, key: str | None = None, peer: str | None = None,
                hint: str = "") -> None:
        with self._lock:
            self._roll(self.clock())
            self.total += 1
            ident = (socket, reason, key)
            if ident in self._seen or self._lines >= self.burst or len(self._seen) >= self.max_tracked:
                self._suppressed += 1
                return
            self._seen.add(ident)
            self._lines += 1
            fields = {"socket": socket, "reason": reason, "hint": hint}
            if key is not None:
                fields["client_key"] = key
            if peer:
                fields["peer"] = peer
            self.log.warning("auth.refused", **fields)

    def tick(self) -> None:
        """Report the repeats of an interval that has ended (call now and then)."""
        with self._lock:
            self._roll(self.clock())

    def _roll(self, now: float) -> None:
        if self._window_end is None:
            self._window_end = now + self.interval_s
            return
        if now < self._window_end:
            return
        if self._suppressed:
            self.log.warning("auth.refused_repeats", attempts=self._suppressed, interval_s=self.interval_s,
                             total=self.total, hint="refusals already logged once (a ZeroMQ client retries about "
                             "ten times a second) or over the log's rate")
        self._suppressed = self._lines = 0
        self._window_end = now + self.interval_s


_HANDSHAKE_REASONS = {
    # libzmq's ZMQ_PROTOCOL_ERROR_* values of a failed handshake the ZAP handler never sees
    "ZMTP_MECHANISM_MISMATCH": ("no CURVE", "the client connected without CURVE: give it its key pair and the "
                                "daemon's public key (stagehil client --key FILE --server-key FILE)"),
    "ZMTP_CRYPTOGRAPHIC": ("bad CURVE handshake", "the client holds another server key than this daemon's "
                           "public key, or is not a CURVE client"),
}


class _AllowList:
    """The ZAP credentials provider (``configure_curve_callback``): is this key allowed on
    this domain? Never raises (pyzmq's handler thread would end: then nobody connects)."""

    def __init__(self, curve: ServerCurve, refusals: RefusalLog, logger, peer: Callable[[], str]):
        self.curve, self.refusals, self.log, self.peer = curve, refusals, logger, peer
        self._welcomed: set[tuple[str, bytes]] = set()

    def callback(self, domain: str, key: bytes) -> bool:
        try:
            socket = SOCKET_OF_DOMAIN.get(domain, domain)
            name = self.curve.clients_of(domain).get(key)
            if name is None:
                hint = ("only clients of [command] curve_allowed_clients may command" if domain == COMMAND_DOMAIN
                        else "not in [telemetry] or [command] curve_allowed_clients")
                self.refusals.refused(socket, "unknown key", key=key.decode("ascii", "replace"), peer=self.peer(),
                                      hint=hint)
                return False
            if (domain, key) not in self._welcomed:  # bounded by the allow-lists
                self._welcomed.add((domain, key))
                self.log.info("auth.client", socket=socket, client=name, peer=self.peer())
            return True
        except Exception:
            return False


class AuthServer:
    """CURVE on the daemon's sockets and their ZAP handler, in the service process.

    :meth:`start` starts pyzmq's ``ThreadAuthenticator`` on ``ctx`` (before any socket binds);
    :meth:`secure` makes a socket a CURVE server in a ZAP domain, fail-closed, and returns the
    monitor socket whose failed handshakes :meth:`drain` logs; :meth:`check` reports repeats
    and raises :class:`AuthenticatorDied` when the handler thread has ended; :meth:`stop`
    undoes all of it. ZAP requests are answered in the handler's thread from sets in memory
    (microseconds each), so request handling in the main thread never waits for them.
    """

    def __init__(self, ctx, curve: ServerCurve, *, logger, refusals: RefusalLog | None = None):
        self.ctx, self.curve, self.log = ctx, curve, logger
        self.refusals = refusals or RefusalLog(logger)
        self._auth = None
        self.monitors: dict[Any, tuple[Any, str]] = {}  # monitor socket -> (its socket, its name)

    def start(self) -> None:
        from zmq.auth.thread import ThreadAuthenticator

        class _Authenticator(ThreadAuthenticator):
            peer = ""

            async def handle_zap_message(self, msg):  # RFC 27: version, request id, domain, address, ...
                self.peer = msg[3].decode("utf-8", "replace") if len(msg) > 3 else ""
                await super().handle_zap_message(msg)

        auth = _Authenticator(self.ctx, log=logging.getLogger("stagehil.zap"))
        provider = _AllowList(self.curve, self.refusals, self.log, lambda: auth.peer)
        auth.configure_curve_callback(COMMAND_DOMAIN, provider)
        if self.curve.telemetry_clients is not None:
            auth.configure_curve_callback(TELEMETRY_DOMAIN, provider)
        auth.start()
        self._auth = auth

    def secure(self, sock, domain: str):
        """``sock`` (not yet bound) a CURVE server of ``domain``; returns its monitor socket."""
        import zmq

        sock.setsockopt(zmq.CURVE_SERVER, 1)
        sock.setsockopt(zmq.CURVE_SECRETKEY, self.curve.secret_key)
        sock.setsockopt(zmq.CURVE_PUBLICKEY, self.curve.public_key)
        sock.setsockopt(zmq.ZAP_DOMAIN, domain.encode())
        sock.setsockopt(zmq.ZAP_ENFORCE_DOMAIN, 1)  # no handler: refuse all (libzmq would admit any key)
        mon = sock.get_monitor_socket(zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL)
        mon.setsockopt(zmq.LINGER, 0)
        self.monitors[mon] = (sock, SOCKET_OF_DOMAIN[domain])
        return mon

    def drain(self, mon) -> None:
        """Log (rate-limited) the failed handshakes waiting on monitor socket ``mon``."""
        import zmq
        from zmq.utils.monitor import recv_monitor_message

        socket = self.monitors[mon][1]
        while True:
            try:
                event = recv_monitor_message(mon, flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            value = int(event.get("value") or 0)
            if int(event["event"]) == zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL:  # value: an errno
                reason = "handshake broken off"
                hint = (f"the connection ended during the handshake ({os.strerror(value) if value else 'no detail'}): "
                        "a client without CURVE or with another server key, or a port scan")
            else:
                reason, hint = "handshake failed", f"ZeroMQ protocol error {value:#x}"
                for name, (r, h) in _HANDSHAKE_REASONS.items():
                    if value == getattr(zmq, f"PROTOCOL_ERROR_{name}", None):
                        reason, hint = r, h
            self.refusals.refused(socket, reason, hint=hint)

    def check(self) -> None:
        """Report repeats that are due; raise :class:`AuthenticatorDied` if the handler ended."""
        self.refusals.tick()
        if self._auth is not None and not self._auth.is_alive():
            raise AuthenticatorDied("the CURVE authentication thread ended: no client could connect any more; "
                                    "the daemon stops (systemd restarts it)")

    def snapshot(self) -> dict:
        """``status.auth``."""
        return {"curve": True, "command_clients": len(self.curve.command_clients),
                "telemetry_clients": None if self.curve.telemetry_clients is None else len(self.curve.telemetry_clients),
                "refused": self.refusals.total}

    def stop(self) -> None:
        """Stop monitoring and the handler (before the context is terminated). Safe twice."""
        for mon, (sock, _) in list(self.monitors.items()):
            try:
                sock.disable_monitor()
            except Exception:
                pass
            mon.close(0)
        self.monitors.clear()
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
