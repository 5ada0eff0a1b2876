"""Commands: what a client sends on the command socket, and how the server reads it, sans-I/O.

A request is one JSON frame ``{"cmd": NAME, "args": {...}}``, then for ``load_reference``
with ``dt`` one frame of little-endian float64 setpoints (um). :func:`encode_request` makes
the frames, :func:`decode_request` turns them back into a :class:`Request` whose ``args`` are
the command's validated argument model (:data:`ARG_MODELS`), or raises the
:class:`~stagehil.wire.errors.ProtocolError` the server replies with. What needs the
daemon's own knowledge (a controller's parameters, a built-in reference's syntax, the loop's
state) is checked by the daemon after this; :func:`check_trajectory` checks setpoints
against the limits and the loop period.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pydantic_core import PydanticCustomError

from stagehil.wire.errors import ProtocolError, short
from stagehil.wire.states import COMMANDS, State, next_state

COMMAND_ENDPOINT = "tcp://127.0.0.1:5556"
"""Default bind address of the command socket (REP); ``[command] bind`` in the config."""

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
    ``learn``
        Learning control on the reference's period (docs/fast-scans.md): a built-in knows its
        period; binary setpoints declare it in ``period`` (s). Not with ``append``.
    """

    builtin: str | None = Field(None, min_length=1)
    duration: float | None = Field(None, gt=0)
    dt: float | None = Field(None, gt=0)
    append: bool = False
    learn: bool = False
    period: float | None = Field(None, gt=0)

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
        if self.learn and self.append:
            raise PydanticCustomError(
                "bad_request", '"learn" learns a whole periodic reference: load it in one request, without "append"'
            )
        if self.period is not None and self.dt is None:
            raise PydanticCustomError(
                "bad_request", '"period" declares the period of binary setpoints ("dt"); a built-in knows its own'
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


if tuple(ARG_MODELS) != COMMANDS:  # one list of commands: the state table's
    raise AssertionError(f"ARG_MODELS {tuple(ARG_MODELS)} and states.COMMANDS {COMMANDS} differ")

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


def from_validation_error(exc: pydantic.ValidationError, *, where: str, what: str) -> ProtocolError:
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
            lines.append(f"{path}: {err['msg']} (got {short(err.get('input'))})")
        is_value = err["type"] in _VALUE_ERROR_TYPES
        if err["type"] == "literal_error" and not isinstance(err.get("input"), str):
            is_value = False  # a number where a name belongs is a type error
        codes.add("bad_value" if is_value else "bad_request")
    code = "bad_request" if "bad_request" in codes else "bad_value"
    return ProtocolError(code, f"{what}: " + "; ".join(lines))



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

    def next_state(self, state: State | str, *, safe_keys: Sequence[str] | frozenset[str] = frozenset()) -> State:
        """:func:`~stagehil.wire.states.next_state` for this request: ``append`` and the
        ``set_params`` keys taken from its arguments."""
        append = bool(getattr(self.args, "append", False))
        keys = list(self.args.params) if self.cmd == "set_params" else None
        return next_state(state, self.cmd, append=append, keys=keys, safe_keys=safe_keys)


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
    out-of-range values) and the binary frame (present exactly for ``load_reference`` with
    ``dt``; a whole number of float64).

    What needs the daemon is left to the caller: the controller's name and parameters and a
    built-in reference's name and syntax (``stagehil.daemon.requests``),
    :func:`~stagehil.wire.states.next_state` for the state machine, :func:`check_trajectory`
    for the limits, the loop period and sample count.

    Parameters
    ----------
    frames : sequence of bytes-like
        The multipart message as received (bytes, memoryview or ``zmq.Frame``).
    max_bytes : int
        Largest total size of all frames accepted (bytes).

    Raises
    ------
    ProtocolError
        With the code of :data:`~stagehil.wire.errors.ERROR_CODES` the server replies with.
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
        raise ProtocolError("bad_request", f"cmd: must be a string, got {short(cmd)}")
    model = ARG_MODELS.get(cmd)
    if model is None:
        raise ProtocolError("unknown_command", f"unknown command {short(cmd)}; commands: {', '.join(COMMANDS)}")
    raw_args = doc.get("args", {})
    if not isinstance(raw_args, dict):
        raise ProtocolError("bad_request", f"args: must be a JSON object, got {short(raw_args)}")
    try:
        args = model.model_validate(raw_args)
    except pydantic.ValidationError as exc:
        raise from_validation_error(exc, where="args", what=cmd) from None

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

    return Request(cmd=cmd, args=args, setpoints=setpoints)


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

