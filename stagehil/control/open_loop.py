"""`open-loop`: a straight voltage map, u = (yd(k + lead) - offset) / gain, no feedback."""

from __future__ import annotations

from pydantic import Field

from stagehil.control import ControllerBase, ControllerContext, Params
from stagehil.control._linear import major_loop_line


class OpenLoopParams(Params):
    gain_um_per_v: float | None = Field(None, gt=0.0, description="um per piezo volt (default: the KP model's major-loop line)")
    offset_um: float | None = Field(None, description="position at 0 V (default: from the same line)")
    lead_samples: int = Field(2, ge=0, le=2)


class OpenLoop(ControllerBase):
    name = "open-loop"
    Params = OpenLoopParams

    def __init__(self, params: OpenLoopParams, ctx: ControllerContext):
        gain, offset = major_loop_line(ctx.model) if ctx.model is not None else (0.75, 0.0)
        self.gain = params.gain_um_per_v or gain
        self.offset = offset if params.offset_um is None else params.offset_um
        super().__init__(params, ctx)

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        return ((yd0, yd1, yd2)[self.params.lead_samples] - self.offset) / self.gain
