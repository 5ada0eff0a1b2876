"""Before the daemon touches a stage: the whole config checked, and the stage claimed.

``stagehil config check`` and ``stagehil run`` call the same :func:`check_config`, so a
config that passes the check does not fail at start for a reason the check could have seen.
:class:`DeviceLock` makes it one daemon per driver instance: it is taken before the sockets
are bound and long before the loop process opens the driver, so a second daemon on the same
stage exits at once, naming the daemon that holds it, and never drives the outputs.
"""

from __future__ import annotations

import errno
import hashlib
import os
import socket
import struct
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from stagehil.config import Config
from stagehil.errors import ConfigError, ParameterError, UnavailableError

if TYPE_CHECKING:
    from stagehil.wire.auth import ServerCurve


@dataclass(frozen=True)
class CheckedConfig:
    """What :func:`check_config` found: the stage lock's name, the model file, the controller,
    and the CURVE keys and allow-lists (None without ``[command] curve_secret_key``)."""

    cfg: Config
    device: str
    model_path: str | None
    controller: str
    curve: "ServerCurve | None" = field(default=None, repr=False)


def check_config(cfg: Config) -> CheckedConfig:
    """Everything ``stagehil run`` needs from ``cfg``, checked without any I/O on the stage.

    - ``[driver]``: the driver is registered and its options validate; the loop period is
      not shorter than the driver's ``min_period_s``;
    - ``[amplifier]``, if any: the amplifier driver is registered, its options validate,
      and they fit ``[safety]`` and ``[io]`` (``stagehil.runtime.amplifier.check_amplifier_config``);
    - ``[model]``: the model file, if there is one, loads (a defective file is an error);
    - ``[controller]``: the name is known, the parameters validate, and the controller can be
      built for this loop and model (one that inverts the model needs a model, and a
      monotone one);
    - addresses (``[command] bind``, ``[telemetry] pub``) were checked when the config loaded;
      here, first: a command socket on a non-loopback address needs CURVE, and the key files
      of ``[command]`` and ``[telemetry]`` are read and their permissions checked
      (``stagehil.wire.auth``: a secret key others can read is refused).

    Imports every controller module (numba kernels loaded or compiled), which the daemon
    needs done before it says it is ready anyway. Raises :class:`ConfigError` (or the
    driver's ``DriverNotFoundError``) naming the key and how to fix it.
    """
    from stagehil.runtime.amplifier import check_amplifier_config
    from stagehil.runtime.rig import Rig
    from stagehil.runtime.stagefile import load_stage_model_if_any
    from stagehil.wire.auth import check_exposure, load_server_curve

    check_exposure(cfg)
    curve = load_server_curve(cfg)
    where = f"{cfg.source}: " if cfg.source else ""
    rig = Rig(cfg)  # validates [driver.options]; no I/O
    caps = rig.caps
    if caps.min_period_s and cfg.period_s < caps.min_period_s * (1 - 1e-9):
        raise ConfigError(
            f"{where}loop.rate_hz: {cfg.loop.rate_hz:g} Hz is faster than driver {cfg.driver.name!r} can serve "
            f"(at most {1 / caps.min_period_s:g} Hz); lower [loop] rate_hz"
        )
    check_amplifier_config(cfg)  # no I/O: the amplifier is connected when the daemon starts
    model = load_stage_model_if_any(cfg.model_path)
    try:
        rig.use(stage=model)  # the loop process's controller and cycle, built as it builds them
    except ParameterError as exc:
        hint = ""
        if model is None and "needs a KP model" in str(exc):
            hint = f" (there is no file at {cfg.model_path})"
        raise ConfigError(f"{where}controller: {exc}{hint}") from None
    return CheckedConfig(cfg=cfg, device=rig.device, model_path=str(cfg.model_path) if model is not None else None,
                         controller=cfg.controller.name, curve=curve)


def stage_claim(cfg: Config) -> "DeviceLock":
    """The (not yet acquired) claim on the stage ``cfg`` drives: named after the rig's device
    (``daq.device_key``), in the scope of simulated stages when the driver says it simulates
    one (``Capabilities.simulated``). From the ``[driver]`` section alone (a rig of the driver
    alone, no I/O): cheap, so a second daemon learns the stage is taken before any heavy import."""
    from stagehil.runtime.rig import Rig

    rig = Rig(cfg)
    return DeviceLock(rig.device, simulated=rig.driver.capabilities().simulated)


SIM_SCOPE_ENV = "STAGEHIL_SIM_SCOPE"
"""The environment variable naming the scope of the claims on *simulated* stages (unset: one
scope, machine-wide). A test session sets it for itself and its subprocesses, so that its
daemons on config/sim.toml's stage do not collide with the one `make run` serves; a claim on
real hardware ignores it."""


class DeviceLock:
    """An exclusive claim on one stage, held for the life of the process.

    The claim is an abstract-namespace Unix socket named after the device (Linux; no file to
    leave behind or to make writable in a sandbox): only one process can bind a name, and the
    kernel releases it when the process ends, however it ends. A second claimant connects to
    the holder to learn its pid (``SO_PEERCRED``) and reports it.

    Real hardware is claimed machine-wide, whatever the environment says: a card is one card.
    A simulated stage (``simulated``) exists only inside the daemon that simulates it, so two
    of them never share anything physical; its claim is made in the scope ``$STAGEHIL_SIM_SCOPE``
    names (:data:`SIM_SCOPE_ENV`; unset or empty: the machine-wide one), and within one scope
    a second daemon on the same simulated stage is refused as on real hardware.
    """

    PREFIX = "stagehil/device/"
    SIM_PREFIX = "stagehil/sim-scope/"

    def __init__(self, device: str, *, simulated: bool = False, scope: str | None = None):
        self.device = device
        self.scope = (os.environ.get(SIM_SCOPE_ENV, "") if scope is None else scope) if simulated else ""
        name = self.PREFIX + device
        if self.scope:
            name = f"{self.SIM_PREFIX}{self.scope}/{device}"
        if len(name) > 100:  # an abstract socket name has at most 107 bytes
            name = self.PREFIX + hashlib.sha256(name.encode()).hexdigest()
        self._address = "\0" + name
        self._sock: socket.socket | None = None

    def acquire(self) -> "DeviceLock":
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            sock.bind(self._address)
            sock.listen(8)
        except OSError as exc:
            sock.close()
            if exc.errno != errno.EADDRINUSE:
                raise UnavailableError(f"cannot claim stage {self.device!r}: {exc}") from None
            scope = f" (simulated, in the scope ${SIM_SCOPE_ENV} = {self.scope!r})" if self.scope else ""
            raise UnavailableError(
                f"stage {self.device!r}{scope} is already driven by another stagehil daemon{self._holder()}; "
                "one daemon per stage: stop that one first (systemctl stop stagehil, or Ctrl-C), "
                "or point this config at another stage"
            ) from None
        self._sock = sock
        return self

    def _holder(self) -> str:
        """`` (pid N: its command line)`` of the process holding the claim, or '' if unknown."""
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC) as probe:
                probe.settimeout(0.5)
                probe.connect(self._address)
                pid, _, _ = struct.unpack("3i", probe.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, 12))
        except OSError:
            return ""
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmdline = " ".join(a.decode(errors="replace") for a in f.read().split(b"\0") if a)
        except OSError:
            cmdline = ""
        return f" (pid {pid}: {cmdline})" if cmdline else f" (pid {pid})"

    def release(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "DeviceLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def die_with_parent(parent_pid: int, signum: int) -> bool:
    """Ask the kernel to send ``signum`` to this process when its parent ends (Linux
    ``PR_SET_PDEATHSIG``), whatever ends it, SIGKILL included. Returns False when the parent
    is already gone (then the caller should end at once)."""
    import ctypes
    import ctypes.util

    PR_SET_PDEATHSIG = 1
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
    except OSError:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, int(signum), 0, 0, 0)
    return os.getppid() == parent_pid  # the parent may have died before the call


def keep_off_cpus(cpus: set[int]) -> set[int] | None:
    """Move every thread of this process (those that libraries started too: ZeroMQ's I/O
    threads, OpenBLAS's workers) off ``cpus``, the loop's, when other CPUs are allowed.
    Affinity is a per-thread setting, and a thread a library started earlier does not follow
    the main thread's. Returns the CPUs the process now uses, None when it left them as they
    were (no other CPU, or the OS refused)."""
    try:
        allowed = os.sched_getaffinity(0)
        others = allowed - set(cpus)
        if not others or not cpus or set(cpus) >= allowed:
            return None
        for tid in os.listdir("/proc/self/task"):
            os.sched_setaffinity(int(tid), others)
        return others
    except (AttributeError, OSError, ValueError):
        return None
