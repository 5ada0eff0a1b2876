"""`adaptive-kp`: the paper's adaptive tracking law (eqs 13-25), slips fixed.

The input is not found by inverting the hysteresis: it chases the solution of
:math:`\\hat g_0 H[u](k) = \\psi(k)` one gradient step per sample (eq 23, sign derived):

.. math::  u(k) = u(k-1) + \\eta\\,\\bigl(\\psi(k) - \\hat g_0 H[u(k-1)]\\bigr)

Since H rises with u, a positive step :math:`\\eta` moves u towards the solution; the printed
minus sign drives it away. :math:`\\eta` is in volts per micrometre; one step lands on the
solution when :math:`\\eta \\approx 1 / (\\hat g_0\\, dH/du)`, which is about 5 V/um on the
default stage, so the paper's 0.025 (its own units) does not transfer. The estimator,
surface and reaching term are in ``_surface``.
"""

from __future__ import annotations

from pydantic import Field

from stagehil.control._adaptive import AdaptiveSurfaceBase, SurfaceParams


class AdaptiveKPParams(SurfaceParams):
    # Defaults: `stagehil tune --controller adaptive-kp` (docs/tuning.md).
    eta_v_per_um: float = Field(2.0, gt=0.0, le=1000.0, description="gradient step of eq 23, V per um")


class AdaptiveKP(AdaptiveSurfaceBase):
    name = "adaptive-kp"
    Params = AdaptiveKPParams

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        law, model = self.law, self.model
        self._observe(y, yd0)
        psi = law.psi(yd0, yd1, yd2)
        u = self._guard(self._u_last + self.params.eta_v_per_um * (psi - law.g0 * model.current))
        h = model.step(u)
        law.commit(h)
        self._publish(h)
        return u
