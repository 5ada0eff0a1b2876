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

from stagehil.jit import kernel
from pydantic import Field

from stagehil.numerics._kpjit import model_inverse, model_step
from stagehil.control import guard_output
from stagehil.control._adaptive import AdaptiveSurfaceBase, SurfaceParams, observe_measurement
from stagehil.control._surface import G0, law_commit, law_psi, law_publish, law_realize


class AdaptiveKPInverseParams(SurfaceParams):
    # Defaults: `stagehil tune --controller adaptive-kp-inverse` (docs/control.md, docs/tuning/).
    dead_zone_um: float = Field(0.01, ge=0.0, description="no estimator update while |estimation error| is below this")
    leakage: float = Field(0.001, ge=0.0, lt=1.0, description="per-sample pull of the estimates toward nominal")
    observer_gain: float = Field(0.04, gt=0.0, le=1.0, description="1: the law uses y as measured; < 1: a position observer")


class AdaptiveKPInverse(AdaptiveSurfaceBase):
    name = "adaptive-kp-inverse"
    Params = AdaptiveKPInverseParams
    invertible = True

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        u = self._u_last = _step(self._s, self._fb, self._ib, self.tel, y, yd0, yd1, yd2,
                                 self._u_last, self._u_step, self._u_min, self._u_max)
        return u


@kernel
def _step(s, fb, ib, tel, y, yd0, yd1, yd2, u_last, u_step, u_min, u_max):
    """u(k) = H^-1(psi(k) / g0_hat) for the present memory, then the memory and histories advance."""
    observe_measurement(s, fb, y, yd0)
    target = law_realize(s, law_psi(s, yd0, yd1, yd2) / s[G0])
    u = model_inverse(fb, ib, target) if math.isfinite(target) else math.nan
    u = guard_output(u, u_last, u_step, u_min, u_max)
    h = model_step(fb, u)
    law_commit(s, h)
    law_publish(s, tel, h)
    return u
