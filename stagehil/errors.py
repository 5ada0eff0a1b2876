"""One root error type for stagehil, with subclasses that also subclass the builtin they refine.

A caller can catch ``StagehilError`` for everything the project raises on purpose, or the
builtin (``ValueError``, ``OSError``) where that is the natural contract. Messages say what
was wrong and how to fix it; :func:`format_validation_error` is the one wording of a
pydantic validation error (a key path per problem).
"""

from __future__ import annotations

from typing import Any


class StagehilError(Exception):
    """Root of every error stagehil raises on purpose."""


class ParameterError(StagehilError, ValueError):
    """A function or constructor was given an argument it cannot use (NaN, bad range, shape)."""


class ConfigError(StagehilError, ValueError):
    """A configuration file or option set is invalid. The message names the key path."""


class ModelFileError(StagehilError, ValueError):
    """A stage-model file cannot be read: missing, not JSON, a foreign format or an unknown
    version, a malformed part (``stagehil.numerics.stagemodel``). The message names the file and
    how to fix it."""


class DriverError(StagehilError, OSError):
    """A DAQ driver failed to talk to its hardware (or simulation)."""


class DriverNotFoundError(DriverError, LookupError):
    """No driver is registered under the requested name in the ``stagehil.drivers`` group."""


class DriverStateError(DriverError):
    """A driver method was called in a lifecycle state that does not allow it."""


def format_validation_error(exc: Any, *, where: str = "", subject: str = "configuration") -> str:
    """The text of a pydantic ``ValidationError``, on one line: each problem naming its full
    key path, e.g. ``driver.options.seed``, separated by ``;``.

    ``exc`` is anything with pydantic's ``errors()`` method (a list of dicts with ``loc``,
    ``type``, ``msg`` and ``input``); ``where`` is the key path prefix, e.g.
    ``"driver.options"``; ``subject`` what was invalid (the first words: "invalid
    configuration: ..."). The config, driver options, controller parameters and the stage
    model's file word their errors this way; the caller wraps the text in the error type that
    fits (``ConfigError``, ``ParameterError``, ``ModelFileError``).
    """
    lines = []
    for err in exc.errors():
        loc = list(err["loc"])
        path = ".".join(str(p) for p in (where.split(".") if where else []) + loc) or "config"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            lines.append(f"{path}: unknown key (check its spelling against the documentation)")
        elif not loc:  # a check across keys: its message names them, the input is the whole section
            lines.append(f"{path}: {msg}")
        else:
            lines.append(f"{path}: {msg} (got {err.get('input')!r})")
    return f"invalid {subject}: " + "; ".join(lines)  # one line: what a log or a terminal shows whole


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
