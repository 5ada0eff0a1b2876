"""`pid`: a PID on the position error, in piezo volts, with anti-windup and setpoint preview."""

from __future__ import annotations

from pydantic import Field

from stagehil.control import ControllerBase, ControllerContext, Signal
from stagehil.control._pid import LivePIDGains, PIDCore, PIDGains


class PIDParams(PIDGains):
    """Gains in V/um, V/(um s), V s/um. Defaults: `stagehil tune --controller pid` (docs/tuning/)."""

    ki_per_s: float = Field(1500.0, ge=0.0, description="integral gain, V/(um s)")
    kd_s: float = Field(5e-5, ge=0.0, description="derivative gain, V s/um")


class PID(LivePIDGains, ControllerBase):
    name = "pid"
    Params = PIDParams
    signals = (Signal("p_i_v", "V", "the integral term of the PID's output"),)

    def __init__(self, params: PIDParams, ctx: ControllerContext):
        self.core = PIDCore(params, ctx.dt_s)
        super().__init__(params, ctx)

    def reset(self) -> None:
        super().reset()
        self.core.reset(self.ctx.u_min_v)
        self._sat = 0

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        if y != y:
            return self._u_last
        v = self.core.update((yd0, yd1, yd2)[self.params.lead_samples] - y, self._sat)
        u = self._guard(v)
        self._sat = int(u >= self.ctx.u_max_v) - int(u <= self.ctx.u_min_v)
        self.tel[0] = self.core.i
        return u
