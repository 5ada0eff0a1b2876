"""`stagehil identify`: drive the excitation through the configured driver, fit, validate, save.

This is the one place that joins the numeric core (``hysteresis``, ``excitation``) to a
driver; the fitting itself is pure. The samples are paced by the driver (a simulated stage
advances one period per read, as fast as the CPU allows; a real card is paced by the loop
engine in the daemon).

Each cycle reads first and then writes, as the control loop does, so ``u[k]`` shows in the
measurement ``y[k + 1 + d]`` at the earliest, ``d`` being the stage's own transport delay.
The fit does not assume ``d``: it estimates the lag that fits best.
"""

from __future__ import annotations

import datetime
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import stagehil
from stagehil.config import Config, IoConfig
from stagehil.control._linear import major_loop, major_loop_line
from stagehil.errors import ParameterError
from stagehil.numerics import excitation
from stagehil.numerics.dynamics import DynamicsPlan, dynamics_excitation, estimate_response, identify_dynamics
from stagehil.numerics.hysteresis import KPOperator, fit_stats, identify_lms, identify_nnls, nnls_lag_residuals
from stagehil.numerics.stagemodel import FitRecord, FittedOn, Provenance, StageModel
from stagehil.runtime.daq import DaqDriver
from stagehil.runtime.rig import Rig
from stagehil.runtime.stagefile import save_stage_model
from stagehil.workflows.progress import Progress, report_to
from stagehil.workflows.tune import evaluate_defaults, tuned_controllers

FIT_ROWS = 60_000  # rows the NNLS fit keeps after thinning (KP is rate independent)
LMS_ROWS = 2_000  # rows per LMS epoch: many short epochs converge faster than a few long ones
MAX_LAG = 10  # samples of measurement lag searched (loop, transport delay, model mismatch)
CREEP_TIME_CONSTANTS_S = (0.1, 1.0, 10.0)  # one creep term per decade the excitation spans
PROGRESS_SAMPLES = 5_000  # samples played between two progress reports
FIT_STEPS = ("fitting the KP model", "fitting the dynamics", "judging every controller's default parameters")


def drive_open_loop(driver: DaqDriver, io: IoConfig, u_v: np.ndarray, *, progress: Progress | None = None,
                    what: str = "playing the signal open loop") -> np.ndarray:
    """Apply piezo voltages ``u_v`` one per period; return the measured positions (um).

    ``y[k]`` is read at the start of cycle k, before ``u_v[k]`` is written. ``progress``
    (``stagehil.workflows.progress``) hears the samples played so far, as ``what``.
    """
    say = report_to(progress)
    ao = np.zeros(1)
    ai = np.zeros(1)
    y = np.empty(u_v.size)
    scale, offset, gain = io.sensor_um_per_v, io.sensor_offset_um, io.amplifier_gain
    for start in range(0, u_v.size, PROGRESS_SAMPLES):
        say(start, u_v.size, what)
        for k, u in enumerate(u_v[start : start + PROGRESS_SAMPLES].tolist(), start):
            driver.read(ai)
            y[k] = ai[0] * scale + offset
            ao[0] = u / gain
            driver.write(ao)
    say(u_v.size, u_v.size, what)
    return y


def sensor_reads(cfg: Config, y_um: np.ndarray) -> np.ndarray:
    """True where the position sensor read inside its range (not at its ADC's end codes,
    ``Capabilities.ai_rails_v``, in the ``[io]`` scaling): where the stage's stroke exceeds
    the sensor's, the readings at the rail are not the position."""
    lo_v, hi_v = Rig(cfg).caps.ai_rails_v()
    io = cfg.io
    lo, hi = sorted((lo_v * io.sensor_um_per_v + io.sensor_offset_um, hi_v * io.sensor_um_per_v + io.sensor_offset_um))
    return (y_um > lo) & (y_um < hi)


def best_lag(u: np.ndarray, y: np.ndarray, *, make_operator, fit_from: int, dt_s: float, usable=None) -> int:
    """The measurement lag (samples) whose quick fit leaves the smallest training residual.

    Identifiable because the excitation varies its slew rate (see ``excitation``). On the
    model's own mesh: a coarser one trades its resolution for lag (the paper's L = 17 picks 5
    samples on the simulator's stage, whose loop and transport delay are 2; L = 40 and 60 pick 2).
    Judged by the ridge fit without the sign constraint, a triangular solve per lag: it picks
    the lag the NNLS fit picks (measured on the simulated stages with transport delays 0, 1
    and 3 and on a saturating one) at a fraction of the cost.
    """
    stride = max(1, (u.size - fit_from) // 10_000)
    residuals = nnls_lag_residuals(
        make_operator(), u, y, max_lag=MAX_LAG, fit_from=fit_from, stride=stride,
        creep_time_constants_s=CREEP_TIME_CONSTANTS_S, dt_s=dt_s, usable=usable, nonnegative=False,
    )
    return int(np.argmin(residuals))


@dataclass(frozen=True)
class IdentificationSignal:
    """The piezo voltages to play: the KP excitation (training), the held-out complex wave
    (validation), then the small-signal dynamics test from sample ``dynamics_from`` on."""

    u_v: np.ndarray
    n_train: int
    precondition: int
    dynamics_from: int
    dynamics: DynamicsPlan


def identification_signal(cfg: Config) -> IdentificationSignal:
    idc = cfg.identify
    rate = cfg.loop.rate_hz
    exc = excitation.identification_excitation(
        idc.u_min_v, idc.u_max_v, rate_hz=rate, slew_per_s=idc.slew_v_per_s, reversals=idc.reversals, seed=idc.seed
    )
    t_val = np.arange(int(round(idc.validation_s * rate))) / rate
    u_val = np.clip(excitation.paper_complex_voltage(t_val), idc.u_min_v, idc.u_max_v)
    u_dyn, plan = dynamics_excitation(
        idc.u_min_v, idc.u_max_v, rate_hz=rate, start_v=float(u_val[-1]), levels=idc.dynamics_levels,
        amplitude_pct=idc.dynamics_amplitude_pct, periods=idc.dynamics_periods, slew_v_per_s=idc.slew_v_per_s,
    )
    u = np.concatenate((exc.u, u_val, u_dyn))
    return IdentificationSignal(u, exc.u.size, exc.precondition_samples, exc.u.size + u_val.size, plan)


def run_identification(cfg: Config, *, method: str | None = None, out_path=None,
                       progress: Progress | None = None) -> dict[str, Any]:
    """Identify the configured stage; returns the `identify --json` result (design page).
    ``progress`` (``stagehil.workflows.progress``) hears the samples played, then the fit's steps."""
    signal = identification_signal(cfg)
    what = f"identify: playing {signal.u_v.size * cfg.period_s:.0f} s of excitation and tests, samples"
    with Rig(cfg) as rig:  # the driver alone: the excitation is played open loop, no controller
        y = drive_open_loop(rig.driver, cfg.io, signal.u_v, progress=progress, what=what)
    return fit_identification(cfg, signal, y, method=method, out_path=out_path, progress=progress)


def fit_identification(cfg: Config, signal: IdentificationSignal, y: np.ndarray, *, method: str | None = None, out_path=None,
                       progress: Progress | None = None) -> dict[str, Any]:
    """Fit, validate and save the model from the measured response ``y`` to ``signal``.

    ``y[k]`` is the position read at the start of cycle k, before ``u_v[k]`` was written (the
    daemon's job and `drive_open_loop` both measure it so). ``progress`` hears each of
    ``FIT_STEPS`` as it starts.
    """
    say = report_to(progress)
    idc = cfg.identify
    method = method or idc.method
    rate, dt = cfg.loop.rate_hz, cfg.period_s
    say(0, len(FIT_STEPS), f"identify: {FIT_STEPS[0]} ({method}, L = {idc.levels})")
    u = signal.u_v

    def make_operator():
        return KPOperator(idc.u_min_v, idc.u_max_v, idc.levels)

    n_train, pre, n_kp = signal.n_train, signal.precondition, signal.dynamics_from
    reads = sensor_reads(cfg, y)  # a reading at the sensor's rail says only "there or beyond"
    lag = best_lag(u[:n_train], y[:n_train], make_operator=make_operator, fit_from=pre, dt_s=dt, usable=reads[:n_train])
    u_fit, y_fit, ok = u[: n_kp - lag], y[lag:n_kp], reads[lag:n_kp]  # u_fit[k] produced y_fit[k]
    stride = max(1, (n_train - lag - pre) // FIT_ROWS)
    creep = {"creep_time_constants_s": CREEP_TIME_CONSTANTS_S, "dt_s": dt, "usable": ok[:n_train]}
    t0 = time.perf_counter()
    if method == "nnls":
        model = identify_nnls(make_operator(), u_fit[:n_train], y_fit[:n_train], fit_from=pre, stride=stride, **creep)
    else:  # the paper's online gradient descent, over the same thinned samples
        lms_stride = max(1, (n_train - lag) // LMS_ROWS)
        model = identify_lms(
            make_operator(), u_fit[:n_train], y_fit[:n_train], eta_g=idc.eta_g, epochs=idc.epochs, stride=lms_stride, **creep
        )
    fit_seconds = time.perf_counter() - t0

    prediction = model.predict(u_fit)
    model.reset()
    train = np.arange(pre, n_train)[ok[pre:n_train]]
    val = np.arange(n_train, u_fit.size)[ok[n_train:]]
    if train.size < 2 or val.size < 2:
        raise ParameterError("the position sensor read at its rails throughout the excitation: check [io] and the sensor")
    training = fit_stats("identification excitation", y_fit[train], prediction[train])
    validation = fit_stats("paper complex wave", y_fit[val], prediction[val])
    rail_pct = 100.0 * float(np.mean(~reads[:n_kp]))  # in the result, which says what it means
    say(1, len(FIT_STEPS), f"identify: {FIT_STEPS[1]}")
    dynamics = fit_dynamics(signal, y, model, rate)
    path = out_path or cfg.model_path
    stage = StageModel(kp=model, dynamics=dynamics, provenance=Provenance(
        method=method,
        levels=idc.levels,
        fit_seconds=fit_seconds,
        training=FitRecord.of(training),
        validation=FitRecord.of(validation),
        fitted_on=FittedOn(
            driver=cfg.driver.name,
            driver_options=dict(cfg.driver.options),
            rate_hz=rate,
            samples=int(u.size),
            lag_samples=lag,
            sensor_rail_pct=rail_pct,
            excitation={"seed": idc.seed, "reversals": idc.reversals, "slew_v_per_s": idc.slew_v_per_s},
        ),
        config=cfg.model_dump(mode="json"),
        config_path=None if cfg.source is None else str(cfg.source),
        stagehil_version=stagehil.__version__,
        created_utc=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    ))
    say(2, len(FIT_STEPS), f"identify: {FIT_STEPS[2]}")
    defaults = evaluate_defaults(cfg, stage)
    stage = stage.with_controllers(tuned_controllers(defaults, source="identify", rate_hz=rate))
    saved = save_stage_model(stage, path)
    from stagehil.workflows.report import bode_figure

    figure = bode_figure(stage.dynamics, Path(saved).with_suffix(".bode.png"))
    say(len(FIT_STEPS), len(FIT_STEPS), "identify: done")
    return {
        "method": method,
        "levels": idc.levels,
        "kernels": model.operator.size,
        "samples": int(u.size),
        "fit_seconds": fit_seconds,
        "sensor_rail_pct": rail_pct,
        "model_path": str(saved),
        "lag_samples": lag,
        "creep_weights_um": model.creep.weights.tolist(),
        "training": _summary(training),
        "validation": _summary(validation),
        "dynamics": dynamics.as_dict(),
        "hysteresis_width_pct": hysteresis_width_pct(model),
        "travel_um": list(model.output_range),
        "bode_figure": str(figure),
        "controllers": defaults,
    }


def hysteresis_width_pct(model) -> float:
    """The widest gap between the KP model's ascending and descending major-loop branches, %
    of its output range (the simulator's ``hysteresis_pct``)."""
    _, up, down = major_loop(model, 201)
    return float(100.0 * np.max(np.abs(up - down)) / max(up.max() - up.min(), 1e-12))


def fit_dynamics(signal: IdentificationSignal, y: np.ndarray, model, rate_hz: float):
    """The stage's linear dynamics from the small-signal part of the measurement
    (``stagehil.numerics.dynamics``). The binary test measures the hysteresis's chord slope at its
    amplitude, which is far below the large-signal one on a stage whose minor loops are
    flat; the DC gain reported is the large-signal one, the slope of the KP model's major
    loop, and the small-signal ones stay under ``operating_points``."""
    from dataclasses import replace

    frf = estimate_response(y[signal.dynamics_from :], signal.dynamics)
    dyn = identify_dynamics(frf, rate_hz)
    return replace(dyn, dc_gain_um_per_v=float(major_loop_line(model)[0]))


def _summary(stats) -> dict[str, Any]:
    d = stats.as_dict()
    return {k: d[k] for k in ("signal", "max_error_pct", "rms_error_pct", "samples")} | {
        "max_error_um": d["max_error"],
        "rms_error_um": d["rms_error"],
        "output_range_um": d["output_range"],
    }
