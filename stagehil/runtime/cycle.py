"""One control cycle, the same in the daemon, in `stagehil simulate` and in tests.

    driver.read -> scale to um -> controller.step(y, lookahead) -> safety -> scale to DAQ
    volts -> driver.write -> one telemetry row

A tracking cycle (:meth:`Cycle.step`) also runs the safety supervisor (oscillation, following
error, sensor at the rails) on what it is about to write; a trip raises a ``SafetyFault``
subclass before the write (see its ``ramp_from_v`` for what the caller must do next).

The cycle is a method over explicit state; it does not know the time. Whoever calls it
owns the clock (the loop engine paces it to deadlines, the simulator runs it flat out).
"""

from __future__ import annotations

import numpy as np

from stagehil.config import IoConfig
from stagehil.control import ControllerBase, Signal
from stagehil.runtime.daq import DaqDriver, TruePosition
from stagehil.runtime.safety import PositionFault, SafetyLimits

BASE_SIGNALS = (
    Signal("t", "s", "time of the cycle, k dt: from the loop's start (the daemon's) or the run's (simulate)"),
    Signal("k", "1", "cycle index"),
    Signal("yd_um", "um", "desired position (the reference)"),
    Signal("y_um", "um", "measured position (the sensor, scaled by [io])"),
    Signal("e_um", "um", "tracking error y - yd"),
    Signal("u_v", "V", "piezo voltage the controller commands, after the safety limits"),
    Signal("ao_v", "V", "DAQ output voltage, u / amplifier gain"),
    Signal("fault_code", "1", "0, or the latched safety fault's code (stagehil.runtime.safety.FAULT_CAUSES)"),
)
"""The columns every row starts with, before the controller's own ``signals``; ``fault_code``
is 0, or the latched fault's code in every row from the one of the tripping cycle on."""
BASE_FIELDS = tuple(s.name for s in BASE_SIGNALS)
SLOT: dict[str, int] = {name: i for i, name in enumerate(BASE_FIELDS)}
"""Each base column's place in a row, derived from ``BASE_SIGNALS``: what the cycle writes
through (and a caller that keeps a value of the row it was handed reads it by name here)."""
# The same slots as module constants: the cycle writes eight of them every period, and a
# global is quicker to reach than a dict entry or an attribute.
_T, _K, _YD, _Y, _E, _U, _AO, _FAULT = (SLOT[name] for name in
                                        ("t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v", "fault_code"))


TRUTH_SIGNALS = (
    Signal("y_true_um", "um", "where the stage is (a simulated stage knows it): before the sensor's delay, noise "
           "and ADC; y_true_um - yd_um is the true tracking error"),
)
"""The columns a row ends with when the driver knows where the stage is
(``stagehil.runtime.daq.TruePosition``, a simulated stage), after the controller's."""


def row_signals(controller: type[ControllerBase]) -> dict[str, Signal]:
    """Every column a telemetry row of ``controller`` (a class) may have, by name: unit and
    meaning (the truth's only on a simulated stage)."""
    return {s.name: s for s in (*BASE_SIGNALS, *controller.signals, *TRUTH_SIGNALS)}


class Cycle:
    """Read, control, limit, write, record: allocation-free per call."""

    def __init__(self, *, driver: DaqDriver, controller: ControllerBase, io: IoConfig, safety: SafetyLimits, dt_s: float):
        self.driver = driver
        self.controller = controller
        self.safety = safety
        self.dt_s = dt_s
        truth = isinstance(driver, TruePosition)
        # Every column of a row (name, unit, meaning): the base, the controller's, the truth's.
        self.signals = BASE_SIGNALS + tuple(controller.signals) + (TRUTH_SIGNALS if truth else ())
        self.fields = tuple(s.name for s in self.signals)
        self._ai = safety.ai_buffer  # the supervisor reads the raw input from there
        self._ao = np.zeros(1)
        self._scale, self._offset = io.sensor_um_per_v, io.sensor_offset_um
        self._inv_gain = 1.0 / io.amplifier_gain
        self._n_base = len(BASE_FIELDS)
        self._n_ctl_end = self._n_base + len(controller.signals)
        self._truth = truth
        # Bound methods and limits looked up once: at 10 kHz every attribute lookup shows.
        self._read, self._write = driver.read, driver.write
        self._control, self._limit, self._tel = controller.step, safety.limit, controller.tel
        self._y_min, self._y_max = safety.y_min, safety.y_max
        self._supervise, self._sv = safety._kernel, safety.state
        self.fault_code = 0.0  # written into every row; the loop sets it while a fault is latched

    def read_position(self) -> float:
        """One read outside the loop (e.g. where the stage is before a ramp-in)."""
        self.driver.read(self._ai)
        return self._ai[0] * self._scale + self._offset

    def _read_checked(self, k: int) -> float:
        """Read the position (um); outside the safety range: outputs safe, PositionFault."""
        ai = self._ai
        self._read(ai)
        y = ai.item(0) * self._scale + self._offset
        if not self._y_min <= y <= self._y_max:  # also catches NaN
            self.driver.safe_state()
            if y != y:
                raise PositionFault(
                    f"the sensor gave no reading at cycle {k} (NaN: a dropout or a lost sensor), so the position is "
                    "unknown; outputs set to the safe state", k=k)
            raise PositionFault(
                f"position {y:.3f} um left the safety range [{self.safety.y_min}, {self.safety.y_max}] um "
                f"at cycle {k}; outputs set to the safe state", k=k
            )
        return y

    def _trip(self, code: int, k: int, y: float, yd: float) -> None:
        """The supervisor tripped at cycle ``k`` (nothing written this cycle): the controller is
        out; with ``[safety] fault_ramp_s`` the output still holds the last value written, which
        the caller ramps to the safe value (``hold``); without, the outputs go safe at once."""
        safety = self.safety
        u_out = safety.state_u_written()
        safety.u_last = u_out  # what the driver holds: a ramp's slew limit starts there
        ramp = u_out if safety.fault_ramp_n > 0 else None
        if ramp is None:
            self.driver.safe_state()
        raise safety.fault(code, k=k, ai_v=self._ai.item(0), y_um=y, yd_um=yd, ramp_from_v=ramp)

    def step(self, k: int, window: np.ndarray, row: np.ndarray, yd_um: float | None = None) -> None:
        """Cycle k with setpoints ``window = (yd(k), yd(k+1), yd(k+2))`` (float64); fills ``row``.

        ``yd_um``: where the stage should be when that is not ``window[0]`` (learning control
        plays the reference plus a learned correction): the row's ``yd_um`` and ``e_um``, and
        the supervisor's following error, are then against it."""
        y = self._read_checked(k)
        u = self._limit(self._control(y, window))
        yd = window.item(0) if yd_um is None else yd_um
        code = self._supervise(self._sv, y, yd, u)
        if code:
            self._trip(code, k, y, yd)
        ao = self._ao
        v = ao[0] = u * self._inv_gain
        self._write(ao)
        self._fill(row, k, yd, y, y - yd, u, v)

    def _fill(self, row: np.ndarray, k: int, yd: float, y: float, e: float, u: float, v: float) -> None:
        """The row of a cycle that ran: its base columns by slot, then the controller's values."""
        row[_T] = k * self.dt_s
        row[_K] = k
        row[_YD] = yd
        row[_Y] = y
        row[_E] = e
        row[_U] = u
        row[_AO] = v
        row[_FAULT] = self.fault_code
        row[self._n_base : self._n_ctl_end] = self._tel
        if self._truth:
            row[self._n_ctl_end] = self.driver.true_position_um

    def hold(self, k: int, u_v: float, row: np.ndarray) -> float:
        """A cycle without the controller (idle, stopping): hold ``u_v``; returns the position.

        The row has ``yd_um`` = ``y_um`` (no setpoint, so no error) and the controller's
        values at rest.
        """
        y = self._read_checked(k)
        u = self._limit(u_v)
        ao = self._ao
        v = ao[0] = u * self._inv_gain
        self._write(ao)
        self._fill(row, k, y, y, 0.0, u, v)
        return y

    def failed_row(self, k: int, row: np.ndarray) -> None:
        """The row of cycle ``k`` when it failed (a safety trip, a driver error): NaN but ``t``,
        ``k`` and ``fault_code`` (set ``fault_code`` to the fault's first)."""
        row[:] = np.nan
        row[_T] = k * self.dt_s
        row[_K] = k
        row[_FAULT] = self.fault_code
