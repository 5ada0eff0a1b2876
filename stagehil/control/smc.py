r"""`smc`: discrete sliding-mode control on the paper's error surface, with Gao's reaching law.

The comparison the paper makes: the same surface :math:`\sigma(k) = c(z^{-1})(y - y_d)` and
the same two-step-ahead predictor (``_surface``) with the nominal, fixed f and g, but no
hysteresis model: the actuator is taken as the straight line through the KP model's major
loop, :math:`H \approx k_u u + h_0`, and the hysteresis is left to the switching term as a
bounded disturbance. Reaching law (W. Gao, Y. Wang, A. Homaifa, "Discrete-time variable
structure control systems", IEEE Trans. Ind. Electron. 42(2), 1995), over the two-step
horizon, with a boundary layer :math:`\phi` instead of the sign function against chattering:

.. math::  \sigma(k+2) = (1 - q\,T)\,\sigma(k) - \varepsilon\,T\,\mathrm{sat}(\sigma(k)/\phi),
           \qquad T = 2\,dt

so :math:`\hat g_0 H(k) = \psi(k)` with :math:`\kappa\sigma` replaced by the right-hand side.

On this surface an input disturbance :math:`\delta` (here: the hysteresis the line leaves
out, several micrometres) gives :math:`c(1) e = -g(1)\delta` at low frequency, and a
boundary-layer law can shrink that by a factor of two at most before it chatters. So the
surface gets an integral term, the usual remedy in integral sliding-mode control (e.g.
Q. Xu, "Digital integral terminal sliding mode predictive control of piezoelectric-driven
motion system", IEEE Trans. Ind. Electron. 63(6), 2016, the paper's ref. 31):
:math:`s(k) = \sigma(k) + k_i\,dt \sum_{j \le k} e(j)`, with the reaching law applied to
:math:`s`. Without it (``ki_per_s = 0``) the baseline would lose by an order of magnitude,
which would flatter the comparison.
"""

from __future__ import annotations

from pydantic import Field

from stagehil.control import ControllerBase, ControllerContext, Params, Signal
from stagehil.control._linear import major_loop_line
from stagehil.control._surface import SurfaceLaw, nominal_theta


class SMCParams(Params):
    # Defaults: `stagehil tune --controller smc` (docs/tuning/).
    surface_hz: float = Field(500.0, gt=0.0, le=5000.0, description="bandwidth of c(z^-1), Hz")
    q_per_s: float = Field(2000.0, ge=0.0, lt=5000.0, description="exponential reaching rate q, 1/s (q T < 1 at 10 kHz)")
    eps_um_per_s: float = Field(1000.0, ge=0.0, description="switching gain epsilon, um/s")
    phi_um: float = Field(0.5, gt=0.0, description="boundary layer half-width, um")
    ki_per_s: float = Field(600.0, ge=0.0, description="integral term of the sliding surface, 1/s")


class SMC(ControllerBase):
    name = "smc"
    Params = SMCParams
    signals = (
        Signal("sigma_um", "um", "error surface sigma(k) = c(z^-1) e(k) (the paper's eq 13)"),
        Signal("s_um", "um", "integral sliding surface s(k) = sigma(k) + ki dt sum e, which the reaching law drives"),
        Signal("h_um", "um", "the straight actuator line's output k_u u + h0 for the voltage applied"),
    )

    def __init__(self, params: SMCParams, ctx: ControllerContext):
        c1, c2 = ctx.surface(params.surface_hz)
        theta = nominal_theta(ctx.require_plant(self.name), c1, c2)
        self.law = SurfaceLaw(
            c1=c1, c2=c2, theta0=theta, kappa=0.0, gamma=1.0, mu=1.0, dead_zone=0.0,
            g0_bounds=(theta[2], theta[2]), adapt=False,
        )
        self.gain, self.offset = major_loop_line(ctx.model) if ctx.model is not None else (0.75, 0.0)
        horizon = 2.0 * ctx.dt_s
        self.decay = 1.0 - params.q_per_s * horizon
        self.switch = params.eps_um_per_s * horizon
        self.ki_dt = params.ki_per_s * ctx.dt_s
        super().__init__(params, ctx)

    def reset(self) -> None:
        super().reset()
        self.law.reset()
        self._started = False
        self._integral = 0.0

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        law = self.law
        if y == y and not self._started:
            law.prime(y, self.gain * self._u_last + self.offset, yd0)
            self._started = True
        if y == y:
            law.observe(y, yd0)
            e = y - yd0
            self._integral += self.ki_dt * e
        else:
            e = 0.0
        s = law.sigma + self._integral
        sat = s / self.params.phi_um
        sat = 1.0 if sat > 1.0 else (-1.0 if sat < -1.0 else sat)
        # s(k+2) = sigma(k+2) + I(k) + ki dt (e(k+1) + e(k+2)), the future errors taken as e(k).
        target = self.decay * s - self.switch * sat - self._integral - 2.0 * self.ki_dt * e
        psi = law.psi(yd0, yd1, yd2) + target  # law.kappa = 0: psi without a reaching term
        u = self._guard((psi / law.g0 - self.offset) / self.gain)
        if u == self.ctx.u_max_v or u == self.ctx.u_min_v:
            self._integral -= self.ki_dt * e  # anti-windup: no integration into a saturated actuator
        h = self.gain * u + self.offset
        law.commit(h)
        self.tel[0], self.tel[1], self.tel[2] = law.sigma, s, h
        return u
