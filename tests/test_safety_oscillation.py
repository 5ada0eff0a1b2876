"""The safety supervisor of a tracking loop (stagehil/runtime/safety.py): an oscillation, a following
error and the sensor at its rails fault the loop, with the output brought to the safe value;
normal tracking never trips it. Through `run_simulation`, the command line and the daemon's
``LoopState``, on the real simulated stage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from harness import SIM_CONFIG, private_config, run_cli, set_args
from stagehil.config import Config, load_config
from stagehil.runtime.cycle import BASE_FIELDS
from stagehil.daemon.loopproc import MAX_FIELDS, LoopState
from stagehil.daemon.messages import Call, Internal
from stagehil.daemon.trajectory import PAD, write_samples
from stagehil.errors import ConfigError
from stagehil.runtime.loop import TelemetryRing
from stagehil.runtime.rig import Rig
from stagehil.runtime.stagefile import load_stage_model_if_any
from stagehil.runtime.safety import FAULT_CAUSES, FollowingErrorFault, OscillationFault, SafetyFault, SensorRailFault
from stagehil.workflows.simulate import run_simulation

# kp = 20 V/um is ~70x the proportional gain at which the default stage's resonance peak alone
# gives unit loop gain (2 zeta / g = 0.27 V/um): an oscillation that grows within milliseconds.
UNSTABLE_PID = {"kp": 20.0, "ki_per_s": 1500.0}


def with_safety(cfg: Config, **changes) -> Config:
    d = cfg.model_dump()
    d.pop("source", None)
    for section, values in changes.items():
        d[section].update(values)
    d["model"]["path"] = str(cfg.model_path)
    return Config.model_validate(d)


@pytest.fixture(scope="module")
def sim_cfg(tiny_model) -> Config:
    """config/sim.toml on the committed small stage model (identified and tuned: conftest's
    ``tiny_model``), never on whatever models/sim-kp.json a checkout happens to hold."""
    return load_config(tiny_model[1])


# -- config --------------------------------------------------------------------------------


def test_the_new_keys_have_physical_defaults():
    s = load_config(SIM_CONFIG).safety
    assert s.oscillation_limits == pytest.approx((5.0, 1.1))  # 5 % of 0..100 V, 1 % of -5..105 um
    assert (s.following_error_um, s.following_error_s, s.rail_samples, s.fault_ramp_s) == (20.0, 0.1, 10, 0.01)


@pytest.mark.parametrize(
    "text, match",
    [
        ("[safety]\noscillation_v_rms = 0\n", r"safety\.oscillation_v_rms: Input should be greater than 0"),
        ("[safety]\noscillation_um_rms = -1\n", r"safety\.oscillation_um_rms: Input should be greater than 0"),
        ("[safety]\noscillation_hz = 4500\n", r"oscillation_hz \(4500 Hz\) must be below 0\.8x the Nyquist"),
        ("[safety]\nfollowing_error_um = 0\n", r"safety\.following_error_um: Input should be greater than 0"),
        ("[safety]\nfollowing_error_s = 100\n", r"safety\.following_error_s: Input should be less than or equal to 60"),
        ("[safety]\nrail_samples = 0\n", r"safety\.rail_samples: Input should be greater than or equal to 1"),
        ("[safety]\nfault_ramp_s = -0.1\n", r"safety\.fault_ramp_s: Input should be greater than or equal to 0"),
        ("[safety]\noscilation_hz = 100\n", r"safety\.oscilation_hz: unknown key"),
    ],
)
def test_bad_supervisor_keys_name_the_key(config_file, text, match):
    with pytest.raises(ConfigError, match=match):
        load_config(config_file(text))


# -- oscillation ---------------------------------------------------------------------------


def test_a_destabilised_loop_is_faulted_within_20_ms_with_the_output_safe(sim_cfg):
    result, rows, fields = run_simulation(sim_cfg, controller="pid", reference="paper-triangle", duration_s=0.5,
                                          params=UNSTABLE_PID, on_fault="report")
    fault = result["fault"]
    assert fault["cause"] == "oscillation", fault
    assert fault["t_s"] <= 0.020  # the gain is past its margin from the first cycle
    assert "unstable" in fault["message"] and "stagehil tune" in fault["message"]
    k = fault["k"]
    u, code = rows[:, fields.index("u_v")], rows[:, fields.index("fault_code")]
    assert rows.shape[0] == k + 1 + round(sim_cfg.safety.fault_ramp_s * sim_cfg.loop.rate_hz)  # the trip, then the ramp
    assert np.isnan(u[k]) and np.all(code[k:] == FAULT_CAUSES["oscillation"]) and np.all(code[:k] == 0)
    ramp = u[k + 1 :]
    assert np.all(np.diff(ramp) <= 1e-9)  # monotone down to the safe value, the controller out
    assert ramp[-1] == sim_cfg.safety.u_min_v
    assert result["samples"] == k  # the metrics: the samples before the tripping cycle
    assert np.isfinite(result["rms_error_um"])


def test_a_faulted_run_raises_by_default_with_the_result_attached(sim_cfg):
    with pytest.raises(OscillationFault, match=r"oscillation at cycle \d+") as info:
        run_simulation(sim_cfg, controller="pid", reference="paper-triangle", duration_s=0.5, params=UNSTABLE_PID)
    assert info.value.cause == "oscillation" and info.value.result["fault"]["cause"] == "oscillation"


OSCILLATING_PID = {"controller.name": "pid", "controller.params.kp": 20.0, "controller.params.ki_per_s": 1500.0,
                   "controller.params.notch_hz": 0.0}


def test_simulate_json_reports_the_fault_and_exits_3(tmp_path):
    config, _ = private_config(tmp_path)  # no stage model beside it
    proc = run_cli("simulate", "--config", str(config), *set_args(OSCILLATING_PID), "--controller", "pid",
                   "--reference", "paper-triangle", "--duration", "0.3", "--json")
    assert proc.returncode == 3, proc.stderr
    result = json.loads(proc.stdout)  # still exactly one JSON object
    assert result["fault"]["cause"] == "oscillation" and result["fault"]["k"] == round(result["fault"]["t_s"] * 1e4)


@pytest.mark.parametrize("reference", ["paper-triangle", "paper-complex"])
@pytest.mark.parametrize("controller", ["adaptive-kp-inverse", "smc", "pid"])
def test_normal_tracking_never_trips(sim_cfg, controller, reference):
    result, rows, fields = run_simulation(sim_cfg, controller=controller, reference=reference, duration_s=2.0,
                                          on_fault="report")
    assert result["fault"] is None
    assert rows.shape[0] == 20_000 and np.all(rows[:, fields.index("fault_code")] == 0)


def test_the_peak_ratio_is_the_factor_on_the_limits_at_which_a_run_would_have_tripped(sim_cfg):
    result, rows, fields = run_simulation(sim_cfg, controller="adaptive-kp-inverse", reference="paper-triangle",
                                          duration_s=1.0, on_fault="report")
    assert result["fault"] is None
    limits = Rig(sim_cfg, stage=load_stage_model_if_any(sim_cfg.model_path)).safety_limits()  # the loop's own
    before = limits.state.copy()
    c = limits.oscillation_peak_ratio(*(rows[:, fields.index(f)] for f in ("y_um", "yd_um", "u_v")))
    np.testing.assert_array_equal(limits.state, before)  # a replay on a copy
    assert 0.0 < c < 1.0  # stable tracking: below the limits, but not nothing
    v_rms, um_rms = sim_cfg.safety.oscillation_limits
    for factor, trips in ((1.02, False), (0.98, True)):  # the same run with both limits scaled
        cfg = with_safety(sim_cfg, safety={"oscillation_v_rms": factor * c * v_rms, "oscillation_um_rms": factor * c * um_rms})
        scaled, _, _ = run_simulation(cfg, controller="adaptive-kp-inverse", reference="paper-triangle",
                                      duration_s=1.0, on_fault="report")
        assert (scaled["fault"] is not None) == trips, (factor, scaled["fault"])
        assert trips is False or scaled["fault"]["cause"] == "oscillation"


@pytest.mark.parametrize("reference", ["step:low=2,high=70", "chirp", "multisine"])
def test_a_setpoint_step_or_a_fast_reference_is_not_an_oscillation(sim_cfg, reference):
    # a step has content of its own in the band: the limits rise with it while it lasts
    result, _, _ = run_simulation(sim_cfg, controller="pid", reference=reference, duration_s=1.5, on_fault="report")
    assert result["fault"] is None


# -- following error and sensor rails ------------------------------------------------------


def test_a_following_error_trips_after_its_time(sim_cfg):
    # open-loop leaves the hysteresis (a few um) uncorrected: above a 1 um bound for 20 ms it trips
    cfg = with_safety(sim_cfg, safety={"following_error_um": 1.0, "following_error_s": 0.02})
    result, rows, fields = run_simulation(cfg, controller="open-loop", reference="paper-triangle", duration_s=2.0,
                                          on_fault="report")
    fault = result["fault"]
    assert fault["cause"] == "following_error", fault
    e = rows[: fault["k"], fields.index("e_um")]
    assert np.all(np.abs(e[-200:]) > 1.0)  # 20 ms above the bound just before the trip
    assert not np.all(np.abs(e[-202:]) > 1.0)  # and not longer
    assert rows[-1, fields.index("u_v")] == cfg.safety.u_min_v
    with pytest.raises(FollowingErrorFault, match=r"stayed above 1 um for 0\.02 s"):
        run_simulation(cfg, controller="open-loop", reference="paper-triangle", duration_s=2.0)


def test_a_sensor_stuck_at_a_rail_trips(sim_cfg):
    # a stage that hardly moves (amplifier off, say): the sensor sits at 0 V, its lowest code,
    # while the setpoint rises into the sensor's range: the reading is not the position
    cfg = with_safety(sim_cfg, driver={"options": {**sim_cfg.driver.options, "gain_um_per_v": 1e-4}})
    with pytest.raises(SensorRailFault, match=r"read 0 V \(range 0\.\.10 V\) for 10 samples in a row"):
        run_simulation(cfg, controller="open-loop", reference="paper-triangle", duration_s=1.0)
    result, rows, fields = run_simulation(cfg, controller="open-loop", reference="paper-triangle", duration_s=1.0,
                                          on_fault="report")
    k = result["fault"]["k"]
    yd = rows[:k, fields.index("yd_um")]
    assert yd[-1] > 10.0 and np.sum(yd > 10.0) == 9  # 10 % of the sensor's range in, 10 samples at the rail
    assert rows[-1, fields.index("u_v")] == 0.0


def test_a_position_fault_is_typed_and_cuts_at_once(sim_cfg):
    cfg = with_safety(sim_cfg, safety={"y_max_um": 30.0})
    result, rows, fields = run_simulation(cfg, controller="pid", reference="paper-triangle", duration_s=1.0,
                                          on_fault="report")
    assert result["fault"]["cause"] == "position_range"
    assert rows.shape[0] == result["fault"]["k"] + 1  # no ramp: the outputs went safe in the tripping cycle
    with pytest.raises(SafetyFault, match=r"left the safety range"):
        run_simulation(cfg, controller="pid", reference="paper-triangle", duration_s=1.0)


# -- the daemon's loop ---------------------------------------------------------------------


def test_the_daemon_latches_the_cause_and_ramps_the_output_out(tiny_model):
    cfg = load_config(tiny_model[1], overrides={"loop.realtime": "off", **OSCILLATING_PID})
    ring, traj = TelemetryRing(4096, MAX_FIELDS), np.zeros(10_000 + PAD)
    events = []
    st = LoopState(cfg, ring, traj, send_event=events.append)
    try:
        yd = np.full(2000, 20.0)
        write_samples(traj, 0, yd)
        assert st.dispatch(Call(1, Internal.LOAD.value, {"samples": len(yd), "name": "binary", "append": False, "at": 0})).ok
        assert st.dispatch(Call(2, "start", {})).ok
        k0 = st.k_now + 1
        while st.state == "running" and st.k_now < k0 + 1000:
            st.cycle_fn(st.k_now + 1)
        assert st.state == "fault" and st.fault_cause == "oscillation"
        k_trip = st.k_now
        assert (k_trip - k0) * cfg.period_s <= 0.020
        assert [e.cause for e in events if e.kind == "fault"] == ["oscillation"]
        reply = st.dispatch(Call(3, "status", {}))
        assert reply.result["fault_cause"] == "oscillation" and reply.result["fault"].startswith("oscillation at cycle")
        n_ramp = st.cycle.safety.fault_ramp_n
        for _ in range(n_ramp + 5):
            st.cycle_fn(st.k_now + 1)
        assert st.driver.piezo_v == 0.0
        code = BASE_FIELDS.index("fault_code")
        rows = np.array([ring.row(k)[: st.n_fields] for k in range(k_trip, st.k_now + 1)])
        assert np.all(rows[:, code] == FAULT_CAUSES["oscillation"])
        u = rows[1:, BASE_FIELDS.index("u_v")]
        assert np.all(np.diff(u) <= 1e-9) and np.all(u[n_ramp - 1 :] == 0.0)
        assert st.dispatch(Call(4, "reset_fault", {})).ok and st.fault_cause is None
        st.cycle_fn(st.k_now + 1)
        assert ring.row(st.k_now)[code] == 0.0
    finally:
        st.close()
