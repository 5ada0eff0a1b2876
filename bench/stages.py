"""Any stage, identified and tuned by itself: the grid of simulated stages of docs/stages.md.

    .venv/bin/python bench/stages.py [--out bench/results/stages.json] [--table docs/stages.md]
                                     [--jobs 2] [--only NAME ...]

For every stage of ``STAGES`` a config is made from config/sim.toml by changing only
``[driver.options]`` and ``[model] path`` (written to a scratch directory, as a lab would),
then, from that config alone and in this order:

1. `stagehil identify` (KP model and dynamics),
2. `stagehil tune` (every controller; the result saved with the stage model),
3. `stagehil simulate` of every controller on ``paper-triangle`` and ``paper-complex``
   (3 s, errors after 1 s), with the parameters tune saved; a refused controller is run only
   to confirm the refusal (it must raise ``ControllerRefused``).

It checks the identified resonance (within 5 %) and damping (within 30 %) against the
simulator's settings, that every controller was refused or stable (no fault, and its maximum
error below 10 % of the reference's range, for the controllers with feedback), adaptive-kp-inverse's RMS error on paper-triangle
against the measurement floor (3x at 250 Hz and above, 10x at 150 Hz), and its mean absolute
error on paper-complex against smc's where the stage can reach that reference. Each run's
``oscillation_peak_ratio`` (``SafetyLimits.oscillation_peak_ratio``: how near it came to the
oscillation detector's limits, 1 trips) and the largest of them in the summary show how far
the default limits sit above stable tracking. The same
functions as the command line, called in-process, ``--jobs`` stages at a time.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from _out import emit

ROOT = Path(__file__).resolve().parents[1]
REFERENCES = ("paper-triangle", "paper-complex")
RESONANCES_HZ = (150.0, 250.0, 500.0, 1000.0, 2000.0, 4000.0)
DAMPINGS = (0.02, 0.04, 0.1, 0.25)


def _stages() -> dict[str, dict]:
    grid = {f"{f:g}Hz-z{z:g}": {"resonance_hz": f, "damping_ratio": z} for f in RESONANCES_HZ for z in DAMPINGS}
    base = {"resonance_hz": 500.0, "damping_ratio": 0.04}
    extras = {
        "gain0.7": {**base, "gain_um_per_v": 0.7},
        "gain1.3": {**base, "gain_um_per_v": 1.3},
        "hyst5": {**base, "hysteresis_pct": 5.0},
        "hyst20": {**base, "hysteresis_pct": 20.0},
        "asym0.3": {**base, "asymmetry": 0.3},
        "gain1.3-hyst20-2000Hz": {"resonance_hz": 2000.0, "damping_ratio": 0.02, "gain_um_per_v": 1.3, "hysteresis_pct": 20.0},
    }
    return {**grid, **extras}


STAGES = _stages()


def stage_config(name: str, changes: dict, scratch: Path) -> Path:
    """config/sim.toml with only [driver.options] and [model] path changed."""
    import tomllib

    text = (ROOT / "config" / "sim.toml").read_text()
    doc = tomllib.loads(text)
    options = {**doc["driver"]["options"], **changes}
    lines, section = [], None
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("["):
            section = stripped.split("]")[0].strip("[")
            lines.append(line)
            if section == "driver.options":
                lines += [f"{k} = {json.dumps(v)}" for k, v in options.items()]
            continue
        if section == "driver.options":
            continue
        if section == "model" and stripped.startswith("path"):
            line = f'path = "{scratch / (name + ".json")}"'
        lines.append(line)
    path = scratch / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def run_stage(name: str, scratch: str) -> dict:
    from stagehil.config import load_config
    from stagehil.control import ControllerRefused, controller_names
    from stagehil.runtime.rig import Rig
    from stagehil.runtime.stagefile import load_stage_model_if_any
    from stagehil.wire.telemetry import Rows
    from stagehil.workflows.identify import run_identification
    from stagehil.workflows.simulate import run_simulation
    from stagehil.workflows.tune import tune_all

    changes = STAGES[name]
    cfg_path = stage_config(name, changes, Path(scratch))
    cfg = load_config(cfg_path)
    t0 = time.perf_counter()
    ident = run_identification(cfg)
    t_ident = time.perf_counter() - t0
    t0 = time.perf_counter()
    tuned = {r["controller"]: r for r in tune_all(load_config(cfg_path))}
    t_tune = time.perf_counter() - t0
    t_default = tuned["adaptive-kp-inverse"]["seconds"]
    runs: dict[str, dict] = {}
    cfg = load_config(cfg_path)
    limits = Rig(cfg, stage=load_stage_model_if_any(cfg.model_path)).safety_limits()  # the loop's own supervisor
    for ctl in controller_names():
        runs[ctl] = {}
        for ref in REFERENCES:
            try:
                r, rows, fields = run_simulation(cfg, controller=ctl, reference=ref, duration_s=3.0, settle_s=1.0,
                                                 on_fault="report")
            except ControllerRefused as exc:
                runs[ctl][ref] = {"refused": str(exc)}
                continue
            runs[ctl][ref] = {k: r.get(k) for k in ("rms_error_um", "mean_abs_error_um", "max_abs_error_um",
                                                    "reference_range_um", "floor_rms_um", "fault")}
            # how near the run came to the oscillation detector's limits (1 trips it)
            runs[ctl][ref]["oscillation_peak_ratio"] = limits.oscillation_peak_ratio(
                *(Rows(fields, rows)[f] for f in ("y_um", "yd_um", "u_v")))
    d = ident["dynamics"]
    return {
        "stage": name,
        "options": changes,
        "identified": {k: d[k] for k in ("resonance_hz", "damping_ratio", "dc_gain_um_per_v", "delay_samples", "fit_pct")},
        "hysteresis_width_pct": ident["hysteresis_width_pct"],
        "seconds": {"identify": t_ident, "tune_all": t_tune, "tune_default": t_default},
        "tune": {k: {"refused": v["refused"], "margins": v["margins"], "params": v["params"]} for k, v in tuned.items()},
        "runs": runs,
    }


def judge(result: dict) -> dict:
    """The checks of the module docstring, for one stage."""
    opts, idf = result["options"], result["identified"]
    f_err = abs(idf["resonance_hz"] / opts["resonance_hz"] - 1.0)
    z_err = abs(idf["damping_ratio"] / opts["damping_ratio"] - 1.0)
    unstable = []
    for ctl, refs in result["runs"].items():
        for ref, r in refs.items():
            if "refused" in r:
                continue
            # a feedforward controller cannot oscillate: only a fault would count against it
            loose = ctl in ("open-loop", "inverse-feedforward")
            bad = r.get("fault") or (not loose and not ((r["max_abs_error_um"] or math.inf) < 0.1 * r["reference_range_um"]))
            if bad:
                unstable.append(f"{ctl} on {ref}")
    aki = result["runs"]["adaptive-kp-inverse"]
    tri = aki["paper-triangle"]
    floor_ratio = None if "refused" in tri or tri.get("fault") else tri["rms_error_um"] / tri["floor_rms_um"]
    limit = 10.0 if opts["resonance_hz"] < 250 else 3.0
    gain = opts.get("gain_um_per_v", 0.75)
    reachable = 2.0 + gain * 75.0 <= 0.95 * 100.0  # the sensor's full scale is 100 um
    cpx, smc = aki["paper-complex"], result["runs"]["smc"]["paper-complex"]
    beats_smc = None
    if reachable and "refused" not in cpx and not cpx.get("fault"):
        beats_smc = "refused" in smc or bool(smc.get("fault")) or cpx["mean_abs_error_um"] < smc["mean_abs_error_um"]
    return {
        "resonance_error_pct": 100 * f_err, "damping_error_pct": 100 * z_err,
        "resonance_ok": f_err <= 0.05, "damping_ok": z_err <= 0.30,
        "unstable": unstable,
        "aki_triangle_floor_ratio": floor_ratio, "aki_floor_limit": limit,
        "aki_floor_ok": floor_ratio is not None and floor_ratio <= limit,
        "complex_reachable": reachable, "aki_beats_smc_on_complex": beats_smc,
    }


def table(results: list[dict]) -> str:
    head = ("| stage | identified f (Hz) / damping | adaptive-kp-inverse triangle rms (nm), x floor | "
            "complex mean abs (nm): aki / smc | refused | identify + tune default (s) |")
    rows = [head, "|" + "---|" * 6]
    for r in results:
        j, idf = r["judge"], r["identified"]
        aki, smc = r["runs"]["adaptive-kp-inverse"], r["runs"]["smc"]
        tri = aki["paper-triangle"]

        def mae(x):
            if "refused" in x or x.get("fault"):
                return "refused" if "refused" in x else f"fault ({x['fault']['cause']})"
            return f"{x['mean_abs_error_um'] * 1e3:.0f}"

        tri_s = mae(tri) if ("refused" in tri or tri.get("fault")) else f"{tri['rms_error_um'] * 1e3:.1f}, {j['aki_triangle_floor_ratio']:.1f}x"
        cpx = f"{mae(aki['paper-complex'])} / {mae(smc['paper-complex'])}" + ("" if j["complex_reachable"] else " (unreachable)")
        refused = ", ".join(k for k, v in r["tune"].items() if v["refused"]) or "-"
        secs = r["seconds"]["identify"] + r["seconds"]["tune_default"]
        rows.append(f"| {r['stage']} | {idf['resonance_hz']:.1f} / {idf['damping_ratio']:.4f} "
                    f"({j['resonance_error_pct']:.2f} %, {j['damping_error_pct']:.1f} %) | {tri_s} | {cpx} | {refused} | {secs:.0f} |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--table", type=Path, help="write the markdown table here")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", nargs="*", help="stage names (default: all)")
    args = ap.parse_args(argv)
    names = args.only or list(STAGES)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="stagehil-stages-") as scratch:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            futures = {n: pool.submit(run_stage, n, scratch) for n in names}
            results = []
            for n in names:
                r = futures[n].result()
                r["judge"] = judge(r)
                print(f"{n}: {json.dumps(r['judge'])}", file=sys.stderr, flush=True)
                results.append(r)
    checks = [r["judge"] for r in results]
    summary = {
        "stages": len(results),
        "resonance_within_5pct": sum(c["resonance_ok"] for c in checks),
        "damping_within_30pct": sum(c["damping_ok"] for c in checks),
        "unstable_runs": [f"{r['stage']}: {u}" for r in results for u in r["judge"]["unstable"]],
        "aki_floor_ok": sum(c["aki_floor_ok"] for c in checks),
        "aki_beats_smc_where_reachable": sum(bool(c["aki_beats_smc_on_complex"]) for c in checks if c["complex_reachable"]),
        "reachable": sum(c["complex_reachable"] for c in checks),
        "identify_plus_tune_default_s": {"max": max(r["seconds"]["identify"] + r["seconds"]["tune_default"] for r in results)},
        # the nearest any run came to the oscillation detector: the headroom of its limits
        "oscillation_peak_ratio": max(((v["oscillation_peak_ratio"], f"{r['stage']}: {c} on {ref}")
                                       for r in results for c, refs in r["runs"].items() for ref, v in refs.items()
                                       if "oscillation_peak_ratio" in v), default=None),
        "wall_s": time.perf_counter() - t0,
    }
    if args.table:
        args.table.write_text(args.table.read_text().split("<!-- table -->")[0] + "<!-- table -->\n\n" + table(results)
                              if args.table.exists() else table(results))
    emit({"summary": summary, "stages": results}, args.out)
    return 0 if not summary["unstable_runs"] else 1


if __name__ == "__main__":
    sys.exit(main())
