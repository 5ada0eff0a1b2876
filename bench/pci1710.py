"""The loop through the PCI-1710 register emulator against the same loop on the plain simulated stage.

    .venv/bin/python bench/pci1710.py [--stages default,250Hz-z0.04,...] [--jobs 2] [--out bench/results/pci1710.json]

For each stage (names of bench/stages.py, or ``default`` for config/sim.toml's own): the stage
is identified and tuned on the plain simulated stage (`stagehil identify`, `stagehil tune`
on config/sim.toml with only ``[driver.options]`` and ``[model] path`` changed), then every
controller that tune did not refuse runs ``paper-triangle`` and ``paper-complex`` (3 s, errors
after 1 s) twice with those parameters and that model: on the plain simulated stage, and on
config/pci1710-emulated.toml with the same stage behind the emulated card's pins
(``[driver.options.emulator.stage]``). The ratio card / plain is reported per run: the card
path (12-bit converters of the card's ranges, the register sequences, the conversion time)
should change nothing that matters. Also reported: the wall time per simulated second of
each run, and the emulated card's ``io_report`` (register accesses per cycle, time of one A/D
read + D/A write) on the default stage.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from _out import emit

ROOT = Path(__file__).resolve().parents[1]
REFERENCES = ("paper-triangle", "paper-complex")
DEFAULT_STAGES = ("default", "250Hz-z0.04", "2000Hz-z0.02", "150Hz-z0.1", "gain1.3-hyst20-2000Hz")


def _changes(name: str) -> dict:
    from stages import STAGES

    return {} if name == "default" else STAGES[name]


def emulated_config(sim_config: Path, model_path: Path, scratch: Path, name: str) -> Path:
    """config/pci1710-emulated.toml with the stage of ``sim_config`` behind the card and its model."""
    import tomllib

    stage = dict(tomllib.loads(sim_config.read_text())["driver"]["options"])
    stage.pop("dac_bits", None)
    stage.pop("adc_bits", None)  # the card's 12-bit converters quantise
    text = (ROOT / "config" / "pci1710-emulated.toml").read_text()
    line = 'path = "../models/pci1710.json"'
    assert text.count(line) == 1
    text = text.replace(line, f'path = "{model_path}"')
    text += "\n[driver.options.emulator.stage]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in stage.items())
    path = scratch / f"{name}-card.toml"
    path.write_text(text)
    return path


def run_stage(name: str, scratch: str) -> dict:
    from stages import stage_config

    from stagehil.config import load_config
    from stagehil.control import ControllerRefused
    from stagehil.runtime.rig import Rig
    from stagehil.workflows.identify import run_identification
    from stagehil.workflows.simulate import run_simulation
    from stagehil.workflows.tune import tune_all

    scratch_dir = Path(scratch)
    sim_path = stage_config(name, _changes(name), scratch_dir)
    run_identification(load_config(sim_path))
    tuned = {r["controller"]: r for r in tune_all(load_config(sim_path))}
    card_path = emulated_config(sim_path, load_config(sim_path).model_path, scratch_dir, name)
    configs = {"sim": load_config(sim_path), "card": load_config(card_path)}
    runs = {}
    for ctl, t in tuned.items():
        if t["refused"]:
            continue
        for ref in REFERENCES:
            row = {}
            for side, cfg in configs.items():
                t0 = time.perf_counter()
                try:
                    r, _, _ = run_simulation(cfg, controller=ctl, reference=ref, duration_s=3.0, settle_s=1.0, on_fault="report")
                except ControllerRefused as exc:
                    row[side] = {"refused": str(exc)}
                    continue
                row[side] = {"rms_error_um": r["rms_error_um"], "mean_abs_error_um": r["mean_abs_error_um"],
                             "floor_rms_um": r["floor_rms_um"], "fault": r.get("fault"),
                             "wall_s_per_s": (time.perf_counter() - t0) / 3.0}
            if all("rms_error_um" in row.get(s, {}) and row[s]["rms_error_um"] for s in ("sim", "card")):
                row["ratio_rms"] = row["card"]["rms_error_um"] / row["sim"]["rms_error_um"]
            runs[f"{ctl} {ref}"] = row
    out = {"stage": name, "options": _changes(name), "runs": runs}
    if name == "default":
        with Rig(configs["card"]) as rig:  # the card's driver alone, opened as the loop opens it
            out["io_report"] = rig.driver.io_report(exchanges=5000)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stages", default=",".join(DEFAULT_STAGES))
    p.add_argument("--jobs", type=int, default=1)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    names = [s for s in args.stages.split(",") if s]
    for n in names:
        _changes(n)  # an unknown name fails here, before any work
    with tempfile.TemporaryDirectory() as scratch, ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(run_stage, names, [scratch] * len(names)))
    ratios = [row["ratio_rms"] for r in results for row in r["runs"].values() if "ratio_rms" in row]
    tri = [row["ratio_rms"] for r in results for k, row in r["runs"].items()
           if k == "adaptive-kp-inverse paper-triangle" and "ratio_rms" in row]
    emit({
        "benchmark": "pci1710",
        "stages": results,
        "summary": {
            "runs": len(ratios),
            "ratio_rms_median": statistics.median(ratios) if ratios else None,
            "ratio_rms_min": min(ratios, default=None),
            "ratio_rms_max": max(ratios, default=None),
            "adaptive_kp_inverse_triangle_ratio": tri,
        },
    }, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
