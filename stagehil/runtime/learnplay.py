"""Learning control in the loop: the correction played a frame ahead, the learner fed per frame.

    frame f: command[f N .. f N + N + 1] = setpoint + weight * correction (blended while a new
             table comes in) -> N cycles, each against the setpoint (row's yd_um, e_um)
          -> a frame played with one table throughout, after the ramp-in and before the end:
             its error to the learner; M of them make an iteration -> the next table, blended
             in over the settle frames

The learner itself is ``stagehil.numerics.learning``. Writing the command a frame at a time
costs one vector operation per frame, nothing per cycle. The correction's weight rises with
the ramp-in (the same quintic) and falls to zero over the trajectory's last whole frame, so
the setpoint held after the end is the reference's own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stagehil.control import Signal
from stagehil.numerics.learning import Iteration, Learner, blend_weights
from stagehil.numerics.metrics import tracking_metrics
from stagehil.runtime.cycle import SLOT
from stagehil.runtime.safety import SafetyFault

LEARN_SIGNALS = (
    Signal("learn_um", "um", "the learned correction added to the setpoint this cycle (learning control)"),
    Signal("learn_iter", "1", "the learned table in force: 0 the one learning started from, then one per iteration"),
)
"""The columns a row of a learning run ends with."""


def correction_weight(n: int, *, n_ramp: int, end_frame_at: int, n_frame: int) -> np.ndarray:
    """Weight of the correction at samples ``0..n-1``: the ramp-in's quintic up to ``n_ramp``,
    1, then a raised cosine down to 0 over the frame before ``end_frame_at`` and 0 after."""
    w = np.ones(n)
    if n_ramp > 0:
        x = np.arange(n_ramp) / n_ramp
        w[:n_ramp] = x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
    a = max(0, end_frame_at - n_frame)
    if a < n:
        fall = 1.0 - blend_weights(max(1, min(n_frame, n - a)))
        w[a : a + fall.size] *= fall
        w[a + fall.size :] = 0.0
    return w


@dataclass
class LearningRun:
    """One learning run: the learner at its end, its iterations (with the cycles each
    measured), why it started afresh if it did, the cycles run and the fault that ended it."""

    learner: Learner
    iterations: list[dict] = field(default_factory=list)
    restarted: str | None = None
    cycles: int = 0
    trip: SafetyFault | None = None


def play_learning(cycle, learner: Learner, yd: np.ndarray, rows: np.ndarray, *, n: int, n_ramp: int, ref_n: int,
                  truth_col: int | None, restart_if_worse: float = 3.0,
                  fresh_learner=None) -> LearningRun:
    """Run ``n`` cycles of ``cycle`` on the setpoints ``yd`` (ramped in, padded: ``n + 2``) with
    learning. ``rows`` is ``(n, len(cycle.fields) + 2)``: the cycle's columns then
    :data:`LEARN_SIGNALS`. ``ref_n`` is the reference's length (frames past it are not
    learned). ``truth_col``: the rows' ``y_true_um`` column, for the true error per iteration.

    A learner that started from a saved table whose first iteration is over
    ``restart_if_worse`` times the error the table had reached has met a changed stage:
    ``fresh_learner()`` replaces it, and the correction is blended back to zero.

    A ``SafetyFault`` ends the run: the record says at which cycle (``cycles``, the tripping
    one) and which (``trip``); the caller ramps the output out.
    """
    s = learner.settings
    N = learner.n
    n_fields = len(cycle.fields)
    c_learn, c_iter = n_fields, n_fields + 1
    end_frame_at = (ref_n // N) * N
    weight = correction_weight(n + 2, n_ramp=n_ramp, end_frame_at=end_frame_at, n_frame=N)
    first_frame = math.ceil(n_ramp / N)
    last_frame = end_frame_at // N - 1  # the falling frame is not learned
    cmd = np.array(yd[: n + 2], dtype=np.float64)
    blend = blend_weights(s.settle_frames * N)
    c_cur = learner.correction()
    c_old = c_new = c_cur
    blend_frame = -1  # frames into the current blend, -1 when none
    table = 0
    e_buf = np.empty(s.measure_frames * N)
    got, frame_k0 = 0, 0
    run = LearningRun(learner)
    step = cycle.step
    n_frames = math.ceil(n / N)
    for f in range(n_frames):
        k0, k1 = f * N, min(f * N + N, n)
        idx = np.arange(k0, k1 + 2) % N
        if blend_frame >= 0:
            b = blend[blend_frame * N : blend_frame * N + (k1 + 2 - k0)]
            if b.size < k1 + 2 - k0:
                b = np.concatenate((b, np.ones(k1 + 2 - k0 - b.size)))
            c = c_old[idx] + (c_new[idx] - c_old[idx]) * b
        else:
            c = c_cur[idx]
        np.add(yd[k0 : k1 + 2], weight[k0 : k1 + 2] * c, out=cmd[k0 : k1 + 2])
        k = k0
        try:
            for k in range(k0, k1):
                row = rows[k]
                step(k, cmd[k : k + 3], row[:n_fields], yd[k])
                row[c_learn] = cmd[k] - yd[k]
                row[c_iter] = table
        except SafetyFault as exc:
            run.cycles, run.trip = k, exc
            return run
        if k1 < k0 + N:
            break
        if blend_frame >= 0:
            blend_frame += 1
            if blend_frame == s.settle_frames:
                c_cur, blend_frame = c_new, -1
            continue
        if not first_frame <= f < last_frame:
            continue
        if got == 0:
            frame_k0 = k0
        e_buf[got * N : (got + 1) * N] = rows[k0:k1, SLOT["e_um"]]
        got += 1
        if got < s.measure_frames:
            continue
        got = 0
        it = learner.update(e_buf)
        run.iterations.append(_record(it, rows, frame_k0, k1, truth_col))
        if (it.index == 0 and learner.from_table and fresh_learner is not None
                and it.rms_error_um > restart_if_worse * learner.table.best_rms_um):
            run.restarted = (f"the saved table's first iteration was {it.rms_error_um * 1e3:.1f} nm RMS, "
                             f"{it.rms_error_um / learner.table.best_rms_um:.1f}x what it had reached: the stage "
                             "changed; learning afresh")
            learner = run.learner = fresh_learner()
        c_old, c_new, blend_frame = c_cur, learner.correction(), 0
        table += 1
    run.cycles = n
    return run


def _record(it: Iteration, rows: np.ndarray, k0: int, k1: int, truth_col: int | None) -> dict:
    """An iteration's entry in the result: the measured error, and the true one if known."""
    yd = rows[k0:k1, SLOT["yd_um"]]
    out = {**it.as_dict(), "k_start": k0, "k_end": k1,
           "rms_error_pct": tracking_metrics(rows[k0:k1, SLOT["e_um"]], yd)["rms_error_pct"]}
    if truth_col is not None:
        true = tracking_metrics(rows[k0:k1, truth_col] - yd, yd)
        out["true_rms_error_um"] = true["rms_error_um"]
    return out
