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


class UnavailableError(StagehilError, OSError):
    """The machine does not give what the configuration needs: a device or an address that
    another process holds, real-time rights that were not granted. Starting the same config
    again cannot help until someone acts, so the daemon exits with the "do not restart" code."""


def restart_cannot_fix(exc: BaseException) -> bool:
    """True when running the same command again cannot succeed: bad input or configuration
    (``ValueError``, ``LookupError``: a missing driver, an unknown controller) or
    :class:`UnavailableError`. The command line exits 2 for these and 1 for the rest (a
    driver that failed, a process that died), and systemd restarts only the latter
    (``RestartPreventExitStatus=2``)."""
    return isinstance(exc, (ValueError, LookupError, UnavailableError))
