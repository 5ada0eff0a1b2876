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
    """A KP model file cannot be read: not JSON, wrong schema, or inconsistent kernel count."""


class DriverError(StagehilError, OSError):
    """A DAQ driver failed to talk to its hardware (or simulation)."""


class DriverNotFoundError(DriverError, LookupError):
    """No driver is registered under the requested name in the ``stagehil.drivers`` group."""


class DriverStateError(DriverError):
    """A driver method was called in a lifecycle state that does not allow it."""


def format_validation_error(exc: Any, *, where: str = "") -> str:
    """The text of a pydantic ``ValidationError``: one line per problem, each naming the full
    key path, e.g. ``driver.options.seed``.

    ``exc`` is anything with pydantic's ``errors()`` method (a list of dicts with ``loc``,
    ``type``, ``msg`` and ``input``); ``where`` is the key path prefix, e.g.
    ``"driver.options"``. The config, driver options and controller parameters word their
    errors this way; the caller wraps the text in the error type that fits (``ConfigError``,
    ``ParameterError``).
    """
    lines = []
    for err in exc.errors():
        path = ".".join(str(p) for p in (where.split(".") if where else []) + list(err["loc"]))
        if err["type"] == "extra_forbidden":
            lines.append(f"{path}: unknown key (check its spelling against the documentation)")
        else:
            lines.append(f"{path}: {err['msg']} (got {err.get('input')!r})")
    return "invalid configuration:\n  " + "\n  ".join(lines)
