"""The rig builder (``stagehil.runtime.rig``): one loop's parts built before any I/O, a
switch that changes nothing when it fails and keeps the output's slew state when it works,
the driver put safe and closed on every way out, and the ramp-in from where the stage is.

On the simulated stage, with the small stage model of ``tests/fixtures`` (a copy).
"""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest

from stagehil.config import parse_config
from stagehil.control import controller_class
from stagehil.daemon.startup import stage_claim
from stagehil.errors import ConfigError, DriverStateError, ParameterError
from stagehil.numerics.reference import parse_reference
from stagehil.runtime.cycle import BASE_FIELDS, SLOT
from stagehil.runtime.rig import Rig
from stagehil.runtime.stagefile import load_stage_model

FIXTURES = Path(__file__).resolve().parent / "fixtures"
SLEW_V_PER_S = 1000.0  # 0.1 V a cycle at 10 kHz: slow enough to see where a ramp stands


def config(tmp_path, **sections):
    """The fixture's config (pid on the simulated stage at 10 kHz) on a copy of its stage model,
    with ``sections`` over it."""
    doc = tomllib.loads((FIXTURES / "kp-model-v2.toml").read_text())
    doc["model"]["path"] = str(shutil.copy(FIXTURES / "kp-model-v2.json", tmp_path / "kp.json"))
    doc["safety"] = {"slew_v_per_s": SLEW_V_PER_S}
    for key, value in sections.items():
        doc[key] = {**doc.get(key, {}), **value}
    return parse_config(doc)


def hold_to(rig: Rig, u_v: float, cycles: int, k0: int = 0) -> np.ndarray:
    """``cycles`` hold cycles asking for ``u_v``; the last row."""
    row = np.empty(len(rig.cycle.fields))
    for k in range(k0, k0 + cycles):
        rig.cycle.hold(k, u_v, row)
    return row


def test_the_rig_of_a_config_is_its_controller_on_its_stage_model(tmp_path):
    cfg = config(tmp_path)
    rig = Rig.build(cfg)
    assert rig.stage is not None and rig.stage.kp.operator.levels == 4  # the [model] file's
    assert rig.controller.name == "pid"
    assert rig.controller.params.model_dump() == rig.stage.tuned("pid").params  # the tuned ones
    assert rig.cycle.fields == BASE_FIELDS + controller_class("pid").fields + ("y_true_um",)  # a simulated stage
    assert rig.caps.simulated and stage_claim(cfg).device == rig.device
    # another controller, its parameters over the tuned ones; no model at all
    rig = Rig.build(cfg, "pid", {"kp": 0.0}, stage=None)
    assert rig.stage is None and rig.controller.params.kp == 0.0


def test_a_controller_that_cannot_be_built_changes_nothing(tmp_path):
    cfg = config(tmp_path)
    rig = Rig.build(cfg)
    controller, cycle, stage = rig.controller, rig.cycle, rig.stage
    with pytest.raises(ParameterError, match="needs a KP model"):
        rig.use("adaptive-kp-inverse", stage=None)  # no model: nothing to invert
    with pytest.raises(ParameterError, match="unknown controller"):
        rig.use("pdi")
    assert (rig.controller, rig.cycle, rig.stage) == (controller, cycle, stage)
    with pytest.raises(ParameterError, match="needs a KP model"):
        Rig.build(cfg, "adaptive-kp-inverse", stage=None)  # raised before any driver was opened


def test_a_switch_goes_on_from_the_output_as_it_is(tmp_path):
    with Rig.build(config(tmp_path)) as rig:
        row = hold_to(rig, 30.0, 400)  # slewing up at 0.1 V a cycle: 30 V after 300 cycles
        assert row[SLOT["u_v"]] == pytest.approx(30.0)
        rig.cycle.fault_code = 2.0  # a latched fault's code stays in the rows
        old = rig.cycle
        new = rig.use("open-loop", stage=load_stage_model(rig.cfg.model_path))
        assert new is rig.cycle is not old and rig.controller.name == "open-loop"
        row = hold_to(rig, 100.0, 1, k0=400)
        assert row[SLOT["u_v"]] == pytest.approx(30.0 + SLEW_V_PER_S * rig.cfg.period_s)  # not a step to 100 V
        assert row[SLOT["fault_code"]] == 2.0 and row[SLOT["k"]] == 400


def test_the_driver_is_put_safe_and_closed_on_every_way_out(tmp_path):
    rig = Rig.build(config(tmp_path))
    with pytest.raises(RuntimeError, match="the body failed"):
        with rig:
            hold_to(rig, 40.0, 500)
            raise RuntimeError("the body failed")
    with pytest.raises(DriverStateError, match="not open"):
        rig.driver.read(np.zeros(1))
    rig.close()  # closing a closed rig does nothing
    with rig:  # and it opens again, from the safe state
        assert rig.read_position() < 1.0


def test_a_failed_open_leaves_the_driver_closed(tmp_path):
    # the simulated stage's 800 Hz resonance is above this loop's Nyquist frequency: it cannot open
    rig = Rig.build(config(tmp_path, loop={"rate_hz": 1000.0}), "open-loop", stage=None)
    for _ in range(2):  # the second time it fails the same way: the first left it closed, not half open
        with pytest.raises(ConfigError, match="Nyquist"):
            rig.open()
    rig.close()


def test_the_setpoints_are_blended_in_from_where_the_stage_is(tmp_path):
    cfg = config(tmp_path)
    ref = parse_reference("triangle:low=10,high=20,freq=2", dt_s=cfg.period_s, duration_s=0.5)
    with Rig.build(cfg) as rig:
        hold_to(rig, 40.0, 2000)  # 40 V: about 25 um, far from the reference's 10 um start
        y0 = rig.read_position()
        n = ref.n + 100
        yd = rig.ramp_in(ref, n)
    assert abs(yd[0] - y0) < 0.05  # the position read then, within the sensor's noise and a cycle's creep
    assert abs(yd[0] - ref.yd_um[0]) > 10.0
    assert yd.size == n + 2 and np.all(yd[ref.n :] == ref.yd_um[-1])  # the last setpoint held to the end
    np.testing.assert_array_equal(yd[ref.n // 2 : ref.n], ref.yd_um[ref.n // 2 :])  # after the ramp-in: the reference


def test_warm_up_steps_copies_and_leaves_the_loop_as_it_was(tmp_path):
    with Rig.build(config(tmp_path), stage=None) as rig:  # no model: the controllers that need one are skipped
        hold_to(rig, 20.0, 300)
        before = rig.controller.telemetry()
        rig.warm_up(rig.read_position(), 20.0, steps=20)
        assert rig.controller.telemetry() == before
        row = hold_to(rig, 20.0, 1, k0=300)
        assert row[SLOT["u_v"]] == pytest.approx(20.0)


def test_the_loop_process_builds_its_controller_before_it_opens_the_driver(tmp_path):
    """A PCI-1710 on a sysfs tree without the card: opening it fails (no PCI-1710 there). With a
    controller that cannot be built (one that inverts a model there is none of), the loop's
    state fails on the controller instead: the driver was never opened."""
    from stagehil.daemon.loopproc import MAX_FIELDS, LoopState
    from stagehil.errors import UnavailableError
    from stagehil.runtime.loop import TelemetryRing

    def loop_config(controller: str):
        return parse_config({"driver": {"name": "pci1710", "options": {"backend": "sysfs", "sysfs_root": str(tmp_path)}},
                             "model": {"path": str(tmp_path / "no-model.json")}, "controller": {"name": controller}})

    ring, trajectory = TelemetryRing(64, MAX_FIELDS), np.zeros(16)
    with pytest.raises(ParameterError, match="needs a KP model"):
        LoopState(loop_config("adaptive-kp-inverse"), ring, trajectory)
    with pytest.raises(UnavailableError, match="no PCI-1710"):  # a controller that can be built: then it opens
        LoopState(loop_config("open-loop"), ring, trajectory)


@pytest.mark.parametrize("delay", [0, 3])
def test_a_simulated_stage_records_where_it_is_beside_what_its_sensor_says(tmp_path, delay):
    """The truth column (``y_true_um``, the driver's ``true_position_um``): without noise the
    sensor reads it through its delay and its ADC only."""
    cfg = config(tmp_path, driver={"options": {"seed": 0, "noise_nm_rms": 0.0, "delay_samples": delay}})
    lsb_um = 10.0 / 2**12 * cfg.io.sensor_um_per_v  # the default 12-bit ADC over 0..10 V
    with Rig.build(cfg) as rig:
        ref = parse_reference("sine:center=25,amplitude=15,freq=40", dt_s=cfg.period_s, duration_s=0.4)
        yd = rig.ramp_in(ref, ref.n)
        rows = np.empty((ref.n, len(rig.cycle.fields)))
        for k in range(ref.n):
            rig.cycle.step(k, yd[k : k + 3], rows[k])
    fields = rig.cycle.fields
    assert fields[-1] == "y_true_um" and fields[: len(BASE_FIELDS)] == BASE_FIELDS
    y, y_true = rows[:, SLOT["y_um"]], rows[:, -1]
    assert np.ptp(y_true) > 20.0  # it moved
    seen = y_true[: ref.n - delay]  # what the sensor read `delay` cycles later, quantised
    assert np.max(np.abs(y[delay:] - seen)) <= 0.5 * lsb_um + 1e-9
