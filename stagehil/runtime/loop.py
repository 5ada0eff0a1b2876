"""The fixed-rate loop engine: clocks, deadlines, timing statistics, the telemetry ring, real-time setup.

Timing model
------------
Cycle ``k`` is due at the absolute deadline ``t0 + j * period`` on a monotonic clock, where
``j`` is the deadline slot (``j == k`` until a deadline is missed). Deadlines are computed from
``t0`` every time, never as ``now + period``, so a late or slow cycle does not shift the grid
and the loop does not drift: after a million cycles the millionth deadline is exactly
``t0 + 1e6 * period`` (the period is kept as an exact fraction of nanoseconds, so 3 kHz does not
accumulate a rounding error either).

Waiting for a deadline is "sleep, then spin": ``time.sleep`` until ``spin_ns`` before it (a
sleep's wake-up is late by tens of microseconds, more on a virtual machine), then a busy loop
on the clock to the deadline itself. At 10-20 kHz the whole period is inside the spin window
and the loop never sleeps.

Each cycle records two figures, in integer nanoseconds, into fixed-bin histograms
(:class:`TimingStats`): the *jitter* ``|start - deadline|`` and the *compute time*
``end - start``. A cycle *overruns* when it ends after the next deadline; the engine then
skips the deadline slots that have already passed (counted as ``missed_deadlines``) rather
than running catch-up cycles back to back, and a run of more than ``overrun_fault_after``
consecutive overruns raises :class:`LoopOverrunFault`. Nothing is printed or logged from the
loop; statistics are read afterwards (or by whoever owns the engine, between runs).

The GIL
-------
A CPython thread that holds the GIL keeps it for up to ``sys.getswitchinterval()`` (5 ms by
default) before the interpreter forces a hand-over. Any other Python thread in the loop's
process can therefore delay a cycle by milliseconds. The loop is meant to run in a process
that does nothing else: sockets, serialisation, logging and recording live in other processes
and talk to it through shared memory (:class:`TelemetryRing`). :func:`realtime_setup` reports
how many OS threads the process has, so a stray one is visible.

Telemetry ring
--------------
:class:`TelemetryRing` is a preallocated ``(capacity, n_fields)`` float64 array plus a
monotonically increasing ``rows_written`` counter, optionally inside a
``multiprocessing.shared_memory`` block so that a publisher in another process can drain it.
The loop writes row ``k`` in place and then the counter (a single aligned int64 store), so a
reader never sees a counter ahead of its rows; a reader detects the rows the writer lapped
before or during its copy and reports them as dropped.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import sys
import time
from fractions import Fraction
from typing import Callable, NamedTuple, Protocol, runtime_checkable

import numpy as np

from stagehil.errors import ParameterError, StagehilError, UnavailableError

__all__ = [
    "Clock",
    "MonotonicClock",
    "FakeClock",
    "TimingStats",
    "histogram_percentiles_us",
    "TelemetryRing",
    "RingRead",
    "LoopEngine",
    "LoopOverrunFault",
    "RealtimeError",
    "realtime_setup",
    "realtime_restore",
    "realtime_report",
    "DEFAULT_SPIN_NS",
    "DEFAULT_OVERRUN_FAULT_AFTER",
]

DEFAULT_SPIN_NS = 300_000
"""Busy-wait window before a deadline, ns. A ``time.sleep`` wake-up was measured late by
~35 us median and up to ~200 us (SCHED_FIFO, on a VM), so sleeping stops this far ahead."""

DEFAULT_OVERRUN_FAULT_AFTER = 10
"""Consecutive overruns tolerated before :class:`LoopOverrunFault` (the 11th is a fault)."""


class LoopOverrunFault(StagehilError, RuntimeError):
    """More consecutive cycles overran their period than allowed.

    Raised by :meth:`LoopEngine.run` straight after the offending cycle's ``cycle_fn``
    returned; the engine does nothing else. The caller puts the outputs in their safe state.
    """


class RealtimeError(UnavailableError):
    """``realtime = "require"`` and the OS refused part of the real-time setup.

    The message names what was refused and how to grant it.
    """


# ---------------------------------------------------------------------------------------------
# Clocks


@runtime_checkable
class Clock(Protocol):
    """What the loop needs from time: a monotonic now and a wait until an absolute instant.

    Both in integer nanoseconds on the clock's own (arbitrary) epoch.
    """

    def now_ns(self) -> int: ...

    def sleep_until_ns(self, t_ns: int) -> None: ...


class MonotonicClock:
    """``CLOCK_MONOTONIC`` (``time.monotonic_ns``); waits by sleeping, then spinning.

    Parameters
    ----------
    spin_ns : int
        How long before a deadline to stop sleeping and busy-wait, ns. ``sleep_until_ns`` calls
        ``time.sleep`` only when the deadline is more than ``spin_ns`` away, and always returns
        at or after the deadline (never before it).
    """

    def __init__(self, spin_ns: int = DEFAULT_SPIN_NS):
        if isinstance(spin_ns, bool) or not isinstance(spin_ns, int) or spin_ns < 0:
            raise ParameterError(f"spin_ns must be an integer >= 0 (nanoseconds), got {spin_ns!r}")
        self.spin_ns = spin_ns
        # ``now_ns`` is ``time.monotonic_ns`` itself (an attribute, not a method): one Python
        # call less per clock read in the loop.
        self.now_ns = time.monotonic_ns

    def sleep_until_ns(self, t_ns: int) -> None:
        now = time.monotonic_ns
        ahead = t_ns - now() - self.spin_ns
        if ahead > 0:
            time.sleep(ahead * 1e-9)
        while now() < t_ns:
            pass


class FakeClock:
    """A clock for tests: time moves only when the loop sleeps or the test says so.

    ``sleep_until_ns(t)`` jumps to ``t`` (if it is in the future) plus any wake-up delay
    injected with :meth:`delay_next_wake` and the constant ``wake_latency_ns``. A cycle
    function simulates its compute time with :meth:`advance`.
    """

    def __init__(self, start_ns: int = 0, *, wake_latency_ns: int = 0):
        self.t_ns = int(start_ns)
        self.wake_latency_ns = int(wake_latency_ns)
        self.sleeps = 0
        self._pending_ns = 0

    def now_ns(self) -> int:
        return self.t_ns

    def sleep_until_ns(self, t_ns: int) -> None:
        self.sleeps += 1
        if t_ns > self.t_ns:
            self.t_ns = t_ns
        self.t_ns += self.wake_latency_ns + self._pending_ns
        self._pending_ns = 0

    def advance(self, ns: int) -> None:
        """Let ``ns`` nanoseconds pass (a cycle's compute time, a stall)."""
        self.t_ns += int(ns)

    def delay_next_wake(self, ns: int) -> None:
        """The next ``sleep_until_ns`` returns ``ns`` late (a late wake-up from the OS)."""
        self._pending_ns += int(ns)


# ---------------------------------------------------------------------------------------------
# Timing statistics


class TimingStats:
    """Per-cycle timing as fixed-bin histograms: jitter and compute time, plus overrun counters.

    Both histograms cover ``[0, range_periods * period)`` in bins of ``bin_ns`` nanoseconds,
    plus one overflow bin; they are preallocated ``int64`` numpy arrays (``jitter_hist``,
    ``compute_hist``), so recording a cycle allocates nothing that lives on and costs a few
    integer operations and one array increment per histogram. The exact maxima are tracked
    beside them.

    Percentiles come from the histogram: :meth:`summary` reports, for quantile q, the upper
    edge of the first bin whose cumulative count reaches ``q * cycles`` (capped at the exact
    maximum, and the maximum itself when that bin is the overflow bin). The reported value is
    therefore never below the true quantile and at most one bin above it.

    Parameters
    ----------
    period_s : float
        The loop period, s (> 0); sets the histogram range.
    bin_ns : int
        Bin width, ns (default 100 ns). Widened automatically if the range would need more
        than ``max_bins`` bins (very slow loops).
    range_periods : float
        Histogram range in periods (default 10).
    """

    def __init__(
        self, period_s: float, *, bin_ns: int = 100, range_periods: float = 10.0, max_bins: int = 200_000, buffer=None
    ):
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise ParameterError(f"period_s must be a finite number > 0 (seconds), got {period_s!r}")
        if isinstance(bin_ns, bool) or not isinstance(bin_ns, int) or bin_ns < 1:
            raise ParameterError(f"bin_ns must be an integer >= 1 (nanoseconds), got {bin_ns!r}")
        if not (math.isfinite(range_periods) and range_periods > 0):
            raise ParameterError(f"range_periods must be > 0, got {range_periods!r}")
        range_ns = max(1, int(math.ceil(range_periods * period_s * 1e9)))
        self.bin_ns = max(bin_ns, -(-range_ns // max_bins))
        self.n_bins = -(-range_ns // self.bin_ns)  # regular bins; index n_bins is the overflow bin
        self.period_s = float(period_s)
        if buffer is None:
            buffer = bytearray(self.nbytes)
        hists = np.ndarray((2, self.n_bins + 1), dtype=np.int64, buffer=buffer)
        self.jitter_hist, self.compute_hist = hists[0], hists[1]
        # memoryviews: an element increment through them is ~2x cheaper than numpy indexing
        self._jmv = memoryview(self.jitter_hist)
        self._cmv = memoryview(self.compute_hist)
        self.reset()

    @property
    def nbytes(self) -> int:
        """Bytes of the two histograms: the size of a ``buffer`` to keep them in (shared memory,
        so that another process can read the percentiles without asking the loop)."""
        return 2 * 8 * (self.n_bins + 1)

    def reset(self) -> None:
        """Forget everything recorded (the arrays are zeroed in place)."""
        self.jitter_hist[:] = 0
        self.compute_hist[:] = 0
        self.cycles = 0
        self.overruns = 0
        self.overruns_late_start = 0  # of those: the start was already later than the cycle took
        self.consecutive_overruns = 0
        self.max_consecutive_overruns = 0
        self.jitter_max_ns = 0
        self.compute_max_ns = 0

    def record(self, jitter_ns: int, compute_ns: int, overrun: bool = False) -> None:
        """One cycle: its start's distance from the deadline and its compute time (int ns).

        ``overrun``: the cycle ended after the next deadline. Negative values are taken by
        magnitude (a start before the deadline is jitter too).
        """
        if jitter_ns < 0:
            jitter_ns = -jitter_ns
        if compute_ns < 0:
            compute_ns = -compute_ns
        nb = self.n_bins
        i = jitter_ns // self.bin_ns
        self._jmv[i if i < nb else nb] += 1
        i = compute_ns // self.bin_ns
        self._cmv[i if i < nb else nb] += 1
        if jitter_ns > self.jitter_max_ns:
            self.jitter_max_ns = jitter_ns
        if compute_ns > self.compute_max_ns:
            self.compute_max_ns = compute_ns
        self.cycles += 1
        if overrun:
            self.overruns += 1
            if jitter_ns > compute_ns:
                self.overruns_late_start += 1
            c = self.consecutive_overruns + 1
            self.consecutive_overruns = c
            if c > self.max_consecutive_overruns:
                self.max_consecutive_overruns = c
        else:
            self.consecutive_overruns = 0

    def summary(self, which: str = "jitter", *, max_ns: int | None = None) -> dict[str, float]:
        """``{"p50", "p99", "p999", "max"}`` in microseconds for ``"jitter"`` or ``"compute"``.

        ``max_ns`` replaces the tracked maximum: a reader in another process sees the
        histograms (shared ``buffer``) but not the writer's attributes, so it passes the
        maximum the writer reported.
        """
        if which == "jitter":
            hist, top = self.jitter_hist, self.jitter_max_ns
        elif which == "compute":
            hist, top = self.compute_hist, self.compute_max_ns
        else:
            raise ParameterError(f"which must be 'jitter' or 'compute', got {which!r}")
        return histogram_percentiles_us(hist, self.bin_ns, top if max_ns is None else int(max_ns))

    def report(self) -> dict:
        """Counters and both summaries, JSON-ready (the timing part of `bench loop --json`).

        The overruns are split by what made them: ``overruns_late_start``, the cycle began
        later than its own compute took (the machine held the loop before the cycle ran), and
        ``overruns_long_compute``, the rest (the cycle's own time ran past the next deadline,
        its work or a stall in the middle of it).
        """
        return {
            "cycles": self.cycles,
            "overruns": self.overruns,
            "overruns_late_start": self.overruns_late_start,
            "overruns_long_compute": self.overruns - self.overruns_late_start,
            "max_consecutive_overruns": self.max_consecutive_overruns,
            "jitter_us": self.summary("jitter"),
            "compute_us": self.summary("compute"),
        }


def histogram_percentiles_us(hist: np.ndarray, bin_ns: int, max_ns: int) -> dict[str, float]:
    """p50, p99, p99.9 and max (us) of a :class:`TimingStats` histogram (last bin: overflow).

    For quantile q: the upper edge of the first bin whose cumulative count reaches ``q * n``,
    capped at ``max_ns``, and ``max_ns`` itself when that bin is the overflow bin. All zeros
    when the histogram is empty.
    """
    n = int(hist.sum())
    if n == 0:
        return {"p50": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0}
    n_bins = hist.size - 1
    cum = np.cumsum(hist)
    out = {}
    for key, q in (("p50", 0.5), ("p99", 0.99), ("p999", 0.999)):
        b = int(np.searchsorted(cum, q * n, side="left"))
        v = max_ns if b >= n_bins else min((b + 1) * bin_ns, max_ns)
        out[key] = v / 1000.0
    out["max"] = max_ns / 1000.0
    return out


# ---------------------------------------------------------------------------------------------
# Telemetry ring

_HDR_SLOTS = 8  # int64 header slots; rows start after them (64 bytes, cache-line aligned)
_HDR_BYTES = 8 * _HDR_SLOTS
_SLOT_WRITTEN, _SLOT_CAPACITY, _SLOT_FIELDS, _SLOT_MAGIC, _SLOT_DONE = 0, 1, 2, 3, 4
_MAGIC = 0x5354_4147_5249_4E47  # "STAGRING"


class RingRead(NamedTuple):
    """What :meth:`TelemetryRing.read_since` returns.

    ``rows`` (a copy, ``(n, n_fields)``) are the rows of cycles ``start .. start + n - 1``;
    ``dropped`` is how many rows after the requested count the writer overwrote before they
    could be read (``start - count``). The next call should pass ``start + n``.
    """

    start: int
    rows: np.ndarray
    dropped: int


class TelemetryRing:
    """A preallocated ring of telemetry rows and a monotonically increasing write count.

    Memory layout (the same in a private buffer and in shared memory): 8 int64 header slots
    (``rows_written``, ``capacity``, ``n_fields``, a magic number, a "writer done" flag, 3
    spare), then ``capacity x n_fields`` little-endian float64 rows, row-major. Row ``k`` lives
    at slot ``k % capacity``.

    One writer (the loop) calls ``row(k)``, fills it, then ``commit(k)``, which stores
    ``rows_written = k + 1`` after the row. Readers (the publisher) call :meth:`read_since`.
    While ``rows_written == w`` the writer may already be filling row ``w``, i.e. overwriting
    row ``w - capacity``; so a reader can hold at most ``capacity - 1`` unread rows, and rows it
    could not copy before the writer came round are reported as dropped.

    Use ``TelemetryRing(capacity, n_fields)`` within one process, or
    :meth:`create` / :meth:`attach` to share it between processes.
    """

    def __init__(self, capacity: int, n_fields: int, *, _buffer=None, _shm=None, _owner: bool = True):
        for key, v, lo in (("capacity", capacity, 2), ("n_fields", n_fields, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ParameterError(f"{key} must be an integer >= {lo}, got {v!r}")
        capacity, n_fields = int(capacity), int(n_fields)
        nbytes = self.nbytes_for(capacity, n_fields)
        buf = _buffer if _buffer is not None else bytearray(nbytes)
        self._shm = _shm
        self._owner = _owner
        self.capacity = capacity
        self.n_fields = n_fields
        self._hdr = memoryview(buf)[:_HDR_BYTES].cast("q")
        self.array = np.ndarray((capacity, n_fields), dtype="<f8", buffer=buf, offset=_HDR_BYTES)
        """The ``(capacity, n_fields)`` row storage, a view on the ring's buffer."""
        if _owner:
            self._hdr[_SLOT_WRITTEN] = 0
            self._hdr[_SLOT_CAPACITY] = capacity
            self._hdr[_SLOT_FIELDS] = n_fields
            self._hdr[_SLOT_MAGIC] = _MAGIC
            self._hdr[_SLOT_DONE] = 0

    @staticmethod
    def nbytes_for(capacity: int, n_fields: int) -> int:
        """Bytes of the block a ring of this shape needs (header included)."""
        return _HDR_BYTES + 8 * int(capacity) * int(n_fields)

    # -- shared memory ----------------------------------------------------------------------

    @classmethod
    def create(cls, name: str | None = None, *, capacity: int, n_fields: int) -> "TelemetryRing":
        """A new ring in a new shared-memory block (``name=None``: the OS picks one).

        The creating process owns the block: call :meth:`close` and then :meth:`unlink` when
        done (the multiprocessing resource tracker unlinks it if the process dies first).
        """
        from multiprocessing import shared_memory

        nbytes = cls.nbytes_for(capacity, n_fields)
        shm = shared_memory.SharedMemory(name=name, create=True, size=nbytes)
        try:
            return cls(capacity, n_fields, _buffer=shm.buf, _shm=shm, _owner=True)
        except BaseException:
            shm.close()
            shm.unlink()
            raise

    @classmethod
    def attach(cls, name: str, *, capacity: int | None = None, n_fields: int | None = None) -> "TelemetryRing":
        """Open an existing shared ring by name; ``capacity``/``n_fields``, if given, are checked.

        An attached ring reads (and may write); only the creator unlinks the block.
        """
        from multiprocessing import shared_memory

        shm = shared_memory.SharedMemory(name=name, create=False)
        try:
            hdr = memoryview(shm.buf)[:_HDR_BYTES].cast("q")
            magic, cap, nf = hdr[_SLOT_MAGIC], hdr[_SLOT_CAPACITY], hdr[_SLOT_FIELDS]
            hdr.release()
            if magic != _MAGIC:
                raise ParameterError(f"shared memory {name!r} is not a stagehil telemetry ring")
            if (capacity is not None and capacity != cap) or (n_fields is not None and n_fields != nf):
                raise ParameterError(
                    f"shared ring {name!r} is {cap} rows x {nf} fields, expected {capacity} x {n_fields}"
                )
            if shm.size < cls.nbytes_for(cap, nf):
                raise ParameterError(f"shared memory {name!r} is smaller than its ring header says")
            return cls(cap, nf, _buffer=shm.buf, _shm=shm, _owner=False)
        except BaseException:
            shm.close()
            raise

    @property
    def name(self) -> str | None:
        """The shared-memory block's name (to :meth:`attach` elsewhere), None for a private ring."""
        return None if self._shm is None else self._shm.name

    def close(self) -> None:
        """Drop this process's mapping of the block.

        Nothing taken from the ring may be used afterwards: numpy does not pin the shared
        buffer, so a view kept from ``array`` or :meth:`row` would point at unmapped memory.
        (:meth:`read_since` returns copies, which stay valid.)
        """
        hdr, self._hdr = self._hdr, None
        self.array = None
        if hdr is not None:
            hdr.release()
        if self._shm is not None:
            try:
                self._shm.close()
            except BufferError:  # an export of the buffer is still alive; the OS unmaps at exit
                pass

    def unlink(self) -> None:
        """Remove the shared-memory block's name (creator only; no-op for a private ring)."""
        if self._shm is not None and self._owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass

    # -- writer -----------------------------------------------------------------------------

    def row(self, k: int) -> np.ndarray:
        """The row to fill for cycle ``k`` (a view of slot ``k % capacity``)."""
        return self.array[k % self.capacity]

    def commit(self, k: int) -> None:
        """Row ``k`` is complete: publish ``rows_written = k + 1`` (one int64 store, after the row)."""
        self._hdr[0] = k + 1

    def write(self, k: int, values) -> None:
        """``row(k)[:] = values`` then ``commit(k)`` (convenience; the loop fills rows in place)."""
        self.array[k % self.capacity] = values
        self._hdr[0] = k + 1

    def finish(self) -> None:
        """Tell readers the writer is done: no row after ``rows_written`` will come."""
        self._hdr[_SLOT_DONE] = 1

    @property
    def finished(self) -> bool:
        return bool(self._hdr[_SLOT_DONE])

    @property
    def rows_written(self) -> int:
        """Rows committed since the ring was created (cycles ``0 .. rows_written - 1``)."""
        return self._hdr[_SLOT_WRITTEN]

    # -- reader -----------------------------------------------------------------------------

    def read_since(self, count: int) -> RingRead:
        """Copy the rows committed after the first ``count`` (a reader's own position).

        Returns ``RingRead(start, rows, dropped)``: ``rows`` are cycles ``start ..
        start + len(rows) - 1`` (``start >= count``), ``dropped = start - count`` rows were
        overwritten before they could be copied (at most ``capacity - 1`` rows are ever
        readable, see the class doc). Safe against a concurrent writer in another process:
        the count is re-read after the copy and rows the writer reached meanwhile are cut.
        """
        if count < 0:
            raise ParameterError(f"count must be >= 0, got {count!r}")
        cap, hdr = self.capacity, self._hdr
        w = hdr[0]
        if count > w:
            raise ParameterError(f"count {count} is ahead of the writer ({w} rows written)")
        start = max(count, w - cap + 1)
        n = w - start
        rows = np.empty((n, self.n_fields), dtype="<f8")
        if n:
            i0 = start % cap
            first = min(n, cap - i0)
            rows[:first] = self.array[i0 : i0 + first]
            if first < n:
                rows[first:] = self.array[: n - first]
        valid = hdr[0] - cap + 1  # rows before this may have been overwritten while we copied
        if valid > start:
            cut = min(valid - start, n)
            rows = rows[cut:]
            start = valid
        return RingRead(start, rows, start - count)


# ---------------------------------------------------------------------------------------------
# The engine


class LoopEngine:
    """Call ``cycle_fn(k)`` once per period at absolute deadlines, and time every call.

    Parameters
    ----------
    cycle_fn : callable
        ``cycle_fn(k)`` for cycle ``k = 0, 1, ...``; does the cycle's work (read, control,
        limit, write, telemetry row). Its exceptions propagate out of :meth:`run` unchanged.
    period_s : float
        Loop period, s. Kept as an exact fraction of nanoseconds (limited to a denominator
        of 10^6), so deadlines ``t0 + j * period`` have no cumulative rounding error.
    clock : Clock
        Time source and waiter (default :class:`MonotonicClock`).
    stats : TimingStats
        Where timing goes (default: a new one for ``period_s``); ``self.stats``.
    overrun_fault_after : int or None
        Consecutive overruns tolerated; one more raises :class:`LoopOverrunFault`
        (0: the first overrun is a fault; None: never a fault, only counted).
    start_delay_s : float
        ``t0`` is this far after the call to :meth:`run` (default: one period), so the first
        cycle also starts on a deadline after a spin.

    Attributes (after or during a run): ``t0_ns``, ``cycles``, ``missed_deadlines`` (deadline
    slots skipped because an overrunning cycle ended after them).
    """

    def __init__(
        self,
        cycle_fn: Callable[[int], object],
        *,
        period_s: float,
        clock: Clock | None = None,
        stats: TimingStats | None = None,
        overrun_fault_after: int | None = DEFAULT_OVERRUN_FAULT_AFTER,
        start_delay_s: float | None = None,
    ):
        if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
            raise ParameterError(f"period_s must be a finite number > 0 (seconds), got {period_s!r}")
        if overrun_fault_after is not None and (
            isinstance(overrun_fault_after, bool) or not isinstance(overrun_fault_after, int) or overrun_fault_after < 0
        ):
            raise ParameterError(f"overrun_fault_after must be an integer >= 0 or None, got {overrun_fault_after!r}")
        self.cycle_fn = cycle_fn
        self.period_s = float(period_s)
        p = Fraction(self.period_s).limit_denominator(1_000_000) * 1_000_000_000
        self._num, self._den = p.numerator, p.denominator  # period = num / den ns, exactly
        self.clock = clock if clock is not None else MonotonicClock()
        self.stats = stats if stats is not None else TimingStats(self.period_s)
        self.overrun_fault_after = overrun_fault_after
        self.start_delay_ns = int(round((self.period_s if start_delay_s is None else start_delay_s) * 1e9))
        self.t0_ns = 0
        self.cycles = 0
        self.missed_deadlines = 0
        self._stop = False

    @property
    def period_ns(self) -> float:
        """The period in ns (a float view of the exact fraction used for deadlines)."""
        return self._num / self._den

    def deadline_ns(self, j: int) -> int:
        """Absolute deadline of slot ``j`` of the current/last run: ``t0 + floor(j * period)``."""
        return self.t0_ns + (j * self._num) // self._den

    def stop(self) -> None:
        """Ask the loop to end before its next cycle (from another thread or a signal handler).

        From another process, pass ``until`` a check of a shared flag instead (the GIL-free
        way), or send a signal whose handler calls this.
        """
        self._stop = True

    def run(self, n_cycles: int | None = None, until: Callable[[], bool] | None = None, *, first_k: int = 0) -> int:
        """Run cycles until ``n_cycles`` are done, ``until()`` is true, or :meth:`stop`.

        ``until`` is called before every cycle. Cycle indices passed to ``cycle_fn`` start at
        ``first_k`` (to carry on numbering after an earlier run); each run starts a new
        deadline grid, ``t0`` one ``start_delay_s`` after the call, and a new run of
        consecutive overruns (the statistics otherwise accumulate). Returns the number of
        cycles run by this call (also ``self.cycles``). Raises :class:`LoopOverrunFault` on a
        run of more than ``overrun_fault_after`` consecutive overruns, right after that cycle.
        """
        if n_cycles is not None and (isinstance(n_cycles, bool) or not isinstance(n_cycles, int) or n_cycles < 0):
            raise ParameterError(f"n_cycles must be an integer >= 0 or None, got {n_cycles!r}")
        if isinstance(first_k, bool) or not isinstance(first_k, int) or first_k < 0:
            raise ParameterError(f"first_k must be an integer >= 0, got {first_k!r}")
        limit = first_k + n_cycles if n_cycles is not None else sys.maxsize
        cycle_fn = self.cycle_fn
        clock = self.clock
        now = clock.now_ns
        sleep_until = clock.sleep_until_ns
        record = self.stats.record
        stats = self.stats
        num, den = self._num, self._den
        fault_after = self.overrun_fault_after
        self.cycles = 0
        self.missed_deadlines = 0
        stats.consecutive_overruns = 0
        t0 = now() + self.start_delay_ns
        self.t0_ns = t0
        deadline = t0
        j = 0  # deadline slot of the next cycle on this run's grid
        k = first_k
        try:
            while k < limit and not self._stop and (until is None or not until()):
                sleep_until(deadline)
                start = now()
                cycle_fn(k)
                end = now()
                j += 1
                nxt = t0 + (j * num) // den
                k += 1
                self.cycles = k - first_k
                if end > nxt:  # overrun: skip the slots whose deadlines this cycle already ran past
                    jj = ((end - t0) * den) // num + 1
                    self.missed_deadlines += jj - j
                    j = jj
                    record(start - deadline, end - start, True)
                    if fault_after is not None and stats.consecutive_overruns > fault_after:
                        raise LoopOverrunFault(
                            f"{stats.consecutive_overruns} consecutive cycles overran the "
                            f"{self.period_s * 1e6:g} us period (at most {fault_after} allowed); the last "
                            f"took {(end - start) / 1000:.1f} us and started {(start - deadline) / 1000:.1f} us late "
                            f"(cycle {k - 1})"
                        )
                    deadline = t0 + (j * num) // den
                else:
                    record(start - deadline, end - start, False)
                    deadline = nxt
        finally:
            self._stop = False
        return k - first_k


# ---------------------------------------------------------------------------------------------
# Real-time setup

MCL_CURRENT, MCL_FUTURE = 1, 2
_SCHED_NAMES = {
    getattr(os, "SCHED_OTHER", 0): "SCHED_OTHER",
    getattr(os, "SCHED_FIFO", 1): "SCHED_FIFO",
    getattr(os, "SCHED_RR", 2): "SCHED_RR",
    getattr(os, "SCHED_BATCH", 3): "SCHED_BATCH",
    getattr(os, "SCHED_IDLE", 5): "SCHED_IDLE",
}
_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0x40000000)
_saved: dict | None = None  # what realtime_setup changed, for realtime_restore


_LIBC = None


def _libc():
    """libc, loaded once (``find_library`` runs a subprocess: only as a fallback, and never twice)."""
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL("libc.so.6", use_errno=True)
        except OSError:
            _LIBC = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    return _LIBC


def _vm_locked_kb() -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _thread_count() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        import threading

        return threading.active_count()


def realtime_report() -> dict:
    """What this process has right now, read back from the OS (not what was asked for).

    Keys: ``scheduler`` (``"SCHED_FIFO"``, ``"SCHED_OTHER"``, ...), ``priority``
    (``sched_getparam``), ``cpu_affinity`` (sorted CPU list), ``memory_locked`` (``VmLck``
    of /proc/self/status is above zero, i.e. mlockall took effect), ``memory_locked_kb``,
    ``gc_frozen`` (objects moved to the permanent generation and the collector disabled),
    ``gc_enabled``, ``threads`` (OS threads in the process, native ones included, e.g.
    OpenBLAS workers, which never take the GIL), ``python_threads`` (``threading``'s count:
    more than 1 means another thread may take the GIL from the loop for up to
    ``switch_interval_s``), ``switch_interval_s``, ``rt_runtime_us`` / ``rt_period_us`` (the
    kernel's RT throttling), and ``warnings`` (one line per thing that will cost the loop
    deadlines: RT throttling, other Python threads).
    """
    try:
        policy = os.sched_getscheduler(0) & ~_RESET_ON_FORK
        prio = os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        policy, prio = 0, 0
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = list(range(os.cpu_count() or 1))
    locked_kb = _vm_locked_kb()
    import threading

    rt_runtime, rt_period = _read_int("/proc/sys/kernel/sched_rt_runtime_us"), _read_int("/proc/sys/kernel/sched_rt_period_us")
    warnings = []
    if rt_runtime is not None and rt_period and 0 <= rt_runtime < rt_period:
        warnings.append(
            f"RT throttling is on (kernel.sched_rt_runtime_us = {rt_runtime} of {rt_period}): a SCHED_FIFO loop "
            f"that spins through its period is stopped for about {(rt_period - rt_runtime) / 1000:g} ms every "
            f"{rt_period / 1e6:g} s (one overrun and the deadlines of that stall missed); on a machine whose loop CPU "
            "can be given to the loop entirely, `sysctl kernel.sched_rt_runtime_us=-1` removes it"
        )
    py_threads = threading.active_count()
    if py_threads > 1:
        warnings.append(
            f"{py_threads - 1} other Python thread(s) in the loop's process: each can hold the GIL for up to "
            f"{sys.getswitchinterval() * 1e3:g} ms (sys.getswitchinterval) and delay a cycle that long"
        )
    return {
        "scheduler": _SCHED_NAMES.get(policy, f"policy-{policy}"),
        "priority": int(prio),
        "cpu_affinity": cpus,
        "memory_locked": bool(locked_kb),
        "memory_locked_kb": locked_kb,
        "gc_frozen": gc.get_freeze_count() > 0 and not gc.isenabled(),
        "gc_enabled": gc.isenabled(),
        "threads": _thread_count(),
        "python_threads": py_threads,
        "switch_interval_s": sys.getswitchinterval(),
        "rt_runtime_us": rt_runtime,
        "rt_period_us": rt_period,
        "warnings": warnings,
    }


def realtime_setup(mode: str = "auto", cpu: int | None = None, priority: int = 80) -> dict:
    """Give this process what a real-time loop wants, as far as allowed; report what it got.

    Steps (``mode`` "auto" or "require"; "off" does nothing and just reports):

    1. ``SCHED_FIFO`` at ``priority`` (1-99), with ``SCHED_RESET_ON_FORK`` so that children
       start as ordinary processes and never compete with the loop;
    2. CPU affinity ``{cpu}`` when ``cpu`` is given;
    3. ``mlockall(MCL_CURRENT | MCL_FUTURE)`` (libc, via ctypes): no page faults to disk;
    4. ``gc.collect(); gc.freeze(); gc.disable()``: no collector pauses in the loop.

    "auto" takes what it can and lists the rest under ``refused``; "require" raises
    :class:`RealtimeError` naming every refused step and how to grant it (the collector is
    re-enabled first; the other steps that succeeded are left for :func:`realtime_restore`).

    Returns :func:`realtime_report` (read back from the OS) plus ``mode`` and ``refused``
    (a list of one-line explanations). Call :func:`realtime_restore` afterwards.
    """
    global _saved
    if mode not in ("auto", "off", "require"):
        raise ParameterError(f"realtime mode must be 'auto', 'off' or 'require', got {mode!r}")
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise ParameterError(f"priority must be an integer 1..99 (SCHED_FIFO), got {priority!r}")
    if cpu is not None and (isinstance(cpu, bool) or not isinstance(cpu, int) or cpu < 0):
        raise ParameterError(f"cpu must be an integer >= 0 or None, got {cpu!r}")
    refused: list[str] = []
    if mode != "off":
        saved: dict = {"gc_enabled": gc.isenabled()}
        # 1. scheduler
        try:
            saved["sched"] = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO | _RESET_ON_FORK, os.sched_param(priority))
        except (AttributeError, OSError) as exc:
            saved.pop("sched", None)
            refused.append(
                f"SCHED_FIFO priority {priority}: {exc}; grant it with LimitRTPRIO={priority} in the systemd unit "
                f"(or `ulimit -r {priority}`, an rtprio entry in /etc/security/limits.conf, or CAP_SYS_NICE)"
            )
        # 2. affinity
        if cpu is not None:
            try:
                saved["affinity"] = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {cpu})
            except (AttributeError, OSError, ValueError) as exc:
                saved.pop("affinity", None)
                allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
                refused.append(
                    f"CPU affinity {{{cpu}}}: {exc}; allowed CPUs are {allowed}: set [loop] cpu to one of them "
                    "(or widen the cgroup's cpuset / systemd CPUAffinity=)"
                )
        # 3. memory lock
        try:
            libc = _libc()
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))
            saved["mlocked"] = True
        except (OSError, AttributeError) as exc:
            refused.append(
                f"mlockall(MCL_CURRENT|MCL_FUTURE): {exc}; grant it with LimitMEMLOCK=infinity in the systemd unit "
                "(or `ulimit -l unlimited`, a memlock entry in /etc/security/limits.conf, or CAP_IPC_LOCK)"
            )
        # 4. garbage collector
        gc.collect()
        gc.freeze()
        gc.disable()
        saved["gc_frozen"] = True
        _saved = saved
        if refused and mode == "require":
            gc.unfreeze()
            if saved["gc_enabled"]:
                gc.enable()
            saved["gc_frozen"] = False
            raise RealtimeError(
                "realtime = \"require\" but the OS refused:\n  " + "\n  ".join(refused)
                + "\n(or set [loop] realtime = \"auto\" to run with what is granted)"
            )
    report = realtime_report()
    report["mode"] = mode
    report["refused"] = refused
    return report


def realtime_restore() -> dict:
    """Undo :func:`realtime_setup`: collector unfrozen and enabled, memory unlocked, previous
    scheduler and affinity back. Safe to call when nothing was set up. Returns the report."""
    global _saved
    saved, _saved = _saved, None
    if saved is None:
        if not gc.isenabled():
            gc.enable()
        return realtime_report()
    if saved.get("gc_frozen"):
        gc.unfreeze()
    if saved.get("gc_enabled", True):
        gc.enable()
    if saved.get("mlocked"):
        try:
            _libc().munlockall()
        except (OSError, AttributeError):
            pass
    if "affinity" in saved:
        try:
            os.sched_setaffinity(0, saved["affinity"])
        except OSError:
            pass
    if "sched" in saved:
        policy, param = saved["sched"]
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError:
            pass
    return realtime_report()
