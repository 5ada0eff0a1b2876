r"""The paper's error surface, its Diophantine predictor and the parameter estimator (eqs 13-22).

Plant (eq 2, with the delay the loop actually has): :math:`a(z^{-1}) y(k) = b_0 H(k-2)`,
:math:`a = 1 + a_1 z^{-1} + a_2 z^{-2}`. Error surface (eq 13):

.. math::  \sigma(k) = c(z^{-1})\,(y(k) - y_d(k)),\qquad c = 1 + c_1 z^{-1} + c_2 z^{-2}

with the roots of :math:`c` inside the unit circle (the paper says "Hurwitz"; in discrete
time it is the unit circle that matters). We take :math:`c = (1 - p z^{-1})^2`,
:math:`p = e^{-2\pi f_c\,dt}`, so :math:`\sigma \to 0` makes the error decay with two real
poles at the surface bandwidth :math:`f_c`.

Diophantine identity (Goodwin and Sin, the paper's ref. 32): :math:`c = e\,a + z^{-2} f`,
:math:`e = 1 + e_1 z^{-1}`, so that

.. math::  e_1 = c_1 - a_1,\quad f_0 = c_2 - a_2 - a_1 e_1,\quad f_1 = -a_2 e_1,\quad
           g_0 = b_0,\quad g_1 = b_0 e_1

and, exactly for the model, :math:`c\,y(k) = f_0 y(k-2) + f_1 y(k-3) + g_0 H(k-2) + g_1 H(k-3)`
(multiply :math:`a\,y(k) = b_0 H(k-2)` by :math:`e` and use the identity). Shifted two
samples ahead, the surface two steps from now is known from today's data:

.. math::  \sigma(k+2) = f_0 y(k) + f_1 y(k-1) + g_0 H(k) + g_1 H(k-1) - c\,y_d(k+2)   \quad(14)

Control target (eqs 16, 24, with the reaching term's sign derived): choose :math:`H(k)` so
that :math:`\sigma(k+2) = \kappa\,\sigma(k)`, :math:`0 \le \kappa < 1`, i.e.
:math:`\hat g_0 H(k) = \psi(k)` with

.. math::  \psi(k) = c\,y_d(k+2) - \hat f_0 y(k) - \hat f_1 y(k-1) - \hat g_1 H(k-1) + \kappa\,\sigma(k)

A positive :math:`\kappa` pulls :math:`\sigma` towards zero geometrically; the paper's
:math:`\kappa = 6.8` belongs to its own scaling and would make :math:`|\sigma|` grow here.

Estimation (eqs 17-22, corrected): the error must use the hysteresis outputs that produced
:math:`y(k)`, :math:`\epsilon(k) = c\,y(k) - \hat\theta^T\phi(k)`,
:math:`\phi(k) = [y(k-2), y(k-3), H(k-2), H(k-3)]`. Gradient descent on :math:`\epsilon^2/2`
is :math:`\hat\theta \mathrel{+}= \gamma\,\epsilon\,\phi` (the printed minus signs of eqs
21-22 diverge), normalised, :math:`\hat\theta \mathrel{+}= \gamma\epsilon\phi/(\mu + \phi^T\phi)`,
:math:`0 < \gamma < 2`, with :math:`\hat g_0` projected onto a positive interval (the law divides
by it) and a dead zone on :math:`|\epsilon|` against drift (KP residual, creep and noise are
bounded disturbances). Options beyond the paper, each measured in docs/control.md:

- ``bias``: a fifth parameter :math:`\hat d` on a constant regressor, so a slowly varying
  offset (creep, the KP model's residual) is estimated instead of being forced onto
  :math:`f` and :math:`g`; :math:`\psi` then subtracts :math:`\hat d`.
- ``decorrelate``: the same model in the coordinates :math:`[y(k-2), y(k-2)-y(k-3), H(k-2),
  H(k-2)-H(k-3)]`. At 10 kHz consecutive samples are almost equal, so the paper's
  regressors are nearly collinear and a gradient estimator wanders along the valley;
  sums and differences are far better conditioned. The estimates reported are still
  :math:`f_0, f_1, g_0, g_1`.
- ``leakage``: :math:`\hat\theta \mathrel{-}= \rho(\hat\theta - \theta_0)` each sample, a
  sigma-modification that keeps the estimates near the nominal ones when the signal does not
  excite them.
- ``bias_gain``: the offset adapts on its own, fast and unnormalised,
  :math:`\hat d \mathrel{+}= \gamma_d\,\epsilon`: a disturbance observer. Why it is needed:
  for an input disturbance :math:`\delta` (the KP model's error right after a reversal,
  creep) the law gives :math:`c(1)\,e = -g(1)\,\delta` at low frequency, an error
  :math:`g(1)/c(1) \approx 8` times the disturbance at a 300 Hz surface, and the normalised
  estimator is far too slow to cancel it.
- ``zoh_beta``: a zero-order hold puts a second tap on b: the stage responds to
  :math:`\bar H(k) = (1-\beta) H(k) + \beta H(k-1)`, :math:`\beta = b_1/(b_0+b_1)`
  (about 0.49 at 10 kHz), not to :math:`H(k)`. The estimator then works on :math:`\bar H`,
  for which the paper's four-parameter form is exact, and the law asks for
  :math:`\bar H(k) = \psi/\hat g_0` through a one-tap lead,
  :math:`H(k) = \bar H_d(k) + \beta(\bar H_d(k) - \bar H_d(k-1))`, which realises
  :math:`\bar H_d` exactly along ramps without cancelling the zero at
  :math:`-\beta/(1-\beta) \approx -0.97` (cancelling it rings at the Nyquist frequency).
- ``observer_gain``: the law needs :math:`y(k), y(k-1)`, and at a fast surface
  :math:`\psi` contains about :math:`0.73\,y(k) - 0.80\,y(k-1)`, which turns the ADC's
  24 nm steps and the sensor noise into voltage steps that ring the resonance. So the law
  may use a model-based estimate :math:`q` of the position instead: the nominal plant in
  the paper's form with a position offset :math:`o`,

  .. math::  q^-(k) = -a_1 q(k-1) - a_2 q(k-2) + b H(k-2) + (1 + a_1 + a_2)\,o,\quad
             \nu = y(k) - q^-(k),\quad q(k) = q^- + L\nu,\quad o \mathrel{+}= L_o \nu

  (:math:`L = 1` is the measurement itself, the paper). The estimator still learns from the
  measurement; the offset state gives the filter no steady-state bias under creep and
  model error.
"""

from __future__ import annotations

import math

from stagehil.errors import ParameterError
from stagehil.plant import DiscreteSecondOrder


def surface_polynomial(bandwidth_hz: float, dt_s: float) -> tuple[float, float]:
    """``(c1, c2)`` of :math:`c = (1 - p z^{-1})^2`, :math:`p = e^{-2\\pi f_c dt}` (roots inside the unit circle)."""
    if not 0 < bandwidth_hz < 0.5 / dt_s:
        raise ParameterError(f"surface bandwidth must lie in (0, {0.5 / dt_s}) Hz, got {bandwidth_hz}")
    p = math.exp(-2.0 * math.pi * bandwidth_hz * dt_s)
    return -2.0 * p, p * p


def diophantine(a1: float, a2: float, b0: float, c1: float, c2: float) -> tuple[float, float, float, float]:
    """``(f0, f1, g0, g1)`` from :math:`c = (1 + e_1 z^{-1}) a + z^{-2} f`, :math:`g = b_0 e` (paper-notes)."""
    e1 = c1 - a1
    return c2 - a2 - a1 * e1, -a2 * e1, b0, b0 * e1


def nominal_theta(plant: DiscreteSecondOrder, c1: float, c2: float) -> tuple[float, float, float, float]:
    """Initial estimates from the nominal plant in the paper's form (one b tap, two delays)."""
    paper = plant.paper_form()
    return diophantine(paper.a1, paper.a2, paper.b1, c1, c2)


class SurfaceLaw:
    """Error surface, predictor and estimator state for the two-step-ahead laws. Pure floats.

    Call ``observe(y, yd)`` once per sample with the new measurement, then ``psi(ref)`` for the
    right-hand side of :math:`\\hat g_0 H(k) = \\psi(k)`, then ``commit(h)`` with the KP output the
    chosen input produces.
    """

    def __init__(
        self,
        *,
        c1: float,
        c2: float,
        theta0: tuple[float, float, float, float],
        kappa: float,
        gamma: float,
        mu: float,
        dead_zone: float,
        g0_bounds: tuple[float, float],
        adapt: bool = True,
        bias: bool = False,
        decorrelate: bool = False,
        leakage: float = 0.0,
        bias_gain: float = 0.0,
        zoh_beta: float = 0.0,
        observer_gain: float = 1.0,
        observer_offset_gain: float = 0.05,
        plant: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ):
        self.c1, self.c2 = c1, c2
        self.theta0 = tuple(float(x) for x in theta0)
        self.kappa, self.gamma, self.mu, self.dead_zone = kappa, gamma, mu, dead_zone
        self.g0_min, self.g0_max = g0_bounds
        if not 0 < self.g0_min <= self.theta0[2] <= self.g0_max:
            raise ParameterError(
                f"the nominal g0 = {self.theta0[2]:.4g} must lie inside g0_bounds {g0_bounds}; "
                "widen the bounds or check [plant]"
            )
        self.adapt, self.bias, self.decorrelate, self.leakage = adapt, bias, decorrelate, leakage
        self.bias_gain, self.zoh_beta = bias_gain, zoh_beta
        self.observer_gain, self.observer_offset_gain = observer_gain, observer_offset_gain
        self.pa1, self.pa2, self.pb = plant  # nominal a1, a2 and b (paper form) for the observer
        self.reset()

    def reset(self) -> None:
        self.f0, self.f1, self.g0, self.g1 = self.theta0
        self.d = 0.0
        self.y1 = self.y2 = self.y3 = 0.0  # y(k-1), y(k-2), y(k-3)
        self.h1 = self.h2 = self.h3 = 0.0  # H(k-1), H(k-2), H(k-3)
        self.yd1 = self.yd2 = 0.0
        self.sigma = 0.0
        self.error = 0.0
        self.h_raw = 0.0  # last H(k) itself (the histories hold H-bar when zoh_beta > 0)
        self.q1 = self.q2 = 0.0  # the position the law uses: q(k-1), q(k-2) (y itself without observer)
        self.off = 0.0  # the observer's position offset
        self.hbar_des = 0.0
        self._primed = 0

    def prime(self, y: float, h: float, yd: float) -> None:
        """Fill the histories as if the loop had been at rest at (y, h, yd)."""
        self.y1 = self.y2 = self.y3 = y
        self.h1 = self.h2 = self.h3 = h
        self.q1 = self.q2 = y
        self.off = y - h
        self.h_raw = self.hbar_des = h
        self.yd1 = self.yd2 = yd
        self._primed = 1

    def observe(self, y: float, yd: float) -> None:
        """New measurement y(k) and setpoint yd(k): estimator update (eq 17-22) and sigma(k)."""
        if not self._primed:
            self.prime(y, 0.0, yd)
        c1, c2 = self.c1, self.c2
        cy = y + c1 * self.y1 + c2 * self.y2
        y2, y3, h2, h3 = self.y2, self.y3, self.h2, self.h3
        pred = self.f0 * y2 + self.f1 * y3 + self.g0 * h2 + self.g1 * h3 + self.d
        err = cy - pred
        self.error = err
        if self.adapt and abs(err) > self.dead_zone:
            if self.decorrelate:
                # theta' = [f0 + f1, -f1, g0 + g1, -g1] on phi' = [y2, y2 - y3, h2, h2 - h3]
                p0, p1, p2, p3 = y2, y2 - y3, h2, h2 - h3
            else:
                p0, p1, p2, p3 = y2, y3, h2, h3
            norm = self.mu + p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3 + (1.0 if self.bias else 0.0)
            step = self.gamma * err / norm
            if self.decorrelate:
                s0 = self.f0 + self.f1 + step * p0
                n1 = -self.f1 + step * p1
                s2 = self.g0 + self.g1 + step * p2
                n3 = -self.g1 + step * p3
                self.f1, self.g1 = -n1, -n3
                self.f0, self.g0 = s0 - self.f1, s2 - self.g1
            else:
                self.f0 += step * p0
                self.f1 += step * p1
                self.g0 += step * p2
                self.g1 += step * p3
            if self.bias:
                self.d += step
        if self.bias_gain:
            self.d += self.bias_gain * err
        if self.leakage:
            r = self.leakage
            f0n, f1n, g0n, g1n = self.theta0
            self.f0 -= r * (self.f0 - f0n)
            self.f1 -= r * (self.f1 - f1n)
            self.g0 -= r * (self.g0 - g0n)
            self.g1 -= r * (self.g1 - g1n)
            self.d -= r * self.d
        if self.g0 < self.g0_min:  # projection: the law divides by g0
            self.g0 = self.g0_min
        elif self.g0 > self.g0_max:
            self.g0 = self.g0_max
        if self.observer_gain < 1.0:
            a1, a2 = self.pa1, self.pa2
            pred = -a1 * self.q1 - a2 * self.q2 + self.pb * self.h2 + (1.0 + a1 + a2) * self.off
            inn = y - pred
            q = pred + self.observer_gain * inn
            self.off += self.observer_offset_gain * inn
        else:
            q = y
        self.sigma = (q - yd) + c1 * (self.q1 - self.yd1) + c2 * (self.q2 - self.yd2)
        self.y3, self.y2, self.y1 = self.y2, self.y1, y
        self.q2, self.q1 = self.q1, q
        self.yd2, self.yd1 = self.yd1, yd

    def psi(self, yd0: float, yd1: float, yd2: float) -> float:
        """Right-hand side of g0 H(k) = psi(k) (eq 24 with the reaching term's sign derived)."""
        cyd = yd2 + self.c1 * yd1 + self.c2 * yd0
        return cyd - self.f0 * self.q1 - self.f1 * self.q2 - self.g1 * self.h1 - self.d + self.kappa * self.sigma

    def realize(self, hbar_des: float) -> float:
        """The H(k) to ask for so that the held input the stage sees is ``hbar_des`` (see ``zoh_beta``)."""
        h = hbar_des + self.zoh_beta * (hbar_des - self.hbar_des)
        self.hbar_des = hbar_des
        return h

    def commit(self, h: float) -> None:
        """Record H(k), the KP output of the input just chosen."""
        b = self.zoh_beta
        hbar = (1.0 - b) * h + b * self.h_raw if b else h
        self.h_raw = h
        self.h3, self.h2, self.h1 = self.h2, self.h1, hbar
