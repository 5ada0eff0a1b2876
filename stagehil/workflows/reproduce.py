"""`stagehil reproduce --out DIR`: the paper's experiments, in simulation, beside its numbers.

1. Identification (paper Section 4.2, Figures 6 and 7): the paper's gradient descent on a
   triangle (max steady modelling error, paper 0.99 %) and the model's error on the complex
   wave (paper 1.21 %); also our NNLS fit on the identification excitation.
2. Tracking a triangle with the paper's law (Figures 8 and 9; paper: mean 0.2526 um, RMS
   0.3063 um on its real stage).
3. The complex wave, adaptive against SMC (Figures 10 and 11; paper: mean error 23.43 %
   below SMC).
4. Every controller on both paper references, and the robustness cases.

Writes ``results.md`` (the tables), ``results.json`` and PNG figures into DIR. The stage is
``config/sim.toml`` unless ``--config`` says otherwise; it is identified into DIR and the
controllers run with the parameters `stagehil tune` designs for it (it refuses none on the
default stage; a refusal would stop reproduce with tune's reason). The robustness cases run the nominal stage's design on
perturbed stages, which is what they test.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from stagehil.config import Config, ModelConfig, parse_config
from stagehil.control import controller_names
from stagehil.numerics.excitation import paper_complex_voltage, triangle
from stagehil.numerics.hysteresis import KPOperator, identify_lms
from stagehil.runtime.rig import Rig
from stagehil.runtime.stagefile import load_stage_model
from stagehil.wire.telemetry import Rows
from stagehil.workflows.identify import drive_open_loop, run_identification
from stagehil.workflows.progress import Progress, report_to
from stagehil.workflows.report import make_report
from stagehil.workflows.simulate import run_simulation
from stagehil.workflows.tune import tune_all

DURATION_S, SETTLE_S = 5.0, 1.0
REFERENCES = ("paper-triangle", "paper-complex")
# Within reach of every robustness stage: the -30 % gain stage tops out near 52 um at 100 V,
# and the Bouc-Wen stage rests about 8 um up at 0 V, so the paper references ask for the
# impossible there.
REACHABLE = "triangle:low=12,high=40,freq=1"
PAPER = {
    "ident_triangle_pct": 0.99,
    "ident_complex_pct": 1.21,
    "triangle_mean_um": 0.2526,
    "triangle_rms_um": 0.3063,
    "complex_reduction_pct": 23.43,
}


def _with_options(cfg: Config, **options) -> Config:
    doc = cfg.model_dump()
    doc["driver"]["options"] = {**doc["driver"]["options"], **options}
    return parse_config(doc, source=cfg.source)


def paper_identification(cfg: Config, *, progress: Progress | None = None) -> dict[str, Any]:
    """The paper's protocol: gradient descent (eta_g = 0.01, L = 17) on a 1 Hz, 0..75 V triangle.

    Reports the maximum modelling error over the last period of the triangle (its "steady"
    error) and, with those weights, over the complex wave that follows. ``progress`` hears the
    samples played.
    """
    rate = cfg.loop.rate_hz
    t = np.arange(int(20 * rate)) / rate
    u_tri = triangle(t, low=0.0, high=75.0, freq_hz=1.0)
    u_cplx = paper_complex_voltage(np.arange(int(3 * rate)) / rate)
    u = np.concatenate((u_tri, u_cplx))
    with Rig(cfg) as rig:  # the driver alone: played open loop
        y = drive_open_loop(rig.driver, cfg.io, u, progress=progress,
                            what="reproduce: the paper's identification protocol, samples")
    lag = 2  # read-then-write plus the stage's one-sample transport delay
    uu, yy = u[: u.size - lag], y[lag:]
    n = u_tri.size
    stride = 20  # the operator is rate independent; the paper's LMS updates every row kept
    model = identify_lms(KPOperator(0.0, 100.0, 17), uu[:n], yy[:n], eta_g=0.01, epochs=5, stride=stride)
    h = model.run(uu)
    last = slice(n - int(rate), n)
    span_tri = float(np.ptp(yy[:n]))
    cplx = slice(n + int(rate), uu.size)  # after one period of the complex wave
    return {
        "triangle_max_pct": 100.0 * float(np.abs(h[last] - yy[last]).max()) / span_tri,
        "complex_max_pct": 100.0 * float(np.abs(h[cplx] - yy[cplx]).max()) / float(np.ptp(yy[cplx])),
    }


def _comparison_figure(runs: dict[str, tuple[np.ndarray, tuple[str, ...]]], path: Path, title: str) -> Path:
    fig = Figure(figsize=(8.0, 6.0), dpi=120)
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    first = next(iter(runs.values()))
    desired = Rows(first[1], first[0])
    t = desired["t"]
    ax1.plot(t, desired["yd_um"], "k--", lw=1.0, label="desired")
    for name, (array, fields) in runs.items():
        rows = Rows(fields, array)
        ax1.plot(t, rows["y_um"], lw=0.8, label=name)
        ax2.plot(t, rows["e_um"], lw=0.6, label=name)
    ax1.set_ylabel("position (um)")
    ax2.set_ylabel("tracking error (um)")
    ax2.set_xlabel("time (s)")
    for ax in (ax1, ax2):
        ax.axvspan(t[0], SETTLE_S, color="0.9")
        ax.grid(True, alpha=0.4)
        ax.legend(loc="upper right", fontsize=8)
    ax1.set_title(title)
    fig.tight_layout()
    fig.savefig(path)
    return path


def reproduce(cfg: Config, out: Path, *, progress: Progress | None = None) -> dict[str, Any]:
    """Run every experiment (module docstring) into ``out``; returns what ``results.json`` holds.
    ``progress`` (``stagehil.workflows.progress``) hears each section's steps: identification, tuning,
    every controller on both references, the figures, the robustness cases."""
    say = report_to(progress)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    ident = run_identification(cfg, out_path=out / "sim-kp.json", progress=progress)
    tune_all(cfg.model_copy(update={"model": ModelConfig(path=(out / "sim-kp.json").resolve())}), progress=progress)
    model = load_stage_model(out / "sim-kp.json")
    paper_ident = paper_identification(cfg, progress=progress)

    def sim(controller, reference, *, stage=cfg, record=None, on_fault="raise"):
        # each controller takes its own copy of the model (ControllerContext.require_model)
        return run_simulation(
            stage, controller=controller, reference=reference, duration_s=DURATION_S, settle_s=SETTLE_S,
            stage=model, record=record, on_fault=on_fault,
        )

    table: dict[str, dict[str, dict[str, float]]] = {}
    runs: dict[tuple[str, str], tuple[np.ndarray, tuple[str, ...]]] = {}
    pairs = [(name, ref) for name in controller_names() for ref in REFERENCES]
    for i, (name, ref) in enumerate(pairs):
        say(i, len(pairs), f"reproduce: every controller on both paper references: {name} on {ref}")
        record = out / f"{name}-{ref}.h5" if name in ("adaptive-kp", "adaptive-kp-inverse", "smc") else None
        result, rows, fields = sim(name, ref, record=record)
        table.setdefault(name, {})[ref] = result
        if record is not None:
            runs[(name, ref)] = (rows, fields)
    figures = []
    for i, (name, ref) in enumerate(runs):
        say(i, len(runs), f"reproduce: figures of {name} on {ref}")
        sub = out / "figures" / f"{name}-{ref}"
        figures += make_report(out / f"{name}-{ref}.h5", sub, settle_s=SETTLE_S)
        (out / f"{name}-{ref}.h5").unlink()
    figures.append(
        _comparison_figure(
            {n: runs[(n, "paper-complex")] for n in ("smc", "adaptive-kp", "adaptive-kp-inverse")},
            out / "figures" / "complex-wave-comparison.png",
            "Complex wave: adaptive laws against SMC (cf. the paper's Figure 11)",
        )
    )

    robust = {}
    nominal = cfg.driver.options
    f0 = float(nominal.get("resonance_hz", 800.0))
    g0 = float(nominal.get("gain_um_per_v", 0.75))
    cases = {
        "resonance -30 %": {"resonance_hz": 0.7 * f0},
        "resonance +30 %": {"resonance_hz": 1.3 * f0},
        "gain -30 %": {"gain_um_per_v": 0.7 * g0},
        "gain +30 %": {"gain_um_per_v": 1.3 * g0},
        "bouc-wen hysteresis": {"hysteresis": "bouc-wen"},
    }
    for i, (label, opts) in enumerate(cases.items()):
        say(i, len(cases), f"reproduce: robustness of adaptive-kp-inverse: {label}")
        stage = _with_options(cfg, **opts)
        # a design for one stage may well be unstable on another: the supervisor stops it, and
        # that is the result (re-identify and re-tune when the stage changes)
        robust[label] = {ref: sim("adaptive-kp-inverse", ref, stage=stage, on_fault="report")[0]
                         for ref in (*REFERENCES, REACHABLE)}
    say(len(cases), len(cases), "reproduce: done")

    kp_c = table["adaptive-kp"]["paper-complex"]["mean_abs_error_um"]
    smc_c = table["smc"]["paper-complex"]["mean_abs_error_um"]
    inv_c = table["adaptive-kp-inverse"]["paper-complex"]["mean_abs_error_um"]
    summary = {
        "identification": ident,
        "paper_protocol_identification": paper_ident,
        "tracking": table,
        "robustness": robust,
        "complex_reduction_vs_smc_pct": {
            "adaptive-kp": 100.0 * (1.0 - kp_c / smc_c),
            "adaptive-kp-inverse": 100.0 * (1.0 - inv_c / smc_c),
        },
        "seconds": time.perf_counter() - t_start,
        "figures": [str(p.relative_to(out)) for p in figures],
    }
    (out / "results.json").write_text(json.dumps(summary, indent=1, default=float) + "\n")
    (out / "results.md").write_text(render_markdown(summary))
    return summary


def _nm(x: float) -> str:
    return f"{1e3 * x:.1f}"


def render_markdown(s: dict[str, Any]) -> str:
    ident, pid = s["identification"], s["paper_protocol_identification"]
    tr = s["tracking"]
    kp_tri = tr["adaptive-kp"]["paper-triangle"]
    red = s["complex_reduction_vs_smc_pct"]
    lines = [
        "# The paper's experiments, reproduced in simulation",
        "",
        "Stage: `config/sim.toml` (Preisach hysteresis 12 %, creep 1 %/decade, 800 Hz resonance,",
        "3 nm sensor noise, 12-bit converters, 10 kHz). The paper's numbers are from its real stage.",
        f"Runs: {DURATION_S:g} s, errors after {SETTLE_S:g} s. Made by `stagehil reproduce --out DIR`.",
        "",
        "## Paper against stagehil",
        "",
        "| experiment | paper | stagehil |",
        "|---|---|---|",
        f"| identification, gradient descent on a triangle: max steady error | {PAPER['ident_triangle_pct']} % | {pid['triangle_max_pct']:.2f} % |",
        f"| same weights on the complex wave: max error | {PAPER['ident_complex_pct']} % | {pid['complex_max_pct']:.2f} % |",
        f"| NNLS on the identification excitation, complex wave held out: max error | - | {ident['validation']['max_error_pct']:.2f} % |",
        f"| triangle tracking, adaptive law: mean abs error | {PAPER['triangle_mean_um']} um | {kp_tri['mean_abs_error_um']:.4f} um |",
        f"| triangle tracking, adaptive law: RMS error | {PAPER['triangle_rms_um']} um | {kp_tri['rms_error_um']:.4f} um |",
        f"| complex wave: mean error below SMC, paper's law | {PAPER['complex_reduction_pct']} % | {red['adaptive-kp']:.1f} % |",
        f"| complex wave: mean error below SMC, exact-inverse law | - | {red['adaptive-kp-inverse']:.1f} % |",
        "",
        "## Every controller, both references (nm)",
        "",
        "| controller | triangle RMS | triangle mean | triangle max | complex RMS | complex mean | complex max | real-time factor |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, by_ref in sorted(tr.items(), key=lambda kv: kv[1]["paper-complex"]["rms_error_um"]):
        a, b = by_ref["paper-triangle"], by_ref["paper-complex"]
        lines.append(
            f"| `{name}` | {_nm(a['rms_error_um'])} | {_nm(a['mean_abs_error_um'])} | {_nm(a['max_abs_error_um'])} | "
            f"{_nm(b['rms_error_um'])} | {_nm(b['mean_abs_error_um'])} | {_nm(b['max_abs_error_um'])} | "
            f"{min(a['realtime_factor'], b['realtime_factor']):.1f} |"
        )
    floor = tr["adaptive-kp-inverse"]["paper-triangle"]["floor_rms_um"]
    lines += [
        "",
        f"Measurement floor (sensor noise and ADC quantisation alone): {_nm(floor)} nm RMS.",
        "Sorted by complex-wave RMS. The real-time factor is simulated seconds per wall second on this",
        "machine for that run (a noisy shared VM; see `bench/` for the benchmark).",
        "",
        "## Robustness of `adaptive-kp-inverse` (stage changed, controller and model as tuned on the nominal stage; nm)",
        "",
        f"| stage | triangle RMS | triangle max | complex RMS | complex max | `{REACHABLE}` RMS | max |",
        "|---|---|---|---|---|---|---|",
    ]
    def cells(r):
        if r.get("fault"):
            return [f"fault: {r['fault']['cause']} at {r['fault']['t_s']:.3f} s", "-"]
        return [_nm(r["rms_error_um"]), _nm(r["max_abs_error_um"])]

    for label, by_ref in s["robustness"].items():
        row = [c for ref in ("paper-triangle", "paper-complex", REACHABLE) for c in cells(by_ref[ref])]
        lines.append(f"| {label} | " + " | ".join(row) + " |")
    lines += [
        "",
        "The stages with the gain 30 % low and with Bouc-Wen hysteresis cannot reach all of the paper",
        "references. The -30 % gain stage makes about 52 um at 100 V, while paper-complex asks for",
        "58 um; the Bouc-Wen stage rests about 8 um up at 0 V, while both references go down to 2 um.",
        "Their large maxima are those unreachable stretches, with the actuator at its limit. The",
        "last two columns use a triangle that every stage can reach. A `fault` is the safety",
        "supervisor stopping a loop that the stage change made unstable: the design cancels the",
        "nominal resonance, so a stage whose resonance moved needs `stagehil identify` and",
        "`stagehil tune` again (docs/stages.md).",
    ]
    lines += [
        "",
        "The paper's identification protocol (gradient descent on a plain triangle) fits the",
        "triangle itself but generalises poorly to the complex wave: a triangle visits only the",
        "major loop, and its inner reversals are never seen. The identification excitation",
        "(`stagehil identify`, reversal curves and random reversals) with NNLS is the fix.",
        "",
        "## Figures",
        "",
    ]
    for fig in s["figures"]:
        lines.append(f"![{fig}]({fig})")
    return "\n".join(lines) + "\n"
