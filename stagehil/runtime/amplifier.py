"""The serial piezo amplifier protocol, its errors, and amplifier discovery.

A DAQ-driven piezo loop has a second piece of hardware between the card and the stack: the
amplifier. A Thorlabs MDT69xB, for example, outputs ``setpoint + G x EXT``: its own serial
(or front-knob) setpoint plus the gain times the DAQ's analog output. The loop only drives
EXT, so the daemon must also know the amplifier's setpoint (an offset the loop's model does
not contain), its limit switch (which sets G), and put it in its safe state when the loop
does. That is what an ``Amplifier`` does; it is never on the loop's hot path (a serial reply
takes milliseconds and a timeout a second), only at start, at stop, on faults and at a slow
status rate, from the daemon's service process (``stagehil.daemon.amplifier``).

Every amplifier driver registers its class under the ``stagehil.amplifiers`` entry-point
group, as DAQ drivers do under ``stagehil.drivers``::

    [project.entry-points."stagehil.amplifiers"]
    mdt69x = "stagehil_mdt69x:Mdt69xAmplifier"

Lifecycle, as for DAQ drivers (``stagehil.runtime.daq``):

- constructed from its validated ``Options``: no I/O at all; ``check_limits`` compares the
  options with the loop's limits, still without I/O (``stagehil config check`` runs it);
- ``open()``: the link brought up and the amplifier in a known, safe state (its own
  setpoints at 0 V), its identity and hardware limits read;
- ``prepare_for_run(limits)``: the hardware clamp set below the loop's limit, the offset set
  to 0 V and verified, the hardware checked against the config (gain, range);
- ``status()``: a small JSON-able dict, read from the hardware;
- ``safe_state()`` and ``close()`` are legal in every state, half-open included:
  ``safe_state`` reconnects if it must, and raises only when the amplifier could not be
  made to confirm it; ``close`` never does I/O that can block and never raises.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import metadata
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import pydantic

from stagehil.runtime.daq import load_registered, registered, validate_options
from stagehil.errors import DriverError, DriverNotFoundError, UnavailableError

if TYPE_CHECKING:
    from stagehil.config import Config

ENTRY_POINT_GROUP = "stagehil.amplifiers"

__all__ = [
    "ENTRY_POINT_GROUP", "Amplifier", "AmplifierError", "AmplifierTimeout", "AmplifierCommandError",
    "AmplifierProtocolError", "AmplifierMismatchError", "AmplifierUnavailableError", "RunLimits",
    "available_amplifiers", "amplifier_class", "create_amplifier", "check_amplifier_config",
    "amplifier_safe_state", "run_simulator",
]


# -- errors ------------------------------------------------------------------------------------


class AmplifierError(DriverError):
    """The amplifier failed, or the link to it did (an ``OSError``, as every driver error)."""


class AmplifierTimeout(AmplifierError, TimeoutError):
    """The amplifier sent nothing back within the driver's timeout: off, unplugged, another
    device on the port, or a link so slow that the timeout must be raised."""


class AmplifierCommandError(AmplifierError):
    """The amplifier refused a command (``CMD_NOT_DEFINED``, or ``!`` for a bad argument):
    another model or firmware than the driver expects, or a value it does not accept."""

    def __init__(self, message: str, *, command: str = "", reply: str = ""):
        super().__init__(message)
        self.command = command
        self.reply = reply


class AmplifierProtocolError(AmplifierError):
    """A reply that is not what the protocol says: noise bytes (a wrong baud rate, a bad
    cable), no prompt, or a value that does not parse."""


class AmplifierMismatchError(AmplifierError, ValueError):
    """The amplifier works, but its hardware disagrees with the configuration (its model,
    limit switch, gain or limits). Restarting cannot fix it until someone changes one or the
    other, so the daemon exits with the "do not restart" code (it is a ``ValueError``)."""


class AmplifierUnavailableError(AmplifierError, UnavailableError):
    """The amplifier's port exists but this process cannot have it: another process holds
    it (a running daemon) or the permissions refuse it."""


# -- the protocol ------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RunLimits:
    """What the loop may command, as the amplifier must honour it.

    ``u_min_v``, ``u_max_v``: the loop's piezo-voltage range (``[safety]``);
    ``amplifier_gain``: piezo volts per DAQ volt (``[io]``), which the amplifier's own gain
    must match for the loop's model of the stage to hold.
    """

    u_min_v: float
    u_max_v: float
    amplifier_gain: float

    @classmethod
    def from_config(cls, cfg: "Config") -> "RunLimits":
        return cls(u_min_v=cfg.safety.u_min_v, u_max_v=cfg.safety.u_max_v, amplifier_gain=cfg.io.amplifier_gain)


@runtime_checkable
class Amplifier(Protocol):
    """The protocol every amplifier driver implements (see the module's lifecycle).

    ``status()`` returns at least ``model``, ``firmware``, ``limit_v`` (the limit switch),
    ``channels`` (per channel used: ``output_v`` as measured, ``min_v``, ``max_v``) and
    ``warnings`` (a list of strings: what the driver saw that the operator should know, e.g.
    a clamp changed from the front panel). A class may also offer ``simulator_main(argv) ->
    int``: a simulated unit for ``stagehil sim-amplifier`` (:func:`run_simulator`).
    """

    Options: ClassVar[type[pydantic.BaseModel]]

    def device_id(self) -> str: ...

    def check_limits(self, limits: RunLimits) -> None: ...

    def open(self) -> None: ...

    def prepare_for_run(self, limits: RunLimits, *, verify_output: bool = True) -> dict: ...

    def status(self) -> dict: ...

    def safe_state(self) -> None: ...

    def close(self) -> None: ...


# -- discovery ---------------------------------------------------------------------------------


def available_amplifiers() -> dict[str, metadata.EntryPoint]:
    """Registered amplifier drivers by name, from the ``stagehil.amplifiers`` entry-point group."""
    return registered(ENTRY_POINT_GROUP)


def amplifier_class(name: str) -> type:
    """Load the amplifier driver class registered as ``name``."""
    return load_registered(ENTRY_POINT_GROUP, name, what="amplifier driver", key="[amplifier] name")


def create_amplifier(name: str, options: dict[str, Any] | None = None) -> Amplifier:
    """Construct the amplifier driver ``name`` with validated ``options``. Does no I/O."""
    cls = amplifier_class(name)
    opts = validate_options(cls.Options, options or {}, where="amplifier.options")
    return cls(opts)


def check_amplifier_config(cfg: "Config") -> Amplifier | None:
    """The configured amplifier, constructed (``[amplifier.options]`` validated) and its
    options checked against ``[safety]`` and ``[io]``, without any I/O; None when the config
    has no ``[amplifier]``. Raises ``ConfigError`` naming the key (``DriverNotFoundError``
    for an unknown name)."""
    if cfg.amplifier is None:
        return None
    amp = create_amplifier(cfg.amplifier.name, cfg.amplifier.options)
    amp.check_limits(RunLimits.from_config(cfg))
    return amp


def amplifier_safe_state(cfg: "Config") -> dict | None:
    """``stagehil safe-state`` for the amplifier: connect, put it in its safe state, close.

    None when the config has no ``[amplifier]``; else ``{"name", "port"}``. Raises the
    driver's error when the amplifier could not be made safe (it says why: no reply, the
    port held by a running daemon, ...). Works on an amplifier that does not match the
    config (another model, another limit switch): the safe state does not need it to.
    """
    if cfg.amplifier is None:
        return None
    amp = create_amplifier(cfg.amplifier.name, cfg.amplifier.options)
    try:
        amp.safe_state()
    finally:
        amp.close()
    return {"name": cfg.amplifier.name, "port": amp.device_id()}


def run_simulator(name: str, argv: list[str]) -> int:
    """``stagehil sim-amplifier``: the simulated unit that amplifier driver ``name`` ships,
    served until SIGINT or SIGTERM (its ``simulator_main(argv)``). Returns the exit code."""
    cls = amplifier_class(name)
    main = getattr(cls, "simulator_main", None)
    if main is None:
        raise DriverNotFoundError(f"amplifier driver {name!r} ships no simulator (no simulator_main)")
    return int(main(list(argv)))
