"""`adaptive-kp-inverse`: the paper's surface and estimator, with the exact KP inverse.

Where the paper chases :math:`\\hat g_0 H[u](k) = \\psi(k)` by gradient steps, this law solves
it: :math:`u(k) = H^{-1}(\\psi(k) / \\hat g_0)` for the current memory, exactly and in one
vectorised pass (``KPModel.inverse``). The estimator options beyond the paper that the
measurements asked for (docs/control.md) are tuned like every other parameter; the
position observer and leakage came out on, the disturbance observer, decorrelation and
the ZOH tap off.
"""

from __future__ import annotations

import math

from pydantic import Field

from stagehil.control._adaptive import AdaptiveSurfaceBase, SurfaceParams


class AdaptiveKPInverseParams(SurfaceParams):
    # Defaults: `stagehil tune --controller adaptive-kp-inverse` (docs/control.md, docs/tuning/).
    dead_zone_um: float = Field(0.01, ge=0.0, description="no estimator update while |estimation error| is below this")
    leakage: float = Field(0.001, ge=0.0, lt=1.0, description="per-sample pull of the estimates toward nominal")
    observer_gain: float = Field(0.04, gt=0.0, le=1.0, description="1: the law uses y as measured; < 1: a position observer")


class AdaptiveKPInverse(AdaptiveSurfaceBase):
    name = "adaptive-kp-inverse"
    Params = AdaptiveKPInverseParams

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        law, model = self.law, self.model
        self._observe(y, yd0)
        target = law.realize(law.psi(yd0, yd1, yd2) / law.g0)
        u = self._guard(model.inverse(target) if math.isfinite(target) else math.nan)
        h = model.step(u)
        law.commit(h)
        self._publish(h)
        return u
