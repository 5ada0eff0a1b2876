"""Faults the simulated stage can inject, so that the daemon's handling of each is tested
against a driver that really misbehaves (``[driver.options] fault_*``, all off by default).

From ``fault_start_s`` of stage time after ``open`` on, each ``read`` independently:

- raises ``InjectedReadError`` with probability ``fault_read_error_rate`` (the physics has
  advanced: time went by, the sample is lost);
- blocks for ``fault_timeout_s`` and then raises ``InjectedTimeout`` with probability
  ``fault_timeout_rate`` (a DAQ call that times out);
- blocks for ``fault_slow_us`` and then succeeds with probability ``fault_slow_rate`` (a slow
  call: the loop overruns);
- returns NaN with probability ``fault_dropout_rate`` (a lost sample the driver reports as such);
- from ``fault_stuck_after_s`` on, returns the same reading for ever (a stuck sensor).

and each ``write`` raises ``InjectedWriteError`` with probability ``fault_write_error_rate``
(outputs left unchanged). The draws come from their own generator seeded from ``seed``, in
blocks, so the sensor noise is the same with faults on or off and the hot path calls no RNG.
``counts`` says what was injected.
"""

from __future__ import annotations

import time

import numpy as np

from stagehil.errors import DriverError

BLOCK = 256
READ_ERROR, TIMEOUT, SLOW, DROPOUT, WRITE_ERROR = range(5)


class InjectedFault(DriverError):
    """A fault the simulated stage injected on purpose (``[driver.options] fault_*``)."""


class InjectedReadError(InjectedFault):
    pass


class InjectedWriteError(InjectedFault):
    pass


class InjectedTimeout(InjectedFault, TimeoutError):
    pass


class SimFaults:
    """The injected faults of one opened stage; see the module docstring."""

    def __init__(self, options, period_s: float) -> None:
        self.rates = np.array([options.fault_read_error_rate, options.fault_timeout_rate, options.fault_slow_rate,
                               options.fault_dropout_rate, options.fault_write_error_rate])
        self.timeout_s = options.fault_timeout_s
        self.slow_s = options.fault_slow_us * 1e-6
        self.start_k = round(options.fault_start_s / period_s)
        self.stuck_k = None if options.fault_stuck_after_s is None else round(options.fault_stuck_after_s / period_s)
        self.stuck_v = 0.0
        self._rng = np.random.default_rng([options.seed, 0xFA17])
        self._draws = np.empty((BLOCK, len(self.rates)), dtype=bool)
        self._i = BLOCK
        self.k = 0
        self.counts = {"read_error": 0, "timeout": 0, "slow": 0, "dropout": 0, "stuck": 0, "write_error": 0}

    @staticmethod
    def configured(options) -> bool:
        return bool(options.fault_read_error_rate or options.fault_timeout_rate or options.fault_slow_rate
                    or options.fault_dropout_rate or options.fault_write_error_rate
                    or options.fault_stuck_after_s is not None)

    def _next(self) -> np.ndarray:
        if self._i == BLOCK:
            np.less(self._rng.random(self._draws.shape), self.rates, out=self._draws)
            self._i = 0
        row = self._draws[self._i]
        self._i += 1
        return row

    def on_read(self, sensor_v: float) -> float:
        """The reading after the faults of this period (or the fault raised)."""
        k = self.k = self.k + 1
        if k < self.start_k:
            return sensor_v
        if self.stuck_k is not None and k >= self.stuck_k:
            if k == self.stuck_k:
                self.stuck_v = sensor_v
            self.counts["stuck"] += 1
            sensor_v = self.stuck_v
        draw = self._next()
        if draw[READ_ERROR]:
            self.counts["read_error"] += 1
            raise InjectedReadError(f"injected read error at sample {k} (fault_read_error_rate)")
        if draw[TIMEOUT]:
            self.counts["timeout"] += 1
            time.sleep(self.timeout_s)
            raise InjectedTimeout(f"injected read timeout at sample {k}: no data after {self.timeout_s:g} s (fault_timeout_rate)")
        if draw[SLOW]:
            self.counts["slow"] += 1
            _spin(self.slow_s)
        if draw[DROPOUT]:
            self.counts["dropout"] += 1
            return float("nan")
        return sensor_v

    def on_write(self) -> None:
        """Raises the injected write error of this call, if any (before any output changes)."""
        if self.k < self.start_k:
            return
        if self._next()[WRITE_ERROR]:
            self.counts["write_error"] += 1
            raise InjectedWriteError(f"injected write error after sample {self.k} (fault_write_error_rate); outputs left unchanged")


def _spin(seconds: float) -> None:
    """Busy-wait: a slow hardware call holds the CPU (a sleep would give it away)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass
