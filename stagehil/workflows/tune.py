"""`stagehil tune`: design every controller's parameters for the identified stage.

The stage is the one the config's stage-model file describes: its KP hysteresis and the
dynamics `stagehil identify` measured. Every candidate is judged twice, on that model only
(never on the simulator's truth, which a lab does not have):

1. **Margins** (``stagehil.numerics.margins``): the controller's response is measured with adaptation
   off and joined to the identified response; a candidate must have a gain margin of at
   least ``MIN_GAIN_MARGIN_DB`` and a phase margin of at least ``MIN_PHASE_MARGIN_DEG`` at
   every crossing. Checked first: it is cheap, and a candidate that misses is not simulated.
2. **Tracking**: the RMS error of a closed-loop simulation on the ``model`` driver (the
   identified model as a stage: hysteresis, creep, modes, delay, the identified noise, the
   configured converters) over a reference no result quotes (``multisine``: five tones from
   0.5 to 10 Hz over 5..45 um). A run that faults or raises counts as infinitely bad.

The design kept is then judged on fast references (``Stage.follows``): how fast it follows
the model stage, a sine and a triangle over half the reachable range at fr/2, fr/4, .. fr/64
(fr the identified resonance), the fastest rung with no fault and the error under 10 % of the
range. Linear margins do not see an adaptive law's estimator running away on a fast
reference (the paper's law on the default stage: stable at 50 Hz, oscillating at 100 Hz on
40 um); this does. It is saved as the controller's ``follows_hz``, and a faster reference is
refused for that controller at load (``stagehil.numerics.reach``).

The search, the same shape for every controller: the parameter that sets the loop's
bandwidth (``surface_hz``, with the position observer's gain where the law has one and the
integral gain of the SMC's surface; or ``ki_per_s`` for the PIDs, with and without a notch at
the identified resonance) over a geometric grid, the best candidate that meets the margins kept
(the adaptive laws' notch only where none meets them without it, ``NOTCH_DAMPING``; the
adaptive laws are designed for ``DESIGN_GAIN_MARGIN_DB``, above the minimum, where some
candidate meets it);
then one pass over the other parameters, one at a time, each value again held to the margins.
A controller none of whose bandwidths meets the margins is refused, with the reason; the
daemon and `simulate` then refuse it on this stage unless parameters are given explicitly.
Controllers without feedback (``open-loop``, ``inverse-feedforward``) have no loop to
destabilise: only their setpoint lead is chosen.

The result is saved in the stage-model file under ``controllers`` (with the loop rate it is
valid for), where `simulate`, the daemon and `reproduce` take their defaults from.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from stagehil.config import Config, DriverConfig
from stagehil.control import controller_class, controller_names
from stagehil.control._linear import major_loop_line
from stagehil.errors import ParameterError, StagehilError
from stagehil.numerics.margins import MIN_GAIN_MARGIN_DB, MIN_PHASE_MARGIN_DEG, Margins, loop_margins, loop_response
from stagehil.numerics.stagemodel import SavedMargins, StageModel, TunedController
from stagehil.runtime.rig import Rig
from stagehil.runtime.stagefile import load_stage_model_if_any, save_stage_model
from stagehil.workflows.progress import Progress, report_to
from stagehil.workflows.simulate import run_simulation

TUNING_REFERENCE = "multisine"
TUNING_TOP_HZ = 10.0  # its fastest tone
TUNING_DURATION_S = 3.0
TUNING_SETTLE_S = 1.0
# How fast a controller follows (``Stage.follows``): rungs at the identified resonance over
# these, from the fastest down; a sine and a triangle over half the reachable range, each run
# FOLLOW_DURATION_S on the model, must have no fault and a largest error (after the settle)
# under FOLLOW_MAX_ERROR of their range (bench/fastscan.py's "no divergence").
FOLLOW_RUNGS = (2, 4, 8, 16, 32, 64)
FOLLOW_DURATION_S = 0.5
FOLLOW_SETTLE_S = 0.25
FOLLOW_MAX_ERROR = 0.1
FEEDFORWARD = ("open-loop", "inverse-feedforward")
OBSERVER_GAINS = (1.0, 0.3, 0.1, 0.04)
# The gain margin tune designs for, above the minimum every result must meet, because the
# model errs at the small reversals feedback makes (docs/identification.md) and the model
# stage cannot show it: the candidate with the best tracking on the model sits at the edge of
# the gain margin, and on the simulated stage it is the one the model flatters most. Measured
# (docs/stages.md): on a 500 Hz / 0.04 stage with 5 % hysteresis, surface 732 Hz (GM 6.7 dB)
# tracks 14.6 nm on the model and 26.4 nm on the stage; surface 509 Hz (GM 9.2 dB) 16.5 and
# 19.3 nm. A phase margin above the minimum bought nothing: on a 2 kHz / 0.02 stage it took
# the observer from 0.3 (PM 44 deg, 23 nm) to 0.1 (PM 55 deg, 39 nm). Only where no candidate
# meets this does tune settle for the minimum.
# For the laws built on the KP model's local slope (the adaptive laws): the SMC designed to
# 9 dB instead went unstable on four stages where 6 dB had it stable, so the others keep the
# minimum.
DESIGN_GAIN_MARGIN_DB = 9.0
DESIGNED_WITH_MARGIN = ("adaptive-kp-inverse", "adaptive-kp")
# The surface laws' notch (``notch_damping``) is searched only where no bandwidth meets the
# margins without it: it buys margin by leaving the resonance to its own damping, and the
# hysteresis model's error (an input disturbance the model stage does not have) then rings
# it. Measured on the simulated stages (docs/stages.md): on a 500 Hz / 0.04 stage every
# notched candidate tracks 1.2-2.5x worse than the best plain one, although the model stage
# ranks them better; on the 4 kHz / 0.02 stage, where nothing plain meets the margins, the
# notch gives 2.7x the floor instead of a refusal.
NOTCH_DAMPING = 0.5
SMC_INTEGRAL_PER_S = (0.0, 100.0, 300.0, 600.0, 1500.0)
# Candidates ranked by their tracking with these parameters changed (the margins and the saved
# parameters are the candidate's own). A feedforward that inverts the model is exact on the
# model stage, so there the feedback has nothing to do and the least of it ranks best (on the
# default stage: ki 32/s, a 9 Hz crossover, which tracks a 100 Hz sine at 117 nm on the
# simulated stage where ki 501/s tracks 90 nm, and the paper's complex wave at 19 nm against
# 11). The feedback is there for what the inverse gets wrong; with the inverse's delay alone
# ("lead") the feedback does the tracking, and the gains are ranked so.
RANKED_WITH: dict[str, dict[str, Any]] = {"inverse-feedforward+pid": {"feedforward": "lead"}}

# The other parameters, one pass, each value held to the margins. Not the estimators' gains
# (gamma, leakage, dead zone): they are there for the model's error, which a simulation of the
# model does not have, so on it they would be tuned to whatever the error-free case likes;
# they keep their defaults, chosen on the simulator's stages (docs/control.md).
SECONDARY: dict[str, dict[str, list[Any]]] = {
    # bias_gain: the disturbance observer's bandwidth, up to ~80 Hz (0.05 per sample at 10 kHz):
    # ten times the references' band is as much as the hysteresis model's error needs
    "adaptive-kp-inverse": {"kappa": [0.0, 0.3, 0.6], "bias_gain": [0.0, 0.02, 0.05]},
    "adaptive-kp": {"eta_v_per_um": [2.0, 4.0, 8.0], "kappa": [0.0, 0.3, 0.6], "bias_gain": [0.0, 0.02, 0.05]},
    "smc": {
        "q_per_s": [500.0, 2000.0],
        "eps_um_per_s": [100.0, 1000.0],
        "phi_um": [0.2, 0.5, 2.0],
    },
    "pid": {"kp": [0.0, 0.02, 0.05], "kd_s": [0.0, 2e-5, 5e-5], "lead_samples": [0, 1, 2]},
    "inverse-feedforward+pid": {"kp": [0.0, 0.05, 0.1, 0.2], "kd_s": [0.0, 2e-5, 5e-5], "lead_samples": [0, 1, 2]},
    "open-loop": {"lead_samples": [0, 1, 2]},
    "inverse-feedforward": {"lead_samples": [0, 1, 2]},
}


class Stage:
    """What a tuning needs, loaded once: the config, the stage model, its dynamics, the rig
    the controllers are built on, the config that runs the model as a stage, and the nominal
    actuator gain."""

    def __init__(self, cfg: Config, model: StageModel | None = None):
        self.cfg = cfg
        self.model = model if model is not None else load_stage_model_if_any(cfg.model_path)
        if self.model is None:
            raise ParameterError(f"no stage model at {cfg.model_path}: run `stagehil identify --config {cfg.source or 'FILE'}` first")
        self.dynamics = self.model.dynamics
        if self.dynamics is None:
            raise ParameterError(
                f"{cfg.model_path} has no identified dynamics (a model from before they were measured): "
                "run `stagehil identify` again"
            )
        self.rig = Rig(cfg, stage=self.model)  # the configured stage's context: its rate, range, DAC step
        caps = self.caps = self.rig.caps
        options = {
            "path": str(cfg.model_path),
            "sensor_um_per_v": cfg.io.sensor_um_per_v,
            "amplifier_gain": cfg.io.amplifier_gain,
            "adc_bits": caps.ai_bits,
            "dac_bits": caps.ao_bits,
        }
        self.model_cfg = cfg.model_copy(update={"driver": DriverConfig(name="model", options=options)})
        self.h_per_v = float(major_loop_line(self.model.kp)[0])
        lo, hi = self.model.kp.output_range
        self.y0_um = 0.5 * (lo + hi)

    def margins(self, name: str, params: dict[str, Any]) -> Margins:
        """The margins of ``name`` with ``params`` on the identified response (measured on the
        controller with adaptation off and its output not rounded to the DAC's step)."""
        cls = controller_class(name)
        probe = dict(params)
        if "adapt" in cls.Params.model_fields:
            probe["adapt"] = False
        ctl = self.rig.make_controller(name, probe, rounded=False)
        f, loop = loop_response(ctl, self.dynamics, y0_um=self.y0_um, dt_s=self.cfg.period_s, h_per_v=self.h_per_v)
        return loop_margins(f, loop)

    def follows(self, name: str, params: dict[str, Any]) -> float:
        """How fast ``name`` with ``params`` follows the model stage (``FOLLOW_RUNGS``, module
        docstring): the first rung, from the fastest down, at which a sine and a triangle over
        half the reachable range run without a fault and within ``FOLLOW_MAX_ERROR`` of their
        range; the tuning reference's top if none does (it was chosen there)."""
        from stagehil.numerics.reach import ReferenceUnreachable

        entry = self.model.tuned(name)
        model = self.model if entry is None else self.model.with_controllers(
            {name: entry.model_copy(update={"follows_hz": None})})  # judged afresh, not by an old claim
        lo, hi = self.model.kp.output_range
        center, amp = 0.5 * (lo + hi), 0.25 * (hi - lo)
        fr = self.dynamics.resonance_hz
        for rung in FOLLOW_RUNGS:
            f = fr / rung
            if f < TUNING_TOP_HZ:
                break
            refs = (f"sine:center={center:.6g},amplitude={amp:.6g},freq={f:.6g}",
                    f"triangle:low={center - amp:.6g},high={center + amp:.6g},freq={f:.6g}")
            ok = True
            for ref in refs:
                try:
                    result, _, _ = run_simulation(self.model_cfg, controller=name, reference=ref,
                                                  duration_s=FOLLOW_DURATION_S, settle_s=FOLLOW_SETTLE_S,
                                                  params=params, stage=model, on_fault="report")
                except ReferenceUnreachable:
                    continue  # the stage cannot follow it at all: refused at load whatever runs
                except StagehilError:
                    ok = False
                    break
                worst = result.get("max_abs_error_um")
                if result.get("fault") or worst is None or not worst <= FOLLOW_MAX_ERROR * 2 * amp:
                    ok = False
                    break
            if ok:
                return f
        return TUNING_TOP_HZ

    def tracking(self, name: str, params: dict[str, Any], *, reference: str = TUNING_REFERENCE) -> float:
        """RMS tracking error (um) on the model stage; inf if the run faults or fails."""
        try:
            result, _, _ = run_simulation(
                self.model_cfg, controller=name, reference=reference, duration_s=TUNING_DURATION_S,
                settle_s=TUNING_SETTLE_S, params=params, stage=self.model,
            )
        except StagehilError:
            return math.inf
        rms = result["rms_error_um"]
        if result.get("fault") or rms is None or not math.isfinite(rms):
            return math.inf
        return rms


def primary_candidates(name: str, stage: Stage) -> list[dict[str, Any]]:
    """The bandwidth grid of ``name`` (module docstring)."""
    rate = stage.cfg.loop.rate_hz
    if name in FEEDFORWARD:
        return [{}]
    if name in ("pid", "inverse-feedforward+pid"):
        kis = np.geomspace(20.0, 5000.0, 13).round(1).tolist()
        fn = stage.dynamics.resonance_hz
        notch = {"notch_hz": fn, "notch_zero_damping": float(min(max(stage.dynamics.damping_ratio, 0.005), 1.0))}
        base = {"kp": 0.0, "kd_s": 0.0}
        return [{**base, "ki_per_s": ki} for ki in kis] + [{**base, "ki_per_s": ki, **notch} for ki in kis]
    top = min(5000.0, 0.45 * rate)
    surfaces = np.geomspace(40.0, top, 14).round(1).tolist()
    fields = controller_class(name).Params.model_fields
    if "observer_gain" in fields:
        # the position observer shapes the loop as much as the surface does: searched together
        return [{"surface_hz": f, "observer_gain": g} for g in OBSERVER_GAINS for f in surfaces]
    if "ki_per_s" in fields:  # the SMC's integral surface, likewise
        return [{"surface_hz": f, "ki_per_s": ki} for ki in SMC_INTEGRAL_PER_S for f in surfaces]
    return [{"surface_hz": f} for f in surfaces]


def tune(cfg: Config, controller: str, *, stage: Stage | None = None, progress: Progress | None = None) -> dict[str, Any]:
    """Design ``controller`` for the identified stage; returns the `tune --json` object (not saved).
    ``progress`` (``stagehil.workflows.progress``) hears every candidate judged: the bandwidth grid, then
    the pass over the other parameters."""
    t0 = time.perf_counter()
    stage = stage or Stage(cfg)
    cls = controller_class(controller)
    defaults = cls.Params().model_dump()
    say = report_to(progress)
    evaluations = 0
    best: tuple[float, dict[str, Any], Margins | None] | None = None  # meets the design margins
    fallback: tuple[float, dict[str, Any], Margins | None] | None = None  # meets only the minimum
    closest: tuple[float, dict[str, Any], Margins] | None = None  # the candidate nearest the margins
    design_gm = DESIGN_GAIN_MARGIN_DB if controller in DESIGNED_WITH_MARGIN else MIN_GAIN_MARGIN_DB
    candidates = primary_candidates(controller, stage)
    passes = [candidates]
    if "notch_damping" in cls.Params.model_fields:  # only if nothing meets the margins without it
        passes.append([{**c, "notch_damping": NOTCH_DAMPING} for c in candidates])
    for grid in passes:
        if any(c is not None and math.isfinite(c[0]) for c in (best, fallback)):
            break  # the notch's pass: only if nothing met even the minimum margins without it
        for i, change in enumerate(grid, 1):
            params = {**defaults, **change}
            verdict = judge(stage, controller, params)
            evaluations += 1
            margins, rms = verdict
            say(i, len(grid), f"tune {controller}: {_brief(change)} -> {_verdict(margins, rms)}")
            if margins is not None and not margins.meets():
                score = -1.0 if isinstance(margins, Unstable) else _margin_score(margins)
                if closest is None or score > closest[0]:
                    closest = (score, params, margins)
                continue
            if margins is not None and not margins.meets(design_gm):
                if fallback is None or rms < fallback[0]:
                    fallback = (rms, params, margins)
            elif best is None or rms < best[0]:
                best = (rms, params, margins)
    if best is None or not math.isfinite(best[0]):
        best, design_gm = fallback, MIN_GAIN_MARGIN_DB
    if best is None or not math.isfinite(best[0]):
        reason = _refusal(controller, stage, closest)
        return _result(controller, defaults, closest[2] if closest else None, reason, math.inf, evaluations, t0, stage)
    rms, params, margins = best
    secondary = dict(SECONDARY.get(controller, {}))
    if params.get("notch_damping"):
        secondary["notch_damping"] = [0.3, 0.7]
    trials = [(key, value) for key, values in secondary.items() for value in values]
    for j, (key, value) in enumerate(trials, 1):
        if params.get(key) == value:
            continue
        trial = {**params, key: value}
        m, r = judge(stage, controller, trial)
        evaluations += 1
        ok = m is None or m.meets(design_gm)
        say(j, len(trials), f"tune {controller}: {key}={value} -> {_verdict(m, r)}")
        if ok and r < rms:
            rms, params, margins = r, trial, m
    say(len(trials), len(trials), f"tune {controller}: how fast it follows")
    follows = stage.follows(controller, params)
    return {**_result(controller, params, margins, None, rms, evaluations, t0, stage), "follows_hz": follows}


class Unstable(Margins):
    """No margins: the candidate runs away on the identified stage (or cannot be built); ``why``."""

    def __init__(self, why: str):
        super().__init__(None, None, math.inf)
        object.__setattr__(self, "why", why)

    def meets(self, *args) -> bool:
        return False

    def shortfall(self, *args) -> str:
        return self.why


def judge(stage: Stage, name: str, params: dict[str, Any]) -> tuple[Margins | None, float]:
    """``(margins, rms)``; the tracking run only when the margins are met (else rms inf).
    ``margins`` is None for a controller without feedback, ``Unstable`` for one that runs away."""
    try:
        margins = None if name in FEEDFORWARD else stage.margins(name, params)
    except StagehilError as exc:
        return Unstable(str(exc)), math.inf
    if margins is not None and not margins.meets():
        return margins, math.inf
    return margins, stage.tracking(name, {**params, **RANKED_WITH.get(name, {})})


def tune_all(cfg: Config, controllers: list[str] | None = None, *, progress: Progress | None = None,
             save: bool = True) -> list[dict[str, Any]]:
    """Tune every controller (or those named), save them with the stage model, return the results.
    ``progress`` hears each controller's candidates, prefixed with which controller of how many."""
    stage = Stage(cfg)
    names = controllers or controller_names()
    say = report_to(progress)
    results = []
    for i, name in enumerate(names, 1):
        prefix = f"[{i}/{len(names)}] " if len(names) > 1 else ""
        results.append(tune(cfg, name, stage=stage,
                            progress=lambda done, total, what, prefix=prefix: say(done, total, prefix + what)))
    if save:
        save_results(stage, results, source="tune")
    return results


def evaluate_defaults(cfg: Config, model: StageModel) -> list[dict[str, Any]]:
    """Every controller's default parameters judged on the identified stage (margins only):
    what `stagehil identify` saves, so that a controller whose defaults would be unstable
    here is refused until `stagehil tune` has run."""
    stage = Stage(cfg, model)
    out = []
    for name in controller_names():
        params = controller_class(name).Params().model_dump()
        try:
            margins = None if name in FEEDFORWARD else stage.margins(name, params)
        except StagehilError as exc:
            out.append(_entry(name, params, None, f"cannot be built on this stage: {exc}"))
            continue
        refused = None
        if margins is not None and not margins.meets():
            refused = f"its default parameters miss the stability margins here ({margins.shortfall()}); run `stagehil tune`"
        out.append(_entry(name, params, margins, refused))
    return out


def save_results(stage: Stage, results: list[dict[str, Any]], *, source: str) -> None:
    """The results into the stage model (its other controllers kept), and the model into its file."""
    stage.model = stage.model.with_controllers(tuned_controllers(results, source=source, rate_hz=stage.cfg.loop.rate_hz))
    save_stage_model(stage.model, stage.cfg.model_path)


def tuned_controllers(results: list[dict[str, Any]], *, source: str, rate_hz: float) -> dict[str, TunedController]:
    """What the stage model keeps of `tune`'s results (or of ``evaluate_defaults``'), by
    controller: the parameters, margins and refusal, who wrote them and the loop rate they are for."""
    return {r["controller"]: TunedController(params=r["params"], margins=SavedMargins(**r["margins"]), refused=r["refused"],
                                             source=source, rate_hz=rate_hz, follows_hz=r.get("follows_hz"))
            for r in results}


def _entry(name, params, margins, refused) -> dict[str, Any]:
    return {"controller": name, "params": params, "margins": _margins_dict(margins), "refused": refused}


def _result(name, params, margins, refused, rms, evaluations, t0, stage) -> dict[str, Any]:
    return {
        **_entry(name, params, margins, refused),
        "rms_error_um": rms if math.isfinite(rms) else None,
        "reference": TUNING_REFERENCE,
        "evaluations": evaluations,
        "seconds": time.perf_counter() - t0,
        "stage": {"resonance_hz": stage.dynamics.resonance_hz, "damping_ratio": stage.dynamics.damping_ratio,
                  "delay_samples": stage.dynamics.delay_samples},
    }


def _margins_dict(m: Margins | None) -> dict[str, Any]:
    if m is None:  # no feedback
        return {"gain_margin_db": None, "phase_margin_deg": None, "sensitivity_peak_db": 0.0}
    if isinstance(m, Unstable):
        return {"gain_margin_db": None, "phase_margin_deg": None, "sensitivity_peak_db": None, "unstable": m.why}
    return m.as_dict()


def _margin_score(m: Margins) -> float:
    gm = m.gain_margin_db if m.gain_margin_db is not None else 99.0
    pm = m.phase_margin_deg if m.phase_margin_deg is not None else 180.0
    return min(gm / MIN_GAIN_MARGIN_DB, pm / MIN_PHASE_MARGIN_DEG)


def _refusal(name: str, stage: Stage, closest) -> str:
    d = stage.dynamics
    where = f"the identified stage ({d.resonance_hz:.0f} Hz, damping {d.damping_ratio:.3f}, delay {d.delay_samples})"
    if closest is None:
        return f"no candidate could be built or run on {where}"
    score, params, m = closest
    key = "surface_hz" if "surface_hz" in params else "ki_per_s"
    if score < 0:  # not one candidate was even stable
        return f"every {key} in its grid is unstable on {where} (e.g. {key} = {params.get(key)}: {m.shortfall()})"
    notch = " (with its notch or without)" if "notch_damping" in params else ""
    return (f"no {key} in its grid{notch} meets gain margin >= {MIN_GAIN_MARGIN_DB:g} dB and phase margin >= "
            f"{MIN_PHASE_MARGIN_DEG:g} deg on {where}; the closest, {key} = {params.get(key)}, has {m.shortfall()}")


def _brief(change: dict[str, Any]) -> str:
    return " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in change.items()) or "defaults"


def _verdict(m: Margins | None, rms: float) -> str:
    parts = []
    if isinstance(m, Unstable):
        parts.append("unstable")
    elif m is not None:
        gm = "inf" if m.gain_margin_db is None else f"{m.gain_margin_db:.1f}"
        pm = "inf" if m.phase_margin_deg is None else f"{m.phase_margin_deg:.0f}"
        parts.append(f"GM {gm} dB PM {pm} deg")
    parts.append("rms -" if not math.isfinite(rms) else f"rms {rms * 1e3:.1f} nm")
    return ", ".join(parts)
