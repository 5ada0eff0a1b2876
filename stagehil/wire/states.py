"""The loop's states and what moves it between them, as data (docs/protocol.md, States).

:class:`State` is the one set of states: the daemon's loop, its service, the facility's
clients and the CLI all use it. :data:`TRANSITIONS` says what each command does in each
state; :func:`next_state` applies it or raises the refusal a client gets (``bad_state``, or
``fault`` while a fault is latched); :func:`after_event` does the same for what the loop
reports by itself (``done``, ``fault``). ``State`` is a ``str`` enum: ``State.IDLE == "idle"``,
and it is sent on the wire as its value.
"""

from __future__ import annotations

import enum
from collections.abc import Sequence

from stagehil.wire.errors import ProtocolError, short


class State(enum.StrEnum):
    """The loop's state (``status.state``)."""

    IDLE = "idle"
    """Outputs held (at the last setpoint after a run, at the safe value after a stop)."""
    RUNNING = "running"
    """Following the loaded reference; at its end, holding the last setpoint."""
    STOPPING = "stopping"
    """Ramping the output to the safe value after ``stop``; then ``idle``."""
    FAULT = "fault"
    """A fault is latched, outputs safe, until ``reset_fault``."""


class Event(enum.StrEnum):
    """What the loop reports by itself, between commands."""

    DONE = "done"
    """The ramp-down after ``stop`` ended."""
    FAULT = "fault"
    """The loop latched a fault (a safety trip, a driver error, an overrun, an estop)."""


STATES: tuple[State, ...] = tuple(State)
COMMANDS: tuple[str, ...] = ("status", "load_reference", "start", "stop", "set_controller", "set_params", "estop",
                             "reset_fault", "identify")
"""Every command of the protocol (``stagehil.wire.commands.ARG_MODELS`` has their arguments)."""

TRANSITIONS: dict[tuple[State, str], State] = {
    **{(s, "status"): s for s in State},
    **{(s, "estop"): State.FAULT for s in State},
    (State.IDLE, "load_reference"): State.IDLE,
    (State.RUNNING, "load_reference"): State.RUNNING,  # append only: CONDITIONS
    (State.IDLE, "start"): State.RUNNING,
    (State.RUNNING, "stop"): State.STOPPING,
    (State.STOPPING, "stop"): State.STOPPING,  # idempotent: a second stop waits for the same ramp-down
    (State.IDLE, "set_controller"): State.IDLE,
    (State.IDLE, "set_params"): State.IDLE,
    (State.RUNNING, "set_params"): State.RUNNING,  # safe keys only: CONDITIONS
    (State.IDLE, "identify"): State.IDLE,  # runs to completion before the reply
    (State.FAULT, "reset_fault"): State.IDLE,
}
"""(state, command) -> state after the command. A pair not in the table is refused."""

CONDITIONS: dict[tuple[State, str], str] = {
    (State.RUNNING, "load_reference"): "append",
    (State.RUNNING, "set_params"): "safe_keys",
}
"""Pairs of :data:`TRANSITIONS` allowed only with a condition on the arguments:
``append`` (``load_reference`` must have ``append: true``) or ``safe_keys`` (every key of
``set_params`` must be one the current controller marks safe to change while running)."""

EVENTS: dict[tuple[State, Event], State] = {
    (State.STOPPING, Event.DONE): State.IDLE,
    **{(s, Event.FAULT): State.FAULT for s in State},
}
"""(state, event the loop reports) -> state."""

ALLOWED: dict[State, frozenset[str]] = {s: frozenset(c for (t, c) in TRANSITIONS if t == s) for s in State}
"""State -> the commands accepted in it (some only under :data:`CONDITIONS`)."""

_HOW_TO: dict[State, str] = {
    State.IDLE: "load a reference and send start to run",
    State.RUNNING: "send stop and wait until status says idle",
    State.STOPPING: "wait until status says idle (the loop is ramping down)",
    State.FAULT: "a fault is latched: find its cause in status.fault, then send reset_fault",
}


def _allowed_text(state: State) -> str:
    parts = []
    for cmd in COMMANDS:
        if cmd in ALLOWED[state]:
            cond = CONDITIONS.get((state, cmd))
            parts.append(f"{cmd} ({'append only' if cond == 'append' else 'safe keys only'})" if cond else cmd)
    return ", ".join(parts)


def refusal(state: State, cmd: str, why: str = "") -> ProtocolError:
    """The error for ``cmd`` refused in ``state``: ``fault`` while a fault is latched, else
    ``bad_state``; naming the state, the command, what is allowed and how to get there."""
    state = State(state)
    code = "fault" if state is State.FAULT else "bad_state"
    detail = f" ({why})" if why else ""
    return ProtocolError(
        code,
        f"in state {state}: command {cmd} not allowed{detail}; allowed in {state}: {_allowed_text(state)}; "
        f"{_HOW_TO[state]}",
    )


def next_state(
    state: State | str,
    cmd: str,
    *,
    append: bool = False,
    keys: Sequence[str] | None = None,
    safe_keys: Sequence[str] | frozenset[str] = frozenset(),
) -> State:
    """The state after ``cmd`` in ``state``, or the reason it is refused.

    Parameters
    ----------
    state : State
        The loop's state (a ``str`` of one of its values is accepted).
    cmd : str
        The command, one of :data:`COMMANDS`.
    append : bool
        ``load_reference``'s ``append`` flag.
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
        ``state`` is not a :class:`State` (a bug in the caller).
    """
    try:
        state = State(state)
    except ValueError:
        raise ValueError(f"unknown state {state!r}; states: {', '.join(State)}") from None
    if cmd not in COMMANDS:
        raise ProtocolError("unknown_command", f"unknown command {short(cmd)}; commands: {', '.join(COMMANDS)}")
    after = TRANSITIONS.get((state, cmd))
    if after is None:
        raise refusal(state, cmd)
    cond = CONDITIONS.get((state, cmd))
    if cond == "append" and not append:
        raise refusal(state, cmd, 'only with "append": true, to add samples to the running trajectory')
    if cond == "safe_keys":
        safe = frozenset(safe_keys)
        if keys is None:
            raise refusal(state, cmd, "the keys to change are needed to check them against the safe ones")
        unsafe = sorted(set(keys) - safe)
        if unsafe or not keys:
            listed = ", ".join(sorted(safe)) or "none"
            raise refusal(state, cmd, f"keys {unsafe} cannot change while running; safe while running: {listed}")
    return after


def after_event(state: State | str, event: Event | str) -> State:
    """The state after the loop reports ``event`` in ``state``.

    Raises ProtocolError ``bad_state`` for a pair not in :data:`EVENTS` (``done`` while not
    stopping), so the server can log the surprise instead of changing state.
    """
    try:
        state = State(state)
    except ValueError:
        raise ValueError(f"unknown state {state!r}; states: {', '.join(State)}") from None
    after = EVENTS.get((state, Event(event)))
    if after is None:
        raise ProtocolError("bad_state", f"in state {state}: loop event {event!r} not expected "
                                         f"(events: {', '.join(Event)})")
    return after
