"""The wire's error codes and the error a refused or malformed message raises.

The codes are stable strings that clients switch on (docs/protocol.md, Errors): a server
puts one of :data:`ERROR_CODES` in its error reply; a client raises one of
:data:`CLIENT_ERROR_CODES` for a message its *peer* got wrong.
"""

from __future__ import annotations

from typing import Any

from stagehil.errors import StagehilError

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
    "cannot_follow": "the stage cannot follow the trajectory, judged from its identified model: "
    "content above its first resonance, or a drive or voltage rate beyond the safety limits; the "
    "message names the harmonic or the rate and what it would take",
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


class CommandError(ProtocolError):
    """The daemon answered ``ok: false`` (raised by :func:`stagehil.wire.replies.reply_result`)."""


def short(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters: what an error message quotes of an input."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
