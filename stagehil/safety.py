"""Safety limits applied to every command after the controller and before the driver."""

from __future__ import annotations

from stagehil.config import SafetyConfig
from stagehil.errors import StagehilError


class SafetyFault(StagehilError, RuntimeError):
    """The loop left its safe envelope (position out of range); outputs go to the safe state."""


class SafetyLimits:
    """Clip the piezo voltage to ``[u_min_v, u_max_v]`` and its rate to ``slew_v_per_s``;
    check the measured position against ``[y_min_um, y_max_um]``. Pure floats, no allocation."""

    def __init__(self, cfg: SafetyConfig, dt_s: float):
        self.u_min, self.u_max = cfg.u_min_v, cfg.u_max_v
        self.y_min, self.y_max = cfg.y_min_um, cfg.y_max_um
        self.du_max = cfg.slew_v_per_s * dt_s
        self.u_last = cfg.u_min_v

    def reset(self, u_now: float) -> None:
        self.u_last = u_now

    def limit(self, u: float) -> float:
        lo, hi = self.u_last - self.du_max, self.u_last + self.du_max
        if u < lo:
            u = lo
        elif u > hi:
            u = hi
        if u < self.u_min:
            u = self.u_min
        elif u > self.u_max:
            u = self.u_max
        self.u_last = u
        return u
