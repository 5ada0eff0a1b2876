r"""`inverse-feedforward+pid`: KP inverse feedforward with a PID acting in the linearised coordinates.

The PID output is a correction in micrometres added to the setpoint before inversion,
``u = H^{-1}(r + v)``, so the loop it closes sees the stage with its hysteresis compensated
(about unit gain), and its gains mean the same at any stroke.

The feedforward ``r`` (``feedforward``):

- ``"dynamics"`` (the default): the identified model inverted, all of it. The stage model is
  a Hammerstein chain (hysteresis and creep, then the linear dynamics), so its inverse is the
  linear inverse first, then the KP inverse with the creep
  (``stagehil.numerics.hysteresis.CreepInverse``):

  - linear: :math:`r = \sum_{i=-2}^{2} c_i\, y_d(k+i)`, ``c`` from
    ``stagehil.numerics.plant.preview_inverse`` over the band up to a quarter of the
    resonance: the delay advanced on the preview, the resonance's roll-off lifted, the
    sampling zero's causal part on the two past setpoints;
  - creep: ``H[u] + y_c(u) = r + v``, the creep's lags run beside the output. Without it a
    periodic reference sees the stage weaker as it gets faster (the creep's decades settle
    less within a period: about 3 % between 1 and 100 Hz on the default stage).
  - saturation: a sample the range clips is short of its target; the shortfall goes to the
    next sample (a triangle's apex asks a pulse that the top of the range cuts).

  The PID acts on the measured error :math:`y_d(k) - y(k)`: what the inverse leaves is its job.
  Without identified dynamics it is ``"lead"``.
- ``"lead"``: :math:`r = y_d(k + \text{lead})`, the preview alone compensating the delay, the
  PID on :math:`y_d(k + \text{lead}) - y(k)`.

Measured on the default simulated stage (800 Hz, damping 0.1), 40 um peak to peak at 100 Hz
over 5..45 um, measured RMS (docs/fast-scans.md): sine 707 nm with ``"lead"``, 481 nm with the
linear inverse on three preview taps, 93 nm with the creep inverted too; triangle 1284 nm
(``"lead"``), 250 nm with three taps and the creep, 90 nm with the two past taps. Over 30..70
um, where the apex's pulse meets the top of the range, the triangle is 245 nm without the
saturation's carry and 144 nm with it.

Learning control's prior is this loop's closed loop, :math:`T = G (F + K S) / (1 + G K)`
(``tracking_response``).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import Field

from stagehil.control import PREVIEW_PAST, ControllerBase, ControllerContext, Signal
from stagehil.control._pid import LivePIDGains, PIDCore, PIDGains
from stagehil.numerics.hysteresis import CreepInverse


class InverseFeedforwardPIDParams(PIDGains):
    """Gains in um/um, 1/s, s: the correction is in micrometres of setpoint.
    Defaults: `stagehil tune --controller inverse-feedforward+pid` (docs/tuning/)."""

    # Modest, so that before `stagehil tune` has run they meet the margins on most stages
    # (on the default one: 14 dB, 88 deg; kp 0.05 and ki 700, the old defaults, had 1.9 dB):
    # the default controller must run after `identify` alone. tune designs them.
    kp: float = Field(0.0, ge=0.0, description="proportional gain, um/um")
    ki_per_s: float = Field(200.0, ge=0.0, description="integral gain, 1/s")
    lead_samples: int = Field(1, ge=0, le=2, description="setpoint preview: use yd(k + lead) (feedforward \"lead\")")
    feedforward: Literal["lead", "dynamics"] = Field(
        "dynamics", description="\"dynamics\": the identified loop inverted on the setpoint preview; \"lead\": the "
                                "setpoint yd(k + lead) alone")


class InverseFeedforwardPID(LivePIDGains, ControllerBase):
    name = "inverse-feedforward+pid"
    Params = InverseFeedforwardPIDParams
    signals = (
        Signal("h_um", "um", "the model's output for the voltage applied: H[u](k), with the creep's where it is inverted"),
        Signal("correction_um", "um", "the PID's correction, added to the setpoint before the inversion"),
    )

    def __init__(self, params: InverseFeedforwardPIDParams, ctx: ControllerContext):
        self.model = ctx.require_model(self.name, invertible=True)
        self.core = PIDCore(params, ctx.dt_s)
        self._fir = ctx.preview_inverse(PREVIEW_PAST) if params.feedforward == "dynamics" else None
        self._inv = CreepInverse(self.model, ctx.dt_s) if self._fir is not None else None
        super().__init__(params, ctx)

    def reset(self) -> None:
        super().reset()
        self.model.reset()
        self.core.reset(0.0)
        self._sat = 0
        if self._inv is not None:
            self._inv.reset()  # the creep settled at the first output
        self._yd_m1 = self._yd_m2 = math.nan  # yd(k-1), yd(k-2); NaN until seen
        self._carry = 0.0

    def tracking_response(self, f_hz) -> np.ndarray | None:
        r""":math:`T = G\,(F + K S) / (1 + G K)`: ``G`` the nominal loop (unit DC gain, the KP
        inverse making the stage linear), ``K`` the PID (``PIDCore.response``), ``F`` the
        feedforward (the preview taps, or :math:`z^{lead}`) and ``S`` the setpoint the PID
        compares with (:math:`y_d(k)` with ``"dynamics"``, :math:`y_d(k + lead)` with ``"lead"``)."""
        f = np.asarray(f_hz, dtype=np.float64)
        g = self.ctx.nominal_response(f)
        if g is None:
            return None
        z = np.exp(2j * np.pi * f * self.ctx.dt_s)
        k = self.core.response(f)
        if self._fir is None:
            ff = s = z ** self.params.lead_samples
        else:
            ff, s = sum(c * z ** (i - PREVIEW_PAST) for i, c in enumerate(self._fir)), 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            t = g * (ff + k * s) / (1.0 + g * k)
        return np.where(np.isfinite(k), t, s)  # the integrator's DC: the setpoint, exactly

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        fir = self._fir
        if fir is None:
            setpoint = ff = (yd0, yd1, yd2)[self.params.lead_samples]
        else:
            m1 = yd0 if self._yd_m1 != self._yd_m1 else self._yd_m1  # the first sample: at rest before it
            m2 = m1 if self._yd_m2 != self._yd_m2 else self._yd_m2
            self._yd_m2, self._yd_m1 = m1, yd0
            setpoint = yd0
            ff = fir[0] * m2 + fir[1] * m1 + fir[2] * yd0 + fir[3] * yd1 + fir[4] * yd2  # PREVIEW_PAST = 2
        v = self.core.update(setpoint - y, self._sat) if y == y else self.core.i
        asked = ff + v
        target = asked + self._carry
        inv = self._inv
        u = self._guard((self.model.inverse if inv is None else inv.inverse)(target) if math.isfinite(target) else math.nan)
        self._sat = int(u >= self.ctx.u_max_v) - int(u <= self.ctx.u_min_v)
        h = self.model.step(u)
        if inv is not None:
            h += inv.creep(u)  # the whole model's output: what the loop's margins are measured on
            # what a saturated sample could not give is given in the next one: the inverse's
            # pulse at a sharp turn (a triangle's apex) is spread, not cut. The carry is this
            # sample's own shortfall (what it asked less what it gave), never a running sum: a
            # reference held beyond the range carries a constant, not a growing, amount.
            self._carry = asked - h if self._sat and math.isfinite(asked) else 0.0
            inv.applied(u)
        self.tel[0] = h
        self.tel[1] = v
        return u
