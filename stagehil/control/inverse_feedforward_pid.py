r"""`inverse-feedforward+pid`: KP inverse feedforward with a PID acting in the linearised coordinates.

The PID output is a correction in micrometres added to the setpoint before inversion,
``u = H^{-1}(r + v)``, so the loop it closes sees the stage with its hysteresis compensated
(about unit gain), and its gains mean the same at any stroke.

The feedforward ``r`` (``feedforward``):

- ``"lead"`` (the default): :math:`r = y_d(k + \text{lead})`, the preview alone compensating
  the delay, the PID on :math:`y_d(k + \text{lead}) - y(k)`.
- ``"dynamics"``: the identified loop
  inverted on the setpoint preview, :math:`r = \sum_i c_i\, y_d(k+i)`, ``c`` from
  ``stagehil.numerics.plant.preview_inverse`` over the band up to a quarter of the resonance.
  The stage model is a Hammerstein chain (hysteresis, then the linear dynamics), so its
  inverse is the linear inverse first and the KP inverse after it. The PID acts on the
  measured error :math:`y_d(k) - y(k)`: with the dynamics inverted, what is left is its job.
  Without identified dynamics it is ``"lead"``. Measured on the default simulated stage (800
  Hz, 40 um sine at 100 Hz): 478 nm RMS against 707 nm with ``"lead"``; what is left is the
  creep's fast modes, which the model does not have (the stage is about 3 % weaker at 100 Hz
  than the KP model's static gain). Learning control reaches a lower floor on ``"lead"``
  (about 10 nm against 20 nm, docs/fast-scans.md), so that stays the default.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field

from stagehil.control import ControllerBase, ControllerContext, Signal
from stagehil.control._pid import PIDCore, PIDGains


class InverseFeedforwardPIDParams(PIDGains):
    """Gains in um/um, 1/s, s: the correction is in micrometres of setpoint.
    Defaults: `stagehil tune --controller inverse-feedforward+pid` (docs/tuning/)."""

    kp: float = Field(0.05, ge=0.0, description="proportional gain, um/um")
    ki_per_s: float = Field(700.0, ge=0.0, description="integral gain, 1/s")
    lead_samples: int = Field(1, ge=0, le=2, description="setpoint preview: use yd(k + lead) (feedforward \"lead\")")
    feedforward: Literal["lead", "dynamics"] = Field(
        "lead", description="\"dynamics\": the identified loop inverted on the setpoint preview; \"lead\": the "
                                "setpoint yd(k + lead) alone")


class InverseFeedforwardPID(ControllerBase):
    name = "inverse-feedforward+pid"
    Params = InverseFeedforwardPIDParams
    signals = (
        Signal("h_um", "um", "the KP model's output H[u](k) for the voltage applied"),
        Signal("correction_um", "um", "the PID's correction, added to the setpoint before the inversion"),
    )

    def __init__(self, params: InverseFeedforwardPIDParams, ctx: ControllerContext):
        self.model = ctx.require_model(self.name, invertible=True)
        self.core = PIDCore(params, ctx.dt_s)
        self._fir = ctx.preview_inverse() if params.feedforward == "dynamics" else None
        super().__init__(params, ctx)

    def reset(self) -> None:
        super().reset()
        self.model.reset()
        self.core.reset(0.0)
        self._sat = 0

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        fir = self._fir
        if fir is None:
            setpoint = ff = (yd0, yd1, yd2)[self.params.lead_samples]
        else:
            setpoint, ff = yd0, fir[0] * yd0 + fir[1] * yd1 + fir[2] * yd2
        v = self.core.update(setpoint - y, self._sat) if y == y else self.core.i
        target = ff + v
        u = self._guard(self.model.inverse(target) if math.isfinite(target) else math.nan)
        self._sat = int(u >= self.ctx.u_max_v) - int(u <= self.ctx.u_min_v)
        self.tel[0] = self.model.step(u)
        self.tel[1] = v
        return u
