"""Open-loop voltage signals for identification and validation (numeric core, no I/O).

A KP model is only as good as the part of the Preisach plane its training signal visits:
a full-stroke triangle sets one major loop and leaves the interior of the plane unseen. The
identification excitation therefore strings together, at a constant slew rate,

1. two full strokes (wipe the memory, let the fast creep modes settle),
2. first-order reversal curves from both ends (reversals at evenly spaced levels),
3. seeded random reversals with amplitudes from full stroke down to a few percent, which
   nest minor loops at many levels,

at slew rates that vary from segment to segment, and ends at the bottom of the range,
where the paper's complex wave (the held-out validation signal) starts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stagehil.errors import ParameterError
from stagehil.numerics.validate import finite_scalar


def through_points(points, *, slew_per_s, rate_hz: float) -> np.ndarray:
    """Piecewise-linear signal through ``points``, sampled at ``rate_hz``.

    ``slew_per_s`` is one slew rate for every segment, or one per segment.
    """
    pts = np.asarray(points, dtype=np.float64)
    slew = np.broadcast_to(np.asarray(slew_per_s, dtype=np.float64), (max(pts.size - 1, 0),))
    rate = finite_scalar("rate_hz", rate_hz)
    if pts.ndim != 1 or pts.size < 2 or not (slew > 0).all() or rate <= 0:
        raise ParameterError("need at least two points, slew rates > 0 and rate_hz > 0")
    t_knots = np.concatenate(([0.0], np.cumsum(np.abs(np.diff(pts)) / slew)))
    t = np.arange(0.0, t_knots[-1], 1.0 / rate)
    return np.interp(t, t_knots, pts)


@dataclass(frozen=True)
class Excitation:
    """An identification signal and how many of its first samples only precondition."""

    u: np.ndarray
    precondition_samples: int


def identification_excitation(
    u_min: float, u_max: float, *, rate_hz: float, slew_per_s: float = 200.0, reversals: int = 120, seed: int = 1
) -> Excitation:
    """The identification signal: the turning points below, joined at varied slew rates.

    After the two preconditioning strokes at ``slew_per_s`` every segment gets its own slew,
    log-uniform within a factor 3 either side. A rate-independent model cannot tell a
    measurement lag from a wider loop at a single slew rate; at many rates it can, and
    the creep terms see their time constants excited.
    """
    pts = identification_turning_points(u_min, u_max, reversals=reversals, seed=seed)
    rng = np.random.default_rng([seed, 1])
    slews = slew_per_s * np.exp(rng.uniform(-np.log(3.0), np.log(3.0), pts.size - 1))
    slews[:4] = slew_per_s
    u = through_points(pts, slew_per_s=slews, rate_hz=rate_hz)
    precondition = int(round(4.0 * (u_max - u_min) / slew_per_s * rate_hz))
    return Excitation(u=u, precondition_samples=min(precondition, u.size - 2))


def identification_turning_points(
    u_min: float, u_max: float, *, reversals: int = 120, forc_levels: int = 9, seed: int = 1
) -> np.ndarray:
    """The turning points of the identification excitation (see the module docstring)."""
    lo, hi = finite_scalar("u_min", u_min), finite_scalar("u_max", u_max)
    if not lo < hi:
        raise ParameterError(f"need u_min < u_max, got {lo}, {hi}")
    span = hi - lo
    pts = [lo, hi, lo, hi, lo]
    levels = lo + span * np.linspace(0.0, 1.0, forc_levels + 2)[1:-1]
    for c in levels:  # ascending from the bottom, reversing at c
        pts += [c, lo]
    pts.append(hi)
    for c in levels[::-1]:  # descending from the top, reversing at c
        pts += [c, hi]
    rng = np.random.default_rng(seed)
    x, going_up = hi, False
    for _ in range(reversals):
        # Amplitude as a fraction of the room left in this direction: log-uniform from 3 %
        # to 100 %, so small nested minor loops are as common as large ones.
        room = (hi - x) if going_up else (x - lo)
        step = room * float(np.exp(rng.uniform(np.log(0.03), 0.0)))
        x = x + step if going_up else x - step
        pts.append(x)
        going_up = not going_up
    pts.append(lo)
    return np.asarray(pts)


def paper_complex_voltage(t) -> np.ndarray:
    """The paper's complex wave, u = 22.5 sin(10 pi t - pi/2) + 15 sin(2 pi t - pi/2) + 37.5 V.

    Spans 0..75 V with a 1 s period; u(0) = 0.
    """
    t = np.asarray(t, dtype=np.float64)
    return 22.5 * np.sin(10 * np.pi * t - np.pi / 2) + 15.0 * np.sin(2 * np.pi * t - np.pi / 2) + 37.5


def triangle(t, *, low: float, high: float, freq_hz: float) -> np.ndarray:
    """Symmetric triangle starting at ``low`` at t = 0, rising first."""
    t = np.asarray(t, dtype=np.float64)
    phase = np.mod(t * freq_hz, 1.0)
    return low + (high - low) * (1.0 - np.abs(2.0 * phase - 1.0))
