"""The safety supervisor on simulated stages: how fast it stops an oscillation, and whether
normal tracking ever trips it.

    .venv/bin/python bench/oscillation.py [--out bench/results/oscillation.json] [--seeds 3]

1. Destabilise: on stages with resonance 150, 800, 4000 Hz and damping 0.02, 0.1 (the rest of
   `config/sim.toml`, with `[plant]` set to the stage), an integral-only `pid` at a quarter of
   its stability limit (:math:`k_i = 0.25 \\cdot 2\\zeta\\omega_r / g`) tracks paper-triangle;
   at t = 0.6 s its proportional gain is raised to F x :math:`2\\zeta / g` (F = 1: the gain at
   which the resonance peak alone gives unit loop gain), F the smallest of ``KP_LADDER`` whose
   loop, run without the supervisor, oscillates (band-limited error RMS over the 0.5 s after
   the change above ``oscillation_um_rms``): the hysteresis' small incremental gain keeps
   small oscillations from growing, so the margin is well above F = 1. Reported, as the median
   over ``--seeds`` sensor-noise seeds: the trip's latency from the gain change and from the
   onset (the first sample after the change whose band-limited |e| exceeds its largest value
   in the 0.5 s of normal tracking before it), the time until the output is at the safe value
   (the trip plus ``[safety] fault_ramp_s``), and the output then (driver and last row).
   Also the latency from the first sample whose band-limited |e| exceeds the peak of a sine at
   ``oscillation_um_rms`` (``latency_from_limit_ms``: the detector's own lag; the time from the
   onset to there is the oscillation growing, slow just past the margin of a lightly damped
   stage). ``growth_per_s`` is that growth (the slope of the log of the band-limited |e|'s
   peaks per resonance period); and the same is reported, under ``fast``, with the gain
   raised ``FAST_FACTOR`` times further, well past the margin, where the oscillation grows
   in a few periods and the latency is the detector's own.
2. False trips: every controller with its current defaults (and the KP model of `[model]`;
   controllers that need one are skipped without it) tracks paper-triangle and paper-complex
   for 3 s on the same stages. A trip counts as true when the same run without the supervisor
   is really unstable or not tracking at all at some point (a position fault; |e| above 10 um,
   twice what open-loop control leaves; or band-limited peaks above 2 um for the error or
   10 V for the voltage, about the peaks of sines at twice the default RMS limits), else as
   false.

The per-call cost of the supervisor's kernel is timed too (``supervisor_ns``: median of 9
timeit runs of 200 000 calls, plus the row write; the Python call overhead included).
Never asserted in tests.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import timeit
from pathlib import Path

import numpy as np

from _out import emit
from stagehil.config import Config, load_config
from stagehil.control import controller_names
from stagehil.errors import StagehilError
from stagehil.numerics.reference import parse_reference
from stagehil.runtime.rig import Rig
from stagehil.runtime.cycle import SLOT
from stagehil.runtime.safety import SafetyFault, SafetyLimits
from stagehil.runtime.stagefile import load_stage_model_if_any
from stagehil.wire.telemetry import Rows
from stagehil.workflows.simulate import after_fault, run_simulation

ROOT = Path(__file__).resolve().parents[1]
STAGES = [(150.0, 0.02), (150.0, 0.1), (800.0, 0.02), (800.0, 0.1), (4000.0, 0.02), (4000.0, 0.1)]
KP_LADDER = (3.0, 10.0, 30.0, 100.0, 300.0)
FAST_FACTOR = 3.0  # "well past the margin": this times the smallest factor that oscillates
T_CHANGE_S = 0.6
T_AFTER_S = 0.5
REFERENCES = ("paper-triangle", "paper-complex")
NO_SUPERVISOR = {"oscillation_v_rms": 1e12, "oscillation_um_rms": 1e12, "following_error_um": 1e12, "rail_samples": 1_000_000}


def stage_config(base: Config, res: float, zeta: float, *, seed: int = 0, safety: dict | None = None) -> Config:
    d = base.model_dump()
    d.pop("source", None)
    d["driver"]["options"].update(resonance_hz=res, damping_ratio=zeta, seed=seed)
    d["plant"] = {**(d.get("plant") or {}), "resonance_hz": res, "damping_ratio": zeta}  # the stage's, as [plant]
    d["safety"].update(safety or {})
    d["model"]["path"] = str(base.model_path)
    return Config.model_validate(d)


def destabilise(cfg: Config, kp_factor: float) -> dict:
    """One run of part 1; returns the latencies (ms) and the output after the trip."""
    dt = cfg.period_s
    g = cfg.driver.options.get("gain_um_per_v", 0.75)
    res, zeta = cfg.plant.resonance_hz, cfg.plant.damping_ratio
    ki = 0.25 * 2.0 * zeta * 2.0 * math.pi * res / g
    kp_bad = kp_factor * 2.0 * zeta / g
    # no stage model: the loop's nominal stage is [plant], the one this stage config sets
    rig = Rig.build(cfg, "pid", {"ki_per_s": ki, "kp": 0.0, "kd_s": 0.0}, stage=None)
    driver, ctl, cycle = rig.driver, rig.controller, rig.cycle
    n_change, n = int(round(T_CHANGE_S / dt)), int(round((T_CHANGE_S + T_AFTER_S) / dt))
    ref = parse_reference("paper-triangle", dt_s=dt, duration_s=n * dt)
    trip: SafetyFault | None = None
    with rig:
        yd = rig.ramp_in(ref, n)
        rows = np.zeros((n, len(cycle.fields)))
        k = 0
        try:
            for k in range(n):
                if k == n_change:  # the gain raised past its margin, in the running controller
                    ctl.core.g = ctl.core.g.model_copy(update={"kp": kp_bad})
                cycle.step(k, yd[k : k + 3], rows[k])
        except SafetyFault as exc:
            trip = exc
        if trip is not None:
            rows = after_fault(cycle, rows, k, trip, u_safe=cfg.safety.u_min_v)
        piezo_after = driver.piezo_v
    if trip is not None and k < n_change:  # the loop it starts from is not stable on this stage
        return {"ki_per_s": ki, "kp_raised": kp_bad, "tripped": False, "tripped_before_change": str(trip)}
    rows = Rows(cycle.fields, rows)
    eb = np.abs(band(rows["e_um"], cfg))
    end = k if trip is not None else n
    normal = float(np.max(eb[n_change - int(0.5 / dt) : n_change]))
    above = np.flatnonzero(eb[n_change:end] > normal)
    at_limit = np.flatnonzero(eb[n_change:end] > np.sqrt(2.0) * cfg.safety.oscillation_limits[1])
    out = {"ki_per_s": ki, "kp_raised": kp_bad, "normal_band_error_um": normal,
           "band_error_rms_after_um": float(np.sqrt(np.mean(eb[n_change:end] ** 2))),
           "tripped": trip is not None, "cause": None if trip is None else trip.cause}
    if trip is not None:
        k_onset = n_change + int(above[0]) if above.size else None
        out["growth_per_s"] = growth_rate(eb[n_change:k], dt, res)
        out.update(latency_from_change_ms=(k - n_change) * dt * 1e3,
                   latency_from_onset_ms=None if k_onset is None else (k - k_onset) * dt * 1e3,
                   latency_from_limit_ms=None if not at_limit.size else (k - n_change - int(at_limit[0])) * dt * 1e3,
                   safe_after_change_ms=(k - n_change + cycle.safety.fault_ramp_n) * dt * 1e3,
                   piezo_v_after=piezo_after, last_row_u_v=float(rows["u_v"][-1]))
    return out


def growth_rate(eb: np.ndarray, dt: float, resonance_hz: float) -> float | None:
    """The oscillation's growth rate (1/s): a straight line through the log of the band-limited
    |e|'s peak in each resonance period, over the last half of the periods before the trip
    (by then the oscillation stands well above the tracking error)."""
    n = max(int(round(1.0 / (resonance_hz * dt))), 1)
    m = eb.size // n
    if m < 4:
        return None
    peaks = np.abs(eb[: m * n]).reshape(m, n).max(axis=1)
    half = peaks[m // 2 :]
    t = (np.arange(m // 2, m) + 0.5) * n * dt
    return float(np.polyfit(t, np.log(np.maximum(half, 1e-12)), 1)[0])


def band(x: np.ndarray, cfg: Config) -> np.ndarray:
    """``x`` through the supervisor's band (the same sections, offset by the first sample)."""
    limits = SafetyLimits(cfg.safety, cfg.period_s, resonance_hz=cfg.plant.resonance_hz)
    c = limits.state[:15].reshape(3, 5)
    y = x - x[0]
    for b0, b1, b2, a1, a2 in c:
        z1 = z2 = 0.0
        out = np.empty_like(y)
        for i, v in enumerate(y):
            o = b0 * v + z1
            z1 = b1 * v - a1 * o + z2
            z2 = b2 * v - a2 * o
            out[i] = o
        y = out
    return y


def really_unstable(cfg_free: Config, controller: str, reference: str, model, duration_s: float) -> tuple[bool, str]:
    """The same run without the supervisor: is the loop unstable (or not following at all)?"""
    try:
        _, rows, f = run_simulation(cfg_free, controller=controller, reference=reference, duration_s=duration_s, stage=model)
    except StagehilError as exc:
        return True, f"{type(exc).__name__} without the supervisor"
    e, u = rows[:, f.index("e_um")], rows[:, f.index("u_v")]
    e_max = float(np.max(np.abs(e)))
    eb, ub = float(np.max(np.abs(band(e, cfg_free)))), float(np.max(np.abs(band(u, cfg_free))))
    why = f"without the supervisor: max |e| {e_max:.3g} um, band-limited peaks {eb:.3g} um, {ub:.3g} V"
    return (e_max > 10.0 or eb > 2.0 or ub > 10.0), why


def false_trips(base: Config, model, duration_s: float) -> dict:
    runs, counts = [], {"runs": 0, "trips": 0, "true_trips": 0, "false_trips": 0, "skipped": 0}
    for res, zeta in STAGES:
        cfg = stage_config(base, res, zeta)
        free = stage_config(base, res, zeta, safety=NO_SUPERVISOR)
        for name in controller_names():
            for ref in REFERENCES:
                try:
                    result, _, _ = run_simulation(cfg, controller=name, reference=ref, duration_s=duration_s,
                                                  stage=model, on_fault="report")
                except StagehilError as exc:  # e.g. needs a KP model there is none of
                    counts["skipped"] += 1
                    runs.append({"resonance_hz": res, "damping_ratio": zeta, "controller": name, "reference": ref,
                                 "skipped": str(exc)})
                    continue
                counts["runs"] += 1
                row = {"resonance_hz": res, "damping_ratio": zeta, "controller": name, "reference": ref,
                       "rms_error_um": result["rms_error_um"], "fault": result["fault"]}
                if result["fault"] is not None:
                    counts["trips"] += 1
                    unstable, why = really_unstable(free, name, ref, model, duration_s)
                    counts["true_trips" if unstable else "false_trips"] += 1
                    row.update(true_trip=unstable, why=why)
                    row["fault"] = {k: v for k, v in result["fault"].items() if k != "message"}
                runs.append(row)
    return {"counts": counts, "runs": runs}


def supervisor_ns(cfg: Config) -> float:
    # the band at the default stage's resonance: the kernel's cost does not depend on where it is
    sl = SafetyLimits(cfg.safety, cfg.period_s, resonance_hz=800.0, ai_range_v=(0.0, 10.0), ai_bits=12)
    kernel, s, row = sl._kernel, sl.state, np.zeros(16)
    sl.ai_buffer[0] = 3.0

    def one() -> None:
        code = kernel(s, 30.0, 30.0, 40.0)
        if code:
            raise AssertionError
        row[SLOT["fault_code"]] = 0.0  # what the cycle writes of the kernel's verdict

    one()
    n = 200_000
    return statistics.median(timeit.timeit(one, number=n) / n * 1e9 for _ in range(9))


def _shown(path: Path) -> str:
    """A path as the results show it: relative to the repository when inside it."""
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return path.name


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "sim.toml")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=3.0, help="seconds of each false-trip run")
    args = ap.parse_args()
    base = load_config(args.config)
    model = load_stage_model_if_any(base.model_path)

    destab = []
    limit_um = base.safety.oscillation_limits[1]
    for res, zeta in STAGES:
        free = stage_config(base, res, zeta, safety=NO_SUPERVISOR)
        factor = next((f for f in KP_LADDER if destabilise(free, f).get("band_error_rms_after_um", 0.0) > limit_um), None)
        if factor is None:
            destab.append({"resonance_hz": res, "damping_ratio": zeta, "kp_factor": None,
                           "note": f"no factor of {KP_LADDER} makes the loop oscillate"})
            continue
        per_seed = [destabilise(stage_config(base, res, zeta, seed=s), factor) for s in range(args.seeds)]
        tripped = [r for r in per_seed if r["tripped"]]
        # the same well past the margin: the oscillation grows fast, so what is left is the detector
        fast = [destabilise(stage_config(base, res, zeta, seed=s), FAST_FACTOR * factor) for s in range(args.seeds)]
        fast_tripped = [r for r in fast if r["tripped"]]

        def med(key: str, runs=None):
            vals = [r[key] for r in (tripped if runs is None else runs) if r.get(key) is not None]
            return statistics.median(vals) if vals else None

        destab.append({"resonance_hz": res, "damping_ratio": zeta, "kp_factor": factor, "seeds": args.seeds,
                       "tripped": len(tripped), "tripped_before_change": sum("tripped_before_change" in r for r in per_seed),
                       "causes": sorted({r["cause"] for r in tripped}),
                       "ki_per_s": per_seed[0]["ki_per_s"], "kp_raised": per_seed[0]["kp_raised"],
                       "normal_band_error_um": med("normal_band_error_um") if tripped else None,
                       "latency_from_change_ms": med("latency_from_change_ms"),
                       "latency_from_onset_ms": med("latency_from_onset_ms"),
                       "latency_from_limit_ms": med("latency_from_limit_ms"),
                       "safe_after_change_ms": med("safe_after_change_ms"),
                       "growth_per_s": med("growth_per_s"),
                       "fast": {"kp_factor": FAST_FACTOR * factor, "tripped": len(fast_tripped),
                                "latency_from_change_ms": med("latency_from_change_ms", fast_tripped),
                                "latency_from_onset_ms": med("latency_from_onset_ms", fast_tripped),
                                "growth_per_s": med("growth_per_s", fast_tripped),
                                "safe_after_change_ms": med("safe_after_change_ms", fast_tripped),
                                "piezo_v_after": max((r["piezo_v_after"] for r in fast_tripped), default=None)},
                       "piezo_v_after": max((r["piezo_v_after"] for r in tripped), default=None),
                       "last_row_u_v": max((r["last_row_u_v"] for r in tripped), default=None)})
    doc = {"benchmark": "oscillation", "rate_hz": base.loop.rate_hz, "kp_ladder": list(KP_LADDER),
           "fault_ramp_s": base.safety.fault_ramp_s, "model": _shown(base.model_path) if model is not None else None,
           "supervisor_ns": supervisor_ns(base), "destabilise": destab,
           "false_trips": false_trips(base, model, args.duration)}
    emit(doc, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
