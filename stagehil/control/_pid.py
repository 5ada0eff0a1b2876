"""A discrete PID core with anti-windup, shared by `pid` and `inverse-feedforward+pid`."""

from __future__ import annotations

import math

from pydantic import Field

from stagehil.control import Params


class PIDGains(Params):
    kp: float = Field(0.0, ge=0.0, description="proportional gain (output units per um)")
    ki_per_s: float = Field(0.0, ge=0.0, description="integral gain (output units per um s)")
    kd_s: float = Field(0.0, ge=0.0, description="derivative gain (output units s per um)")
    d_filter_hz: float = Field(500.0, gt=0.0, description="first-order filter on the derivative, Hz")
    lead_samples: int = Field(2, ge=0, le=2, description="setpoint preview: use yd(k + lead) (the loop delay is 2)")


class PIDCore:
    r"""Parallel PID on :math:`e = y_d(k + \text{lead}) - y(k)`, integrator by backward Euler.

    .. math::  v = k_p e + I + D,\qquad I \mathrel{+}= k_i\,dt\,e,\qquad
               D = a\,D_{-1} + (1 - a)\,k_d\,\frac{e - e_{-1}}{dt},\qquad a = e^{-2\pi f_d\,dt}

    The D term is the backward difference of the error (not of the measurement, so a setpoint
    step kicks it too) through a first-order low-pass of unit DC gain, corner frequency
    ``d_filter_hz`` (:math:`f_d`; :math:`a` is the image of its continuous pole). On the first update after ``reset`` the previous error is
    taken equal to the present one, so the derivative starts at zero.

    Anti-windup by conditional integration: the integrator does not grow in the direction
    in which the actuator is saturated (``saturated`` is -1, 0 or +1 from the last sample).
    """

    def __init__(self, gains: PIDGains, dt_s: float):
        self.g = gains
        self.dt = dt_s
        self.a = math.exp(-2.0 * math.pi * gains.d_filter_hz * dt_s)
        self.reset(0.0)

    def reset(self, integrator: float) -> None:
        self.i = integrator
        self.d = 0.0
        self.e_last = 0.0
        self.primed = False

    def update(self, e: float, saturated: int) -> float:
        g = self.g
        if not self.primed:
            self.e_last = e
            self.primed = True
        di = g.ki_per_s * self.dt * e
        if not (saturated > 0 and di > 0.0) and not (saturated < 0 and di < 0.0):
            self.i += di
        self.d = self.a * self.d + (1.0 - self.a) * g.kd_s * (e - self.e_last) / self.dt
        self.e_last = e
        return g.kp * e + self.i + self.d
