"""Fast scans: stable without learning, near the sensor's floor with it (docs/fast-scans.md).

    .venv/bin/python bench/fastscan.py [--out bench/results/fastscan.json] [--table docs/fast-scans.md]
                                       [--jobs 2] [--only STAGE ...]

Every stage is made as a lab makes it, from its config alone (``bench/stages.py``'s
``stage_config``: config/sim.toml with ``[driver.options]`` changed): `stagehil identify`,
then `stagehil tune` of the two controllers measured here, ``inverse-feedforward+pid`` (the
default, with its dynamics and creep feedforward; what learning rides on) and
``adaptive-kp-inverse`` (the paper's law, the default before). Rates are fractions of each
stage's *identified* resonance fr, rounded to a whole number of loop periods per period.
Every run quotes the measured error (what the sensor saw) and the true one (where the
simulated stage was), and any safety fault (the oscillation detector included: a trip on an
admissible reference would be a false one).

On the default stage (``default``: config/sim.toml as it is, 800 Hz, damping 0.1), 40 um
peak to peak:

- sine 100 and 200 Hz, triangle and raster 100 Hz, each controller without learning
  (1 s, the error after 0.5 s);
- the same with learning (inverse-feedforward+pid, from no table): every iteration's error;
- a 1 kHz sine: refused before it runs, with its reason;
- the stage changed after learning: the table learned on the 100 Hz sine reused on a stage
  whose resonance is 15 % lower (same model file), learning from it.

On the grid stages (``bench/stages.py``'s ``STAGES``; ``--only`` picks some, ``--only all`` every
one of the thirty), over 40 % of
the travel (center 50 um, 40 um peak to peak): a sine at fr/8 and a triangle at fr/10 for
each controller without learning, and the sine at fr/8 learned. A stage whose model says the
reference cannot be followed (``numerics.reach``) records the refusal instead.

Checks (``judge``): the default controller with no fault and no divergence (largest error
under 10 % of the range) without learning; the other controller's faults are listed
(``other_faults``), not judged; learned, the best of the first ten iterations within 3x the stage's floor
and no iteration after the first over 1.1x the unlearned error.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from _out import emit
from stages import STAGES, stage_config

CONTROLLERS = ("inverse-feedforward+pid", "adaptive-kp-inverse")
LEARNER = "inverse-feedforward+pid"  # the default controller: the one judged
AMPLITUDE_UM, CENTER_UM = 20.0, 50.0  # 40 % of the 100 um travel
DEFAULT_GRID = ("150Hz-z0.02", "250Hz-z0.1", "500Hz-z0.04", "1000Hz-z0.25", "2000Hz-z0.02", "4000Hz-z0.1", "hyst20",
                "gain1.3")
ITERATIONS_JUDGED = 10


def on_grid(f_hz: float, rate_hz: float) -> float:
    """``f_hz`` moved to the nearest frequency whose period is a whole number of loop periods."""
    return rate_hz / max(4, round(rate_hz / f_hz))


# The frequencies keep 12 digits: fr/8 moved onto the grid (rate / a whole number) must come
# back as that whole number of loop periods, or learning refuses its period.
def sine(f_hz: float) -> str:
    return f"sine:freq={f_hz:.12g},center={CENTER_UM:g},amplitude={AMPLITUDE_UM:g}"


def triangle(f_hz: float) -> str:
    return f"triangle:freq={f_hz:.12g},low={CENTER_UM - AMPLITUDE_UM:g},high={CENTER_UM + AMPLITUDE_UM:g}"


def raster(f_hz: float) -> str:
    return f"raster:freq={f_hz:.12g},low={CENTER_UM - AMPLITUDE_UM:g},high={CENTER_UM + AMPLITUDE_UM:g}"


def one_run(cfg, controller: str, reference: str, *, learn: bool = False, duration_s: float = 1.0,
            settle_s: float = 0.5, learn_saved: bool = False) -> dict:
    """One simulated run; its figures, or why it was refused."""
    from stagehil.control import ControllerRefused
    from stagehil.numerics.reach import ReferenceUnreachable
    from stagehil.errors import ParameterError
    from stagehil.workflows.simulate import run_simulation

    t0 = time.perf_counter()
    try:
        r, _, _ = run_simulation(cfg, controller=controller, reference=reference, duration_s=duration_s,
                                 settle_s=settle_s, on_fault="report", learn=learn, learn_saved=learn_saved)
    except ReferenceUnreachable as exc:
        return {"reference": reference, "controller": controller, "refused": "cannot_follow", "reason": str(exc)}
    except ControllerRefused as exc:
        return {"reference": reference, "controller": controller, "refused": "controller", "reason": str(exc)}
    except ParameterError as exc:
        return {"reference": reference, "controller": controller, "refused": "parameter", "reason": str(exc)}
    out = {k: r.get(k) for k in ("reference", "controller", "rms_error_um", "rms_error_pct", "max_abs_error_um",
                                 "true_rms_error_um", "true_rms_error_pct", "reference_range_um", "floor_rms_um")}
    out["fault"] = None if r["fault"] is None else r["fault"]["cause"]
    out["seconds"] = time.perf_counter() - t0
    if learn:
        L = r["learning"]
        its = L["iterations"]
        errors = [it["rms_error_um"] for it in its]
        out["learning"] = {
            "periods_per_iteration": L["periods_per_iteration"], "started_from": L["started_from"],
            "restarted": L["restarted"], "iterations": len(its), "errors_um": errors,
            "true_errors_um": [it.get("true_rms_error_um") for it in its],
            "repeating_errors_um": [it.get("repeating_rms_um") for it in its],
            "unlearned_rms_um": errors[0] if errors else None,
            "best_first_10_um": min(errors[:ITERATIONS_JUDGED]) if errors else None,
            "best_first_10_pct": (100 * min(errors[:ITERATIONS_JUDGED]) / r["reference_range_um"]) if errors else None,
            "worst_after_first_ratio": (max(errors[1:]) / errors[0]) if len(errors) > 1 else None,
            "last_true_rms_um": L["last_true_rms_error_um"],
        }
    return out


def identified(cfg_path: Path) -> tuple[dict, float]:
    """identify and tune a stage from its config; returns (its dynamics, the seconds it took)."""
    from stagehil.config import load_config
    from stagehil.workflows.identify import run_identification
    from stagehil.workflows.tune import tune_all

    t0 = time.perf_counter()
    ident = run_identification(load_config(cfg_path))
    tune_all(load_config(cfg_path), list(CONTROLLERS))
    return ident["dynamics"], time.perf_counter() - t0


def default_stage(scratch: str) -> dict:
    """The default stage's cases (module docstring)."""
    from stagehil.config import load_config

    cfg_path = stage_config("default", {}, Path(scratch))
    dyn, seconds = identified(cfg_path)
    cfg = load_config(cfg_path)
    rate = cfg.loop.rate_hz
    refs = {"sine 100 Hz": sine(100), "sine 200 Hz": sine(200), "triangle 100 Hz": triangle(100),
            "raster 100 Hz": raster(100)}
    plain = {name: {ctl: one_run(cfg, ctl, ref) for ctl in CONTROLLERS} for name, ref in refs.items()}
    learned = {name: one_run(cfg, LEARNER, ref, learn=True, duration_s=1.2, settle_s=0.3)
               for name, ref in refs.items()}
    refused = one_run(cfg, LEARNER, sine(1000))
    # the stage changed after learning: the 100 Hz sine's table (saved above) on a softer stage
    changed_path = stage_config("default-fr-15pct", {"resonance_hz": 0.85 * 800.0}, Path(scratch))
    shutil.copyfile(cfg.model_path, load_config(changed_path).model_path)
    table_dir = cfg.model_path.with_name(cfg.model_path.stem + ".learned")
    shutil.copytree(table_dir, load_config(changed_path).model_path.with_name("default-fr-15pct.learned"))
    changed = one_run(load_config(changed_path), LEARNER, sine(100), learn=True, duration_s=1.2, settle_s=0.3,
                      learn_saved=True)
    return {"stage": "default", "rate_hz": rate,
            "identified": {k: dyn[k] for k in ("resonance_hz", "damping_ratio", "delay_samples")},
            "seconds_identify_tune": seconds, "plain": plain, "learned": learned, "refused_1kHz": refused,
            "changed_stage": changed}


def grid_stage(name: str, scratch: str) -> dict:
    """One grid stage's cases (module docstring)."""
    from stagehil.config import load_config

    cfg_path = stage_config(name, STAGES[name], Path(scratch))
    dyn, seconds = identified(cfg_path)
    cfg = load_config(cfg_path)
    fr = dyn["resonance_hz"]
    f_sine, f_tri = on_grid(fr / 8, cfg.loop.rate_hz), on_grid(fr / 10, cfg.loop.rate_hz)
    # long enough for the ramp-in and ten iterations of three periods, and at least 1 s
    duration = max(1.0, 0.25 + 3 * (ITERATIONS_JUDGED + 2) / f_sine)
    plain = {ctl: {"sine fr/8": one_run(cfg, ctl, sine(f_sine)), "triangle fr/10": one_run(cfg, ctl, triangle(f_tri))}
             for ctl in CONTROLLERS}
    learned = one_run(cfg, LEARNER, sine(f_sine), learn=True, duration_s=duration, settle_s=0.2)
    return {"stage": name, "options": STAGES[name], "identified_resonance_hz": fr, "sine_hz": f_sine,
            "triangle_hz": f_tri, "seconds_identify_tune": seconds, "plain": plain, "learned": learned}


def judge(results: list[dict]) -> dict:
    """The checks of the module docstring over every stage: what failed, by name."""
    failed, other = [], []
    for res in results:
        plains = res["plain"].values()
        runs = [r for per in plains for r in (per.values() if isinstance(per, dict) and "reference" not in per else [per])]
        for r in runs:
            if r.get("refused"):
                continue
            to = failed if r["controller"] == LEARNER else other
            if r["fault"] is not None:
                to.append(f"{res['stage']}: {r['controller']} on {r['reference']}: fault {r['fault']}")
            elif r["max_abs_error_um"] > 0.1 * r["reference_range_um"]:
                to.append(f"{res['stage']}: {r['controller']} on {r['reference']}: diverged")
        learned = res["learned"]
        for r in learned.values() if "reference" not in learned else [learned]:
            if r.get("refused"):
                continue
            L = r["learning"]
            if r["fault"] is not None:
                failed.append(f"{res['stage']}: learned {r['reference']}: fault {r['fault']}")
            if L["worst_after_first_ratio"] is not None and L["worst_after_first_ratio"] > 1.1:
                failed.append(f"{res['stage']}: learned {r['reference']}: an iteration {L['worst_after_first_ratio']:.2f}x "
                              "the unlearned error")
            if res["stage"] != "default" and L["best_first_10_um"] is not None \
                    and L["best_first_10_um"] > 3 * r["floor_rms_um"]:
                failed.append(f"{res['stage']}: learned {r['reference']}: {L['best_first_10_um'] * 1e3:.1f} nm, over 3x "
                              f"the floor {r['floor_rms_um'] * 1e3:.1f} nm")
    return {"failed": failed, "passed": not failed, "other_faults": other}


def _nm(x) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x * 1e3:.0f}"


def _cell(r: dict) -> str:
    if r.get("refused"):
        return f"refused ({r['refused']})"
    if r["fault"]:
        return f"FAULT {r['fault']}"
    return f"{_nm(r['rms_error_um'])} / {_nm(r['true_rms_error_um'])} ({r['rms_error_pct']:.2f} %)"


def table(results: list[dict]) -> str:
    """Markdown tables: the default stage's cases, then the grid."""
    out = []
    default = next((r for r in results if r["stage"] == "default"), None)
    if default is not None:
        out += ["| default stage, 40 um p-p | " + " | ".join(CONTROLLERS) + " | learned (best of 10 iterations) | "
                "iterations to it | worst after the first / unlearned |", "|---" * (len(CONTROLLERS) + 4) + "|"]
        for name, per in default["plain"].items():
            L = default["learned"][name]["learning"]
            best = L["best_first_10_um"]
            at = L["errors_um"].index(best) if best is not None else None
            out.append(f"| {name} | " + " | ".join(_cell(per[c]) for c in CONTROLLERS)
                       + f" | {_nm(best)} nm ({L['best_first_10_pct']:.3f} %) | {at} | {L['worst_after_first_ratio']:.2f} |")
        out += ["", "Cells: measured / true RMS error, nm (measured as a share of the peak-to-peak). Floor (sensor "
                f"noise and ADC): {_nm(default['learned']['sine 100 Hz']['floor_rms_um'])} nm."]
    grid = [r for r in results if r["stage"] != "default"]
    if grid:
        out += ["", "| stage | fr (identified) | sine fr/8: " + " | sine fr/8: ".join(CONTROLLERS)
                + " | triangle fr/10: " + " | triangle fr/10: ".join(CONTROLLERS)
                + " | learned sine fr/8 (best of 10) | floor | worst after the first / unlearned |",
                "|---" * (2 + 2 * len(CONTROLLERS) + 3) + "|"]
        for r in grid:
            L = r["learned"]
            lcell = (f"refused ({L['refused']})" if L.get("refused") else
                     f"{_nm(L['learning']['best_first_10_um'])} nm")
            worst = "-" if L.get("refused") else f"{L['learning']['worst_after_first_ratio']:.2f}"
            floor = "-" if L.get("refused") else _nm(L["floor_rms_um"])
            out.append(f"| {r['stage']} | {r['identified_resonance_hz']:.0f} Hz | "
                       + " | ".join(_cell(r["plain"][c]["sine fr/8"]) for c in CONTROLLERS) + " | "
                       + " | ".join(_cell(r["plain"][c]["triangle fr/10"]) for c in CONTROLLERS)
                       + f" | {lcell} | {floor} nm | {worst} |")
    return "\n".join(out) + "\n"


def _write_table(path: Path, text: str) -> None:
    begin, end = "<!-- fastscan table: begin -->", "<!-- fastscan table: end -->"
    doc = path.read_text()
    if begin in doc and end in doc:
        doc = doc[: doc.index(begin) + len(begin)] + "\n" + text + doc[doc.index(end):]
    else:
        doc += f"\n{begin}\n{text}{end}\n"
    path.write_text(doc)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--table", type=Path, help="write the markdown tables into this file (between its markers)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", nargs="*", help="grid stages (default: a representative eight); 'none' for none")
    ap.add_argument("--no-default", action="store_true", help="leave out the default stage's cases")
    ap.add_argument("--from", dest="from_json", type=Path, metavar="JSON",
                    help="run nothing: write --table from this earlier run's JSON")
    args = ap.parse_args(argv)
    if args.from_json is not None:
        if args.table is None:
            ap.error("--from writes a table: give --table")
        _write_table(args.table, table(json.loads(args.from_json.read_text())["stages"]))
        return 0
    names = (list(DEFAULT_GRID) if args.only is None else list(STAGES) if args.only == ["all"]
             else [n for n in args.only if n != "none"])
    unknown = sorted(set(names) - set(STAGES))
    if unknown:
        ap.error(f"unknown stages {unknown}; known: {sorted(STAGES)}")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="stagehil-fastscan-") as scratch, \
            ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = ([] if args.no_default else [pool.submit(default_stage, scratch)]) \
            + [pool.submit(grid_stage, name, scratch) for name in names]
        results = [f.result() for f in futures]
    doc = {"bench": "fastscan", "seconds": time.perf_counter() - t0, "judge": judge(results), "stages": results}
    emit(doc, args.out)
    if args.table is not None:
        _write_table(args.table, table(results))
    return 0 if doc["judge"]["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
