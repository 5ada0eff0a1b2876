"""What the service process and the loop process say to each other.

Every call carries an ``id``; its reply carries the same one. The service waits for the
reply to its own call only and drops any other (a reply that came after its call had
already timed out), so a late answer can never be read as the answer to the next command.
Besides replies, the loop sends *events*: a fault it latched by itself, the end of a stop
ramp, the end of an identification excitation. Those are what the service logs.

Calls and replies go through two :class:`Mailbox` es in shared memory, so the loop makes no
system call to take a command or to answer it (on this kind of virtual machine a pipe write
that wakes the other process costs the writer 15-40 us, with a tail past the 100 us period).
Events, which are rare, go through the processes' pipe. Both are private to the two
processes of one daemon: nothing here reaches the ZeroMQ wire, which carries JSON only.

Internal commands (:class:`Internal`) are the service's own; a client cannot send them, as
``protocol.decode_request`` accepts only ``protocol.COMMANDS``.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, NamedTuple

from stagehil.errors import StagehilError


class Internal(StrEnum):
    """Commands only the service sends to the loop (a ``str`` enum: ``Internal.PEEK == "peek"``)."""

    PEEK = "peek"  # state, trajectory length, job: what the service checks before writing shared memory
    CONTROLLER = "controller"  # the controller's description (name, params, fields, safe keys)
    LOAD = "load"  # the new trajectory is in the shared buffer: play it from now on
    JOB_BEGIN = "job_begin"  # an identification excitation is in the job's shared memory: play it
    JOB_END = "job_end"  # let go of the job's shared memory
    RELOAD_MODEL = "reload_model"  # the identify job wrote a model: rebuild the controller on it
    LATCH_FAULT = "latch_fault"  # a fault the service saw (the amplifier's link lost): args cause, message
    SHUTDOWN = "shutdown"  # ramp the outputs to the safe value and end


# The internal commands' arguments, typed: the service builds them and sends them as a dict
# (``dataclasses.asdict``: a call pickles through C code only), the loop builds them again from
# it before its handler runs (``loopproc``). The commands not named here take none (:class:`NoArgs`).

@dataclass(frozen=True, slots=True)
class NoArgs:
    """No arguments."""


@dataclass(frozen=True, slots=True)
class LoadArgs:
    """``load``: ``samples`` new samples are in the shared buffer from index ``at`` (where the
    service believed the end was, for an append), named ``name``."""

    samples: int
    name: str
    append: bool
    at: int
    learn_frame: int = 0  # learning control on frames of this many samples (0: none; table 0 is posted)
    learn_settle: int = 0  # frames a new table is blended in over


@dataclass(frozen=True, slots=True)
class JobBeginArgs:
    """``job_begin``: the excitation, ``samples`` long, is in shared-memory block ``shm``."""

    shm: str
    samples: int


@dataclass(frozen=True, slots=True)
class ReloadModelArgs:
    """``reload_model``: the stage model file the job wrote."""

    path: str


@dataclass(frozen=True, slots=True)
class LatchFaultArgs:
    """``latch_fault``: a fault the service saw, with its cause (``FAULT_CAUSES``' key) and text."""

    cause: str
    message: str


INTERNAL_ARGS: dict[Internal, type] = {
    Internal.PEEK: NoArgs, Internal.CONTROLLER: NoArgs, Internal.LOAD: LoadArgs, Internal.JOB_BEGIN: JobBeginArgs,
    Internal.JOB_END: NoArgs, Internal.RELOAD_MODEL: ReloadModelArgs, Internal.LATCH_FAULT: LatchFaultArgs,
    Internal.SHUTDOWN: NoArgs,
}
"""Each internal command's argument type."""


class EventKind(StrEnum):
    """What the loop reports by itself (:class:`Event`); its value is what is logged and compared."""

    FAULT = "fault"  # it latched a fault (with its cause)
    DONE = "done"  # a stop's ramp ended: idle
    JOB_DONE = "job_done"  # an identification excitation ended (message "aborted" when a fault cut it)


class Call(NamedTuple):
    """A command to the loop: a protocol command name or an :class:`Internal` value.

    (Named tuples, not dataclasses: they pickle through C code only, which matters to a loop
    that answers between two 100 us cycles.)"""

    id: int
    cmd: str
    args: dict = {}


class Reply(NamedTuple):
    """The loop's answer to the :class:`Call` with the same ``id``."""

    id: int
    ok: bool
    result: Any = None
    code: str = ""
    message: str = ""


class Event(NamedTuple):
    """Something the loop did by itself: ``kind`` is an :class:`EventKind` (``fault`` with its
    ``cause``, ``done`` or ``job_done``)."""

    kind: EventKind
    message: str = ""
    state: str = ""
    cause: str = ""  # a fault's cause (``stagehil.runtime.safety.FAULT_CAUSES``)
    k: int = -1  # the first cycle of ``state`` (the loop's ``state_k``); -1: not said


class Mailbox:
    """One message at a time, from one writer to one reader, in a shared-memory block.

    Layout: two int64 (``seq``, ``nbytes``), then the pickled message. A seqlock: the writer
    sets ``seq`` to 0 ("being written"), stores the message and its size, then the new
    ``seq`` (x86 keeps stores in order, so a reader sees the new ``seq`` only after the
    message is in place). The reader polls :attr:`seq`, one memory read, and :meth:`take`
    reads ``seq`` again after its copy: a message rewritten meanwhile is read again, never
    returned torn. Sequence numbers start at 1.

    The daemon's two boxes never have a message overwritten unread in normal running: the
    service posts a call only after the reply to the previous one, or after giving up on it.
    """

    HEADER = 16
    SIZE = 256 * 1024  # a status reply is about 1 kB

    def __init__(self, buf):
        self._view = memoryview(buf)
        self._hdr = self._view[: self.HEADER].cast("q")
        self._data = self._view[self.HEADER :]

    @property
    def seq(self) -> int:
        """The ``seq`` of the last message posted (0: none yet)."""
        return self._hdr[0]

    def post(self, seq: int, message: Any) -> None:
        data = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
        n = len(data)
        if n > self._data.nbytes:
            raise StagehilError(f"a message of {n} bytes does not fit the {self._data.nbytes}-byte mailbox")
        self._hdr[0] = 0
        self._data[:n] = data
        self._hdr[1] = n
        self._hdr[0] = seq

    def take(self) -> tuple[int, Any]:
        """``(seq, message)`` of the last message posted."""
        while True:
            seq = self._hdr[0]
            if seq == 0:  # being written, or nothing yet
                continue
            data = bytes(self._data[: self._hdr[1]])
            if self._hdr[0] == seq:
                return seq, pickle.loads(data)

    def release(self) -> None:
        """Let go of the views (before the shared block is closed)."""
        self._hdr.release()
        self._data.release()
        self._view.release()
