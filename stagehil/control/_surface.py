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
- ``notch_damping``: the law cancels the plant's poles (it solves for the input that puts
  :math:`\sigma(k+2)` where it wants), and on a lightly damped stage that cancellation is
  what costs the margin: the loop's gain near the resonance is the peak's. So the law may
  work through a notch that moves the resonance's poles instead, exactly, in the hysteresis
  output's (linear) domain:

  .. math::  N(z) = k\,\frac{a(z^{-1})}{a_d(z^{-1})},\qquad h(k) = N(z)\,v(k),\qquad
             k = a_d(1) / a(1)

  with :math:`a` the identified resonance's discrete poles and :math:`a_d` the same
  frequency's at damping :math:`\zeta_d`. The stage then responds to the law's request
  :math:`v` as :math:`k\,b(z^{-1}) / a_d(z^{-1})`, a well-damped plant of the same DC gain
  (the zeros of N sit on the poles of a; the identification puts them within 0.02 % in
  frequency and 2 % in damping on the simulated stages, docs/stages.md), and the whole law
  (estimator, observer, predictor) is built on that plant and works in :math:`v`. The KP inverse is then asked for
  :math:`h = N v`; from the :math:`h` the output guard let through, the :math:`v` the stage
  actually saw is recovered by running N backwards,
  :math:`v(k) = (h(k) + d_1 h(k-1) + d_2 h(k-2))/k - a_1 v(k-1) - a_2 v(k-2)` (stable: its
  poles are the stage's), so a clipped or rate-limited output leaves the law's model right.
"""

from __future__ import annotations

import math

import numpy as np
from stagehil.jit import kernel

from stagehil.errors import ParameterError
from stagehil.numerics.plant import DiscreteSecondOrder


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


def resonance_notch(plant: DiscreteSecondOrder, damping: float, dt_s: float):
    r"""``(notch, shaped)``: the coefficients ``(a1, a2, d1, d2, k)`` of
    :math:`N = k\,a / a_d` (``notch_damping`` above) that give ``plant``'s resonance the
    damping ``damping``, and the plant the law then drives, :math:`k\,b / a_d`."""
    poles = np.roots([1.0, plant.a1, plant.a2])
    if abs(poles[0].imag) < 1e-12:
        raise ParameterError("notch_damping: the stage's dynamics have no resonance to notch (real poles); set it to 0")
    s_pole = np.log(poles[0]) / dt_s  # the continuous pole the discrete one samples
    wn = abs(s_pole)
    damped = np.exp(dt_s * wn * complex(-damping, math.sqrt(max(1.0 - damping * damping, 0.0))))
    if damping >= 1.0:  # the critically damped double pole
        damped = complex(math.exp(-wn * dt_s), 0.0)
    d1, d2 = -2.0 * damped.real, abs(damped) ** 2
    k = (1.0 + d1 + d2) / (1.0 + plant.a1 + plant.a2)
    shaped = DiscreteSecondOrder(d1, d2, k * plant.b0, k * plant.b1)
    return (plant.a1, plant.a2, d1, d2, k), shaped


def nominal_theta(plant: DiscreteSecondOrder, c1: float, c2: float) -> tuple[float, float, float, float]:
    """Initial estimates from the nominal plant in the paper's form (one b tap, two delays)."""
    paper = plant.paper_form()
    return diophantine(paper.a1, paper.a2, paper.b1, c1, c2)


# ---------------------------------------------------------------------------------------------
# The law's state: one float64 vector, so that a compiled controller step unboxes one array.
# Settings first (written at construction, the live-safe gains by ``set_params``), then the
# estimates and histories. ``SurfaceLaw`` exposes every slot as an attribute of its name.

_SLOTS = (
    # settings
    "c1", "c2", "kappa", "gamma", "mu", "dead_zone", "g0_min", "g0_max",
    "adapt", "bias", "decorrelate", "leakage", "bias_gain", "zoh_beta",
    "observer_gain", "observer_offset_gain", "pa1", "pa2", "pb",
    "f0_nom", "f1_nom", "g0_nom", "g1_nom",
    "notch", "na1", "na2", "nd1", "nd2", "nk",  # the notch: a(z), a_d(z) and its gain
    # estimates and histories
    "f0", "f1", "g0", "g1", "d",
    "y1", "y2", "y3",  # y(k-1), y(k-2), y(k-3)
    "h1", "h2", "h3",  # H(k-1), H(k-2), H(k-3) (H-bar when zoh_beta > 0)
    "yd1", "yd2", "sigma", "error",
    "h_raw",  # the last H(k) itself
    "q1", "q2",  # the position the law uses, q(k-1), q(k-2) (y itself without the observer)
    "off",  # the observer's position offset
    "hbar_des", "primed",
    "nv1", "nv2", "nh1", "nh2",  # the notch's past inputs v and outputs h
)
(C1, C2, KAPPA, GAMMA, MU, DEAD_ZONE, G0_MIN, G0_MAX, ADAPT, BIAS, DECORRELATE, LEAKAGE, BIAS_GAIN,
 ZOH_BETA, OBS_GAIN, OBS_OFF_GAIN, PA1, PA2, PB, F0_NOM, F1_NOM, G0_NOM, G1_NOM,
 NOTCH, NA1, NA2, ND1, ND2, NK,
 F0, F1, G0, G1, D, Y1, Y2, Y3, H1, H2, H3, YD1, YD2, SIGMA, ERROR, H_RAW, Q1, Q2, OFF,
 HBAR_DES, PRIMED, NV1, NV2, NH1, NH2) = range(len(_SLOTS))
N_SLOTS = len(_SLOTS)
_FLAGS = frozenset({"adapt", "bias", "decorrelate", "notch", "primed"})


@kernel
def law_reset(s):
    """Estimates back to nominal, histories to zero, not primed."""
    s[F0], s[F1], s[G0], s[G1] = s[F0_NOM], s[F1_NOM], s[G0_NOM], s[G1_NOM]
    for i in range(D, N_SLOTS):
        s[i] = 0.0


@kernel
def law_prime(s, y, h, yd):
    """Fill the histories as if the loop had been at rest at (y, h, yd)."""
    s[Y1] = s[Y2] = s[Y3] = y
    s[H1] = s[H2] = s[H3] = h
    s[Q1] = s[Q2] = y
    s[OFF] = y - h
    s[H_RAW] = s[HBAR_DES] = h
    s[NV1] = s[NV2] = s[NH1] = s[NH2] = h  # at rest v = h (N has unit DC gain)
    s[YD1] = s[YD2] = yd
    s[PRIMED] = 1.0


@kernel
def law_observe(s, y, yd):
    """New measurement y(k) and setpoint yd(k): estimator update (eqs 17-22) and sigma(k)."""
    if s[PRIMED] == 0.0:
        law_prime(s, y, 0.0, yd)
    c1, c2 = s[C1], s[C2]
    cy = y + c1 * s[Y1] + c2 * s[Y2]
    y2, y3, h2, h3 = s[Y2], s[Y3], s[H2], s[H3]
    err = cy - (s[F0] * y2 + s[F1] * y3 + s[G0] * h2 + s[G1] * h3 + s[D])
    s[ERROR] = err
    if s[ADAPT] != 0.0 and abs(err) > s[DEAD_ZONE]:
        decorrelate = s[DECORRELATE] != 0.0
        if decorrelate:
            # theta' = [f0 + f1, -f1, g0 + g1, -g1] on phi' = [y2, y2 - y3, h2, h2 - h3]
            p0, p1, p2, p3 = y2, y2 - y3, h2, h2 - h3
        else:
            p0, p1, p2, p3 = y2, y3, h2, h3
        norm = s[MU] + p0 * p0 + p1 * p1 + p2 * p2 + p3 * p3 + (1.0 if s[BIAS] != 0.0 else 0.0)
        step = s[GAMMA] * err / norm
        if decorrelate:
            s0 = s[F0] + s[F1] + step * p0
            n1 = -s[F1] + step * p1
            s2 = s[G0] + s[G1] + step * p2
            n3 = -s[G1] + step * p3
            s[F1], s[G1] = -n1, -n3
            s[F0], s[G0] = s0 - s[F1], s2 - s[G1]
        else:
            s[F0] += step * p0
            s[F1] += step * p1
            s[G0] += step * p2
            s[G1] += step * p3
        if s[BIAS] != 0.0:
            s[D] += step
    if s[BIAS_GAIN] != 0.0:
        s[D] += s[BIAS_GAIN] * err
    r = s[LEAKAGE]
    if r != 0.0:
        s[F0] -= r * (s[F0] - s[F0_NOM])
        s[F1] -= r * (s[F1] - s[F1_NOM])
        s[G0] -= r * (s[G0] - s[G0_NOM])
        s[G1] -= r * (s[G1] - s[G1_NOM])
        s[D] -= r * s[D]
    if s[G0] < s[G0_MIN]:  # projection: the law divides by g0
        s[G0] = s[G0_MIN]
    elif s[G0] > s[G0_MAX]:
        s[G0] = s[G0_MAX]
    if s[OBS_GAIN] < 1.0:
        a1, a2 = s[PA1], s[PA2]
        pred = -a1 * s[Q1] - a2 * s[Q2] + s[PB] * s[H2] + (1.0 + a1 + a2) * s[OFF]
        inn = y - pred
        q = pred + s[OBS_GAIN] * inn
        s[OFF] += s[OBS_OFF_GAIN] * inn
    else:
        q = y
    s[SIGMA] = (q - yd) + c1 * (s[Q1] - s[YD1]) + c2 * (s[Q2] - s[YD2])
    s[Y3], s[Y2], s[Y1] = s[Y2], s[Y1], y
    s[Q2], s[Q1] = s[Q1], q
    s[YD2], s[YD1] = s[YD1], yd


@kernel
def law_psi(s, yd0, yd1, yd2):
    """Right-hand side of g0 H(k) = psi(k) (eq 24 with the reaching term's sign derived)."""
    cyd = yd2 + s[C1] * yd1 + s[C2] * yd0
    return cyd - s[F0] * s[Q1] - s[F1] * s[Q2] - s[G1] * s[H1] - s[D] + s[KAPPA] * s[SIGMA]


@kernel
def law_notch(s, v):
    """h(k) = N(z) v(k) for the law's request v(k) (``notch_damping``); v itself without a notch.
    The notch's state advances in ``law_commit``, with the h the guard let through."""
    if s[NOTCH] == 0.0:
        return v
    return s[NK] * (v + s[NA1] * s[NV1] + s[NA2] * s[NV2]) - s[ND1] * s[NH1] - s[ND2] * s[NH2]


@kernel
def law_realize(s, hbar_des):
    """The H(k) to ask for so that the held input the stage sees is ``hbar_des`` (see
    ``zoh_beta``), through the notch where there is one."""
    h = hbar_des + s[ZOH_BETA] * (hbar_des - s[HBAR_DES])
    s[HBAR_DES] = hbar_des
    return law_notch(s, h)


@kernel
def law_commit(s, h):
    """Record H(k), the KP output of the input just chosen (as the law's v, through the
    notch run backwards, where there is one)."""
    if s[NOTCH] != 0.0:
        v = (h + s[ND1] * s[NH1] + s[ND2] * s[NH2]) / s[NK] - s[NA1] * s[NV1] - s[NA2] * s[NV2]
        s[NV2], s[NV1], s[NH2], s[NH1] = s[NV1], v, s[NH1], h
        h = v
    b = s[ZOH_BETA]
    hbar = (1.0 - b) * h + b * s[H_RAW] if b != 0.0 else h
    s[H_RAW] = h
    s[H3], s[H2], s[H1] = s[H2], s[H1], hbar


@kernel
def law_publish(s, tel, h):
    """The adaptive laws' telemetry: f0, f1, g0, g1, d, sigma, eps and H (their ``fields``)."""
    tel[0], tel[1], tel[2], tel[3] = s[F0], s[F1], s[G0], s[G1]
    tel[4], tel[5], tel[6], tel[7] = s[D], s[SIGMA], s[ERROR], h


class _Slot:
    """One named entry of ``SurfaceLaw.s`` as an attribute."""

    def __init__(self, index: int, flag: bool):
        self.index, self.flag = index, flag

    def __get__(self, law, owner=None):
        if law is None:
            return self
        v = law.s[self.index]
        return bool(v) if self.flag else float(v)

    def __set__(self, law, value) -> None:
        law.s[self.index] = float(value)


class SurfaceLaw:
    """Error surface, predictor and estimator state for the two-step-ahead laws.

    Call ``observe(y, yd)`` once per sample with the new measurement, then ``psi(ref)`` for the
    right-hand side of :math:`\\hat g_0 H(k) = \\psi(k)`, then ``commit(h)`` with the KP output the
    chosen input produces. The state is the vector ``s`` (slots named as the attributes); the
    methods are the compiled ``law_*`` kernels, which a controller may also call directly on
    ``s`` from its own compiled step.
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
        notch: tuple[float, float, float, float, float] | None = None,
    ):
        g0_min, g0_max = g0_bounds
        if not 0 < g0_min <= theta0[2] <= g0_max:
            raise ParameterError(
                f"the nominal g0 = {theta0[2]:.4g} must lie inside g0_bounds {g0_bounds}; "
                "widen the bounds or check [plant]"
            )
        self.s = np.zeros(N_SLOTS)
        self.c1, self.c2 = c1, c2
        self.f0_nom, self.f1_nom, self.g0_nom, self.g1_nom = theta0
        self.kappa, self.gamma, self.mu, self.dead_zone = kappa, gamma, mu, dead_zone
        self.g0_min, self.g0_max = g0_min, g0_max
        self.adapt, self.bias, self.decorrelate, self.leakage = adapt, bias, decorrelate, leakage
        self.bias_gain, self.zoh_beta = bias_gain, zoh_beta
        self.observer_gain, self.observer_offset_gain = observer_gain, observer_offset_gain
        self.pa1, self.pa2, self.pb = plant  # nominal a1, a2 and b (paper form) for the observer
        if notch is not None:  # (a1, a2, d1, d2, k) of N = k a / a_d
            self.notch = True
            self.na1, self.na2, self.nd1, self.nd2, self.nk = notch
        self.reset()

    @property
    def theta0(self) -> tuple[float, float, float, float]:
        """The nominal estimates ``(f0, f1, g0, g1)`` (start values and the leakage's target)."""
        return self.f0_nom, self.f1_nom, self.g0_nom, self.g1_nom

    def reset(self) -> None:
        law_reset(self.s)

    def prime(self, y: float, h: float, yd: float) -> None:
        """Fill the histories as if the loop had been at rest at (y, h, yd)."""
        law_prime(self.s, y, h, yd)

    def observe(self, y: float, yd: float) -> None:
        """New measurement y(k) and setpoint yd(k): estimator update (eq 17-22) and sigma(k)."""
        law_observe(self.s, y, yd)

    def psi(self, yd0: float, yd1: float, yd2: float) -> float:
        """Right-hand side of g0 H(k) = psi(k) (eq 24 with the reaching term's sign derived)."""
        return law_psi(self.s, yd0, yd1, yd2)

    def realize(self, hbar_des: float) -> float:
        """The H(k) to ask for so that the held input the stage sees is ``hbar_des`` (see ``zoh_beta``)."""
        return law_realize(self.s, hbar_des)

    def commit(self, h: float) -> None:
        """Record H(k), the KP output of the input just chosen."""
        law_commit(self.s, h)


for _i, _name in enumerate(_SLOTS):
    setattr(SurfaceLaw, _name, _Slot(_i, _name in _FLAGS))
del _i, _name
