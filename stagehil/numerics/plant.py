r"""The discrete second-order stage model (paper eqs 1-3) and its exact ZOH discretisation.

The mechanical stage is a mass-spring-damper driven by the piezo displacement ``h`` (um),
normalised to unit static gain:

.. math::  \ddot y + 2\zeta\omega_n \dot y + \omega_n^2 y = \omega_n^2 h

Sampled through a zero-order hold at period ``dt`` it becomes exactly

.. math::  y(k) + a_1 y(k-1) + a_2 y(k-2) = b_0 h(k-1) + b_1 h(k-2)

with :math:`a_1 = -2 e^{-\zeta\omega_n dt}\cos\omega_d dt`, :math:`a_2 = e^{-2\zeta\omega_n dt}`
and :math:`b_0 + b_1 = 1 + a_1 + a_2` (unit DC gain). The paper's eq (2) keeps a single
``b`` tap and one more sample of delay, ``y(k) + a1 y(k-1) + a2 y(k-2) = b0 H(k-2)``;
``DiscreteSecondOrder.paper_form`` gives that approximation (same poles, same DC gain).
A ZOH of a fast-sampled resonance puts a zero near z = -1 (b1 close to b0); see
reference/paper-notes.md for why a controller should not cancel it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stagehil.errors import ParameterError
from stagehil.numerics.validate import finite_scalar


@dataclass(frozen=True, slots=True)
class DiscreteSecondOrder:
    """``y(k) = -a1 y(k-1) - a2 y(k-2) + b0 h(k-1) + b1 h(k-2)``; unit-less gains."""

    a1: float
    a2: float
    b0: float
    b1: float

    @property
    def dc_gain(self) -> float:
        return (self.b0 + self.b1) / (1.0 + self.a1 + self.a2)

    def paper_form(self) -> "DiscreteSecondOrder":
        """The paper's single-tap approximation (eq 2): all of b moved to the second delay."""
        return DiscreteSecondOrder(self.a1, self.a2, 0.0, self.b0 + self.b1)

    def simulate(self, h: np.ndarray) -> np.ndarray:
        """Response to the input sequence ``h`` from rest (reference implementation, not hot)."""
        h = np.asarray(h, dtype=np.float64)
        y = np.zeros_like(h)
        for k in range(h.size):
            y1 = y[k - 1] if k >= 1 else 0.0
            y2 = y[k - 2] if k >= 2 else 0.0
            h1 = h[k - 1] if k >= 1 else 0.0
            h2 = h[k - 2] if k >= 2 else 0.0
            y[k] = -self.a1 * y1 - self.a2 * y2 + self.b0 * h1 + self.b1 * h2
        return y


def resonance_state_space(resonance_hz: float, damping_ratio: float, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Exact ZOH discretisation ``x(k+1) = Ad x(k) + Bd h(k)``, ``y = C x`` of the unit-gain resonance.

    State ``x = [y, dy/dt]`` (um, um/s). Returns ``(Ad (2x2), Bd (2,), C (2,))``.

    In closed form (Cayley-Hamilton for the 2x2 ``A`` with eigenvalues
    :math:`-\sigma \pm j\omega_d`): :math:`A_d = e^{AT} = e^{-\sigma T}(\cos\omega_d T\,I +
    \frac{\sin\omega_d T}{\omega_d}(A + \sigma I))`, and :math:`B_d = \int_0^T e^{A\tau}d\tau\,B
    = A^{-1}(A_d - I)B` (``A`` is invertible for :math:`\omega_n > 0`); past critical damping
    :math:`\omega_d` is imaginary and cos and sin become cosh and sinh, at it
    :math:`\sin(\omega_d T)/\omega_d \to T`. The same as a matrix exponential, without
    scipy.signal's 0.5 s import in every simulated stage's start.
    """
    fn = finite_scalar("resonance_hz", resonance_hz)
    zeta = finite_scalar("damping_ratio", damping_ratio)
    dt = finite_scalar("dt_s", dt_s)
    if fn <= 0 or dt <= 0 or zeta < 0:
        raise ParameterError(
            f"need resonance_hz > 0, dt_s > 0 and damping_ratio >= 0; got {fn}, {dt}, {zeta}"
        )
    if fn >= 0.5 / dt:
        raise ParameterError(f"resonance_hz={fn} is at or above the Nyquist frequency {0.5 / dt} Hz of the loop")
    wn = 2.0 * np.pi * fn
    sigma = zeta * wn
    wd = wn * np.sqrt(complex(1.0 - zeta * zeta))
    a = np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])
    b = np.array([0.0, wn * wn])
    sin_over_wd = dt if abs(wd) * dt < 1e-9 else (np.sin(wd * dt) / wd).real
    ad = np.exp(-sigma * dt) * (np.cos(wd * dt).real * np.eye(2) + sin_over_wd * (a + sigma * np.eye(2)))
    bd = np.linalg.solve(a, (ad - np.eye(2)) @ b)
    return ad, bd, np.array([1.0, 0.0])


def discretize_resonance(resonance_hz: float, damping_ratio: float, dt_s: float) -> DiscreteSecondOrder:
    r"""Difference-equation coefficients of the ZOH-sampled unit-gain resonance (exact).

    In closed form, from the step response :math:`s(t)` (a ZOH turns the input into steps):
    the pulse response is :math:`s(jT) - s((j-1)T)`, so :math:`b_0 = s(T)`,
    :math:`b_1 = s(2T) - s(T) + a_1 s(T)`, with
    :math:`s(t) = 1 - e^{-\sigma t}(\cos\omega_d t + \tfrac{\sigma}{\omega_d}\sin\omega_d t)`,
    :math:`\sigma = \zeta\omega_n`, :math:`\omega_d = \omega_n\sqrt{1-\zeta^2}` (imaginary past
    critical damping, where cos and sin become cosh and sinh; the limit at :math:`\zeta = 1`).
    The identification evaluates this thousands of times, hence no matrix exponential.
    """
    fn = finite_scalar("resonance_hz", resonance_hz)
    zeta = finite_scalar("damping_ratio", damping_ratio)
    dt = finite_scalar("dt_s", dt_s)
    if fn <= 0 or dt <= 0 or zeta < 0:
        raise ParameterError(f"need resonance_hz > 0, dt_s > 0 and damping_ratio >= 0; got {fn}, {dt}, {zeta}")
    if fn >= 0.5 / dt:
        raise ParameterError(f"resonance_hz={fn} is at or above the Nyquist frequency {0.5 / dt} Hz of the loop")
    wn = 2.0 * np.pi * fn
    sigma = zeta * wn
    wd = wn * np.sqrt(complex(1.0 - zeta * zeta))

    def step(t: float) -> float:
        if abs(wd) * t < 1e-9:  # critical damping (or as good as)
            return 1.0 - np.exp(-sigma * t) * (1.0 + sigma * t)
        return float((1.0 - np.exp(-sigma * t) * (np.cos(wd * t) + sigma / wd * np.sin(wd * t))).real)

    a1 = float((-2.0 * np.exp(-sigma * dt) * np.cos(wd * dt)).real)
    a2 = float(np.exp(-2.0 * sigma * dt))
    s1, s2 = step(dt), step(2.0 * dt)
    return DiscreteSecondOrder(a1, a2, s1, s2 - s1 + a1 * s1)


def preview_inverse(response, dt_s: float, band_hz: float, *, past: int = 0, points: int = 64) -> np.ndarray:
    r"""The FIR on the setpoint, its past and its preview, that inverts a loop's response over a band.

    Finds real ``c`` (``past + 3`` of them, on :math:`y_d(k - past) .. y_d(k + 2)`) with

    .. math::  u(k) = \sum_{i=-p}^{2} c_i\, y_d(k + i), \qquad
               \min_c \sum_f \big| G(f)\,\textstyle\sum_i c_i e^{j 2\pi f i\,dt} - 1 \big|^2
               \quad\text{subject to}\quad \sum_i c_i = 1 / G(0)

    over ``points`` frequencies evenly in ``(0, band_hz]``: the preview the loop has
    (``yd(k .. k+2)``) advances the setpoint by the delay and lifts it by the resonance's
    roll-off, so that ``G u`` follows ``y_d``. This is the zero-phase-error idea (Tomizuka) in
    its least-squares form. Why past taps: the exact inverse of a discretised resonance behind
    two samples of delay is :math:`A(z) / (b_0 (1 + \zeta z^{-1}))`, ``A`` the poles'
    polynomial on the preview and :math:`-\zeta` the sampling zero (inside the unit circle,
    near -1); its causal part :math:`\sum_n (-\zeta)^n z^{-n}` lives on the past, and a few
    past taps match it over the band far better than the preview alone (a 100 Hz triangle on
    the 800 Hz stage: 203 nm of model error with three taps, 23 nm with two past ones, most of
    it from the harmonics near the resonance). The match is not pushed past the band: there
    the inverse's gain would grow without bound at the sampling zero.

    ``response(f_hz) -> complex array``: the loop's response from the input to the measured
    output, DC gain included (e.g. ``StageDynamics.response`` at gain 1).
    """
    band = float(band_hz)
    if not 0 < band < 0.5 / dt_s:
        raise ParameterError(f"the inverse's band must be in (0, {0.5 / dt_s:g}) Hz, got {band!r}")
    f = np.linspace(band / points, band, points)
    g = np.asarray(response(f), dtype=complex)
    g0 = complex(np.asarray(response(np.zeros(1)), dtype=complex)[0])
    if not (np.isfinite(g).all() and abs(g0) > 0):
        raise ParameterError("the loop's response must be finite with a non-zero DC gain")
    shifts = np.arange(-int(past), 3)
    basis = g[:, None] * np.exp(2j * np.pi * f[:, None] * dt_s * shifts[None, :])
    a = np.concatenate((basis.real, basis.imag))
    b = np.concatenate((np.ones(points), np.zeros(points)))
    # eliminate the DC constraint: c_last = 1/G(0) - sum(others)
    dc = 1.0 / g0.real
    a_red = a[:, :-1] - a[:, -1:]
    b_red = b - a[:, -1] * dc
    c_head, *_ = np.linalg.lstsq(a_red, b_red, rcond=None)
    return np.append(c_head, dc - c_head.sum())


class NominalStage:
    r"""The identified linear stage as a plant to close a loop around, one period at a time:
    the KP output ``h`` (um) through every mode (exact ZOH) and the transport delay, at rest
    at ``y0_um``. ``read()`` is the measurement the loop reads at the start of a period (``d``
    periods old), ``hold(h)`` holds ``h`` over the period. For the margins' measurement and
    tests that close a controller around its own model.

    Per mode: :math:`y_i(k) = -a_1 y_i(k-1) - a_2 y_i(k-2) + b_0 x(k-1) + b_1 x(k-2)`,
    :math:`y = \sum_i w_i y_i`.
    """

    def __init__(self, dynamics, dt_s: float, y0_um: float):
        self._modes = [(m.weight, discretize_resonance(m.resonance_hz, m.damping_ratio, dt_s)) for m in dynamics.modes]
        self._d = int(dynamics.delay_samples)
        self._ys = [[y0_um, y0_um] for _ in self._modes]
        self._x1 = y0_um  # the input held over the previous period
        self._delay = [y0_um] * (self._d + 1)
        self._k = 0

    def read(self) -> float:
        return self._delay[self._k % (self._d + 1)]  # the oldest entry: d periods old

    def hold(self, h: float) -> None:
        y_new = 0.0
        for (w, p), yi in zip(self._modes, self._ys):
            v = -p.a1 * yi[0] - p.a2 * yi[1] + p.b0 * h + p.b1 * self._x1
            yi[1], yi[0] = yi[0], v
            y_new += w * v
        self._x1 = h
        self._delay[self._k % (self._d + 1)] = y_new
        self._k += 1
