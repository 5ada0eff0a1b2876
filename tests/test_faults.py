"""Faults survived: the simulated stage made to misbehave (``[driver.options] fault_*``), the
daemon as a user runs it (a real subprocess, real sockets), and after each fault the outputs
at the safe value, the daemon answering, and no telemetry lost.

The counts of docs/safety.md's table come from these tests (``FAULTS`` and the loop counts).
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from stagehil.runtime.daq import create_driver
from stagehil.wire.errors import CommandError
from stagehil_sim.faults import InjectedReadError, InjectedTimeout, InjectedWriteError
from harness import daemon_settings, stop_daemon, wait_state

RATE_HZ = 10_000.0


# ---------------------------------------------------------------------------------------------
# The injection itself, in process


def opened(**faults):
    drv = create_driver("sim", {"seed": 3, **faults})
    drv.open(1.0 / RATE_HZ, (0,), (0,))
    return drv


def test_no_fault_options_change_nothing():
    plain, same = opened(), opened(fault_start_s=0.5)  # a start alone injects nothing
    a, b = np.zeros(1), np.zeros(1)
    for k in range(3000):
        for d, buf in ((plain, a), (same, b)):
            d.write(np.array([2.0 + math.sin(k / 300)]))
            d.read(buf)
        assert a[0] == b[0]
    assert plain.faults is None


def test_each_injected_fault_happens_at_its_rate_after_its_start():
    drv = opened(fault_start_s=0.01, fault_read_error_rate=0.01, fault_dropout_rate=0.02, fault_write_error_rate=0.01)
    ai, n, errors = np.zeros(1), 20_000, {"read": 0, "write": 0, "nan": 0}
    for k in range(n):
        try:
            drv.write(np.array([1.0]))
        except InjectedWriteError:
            errors["write"] += 1
        try:
            drv.read(ai)
        except InjectedReadError:
            assert k >= 100  # not before fault_start_s = 100 periods
            errors["read"] += 1
            continue
        if ai[0] != ai[0]:
            errors["nan"] += 1
    assert errors["read"] == drv.faults.counts["read_error"]
    assert errors["nan"] == drv.faults.counts["dropout"]
    assert errors["write"] == drv.faults.counts["write_error"]
    for got, rate in ((errors["read"], 0.01), (errors["write"], 0.01)):
        assert abs(got - rate * n) < 5 * math.sqrt(rate * n)  # binomial, 5 sigma
    assert abs(errors["nan"] - 0.02 * 0.99 * n) < 5 * math.sqrt(0.02 * n)


def test_a_stuck_sensor_reads_the_same_for_ever_and_a_timeout_blocks_then_raises():
    drv = opened(fault_stuck_after_s=0.01)
    ai, seen = np.zeros(1), set()
    for k in range(2000):
        drv.write(np.array([k / 400.0]))  # a ramp: the real position moves 5 V x 0.75 um/V
        drv.read(ai)
        if k >= 100:
            seen.add(float(ai[0]))
    assert len(seen) == 1 and drv.true_position_um > 1.0
    slow = opened(fault_timeout_rate=1.0, fault_timeout_s=0.02)
    t0 = time.monotonic()
    with pytest.raises(InjectedTimeout):
        slow.read(ai)
    assert time.monotonic() - t0 >= 0.02  # it blocked before failing (a lower bound: any machine meets it)


def test_safe_state_works_whatever_is_injected():
    drv = opened(fault_write_error_rate=1.0)
    drv._ds[0] = 50.0  # a held piezo voltage, as if a write had gone through
    with pytest.raises(InjectedWriteError):
        drv.write(np.array([3.0]))
    assert drv.piezo_v == 50.0  # a failed write changes no output
    drv.safe_state()
    assert drv.piezo_v == 0.0


# ---------------------------------------------------------------------------------------------
# The daemon under each fault

# fault options, what the daemon must latch, and whether the reference must be running for it
FAULTS = {
    "read errors": ({"fault_read_error_rate": 1e-3}, "error", "InjectedReadError"),
    "write errors": ({"fault_write_error_rate": 1e-3}, "error", "InjectedWriteError"),
    "read timeouts": ({"fault_timeout_rate": 5e-4, "fault_timeout_s": 0.005}, "error", "InjectedTimeout"),
    "dropouts": ({"fault_dropout_rate": 1e-3}, "position_range", "no reading"),
    "a stuck sensor": ({"fault_stuck_after_s": 6.0}, "following_error", "following"),
    "slow calls (overruns)": ({"fault_slow_rate": 1.0, "fault_slow_us": 400.0, "fault_start_s": 6.0}, "overrun", "overrun"),
}


def fault_daemon(kp_config, spawn_daemon, tmp_path, options: dict, *, max_consecutive_overruns: int | None = None):
    """A daemon on the simulated stage with the fault ``options`` in its ``[driver.options]``."""
    settings = daemon_settings(**{f"driver.options.{key}": value for key, value in options.items()})
    if max_consecutive_overruns is not None:
        settings["loop.max_consecutive_overruns"] = max_consecutive_overruns
    return spawn_daemon(kp_config[1], tmp_path, settings)


@pytest.mark.parametrize("name", list(FAULTS))
def test_the_daemon_survives_the_fault_with_the_outputs_safe_and_nothing_lost(kp_config, spawn_daemon, tmp_path, name):
    options, cause, words = FAULTS[name]
    d = fault_daemon(kp_config, spawn_daemon, tmp_path, options,
                     max_consecutive_overruns=50 if cause == "overrun" else None)
    try:
        c = d["client"]
        try:  # an intermittent fault may latch while still idle: then it is that one we look at
            c.load_builtin("paper-triangle", duration_s=60.0)
            c.start()
        except CommandError as exc:
            assert c.status().state == "fault", exc
        status = wait_state(c, "fault", timeout_s=120.0)
        assert status.fault_cause == cause, status.fault
        assert words in status.fault
        # after the fault: the loop goes on with the output held safe, and every row arrives
        k_now = status.loop.cycles
        rows, missed = c.telemetry(seconds=60.0, until_k=k_now + 5_000)
        assert missed == 0 and len(rows) > 1000
        later = rows.where(rows["k"] > k_now + 200)  # past a fault's ramp (10 ms)
        u, ao = later["u_v"], later["ao_v"]
        ok = ~np.isnan(u)  # rows of cycles whose read failed are NaN but t, k, fault_code
        assert ok.sum() > 0.9 * len(u)
        assert np.all(u[ok] == status.limits.u_min_v) and np.all(ao[ok] == 0.0)
        assert np.all(later["fault_code"] > 0)
        # and it still takes commands: a reset clears the fault (an intermittent one may come back)
        c.reset_fault()
        assert c.status().state in ("idle", "fault")
    finally:
        stop_daemon(d)
