"""`inverse-feedforward`: open-loop KP inverse, u(k) = H^{-1}(yd(k + lead)) for the current memory."""

from __future__ import annotations

import math

from pydantic import Field

from stagehil.control import ControllerBase, ControllerContext, Params, Signal


class InverseFeedforwardParams(Params):
    lead_samples: int = Field(2, ge=0, le=2, description="setpoint preview compensating the loop delay")


class InverseFeedforward(ControllerBase):
    name = "inverse-feedforward"
    Params = InverseFeedforwardParams
    signals = (Signal("h_um", "um", "the KP model's output H[u](k) for the voltage applied"),)

    def __init__(self, params: InverseFeedforwardParams, ctx: ControllerContext):
        self.model = ctx.require_model(self.name, invertible=True)
        super().__init__(params, ctx)

    def reset(self) -> None:
        super().reset()
        self.model.reset()

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        target = (yd0, yd1, yd2)[self.params.lead_samples]
        u = self._guard(self.model.inverse(target) if math.isfinite(target) else math.nan)
        self.tel[0] = self.model.step(u)
        return u
