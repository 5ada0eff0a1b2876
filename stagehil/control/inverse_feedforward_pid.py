"""`inverse-feedforward+pid`: KP inverse feedforward with a PID acting in the linearised coordinates.

The PID output is a correction in micrometres added to the setpoint before inversion,
``u = H^{-1}(yd(k + lead) + v)``, so the loop it closes sees the stage with its hysteresis
compensated (about unit gain), and its gains mean the same at any stroke.
"""

from __future__ import annotations

import math

from pydantic import Field

from stagehil.control import ControllerBase, ControllerContext, Signal
from stagehil.control._pid import PIDCore, PIDGains


class InverseFeedforwardPIDParams(PIDGains):
    """Gains in um/um, 1/s, s: the correction is in micrometres of setpoint.
    Defaults: `stagehil tune --controller inverse-feedforward+pid` (docs/tuning/)."""

    kp: float = Field(0.05, ge=0.0, description="proportional gain, um/um")
    ki_per_s: float = Field(700.0, ge=0.0, description="integral gain, 1/s")
    lead_samples: int = Field(1, ge=0, le=2, description="setpoint preview: use yd(k + lead)")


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
        super().__init__(params, ctx)

    def reset(self) -> None:
        super().reset()
        self.model.reset()
        self.core.reset(0.0)
        self._sat = 0

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        setpoint = (yd0, yd1, yd2)[self.params.lead_samples]
        v = self.core.update(setpoint - y, self._sat) if y == y else self.core.i
        target = setpoint + v
        u = self._guard(self.model.inverse(target) if math.isfinite(target) else math.nan)
        self._sat = int(u >= self.ctx.u_max_v) - int(u <= self.ctx.u_min_v)
        self.tel[0] = self.model.step(u)
        self.tel[1] = v
        return u
