r"""What a stage can follow: a reference checked against the identified model before it runs.

A reference the stage cannot follow is refused where it is loaded (`stagehil simulate`, the
daemon's ``load_reference``), with the reason and what it would take, instead of being run
into a fault or a rail-to-rail oscillation. "Cannot follow" is judged from the identified
stage model, on what the reference asks of the stage:

- **bandwidth**: its content above the stage's first resonance :math:`f_r`. Above
  :math:`f_r` the stage's gain falls as :math:`(f_r/f)^2` and its phase is past -180 deg: no
  feedback loop tracks there, and an inverse of the model amplifies the model's errors there.
  The reference is refused when the RMS of that content is over ``MAX_SHARE_ABOVE_RESONANCE``
  of its range (a 1 kHz sine on an 800 Hz stage: all of it; a triangle at :math:`f_r/10`: its
  harmonics from the eleventh on, 0.35 % of the range: followed).
- **range**: the drive it needs. The KP output (um) that makes the stage move as asked is
  :math:`H(f) = Y_d(f) / G_n(f)` harmonic by harmonic (:math:`G_n` the identified dynamics at
  unit DC gain, without the delay, which a loaded reference's preview absorbs) where the loop
  follows, and the setpoint itself where it does not:
  :math:`H = Y_d\,(1 - W + W / G_n)` with :math:`W(f)` the taper of :func:`follow_taper`
  (1 up to :math:`f_r/2`, 0 from :math:`f_r`). Near the resonance less drive is needed, well
  below it about the setpoint itself. Refused when :math:`h(t)` is outside the band the
  amplifier's range reaches through the KP model (``h_range_um``: its output at
  ``[safety] u_min_v`` and ``u_max_v``) for longer than ``MAX_OUTSIDE_RESONANCE_PERIODS``
  periods of :math:`f_r` in all: a step's transient that asks a little more for a moment
  saturates and is followed a little later; a wave that asks too much every period is not.
- **controller**: its rate against the running controller's. `stagehil tune` finds how
  fast each controller follows this stage (``follows_hz``, on the identified model; the
  adaptive laws' estimators go unstable on fast references that their linear margins do not
  see). A reference's rate is the frequency below which ``RATE_SHARE`` of its content lies
  (in its fastest part); above the controller's ``follows_hz`` it is refused for that
  controller, naming the rate and the claim.
- **slew**: the voltage rate of what the loop follows, :math:`|\dot h_W| / \bar k` with
  :math:`h_W` the inverse of :math:`W Y_d` and :math:`\bar k` the KP model's mean slope (um/V)
  over that range, against ``[safety] slew_v_per_s`` (a step's own jump is not followed, and
  not counted).

These are estimates from the model (stated as such in the reasons): the check refuses what
clearly cannot be followed, it does not promise that everything it admits is followed to the
sensor floor. The spectrum is taken in segments of ``SEGMENT`` samples, each with the line
through its end points taken out first (so the segment's wrap-around adds no step).

Numeric core: plain numpy, no I/O. The daemon's loop process computes :class:`ReachLimits`
from its stage model and hands the service the plain dict (``as_dict``), which checks each
loaded trajectory with it: three FFTs of the trajectory, 0.3 s for 10^6 samples (100 s at
10 kHz) on a loaded two-core machine, during which the service answers nothing else.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from stagehil.errors import ParameterError
from stagehil.numerics.dynamics import Mode, model_response

MAX_SHARE_ABOVE_RESONANCE = 0.01  # RMS content above f_r, as a share of the reference's range
RATE_SHARE = 0.95  # a reference's rate: the frequency below which this share of its content (power) lies
RATE_TOLERANCE = 1.02  # a sine exactly at a controller's claim leaks a little above it: still admitted
MAX_OUTSIDE_RESONANCE_PERIODS = 2.0  # drive beyond the reach for longer than this many 1/f_r in all: refused
SEGMENT = 1 << 16  # samples per spectrum (6.6 s at 10 kHz)


class ReferenceUnreachable(ParameterError):
    """The stage cannot follow the reference (``reach`` is why: ``"bandwidth"``, ``"controller"``,
    ``"range"`` or ``"slew"``); the message names the limiting harmonic or rate and what it would take."""

    def __init__(self, message: str, *, reach: str):
        super().__init__(message)
        self.reach = reach


@dataclass(frozen=True)
class ReachLimits:
    """What the identified stage, within the safety limits, can follow (module docstring).

    ``modes`` are the identified dynamics' modes as ``(resonance_hz, damping_ratio, weight)``;
    ``h_range_um`` the KP model's output at ``u_range_v``; ``gain_um_per_v`` its mean slope
    over that range.
    """

    dt_s: float
    modes: tuple[tuple[float, float, float], ...]
    h_range_um: tuple[float, float]
    u_range_v: tuple[float, float]
    gain_um_per_v: float
    slew_v_per_s: float
    controller: str = ""  # the controller the loop runs, and how fast `stagehil tune` found it following
    follows_hz: float | None = None

    @property
    def resonance_hz(self) -> float:
        return self.modes[0][0]

    @classmethod
    def of(cls, stage, *, dt_s: float, u_min_v: float, u_max_v: float, slew_v_per_s: float,
           controller: str = "") -> "ReachLimits":
        """From a ``StageModel`` (its KP model and dynamics, and what tune found ``controller``
        following) and the loop's safety limits."""
        kp, dyn = stage.kp, stage.dynamics
        u_lo, u_hi = max(u_min_v, kp.operator.u_min), min(u_max_v, kp.operator.u_max)
        rising = kp.copy()
        rising.reset()
        h = rising.run(np.linspace(u_lo, u_hi, 65))  # the rising branch from the bottom
        h_lo, h_hi = float(h[0]), float(h[-1])
        entry = stage.tuned(controller) if controller else None
        return cls(dt_s=float(dt_s), modes=tuple((m.resonance_hz, m.damping_ratio, m.weight) for m in dyn.modes),
                   h_range_um=(h_lo, h_hi), u_range_v=(float(u_lo), float(u_hi)),
                   gain_um_per_v=(h_hi - h_lo) / (u_hi - u_lo), slew_v_per_s=float(slew_v_per_s),
                   controller=controller, follows_hz=None if entry is None else entry.follows_hz)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> "ReachLimits":
        return cls(dt_s=float(doc["dt_s"]), modes=tuple(tuple(map(float, m)) for m in doc["modes"]),
                   h_range_um=tuple(map(float, doc["h_range_um"])), u_range_v=tuple(map(float, doc["u_range_v"])),
                   gain_um_per_v=float(doc["gain_um_per_v"]), slew_v_per_s=float(doc["slew_v_per_s"]),
                   controller=str(doc.get("controller", "")),
                   follows_hz=None if doc.get("follows_hz") is None else float(doc["follows_hz"]))


@dataclass(frozen=True)
class Demand:
    """What a reference asks of the stage (:func:`demand`)."""

    share_above_resonance: float  # RMS content above f_r / the reference's range
    strongest_above_hz: float | None  # the largest component above f_r, and its amplitude
    strongest_above_um: float
    h_min_um: float  # the KP output needed, over the whole reference
    h_max_um: float
    outside_s: float  # how long, in all, it is outside what the amplifier's range reaches
    slew_v_per_s: float  # the largest voltage rate needed (estimated through the mean slope)
    slew_at_s: float
    rate_hz: float = 0.0  # its fastest part: below this lies 95 % of its content (RATE_SHARE)


def follow_taper(f_hz: np.ndarray, resonance_hz: float) -> np.ndarray:
    """The share of each harmonic the loop follows: 1 up to ``f_r / 2``, a raised cosine down
    to 0 at ``f_r`` (smooth, so that cutting the spectrum there rings no Gibbs overshoot into
    the estimated drive: a step stays a step)."""
    x = np.clip((np.asarray(f_hz) - 0.5 * resonance_hz) / (0.5 * resonance_hz), 0.0, 1.0)
    return np.cos(0.5 * np.pi * x) ** 2


def _filters(n: int, limits: ReachLimits) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For a segment of ``n`` samples: its bins' frequencies, which of them lie above ``f_r``,
    the filter of the drive (the setpoint, corrected for the dynamics where the loop follows:
    :math:`1 - W + W/G_n`) and that of what the loop follows (:math:`W/G_n`)."""
    f = np.fft.rfftfreq(n, limits.dt_s)
    w = follow_taper(f, limits.resonance_hz)
    inv = np.zeros(f.size, dtype=complex)
    inside = w > 0
    modes = [Mode(*m) for m in limits.modes]
    inv[inside] = w[inside] / model_response(f[inside], limits.dt_s, modes, 0, 1.0)  # unit DC gain, no delay
    return f, f > limits.resonance_hz, 1.0 - w + inv, inv


def demand(yd_um: np.ndarray, limits: ReachLimits) -> Demand:
    """What ``yd_um`` (on the grid of ``limits.dt_s``) asks of the stage: its content above
    the resonance, the KP output it needs (:math:`H = Y_d / G_n` per harmonic) and that
    output's rate in volts per second."""
    yd = np.asarray(yd_um, dtype=np.float64)
    dt, fr = limits.dt_s, limits.resonance_hz
    span = float(yd.max() - yd.min()) if yd.size else 0.0
    above_sq = 0.0
    strongest_hz, strongest_um = None, 0.0
    h_min, h_max = math.inf, -math.inf
    slew, slew_at = 0.0, 0.0
    outside = 0
    h_lo, h_hi = limits.h_range_um
    filters: dict[int, tuple] = {}  # by segment length: every segment but the last has the same
    rates: list[tuple[float, float]] = []  # (content, rate) of each segment
    for start in range(0, max(yd.size, 1), SEGMENT):
        seg = yd[start : start + SEGMENT]
        n = seg.size
        if n < 4:  # too short to hold a harmonic: the setpoint itself is the drive
            h_min, h_max = min(h_min, float(seg.min())), max(h_max, float(seg.max()))
            outside += int(np.count_nonzero((seg < h_lo) | (seg > h_hi)))
            continue
        if n not in filters:
            filters[n] = _filters(n, limits)
        f, above, drive, inv = filters[n]
        line = np.linspace(seg[0], seg[-1], n)
        spec = np.fft.rfft(seg - line)
        amp = 2.0 * np.abs(spec) / n  # one-sided amplitude per bin
        # the segment's rate: where RATE_SHARE of its content (variance) lies below; the line
        # taken out is content too, at the segment's lowest frequency (a ramp is slow motion)
        cum = np.cumsum(amp[1:] ** 2 / 2.0)
        cum += (seg[-1] - seg[0]) ** 2 / 12.0
        if cum[-1] > 0:
            j = int(np.searchsorted(cum, RATE_SHARE * cum[-1]))
            # in its lowest bin: slower than the segment can tell (a short chunk of a slow wave), 0
            rates.append((float(cum[-1]) * n, float(f[1 + j]) if j > 0 else 0.0))
        above_sq += float(np.sum(amp[above] ** 2) / 2.0) * n  # sum of squares, weighted by length
        if np.any(above):
            j = int(np.argmax(np.where(above, amp, 0.0)))
            if amp[j] > strongest_um:
                strongest_hz, strongest_um = float(f[j]), float(amp[j])
        h = np.fft.irfft(spec * drive, n) + line
        h_min, h_max = min(h_min, float(h.min())), max(h_max, float(h.max()))
        outside += int(np.count_nonzero((h < h_lo) | (h > h_hi)))
        followed = np.fft.irfft(spec * inv, n) + line  # what the loop makes the stage do, and its rate
        rate = np.abs(np.diff(followed)) / dt / limits.gain_um_per_v
        if rate.size and rate.max() > slew:
            slew, slew_at = float(rate.max()), (start + int(np.argmax(rate))) * dt
    share = math.sqrt(above_sq / max(yd.size, 1)) / span if span > 0 else 0.0
    # the fastest of the segments that carry a tenth of the most any does (a hold's ripple is not a rate)
    top = max((c for c, _ in rates), default=0.0)
    rate = max((r for c, r in rates if c >= 0.1 * top), default=0.0)
    return Demand(share, strongest_hz, strongest_um, h_min, h_max, outside * dt, slew, slew_at, rate)


def check_reach(yd_um: np.ndarray, limits: ReachLimits, *, name: str = "the reference",
                period_s: float | None = None) -> Demand:
    """Raise :class:`ReferenceUnreachable` when the stage cannot follow ``yd_um`` (module
    docstring), else return what it asks (:class:`Demand`). ``period_s``, when known, lets the
    reason say at what rate the same shape would pass."""
    d = demand(yd_um, limits)
    fr = limits.resonance_hz
    if d.share_above_resonance > MAX_SHARE_ABOVE_RESONANCE:
        slower = "" if period_s is None or d.strongest_above_hz is None else (
            f"; the same shape at {1.0 / period_s * fr / d.strongest_above_hz:.3g} Hz or less would pass this test")
        raise ReferenceUnreachable(
            f"{name} cannot be followed: {100 * d.share_above_resonance:.1f} % of its range (RMS) is above the "
            f"stage's first resonance, {fr:.0f} Hz (the most, {d.strongest_above_um:.3g} um at "
            f"{d.strongest_above_hz:.0f} Hz), where the stage answers less than it is asked and past -180 deg; "
            f"at most {100 * MAX_SHARE_ABOVE_RESONANCE:g} % may be: give it a lower rate or rounded turnarounds "
            f"(raster){slower}", reach="bandwidth")
    if limits.follows_hz is not None and d.rate_hz > RATE_TOLERANCE * limits.follows_hz:
        slower = "" if period_s is None else (
            f" (the same shape at {1.0 / period_s * limits.follows_hz / d.rate_hz:.3g} Hz or less would pass this test)")
        raise ReferenceUnreachable(
            f"{name} is faster than controller {limits.controller!r} follows on this stage: "
            f"{100 * RATE_SHARE:g} % of its content lies below {d.rate_hz:.4g} Hz, and `stagehil tune` found "
            f"{limits.controller!r} following up to {limits.follows_hz:.4g} Hz (a sine and a triangle over half the "
            f"range, on the identified model; faster it faulted or lost the reference); give it a lower rate"
            f"{slower}, or run a controller that follows faster (`stagehil tune` says how fast each one does)",
            reach="controller")
    h_lo, h_hi = limits.h_range_um
    u_lo, u_hi = limits.u_range_v
    if d.outside_s > MAX_OUTSIDE_RESONANCE_PERIODS / fr:
        raise ReferenceUnreachable(
            f"{name} cannot be followed: moving the stage as it asks needs the drive to reach "
            f"{d.h_min_um:.2f}..{d.h_max_um:.2f} um of KP output, outside the reach for {1e3 * d.outside_s:.3g} ms in "
            f"all (estimated from the identified model: its harmonics through the dynamics), and "
            f"{u_lo:g}..{u_hi:g} V ([safety] u_min_v, u_max_v) reach "
            f"{h_lo:.2f}..{h_hi:.2f} um; give it a smaller amplitude or keep it inside the range, or a lower rate",
            reach="range")
    if d.slew_v_per_s > limits.slew_v_per_s:
        raise ReferenceUnreachable(
            f"{name} cannot be followed: it needs the voltage to change by about {d.slew_v_per_s:.3g} V/s "
            f"(at t = {d.slew_at_s:.4f} s; estimated from the identified model), over the "
            f"{limits.slew_v_per_s:.3g} V/s of [safety] slew_v_per_s; make it "
            f"{d.slew_v_per_s / limits.slew_v_per_s:.2g}x slower there, or raise the limit if the amplifier "
            "can slew that fast", reach="slew")
    return d
