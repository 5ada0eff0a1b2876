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

from stagehil.jit import kernel
from pydantic import Field

from stagehil.numerics._kpjit import model_current, model_step
from stagehil.control import guard_output
from stagehil.control._adaptive import AdaptiveSurfaceBase, SurfaceParams, observe_measurement
from stagehil.control._surface import G0, NOTCH, law_commit, law_notch, law_psi, law_publish


class AdaptiveKPParams(SurfaceParams):
    # Defaults: `stagehil tune --controller adaptive-kp` (docs/tuning/). The estimator's dead zone
    # and leakage are adaptive-kp-inverse's: without them its estimates drift on the model's
    # error until the loop oscillates (a 250 Hz / 0.02 stage, docs/stages.md), which no
    # simulation of the model shows to `stagehil tune`.
    eta_v_per_um: float = Field(2.0, gt=0.0, le=1000.0, description="gradient step of eq 23, V per um")
    dead_zone_um: float = Field(0.01, ge=0.0, description="no estimator update while |estimation error| is below this")
    leakage: float = Field(0.001, ge=0.0, lt=1.0, description="per-sample pull of the estimates toward nominal")


class AdaptiveKP(AdaptiveSurfaceBase):
    name = "adaptive-kp"
    Params = AdaptiveKPParams

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        u = self._u_last = _step(self._s, self._fb, self.tel, y, yd0, yd1, yd2, self._u_last,
                                 self.params.eta_v_per_um, self._u_step, self._u_min, self._u_max)
        return u


@kernel
def _step(s, fb, tel, y, yd0, yd1, yd2, u_last, eta, u_step, u_min, u_max):
    """Eq 23: u(k) = u(k-1) + eta (psi(k) - g0_hat H[u(k-1)]), then the memory and histories advance."""
    observe_measurement(s, fb, y, yd0)
    psi = law_psi(s, yd0, yd1, yd2)
    if s[NOTCH] != 0.0:  # chase the notched request instead (_surface, notch_damping)
        psi = s[G0] * law_notch(s, psi / s[G0])
    u = guard_output(u_last + eta * (psi - s[G0] * model_current(fb)), u_last, u_step, u_min, u_max)
    h = model_step(fb, u)
    law_commit(s, h)
    law_publish(s, tel, h)
    return u
