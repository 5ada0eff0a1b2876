"""The loaded trajectory in shared memory, and where the loop is in it.

The service process validates a trajectory (or a chunk of one) and copies it into a
preallocated shared buffer; the loop process is then told only how many samples there are
now. So loading and appending cost the loop O(1), whatever their size, and no array crosses
the pipe. The buffer holds the *source* trajectory exactly as loaded (chunks appended in
order); a start blends its first samples from where the stage is into a private copy
(:class:`Playback`), so a later start plays the source again, not the last ramp-in.

Who writes when (the reason no lock is needed):

- a replacing load is written only while the loop is ``idle``, when it reads nothing from
  the buffer (the service asks first, and the loop cannot leave ``idle`` for ``running``
  without a command, which only the service sends);
- an append is written past the last sample the loop knows of, before the loop is told the
  new length. The loop's look-ahead window may read the two padding samples right after the
  end while they are overwritten by the chunk's first two: either value is a checked setpoint
  and one of the two it was always going to see (aligned float64 stores do not tear).
"""

from __future__ import annotations

import math
from multiprocessing import shared_memory

import numpy as np

from stagehil.numerics.reference import ramp_in_blend
from stagehil.runtime.learnplay import CHUNK, CorrectionTrack

PAD = 2
"""Copies of the last sample after the end: the two-step look-ahead window ``yd[j:j+3]``
holds the last setpoint after the trajectory ends."""

RAMP_IN_S = 0.2
"""Longest blend from the stage's position into a trajectory at ``start`` (s); at most half
the trajectory."""


class _SharedBlock:
    """A shared-memory block the service creates (the owner, who unlinks it) and the loop
    process attaches to; ``close`` drops this process's views and mapping."""

    _views: tuple[str, ...] = ()

    def __init__(self, shm: shared_memory.SharedMemory, *, owner: bool):
        self._shm, self._owner = shm, owner

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:
        for view in self._views:
            setattr(self, view, None)
        try:
            self._shm.close()
        except BufferError:  # a view is still alive somewhere; the mapping goes with the process
            pass

    def unlink(self) -> None:
        if self._owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass


class TrajectoryBuffer(_SharedBlock):
    """``capacity`` setpoints (um, float64) plus :data:`PAD`, in a shared-memory block.

    The service creates it (:meth:`create`, the owner unlinks it) and writes; the loop
    process attaches (:meth:`attach`) and reads :attr:`array`.
    """

    _views = ("array",)

    def __init__(self, shm: shared_memory.SharedMemory, capacity: int, *, owner: bool):
        super().__init__(shm, owner=owner)
        self.capacity = int(capacity)
        self.array = np.ndarray((self.capacity + PAD,), dtype=np.float64, buffer=shm.buf)

    @classmethod
    def create(cls, capacity: int) -> "TrajectoryBuffer":
        shm = shared_memory.SharedMemory(create=True, size=8 * (int(capacity) + PAD))
        return cls(shm, capacity, owner=True)

    @classmethod
    def attach(cls, name: str, capacity: int) -> "TrajectoryBuffer":
        return cls(shared_memory.SharedMemory(name=name), capacity, owner=False)

    def write(self, at: int, samples: np.ndarray) -> None:
        """Samples ``at .. at + len - 1`` of the source (:func:`write_samples`)."""
        write_samples(self.array, at, samples)


def write_samples(array: np.ndarray, at: int, samples: np.ndarray) -> None:
    """Samples ``at .. at + len - 1`` of a source trajectory into ``array``, then the
    :data:`PAD` copies of the last one after them.

    The caller checked ``at + len(samples) + PAD <= array.size`` and that the loop is not
    reading this range (see the module doc).
    """
    m = samples.size
    array[at : at + m] = samples
    array[at + m : at + m + PAD] = samples[-1]


LEARN_MAX_FRAME = 100_000
"""The longest frame (samples) learning control takes in the daemon: 10 s at 10 kHz."""


class LearnTables(_SharedBlock):
    """Learning control's tables in shared memory: two slots of a frame each, and a header
    ``(posted id, posted slot)``. The service writes a new table into the slot the loop is
    not playing, then the header (:meth:`post`); the loop takes it at its next frame boundary
    and blends it in. The service posts the next table only after it has measured frames
    played with this one throughout, so a slot is never written while the loop reads it."""

    HEADER = 2
    _views = ("header", "slots")

    def __init__(self, shm: shared_memory.SharedMemory, *, owner: bool):
        super().__init__(shm, owner=owner)
        self.header = np.ndarray((self.HEADER,), dtype=np.int64, buffer=shm.buf)
        self.slots = np.ndarray((2, LEARN_MAX_FRAME), dtype=np.float64, buffer=shm.buf, offset=8 * self.HEADER)

    @classmethod
    def create(cls) -> "LearnTables":
        shm = shared_memory.SharedMemory(create=True, size=8 * (cls.HEADER + 2 * LEARN_MAX_FRAME))
        tables = cls(shm, owner=True)
        tables.header[:] = (-1, 0)
        return tables

    @classmethod
    def attach(cls, name: str) -> "LearnTables":
        return cls(shared_memory.SharedMemory(name=name), owner=False)

    def post(self, table: np.ndarray, table_id: int) -> None:
        """``table`` (one frame) as table ``table_id``: into the slot not posted last, then the header."""
        slot = 1 - int(self.header[1]) if self.header[0] >= 0 else 0
        self.slots[slot, : table.size] = table
        self.header[1] = slot
        self.header[0] = table_id  # last: the loop reads the id, then the slot it names

    def posted(self) -> tuple[int, int]:
        """``(id, slot)`` of the table posted last (id -1: none)."""
        return int(self.header[0]), int(self.header[1])


class Playback:
    """The loop's position in the source trajectory (``src``, a view of the shared buffer).

    ``start(y_um)`` blends the first samples from ``y_um`` (:func:`stagehil.numerics.reference.ramp_in_blend`,
    the same quintic as ``with_ramp_in``) into :attr:`ramp`, a private array; :meth:`window`
    then returns ``(yd(j), yd(j+1), yd(j+2))`` from the ramp while ``j`` is inside it and
    from the source after, and holds the last setpoint at the end.

    With learning control (:meth:`learn`), :meth:`window` returns the command: those setpoints
    plus the learned correction (``stagehil.runtime.learnplay.CorrectionTrack``, written a
    chunk ahead, a new table taken at a frame boundary), and :attr:`yd_now` is the setpoint
    itself, what the cycle's row and error are against.
    """

    def __init__(self, src: np.ndarray, dt_s: float, tables: LearnTables | None = None):
        self.src = src
        self.dt_s = float(dt_s)
        self.n = 0  # source samples loaded (appended chunks included)
        self.name: str | None = None
        self.ramp = np.empty(math.ceil(RAMP_IN_S / self.dt_s) + 1 + PAD)
        self.n_ramp = 0
        self.j = 0
        self.tables = tables
        self.learn_frame = 0  # frame samples while learning, 0 when not
        self.learn_settle = 0
        self.track: CorrectionTrack | None = None
        self._cmd = np.empty(CHUNK + PAD + 1)
        self._seg = np.empty(CHUNK + PAD + 1)
        self._seg_j0 = self._seg_end = 0
        self.yd_now = math.nan
        self.j_now = 0  # the sample the last window was of
        self.correction_now = 0.0

    def load(self, n: int, name: str, *, learn_frame: int = 0, learn_settle: int = 0) -> None:
        """A new source of ``n`` samples is in the buffer (replaces the old one); learning
        control on frames of ``learn_frame`` samples (0: none)."""
        self.n, self.name, self.j, self.n_ramp = int(n), name, 0, 0
        self.learn_frame, self.learn_settle, self.track = int(learn_frame), int(learn_settle), None

    @property
    def learning(self) -> bool:
        return self.learn_frame > 0

    def stop_learning(self) -> None:
        """The correction off (the controller it was learned with changed)."""
        self.learn_frame, self.track = 0, None

    def extend(self, m: int) -> None:
        """``m`` more samples follow the last one (an append)."""
        self.n += int(m)

    def start(self, y_um: float) -> None:
        """Play from the first sample, blended from the stage's position ``y_um``."""
        ramp_s = min(RAMP_IN_S, 0.5 * self.n * self.dt_s)
        blend = ramp_in_blend(y_um - self.src[0], dt_s=self.dt_s, ramp_s=ramp_s, n_max=self.n)
        k = blend.size
        np.add(self.src[:k], blend, out=self.ramp[:k])
        self.ramp[k : k + PAD] = self.src[k : k + PAD]
        self.n_ramp, self.j = k, 0
        if self.learning:
            n_frame = self.learn_frame
            self.track = track = CorrectionTrack(n_frame, blend_n=self.learn_settle * n_frame, n_ramp=k,
                                                 end_at=(self.n // n_frame) * n_frame)
            table_id, slot = self.tables.posted()
            track.use(self.tables.slots[slot, :n_frame], max(table_id, 0))
            self._seg_j0 = self._seg_end = 0

    def window(self) -> np.ndarray:
        """This cycle's setpoints ``yd[j : j + 3]``, then advance (held at the last sample);
        while learning, the command (the class doc)."""
        j = self.j
        w = self.ramp[j : j + 3] if j < self.n_ramp else self.src[j : j + 3]
        if j < self.n - 1:
            self.j = j + 1
        if self.track is None:
            return w
        self.yd_now, self.j_now = w.item(0), j
        if j >= self._seg_end:
            self._next_segment(j)
        i = j - self._seg_j0
        out = self._cmd[i : i + 3]
        self.correction_now = out.item(0) - self.yd_now
        return out

    def _next_segment(self, j: int) -> None:
        """The command from sample ``j`` to the next frame boundary (at most ``CHUNK``), and the
        table: at a boundary a blend that ran its course ends and a newly posted one begins.
        Past the source's end (the last setpoint held) the window repeats the held value."""
        track, n_frame = self.track, self.learn_frame
        if j % n_frame == 0:
            track.settle(j)
            table_id, slot = self.tables.posted()
            if table_id > track.table_id and track.blend_from < 0:
                track.begin_blend(self.tables.slots[slot, :n_frame], table_id, j)
        end = min(j + CHUNK, (j // n_frame + 1) * n_frame)
        m = end - j + PAD
        seg = self._seg[:m]
        # the setpoints the loop plays at j .. end + 1: the ramp, the source, the last one held
        a = min(m, max(0, self.n_ramp - j))
        if a:
            seg[:a] = self.ramp[j : j + a]
        b = min(m, max(a, self.n + PAD - j))
        if b > a:
            seg[a:b] = self.src[j + a : j + b]
        if b < m:
            seg[b:] = self.src[self.n - 1]
        track.fill(j, seg, self._cmd[:m])
        self._seg_j0, self._seg_end = j, end

    def info(self, *, playing: bool) -> dict | None:
        """The ``reference`` object of ``status`` (None when nothing is loaded)."""
        if self.n == 0:
            return None
        remaining = self.n - 1 - self.j if playing else 0
        return {"name": self.name, "samples": self.n, "dt": self.dt_s, "duration_s": self.n * self.dt_s,
                "remaining": max(0, remaining)}
