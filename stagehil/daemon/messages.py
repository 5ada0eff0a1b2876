"""What the service process and the loop process say to each other over their pipe.

Every call carries an ``id``; its reply carries the same one. The service waits for the
reply to its own call only and drops any other (a reply that came after its call had
already timed out), so a late answer can never be read as the answer to the next command.
Besides replies, the loop sends *events* (``id`` None): a fault it latched by itself, the
end of a stop ramp, the end of an identification excitation. Those are what the service logs.

The pipe is private to the two processes of one daemon (a ``multiprocessing`` pipe); nothing
here reaches the ZeroMQ wire, which carries JSON only.

Internal commands (:class:`Internal`) are the service's own; a client cannot send them, as
``protocol.decode_request`` accepts only ``protocol.COMMANDS``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any


class Internal(str, Enum):
    """Commands only the service sends to the loop."""

    PEEK = "peek"  # state, trajectory length, job: what the service checks before writing shared memory
    LOAD = "load"  # the new trajectory is in the shared buffer: play it from now on
    JOB_BEGIN = "job_begin"  # an identification excitation is in the job's shared memory: play it
    JOB_END = "job_end"  # let go of the job's shared memory
    RELOAD_MODEL = "reload_model"  # the identify job wrote a model: rebuild the controller on it
    SHUTDOWN = "shutdown"  # ramp the outputs to the safe value and end


@dataclass(frozen=True, slots=True)
class Call:
    """A command to the loop: a protocol command name or an :class:`Internal` value."""

    id: int
    cmd: str
    args: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class Reply:
    """The loop's answer to the :class:`Call` with the same ``id``."""

    id: int
    ok: bool
    result: Any = None
    code: str = ""
    message: str = ""


@dataclass(frozen=True, slots=True)
class Event:
    """Something the loop did by itself: ``kind`` is ``fault``, ``done`` or ``job_done``."""

    kind: str
    message: str = ""
    state: str = ""
