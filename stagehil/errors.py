"""One root error type for stagehil, with subclasses that also subclass the builtin they refine.

A caller can catch ``StagehilError`` for everything the project raises on purpose, or the
builtin (``ValueError``, ``OSError``) where that is the natural contract. Messages say what
was wrong and how to fix it.
"""

from __future__ import annotations


class StagehilError(Exception):
    """Root of every error stagehil raises on purpose."""


class ParameterError(StagehilError, ValueError):
    """A function or constructor was given an argument it cannot use (NaN, bad range, shape)."""


class ConfigError(StagehilError, ValueError):
    """A configuration file or option set is invalid. The message names the key path."""


class ModelFileError(StagehilError, ValueError):
    """A KP model file cannot be read: not JSON, wrong schema, or inconsistent kernel count."""


class DriverError(StagehilError, OSError):
    """A DAQ driver failed to talk to its hardware (or simulation)."""


class DriverNotFoundError(DriverError, LookupError):
    """No driver is registered under the requested name in the ``stagehil.drivers`` group."""


class DriverTimeoutError(DriverError, TimeoutError):
    """The hardware did not answer within its deadline (for example an A/D conversion)."""


class HardwareFaultError(DriverError):
    """The hardware reported a fault (FIFO overrun, wrong channel tag, amplifier trip)."""


class DriverStateError(DriverError):
    """A driver method was called in a lifecycle state that does not allow it."""
