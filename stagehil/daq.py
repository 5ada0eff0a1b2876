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


def available_drivers() -> dict[str, metadata.EntryPoint]:
    """Registered drivers by name, from the ``stagehil.drivers`` entry-point group."""
    return {ep.name: ep for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)}


def driver_class(name: str) -> type:
    """Load the driver class registered as ``name``."""
    found = available_drivers()
    if name not in found:
        known = ", ".join(sorted(found)) or "none"
        raise DriverNotFoundError(
            f"no DAQ driver named {name!r} (registered: {known}); set [driver] name to one of "
            f"them, or install the package that provides it (entry-point group {ENTRY_POINT_GROUP!r})"
        )
    return found[name].load()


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
