"""A discrete PID core with anti-windup, shared by `pid` and `inverse-feedforward+pid`."""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from stagehil.control import Params


class PIDGains(Params):
    kp: float = Field(0.0, ge=0.0, description="proportional gain (output units per um)")
    ki_per_s: float = Field(0.0, ge=0.0, description="integral gain (output units per um s)")
    kd_s: float = Field(0.0, ge=0.0, description="derivative gain (output units s per um)")
    d_filter_hz: float = Field(500.0, gt=0.0, description="first-order filter on the derivative, Hz")
    lead_samples: int = Field(2, ge=0, le=2, description="setpoint preview: use yd(k + lead) (the loop delay is 2)")
    notch_hz: float = Field(0.0, ge=0.0, le=50_000.0, description="notch on the output at this frequency, Hz (0: none)")
    notch_zero_damping: float = Field(0.05, ge=0.0, le=1.0, description="damping of the notch's zeros (its depth: the stage's)")
    notch_pole_damping: float = Field(0.7, gt=0.0, le=2.0, description="damping of the notch's poles (its width)")


class LivePIDGains:
    """The PID's gains change between two samples without a bump: the integrator holds the
    sum of ``ki dt e`` (not ``e``), so a new ``ki`` changes only what is added from now on, and
    a new ``kp`` or ``kd`` moves the output by the present error's share. `set_params` may
    therefore change them while running (``safe_keys``); the filter, notch, preview and
    feedforward are built once."""

    safe_keys = frozenset({"kp", "ki_per_s", "kd_s"})

    def apply_live(self, params: PIDGains) -> None:
        """Take new values of the ``safe_keys`` without resetting anything."""
        self.params = params
        self.core.g = params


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

    Notch (``notch_hz`` > 0), on the output, unit gain at DC and far from it:

    .. math::  N(s) = \frac{s^2 + 2\zeta_z\omega_n s + \omega_n^2}{s^2 + 2\zeta_p\omega_n s + \omega_n^2}

    by the bilinear transform prewarped at :math:`\omega_n`; with :math:`\zeta_z` the stage's
    damping its zeros cancel the resonance's peak, :math:`\zeta_p` sets how wide the dip is
    (and how much phase it costs below the resonance). `stagehil tune` puts it at the
    identified resonance where that buys margin.
    """

    def __init__(self, gains: PIDGains, dt_s: float):
        self.g = gains
        self.dt = dt_s
        self.a = math.exp(-2.0 * math.pi * gains.d_filter_hz * dt_s)
        self.notch = notch_coefficients(gains.notch_hz, gains.notch_zero_damping, gains.notch_pole_damping, dt_s)
        self.reset(0.0)

    def reset(self, integrator: float) -> None:
        self.i = integrator
        self.d = 0.0
        self.e_last = 0.0
        self.primed = False
        self.n1 = self.n2 = None  # the notch's state (transposed direct form II), set on first use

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
        v = g.kp * e + self.i + self.d
        if self.notch is None:
            return v
        b0, b1, b2, a1, a2 = self.notch
        if self.n1 is None:  # start at rest at the present output (unit DC gain)
            self.n1, self.n2 = v * (1.0 - b0), v * (b2 - a2)
        out = b0 * v + self.n1
        self.n1 = b1 * v - a1 * out + self.n2
        self.n2 = b2 * v - a2 * out
        return out

    def response(self, f_hz) -> np.ndarray:
        r"""The linear PID's frequency response from the error to the output at ``f_hz`` (no
        saturation): :math:`K(z) = k_p + k_i\,dt / (1 - z^{-1})
        + k_d (1 - a)(1 - z^{-1}) / (dt\,(1 - a z^{-1}))`, times the notch."""
        g = self.g
        zi = np.exp(-2j * np.pi * np.asarray(f_hz, dtype=np.float64) * self.dt)  # z^-1
        with np.errstate(divide="ignore", invalid="ignore"):  # the integrator's pole at DC: inf there
            k = (g.kp + g.ki_per_s * self.dt / (1.0 - zi)
                 + g.kd_s * (1.0 - self.a) * (1.0 - zi) / (self.dt * (1.0 - self.a * zi)))
        if self.notch is not None:
            b0, b1, b2, a1, a2 = self.notch
            k = k * (b0 + b1 * zi + b2 * zi * zi) / (1.0 + a1 * zi + a2 * zi * zi)
        return k


def notch_coefficients(f_hz: float, zeta_zero: float, zeta_pole: float, dt_s: float):
    """``(b0, b1, b2, a1, a2)`` of the notch (``PIDCore``), or None for ``f_hz`` = 0 or at or
    past the Nyquist frequency."""
    if not 0.0 < f_hz < 0.5 / dt_s:
        return None
    w = 2.0 * math.pi * f_hz
    k = w / math.tan(w * dt_s / 2.0)  # prewarped: the notch sits exactly at f_hz
    def quad(zeta):
        return k * k + 2.0 * zeta * w * k + w * w, 2.0 * (w * w - k * k), k * k - 2.0 * zeta * w * k + w * w
    n0, n1, n2 = quad(zeta_zero)
    d0, d1, d2 = quad(zeta_pole)
    return n0 / d0, n1 / d0, n2 / d0, d1 / d0, d2 / d0
