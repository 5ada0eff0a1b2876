"""CURVE authentication (stagehil.wire.auth): key files and their permissions, the loopback rule,
the refusal log, and a real daemon subprocess with CURVE on both sockets, real sockets."""

from __future__ import annotations

import json
import os
import socket
import stat
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import zmq
import zmq.auth

from harness import run_cli, run_cli_at_once
from stagehil.wire import auth, telemetry
from stagehil.wire.auth import AuthServer, CurveKeys, RefusalLog, ServerCurve
from stagehil.wire.client import Client, DaemonTimeout
from stagehil.config import parse_config
from stagehil.errors import ConfigError, ParameterError
from harness import daemon_settings, drain_headers, set_args, stop_daemon, wait_state

# How long a refused client waits for a reply that must not come. A bound, not a measurement:
# a refused handshake never completes, so no reply can arrive however long one waits.
NO_REPLY_S = 3.0
RECV_S = 20.0  # a hang bound for what must arrive


def mode_of(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def keypair(directory: Path, name: str) -> tuple[Path, Path]:
    r = auth.generate_keypair(directory, name)
    return Path(r["public_file"]), Path(r["secret_file"])


class Recorder:
    """A logger that keeps what it is given: (level, event, fields)."""

    def __init__(self):
        self.lines: list[tuple[str, str, dict]] = []

    def warning(self, event, **kw):
        self.lines.append(("warning", event, kw))

    def info(self, event, **kw):
        self.lines.append(("info", event, kw))


# -- key files ------------------------------------------------------------------------------


def test_keys_generate_writes_zmq_certificates_with_the_right_modes(tmp_path):
    out = tmp_path / "keys"
    proc = run_cli("keys", "generate", "--out", str(out), "--name", "lab-pc", "--json")
    assert proc.returncode == 0, proc.stderr
    r = json.loads(proc.stdout)
    public_file, secret_file = Path(r["public_file"]), Path(r["secret_file"])
    assert (public_file.name, secret_file.name) == ("lab-pc.key", "lab-pc.key_secret")
    assert mode_of(secret_file) == 0o600 and mode_of(public_file) == 0o644 and mode_of(out) == 0o700
    # pyzmq's own reader understands both, and the pair is a pair
    public, secret = zmq.auth.load_certificate(secret_file)
    assert zmq.auth.load_certificate(public_file) == (public, None)
    assert zmq.curve_public(secret) == public and public.decode() == r["public_key"]
    assert zmq.auth.load_certificates(out) == {public: True}
    # never overwritten
    before = secret_file.read_bytes()
    again = run_cli("keys", "generate", "--out", str(out), "--name", "lab-pc")
    assert again.returncode == 2 and "exists" in again.stderr and "Traceback" not in again.stderr
    assert secret_file.read_bytes() == before
    # the human form prints the public key and both paths
    other = run_cli("keys", "generate", "--out", str(out), "--name", "scope")
    assert other.returncode == 0 and str(out / "scope.key_secret") in other.stdout and "public key" in other.stdout


def test_generated_secret_is_600_even_under_a_permissive_umask(tmp_path):
    old = os.umask(0)
    try:
        public_file, secret_file = keypair(tmp_path, "wide")
    finally:
        os.umask(old)
    assert mode_of(secret_file) == 0o600 and mode_of(public_file) == 0o644


@pytest.mark.parametrize("name", ["", "../x", "a/b", ".hidden", "x" * 65])
def test_generate_refuses_a_name_that_is_not_a_file_stem(tmp_path, name):
    with pytest.raises(ParameterError, match="--name"):
        auth.generate_keypair(tmp_path, name)


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660, 0o602, 0o700])
def test_a_secret_key_others_can_read_or_change_is_refused_with_the_chmod(tmp_path, mode):
    _, secret_file = keypair(tmp_path, "daemon")
    os.chmod(secret_file, mode)
    if mode == 0o700:  # owner bits only: accepted (execute is odd, not a leak)
        auth.load_secret_certificate(secret_file, key="command.curve_secret_key")
        return
    with pytest.raises(ConfigError, match=rf"chmod 600 {secret_file}") as err:
        auth.load_secret_certificate(secret_file, key="command.curve_secret_key")
    assert "command.curve_secret_key" in str(err.value) and f"{mode:03o}" in str(err.value)


def test_a_client_secret_key_is_checked_the_same(tmp_path):
    _, secret_file = keypair(tmp_path, "client")
    server_public, _ = keypair(tmp_path, "daemon")
    os.chmod(secret_file, 0o644)
    with pytest.raises(ConfigError, match=rf"--key = .*chmod 600 {secret_file}"):
        CurveKeys.load(secret_file, server_public)
    os.chmod(secret_file, 0o600)
    keys = CurveKeys.load(secret_file, server_public)
    assert "secret_key" not in repr(keys) and keys.server_key == zmq.auth.load_certificate(server_public)[0]


def test_a_key_owned_by_another_user_is_refused(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("needs root to give a file away")
    _, secret_file = keypair(tmp_path, "daemon")
    os.chown(secret_file, 54321, -1)
    with pytest.raises(ConfigError, match="owned by uid 54321"):
        auth.load_secret_certificate(secret_file, key="command.curve_secret_key")


@pytest.mark.parametrize(
    "edit, match",
    [
        (lambda t: t.replace("secret-key", "secret-kee"), "secret-key is not a CURVE key"),
        (lambda t: t.replace('public-key = "', 'public-key = "x'), "public-key is not a CURVE key"),
        (lambda t: "just text\n", "not a ZeroMQ certificate"),
    ],
)
def test_a_malformed_secret_certificate_is_refused(tmp_path, edit, match):
    _, secret_file = keypair(tmp_path, "daemon")
    secret_file.write_text(edit(secret_file.read_text()))
    with pytest.raises(ConfigError, match=match):
        auth.load_secret_certificate(secret_file, key="command.curve_secret_key")


def test_a_secret_whose_public_key_was_swapped_is_refused(tmp_path):
    _, secret_file = keypair(tmp_path, "daemon")
    other_public, _ = zmq.curve_keypair()
    text = secret_file.read_text()
    public = zmq.auth.load_certificate(secret_file)[0].decode()
    secret_file.write_text(text.replace(public, other_public.decode()))
    with pytest.raises(ConfigError, match="not the one of its secret-key"):
        auth.load_secret_certificate(secret_file, key="command.curve_secret_key")


def test_a_missing_key_file_says_how_to_make_one(tmp_path):
    with pytest.raises(ConfigError, match="no such secret key file.*stagehil keys generate"):
        auth.load_secret_certificate(tmp_path / "nope.key_secret", key="command.curve_secret_key")


def allow_dir(tmp_path: Path, *names: str) -> tuple[Path, dict]:
    d = tmp_path / "allowed"
    d.mkdir(mode=0o755, exist_ok=True)
    os.chmod(d, 0o755)
    publics = {}
    src = tmp_path / "src"
    for name in names:
        public_file, _ = keypair(src, name)
        (d / public_file.name).write_bytes(public_file.read_bytes())
        os.chmod(d / public_file.name, 0o644)
        publics[name] = zmq.auth.load_certificate(public_file)[0]
    return d, publics


def test_the_allow_list_is_the_key_files_of_a_directory(tmp_path):
    d, publics = allow_dir(tmp_path, "lab-pc", "scope")
    (d / "README").write_text("not a key: ignored\n")
    allowed = auth.load_allow_list(d, key="command.curve_allowed_clients")
    assert allowed == {publics["lab-pc"]: "lab-pc", publics["scope"]: "scope"}
    assert set(allowed) == set(zmq.auth.load_certificates(d))  # the same set pyzmq's own loader finds


@pytest.mark.parametrize("mode", [0o777, 0o775, 0o757, 0o1777])
def test_an_allow_list_directory_others_can_write_is_refused(tmp_path, mode):
    d, _ = allow_dir(tmp_path, "lab-pc")
    os.chmod(d, mode)
    with pytest.raises(ConfigError, match=rf"others can add keys.*chmod go-w {d}"):
        auth.load_allow_list(d, key="command.curve_allowed_clients")


@pytest.mark.parametrize("mode", [0o666, 0o664, 0o646])
def test_an_allowed_key_file_others_can_change_is_refused(tmp_path, mode):
    d, _ = allow_dir(tmp_path, "lab-pc")
    os.chmod(d / "lab-pc.key", mode)
    with pytest.raises(ConfigError, match=rf"chmod go-w {d / 'lab-pc.key'}"):
        auth.load_allow_list(d, key="command.curve_allowed_clients")


def test_an_allow_list_with_a_secret_in_it_or_with_no_key_is_refused(tmp_path):
    d, _ = allow_dir(tmp_path)
    with pytest.raises(ConfigError, match=r"no client key \(\*\.key\)"):
        auth.load_allow_list(d, key="command.curve_allowed_clients")
    assert auth.load_allow_list(d, key="telemetry.curve_allowed_clients", allow_empty=True) == {}
    keypair(d, "oops")
    with pytest.raises(ConfigError, match="holds the secret certificate oops.key_secret"):
        auth.load_allow_list(d, key="command.curve_allowed_clients")


# -- the config and the loopback rule -------------------------------------------------------


@pytest.mark.parametrize(
    "endpoint, loopback",
    [
        ("tcp://127.0.0.1:5556", True),
        ("tcp://127.1.2.3:5556", True),
        ("tcp://[::1]:5556", True),
        ("tcp://[::ffff:127.0.0.1]:5556", True),
        ("ipc:///run/stagehil/cmd", True),
        ("inproc://x", True),
        ("tcp://0.0.0.0:5556", False),
        ("tcp://*:5556", False),
        ("tcp://[::]:5556", False),
        ("tcp://192.168.1.20:5556", False),
        ("tcp://localhost:5556", False),  # a name: resolved at bind time, so not trusted to be loopback
        ("tcp://eth0:5556", False),
    ],
)
def test_which_endpoints_are_loopback(endpoint, loopback):
    assert auth.is_loopback_endpoint(endpoint) is loopback


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"command": {"curve_allowed_clients": "clients"}},
         "curve_allowed_clients is set but curve_secret_key is not"),
        ({"command": {"curve_secret_key": "daemon.key_secret"}},
         "curve_secret_key is set but curve_allowed_clients is not"),
        ({"telemetry": {"curve": True}}, r"telemetry.curve = true needs the daemon's key: set \[command\] curve_secret_key"),
        ({"telemetry": {"curve_allowed_clients": "scopes"}}, "curve_allowed_clients is set but curve is not"),
    ],
)
def test_curve_keys_that_do_not_go_together_are_config_errors(doc, match):
    with pytest.raises(ConfigError, match=match):
        parse_config(doc)


def test_check_exposure_refuses_an_open_command_socket_and_names_the_keys():
    auth.check_exposure(parse_config({}))  # the default: loopback
    auth.check_exposure(parse_config({"command": {"bind": "ipc:///tmp/stagehil-cmd"}}))
    cfg = parse_config({"command": {"bind": "tcp://0.0.0.0:5556"}, "telemetry": {"pub": "tcp://0.0.0.0:5555"}})
    with pytest.raises(ConfigError, match=r"command.bind = 'tcp://0.0.0.0:5556' is not a loopback address.*"
                                          r"set \[command\] curve_secret_key and curve_allowed_clients"):
        auth.check_exposure(cfg)
    assert auth.telemetry_exposed(cfg)  # allowed, and the daemon warns
    open_with_curve = parse_config({"command": {"bind": "tcp://0.0.0.0:5556", "curve_secret_key": "k",
                                                "curve_allowed_clients": "d"}})
    auth.check_exposure(open_with_curve)


def test_key_paths_are_relative_to_the_config_file_and_telemetry_adds_to_the_command_list(tmp_path):
    keypair(tmp_path / "keys", "daemon")
    cmd_dir, cmd_publics = allow_dir(tmp_path, "lab-pc")
    tel_dir = tmp_path / "scopes"
    tel_dir.mkdir(mode=0o755)
    public_file, _ = keypair(tmp_path / "scope-src", "scope")
    (tel_dir / "scope.key").write_bytes(public_file.read_bytes())
    config = tmp_path / "stage.toml"
    config.write_text('[telemetry]\ncurve = true\ncurve_allowed_clients = "scopes"\n\n'
                      '[command]\nbind = "tcp://0.0.0.0:5556"\ncurve_secret_key = "keys/daemon.key_secret"\n'
                      f'curve_allowed_clients = "{cmd_dir.name}"\n')
    from stagehil.config import load_config

    curve = auth.load_server_curve(load_config(config))
    assert curve.command_clients == {cmd_publics["lab-pc"]: "lab-pc"}
    scope = zmq.auth.load_certificate(public_file)[0]
    assert curve.telemetry_clients == {cmd_publics["lab-pc"]: "lab-pc", scope: "scope"}  # commanding implies reading
    assert "secret_key" not in repr(curve)
    assert auth.load_server_curve(parse_config({})) is None


def test_config_check_refuses_a_readable_secret_key_and_an_open_bind_in_one_line(tmp_path, tiny_model):
    keypair(tmp_path / "keys", "daemon")
    cmd_dir, _ = allow_dir(tmp_path, "lab-pc")
    config = str(tiny_model[1])
    open_bind = set_args({"command.bind": "tcp://0.0.0.0:5556"})  # checked, never bound
    curve = open_bind + set_args({"command.curve_secret_key": tmp_path / "keys" / "daemon.key_secret",
                                  "command.curve_allowed_clients": cmd_dir})
    ok, proc = run_cli_at_once(("config", "check", config, *curve), ("config", "check", config, *open_bind))  # both at once
    assert ok.returncode == 0, ok.stderr
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "command.bind = 'tcp://0.0.0.0:5556' is not a loopback address" in proc.stderr
    assert "curve_secret_key" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    os.chmod(tmp_path / "keys" / "daemon.key_secret", 0o644)
    proc = run_cli("config", "check", config, *curve)
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert f"chmod 600 {tmp_path / 'keys' / 'daemon.key_secret'}" in proc.stderr


# -- the refusal log ------------------------------------------------------------------------


def test_refusals_are_logged_once_per_key_and_a_flood_is_one_line_a_minute():
    clock = [0.0]
    rec = Recorder()
    log = RefusalLog(rec, interval_s=60.0, burst=3, max_tracked=100, clock=lambda: clock[0])
    for _ in range(1200):  # one client retrying ten times a second for two minutes
        log.refused("command", "unknown key", key="K1", peer="10.0.0.5")
        clock[0] += 0.1
    assert [e for _, e, _ in rec.lines].count("auth.refused") == 1
    assert rec.lines[0][2] == {"socket": "command", "reason": "unknown key", "hint": "", "client_key": "K1",
                               "peer": "10.0.0.5"}
    repeats = [kw for _, e, kw in rec.lines if e == "auth.refused_repeats"]
    assert 1 <= len(repeats) <= 2 and sum(r["attempts"] for r in repeats) <= 1199  # a line a minute at most
    assert log.total == 1200
    # many new keys at once: `burst` lines, the rest counted
    rec.lines.clear()
    clock[0] += 120.0
    log.tick()
    rec.lines.clear()
    for i in range(50):
        log.refused("command", "unknown key", key=f"N{i}")
    assert [e for _, e, _ in rec.lines] == ["auth.refused"] * 3
    clock[0] += 61.0
    log.tick()
    assert rec.lines[-1][1] == "auth.refused_repeats" and rec.lines[-1][2]["attempts"] == 47
    log.tick()  # nothing new: nothing logged
    assert rec.lines[-1][1] == "auth.refused_repeats" and len(rec.lines) == 4


def test_the_memory_of_refused_keys_is_bounded():
    rec = Recorder()
    log = RefusalLog(rec, burst=10**9, max_tracked=10, clock=lambda: 0.0)
    for i in range(1000):
        log.refused("command", "unknown key", key=f"K{i}")
    assert len(log._seen) == 10 and len(rec.lines) == 10 and log.total == 1000


# -- the ZAP handler in process: fail closed -------------------------------------------------


def test_the_zap_handler_admits_allowed_keys_and_without_it_nobody_connects(tmp_path):
    _, server_secret = keypair(tmp_path / "srv", "daemon")
    server_public, secret = auth.load_secret_certificate(server_secret, key="k")
    d, publics = allow_dir(tmp_path, "lab-pc")
    client_secret = tmp_path / "src" / "lab-pc.key_secret"
    curve = ServerCurve(public_key=server_public, secret_key=secret,
                        command_clients=auth.load_allow_list(d, key="k"), telemetry_clients=None)
    ctx = zmq.Context()
    rec = Recorder()
    server = AuthServer(ctx, curve, logger=rec)
    rep = ctx.socket(zmq.REP)
    rep.setsockopt(zmq.LINGER, 0)
    try:
        server.start()
        mon = server.secure(rep, auth.COMMAND_DOMAIN)
        port = rep.bind_to_random_port("tcp://127.0.0.1")
        keys = CurveKeys(*auth.load_secret_certificate(client_secret, key="k"), server_key=server_public)

        def ask(*clients) -> list[bytes | None]:
            """A ping from each client (its keys, None: no CURVE), a REQ socket each, all sent at
            once; the server answers each ping that reaches it within NO_REPLY_S. The replies,
            None for a client whose ping never reached the server."""
            reqs = []
            for i, keys in enumerate(clients):
                req = ctx.socket(zmq.REQ)
                req.setsockopt(zmq.LINGER, 0)
                if keys is not None:
                    keys.apply(req)
                req.connect(f"tcp://127.0.0.1:{port}")
                req.send(b"%d:ping" % i)
                reqs.append(req)
            try:
                served, deadline = set(), time.monotonic() + NO_REPLY_S
                while len(served) < len(reqs) and (left := deadline - time.monotonic()) > 0:
                    if not rep.poll(max(1, int(left * 1000))):
                        break
                    msg = rep.recv()
                    rep.send(msg + b"-pong")
                    served.add(int(msg.split(b":", 1)[0]))
                return [req.recv().split(b":", 1)[1] if i in served and req.poll(int(RECV_S * 1000)) else None
                        for i, req in enumerate(reqs)]
            finally:
                for req in reqs:
                    req.close(0)

        assert ask(keys) == [b"ping-pong"]
        stranger = CurveKeys(*zmq.curve_keypair(), server_key=server_public)
        assert ask(stranger, None) == [None, None]  # an unknown key, and no CURVE: at once
        server.drain(mon)
        refused = [kw for _, e, kw in rec.lines if e == "auth.refused"]
        assert {r["reason"] for r in refused} >= {"unknown key"}
        assert any(r.get("client_key") == stranger.public_key.decode() for r in refused)
        server.check()  # alive
        server._auth.stop()  # the handler thread ends: libzmq must now refuse even an allowed key
        with pytest.raises(auth.AuthenticatorDied):
            server.check()
        assert ask(keys) == [None]
    finally:
        server.stop()
        rep.close(0)
        ctx.term()


def test_with_curve_on_commands_only_a_plain_subscriber_still_gets_telemetry():
    """``[telemetry] curve = false`` next to a CURVE command socket: the ZAP handler in the same
    context must not stand in the way of the plain PUB (it has no ZAP domain)."""
    public, secret = zmq.curve_keypair()
    ctx = zmq.Context()
    server = AuthServer(ctx, ServerCurve(public, secret, {zmq.curve_keypair()[0]: "x"}, None), logger=Recorder())
    rep, pub, sub = ctx.socket(zmq.REP), ctx.socket(zmq.PUB), ctx.socket(zmq.SUB)
    try:
        server.start()
        server.secure(rep, auth.COMMAND_DOMAIN)
        rep.bind_to_random_port("tcp://127.0.0.1")
        port = pub.bind_to_random_port("tcp://127.0.0.1")
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(f"tcp://127.0.0.1:{port}")
        deadline = time.monotonic() + RECV_S
        while time.monotonic() < deadline:
            pub.send(b"tel")
            if sub.poll(50):
                break
        assert sub.recv() == b"tel"
    finally:
        server.stop()
        for s in (rep, pub, sub):
            s.close(0)
        ctx.term()


# -- a real daemon with CURVE on both sockets ------------------------------------------------


@pytest.fixture(scope="module")
def curve_daemon(kp_config, spawn_daemon, tmp_path_factory):
    """A daemon whose command socket is on 0.0.0.0 with CURVE, and whose telemetry has CURVE:
    `lab` (made with `stagehil keys generate`) may command, `scope` may only subscribe,
    `intruder` is a valid key pair in no allow-list."""
    base = tmp_path_factory.mktemp("curve")
    keys_dir = base / "keys"
    keypair(keys_dir, "daemon")
    proc = run_cli("keys", "generate", "--out", str(base / "lab-pc"), "--name", "lab", "--json")
    assert proc.returncode == 0, proc.stderr
    lab = json.loads(proc.stdout)
    _, scope_secret = keypair(base / "scope-pc", "scope")
    _, intruder_secret = keypair(base / "intruder-pc", "intruder")
    for d, public in (("commanders", Path(lab["public_file"])), ("watchers", base / "scope-pc" / "scope.key")):
        (base / d).mkdir(mode=0o755)
        (base / d / public.name).write_bytes(public.read_bytes())  # the admin copies the client's public key
    settings = daemon_settings(seed=37, **{
        "command.bind": "tcp://0.0.0.0:0", "command.curve_secret_key": str(keys_dir / "daemon.key_secret"),
        "command.curve_allowed_clients": str(base / "commanders"),
        "telemetry.curve": True, "telemetry.curve_allowed_clients": str(base / "watchers")})
    server_key = keys_dir / "daemon.key"
    keys = {"lab": CurveKeys.load(lab["secret_file"], server_key), "scope": CurveKeys.load(scope_secret, server_key),
            "intruder": CurveKeys.load(intruder_secret, server_key)}
    keys["wrong_server"] = CurveKeys(keys["lab"].public_key, keys["lab"].secret_key, server_key=keys["intruder"].public_key)
    d = spawn_daemon(kp_config[1], base, settings, curve=keys["lab"])
    d["keys"] = keys
    d["base"] = base  # the key pairs' directories (the daemon's config is the session's stage model's)
    yield d
    stop_daemon(d)


def subscriber(d, keys: CurveKeys | None):
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, telemetry.TOPIC_TEL)
    if keys is not None:
        keys.apply(sub)
    sub.connect(d["pub"])
    return sub


def tel_batches(subs: dict, seconds: float) -> dict:
    """``tel`` batches each subscriber of ``subs`` (name: socket) received within the same
    ``seconds``, all of them polled together (each receive bounded)."""
    poller = zmq.Poller()
    for sub in subs.values():
        poller.register(sub, zmq.POLLIN)
    got, end = dict.fromkeys(subs, 0), time.monotonic() + seconds
    while time.monotonic() < end:
        ready = dict(poller.poll(100))
        for name, sub in subs.items():
            if sub in ready and sub.recv_multipart()[0] == telemetry.TOPIC_TEL:
                got[name] += 1
    return got


def test_an_allowed_client_commands_and_streams(curve_daemon):
    c = curve_daemon["client"]
    s = c.status()
    assert s.state == "idle" and s.telemetry.curve is True
    assert s.auth.curve is True and s.auth.command_clients == 1 and s.auth.telemetry_clients == 2
    assert c.load_builtin("paper-triangle", duration_s=5.0).reference.name == "paper-triangle"
    k_start = c.start().k_start
    rows, missed = c.telemetry(seconds=120.0, until_k=k_start + 5_000)  # curve found from status
    assert len(rows) > 1_000 and missed == 0 and "e_um" in rows
    c.stop()
    wait_state(c, "idle")
    # the command line, with the key files
    common = ["client", "--command", curve_daemon["cmd"], "--telemetry", curve_daemon["pub"],
              "--key", str(curve_daemon["base"] / "lab-pc" / "lab.key_secret"),
              "--server-key", str(curve_daemon["base"] / "keys" / "daemon.key")]
    status, stream, half = run_cli_at_once(  # three clients at once
        (*common, "--json", "status"), (*common, "--json", "stream", "--seconds", "1"),
        ("client", "--command", curve_daemon["cmd"], "--key", common[common.index("--key") + 1], "status"))
    assert status.returncode == 0 and json.loads(status.stdout)["state"] == "idle", status.stderr
    assert stream.returncode == 0 and json.loads(stream.stdout)["rows"] > 0, stream.stderr
    assert half.returncode == 2 and "--key and --server-key go together" in half.stderr


def refused_request(d, keys: CurveKeys | None, cmd: str, args: dict):
    """``cmd`` from a client with ``keys`` (None: without CURVE), of its own; raises DaemonTimeout
    when no reply comes within NO_REPLY_S, as for a refused client."""
    with Client(d["cmd"], d["pub"], timeout_s=NO_REPLY_S, curve=keys) as bad:
        return bad.request(cmd, args)


def test_refused_clients_get_no_reply_and_change_nothing_while_telemetry_flows(curve_daemon):
    c, keys = curve_daemon["client"], curve_daemon["keys"]
    c.load_builtin("triangle:low=5,high=20", duration_s=2.0)
    before = c.status()
    assert before.state == "idle" and before.reference.name == "triangle:low=5,high=20"
    sub = subscriber(curve_daemon, keys["lab"])
    headers: list = []
    attempts = [
        ("intruder", keys["intruder"], "estop", {}),
        ("intruder", keys["intruder"], "load_reference", {"builtin": "paper-triangle"}),
        ("no CURVE", None, "estop", {}),
        ("no CURVE", None, "load_reference", {"builtin": "paper-triangle"}),
        ("telemetry-only key", keys["scope"], "estop", {}),
        ("wrong server key", keys["wrong_server"], "estop", {}),
    ]
    try:
        deadline = time.monotonic() + RECV_S
        while not headers and time.monotonic() < deadline:  # the subscription is live
            sub.poll(100)
            drain_headers(sub, headers)
        assert headers, "the allowed subscriber got no telemetry"
        # Every refused client at once, each in a thread of its own (a client of its own), each
        # waiting NO_REPLY_S for the reply that must not come; the allowed client is served and
        # the telemetry drained meanwhile.
        with ThreadPoolExecutor(len(attempts)) as pool:
            pending = {pool.submit(refused_request, curve_daemon, k, cmd, args): who for who, k, cmd, args in attempts}
            while not all(f.done() for f in pending):
                drain_headers(sub, headers)
                assert c.status().state == "idle"  # the allowed client is served meanwhile
                time.sleep(0.05)
        for f, who in pending.items():
            assert isinstance(f.exception(), DaemonTimeout), (who, f.exception() or f.result())  # no reply
        drain_headers(sub, headers)
        assert c.status().state == "idle"
        for _ in range(20):
            sub.poll(int(RECV_S * 1000))
            drain_headers(sub, headers)
    finally:
        sub.close(0)
    after = c.status()
    assert after.state == "idle" and after.fault is None and after.fault_cause is None
    assert after.reference == before.reference
    assert after.controller.name == before.controller.name
    assert len(headers) > 10
    assert sum(telemetry.gap_between(a, b) for a, b in zip(headers, headers[1:])) == 0  # no telemetry gap
    # each refused key is logged once, however often its client retried; the rest are counted
    events = [json.loads(line) for line in curve_daemon["log"].read_text().splitlines() if line.startswith("{")]
    refused = [e for e in events if e["event"] == "auth.refused"]
    intruder = keys["intruder"].public_key.decode()
    assert [e["socket"] for e in refused if e.get("client_key") == intruder] == ["command"]
    scope = keys["scope"].public_key.decode()
    assert [e["hint"] for e in refused if e.get("client_key") == scope] == [
        "only clients of [command] curve_allowed_clients may command"]
    assert {e["reason"] for e in refused} >= {"unknown key"}
    assert after.auth.refused >= 4 and after.auth.refused >= len(refused)


def test_telemetry_only_allowed_subscribers_receive_it(curve_daemon):
    keys = curve_daemon["keys"]
    subs = {name: subscriber(curve_daemon, k) for name, k in
            (("scope", keys["scope"]), ("lab", keys["lab"]), ("intruder", keys["intruder"]), ("plain", None),
             ("wrong_server", keys["wrong_server"]))}
    try:
        got = tel_batches(subs, NO_REPLY_S)  # every one watched for NO_REPLY_S, at the same time
    finally:
        for sub in subs.values():
            sub.close(0)
    assert got["scope"] > 0 and got["lab"] > 0, got
    assert got["intruder"] == 0 and got["plain"] == 0 and got["wrong_server"] == 0, got
    # and the telemetry-only key through the client API: it subscribes, and asks nothing
    with Client(curve_daemon["cmd"], curve_daemon["pub"], timeout_s=NO_REPLY_S, curve=keys["scope"],
                telemetry_curve=True) as scope:
        rows, missed = scope.telemetry(seconds=RECV_S, until_k=0)
        assert len(rows) > 0 and "y_um" in rows
    with pytest.raises(ParameterError, match="telemetry_curve=True needs curve"):
        Client(curve_daemon["cmd"], telemetry_curve=True)


def test_the_pyzmq_client_of_the_protocol_doc_works_against_a_curve_daemon(curve_daemon, tmp_path):
    """The Authentication example in docs/protocol.md, with nothing but pyzmq, as a script."""
    import re
    import subprocess
    import sys

    from harness import ROOT

    doc = (ROOT / "docs" / "protocol.md").read_text()
    code = re.search(r"## Authentication\n.*?```python\n(.*?)```", doc, re.S).group(1)
    base = curve_daemon["base"]
    for old, new in (('"lab-pc.key_secret"', repr(str(base / "lab-pc" / "lab.key_secret"))),
                     ('"daemon.key"', repr(str(base / "keys" / "daemon.key"))),
                     ("tcp://stage-pc:5556", curve_daemon["cmd"]), ("tcp://stage-pc:5555", curve_daemon["pub"])):
        assert old in code, old
        code = code.replace(old, new)
    script = tmp_path / "curve_client.py"
    script.write_text(code)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "state: idle" in proc.stdout and re.search(r"batch: \d+", proc.stdout), proc.stdout


def test_an_open_bind_without_curve_exits_2_before_binding(tiny_model, tmp_path):
    # Hold a port: a daemon that tried to bind it would say "address already in use" instead.
    with socket.socket() as holder:
        holder.bind(("0.0.0.0", 0))
        holder.listen(1)
        cmd_port = holder.getsockname()[1]
        settings = daemon_settings(seed=43, **{"command.bind": f"tcp://0.0.0.0:{cmd_port}"})
        proc = run_cli("run", "--config", str(tiny_model[1]), *set_args(settings), timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert f"command.bind = 'tcp://0.0.0.0:{cmd_port}' is not a loopback address" in lines[0]
    assert "set [command] curve_secret_key and curve_allowed_clients" in lines[0]
    assert "already in use" not in proc.stderr


def test_run_refuses_a_secret_key_others_can_read(tiny_model, tmp_path):
    keypair(tmp_path / "keys", "daemon")
    cmd_dir, _ = allow_dir(tmp_path, "lab-pc")
    settings = daemon_settings(seed=47, **{"command.curve_secret_key": str(tmp_path / "keys" / "daemon.key_secret"),
                                           "command.curve_allowed_clients": str(cmd_dir)})
    os.chmod(tmp_path / "keys" / "daemon.key_secret", 0o644)
    proc = run_cli("run", "--config", str(tiny_model[1]), *set_args(settings), timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert f"chmod 600 {tmp_path / 'keys' / 'daemon.key_secret'}" in proc.stderr
    assert len([line for line in proc.stderr.splitlines() if line.strip()]) == 1


def test_sigterm_ends_a_curve_daemon_cleanly(curve_daemon):
    import signal

    proc = curve_daemon["proc"]
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=30) == 0
    assert "daemon.stopped" in curve_daemon["log"].read_text()
