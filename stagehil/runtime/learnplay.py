"""Learning control in the loop: the correction played a frame ahead, the learner fed per frame.

    command[j] = setpoint[j] + weight[j] * correction[j mod N]   (blended while a new table
                 comes in) -> a cycle against the setpoint (the row's yd_um, e_um)
    a frame played with one table throughout, after the ramp-in and before the end: its error
    to the learner; M of them make an iteration -> the next table, blended in over the
    settle frames from the next frame boundary

The learner itself is ``stagehil.numerics.learning``. :class:`CorrectionTrack` writes the
command a chunk at a time (a few vector operations per chunk, nothing per cycle, nothing
allocated); :class:`FrameCollector` says which frames measure which table. The daemon uses
both, split: the loop process plays the track, the service collects and learns (its
``learning`` module); :func:`play_learning` is the two in one, for `simulate --learn`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from stagehil.control import Signal
from stagehil.numerics.learning import Iteration, Learner
from stagehil.numerics.metrics import tracking_metrics
from stagehil.runtime.cycle import SLOT
from stagehil.runtime.safety import SafetyFault

LEARN_SIGNALS = (
    Signal("learn_um", "um", "the learned correction added to the setpoint this cycle (learning control)"),
    Signal("learn_iter", "1", "the learned table in force: 0 the one learning started from, then one per iteration"),
    Signal("period_rms_um", "um", "RMS of the measured error over the last whole frame (the reference's period, or "
           "the fewest whole periods on the loop's grid) of a learning run, of the frames learning measures (not "
           "the last one, where the correction falls to zero)"),
)
"""The columns a row of a learning run ends with."""

CHUNK = 128  # samples of command written at a time (at most; a frame boundary ends a chunk)


class CorrectionTrack:
    """The correction the loop adds to the setpoint: the table in force (one frame, ``n_frame``
    samples, periodic), blended into a new one over ``blend_n`` samples from a frame boundary,
    times the weight that rises with the ramp-in (the quintic of ``with_ramp_in`` over
    ``n_ramp`` samples) and falls to zero over the last whole frame before ``end_at`` (so the
    setpoint held after the end is the reference's own).

    :meth:`fill` writes the command for a run of samples; it allocates nothing (every
    intermediate has its buffer), so the loop process calls it between cycles.
    """

    def __init__(self, n_frame: int, *, blend_n: int, n_ramp: int, end_at: int, chunk: int = CHUNK):
        self.n = int(n_frame)
        self.blend_n = max(1, int(blend_n))
        self.n_ramp, self.end_at = int(n_ramp), int(end_at)
        self.cur: np.ndarray = np.zeros(self.n)
        self.cur_id = 0
        self.new: np.ndarray | None = None
        self.new_id = 0
        self.blend_from = -1  # the sample a blend began at, -1 when none
        m = int(chunk) + 2
        self._j = np.empty(m)
        self._idx = np.empty(m, dtype=np.int64)
        self._c, self._x, self._y = np.empty(m), np.empty(m), np.empty(m)
        self._base = np.arange(m, dtype=np.float64)

    @property
    def table_id(self) -> int:
        """The table coming in (during a blend) or in force."""
        return self.new_id if self.blend_from >= 0 else self.cur_id

    def use(self, table: np.ndarray, table_id: int) -> None:
        """``table`` in force from now on, no blend (a run's start)."""
        self.cur, self.cur_id, self.new, self.blend_from = table, int(table_id), None, -1

    def begin_blend(self, table: np.ndarray, table_id: int, at_j: int) -> None:
        """Blend from the table in force into ``table`` over ``blend_n`` samples from ``at_j``."""
        self.new, self.new_id, self.blend_from = table, int(table_id), int(at_j)

    def settle(self, j: int) -> bool:
        """At sample ``j``: a blend that has run its course ends (the new table in force).
        True when it did."""
        if self.blend_from >= 0 and j >= self.blend_from + self.blend_n:
            self.cur, self.cur_id, self.new, self.blend_from = self.new, self.new_id, None, -1
            return True
        return False

    def fill(self, j0: int, src: np.ndarray, out: np.ndarray) -> None:
        """``out = src + weight * correction`` for samples ``j0 .. j0 + len(src) - 1``."""
        m = src.size
        j, idx, c, x, y = self._j[:m], self._idx[:m], self._c[:m], self._x[:m], self._y[:m]
        np.add(self._base[:m], j0, out=j)
        np.remainder(j, self.n, out=x)
        idx[:] = x
        np.take(self.cur, idx, out=c)
        if self.blend_from >= 0:  # c += (new - c) * (1 - cos(pi b)) / 2, b rising over the blend
            np.take(self.new, idx, out=y)
            np.subtract(y, c, out=y)
            np.subtract(j, self.blend_from - 1, out=x)
            np.multiply(x, 1.0 / self.blend_n, out=x)
            _raised_cosine(x)
            np.multiply(y, x, out=y)
            np.add(c, y, out=c)
        if j0 < self.n_ramp:  # the ramp-in's quintic
            np.multiply(j, 1.0 / self.n_ramp, out=x)
            np.clip(x, 0.0, 1.0, out=x)
            np.multiply(x, 6.0, out=y)
            np.add(y, -15.0, out=y)
            np.multiply(y, x, out=y)
            np.add(y, 10.0, out=y)
            np.multiply(y, x, out=y)
            np.multiply(y, x, out=y)
            np.multiply(y, x, out=y)
            np.multiply(c, y, out=c)
        if j0 + m > self.end_at - self.n:  # the fall over the last whole frame
            np.subtract(j, self.end_at - self.n - 1, out=x)
            np.multiply(x, 1.0 / self.n, out=x)
            _raised_cosine(x)
            np.subtract(1.0, x, out=x)
            np.multiply(c, x, out=c)
        np.add(src, c, out=out)


def _raised_cosine(x: np.ndarray) -> None:
    """In place: ``x`` clipped to [0, 1], then (1 - cos(pi x)) / 2."""
    np.clip(x, 0.0, 1.0, out=x)
    np.multiply(x, np.pi, out=x)
    np.cos(x, out=x)
    np.subtract(1.0, x, out=x)
    np.multiply(x, 0.5, out=x)


class FrameCollector:
    """Which frames of a learning run measure a table, and their error, from the rows.

    Frame ``f`` holds samples ``f N .. f N + N - 1`` of the run (sample 0 is the run's first
    cycle). A frame counts when it is whole, played with one table throughout (``learn_iter``)
    and fully in force: the first table of a run from its first frame, a later one after the
    ``settle_frames`` of its blend; and after the ramp-in (frames before ``ceil(n_ramp / N)``)
    and before the last whole frame (where the correction falls to zero). ``measure_frames``
    of one table make an iteration. The same rule offline (`simulate --learn`) and in the
    daemon, where the service sees the loop's rows.
    """

    def __init__(self, n_frame: int, *, settle_frames: int, measure_frames: int, n_ramp: int, end_at: int):
        self.n, self.settle, self.m = int(n_frame), int(settle_frames), int(measure_frames)
        self.first_frame = math.ceil(n_ramp / self.n)
        self.last_frame = end_at // self.n - 1  # exclusive: the falling frame does not count
        self.window = np.empty(self.m * self.n)
        self._frame = np.empty(self.n)
        self.reset()

    def reset(self) -> None:
        """A new run: nothing collected."""
        self._f, self._fill, self._table, self._whole = -1, 0, -1, True
        self._run_first_table: int | None = None
        self._seen: dict[int, int] = {}
        self._done = -1  # the table an iteration was taken of (its later frames do not count)
        self._got, self.window_j0 = 0, 0

    def feed(self, j0: int, e_um: np.ndarray, table: np.ndarray) -> list[int]:
        """Rows of samples ``j0 ..`` of the run: their ``e_um`` and ``learn_iter``. Returns the
        first sample of each iteration completed by them (its error is then :attr:`window`;
        the caller takes it before feeding more)."""
        done: list[int] = []
        n = self.n
        i, size = 0, e_um.size
        while i < size:
            j = j0 + i
            f, at = divmod(j, n)
            if f != self._f:  # a new frame begins (rows missed in between: the old one is not whole)
                self._f, self._fill, self._table, self._whole = f, 0, int(table[i]), at == 0
            take = min(n - at, size - i)
            seg_t = table[i : i + take]
            if at != self._fill or (seg_t != self._table).any():
                self._whole = False
            self._frame[at : at + take] = e_um[i : i + take]
            self._fill = at + take
            i += take
            if self._fill == n and self._whole and self._count(f):
                done.append(self.window_j0)
        return done

    def _count(self, f: int) -> bool:
        """A whole frame of one table: True when it completes an iteration."""
        t = self._table
        if self._run_first_table is None:
            self._run_first_table = t
        seen = self._seen[t] = self._seen.get(t, 0) + 1
        settle = 0 if t == self._run_first_table else self.settle
        if t == self._done or seen <= settle or not self.first_frame <= f < self.last_frame:
            return False
        if self._got == 0:
            self.window_j0 = f * self.n
        self.window[self._got * self.n : (self._got + 1) * self.n] = self._frame
        self._got += 1
        if self._got < self.m:
            return False
        self._got, self._done = 0, t
        return True


def controller_prior(controller):
    """Learning's prior from a controller: its nominal closed loop
    (``ControllerBase.tracking_response``), or None where it cannot say."""
    return controller.tracking_response if controller.tracking_response(np.ones(1)) is not None else None


# Harmonics are learned up to this share of the loop rate (and 3 fr): short of the Nyquist
# frequency, where a frame's bins stop meaning anything. A quarter left the repeating error of a
# stage resonating near Nyquist unlearned (the hysteresis's harmonics, raised there by the
# resonance): on the 4 kHz / 0.02 stage the learned 500 Hz sine stopped at 25 nm with a quarter
# and reaches 17 nm with 0.45; the 800 Hz stage's band (3 fr, 2.4 kHz) is the same either way.
MAX_HARMONIC_SHARE = 0.45


class LearningPlan:
    """What learning one reference takes, worked out once for `simulate --learn` and the
    daemon alike: its frame (``frame_of``), the ramp-in and the end it must fit between, the
    band (harmonics up to ``min(0.45 rate, 3 fr)``, ``MAX_HARMONIC_SHARE``), the loop's prior (the controller's nominal
    closed loop, or the identified dynamics at unit DC gain), the table's key, file and what it was learned on, the saved table if it
    is current, and the learners built on all that. Raises ``ParameterError`` naming what
    cannot be learned, before anything runs or is written.

    ``yd_um`` is the whole reference from a sample where a period starts; ``ramp_n`` the
    samples of its ramp-in; ``stage`` the stage model (or None); ``params`` the controller's;
    ``align_samples`` the sensor's delay (``[io] sensor_delay_samples``: its tables are others);
    ``prior`` the controller's nominal closed loop (``ControllerBase.tracking_response``), or
    None for the stage's own response.
    """

    def __init__(self, yd_um: np.ndarray, *, name: str, period_s: float | None, dt_s: float, rate_hz: float,
                 ramp_n: int, stage, controller: str, params: dict, model_path, align_samples: int = 0,
                 use_saved: bool = True, max_frame: int | None = None, prior=None):
        from stagehil.errors import ParameterError
        from stagehil.numerics.learning import LearnSettings, frame_of, reference_key
        from stagehil.runtime.learnfile import load_table, stage_fingerprint, table_path

        if period_s is None:
            raise ParameterError(f"{name!r} does not repeat (it has no period): learning needs a reference that repeats "
                                 "(a built-in sine, triangle, raster or paper-complex, or setpoints with a declared "
                                 "period)")
        self.m, self.n_frame = m, n_frame = frame_of(period_s, dt_s)
        if max_frame is not None and n_frame > max_frame:
            raise ParameterError(f"a frame of {n_frame} samples is over the {max_frame} learning takes here; learn a "
                                 "faster reference")
        self.settings = settings = LearnSettings()
        n = int(yd_um.size)
        self.n_ramp, self.end_at = int(ramp_n), (n // n_frame) * n_frame
        frames = math.ceil(self.n_ramp / n_frame) + settings.frames_per_iteration + 1
        if n < frames * n_frame:
            raise ParameterError(
                f"{name!r} runs for {n * dt_s:g} s; learning needs the reference to run for at least "
                f"{frames * n_frame * dt_s:g} s (it must run for at least the ramp-in, one iteration of "
                f"{settings.measure_frames} measured frames of {m} period(s) and the last frame)")
        dyn = None if stage is None else stage.dynamics
        top = MAX_HARMONIC_SHARE * rate_hz
        self.max_hz = top if dyn is None else min(top, 3.0 * dyn.resonance_hz)
        if prior is None and dyn is not None:
            prior = lambda f_hz: dyn.response(f_hz, dt_s, gain=1.0)  # noqa: E731
        self._prior = prior
        self._frame = np.array(yd_um[:n_frame])
        self._dt_s, self.align_samples = dt_s, int(align_samples)
        key_params = {**params, **({"sensor_delay_samples": self.align_samples} if self.align_samples else {})}
        self.key = reference_key(self._frame, rate_hz=rate_hz, controller=controller, params=key_params)
        self.path = table_path(model_path, self.key)
        self.fingerprint = stage_fingerprint(stage)
        self.saved_table, self.started_from = (load_table(self.path, fingerprint=self.fingerprint) if use_saved
                                               else (None, "none"))
        self.meta = {"key": self.key, "reference": name, "rate_hz": rate_hz, "controller": controller}
        self.first = self.learner()  # the one learning starts with (an error in the settings shows now)

    def learner(self, *, saved: bool = True) -> Learner:
        """A learner on the frame: from the saved table (if current and ``saved``), or fresh."""
        return Learner(self._frame, frame_periods=self.m, dt_s=self._dt_s, max_hz=self.max_hz, settings=self.settings,
                       table=self.saved_table if saved else None, prior=self._prior,
                       align_samples=self.align_samples)

    def collector(self) -> "FrameCollector":
        return FrameCollector(self.n_frame, settle_frames=self.settings.settle_frames,
                              measure_frames=self.settings.measure_frames, n_ramp=self.n_ramp, end_at=self.end_at)

    def describe(self) -> dict:
        """What the results and ``status`` say of the frame and the iteration."""
        s = self.settings
        return {"frame_periods": self.m, "frame_samples": self.n_frame,
                "periods_per_iteration": self.m * s.frames_per_iteration,
                "measured_periods_per_iteration": self.m * s.measure_frames, "max_hz": self.max_hz,
                "aligned_samples": self.align_samples, "key": self.key, "started_from": self.started_from}

    def save(self, learner: Learner) -> str:
        """The learner's best table into the plan's file (atomic); returns the path."""
        from stagehil.runtime.learnfile import save_table

        return str(save_table(self.path, learner.learned_table(), fingerprint=self.fingerprint, meta=self.meta))


@dataclass
class LearningRun:
    """One learning run: the learner at its end, its iterations (with the cycles each
    measured), why it started afresh if it did, the cycles run and the fault that ended it."""

    learner: Learner
    iterations: list[dict] = field(default_factory=list)
    restarted: str | None = None
    cycles: int = 0
    trip: SafetyFault | None = None


def restart_reason(learner: Learner, it: Iteration, *, worse: float = 3.0) -> str | None:
    """Why a learner that started from a saved table must start afresh, or None: its first
    iteration is over ``worse`` times the error the table had reached (the stage changed)."""
    if it.index != 0 or not learner.from_table or not learner.table.best_rms_um > 0:
        return None
    ratio = it.rms_error_um / learner.table.best_rms_um
    if ratio <= worse:
        return None
    return (f"the saved table's first iteration was {it.rms_error_um * 1e3:.1f} nm RMS, {ratio:.1f}x what it had "
            "reached: the stage changed; learning afresh")


def play_learning(cycle, plan: LearningPlan, yd: np.ndarray, rows: np.ndarray, *, n: int,
                  truth_col: int | None) -> LearningRun:
    """Run ``n`` cycles of ``cycle`` on the setpoints ``yd`` (ramped in, padded: ``n + 2``) with
    learning on ``plan``, flat out (`simulate --learn`). ``rows`` is ``(n, len(cycle.fields) + 3)``:
    the cycle's columns then :data:`LEARN_SIGNALS`. ``truth_col``: the rows' ``y_true_um``
    column, for the true error per iteration.

    A learner that started from a saved table and finds the stage changed
    (:func:`restart_reason`) is replaced by a fresh one, and the correction blended back to
    zero.

    A ``SafetyFault`` ends the run: the record says at which cycle (``cycles``, the tripping
    one) and which (``trip``); the caller ramps the output out.
    """
    learner = plan.first
    s = learner.settings
    N = learner.n
    n_fields = len(cycle.fields)
    c_learn, c_iter, c_rms = n_fields, n_fields + 1, n_fields + 2
    track = CorrectionTrack(N, blend_n=s.settle_frames * N, n_ramp=plan.n_ramp, end_at=plan.end_at, chunk=N)
    collector = plan.collector()
    track.use(learner.correction(), 0)
    cmd = np.empty(N + 2)
    run = LearningRun(learner)
    step = cycle.step
    period_rms = 0.0
    pending: np.ndarray | None = None
    for k0 in range(0, n, N):
        k1 = min(k0 + N, n)
        track.settle(k0)
        if pending is not None:
            track.begin_blend(pending, track.cur_id + 1, k0)
            pending = None
        track.fill(k0, yd[k0 : k1 + 2], cmd[: k1 + 2 - k0])
        table = track.table_id
        k = k0
        try:
            for k in range(k0, k1):
                row = rows[k]
                w = cmd[k - k0 : k - k0 + 3]
                step(k, w, row[:n_fields], yd[k])
                row[c_learn] = w[0] - yd[k]
                row[c_iter] = table
                row[c_rms] = period_rms
        except SafetyFault as exc:
            run.cycles, run.trip = k, exc
            return run
        e = rows[k0:k1, SLOT["e_um"]]
        if k1 == k0 + N and k1 <= plan.end_at - N:  # the frames learning measures, as the daemon's loop counts them
            period_rms = float(np.sqrt(np.mean(e * e)))
        for j_start in collector.feed(k0, e, rows[k0:k1, c_iter]):
            it = learner.update(collector.window)
            run.iterations.append(_record(it, rows, j_start, k1, truth_col))
            why = restart_reason(learner, it)
            if why is not None:
                run.restarted = why
                learner = run.learner = plan.learner(saved=False)
            pending = learner.correction()
    run.cycles = n
    return run


def _record(it: Iteration, rows: np.ndarray, k0: int, k1: int, truth_col: int | None) -> dict:
    """An iteration's entry in the result: the error learned (the measured one, or aligned by
    the sensor's delay), and the true one if known."""
    yd = rows[k0:k1, SLOT["yd_um"]]
    span = float(yd.max() - yd.min())
    # the error the learner learned (measured, or aligned by the sensor's delay) as a share of the range
    out = {**it.as_dict(), "k_start": k0, "k_end": k1,
           "rms_error_pct": 100.0 * it.rms_error_um / span if span > 0 else math.nan}
    if truth_col is not None:
        true = tracking_metrics(rows[k0:k1, truth_col] - yd, yd)
        out["true_rms_error_um"] = true["rms_error_um"]
    return out
