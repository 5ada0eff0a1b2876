"""The stage's dynamics identified, the margins, the tuned parameters saved and used, refusals.

Real parts throughout: the simulated stage driven through the same open-loop path as
`stagehil identify`, the session's stage model (identified and tuned by the real command
line), real files. No exact floating-point values are asserted: tolerances are physical.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from harness import run_cli, set_args
from stagehil.config import IoConfig, load_config, parse_config
from stagehil.control import ControllerContext, ControllerRefused, create_controller
from stagehil.control._pid import notch_coefficients
from stagehil.runtime.daq import create_driver
from stagehil.numerics.dynamics import StageDynamics, dynamics_excitation, estimate_response, identify_dynamics
from stagehil.errors import ParameterError
from stagehil.numerics.stagemodel import StageModel
from stagehil.runtime.stagefile import load_stage_model
from stagehil.workflows.identify import drive_open_loop
from stagehil.numerics.margins import loop_margins
from stagehil.workflows.simulate import run_simulation

RATE_HZ = 10_000.0


def _identify(options: dict) -> StageDynamics:
    driver = create_driver("sim", options)
    driver.open(1.0 / RATE_HZ, (0,), (0,))
    try:
        u, plan = dynamics_excitation(0.0, 100.0, rate_hz=RATE_HZ, start_v=0.0, periods=2)
        y = drive_open_loop(driver, IoConfig(), u)
    finally:
        driver.close()
    return identify_dynamics(estimate_response(y, plan), RATE_HZ)


@pytest.mark.parametrize(
    "options",
    [
        {"resonance_hz": 150.0, "damping_ratio": 0.02, "delay_samples": 0},
        {"resonance_hz": 2000.0, "damping_ratio": 0.25, "delay_samples": 3, "hysteresis_pct": 20.0},
        {"resonance_hz": 600.0, "damping_ratio": 0.05, "hysteresis": "bouc-wen", "gain_um_per_v": 1.2},
    ],
    ids=["150Hz-lightly-damped", "2kHz-delayed-wide-loop", "bouc-wen"],
)
@pytest.mark.slow  # three identifications of a simulated stage, several seconds of CPU each
def test_the_dynamics_of_a_hysteretic_stage_are_identified(options):
    dyn = _identify(options)
    assert dyn.resonance_hz == pytest.approx(options["resonance_hz"], rel=0.01)
    assert dyn.damping_ratio == pytest.approx(options["damping_ratio"], rel=0.15)
    assert dyn.delay_samples == options.get("delay_samples", 1)
    assert len(dyn.modes) == 1  # the simulator has one mode: a second would be fitting noise
    assert dyn.fit_pct > 90.0


def test_the_stage_model_file_carries_dynamics_and_each_controllers_verdict(kp_config):
    model_path, config_path = kp_config
    doc = json.loads(model_path.read_text())
    d = doc["dynamics"]
    for key in ("resonance_hz", "damping_ratio", "dc_gain_um_per_v", "delay_samples", "fit_pct", "modes"):
        assert key in d
    assert d["resonance_hz"] == pytest.approx(800.0, rel=0.01)  # config/sim.toml's stage
    assert d["dc_gain_um_per_v"] == pytest.approx(0.75, rel=0.1)
    assert model_path.with_suffix(".bode.png").stat().st_size > 10_000
    assert (doc["format"], doc["version"]) == ("stagehil.stage-model", 3)
    cfg = load_config(config_path)
    assert cfg.plant is None  # the dynamics come from the model file, not from the config
    for name, entry in doc["controllers"].items():
        assert entry["source"] == "tune" and entry["rate_hz"] == cfg.loop.rate_hz
        assert entry["refused"] is None or isinstance(entry["refused"], str)
        m = entry["margins"]
        if entry["refused"] is None and m["gain_margin_db"] is not None:
            assert m["gain_margin_db"] >= 6.0 and m["encirclements"] == 0, name
        if entry["refused"] is None and m["phase_margin_deg"] is not None:
            assert m["phase_margin_deg"] >= 40.0, name


def test_simulate_runs_with_the_tuned_parameters_by_default(kp_config):
    model_path, config_path = kp_config
    tuned = json.loads(model_path.read_text())["controllers"]["pid"]
    assert tuned["refused"] is None
    cfg = load_config(config_path)
    result, _, _ = run_simulation(cfg, controller="pid", reference="paper-triangle", duration_s=1.5, settle_s=0.5)
    assert result["params"] == tuned["params"]
    assert result["fault"] is None
    # explicit parameters still win, key by key
    result, _, _ = run_simulation(cfg, controller="pid", reference="paper-triangle", duration_s=0.5,
                                  params={"lead_samples": 0})
    assert result["params"] == {**tuned["params"], "lead_samples": 0}


def test_tune_finds_how_fast_each_controller_follows_and_a_faster_reference_is_refused_for_it(kp_config):
    """`tune` judges fast references on the model (``follows_hz``): the default controller
    follows the fast-scan bars (fr/8); the paper's adaptive law less fast on this stage, and a
    sine past its claim is refused for it (exit 2, the reason named), not run into a fault,
    while the default controller runs the same sine."""
    model_path, config_path = kp_config
    doc = json.loads(model_path.read_text())
    fr = doc["dynamics"]["resonance_hz"]
    claims = {name: entry.get("follows_hz") for name, entry in doc["controllers"].items() if not entry["refused"]}
    assert all(c is not None and c >= 10.0 for c in claims.values()), claims
    assert claims["inverse-feedforward+pid"] >= 0.99 * fr / 8
    aki = claims["adaptive-kp-inverse"]
    sine = f"sine:center=37.5,amplitude=15,freq={2 * aki:g}"
    proc = run_cli("simulate", "--config", str(config_path), "--controller", "adaptive-kp-inverse", "--reference", sine,
                   "--duration", "0.3")
    if 2 * aki <= fr / 2:
        assert proc.returncode == 2, proc.stderr
        assert "is faster than controller 'adaptive-kp-inverse' follows" in proc.stderr
        assert f"following up to {aki:.4g} Hz" in proc.stderr
    if claims["inverse-feedforward+pid"] >= 2 * aki:
        result, _, _ = run_simulation(load_config(config_path), controller="inverse-feedforward+pid", reference=sine,
                                      duration_s=0.3)
        assert result["fault"] is None


def test_a_refused_controller_is_refused_with_its_reason_and_explicit_params_override(kp_config, tmp_path):
    model_path, config_path = kp_config
    doc = json.loads(model_path.read_text())
    doc["controllers"]["smc"] = {**doc["controllers"]["smc"], "refused": "no surface_hz meets the margins (test)"}
    (tmp_path / "stage.json").write_text(json.dumps(doc))
    refused = {"model.path": str(tmp_path / "stage.json")}
    proc = run_cli("simulate", "--config", str(config_path), *set_args(refused), "--controller", "smc",
                   "--reference", "paper-triangle", "--duration", "0.2")
    assert proc.returncode == 2, proc.stderr
    assert "refused on this stage" in proc.stderr and "no surface_hz meets the margins (test)" in proc.stderr
    result, _, _ = run_simulation(load_config(config_path, overrides=refused), controller="smc", reference="paper-triangle",
                                  duration_s=0.3, params={"surface_hz": 300.0})
    assert result["params"]["surface_hz"] == 300.0


def test_tune_refuses_a_controller_that_cannot_meet_the_margins(kp_config, tmp_path):
    from stagehil.workflows.tune import tune

    model_path, config_path = kp_config
    doc = json.loads(model_path.read_text())
    doc["dynamics"]["delay_samples"] = 60  # 6 ms of dead time: no surface bandwidth keeps its phase margin
    (tmp_path / "slow.json").write_text(json.dumps(doc))
    result = tune(load_config(config_path, overrides={"model.path": str(tmp_path / "slow.json")}), "smc")
    assert set(result) >= {"controller", "params", "margins", "refused"}
    assert set(result["margins"]) >= {"gain_margin_db", "phase_margin_deg", "sensitivity_peak_db"}
    assert result["refused"] and "unstable on the identified stage" in result["refused"] and "delay 60" in result["refused"]


def test_tune_json_contract_for_one_controller(kp_config, tmp_path):
    model_path, config_path = kp_config
    (tmp_path / "m.json").write_text(model_path.read_text())
    proc = run_cli("tune", "--config", str(config_path), *set_args({"model.path": str(tmp_path / "m.json")}),
                   "--controller", "inverse-feedforward", "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["controller"] == "inverse-feedforward" and result["refused"] is None
    assert result["margins"] == {"gain_margin_db": None, "phase_margin_deg": None, "sensitivity_peak_db": 0.0}
    assert "tune inverse-feedforward" in proc.stderr  # progress on the terminal
    saved = json.loads((tmp_path / "m.json").read_text())["controllers"]["inverse-feedforward"]
    assert saved["params"] == result["params"] and saved["source"] == "tune"


def test_loop_margins_of_an_integrator_with_delay():
    # L(z) = k T / (z - 1) * z^-d: a discrete integrator with crossover ~ k / 2 pi Hz and d samples of delay
    T, d = 1e-4, 2
    f = np.linspace(0.5, 0.4999 / T, 20_000)
    z = np.exp(2j * np.pi * f * T)

    def loop(k):
        return k * T / (z - 1) * z ** (-d)

    m = loop_margins(f, loop(2 * np.pi * 200.0))
    assert m.crossover_hz == pytest.approx(200.0, rel=0.02)
    # phase at 200 Hz: -90 (integrator) - 200 Hz * T * 360 * (d + 1/2) (delay, and the half sample of z - 1)
    assert m.phase_margin_deg == pytest.approx(90.0 - 200.0 * T * 360.0 * (d + 0.5), abs=0.5)
    assert m.encirclements == 0 and m.meets()
    gm = m.gain_margin_db
    unstable = loop_margins(f, loop(2 * np.pi * 200.0 * 10 ** (gm / 20.0) * 1.2))  # past the gain margin
    assert unstable.encirclements > 0 and not unstable.meets()
    assert loop_margins(f, np.zeros_like(z)).sensitivity_peak_db == 0.0  # no feedback


def test_the_notch_is_unity_away_from_its_frequency_and_deep_at_it():
    b0, b1, b2, a1, a2 = notch_coefficients(800.0, 0.05, 0.7, 1e-4)

    def gain(f):
        z = np.exp(2j * np.pi * f * 1e-4)
        return abs((b0 + b1 / z + b2 / z**2) / (1 + a1 / z + a2 / z**2))

    assert gain(0.0) == pytest.approx(1.0, abs=1e-9)
    assert gain(800.0) == pytest.approx(0.05 / 0.7, rel=1e-6)
    assert gain(8.0) == pytest.approx(1.0, abs=0.01)
    assert notch_coefficients(0.0, 0.05, 0.7, 1e-4) is None


def test_plant_override_and_unknown_dynamics(kp_config):
    model_path, config_path = kp_config
    model = load_stage_model(model_path)
    base = {"controller": {"name": "smc"}}
    cfg = parse_config({**base, "plant": {"resonance_hz": 300.0, "damping_ratio": 0.05}})
    ctx = ControllerContext.from_config(cfg, model)
    from stagehil.numerics.plant import discretize_resonance

    assert ctx.plant == discretize_resonance(300.0, 0.05, cfg.period_s)
    bare = StageModel(kp=model.kp)  # a KP model whose dynamics were never measured
    assert bare.dynamics is None
    ctx = ControllerContext.from_config(parse_config(base), bare)
    with pytest.raises(ParameterError, match="stagehil identify"):
        create_controller("smc", {}, ctx)
    create_controller("pid", {}, ctx)  # a controller that needs no plant is still built


def test_the_model_driver_runs_the_identified_stage_in_closed_loop(kp_config):
    from stagehil.workflows.tune import Stage

    model_path, config_path = kp_config
    stage = Stage(load_config(config_path))
    result, _, _ = run_simulation(stage.model_cfg, controller="adaptive-kp-inverse", reference="paper-triangle",
                                  duration_s=1.5, settle_s=0.5)
    assert result["fault"] is None
    assert result["rms_error_um"] < 10 * result["floor_rms_um"]
    doc = json.loads(model_path.read_text())
    doc["controllers"]["pid"]["refused"] = "test"
    ctx = ControllerContext.from_config(stage.cfg, StageModel.from_dict(doc))
    with pytest.raises(ControllerRefused, match="refused on this stage: test"):
        create_controller("pid", None, ctx)
    assert math.isfinite(stage.h_per_v) and stage.h_per_v > 0


@pytest.mark.parametrize("fr_hz, zeta, delay", [(800.0, 0.1, 1), (150.0, 0.02, 0), (3900.0, 0.7, 2)])
def test_the_preview_inverse_follows_the_model_over_its_band(fr_hz, zeta, delay):
    """Taps on yd(k-2..k+2): unit DC gain, and over the band (a quarter of the resonance) the
    model through them within 2 % of 1 (5 % where the delay is longer than the preview can
    advance), where the preview alone is far off; with two past taps at least as close over
    the whole band as the preview's three alone."""
    from stagehil.numerics.dynamics import Mode, StageDynamics
    from stagehil.numerics.plant import preview_inverse

    dt = 1e-4
    dyn = StageDynamics(dc_gain_um_per_v=1.0, modes=(Mode(fr_hz, zeta, 1.0),), delay_samples=delay)
    band = min(fr_hz / 4, 1000.0)

    def through(c, f):
        shifts = np.arange(c.size) - (c.size - 3)
        return dyn.response(f, dt, gain=1.0) * (c[None, :] * np.exp(2j * np.pi * f[:, None] * dt * shifts)).sum(axis=1)

    f = np.linspace(band / 20, band / 2, 10)
    lead = dyn.response(f, dt, gain=1.0) * np.exp(2j * np.pi * f * dt * min(delay + 1, 2))
    three = preview_inverse(lambda f: dyn.response(f, dt, gain=1.0), dt, band)
    five = preview_inverse(lambda f: dyn.response(f, dt, gain=1.0), dt, band, past=2)
    for c in (three, five):
        assert c.sum() == pytest.approx(1.0)
        assert np.max(np.abs(through(c, f) - 1)) < (0.02 if delay <= 1 else 0.05)
        assert np.max(np.abs(through(c, f) - 1)) < 0.5 * np.max(np.abs(lead - 1))
    whole = np.linspace(band / 20, band, 40)
    assert np.max(np.abs(through(five, whole) - 1)) <= np.max(np.abs(through(three, whole) - 1))
