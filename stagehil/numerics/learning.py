r"""Learning control for periodic references (numeric core: no I/O, no clock).

When a reference repeats, so does most of its tracking error, and what one period got wrong
the next can correct before it happens. The loop is left as it is; a learned correction
``c`` is added to the setpoint it is given (reference preshaping, as PI's DDL tables and Li
and Bechhoefer's model-free iterative inversion do):

.. math::  r(k) = y_d(k) + c(k), \qquad c \text{ periodic with the reference}

Frames
    The learner works on frames of :math:`N = m P / dt` samples, the fewest whole periods
    ``m`` that make a whole number of loop periods (:func:`frame_of`: a 30 Hz reference at
    10 kHz has m = 3, N = 1000). The reference's harmonic ``h`` (frequency :math:`h/P`) is bin
    :math:`hm` of a frame's DFT. Harmonics are learned from 0 (the mean) up to ``max_hz``.

The step (L1)
    Once the KP inverse has cancelled the hysteresis, the closed loop from the setpoint ``r``
    to the measured position ``y`` is near enough linear, and at harmonic ``h`` of a run
    locked to the period

    .. math::  Y(h) = G(h)\,R(h) + D(h)

    with ``D`` whatever else repeats (the rest of the hysteresis, the creep over a frame). The
    error :math:`E = Y - Y_d` is driven to zero by Newton's step on ``R = Y_d + C``:

    .. math::  C_{j+1}(h) = C_j(h) - \gamma(h)\, E_j(h) / \hat G(h)                 \qquad (L1)

    which scales the error by :math:`1 - \gamma G/\hat G` per iteration: it converges while
    the estimate's phase is within 90 degrees of the truth and :math:`\gamma |G/\hat G| < 2`.

The closed loop, estimated from data (L2-L4)
    - First iteration: :math:`\hat G(h) = Y_0(h) / R_0(h)` where the setpoint has content
      above the noise (L2);
    - elsewhere ``prior`` (L3): the controller's nominal closed loop on the identified
      stage, :math:`T = G (F + K S) / (1 + G K)` (``ControllerBase.tracking_response``: ``F``
      its feedforward, ``K`` its feedback), or the identified stage's own response at unit DC
      gain where the controller cannot say (where feedback has little gain left, the loop is
      the feedforward through the stage). The controller's matters where its feedforward
      inverts the stage: there ``T`` is about 1 up to the inverse's band and nothing like the
      stage beyond it (the stage's response as prior let the error of the default controller
      creep up again from 16 to 24 nm on a 100 Hz sine; with its ``T`` it stays at 10 nm). Without
      one, a delay at unit gain with the phase per hertz of the nearest estimated harmonic
      below, :math:`\hat G(h) = e^{j\,\angle\hat G(h_c)\, h / h_c}` (a loop is a delay at
      the frequencies it follows). A harmonic learned on a prior steps at half of ``gain``;
    - every later iteration: the secant :math:`\hat G(h) = \Delta Y(h) / \Delta R(h)` between
      two iterations where the change is well above the noise (L4; Li and Bechhoefer's
      model-free iteration), so the estimate follows the stage. Not for the mean, which
      drifts between iterations (creep) whatever the change.

Noise (L5)
    An iteration measures ``measure_frames`` = M frames. Their DFT over the M N samples puts
    what repeats each period at the bins :math:`hmM`, and what does not also between them.
    The noise :math:`\sigma(h)` at a harmonic is the median power of the bins around it that
    are not harmonics (divided by ln 2: the mean of an exponential distribution). The step
    (L1) at a harmonic is shrunk by :math:`\max(0, 1 - (z\,\sigma / |E|)^2)`, ``z`` the
    ``dead_zone``: nothing is learned where the error is noise, all of it where it stands
    well above. What does not repeat is not learned, and the error is averaged over M frames.

Bounds and safeguards (L6)
    - Each harmonic's correction is at most ``cap_rel`` times the reference's own amplitude
      there plus ``cap_abs`` of its range; all together at most ``cap_total`` of the range.
    - A harmonic whose error grew after its own update (by more than three sigma) is put back
      and its gain halved; one whose error fell after it regains a quarter, up to ``gain``.
    - An iteration is judged by its repeating error within the band,
      :math:`\sqrt{\sum_h w_h |E(h)|^2}` (:math:`w_0 = 1`, else 1/2: the RMS of what
      repeats), which the noise hardly moves. One over ``grow_tol`` times the last kept
      iteration's, plus three times the noise's share of it, is undone: the best table back,
      the gains of the harmonics that step changed halved; learning goes on from the best
      table's next measurement (so a slow drift, creep, is followed, not frozen out).
    - The loop itself is not touched: learning changes only the setpoint, by a bounded
      amount, and a new table is blended in over the settle frames, never stepped.

The sensor's delay (L7)
    A loop that drives the measured error to zero puts the stage where the setpoint will be
    ``d`` samples on, ``d`` the sensor's own delay: on a 40 um sine at 100 Hz and one sample
    at 10 kHz that is 0.89 um RMS of true error under a few nm measured. Where ``d`` is known
    (``[io] sensor_delay_samples``), the learner learns :math:`y(k) - y_d(k - d)` instead,
    which is zero when the stage is where it was commanded; its iterations' errors are then
    that error.

Amplitudes are complex, in um: :math:`a\cos(\omega t + \phi)` is :math:`a e^{j\phi}`; the
mean is the amplitude of harmonic 0.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from stagehil.errors import ParameterError
from stagehil.numerics.validate import finite_array, finite_scalar

MAX_FRAME_PERIODS = 64
"""At most this many periods in a frame (:func:`frame_of`)."""

_NOISE_BLOCK = 16  # noise bins per median block (L5)
_LN2 = math.log(2.0)


@dataclass(frozen=True)
class LearnSettings:
    r"""How a :class:`Learner` learns (the module docstring names each rule).

    gain : float
        :math:`\\gamma` of (L1), 0 < gain <= 1.
    measure_frames : int
        M, frames measured per iteration (>= 2: the noise is estimated between them).
    settle_frames : int
        Frames over which a new table is blended in before it is measured (>= 1).
    dead_zone : float
        A harmonic is learned only where its error is above this many times the noise, and
        its step is shrunk by :math:`1 - (\mathrm{dead\_zone}\,\sigma / |E|)^2` (L5).
    grow_tol : float
        An iteration whose repeating error is over this many times the last one's (plus three
        times the noise's scatter) is undone (L6).
    cap_rel, cap_abs, cap_total : float
        The bounds on the correction (fractions of the reference's amplitude at the harmonic,
        of its range, and of its range for the sum of all).
    """

    gain: float = 0.7
    measure_frames: int = 2
    settle_frames: int = 1
    dead_zone: float = 1.5
    grow_tol: float = 1.1
    cap_rel: float = 4.0
    cap_abs: float = 0.02
    cap_total: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.gain <= 1:
            raise ParameterError(f"the learning gain must be in (0, 1], got {self.gain!r}")
        if self.measure_frames < 2 or self.settle_frames < 1:
            raise ParameterError("learning needs measure_frames >= 2 and settle_frames >= 1, got "
                                 f"{self.measure_frames} and {self.settle_frames}")
        if self.dead_zone < 0 or self.grow_tol < 1 or min(self.cap_rel, self.cap_abs, self.cap_total) < 0:
            raise ParameterError("dead_zone >= 0, grow_tol >= 1 and the caps >= 0 are needed")

    @property
    def frames_per_iteration(self) -> int:
        return self.settle_frames + self.measure_frames


def frame_of(period_s: float, dt_s: float, *, max_periods: int = MAX_FRAME_PERIODS) -> tuple[int, int]:
    """``(m, N)``: the fewest whole periods ``m`` of ``period_s`` that are a whole number ``N``
    of loop periods ``dt_s`` (within 1e-6 of a sample), and that number.

    Raises ``ParameterError`` when no frame of at most ``max_periods`` periods is whole, or
    the period is shorter than four loop periods (nothing to learn between them)."""
    period = finite_scalar("period_s", period_s)
    dt = finite_scalar("dt_s", dt_s)
    samples = period / dt
    if not samples >= 4:
        raise ParameterError(f"a period of {period:g} s is under four loop periods ({4 * dt:g} s): nothing to learn")
    for m in range(1, max_periods + 1):
        n = round(m * samples)
        if abs(m * samples - n) <= 1e-6:  # a frame that slipped by more would drift over a long run
            return m, int(n)
    raise ParameterError(
        f"the period {period:g} s is not a whole number of loop periods ({dt:g} s) within {max_periods} periods, "
        "so no frame repeats on the loop's grid; choose a frequency that divides the loop rate more evenly")


def reference_key(yd_frame_um: np.ndarray, *, rate_hz: float, controller: str, params: dict) -> str:
    """What a learned table is for: a hash of one frame of the reference (its float64 samples),
    the loop rate and the controller with its parameters (the closed loop the table learned)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(yd_frame_um, dtype="<f8").tobytes())
    h.update(repr((float(rate_hz), controller, sorted((k, repr(v)) for k, v in params.items()))).encode())
    return h.hexdigest()[:20]


def amplitudes(x: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """The complex amplitudes (module docstring) of ``x`` at DFT ``bins`` of its length."""
    n = x.size
    spec = np.fft.rfft(x)[bins]
    return spec * np.where(bins == 0, 1.0 / n, 2.0 / n)


def synthesize(coeffs: np.ndarray, bins: np.ndarray, n: int) -> np.ndarray:
    """The ``n`` samples whose amplitudes at ``bins`` are ``coeffs`` (and 0 elsewhere): the
    inverse of :func:`amplitudes`."""
    spec = np.zeros(n // 2 + 1, dtype=complex)
    spec[bins] = coeffs * np.where(bins == 0, n, n / 2.0)
    return np.fft.irfft(spec, n=n)


@dataclass
class LearnedTable:
    """What a :class:`Learner` knows, to start a later run from: the correction ``C`` and the
    loop estimate ``G`` per harmonic, which estimates came from data, the gains, and the errors
    it reached (``best_rms_um``) and started from (``unlearned_rms_um``, NaN if it started
    from a table)."""

    frame_samples: int
    frame_periods: int
    correction: np.ndarray  # (H + 1,) complex, um
    loop: np.ndarray  # (H + 1,) complex
    measured: np.ndarray  # (H + 1,) bool
    gain: np.ndarray  # (H + 1,)
    best_rms_um: float
    unlearned_rms_um: float
    iterations: int

    def to_dict(self) -> dict:
        def pair(z):
            return {"re": z.real.tolist(), "im": z.imag.tolist()}

        return {"frame_samples": self.frame_samples, "frame_periods": self.frame_periods,
                "correction_um": pair(self.correction), "loop": pair(self.loop),
                "measured": self.measured.astype(int).tolist(), "gain": self.gain.tolist(),
                "best_rms_um": self.best_rms_um, "unlearned_rms_um": self.unlearned_rms_um,
                "iterations": self.iterations}

    @classmethod
    def from_dict(cls, doc: dict) -> "LearnedTable":
        def unpair(d):
            return finite_array("re", d["re"]) + 1j * finite_array("im", d["im"])

        c, g = unpair(doc["correction_um"]), unpair(doc["loop"])
        measured = np.asarray(doc["measured"], dtype=bool)
        gain = finite_array("gain", doc["gain"])
        if not (c.size == g.size == measured.size == gain.size >= 1):
            raise ParameterError("a learned table's harmonics disagree in number")
        return cls(int(doc["frame_samples"]), int(doc["frame_periods"]), c, g, measured, gain,
                   float(doc["best_rms_um"]), float(doc["unlearned_rms_um"]), int(doc["iterations"]))


@dataclass(frozen=True)
class Iteration:
    """One iteration's outcome: its index (0 = the table it started with), the RMS of the
    measured error over its measured frames, how many harmonics the step after it learned,
    whether it was undone (its error over ``grow_tol`` times the best), and the RMS of the
    error's repeating part within the band (L6: what learning acts on; the RMS less the
    noise, which repeats not)."""

    index: int
    rms_error_um: float
    learned: int
    undone: bool
    repeating_rms_um: float = math.nan

    def as_dict(self) -> dict:
        return {"iteration": self.index, "rms_error_um": self.rms_error_um, "learned": self.learned,
                "undone": self.undone, "repeating_rms_um": self.repeating_rms_um}


@dataclass
class Learner:
    """Learns the correction for one periodic reference (module docstring).

    Parameters
    ----------
    yd_frame_um : numpy.ndarray
        One frame (``frame_of``'s N samples, m periods) of the reference, from a sample where
        a period starts.
    frame_periods : int
        m.
    dt_s : float
        The loop period.
    max_hz : float
        The highest harmonic learned (Hz); also below the frame's Nyquist frequency.
    settings : LearnSettings
    table : LearnedTable, optional
        A table learned before on the same reference (``reference_key``): learning goes on
        from it.
    prior : callable, optional
        ``prior(f_hz) -> complex array``: the loop's response expected at the harmonics
        before any is measured (L3): the controller's nominal closed loop, or the identified
        dynamics at unit DC gain.
    align_samples : int
        The sensor's own delay ``d`` (loop periods), where it is known: the error learned is
        :math:`y(k) - y_d(k - d)` (the stage where it was commanded, seen ``d`` samples late),
        the measured error plus the frame's :math:`y_d(k) - y_d(k - d)`, a periodic signal
        known in advance (L7). 0: the measured error.
    """

    yd_frame_um: np.ndarray
    frame_periods: int
    dt_s: float
    max_hz: float
    settings: LearnSettings = field(default_factory=LearnSettings)
    table: LearnedTable | None = None
    prior: Callable[[np.ndarray], np.ndarray] | None = None
    align_samples: int = 0

    def __post_init__(self) -> None:
        yd = finite_array("yd_frame_um", self.yd_frame_um)
        n, m = yd.size, int(self.frame_periods)
        if m < 1 or n < 4 * m:
            raise ParameterError(f"a frame of {n} samples cannot hold {m} periods of at least four samples")
        f0 = 1.0 / (n / m * self.dt_s)
        h_max = min(int(math.floor(finite_scalar("max_hz", self.max_hz) / f0 + 1e-9)), (n // 2 - 1) // m)
        if h_max < 1:
            raise ParameterError(f"max_hz {self.max_hz:g} Hz is below the reference's fundamental {f0:g} Hz")
        self.n, self.m, self.f0_hz = n, m, f0
        self.harmonics = np.arange(h_max + 1)
        self._bins = self.harmonics * m
        self.yd_h = amplitudes(yd, self._bins)
        self.range_um = float(yd.max() - yd.min())
        if not 0 <= int(self.align_samples) < n:
            raise ParameterError(f"align_samples must be 0 .. {n - 1} (under a frame), got {self.align_samples!r}")
        self._align = yd - np.roll(yd, int(self.align_samples))  # (L7): yd(k) - yd(k - d) over the frame
        s = self.settings
        self._cap = s.cap_rel * np.abs(self.yd_h) + s.cap_abs * max(self.range_um, 1e-9)
        t = self.table
        if t is not None and (t.frame_samples != n or t.frame_periods != m or t.correction.size != h_max + 1):
            t = None  # another frame or band: nothing of it applies
        if t is None:
            self.C = np.zeros(h_max + 1, dtype=complex)
            self.G: np.ndarray | None = None
            self.measured = np.zeros(h_max + 1, dtype=bool)
            self.gain = np.full(h_max + 1, s.gain)
            self.unlearned_rms_um = math.nan
            self.from_table = False
        else:
            self.C, self.G = t.correction.copy(), t.loop.copy()
            self.measured, self.gain = t.measured.copy(), t.gain.copy()
            self.unlearned_rms_um = t.unlearned_rms_um
            self.from_table = True
        self.iterations: list[Iteration] = []
        self._best: tuple[float, np.ndarray, float] | None = None  # repeating error, table, RMS
        self._last: float | None = None  # the repeating error of the last iteration kept
        self._prev: tuple[np.ndarray, ...] | None = None  # R, Y, E and C of the last iteration
        self._updated = np.zeros(h_max + 1, dtype=bool)

    @property
    def harmonics_hz(self) -> np.ndarray:
        """The frequencies of the harmonics learned (Hz), 0 first."""
        return self.harmonics * self.f0_hz

    # -- what the loop plays ---------------------------------------------------------------

    def correction(self) -> np.ndarray:
        """The correction over one frame (N samples, um) for the table now in force."""
        return synthesize(self.C, self._bins, self.n)

    # -- learning --------------------------------------------------------------------------

    def noise(self, e_um: np.ndarray) -> np.ndarray:
        """(L5) The noise amplitude (um, RMS of a complex amplitude) at each harmonic, from the
        bins of the M-frame DFT of ``e_um`` that are not harmonics, in blocks around it."""
        big_m = e_um.size // self.n
        spec = np.fft.rfft(e_um)
        power = np.abs(spec) ** 2
        bins = np.arange(power.size)
        noise_bins = bins[(bins % (self.m * big_m) != 0)]
        noise_bins = noise_bins[noise_bins < power.size - 1]  # not the Nyquist bin
        nb = noise_bins.size // _NOISE_BLOCK
        if nb == 0:
            level = np.full(self.harmonics.size, np.median(power[noise_bins]) if noise_bins.size else 0.0)
        else:
            blocks = power[noise_bins[: nb * _NOISE_BLOCK]].reshape(nb, _NOISE_BLOCK)
            centres = noise_bins[: nb * _NOISE_BLOCK].reshape(nb, _NOISE_BLOCK).mean(axis=1)
            level = np.interp(self._bins * big_m, centres, np.median(blocks, axis=1))
        scale = np.where(self._bins == 0, 1.0 / e_um.size, 2.0 / e_um.size)
        return np.sqrt(level / _LN2) * scale

    def update(self, e_um: np.ndarray) -> Iteration:
        """One iteration: ``e_um``, the measured error y - yd over M whole frames played with the
        table now in force (aligned to the frame), updates the table (L1-L5, the safeguards).
        Returns the iteration's outcome; :meth:`correction` is then the next table's."""
        e = finite_array("e_um", e_um)
        s = self.settings
        big_m = e.size // self.n
        if big_m < 2 or e.size != big_m * self.n:
            raise ParameterError(f"an iteration needs at least two whole frames of {self.n} samples, got {e.size}")
        if self.align_samples:
            e = e + np.tile(self._align, big_m)
        E = amplitudes(e, self._bins * big_m)
        sigma = self.noise(e)
        R = self.yd_h + self.C
        Y = self.yd_h + E
        rms = float(np.sqrt(np.mean(e * e)))
        index = len(self.iterations)
        if index == 0 and not self.from_table:
            self.unlearned_rms_um = rms
        self._estimate_loop(R, Y, sigma)

        # (L6) What repeats, within the band: the error learning can act on, and the noise's
        # share of it (what an iteration's figure scatters by).
        w = np.where(self.harmonics == 0, 1.0, 0.5)
        repeating = float(np.sqrt(np.sum(w * np.abs(E) ** 2)))
        scatter = float(np.sqrt(np.sum(w * sigma**2)))
        undone = False
        if self._last is not None and repeating > s.grow_tol * self._last + 3.0 * scatter:
            # the step made it worse: the best table back, the gains of what it changed halved
            self.C = self._best[1].copy()
            self.gain[self._updated] *= 0.5
            self._updated[:] = False
            self._last = None  # the best table's next measurement is the one to go on from
            undone = True
            learned = 0
        else:
            self._last = repeating
            if self._best is None or repeating < self._best[0]:
                self._best = (repeating, self.C.copy(), rms)
            if self._prev is not None:  # a harmonic its own update made worse: put back, gain halved
                e_prev, c_prev = self._prev[2], self._prev[3]
                grew = self._updated & (np.abs(E) > np.abs(e_prev) + 3.0 * sigma)
                self.C[grew] = c_prev[grew]
                self.gain[grew] *= 0.5
                # and one its update helped earns back some of a gain once halved
                helped = self._updated & (np.abs(E) < np.abs(e_prev))
                self.gain[helped] = np.minimum(s.gain, self.gain[helped] * 1.25)
            else:
                grew = np.zeros_like(self._updated)
            # (L5) shrunk by the error's signal-to-noise: nothing under dead_zone sigma, all of
            # it well above
            with np.errstate(divide="ignore"):
                shrink = np.clip(1.0 - (s.dead_zone * sigma / np.abs(E)) ** 2, 0.0, 1.0)
            learn = (shrink > 0) & ~grew & (self.gain > 1e-3)
            gain = np.where(self.measured, self.gain, 0.5 * self.gain) * shrink
            step = np.zeros_like(self.C)
            step[learn] = gain[learn] * E[learn] / self.G[learn]
            self.C = self._bounded(self.C - step)
            self._updated = learn
            learned = int(learn.sum())
        self._prev = (R, Y, E, R - self.yd_h)
        it = Iteration(index, rms, learned, undone, repeating)
        self.iterations.append(it)
        return it

    def _estimate_loop(self, R: np.ndarray, Y: np.ndarray, sigma: np.ndarray) -> None:
        """(L2-L4) The closed loop's estimate from this iteration's setpoint and position."""
        if self.G is None:  # (L2) where the setpoint has content; (L3) a delay elsewhere
            content = np.abs(R) > np.maximum(10.0 * sigma, 1e-4 * np.abs(R).max())
            if self.prior is not None:
                G = np.array(self.prior(self.harmonics_hz), dtype=complex)
                if G.shape != R.shape or not np.isfinite(G).all() or np.any(G == 0):
                    raise ParameterError("the loop's prior must give a finite, non-zero response at every harmonic")
            else:
                G = np.ones_like(R)
                phase_per_h = 0.0
                for h in range(1, G.size):
                    if content[h]:
                        phase_per_h = np.angle(Y[h] / R[h]) / h
                    G[h] = np.exp(1j * phase_per_h * h)
            G[content] = Y[content] / R[content]
            self.G, self.measured = G, content
            return
        if self._prev is None:
            return
        dR, dY = R - self._prev[0], Y - self._prev[1]
        ok = (np.abs(dY) > 3.0 * math.sqrt(2.0) * sigma) & (np.abs(dR) > 1e-12)
        with np.errstate(divide="ignore", invalid="ignore"):
            secant = np.where(ok, dY / np.where(ok, dR, 1.0), 0.0)
        ok &= (np.abs(secant) > 0.02) & (np.abs(secant) < 50.0)
        ok[0] = False  # the mean: a drift (creep) between iterations is no response to the change
        self.G[ok] = secant[ok]  # (L4)
        self.measured |= ok

    def _bounded(self, C: np.ndarray) -> np.ndarray:
        """The correction within its caps: each harmonic's, then the sum of all but the mean."""
        mag = np.abs(C)
        over = mag > self._cap
        C = C.copy()
        C[over] *= self._cap[over] / mag[over]
        total = np.abs(C[1:]).sum()
        limit = self.settings.cap_total * self.range_um
        if total > limit > 0:
            C[1:] *= limit / total
        return C

    def learned_table(self) -> LearnedTable:
        """The best table so far with the loop estimate, to start a later run from."""
        best = self.C if self._best is None else self._best[1]
        loop = np.ones_like(self.C) if self.G is None else self.G
        best_rms = math.nan if self._best is None else self._best[2]
        return LearnedTable(self.n, self.m, best.copy(), loop.copy(), self.measured.copy(), self.gain.copy(),
                            best_rms, self.unlearned_rms_um, len(self.iterations))


def blend_weights(n: int) -> np.ndarray:
    """Raised cosine from 0 to 1 over ``n`` samples: how a new table is blended in."""
    x = (np.arange(n) + 1.0) / n
    return 0.5 - 0.5 * np.cos(np.pi * x)
