"""The DAQ driver protocol, its capabilities record, and driver discovery.

Every driver (the simulated stage, the PCI-1710 card, a third party's) implements
``DaqDriver`` and registers its class under the ``stagehil.drivers`` entry-point group::

    [project.entry-points."stagehil.drivers"]
    mycard = "mypackage:MyCardDriver"

Lifecycle, as in ros2_control's hardware interfaces:

- constructed: options validated, no I/O at all;
- ``open(period_s, ai_channels, ao_channels)``: hardware brought up, inputs readable,
  outputs at their safe value;
- ``read`` / ``write``: the hot path, once per loop period, allocation-free;
- ``safe_state()`` and ``close()`` always work, even on a half-open or failed driver.

A driver validates its own options with its own pydantic model (``Options``), so a typo in
``[driver.options]`` is reported with its key path before anything touches the hardware.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from importlib import metadata
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np
import pydantic

from stagehil.errors import ConfigError, DriverNotFoundError, format_validation_error

ENTRY_POINT_GROUP = "stagehil.drivers"


@dataclass(frozen=True, slots=True)
class Capabilities:
    """What a driver's hardware can do. Ranges are in volts at the connector."""

    name: str
    ai_channels: int
    ao_channels: int
    ai_range_v: tuple[float, float]
    ao_range_v: tuple[float, float]
    ai_bits: int
    ao_bits: int
    di_bits: int = 0
    do_bits: int = 0
    min_period_s: float = 0.0  # fastest loop period the driver can serve (0: no limit known)
    ai_noise_v_rms: float = 0.0  # input-referred noise of the analog inputs (datasheet or simulation)
    simulated: bool = False

    def ai_rails_v(self) -> tuple[float, float]:
        """``ai_rails_v`` of this driver's inputs."""
        return ai_rails_v(self.ai_range_v, self.ai_bits)


def ai_rails_v(ai_range_v: tuple[float, float], ai_bits: int) -> tuple[float, float]:
    """An input at or below the first, or at or above the second, reads an ADC end code: the
    signal is there or beyond it (the bottom code's centre plus half an LSB, the top code's
    centre minus one)."""
    lo, hi = ai_range_v
    lsb = (hi - lo) / 2**ai_bits
    return lo + 0.5 * lsb, hi - 1.5 * lsb


@runtime_checkable
class DaqDriver(Protocol):
    """The protocol every DAQ driver implements.

    ``read`` fills ``ai_v`` (one float64 per opened input channel, in the order given to
    ``open``) with the inputs sampled at the start of this period. ``write`` puts ``ao_v``
    (one per opened output channel) on the outputs, held until the next ``write``. A
    simulated driver advances its physics by one period per ``read``.
    """

    Options: ClassVar[type[pydantic.BaseModel]]

    def capabilities(self) -> Capabilities: ...

    def open(self, period_s: float, ai_channels: tuple[int, ...], ao_channels: tuple[int, ...]) -> None: ...

    def read(self, ai_v: np.ndarray) -> None: ...

    def write(self, ao_v: np.ndarray) -> None: ...

    def read_di(self) -> int: ...

    def write_do(self, bits: int) -> None: ...

    def safe_state(self) -> None: ...

    def close(self) -> None: ...


def registered(group: str) -> dict[str, metadata.EntryPoint]:
    """What is registered in the entry-point ``group``, by name."""
    return {ep.name: ep for ep in metadata.entry_points(group=group)}


def load_registered(group: str, name: str, *, what: str, key: str) -> type:
    """Load the class registered as ``name`` in ``group``, or ``DriverNotFoundError`` naming
    what is registered and the config ``key`` that chose it (``what``: "DAQ driver", ...)."""
    found = registered(group)
    if name not in found:
        known = ", ".join(sorted(found)) or "none"
        raise DriverNotFoundError(
            f"no {what} named {name!r} (registered: {known}); set {key} to one of "
            f"them, or install the package that provides it (entry-point group {group!r})"
        )
    return found[name].load()


def available_drivers() -> dict[str, metadata.EntryPoint]:
    """Registered drivers by name, from the ``stagehil.drivers`` entry-point group."""
    return registered(ENTRY_POINT_GROUP)


def driver_class(name: str) -> type:
    """Load the driver class registered as ``name``."""
    return load_registered(ENTRY_POINT_GROUP, name, what="DAQ driver", key="[driver] name")


def check_period(period_s: Any) -> float:
    """A driver's ``open`` argument as a period in seconds, or ``ConfigError``."""
    try:
        period = float(period_s)
    except (TypeError, ValueError):
        period = math.nan
    if not (math.isfinite(period) and period > 0.0):
        raise ConfigError(f"the loop period must be a finite number of seconds > 0, got {period_s!r} (check loop.rate_hz)")
    return period


def validate_options(model: type[pydantic.BaseModel], options: dict[str, Any], *, where: str) -> pydantic.BaseModel:
    """Validate ``options`` against a pydantic model, turning errors into one ``ConfigError``.

    ``where`` is the key path prefix used in the message, e.g. ``"driver.options"``.
    """
    try:
        return model.model_validate(options)
    except pydantic.ValidationError as exc:
        raise ConfigError(format_validation_error(exc, where=where)) from None


def device_key(name: str, driver: Any) -> str:
    """The name of the hardware a driver instance drives, for the daemon's exclusive lock.

    A driver may say it itself with a ``device_id()`` method (a PCI-1710 driver: its PCI
    address; a serial one: its port). Otherwise the instance is known by its driver name and
    its validated options: two daemons with the same ``[driver]`` section drive the same
    thing, whatever their ports.
    """
    own = getattr(driver, "device_id", None)
    if callable(own):
        return f"{name}:{own()}"
    options = getattr(driver, "options", None)
    doc = options.model_dump(mode="json") if isinstance(options, pydantic.BaseModel) else {}
    digest = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:16]
    return f"{name}:options-{digest}"


def create_driver(name: str, options: dict[str, Any] | None = None) -> DaqDriver:
    """Construct the driver ``name`` with validated ``options``. Does no I/O."""
    cls = driver_class(name)
    opts = validate_options(cls.Options, options or {}, where="driver.options")
    return cls(opts)


@runtime_checkable
class TruePosition(Protocol):
    """Optional, for a simulated stage, which knows where it is: ``true_position_um`` is the
    stage's position (um) after the last ``read``, before the sensor's delay, noise and
    converter. The loop records it beside the measured one (``y_true_um``), so that a run's
    true error is known, not only the sensor's view of it."""

    @property
    def true_position_um(self) -> float: ...


@runtime_checkable
class RegisterTracing(Protocol):
    """Optional, for register-level drivers: what ``stagehil daq trace`` needs.

    ``start_trace`` (before ``open``) records every register access from then on;
    ``take_trace`` returns the ones since its last call as ``{"op": "r"|"w", "offset",
    "width", "value"}`` dicts, in order; ``read_ai_once`` / ``write_ao_once`` make one A/D read
    (``(code, volts)``) and one D/A write (returns the code) by the card's documented sequences.
    """

    def start_trace(self) -> None: ...

    def take_trace(self) -> list[dict]: ...

    def read_ai_once(self, channel: int) -> tuple[int, float]: ...

    def write_ao_once(self, channel: int, volts: float) -> int: ...


def trace_registers(driver: Any, period_s: float, *, ai_channel: int | None, ao: tuple[int, float] | None,
                    open_ai: tuple[int, ...], open_ao: tuple[int, ...]) -> dict:
    """Open ``driver`` traced, then one D/A write (``ao = (channel, volts)``) and/or one A/D read
    of ``ai_channel``, in that order (so a loop-back wire shows the written value), and close.

    Returns ``{"accesses": [...]}`` (those of the write and the read, in order) with
    ``"open"`` and ``"close"`` (the accesses of the reset and set-up, and of the return to the
    safe state at close) and the values. Raises ``ConfigError`` for a driver without
    register access.
    """
    if not isinstance(driver, RegisterTracing):
        raise ConfigError("this driver has no register-level access to trace (register-level drivers only, e.g. pci1710)")
    driver.start_trace()
    driver.open(period_s, open_ai, open_ao)
    out: dict[str, Any] = {}
    try:
        out["open"] = driver.take_trace()
        if ao is not None:
            code = driver.write_ao_once(ao[0], ao[1])
            out["ao"] = {"channel": ao[0], "volts": ao[1], "code": code}
        if ai_channel is not None:
            code, volts = driver.read_ai_once(ai_channel)
            out["ai"] = {"channel": ai_channel, "code": code, "volts": volts}
        out["accesses"] = driver.take_trace()
    finally:
        driver.close()
    out["close"] = driver.take_trace() if "accesses" in out else []
    return out
