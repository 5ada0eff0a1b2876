"""Real-time factor of the closed loop for every controller (simulated seconds per wall second).

    .venv/bin/python bench/controllers.py [--out bench/results/controllers.json] [--repeat 3]

Each controller runs `stagehil simulate`'s code path on paper-triangle for 5 s at 10 kHz
(`config/sim.toml`, the model from `stagehil identify`); the figure is the median over
``--repeat`` runs. The baseline, timed in the same run, is the same cycle with the
`open-loop` controller (simulated stage, safety, telemetry row, no control computation):
the ratio says what each control law costs on top of the cycle. Never asserted in tests.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from _out import emit
from stagehil.config import load_config
from stagehil.control import controller_names
from stagehil.workflows.simulate import run_simulation

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "sim.toml")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    cfg = load_config(args.config)

    def factor(name: str) -> float:
        runs = [
            run_simulation(cfg, controller=name, reference="paper-triangle", duration_s=5.0, settle_s=1.0)[0]["realtime_factor"]
            for _ in range(args.repeat)
        ]
        return statistics.median(runs)

    base = factor("open-loop")
    results = {}
    for name in controller_names():
        f = base if name == "open-loop" else factor(name)
        results[name] = {"realtime_factor": f, "cycle_us": 1e6 / (f * cfg.loop.rate_hz), "ratio_to_open_loop": f / base}
    doc = {"benchmark": "controllers", "rate_hz": cfg.loop.rate_hz, "repeat": args.repeat, "baseline": "open-loop", "results": results}
    emit(doc, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
