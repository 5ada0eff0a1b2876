"""Learning control in the daemon, the service's half: the learner, fed from the telemetry.

    load_reference {"learn": true}: the learner for the reference's frame (from the table
      saved beside the stage model for this reference, rate and controller, if current);
      table 0 posted to the loop (``trajectory.LearnTables``)
    each drained block of a run's rows -> ``runtime.learnplay.FrameCollector`` -> an iteration's error
      -> ``Learner.update`` -> the next table posted; the loop blends it in at its next frame
    a run's rows all drained -> the best table saved

The loop process only plays the tables (``trajectory.Playback``); everything that takes
longer than a cycle (a DFT of a few frames, the file) happens here, between requests: an
update of a 100-sample frame costs about a millisecond.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from stagehil.errors import StagehilError
from stagehil.numerics.reference import ramp_in_blend
from stagehil.control import ControllerContext, create_controller
from stagehil.runtime.learnplay import LearningPlan, controller_prior, restart_reason
from stagehil.runtime.stagefile import load_stage_model_if_any
from stagehil.wire.errors import ProtocolError

from stagehil.daemon.trajectory import LEARN_MAX_FRAME, RAMP_IN_S, LearnTables

ERRORS_KEPT = 200  # iterations' errors status keeps


class LearningSession:
    """Learning control on one loaded reference (module docstring). Built before the loop is
    told of the load, so a reference that cannot be learned is refused with nothing changed;
    :meth:`post_first` then hands the loop its first table."""

    def __init__(self, *, yd_um: np.ndarray, period_s: float | None, cfg, controller: dict, tables: LearnTables,
                 name: str):
        n = int(yd_um.size)
        dt_s = cfg.period_s
        ramp_n = ramp_in_blend(1.0, dt_s=dt_s, ramp_s=min(RAMP_IN_S, 0.5 * n * dt_s), n_max=n).size  # Playback.start's
        try:
            stage = load_stage_model_if_any(cfg.model_path)  # a defective file is a ModelFileError: nothing to go by
            name_c, params = controller.get("name", ""), controller.get("params", {})
            # the loop's controller, built here too for its nominal closed loop (learning's prior)
            twin = create_controller(name_c, params, ControllerContext.from_config(cfg, stage))
            self.plan = LearningPlan(yd_um, name=name, period_s=period_s, dt_s=dt_s, rate_hz=cfg.loop.rate_hz,
                                     ramp_n=ramp_n, stage=stage, controller=name_c, params=params,
                                     model_path=Path(cfg.model_path), align_samples=cfg.io.sensor_delay_samples,
                                     max_frame=LEARN_MAX_FRAME, prior=controller_prior(twin))
        except StagehilError as exc:
            raise ProtocolError("bad_value", f"args.learn: {exc}") from None
        self.learner = self.plan.first
        self.settings = self.plan.settings
        self.m, self.n_frame = self.plan.m, self.plan.n_frame
        self.collector = self.plan.collector()
        self.tables = tables
        self.k_start: int | None = None
        self.table_id = -1
        self.errors_um: list[float] = []
        self.restarted: str | None = None
        self.saved: str | None = None

    def post_first(self) -> None:
        """The table learning starts from (zero, or the saved one) as the loop's next."""
        self.table_id += 1
        self.tables.post(self.learner.correction(), self.table_id)

    # -- the runs --------------------------------------------------------------------------

    def run_started(self, k_start: int) -> None:
        self.k_start = int(k_start)
        self.collector.reset()

    def feed(self, k0: int, rows: np.ndarray, fields) -> None:
        """A drained block of rows (cycles ``k0 ..``, columns ``fields``) of whatever runs."""
        if self.k_start is None or "learn_iter" not in fields:
            return
        skip = max(0, self.k_start - k0)
        if skip >= rows.shape[0]:
            return
        cols = list(fields)
        e = rows[skip:, cols.index("e_um")]
        table = rows[skip:, cols.index("learn_iter")]
        for _ in self.collector.feed(k0 + skip - self.k_start, e, table):
            it = self.learner.update(self.collector.window)
            self.errors_um = (self.errors_um + [it.rms_error_um])[-ERRORS_KEPT:]
            why = restart_reason(self.learner, it)
            if why is not None:
                self.restarted = why
                self.learner = self.plan.learner(saved=False)
            self.table_id += 1
            self.tables.post(self.learner.correction(), self.table_id)

    def run_ended(self) -> None:
        """The run's rows are all in: the best table saved (atomic; a failure is in ``saved``)."""
        self.k_start = None
        if not self.learner.iterations:
            return
        try:
            self.saved = self.plan.save(self.learner)
        except OSError as exc:
            self.saved = f"not saved: {exc}"

    def status(self) -> dict:
        """``status.learning``."""
        t = self.learner.learned_table()
        its = self.learner.iterations

        def finite(x):
            return None if x is None or not math.isfinite(x) else float(x)

        plan = self.plan
        return {"key": plan.key, "frame_periods": plan.m, "frame_samples": plan.n_frame,
                "periods_per_iteration": plan.m * plan.settings.frames_per_iteration, "iteration": len(its),
                "table": max(self.table_id, 0), "started_from": plan.started_from, "restarted": self.restarted,
                "rms_error_um": finite(its[-1].rms_error_um) if its else None,
                "best_rms_error_um": finite(t.best_rms_um), "unlearned_rms_error_um": finite(t.unlearned_rms_um),
                "errors_um": list(self.errors_um), "saved": self.saved}
