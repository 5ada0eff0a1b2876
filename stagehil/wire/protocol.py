"""The ZeroMQ wire protocol, sans-I/O: bytes in, requests out; results in, bytes out.

Nothing here opens a socket, starts a thread or reads a clock. The command server and the
telemetry publisher are thin shells that move frames between a socket and these functions;
clients in Python use the same functions the other way round. The full wire specification,
enough to write a client in another language, is ``docs/protocol.md``; this module is its
reference implementation and the two must agree.

Command socket (REP; a plain REQ client works)
    request  ``[json]`` or ``[json, setpoints]``: ``{"cmd": NAME, "args": {...}}``, then for
             ``load_reference`` with ``dt`` one frame of little-endian float64 setpoints (um).
    reply    ``[json]``: ``{"ok": true, "result": ...}`` or
             ``{"ok": false, "error": {"code": CODE, "message": TEXT}}``.

    :func:`encode_request` / :func:`decode_request` and :func:`encode_reply_ok`,
    :func:`encode_reply_error` / :func:`decode_reply` are the two pairs.

Loop states (:data:`TRANSITIONS`, data, not code)
    ``idle``, ``running``, ``stopping``, ``fault``. :func:`next_state` says what a command
    does to the state or raises ``bad_state`` (``fault`` when a latched fault is in the way);
    :func:`after_event` does the same for what the loop reports (``done``, ``fault``).

Telemetry (PUB)
    ``[b"tel", header_json, payload]``: :func:`encode_telemetry` / :func:`decode_telemetry`;
    gaps from ``seq`` and ``k0``: :func:`gap_between`, :func:`batches_missed`.
    ``[b"tel.json", object_json]``, one decimated row per message, for generic plotters:
    :func:`encode_telemetry_json` / :func:`decode_telemetry_json`. :func:`encode_batch`: both,
    for one batch, as a publisher sends them.

Nothing is ever pickled: JSON and raw little-endian float64, nothing else.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import PurePath
from typing import Any, Literal

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from stagehil.errors import ParameterError, StagehilError

# ---------------------------------------------------------------------------------------------
# Endpoints, topics, limits

COMMAND_ENDPOINT = "tcp://127.0.0.1:5556"
"""Default bind address of the command socket (REP); ``[command] bind`` in the config."""

TELEMETRY_ENDPOINT = "tcp://127.0.0.1:5555"
"""Default bind address of the telemetry socket (PUB); ``[telemetry] pub`` in the config."""

TOPIC_TEL = b"tel"
"""Binary telemetry batches: ``[b"tel", header, payload]``."""

TOPIC_TEL_JSON = b"tel.json"
"""Decimated JSON rows: ``[b"tel.json", object]``. Note that a ZeroMQ subscription is a
prefix match, so subscribing to ``b"tel"`` also delivers ``tel.json``: check frame 0."""

DTYPE = "<f8"
"""The only array encoding on the wire: little-endian IEEE-754 float64."""

DEFAULT_MAX_BYTES = 32 * 1024 * 1024
"""Largest request (all frames together) the command server accepts: 32 MiB, that is about
4.2 million setpoints, 7 minutes at 10 kHz. Longer trajectories go in chunks (``append``)."""

DEFAULT_MAX_SAMPLES = 10_000_000
"""Largest trajectory (all appended chunks together) a server keeps: 1000 s at 10 kHz."""

DEFAULT_BUILTIN_DURATION_S = 10.0
"""Length of a built-in reference when ``load_reference`` gives no ``duration`` (s)."""

DT_REL_TOL = 1e-9
"""Relative tolerance when a trajectory's ``dt`` is compared with the loop period."""


# ---------------------------------------------------------------------------------------------
# Errors

ERROR_CODES: dict[str, str] = {
    "bad_json": "frame 0 is not UTF-8 JSON",
    "bad_request": "the request does not fit the schema: missing, unknown or mistyped field, wrong "
    "frame count, a binary frame where none belongs or of a length that is not a multiple of 8; "
    "the message names the field path (args.dt)",
    "unknown_command": "cmd is not one of the commands; the message lists them",
    "bad_value": "a value is well-typed but unusable: NaN or inf, out of range, unknown name "
    "(controller, reference, parameter), dt not the loop period",
    "outside_limits": "a trajectory leaves the safety range [y_min_um, y_max_um]; the message "
    "names the first offending sample",
    "too_large": "the request is over the size limit (checked before parsing), or a trajectory "
    "over the sample limit",
    "bad_state": "the command is not allowed in the current state; the message names the state "
    "and the command and says what to do first",
    "fault": "a fault is latched (estop, safety trip, driver error): only status, estop and "
    "reset_fault are accepted until reset_fault",
    "internal": "the daemon failed while carrying out a valid command (a bug or a hardware "
    "error); the message says what failed",
}
"""Error codes a server sends, with what each means. Stable strings: clients switch on them."""

CLIENT_ERROR_CODES: dict[str, str] = {
    "bad_reply": "a reply from the daemon does not fit the protocol (client side only)",
    "bad_telemetry": "a telemetry message does not fit the protocol (client side only)",
}
"""Codes raised by the decoding side for messages the *peer* got wrong; never sent."""


class ProtocolError(StagehilError, ValueError):
    """A message broke the protocol, or a command cannot be carried out.

    ``code`` is one of :data:`ERROR_CODES` (what a server puts in its error reply) or of
    :data:`CLIENT_ERROR_CODES`; ``message`` says what was wrong and how to fix it.
    """

    def __init__(self, code: str, message: str):
        if code not in ERROR_CODES and code not in CLIENT_ERROR_CODES:
            raise ValueError(f"unknown protocol error code {code!r}; use one of {', '.join(ERROR_CODES)}")
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    def to_frames(self) -> list[bytes]:
        """The error reply a server sends for this error."""
        return encode_reply_error(self.code, self.message)


class CommandError(ProtocolError):
    """The daemon answered ``ok: false`` (raised by :func:`reply_result` on the client side)."""


# ---------------------------------------------------------------------------------------------
# Command argument models


class _Args(BaseModel):
    """Arguments of one command: strict types (no "1" for 1), unknown keys and NaN/inf are errors."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class StatusArgs(_Args):
    """``status``: no arguments."""


class LoadReferenceArgs(_Args):
    """``load_reference``: a built-in REF, or ``dt`` with the setpoints as the binary frame.

    ``builtin``
        REF syntax of the command line: a built-in name with optional ``name:key=value,...``
        (``"paper-triangle"``, ``"triangle:low=5,high=20,freq=2"``); CSV paths are refused
        (send the samples as the binary frame). ``duration`` (s, default
        :data:`DEFAULT_BUILTIN_DURATION_S`) sets its length.
    ``dt``
        Sample period of the binary-frame setpoints (s); must be the loop period.
        ``append: true`` adds the samples to the end of the loaded trajectory (chunked
        streaming, also while running) instead of replacing it.
    """

    builtin: str | None = Field(None, min_length=1)
    duration: float | None = Field(None, gt=0)
    dt: float | None = Field(None, gt=0)
    append: bool = False

    @model_validator(mode="after")
    def _one_source(self):
        if (self.builtin is None) == (self.dt is None):
            raise PydanticCustomError(
                "bad_request",
                'give exactly one of "builtin" (a REF such as "paper-triangle") or "dt" (s, with the '
                "setpoints as a second, binary frame)",
            )
        if self.builtin is not None and self.append:
            raise PydanticCustomError(
                "bad_request", '"append" streams binary chunks: use it with "dt", not with "builtin"'
            )
        if self.dt is not None and self.duration is not None:
            raise PydanticCustomError(
                "bad_request", '"duration" is for "builtin"; with "dt" the number of samples sets the length'
            )
        return self


class StartArgs(_Args):
    """``start``: no arguments; runs the loaded reference from its first sample."""


class StopArgs(_Args):
    """``stop``: no arguments; the loop ramps down and reports ``done`` (state ``idle``)."""


class SetControllerArgs(_Args):
    """``set_controller``: a controller by name (``controller_names()``) and its parameters."""

    name: str = Field(min_length=1)
    params: dict[str, Any] = Field(default_factory=dict)


class SetParamsArgs(_Args):
    """``set_params``: new values for some parameters of the current controller."""

    params: dict[str, Any] = Field(min_length=1)


class EstopArgs(_Args):
    """``estop``: no arguments; outputs to the safe state at once, fault latched."""


class ResetFaultArgs(_Args):
    """``reset_fault``: no arguments; clears a latched fault (state ``idle``)."""


class IdentifyArgs(_Args):
    """``identify``: fit the KP model; ``method`` defaults to ``[identify] method``, ``out`` to
    ``[model] path`` (a path on the daemon's machine, relative to its config file)."""

    method: Literal["nnls", "lms"] | None = None
    out: str | None = Field(None, min_length=1)


ARG_MODELS: dict[str, type[_Args]] = {
    "status": StatusArgs,
    "load_reference": LoadReferenceArgs,
    "start": StartArgs,
    "stop": StopArgs,
    "set_controller": SetControllerArgs,
    "set_params": SetParamsArgs,
    "estop": EstopArgs,
    "reset_fault": ResetFaultArgs,
    "identify": IdentifyArgs,
}
"""Command name -> its argument model. The keys are every command of the protocol."""

COMMANDS: tuple[str, ...] = tuple(ARG_MODELS)

# pydantic error types that mean "well-typed but unusable value" (bad_value); the rest of the
# schema errors (missing, extra, wrong type) are bad_request.
_VALUE_ERROR_TYPES = frozenset(
    {
        "finite_number",
        "greater_than",
        "greater_than_equal",
        "less_than",
        "less_than_equal",
        "multiple_of",
        "literal_error",
        "enum",
        "string_too_short",
        "string_too_long",
        "too_short",
        "too_long",
        "value_error",
        "bad_value",
    }
)


def _from_validation_error(exc: pydantic.ValidationError, *, where: str, what: str) -> ProtocolError:
    """One ProtocolError naming every offending field path; bad_request wins over bad_value."""
    lines, codes = [], set()
    for err in exc.errors():
        path = ".".join([where, *(str(p) for p in err["loc"])]) if err["loc"] else where
        if err["type"] == "extra_forbidden":
            lines.append(f"{path}: unknown key (check its spelling against docs/protocol.md)")
        elif err["type"] == "missing":
            lines.append(f"{path}: required field missing")
        elif err["type"] in ("bad_request", "bad_value"):
            lines.append(f"{path}: {err['msg']}")
        else:
            lines.append(f"{path}: {err['msg']} (got {_short(err.get('input'))})")
        is_value = err["type"] in _VALUE_ERROR_TYPES
        if err["type"] == "literal_error" and not isinstance(err.get("input"), str):
            is_value = False  # a number where a name belongs is a type error
        codes.add("bad_value" if is_value else "bad_request")
    code = "bad_request" if "bad_request" in codes else "bad_value"
    return ProtocolError(code, f"{what}: " + "; ".join(lines))


def _short(value: Any, limit: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------
# Requests


@dataclass(frozen=True, eq=False)
class Request:
    """A decoded command request.

    Parameters
    ----------
    cmd : str
        One of :data:`COMMANDS`.
    args : pydantic.BaseModel
        The validated arguments, an instance of ``ARG_MODELS[cmd]``.
    setpoints : numpy.ndarray or None
        ``(n,)`` float64 setpoints (um) from the binary frame (``load_reference`` with ``dt``):
        a read-only view of the received frame, not yet checked against limits (see
        :func:`check_trajectory`). None for every other request.
    """

    cmd: str
    args: BaseModel
    setpoints: np.ndarray | None = None


def _nbytes(frame: Any) -> int:
    try:
        return memoryview(frame).nbytes
    except TypeError:
        raise ProtocolError(
            "bad_request", f"frames must be bytes-like, got {type(frame).__name__}"
        ) from None


def encode_request(cmd: str, args: Mapping[str, Any] | None = None, setpoints: Any = None) -> list[bytes]:
    """Frames for a command request (the client side of :func:`decode_request`).

    ``setpoints`` (um), if given, becomes the binary frame as little-endian float64; no
    validation beyond JSON encoding is done here (the server validates).
    """
    frames = [json.dumps({"cmd": cmd, "args": dict(args or {})}, allow_nan=False).encode()]
    if setpoints is not None:
        frames.append(np.ascontiguousarray(setpoints, dtype=DTYPE).reshape(-1).tobytes())
    return frames


def decode_request(frames: Sequence[Any], *, max_bytes: int = DEFAULT_MAX_BYTES) -> Request:
    """Turn the frames of one request into a validated :class:`Request`.

    Checks, in order: frame count and size (``too_large`` before anything is parsed), JSON
    (``bad_json``), the envelope ``{"cmd", "args"}`` (``bad_request``), the command name
    (``unknown_command``), the arguments against the command's model (``bad_request`` naming
    the field path for missing/unknown/mistyped fields, ``bad_value`` for NaN, inf and
    out-of-range values), the binary frame (present exactly for ``load_reference`` with
    ``dt``; a whole number of float64), and names that can be checked without the loop
    (controller name and parameters, built-in reference name and parameter syntax).

    What needs the loop's state is left to the caller: :func:`next_state` for the state
    machine, :func:`check_trajectory` for the limits, the loop period and sample count.

    Parameters
    ----------
    frames : sequence of bytes-like
        The multipart message as received (bytes, memoryview or ``zmq.Frame``).
    max_bytes : int
        Largest total size of all frames accepted (bytes).

    Raises
    ------
    ProtocolError
        With the code of :data:`ERROR_CODES` the server replies with.
    """
    if isinstance(frames, (bytes, bytearray, memoryview, str)):
        raise ProtocolError("bad_request", "a request is a list of frames, not a single buffer")
    frames = list(frames)
    if not frames:
        raise ProtocolError("bad_request", "empty message: send one JSON frame {\"cmd\": ..., \"args\": {...}}")
    total = sum(_nbytes(f) for f in frames)
    if total > max_bytes:
        raise ProtocolError(
            "too_large",
            f"request is {total} bytes, over the limit of {max_bytes} bytes; send a long trajectory "
            'in chunks with load_reference {"dt": ..., "append": true}',
        )
    if len(frames) > 2:
        raise ProtocolError(
            "bad_request", f"request has {len(frames)} frames; send one JSON frame, optionally followed by one binary frame"
        )
    try:
        doc = json.loads(bytes(memoryview(frames[0])).decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ProtocolError("bad_json", f"frame 0 is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise ProtocolError(
            "bad_json", f"frame 0 is not JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
        ) from None
    except RecursionError:  # found by tests/test_fuzz.py: arrays nested ~1000 deep
        raise ProtocolError("bad_json", "frame 0 is JSON nested too deep to read; a request is a flat object") from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits (Python's limit)
        raise ProtocolError("bad_json", f"frame 0 is not JSON this server reads: {str(exc)[:120]}") from None
    if not isinstance(doc, dict):
        raise ProtocolError(
            "bad_request", f'frame 0 must be a JSON object {{"cmd": ..., "args": {{...}}}}, got a {type(doc).__name__}'
        )
    extra = sorted(set(doc) - {"cmd", "args"})
    if extra:
        raise ProtocolError("bad_request", f"{extra[0]}: unknown key (a request has only \"cmd\" and \"args\")")
    if "cmd" not in doc:
        raise ProtocolError("bad_request", "cmd: required field missing")
    cmd = doc["cmd"]
    if not isinstance(cmd, str):
        raise ProtocolError("bad_request", f"cmd: must be a string, got {_short(cmd)}")
    model = ARG_MODELS.get(cmd)
    if model is None:
        raise ProtocolError("unknown_command", f"unknown command {_short(cmd)}; commands: {', '.join(COMMANDS)}")
    raw_args = doc.get("args", {})
    if not isinstance(raw_args, dict):
        raise ProtocolError("bad_request", f"args: must be a JSON object, got {_short(raw_args)}")
    try:
        args = model.model_validate(raw_args)
    except pydantic.ValidationError as exc:
        raise _from_validation_error(exc, where="args", what=cmd) from None

    setpoints = None
    wants_frame = cmd == "load_reference" and args.dt is not None
    if wants_frame:
        if len(frames) != 2:
            raise ProtocolError(
                "bad_request", 'load_reference with "dt" needs the setpoints (um) as a second frame of little-endian float64'
            )
        size = _nbytes(frames[1])
        if size % 8:
            raise ProtocolError(
                "bad_request", f"frame 1 is {size} bytes, not a whole number of float64 (8 bytes each)"
            )
        setpoints = np.frombuffer(frames[1], dtype=DTYPE)
    elif len(frames) == 2:
        raise ProtocolError(
            "bad_request",
            f"{cmd} takes no binary frame (only load_reference with \"dt\" does); send the JSON frame alone",
        )

    if cmd == "set_controller":
        validate_controller_params(args.name, args.params, where="args.params")
    elif cmd == "load_reference" and args.builtin is not None:
        check_builtin(args.builtin)
    return Request(cmd=cmd, args=args, setpoints=setpoints)


def validate_controller_params(name: str, params: Mapping[str, Any] | None, *, where: str = "args.params") -> BaseModel:
    """The controller ``name``'s validated parameter model, or a ProtocolError naming the key.

    For ``set_controller`` (done by :func:`decode_request`) and for ``set_params`` (the server
    merges the new values into the current ones and calls this). Unknown controller and
    out-of-range values are ``bad_value``; unknown or mistyped keys ``bad_request``.
    """
    from stagehil.control import controller_class, controller_names  # heavy (compiled kernels): on demand

    if name not in controller_names():
        raise ProtocolError(
            "bad_value", f"args.name: unknown controller {name!r}; choose one of: {', '.join(controller_names())}"
        )
    try:
        return controller_class(name).Params.model_validate(dict(params or {}))
    except pydantic.ValidationError as exc:
        raise _from_validation_error(exc, where=where, what=f"controller {name!r}") from None


def check_builtin(spec: str) -> None:
    """Check a built-in REF's name and ``key=value`` syntax (bounds need dt; the server checks those).

    Raises ProtocolError ``bad_value`` naming the problem and the accepted names or keys.
    """
    from stagehil.numerics.reference import BUILTINS, _parse_params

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
        _parse_params(name.strip(), text, builtin)
    except ParameterError as exc:
        raise ProtocolError("bad_value", f"args.builtin: {exc}") from None


def check_trajectory(
    setpoints: np.ndarray,
    dt: float,
    *,
    y_min_um: float,
    y_max_um: float,
    max_samples: int = DEFAULT_MAX_SAMPLES,
    loop_dt_s: float | None = None,
) -> np.ndarray:
    """Check a setpoint trajectory before the loop may follow it.

    Parameters
    ----------
    setpoints : numpy.ndarray
        ``(n,)`` setpoints (um). For appended chunks pass the chunk, and as ``max_samples``
        what is left of the limit.
    dt : float
        Its sample period (s), finite and > 0.
    y_min_um, y_max_um : float
        The safety range ``[safety] y_min_um .. y_max_um``; every setpoint must lie inside,
        ends included.
    max_samples : int
        Largest number of samples accepted.
    loop_dt_s : float, optional
        The loop period (s); if given, ``dt`` must equal it (relative :data:`DT_REL_TOL`).

    Returns
    -------
    numpy.ndarray
        The setpoints as a 1-D float64 array (no copy when they already are one).

    Raises
    ------
    ProtocolError
        ``too_large`` (over ``max_samples``), ``bad_value`` (empty, not 1-D, NaN/inf, bad
        ``dt``; the first bad index is named), ``outside_limits`` (the first sample outside
        the range, with its index, value and the range).
    """
    try:
        dt_ok = not isinstance(dt, bool) and math.isfinite(float(dt)) and float(dt) > 0
    except (TypeError, ValueError):
        dt_ok = False
    if not dt_ok:
        raise ProtocolError("bad_value", f"dt must be a finite number of seconds > 0, got {dt!r}")
    dt = float(dt)
    if loop_dt_s is not None and abs(dt - loop_dt_s) > DT_REL_TOL * loop_dt_s:
        raise ProtocolError(
            "bad_value",
            f"dt={dt!r} s is not the loop period {loop_dt_s!r} s (status: loop.dt); resample the "
            "trajectory onto the loop's grid before sending it",
        )
    arr = np.asarray(setpoints, dtype=np.float64)
    if arr.ndim != 1:
        raise ProtocolError("bad_value", f"setpoints must be a 1-D array, got shape {arr.shape}")
    if arr.size > max_samples:
        raise ProtocolError(
            "too_large", f"trajectory has {arr.size} samples, over the limit of {max_samples}; send a shorter one"
        )
    if arr.size == 0:
        raise ProtocolError("bad_value", "trajectory is empty; send at least one setpoint")
    finite = np.isfinite(arr)
    if not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        raise ProtocolError(
            "bad_value",
            f"setpoint {i} is {float(arr[i])!r}; every setpoint must be finite (clean or drop NaN/inf samples)",
        )
    outside = (arr < y_min_um) | (arr > y_max_um)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise ProtocolError(
            "outside_limits",
            f"setpoint {i} (t = {i * dt:g} s) is {float(arr[i]):g} um, outside the safety range "
            f"[{y_min_um:g}, {y_max_um:g}] um ({int(outside.sum())} samples outside); scale or clip "
            "the trajectory (the range is [safety] y_min_um..y_max_um of the daemon's config)",
        )
    return arr


# ---------------------------------------------------------------------------------------------
# Replies


def _jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy scalars and arrays, paths, pydantic models converted; NaN/inf -> null."""
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return _jsonable(float(obj))
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, BaseModel):
        return _jsonable(obj.model_dump(mode="json"))
    raise TypeError(f"cannot put a {type(obj).__name__} in a JSON reply: {_short(obj)}")


def encode_reply_ok(result: Any = None) -> list[bytes]:
    """``[{"ok": true, "result": result}]``. Non-finite floats become null; numpy is unwrapped."""
    return [json.dumps({"ok": True, "result": _jsonable(result)}, allow_nan=False).encode()]


def encode_reply_error(code: str, message: str) -> list[bytes]:
    """``[{"ok": false, "error": {"code": code, "message": message}}]``; ``code`` from :data:`ERROR_CODES`."""
    if code not in ERROR_CODES:
        raise ValueError(f"{code!r} is not a protocol error code; use one of {', '.join(ERROR_CODES)}")
    return [json.dumps({"ok": False, "error": {"code": code, "message": str(message)}}).encode()]


def decode_reply(frames: Sequence[Any]) -> dict:
    """The reply as a dict, checked against the protocol (client side).

    Returns ``{"ok": True, "result": ...}`` or ``{"ok": False, "error": {"code", "message"}}``
    exactly as sent. A reply that does not fit raises ProtocolError ``bad_reply``.
    """
    frames = list(frames)
    if len(frames) != 1:
        raise ProtocolError("bad_reply", f"a reply is one frame, got {len(frames)}")
    try:
        doc = json.loads(bytes(memoryview(frames[0])).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError("bad_reply", f"reply is not UTF-8 JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("ok"), bool):
        raise ProtocolError("bad_reply", f'reply must be an object with a boolean "ok", got {_short(doc)}')
    if doc["ok"]:
        if "result" not in doc:
            raise ProtocolError("bad_reply", 'an ok reply must have a "result"')
    else:
        err = doc.get("error")
        if not (isinstance(err, dict) and isinstance(err.get("code"), str) and isinstance(err.get("message"), str)):
            raise ProtocolError("bad_reply", f'an error reply must have "error": {{"code", "message"}}, got {_short(err)}')
    return doc


def reply_result(frames: Sequence[Any]) -> Any:
    """The ``result`` of an ok reply; raises :class:`CommandError` (with the code) for an error reply.

    A code this client does not know (a newer daemon) is raised as ``internal`` with the
    original code in the message.
    """
    doc = decode_reply(frames)
    if doc["ok"]:
        return doc["result"]
    code, message = doc["error"]["code"], doc["error"]["message"]
    if code not in ERROR_CODES:
        code, message = "internal", f"[{code}] {message}"
    raise CommandError(code, message)


# ---------------------------------------------------------------------------------------------
# The loop's state machine, as data

STATES: tuple[str, ...] = ("idle", "running", "stopping", "fault")

TRANSITIONS: dict[tuple[str, str], str] = {
    **{(s, "status"): s for s in STATES},
    **{(s, "estop"): "fault" for s in STATES},
    ("idle", "load_reference"): "idle",
    ("running", "load_reference"): "running",  # append only: CONDITIONS
    ("idle", "start"): "running",
    ("running", "stop"): "stopping",
    ("stopping", "stop"): "stopping",  # idempotent: a second stop waits for the same ramp-down
    ("idle", "set_controller"): "idle",
    ("idle", "set_params"): "idle",
    ("running", "set_params"): "running",  # safe keys only: CONDITIONS
    ("idle", "identify"): "idle",  # runs to completion before the reply
    ("fault", "reset_fault"): "idle",
}
"""(state, command) -> state after the command. A pair not in the table is refused."""

CONDITIONS: dict[tuple[str, str], str] = {
    ("running", "load_reference"): "append",
    ("running", "set_params"): "safe_keys",
}
"""Pairs of :data:`TRANSITIONS` allowed only with a condition on the arguments:
``append`` (``load_reference`` must have ``append: true``) or ``safe_keys`` (every key of
``set_params`` must be one the current controller marks safe to change while running)."""

EVENTS: dict[tuple[str, str], str] = {
    ("stopping", "done"): "idle",
    **{(s, "fault"): "fault" for s in STATES},
}
"""(state, event the loop reports) -> state. ``done``: the ramp-down after ``stop`` finished;
``fault``: the loop tripped (safety range, driver error) and latched a fault."""

ALLOWED: dict[str, frozenset[str]] = {s: frozenset(c for (t, c) in TRANSITIONS if t == s) for s in STATES}
"""State -> the commands accepted in it (some only under :data:`CONDITIONS`)."""

_HOW_TO: dict[str, str] = {
    "idle": "load a reference and send start to run",
    "running": "send stop and wait until status says idle",
    "stopping": "wait until status says idle (the loop is ramping down)",
    "fault": "a fault is latched: find its cause in status.fault, then send reset_fault",
}


def _allowed_text(state: str) -> str:
    parts = []
    for cmd in COMMANDS:
        if cmd in ALLOWED[state]:
            cond = CONDITIONS.get((state, cmd))
            parts.append(f"{cmd} ({'append only' if cond == 'append' else 'safe keys only'})" if cond else cmd)
    return ", ".join(parts)


def _refuse(state: str, cmd: str, why: str = "") -> ProtocolError:
    code = "fault" if state == "fault" else "bad_state"
    detail = f" ({why})" if why else ""
    return ProtocolError(
        code,
        f"in state {state}: command {cmd} not allowed{detail}; allowed in {state}: {_allowed_text(state)}; "
        f"{_HOW_TO[state]}",
    )


def next_state(
    state: str,
    cmd: str | Request,
    *,
    append: bool | None = None,
    keys: Sequence[str] | None = None,
    safe_keys: Sequence[str] | frozenset[str] = frozenset(),
) -> str:
    """The state after ``cmd`` in ``state``, or the reason it is refused.

    Parameters
    ----------
    state : str
        One of :data:`STATES`.
    cmd : str or Request
        The command; a :class:`Request` also supplies ``append`` (``load_reference``) and
        ``keys`` (``set_params``) from its arguments.
    append : bool, optional
        ``load_reference``'s ``append`` flag (default False).
    keys : sequence of str, optional
        The parameter names ``set_params`` changes; needed while running.
    safe_keys : set of str
        The current controller's parameters that may change while running.

    Raises
    ------
    ProtocolError
        ``bad_state`` naming state and command, what is allowed and how to get there;
        ``fault`` instead when the state is ``fault`` (a latched fault is in the way);
        ``unknown_command`` for a name not in :data:`COMMANDS`.
    ValueError
        ``state`` is not one of :data:`STATES` (a bug in the caller).
    """
    if isinstance(cmd, Request):
        if cmd.cmd == "load_reference" and append is None:
            append = cmd.args.append
        if cmd.cmd == "set_params" and keys is None:
            keys = list(cmd.args.params)
        cmd = cmd.cmd
    if state not in ALLOWED:
        raise ValueError(f"unknown state {state!r}; states: {', '.join(STATES)}")
    if cmd not in ARG_MODELS:
        raise ProtocolError("unknown_command", f"unknown command {_short(cmd)}; commands: {', '.join(COMMANDS)}")
    after = TRANSITIONS.get((state, cmd))
    if after is None:
        raise _refuse(state, cmd)
    cond = CONDITIONS.get((state, cmd))
    if cond == "append" and not append:
        raise _refuse(state, cmd, 'only with "append": true, to add samples to the running trajectory')
    if cond == "safe_keys":
        safe = frozenset(safe_keys)
        if keys is None:
            raise _refuse(state, cmd, "the keys to change are needed to check them against the safe ones")
        unsafe = sorted(set(keys) - safe)
        if unsafe or not keys:
            listed = ", ".join(sorted(safe)) or "none"
            raise _refuse(state, cmd, f"keys {unsafe} cannot change while running; safe while running: {listed}")
    return after


def after_event(state: str, event: str) -> str:
    """The state after the loop reports ``event`` (``done`` or ``fault``) in ``state``.

    Raises ProtocolError ``bad_state`` for a pair not in :data:`EVENTS` (``done`` while not
    stopping), so the server can log the surprise instead of changing state.
    """
    if state not in ALLOWED:
        raise ValueError(f"unknown state {state!r}; states: {', '.join(STATES)}")
    after = EVENTS.get((state, event))
    if after is None:
        events = sorted({e for (_, e) in EVENTS})
        raise ProtocolError("bad_state", f"in state {state}: loop event {event!r} not expected (events: {', '.join(events)})")
    return after


# ---------------------------------------------------------------------------------------------
# Telemetry

TELEMETRY_HEADER_KEYS: tuple[str, ...] = ("seq", "k0", "n", "dt", "t0", "fields", "dtype")


def _check_fields(fields: Sequence[str]) -> list[str]:
    fields = list(fields)
    if not fields or not all(isinstance(f, str) and f for f in fields):
        raise ParameterError(f"fields must be a non-empty list of non-empty names, got {fields!r}")
    if len(set(fields)) != len(fields):
        dup = sorted({f for f in fields if fields.count(f) > 1})
        raise ParameterError(f"fields must be unique; repeated: {dup}")
    return fields


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def encode_telemetry(seq: int, k0: int, dt: float, t0: float, fields: Sequence[str], rows: np.ndarray) -> list:
    """Frames of one telemetry batch: ``[b"tel", header_json, payload]``.

    Parameters
    ----------
    seq : int
        Batch counter, >= 0, +1 per batch published.
    k0 : int
        Cycle index of the first row, >= 0.
    dt : float
        Loop period (s), > 0.
    t0 : float
        Time of the first row (s), on the loop's clock (the first row's ``t``, ``k0 * dt``).
    fields : sequence of str
        Column names, unique (``t, k, yd_um, y_um, e_um, u_v, ao_v`` and the controller's).
    rows : numpy.ndarray
        ``(n, len(fields))`` values, n >= 0.

    Returns
    -------
    list
        ``[b"tel", header, payload]``: header is UTF-8 JSON with ``seq, k0, n, dt, t0, fields,
        dtype`` (``"<f8"``); payload the rows row-major as little-endian float64, a memoryview
        of ``rows`` itself when it already is C-contiguous little-endian float64 (zero copy:
        do not modify ``rows`` until the frames are sent).

    Raises
    ------
    ParameterError
        A header value out of range, or ``rows`` not of shape ``(n, len(fields))``.
    """
    fields = _check_fields(fields)
    if not (_is_int(seq) and seq >= 0):
        raise ParameterError(f"seq must be an integer >= 0, got {seq!r}")
    if not (_is_int(k0) and k0 >= 0):
        raise ParameterError(f"k0 must be an integer >= 0, got {k0!r}")
    try:
        dt, t0 = float(dt), float(t0)
    except (TypeError, ValueError):
        raise ParameterError(f"dt and t0 must be real numbers, got {dt!r}, {t0!r}") from None
    if not (math.isfinite(dt) and dt > 0):
        raise ParameterError(f"dt must be a finite period > 0 s, got {dt!r}")
    if not math.isfinite(t0):
        raise ParameterError(f"t0 must be finite, got {t0!r}")
    rows = np.asarray(rows)
    if rows.ndim != 2 or rows.shape[1] != len(fields):
        raise ParameterError(f"rows must have shape (n, {len(fields)}) for fields {fields}, got {rows.shape}")
    rows = np.ascontiguousarray(rows, dtype=DTYPE)  # no copy if it already is
    header = {"seq": int(seq), "k0": int(k0), "n": int(rows.shape[0]), "dt": dt, "t0": t0, "fields": fields, "dtype": DTYPE}
    payload = memoryview(rows).cast("B") if rows.size else b""
    return [TOPIC_TEL, json.dumps(header).encode(), payload]


def decode_telemetry(frames: Sequence[Any]) -> tuple[dict, np.ndarray]:
    """``(header, rows)`` from the frames of one ``tel`` message.

    ``rows`` is a read-only ``(n, len(fields))`` float64 view of the payload frame (no copy).
    Raises ProtocolError ``bad_telemetry`` for anything that does not fit the layout.
    """
    frames = list(frames)
    if len(frames) != 3:
        raise ProtocolError("bad_telemetry", f"a tel message has 3 frames [topic, header, payload], got {len(frames)}")
    topic = bytes(memoryview(frames[0]))
    if topic != TOPIC_TEL:
        raise ProtocolError("bad_telemetry", f"topic is {topic!r}, not {TOPIC_TEL!r}")
    try:
        header = json.loads(bytes(memoryview(frames[1])).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError("bad_telemetry", f"header is not UTF-8 JSON ({exc})") from None
    if not isinstance(header, dict):
        raise ProtocolError("bad_telemetry", f"header must be a JSON object, got {_short(header)}")
    missing = [k for k in TELEMETRY_HEADER_KEYS if k not in header]
    if missing:
        raise ProtocolError("bad_telemetry", f"header lacks {missing}")
    if header["dtype"] != DTYPE:
        raise ProtocolError("bad_telemetry", f"dtype {header['dtype']!r} is not supported; only {DTYPE!r}")
    n, fields = header["n"], header["fields"]
    ok_types = (
        _is_int(n) and n >= 0 and _is_int(header["seq"]) and _is_int(header["k0"])
        and isinstance(fields, list) and fields and all(isinstance(f, str) for f in fields)
    )
    if not ok_types:
        raise ProtocolError("bad_telemetry", f"header has a malformed seq, k0, n or fields: {_short(header, 200)}")
    size = _nbytes(frames[2])
    want = n * len(fields) * 8
    if size != want:
        raise ProtocolError(
            "bad_telemetry", f"payload is {size} bytes; n={n} rows x {len(fields)} fields x 8 bytes is {want}"
        )
    rows = np.frombuffer(frames[2], dtype=DTYPE).reshape(n, len(fields))
    return header, rows


def batches_missed(prev_header: Mapping[str, Any], header: Mapping[str, Any]) -> int:
    """Batches lost between two consecutive received ``tel`` messages: ``seq - prev.seq - 1``.

    Raises ProtocolError ``bad_telemetry`` if ``seq`` did not increase (the publisher
    restarted: start over from ``header``).
    """
    gap = int(header["seq"]) - int(prev_header["seq"]) - 1
    if gap < 0:
        raise ProtocolError(
            "bad_telemetry",
            f"seq went from {prev_header['seq']} to {header['seq']}: the publisher restarted; resynchronise on this batch",
        )
    return gap


def gap_between(prev_header: Mapping[str, Any], header: Mapping[str, Any]) -> int:
    """Rows (loop cycles) missing between two consecutive received ``tel`` batches.

    .. math::  \\mathrm{gap} = k_0 - (k_{0,\\mathrm{prev}} + n_\\mathrm{prev})

    0 when the batches are contiguous. It counts rows lost anywhere: batches dropped on the
    way (``seq`` also jumps, see :func:`batches_missed`) and rows the publisher could not
    drain from the loop's ring in time (``seq`` contiguous, ``k0`` jumps).

    Raises ProtocolError ``bad_telemetry`` if ``seq`` did not increase or ``k0`` went back
    (the daemon restarted: start over from ``header``).
    """
    batches_missed(prev_header, header)
    expected = int(prev_header["k0"]) + int(prev_header["n"])
    gap = int(header["k0"]) - expected
    if gap < 0:
        raise ProtocolError(
            "bad_telemetry",
            f"k0={header['k0']} is before the end of the previous batch (k0={prev_header['k0']}, "
            f"n={prev_header['n']}): the daemon restarted; resynchronise on this batch",
        )
    return gap


def encode_telemetry_json(fields: Sequence[str], rows: np.ndarray, decimate: int) -> list[list[bytes]]:
    """Decimated rows as ``tel.json`` messages, ONE row per message: ``[[b"tel.json", object], ...]``.

    Each object maps every field to its value, ``{"t": 0.0123, "k": 123, "y_um": 12.3, ...}``
    (``k`` as an integer, NaN/inf as null). One object per message because that is what a
    generic subscriber parses as one sample: PlotJuggler's JSON parser reads the timestamp
    field (``t``) only at the top level of a message and turns arrays into indexed series.

    Rows are kept where ``k % decimate == 0`` when there is a ``k`` field, so decimation is
    regular across batches of any size; without ``k``, every ``decimate``-th row of ``rows``.

    Parameters
    ----------
    fields : sequence of str
        Column names; must include ``t``.
    rows : numpy.ndarray
        ``(n, len(fields))`` values.
    decimate : int
        Keep one cycle in ``decimate`` (>= 1), e.g. ``round(rate_hz / json_hz)``.
    """
    fields = _check_fields(fields)
    if "t" not in fields:
        raise ParameterError(f"fields must include 't' (the timestamp plotters use), got {fields}")
    if not (_is_int(decimate) and decimate >= 1):
        raise ParameterError(f"decimate must be an integer >= 1, got {decimate!r}")
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != len(fields):
        raise ParameterError(f"rows must have shape (n, {len(fields)}) for fields {fields}, got {rows.shape}")
    if "k" in fields:
        k = rows[:, fields.index("k")]
        keep = rows[np.isfinite(k) & (np.fmod(k, decimate) == 0)]
    else:
        keep = rows[::decimate]
    k_col = fields.index("k") if "k" in fields else -1
    out = []
    for row in keep.tolist():
        obj = {f: (v if math.isfinite(v) else None) for f, v in zip(fields, row)}
        if k_col >= 0:
            obj["k"] = int(row[k_col])
        out.append([TOPIC_TEL_JSON, json.dumps(obj, allow_nan=False).encode()])
    return out


def encode_batch(seq: int, k0: int, dt: float, fields: Sequence[str], rows: np.ndarray, *, json_decimate: int) -> list[list]:
    """Every message one drained batch of rows makes, in the order a publisher sends them:
    the ``tel`` batch (:func:`encode_telemetry`, ``t0 = k0 * dt``), then its decimated
    ``tel.json`` rows (:func:`encode_telemetry_json`). The daemon's publisher sends exactly
    this, and so does ``stagehil bench loop``'s, so that the bench measures the same work."""
    return [encode_telemetry(seq, k0, dt, k0 * dt, fields, rows), *encode_telemetry_json(fields, rows, json_decimate)]


def decode_telemetry_json(frames: Sequence[Any]) -> dict:
    """The row object of one ``tel.json`` message; ProtocolError ``bad_telemetry`` if malformed."""
    frames = list(frames)
    if len(frames) != 2 or bytes(memoryview(frames[0])) != TOPIC_TEL_JSON:
        raise ProtocolError("bad_telemetry", 'a tel.json message is 2 frames [b"tel.json", object]')
    try:
        obj = json.loads(bytes(memoryview(frames[1])).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError("bad_telemetry", f"tel.json payload is not UTF-8 JSON ({exc})") from None
    if not isinstance(obj, dict) or "t" not in obj:
        raise ProtocolError("bad_telemetry", f'tel.json payload must be an object with "t", got {_short(obj)}')
    return obj


def run_meta(status: Mapping[str, Any]) -> dict[str, Any]:
    """The metadata of a daemon run, from the daemon's ``status`` result: what a reader of a
    recording needs to know what was run (controller and its parameters, reference, model,
    config, daemon version and start, loop rate). ``stagehil client record`` and the daemon's
    recorder put it into their files. Missing parts are left out, never guessed."""
    meta: dict[str, Any] = {"kind": "daemon"}
    ctl = status.get("controller") or {}
    if ctl:
        meta["controller"] = ctl.get("name")
        meta["params"] = dict(ctl.get("params") or {})
    if status.get("reference"):
        meta["reference"] = {k: status["reference"][k] for k in ("name", "samples", "dt", "duration_s")
                             if k in status["reference"]}
    loop = status.get("loop") or {}
    if "rate_hz" in loop:
        meta["rate_hz"] = loop["rate_hz"]
    daemon = status.get("daemon") or {}
    # "version" is the file format's own attribute: the daemon's is "stagehil_version"
    names = {"version": "stagehil_version", "config": "config", "model": "model", "driver": "driver",
             "started_utc": "daemon_started_utc"}
    for key, name in names.items():
        if daemon.get(key) is not None:
            meta[name] = daemon[key]
    return meta
