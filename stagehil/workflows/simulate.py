"""`stagehil simulate`: the closed loop against the configured simulated stage, flat out.

The same ``Cycle`` as the daemon's, driven without a clock: the simulated driver advances
its physics one period per read, so a run takes as long as the CPU needs.

A safety fault (the position range, an oscillation, a following error, the sensor at its
rails) ends the run as it would end the daemon's tracking: the output goes to the safe value
(ramped over ``[safety] fault_ramp_s`` with the controller out of the loop where the fault
asks for it), the telemetry stops with those cycles, and the error metrics are those of the
samples before the tripping cycle (from ``settle_s`` on). The result says so in ``fault``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from stagehil.config import Config
from stagehil.errors import ConfigError, ParameterError
from stagehil.numerics.metrics import measurement_floor_um, tracking_metrics
from stagehil.numerics.reach import check_reach
from stagehil.numerics.reference import parse_reference
from stagehil.runtime.cycle import Cycle
from stagehil.runtime.rig import FROM_CONFIG, Rig
from stagehil.runtime.safety import FAULT_CAUSES, SafetyFault
from stagehil.wire.telemetry import Rows

if TYPE_CHECKING:
    from stagehil.runtime.rig import StageGiven


def run_simulation(
    cfg: Config,
    *,
    controller: str,
    reference: str,
    duration_s: float,
    settle_s: float = 0.0,
    params: dict[str, Any] | None = None,
    stage: "StageGiven" = FROM_CONFIG,
    record: Path | None = None,
    overwrite: bool = True,
    base_dir: Path | None = None,
    on_fault: Literal["raise", "report"] = "raise",
    learn: bool = False,
    learn_saved: bool = True,
) -> tuple[dict[str, Any], np.ndarray, tuple[str, ...]]:
    """Run one closed-loop case; returns (the `simulate --json` result, telemetry rows, fields).

    ``params`` default to ``[controller.params]`` when ``controller`` is the configured one;
    ``stage`` is the stage model (default: the config's file, if any; ``Rig.build``).
    ``record``: a recording of the run is written there (``overwrite=False``: unless the file
    exists, ``RecordingExistsError``). Everything is validated before the driver is opened
    or a file is written.

    A safety fault stops the run with the output safe. ``on_fault="raise"`` (the default, so
    that a caller comparing results can never take a faulted run for a good one) then raises
    the ``SafetyFault``, with ``.result`` the result it would have reported. ``"report"``
    returns the result with ``fault`` = ``{"cause", "message", "t_s", "k"}`` (null when the
    run completed) and the metrics of the samples before the tripping cycle (null when there
    were none after ``settle_s``); the rows end with the tripping cycle (NaN but ``t``, ``k``
    and ``fault_code``) and the ramp to the safe value.

    ``learn``: learning control on the reference's period (``stagehil.runtime.learnplay``):
    the result's ``learning`` gives every iteration's error, measured and true, and the rows
    end with ``learn_um`` and ``learn_iter``. It starts from the table saved beside the stage
    model for this reference, rate and controller (unless ``learn_saved`` is False or the
    table is stale) and saves the best table it reached there.
    """
    if on_fault not in ("raise", "report"):
        raise ParameterError(f"on_fault must be 'raise' or 'report', got {on_fault!r}")
    dt = cfg.period_s
    if not (0 < duration_s < 1e6 and 0 <= settle_s < duration_s):
        raise ParameterError(
            f"need 0 < duration < 1e6 s and 0 <= settle < duration, got duration {duration_s}, settle {settle_s}"
        )
    if int(round(duration_s / dt)) - int(round(settle_s / dt)) < 1:
        raise ParameterError(
            f"duration {duration_s} s with settle {settle_s} s leaves no sample to measure at {cfg.loop.rate_hz:g} Hz"
        )
    if record is not None:
        from stagehil.workflows.record import refuse_existing

        refuse_existing(record, overwrite=overwrite)
    ref = parse_reference(reference, dt_s=dt, duration_s=duration_s, base_dir=base_dir)
    rig = Rig.build(cfg, controller, params, stage=stage)
    caps, ctl, cycle = rig.caps, rig.controller, rig.cycle
    if not caps.simulated:
        raise ConfigError(f"simulate needs a simulated driver; [driver] name = {cfg.driver.name!r} is real hardware")
    reach = rig.reach_limits()
    if reach is not None:  # what the stage cannot follow is refused before it runs, as the daemon refuses it
        check_reach(ref.yd_um, reach, name=f"reference {reference!r}", period_s=ref.period_s)

    n = int(round(duration_s / dt))
    learning = _LearningSetup(cfg, rig, ref, learn_saved) if learn else None
    fields = cycle.fields if learning is None else cycle.fields + learning.fields
    with rig:
        yd = rig.ramp_in(ref, n)
        rows = np.zeros((n, len(fields)))
        step = cycle.step
        k = 0
        trip: SafetyFault | None = None
        t0 = time.perf_counter()
        if learning is not None:
            run = learning.play(cycle, yd, rows, n=n, truth_col=fields.index("y_true_um") if "y_true_um" in fields else None)
            k, trip = run.cycles, run.trip
        else:
            try:
                for k in range(n):
                    step(k, yd[k : k + 3], rows[k])
            except SafetyFault as exc:
                trip = exc
        wall = time.perf_counter() - t0
        if trip is not None:
            rows = after_fault(cycle, rows, k, trip, u_safe=cfg.safety.u_min_v)

    first = int(round(settle_s / dt))
    end = n if trip is None else k  # the metrics: samples before the tripping cycle
    tracked = Rows(fields, rows[first:end])
    e, ydm = tracked["e_um"], tracked["yd_um"]
    lsb = (caps.ai_range_v[1] - caps.ai_range_v[0]) / 2**caps.ai_bits
    if e.size:
        metrics = tracking_metrics(e, ydm)
    else:
        metrics = dict.fromkeys(("mean_abs_error_um", "rms_error_um", "max_abs_error_um", "reference_range_um",
                                 "rms_error_pct"), None)
    # The true error beside the measured one: where the stage was against where it was sent
    # (the measured error also holds the sensor's noise and delay).
    true = tracking_metrics(tracked["y_true_um"] - ydm, ydm) if e.size and "y_true_um" in tracked.fields else {}
    metrics |= {f"true_{key}": true.get(key) for key in ("rms_error_um", "max_abs_error_um", "rms_error_pct")}
    result = {
        "controller": controller,
        "reference": reference,
        "rate_hz": cfg.loop.rate_hz,
        "duration_s": duration_s,
        "settle_s": settle_s,
        "samples": int(e.size),
        **metrics,
        "floor_rms_um": measurement_floor_um(noise_v_rms=caps.ai_noise_v_rms, lsb_v=lsb, um_per_v=cfg.io.sensor_um_per_v),
        "realtime_factor": duration_s / wall,
        "params": ctl.params.model_dump(),
        "final": ctl.telemetry(),
        "fault": None if trip is None else {"cause": trip.cause, "message": str(trip), "t_s": k * dt, "k": k},
    }
    if learning is not None:
        result["learning"] = learning.finish(run, save=trip is None)
    if record is not None:
        from stagehil.workflows.record import Recorder

        with Recorder(record, fields, overwrite=overwrite, meta={"kind": "simulate", **{k: v for k, v in result.items()}}) as rec:
            rec.append(rows)
    if trip is not None and on_fault == "raise":
        trip.result = result
        raise trip
    return result, rows, fields


def after_fault(cycle: Cycle, rows: np.ndarray, k: int, trip: SafetyFault, *, u_safe: float) -> np.ndarray:
    """The rows up to the tripping cycle ``k`` (NaN there but ``t``, ``k``, ``fault_code``), then
    the ramp to ``u_safe`` the fault asks for (``ramp_from_v``), controller out: hold cycles."""
    cycle.fault_code = float(FAULT_CAUSES[trip.cause])
    cycle.failed_row(k, rows[k])
    if trip.ramp_from_v is None:
        return rows[: k + 1]
    n_ramp = max(1, cycle.safety.fault_ramp_n)
    ramp = np.zeros((n_ramp, rows.shape[1]))
    u0 = trip.ramp_from_v
    done = 0
    try:
        for j in range(1, n_ramp + 1):
            cycle.hold(k + j, u0 + (u_safe - u0) * j / n_ramp, ramp[j - 1])
            done = j
    except SafetyFault:  # e.g. the position left its range meanwhile: the driver is already safe
        pass
    return np.concatenate((rows[: k + 1], ramp[:done]))


class _LearningSetup:
    """Learning control for one simulated run (``stagehil.runtime.learnplay.LearningPlan``) and
    the table saved at the end."""

    def __init__(self, cfg: Config, rig: Rig, ref, learn_saved: bool):
        from stagehil.numerics.reference import ramp_in_blend
        from stagehil.runtime.learnplay import LEARN_SIGNALS, LearningPlan, controller_prior

        ctl = rig.controller
        ramp_n = ramp_in_blend(1.0, dt_s=cfg.period_s, ramp_s=0.2, n_max=ref.n).size  # Rig.ramp_in's blend
        try:
            self.plan = LearningPlan(ref.yd_um, name=ref.name, period_s=ref.period_s, dt_s=cfg.period_s,
                                     rate_hz=cfg.loop.rate_hz, ramp_n=ramp_n, stage=rig.stage, controller=ctl.name,
                                     params=ctl.params.model_dump(), model_path=cfg.model_path,
                                     align_samples=cfg.io.sensor_delay_samples, use_saved=learn_saved,
                                     prior=controller_prior(ctl))
        except ParameterError as exc:
            raise ParameterError(f"--learn: {exc}") from None
        self.fields = tuple(s.name for s in LEARN_SIGNALS)

    def play(self, cycle: Cycle, yd: np.ndarray, rows: np.ndarray, *, n: int, truth_col: int | None):
        from stagehil.runtime.learnplay import play_learning

        return play_learning(cycle, self.plan, yd, rows, n=n, truth_col=truth_col)

    def finish(self, run, *, save: bool) -> dict[str, Any]:
        """The result's ``learning``; the best table saved (not after a fault)."""
        table = run.learner.learned_table()
        saved = self.plan.save(run.learner) if save and run.iterations else None
        its = run.iterations
        return {**self.plan.describe(), "restarted": run.restarted,
                "iterations": its, "unlearned_rms_error_um": table.unlearned_rms_um,
                "best_rms_error_um": table.best_rms_um, "last_rms_error_um": its[-1]["rms_error_um"] if its else None,
                "last_true_rms_error_um": its[-1].get("true_rms_error_um") if its else None, "table": saved}
