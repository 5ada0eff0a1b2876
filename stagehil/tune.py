"""`stagehil tune`: the one tuning procedure every controller's defaults come from.

Coordinate search over a grid: starting from the controller's defaults, each tunable
parameter in turn is set to every value of its grid (``TUNING_GRIDS``) with the others
held, and the value with the lowest RMS tracking error is kept; two passes. The objective
is measured on a tuning reference that no result quotes (``multisine``: five tones from
0.5 to 10 Hz over 5..45 um), on the same simulated stage, for every controller alike. A
run that faults, saturates into a safety limit or raises counts as infinitely bad.
"""

from __future__ import annotations

import json
import math
from typing import Any

from stagehil.config import Config
from stagehil.control import controller_class
from stagehil.errors import StagehilError
from stagehil.hysteresis import load_model_if_any
from stagehil.simulate import run_simulation

TUNING_REFERENCE = "multisine"
TUNING_DURATION_S = 3.0
TUNING_SETTLE_S = 1.0

PID_GRID = {  # the same for the PID in volts and the PID on the linearised stage
    "ki_per_s": [100.0, 200.0, 400.0, 700.0, 1000.0, 1500.0],
    "kp": [0.0, 0.05, 0.1, 0.2, 0.4],
    "kd_s": [0.0, 2e-5, 5e-5, 1e-4],
    "lead_samples": [0, 1, 2],
}

# Grids of similar resolution for every controller (about half an octave to an octave).
TUNING_GRIDS: dict[str, dict[str, list[Any]]] = {
    "open-loop": {"lead_samples": [0, 1, 2]},
    "inverse-feedforward": {"lead_samples": [0, 1, 2]},
    "pid": PID_GRID,
    "inverse-feedforward+pid": PID_GRID,
    "smc": {
        "surface_hz": [300.0, 500.0, 700.0, 1000.0, 1500.0],
        "ki_per_s": [0.0, 300.0, 600.0, 1000.0, 1500.0, 2500.0],
        "q_per_s": [0.0, 500.0, 1000.0, 2000.0],
        "eps_um_per_s": [0.0, 100.0, 300.0, 1000.0],
        "phi_um": [0.05, 0.2, 0.5, 2.0],
    },
    "adaptive-kp": {
        "surface_hz": [300.0, 500.0, 700.0, 1000.0, 1500.0],
        "eta_v_per_um": [1.0, 2.0, 4.0, 6.0, 8.0, 12.0],
        "kappa": [0.0, 0.2, 0.4, 0.6],
        "gamma": [0.05, 0.1, 0.2, 0.5],
        "dead_zone_um": [0.01, 0.02, 0.05, 0.1],
    },
    "adaptive-kp-inverse": {
        "surface_hz": [300.0, 500.0, 700.0, 1000.0, 1500.0],
        "bias_gain": [0.0, 0.1, 0.2, 0.3, 0.5],
        "kappa": [0.0, 0.2, 0.4, 0.6],
        "gamma": [0.05, 0.1, 0.2, 0.5],
        "dead_zone_um": [0.01, 0.02, 0.05, 0.1],
        # the options beyond the paper are tuned like any other parameter
        "zoh_tap": [True, False],
        "decorrelate": [True, False],
        "leakage": [0.0, 1e-4, 1e-3],
        "observer_gain": [1.0, 0.5, 0.3, 0.15, 0.08, 0.04],
        "observer_offset_gain": [0.01, 0.05, 0.2],
    },
}


def objective(cfg: Config, controller: str, params: dict[str, Any], model, *, reference: str) -> float:
    try:
        result, _, _ = run_simulation(
            cfg, controller=controller, reference=reference, duration_s=TUNING_DURATION_S,
            settle_s=TUNING_SETTLE_S, params=params, model=model,
        )
    except StagehilError:
        return math.inf
    rms = result["rms_error_um"]
    return rms if math.isfinite(rms) else math.inf


def tune(cfg: Config, controller: str, *, reference: str = TUNING_REFERENCE, passes: int = 2, log=None) -> dict[str, Any]:
    """Run the coordinate search; returns the best parameters, their objective and the trail."""
    cls = controller_class(controller)
    grid = TUNING_GRIDS.get(controller, {})
    model = load_model_if_any(cfg.model_path)
    best = cls.Params().model_dump()
    best_obj = objective(cfg, controller, best, model, reference=reference)
    trail = [{"params": dict(best), "rms_error_um": best_obj}]
    for _ in range(passes):
        for name, values in grid.items():
            for value in values:
                if value == best[name]:
                    continue
                trial = {**best, name: value}
                obj = objective(cfg, controller, trial, model, reference=reference)
                trail.append({"params": {name: value}, "rms_error_um": obj})
                if log:
                    log(json.dumps({"controller": controller, name: value, "rms_error_um": obj}))
                if obj < best_obj:
                    best, best_obj = trial, obj
    return {
        "controller": controller,
        "reference": reference,
        "duration_s": TUNING_DURATION_S,
        "settle_s": TUNING_SETTLE_S,
        "rms_error_um": best_obj,
        "params": best,
        "evaluations": len(trail),
    }
