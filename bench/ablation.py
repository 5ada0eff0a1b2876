"""What each option of `adaptive-kp-inverse` buys: one change at a time from the tuned defaults.

    .venv/bin/python bench/ablation.py [--out bench/results/ablation.json]

RMS tracking error (nm) on paper-triangle and paper-complex (5 s, errors after 1 s) and on
the tuning reference multisine (3 s), on `config/sim.toml`. Deterministic (seeded stage),
so one run each. The table in docs/control.md is this output. A variant the safety
supervisor faults shows as ``fault (cause, t)``, with its RMS error null in the JSON.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from _out import emit
from stagehil.config import load_config
from stagehil.workflows.simulate import run_simulation

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {
    "tuned defaults": {},
    "the paper's law with the exact inverse (300 Hz surface, measured y, no leakage)": {
        "surface_hz": 300.0, "observer_gain": 1.0, "leakage": 0.0,
    },
    "no position observer (observer_gain = 1)": {"observer_gain": 1.0},
    "estimates frozen at nominal (adapt = false)": {"adapt": False},
    "no leakage": {"leakage": 0.0},
    "with the disturbance observer (bias_gain = 0.1)": {"bias_gain": 0.1},
    "decorrelated regressors (decorrelate = true)": {"decorrelate": True},
    "ZOH second tap modelled (zoh_tap = true)": {"zoh_tap": True},
    "surface at 700 Hz": {"surface_hz": 700.0},
    "dead zone 0.05 um": {"dead_zone_um": 0.05},
}
CASES = (("paper-triangle", 5.0), ("paper-complex", 5.0), ("multisine", 3.0))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "sim.toml")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    cfg = load_config(args.config)
    rows, faults = {}, {}
    for label, params in VARIANTS.items():
        rows[label] = {}
        for ref, dur in CASES:
            # a variant that destabilises the loop is a result too: the supervisor's fault, reported
            r, _, _ = run_simulation(cfg, controller="adaptive-kp-inverse", reference=ref, duration_s=dur, settle_s=1.0,
                                     params=params, on_fault="report")
            rows[label][ref] = None if r["fault"] else 1e3 * r["rms_error_um"]
            if r["fault"]:
                faults.setdefault(label, {})[ref] = {"cause": r["fault"]["cause"], "t_s": r["fault"]["t_s"]}
        cells = [f"{v:.1f}" if v is not None else f"fault ({faults[label][ref]['cause']}, {faults[label][ref]['t_s']:.1f} s)"
                 for ref, v in rows[label].items()]
        print(f"| {label} | " + " | ".join(cells) + " |", file=sys.stderr)
    emit({"benchmark": "ablation", "controller": "adaptive-kp-inverse", "rms_error_nm": rows, "faults": faults}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
