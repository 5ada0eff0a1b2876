"""What the daemon checks of a decoded request before the loop sees it, beyond its schema.

:func:`stagehil.wire.commands.decode_request` checks what any server of the protocol can:
the envelope, the arguments' types and ranges, the binary frame. What needs the daemon's
own knowledge is checked here, in the service process, so that a bad request is refused in
milliseconds and changes nothing: a controller's name and parameters (``set_controller``;
``set_params`` merges into the current ones first, :func:`controller_params`), and a
built-in reference's name and ``key=value`` syntax (``load_reference``; its bounds need the
loop period, and are checked when it is generated).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pydantic

from stagehil.control import controller_class, controller_names
from stagehil.errors import ParameterError
from stagehil.numerics.reference import BUILTINS, parse_params
from stagehil.wire.commands import Request, from_validation_error
from stagehil.wire.errors import ProtocolError


def controller_params(name: str, params: Mapping[str, Any] | None, *, where: str = "args.params") -> pydantic.BaseModel:
    """The controller ``name``'s validated parameter model, or a ProtocolError naming the key:
    an unknown controller and out-of-range values are ``bad_value``, unknown or mistyped keys
    ``bad_request``."""
    if name not in controller_names():
        raise ProtocolError(
            "bad_value", f"args.name: unknown controller {name!r}; choose one of: {', '.join(controller_names())}"
        )
    try:
        return controller_class(name).Params.model_validate(dict(params or {}))
    except pydantic.ValidationError as exc:
        raise from_validation_error(exc, where=where, what=f"controller {name!r}") from None


def check_builtin(spec: str) -> None:
    """A built-in REF's name and ``key=value`` syntax; ProtocolError ``bad_value`` naming the
    problem and the accepted names or keys."""
    if spec.strip().lower().endswith(".csv"):
        raise ProtocolError(
            "bad_value",
            "args.builtin: CSV files are not read over the command socket; read the file on the "
            'client and send its samples with load_reference {"dt": ...} and a binary frame',
        )
    name, _, text = spec.partition(":")
    builtin = BUILTINS.get(name.strip())
    if builtin is None:
        raise ProtocolError(
            "bad_value", f"args.builtin: unknown reference {name.strip()!r}; built-ins: {', '.join(BUILTINS)}"
        )
    try:
        parse_params(name.strip(), text, builtin)
    except ParameterError as exc:
        raise ProtocolError("bad_value", f"args.builtin: {exc}") from None


def check_request(req: Request) -> None:
    """Everything :func:`decode_request` could not check of ``req`` without the daemon."""
    if req.cmd == "set_controller":
        controller_params(req.args.name, req.args.params)
    elif req.cmd == "load_reference" and req.args.builtin is not None:
        check_builtin(req.args.builtin)
