"""A run as the service follows it, and the ``status.last_run`` it leaves (docs/protocol.md).

The service feeds every published telemetry block to the runs it follows
(:meth:`RunLog.feed`); a run keeps the tracking figures of its *tracked* rows in a
:class:`~stagehil.numerics.metrics.TrackingTally`: the rows with ``k_start <= k``, ``k < k_stop``
once a stop was accepted, ``k < k_end``, and ``fault_code == 0``, finite ``e_um`` and ``yd_um``
(the tally's mask, :func:`~stagehil.numerics.metrics.tracked`; the stop ramp, a fault's
rows and the hold cycles after it are the loop holding an output, not the controller
tracking; their ``e_um`` is 0 or NaN). Nothing here runs in the loop process.

The loop says at which cycle each state began (``state_k``), so the run's ends are exact
cycles; the service only needs to know them before it feeds the rows they concern. Rows
drained while a call to the loop is in flight may be that command's (a ``start``'s first
rows, a ``stop``'s ramp): they are *held* (:meth:`RunLog.hold`) and fed once the reply has
been taken in (:meth:`RunLog.release`). A run is complete when it has ended and every row up
to ``k_end`` has been drained (or dropped); then it becomes ``last_run``.
"""

from __future__ import annotations

import datetime
import math

import numpy as np

from stagehil.numerics.metrics import METRIC_KEYS, TrackingTally

_COLUMNS = ("yd_um", "e_um", "fault_code")
_YD, _E, _FAULT = (_COLUMNS.index(name) for name in ("yd_um", "e_um", "fault_code"))  # in the compact block


class Run:
    """One run: from ``start`` (``k_start``) to the cycle it ended at (``k_end``)."""

    def __init__(self, *, k_start: int, reference: str | None, controller: str | None):
        self.k_start = int(k_start)
        self.reference = reference
        self.controller = controller
        self.k_stop: int | None = None  # the stop ramp's first cycle, once a stop was accepted
        self.k_end: int | None = None  # the first cycle after the run, once it ended
        self.end_state: str | None = None
        self.fault: str | None = None
        self.fault_cause: str | None = None
        self.rows_missing = 0
        self.tally = TrackingTally()
        self.recorded = False  # the daemon's recorder was told it began

    @property
    def tracked_end(self) -> float:
        """The first cycle past the tracked rows as far as known (inf while open)."""
        ends = [k for k in (self.k_stop, self.k_end) if k is not None]
        return min(ends) if ends else math.inf

    def end(self, state: str, k_end: int, fault: str | None, fault_cause: str | None) -> None:
        self.end_state, self.k_end = state, int(k_end)
        if state == "fault":
            self.fault, self.fault_cause = fault, fault_cause

    def take(self, k0: int, block: np.ndarray | int) -> None:
        """Rows ``k0 ..``: a compact ``(n, 3)`` block (``yd_um``, ``e_um``, ``fault_code``),
        or an int, that many rows dropped."""
        n = block if isinstance(block, int) else block.shape[0]
        lo = max(self.k_start - k0, 0)
        end = self.tracked_end
        hi = n if end == math.inf else min(int(end) - k0, n)
        if hi <= lo:
            return
        if isinstance(block, int):
            self.rows_missing += hi - lo
            return
        # The tally's own mask (stagehil.numerics.metrics.tracked) picks the tracked rows:
        # this run's span, fault_code 0, finite e and yd.
        self.tally.add(block[:, _E], block[:, _YD], fault_code=block[:, _FAULT], k=k0 + np.arange(n),
                       k_start=self.k_start, k_stop=None if end == math.inf else end)

    def report(self) -> dict:
        """The ``status.last_run`` object (figures NaN -> None, as the reply encodes them)."""
        m = self.tally.metrics()
        return {
            "reference": self.reference,
            "controller": self.controller,
            "k_start": self.k_start,
            "k_stop": self.k_stop,
            "k_end": self.k_end,
            "tracked_samples": m["samples"],
            "rows_missing": self.rows_missing,
            "end_state": self.end_state,
            "ended_by": "fault" if self.end_state == "fault" else "stop",
            "fault_cause": self.fault_cause,
            **{key: (None if not math.isfinite(m[key]) else float(m[key])) for key in METRIC_KEYS},
            "ended_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds"),
        }


class RunLog:
    """The runs the service follows (usually none or one; a run that ended but whose rows are
    still to be drained can overlap the next one's start) and the rows held during a call."""

    def __init__(self) -> None:
        self.runs: list[Run] = []
        self._hold_from: int | None = None
        self._held: list[tuple[int, np.ndarray | int]] = []
        self._cols: tuple[tuple[str, ...], list[int]] | None = None

    @property
    def current(self) -> Run | None:
        """The run that has not ended, if any."""
        return self.runs[-1] if self.runs and self.runs[-1].k_end is None else None

    def begin(self, run: Run) -> None:
        self.runs.append(run)

    def hold(self, k_from: int) -> None:
        """From now on, rows from cycle ``k_from`` on (or from an earlier hold's, still in
        force) wait in memory until :meth:`release`."""
        if self._hold_from is None or k_from < self._hold_from:
            self._hold_from = int(k_from)

    def release(self) -> None:
        """Feed the held rows to the runs (whose ends are now known) and stop holding."""
        self._hold_from = None
        held, self._held = self._held, []
        for k0, block in held:
            self._give(k0, block)

    def _columns(self, fields) -> list[int]:
        key = tuple(fields)
        if self._cols is None or self._cols[0] != key:
            self._cols = (key, [key.index(name) for name in _COLUMNS])
        return self._cols[1]

    def feed(self, k0: int, rows: np.ndarray, fields) -> None:
        """A published block: ``rows`` are cycles ``k0 ..``, columns ``fields``."""
        if not self.runs and self._hold_from is None:
            return
        n = rows.shape[0]
        block = rows[:, self._columns(fields)]  # a copy: the caller's rows may be reused
        split = n if self._hold_from is None else min(max(self._hold_from - k0, 0), n)
        if split < n:
            self._held.append((k0 + split, block[split:]))
        if split > 0:
            self._give(k0, block[:split])

    def dropped(self, k_from: int, k_to: int) -> None:
        """Rows ``k_from .. k_to - 1`` were overwritten before the publisher read them."""
        n = k_to - k_from
        if n <= 0 or (not self.runs and self._hold_from is None):
            return
        split = n if self._hold_from is None else min(max(self._hold_from - k_from, 0), n)
        if split < n:
            self._held.append((k_from + split, n - split))
        if split > 0:
            self._give(k_from, split)

    def _give(self, k0: int, block: np.ndarray | int) -> None:
        for run in self.runs:
            run.take(k0, block)

    def complete(self, read_count: int) -> list[Run]:
        """Take out the runs that ended and whose every row was drained (none while rows are held)."""
        if self._held or self._hold_from is not None:
            return []
        done = [run for run in self.runs if run.k_end is not None and read_count >= run.k_end]
        if done:
            self.runs = [run for run in self.runs if run not in done]
        return done
