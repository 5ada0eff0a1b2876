r"""Physics of the simulated piezo stage: hysteresis, creep and the mechanical resonance.

The chain, one loop period ``dt`` at a time, with the piezo voltage ``u`` (V) held::

    x = u / u_max_v  ->  hysteresis H[x] (normalised, full-stroke range 1)
      ->  h = gain_um_per_v * u_max_v * H  (um)  ->  creep  ->  resonance  ->  y (um)

This is the "truth" the KP identification and the controllers are tested against, so its
hysteresis is deliberately *not* a KP operator: the default is a classical Preisach model
with a smooth density evaluated exactly through its memory staircase, and a Bouc-Wen
differential model is the alternative. Nothing here knows about DAQ volts, converters or
noise (see ``driver``); everything is deterministic.

The per-sample recursions are compiled (numba) kernels over one float64 state vector per
object (``state``), with named slots, so the simulated stage costs the 10 kHz loop well under
a microsecond per period; the classes hold the state and document the mathematics, and the
driver calls the same kernels. They are the only implementation.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Protocol

import numpy as np
from stagehil.jit import kernel

from stagehil.errors import ParameterError
from stagehil.numerics.plant import resonance_state_space
from stagehil.numerics.validate import finite_array, finite_scalar

from stagehil_sim.options import SimOptions

#: Cells per axis of the Everett table over the normalised Preisach plane [0, 1]^2.
EVERETT_GRID = 400
#: Most reversal points the Preisach memory keeps (see ``PreisachHysteresis``).
MAX_MEMORY = 64
#: Creep relaxation modes, one per decade (s): log-type creep from ~10 ms to ~100 s.
CREEP_TIME_CONSTANTS_S = (0.01, 0.1, 1.0, 10.0, 100.0)


class Hysteresis(Protocol):
    """A rate-independent hysteresis of the normalised input ``x`` in [0, 1]."""

    def reset(self) -> None:
        """Back to the virgin state at ``x = 0``, output 0."""

    def step(self, x: float) -> float:
        """Output after the input moved (monotonically) from its last value to ``x``."""


# --------------------------------------------------------------------------------------------
# Preisach
# --------------------------------------------------------------------------------------------


def preisach_cells(width_scale: float, asymmetry: float, grid: int = EVERETT_GRID) -> np.ndarray:
    r"""Density mass of each cell of the Preisach half-plane :math:`\beta \le \alpha`.

    .. math::  \mu(\alpha, \beta) = e^{-(\alpha - \beta)/s}\,\bigl(1 + a(\alpha + \beta - 1)\bigr)

    with up-switching threshold :math:`\alpha`, down-switching threshold :math:`\beta`, both in
    [0, 1], width scale ``s`` and asymmetry ``a`` (|a| < 1 keeps :math:`\mu > 0`). Small ``s``
    concentrates the relays near the diagonal (a narrow loop), large ``s`` spreads them.
    Returns ``W`` of shape ``(grid, grid)``, ``W[p, q]`` = mass of the cell with alpha in
    ``[p, p+1]/grid`` and beta in ``[q, q+1]/grid``: midpoint rule below the diagonal, the
    centroid of the lower triangle on it (half a cell), zero above it.
    """
    h = 1.0 / grid
    centre = (np.arange(grid) + 0.5) * h
    alpha, beta = np.meshgrid(centre, centre, indexing="ij")
    # The diagonal cells keep only their lower triangle, centroid (p + 2/3, p + 1/3) h.
    diag = np.arange(grid)
    alpha[diag, diag] += h / 6.0
    beta[diag, diag] -= h / 6.0
    spread = np.maximum(alpha - beta, 0.0)  # above the diagonal the mass is zeroed below
    mass = np.exp(-spread / width_scale) * (1.0 + asymmetry * (alpha + beta - 1.0)) * (h * h)
    mass[diag, diag] *= 0.5
    return np.tril(mass)


def everett_table(cells: np.ndarray) -> np.ndarray:
    r"""Everett function on the grid nodes, normalised to the full-stroke output.

    .. math::  T(a, b) = \iint_{b \le \beta \le \alpha \le a} \mu \, d\alpha\, d\beta

    ``E[i, j] = T(i/grid, j/grid)`` (zero for ``j >= i``), divided by ``T(1, 0)`` so that the
    output after a full stroke is 1.
    """
    grid = cells.shape[0]
    table = np.zeros((grid + 1, grid + 1))
    below = np.cumsum(cells, axis=0)  # sum over alpha cells p' <= p
    table[1:, :grid] = np.cumsum(below[:, ::-1], axis=1)[:, ::-1]  # and over beta cells q' >= q
    return table / table[grid, 0]


def preisach_major_loop_width(cells: np.ndarray) -> float:
    r"""Major-loop width at full stroke, as a fraction of the output range.

    From the virgin state the ascending branch is :math:`A(x) = T(x, 0)`; after reaching 1 the
    descending branch is :math:`D(x) = T(1, 0) - T(1, x)`. The width is
    :math:`\max_x (D - A) / T(1, 0)`. The implemented output is piecewise linear in ``x``
    between grid nodes along both branches, so the maximum over the nodes is exact.
    """
    ascending = np.concatenate(([0.0], np.cumsum(cells.sum(axis=1))))  # T(x_i, 0)
    from_top = np.concatenate((np.cumsum(cells.sum(axis=0)[::-1])[::-1], [0.0]))  # T(1, x_i)
    total = ascending[-1]
    return float(np.max(total - from_top - ascending) / total)


@lru_cache(maxsize=8)
def _calibrated_everett(width_frac: float, asymmetry: float, grid: int) -> tuple[float, np.ndarray, np.ndarray]:
    """Width scale ``s`` giving the requested major-loop width, the table (flat, read-only,
    shared by every model with these parameters) and its diagonal cells' values."""

    def excess(s: float) -> float:
        return preisach_major_loop_width(preisach_cells(s, asymmetry, grid)) - width_frac

    from scipy.optimize import brentq  # here, not at import: a driver's import should stay cheap

    scale = brentq(excess, 1e-3, 1e3, xtol=1e-9, rtol=1e-10)
    table = everett_table(preisach_cells(scale, asymmetry, grid))
    diag = np.array([table[i + 1, i] for i in range(grid)])
    flat = np.ascontiguousarray(table.ravel())
    flat.flags.writeable = False
    return scale, flat, diag


# --------------------------------------------------------------------------------------------
# Compiled kernels. Every hysteresis keeps its state in a vector ``hs`` whose first slots are
# common (kind, last input, last output); the Preisach model also reads its Everett table.

H_KIND, H_X, H_Y = 0, 1, 2
KIND_PREISACH, KIND_BOUC_WEN, KIND_NONE = 0, 1, 2
# Preisach: direction, staircase length m, grid, then the staircase (extrema and running sums,
# MEMORY_CAP each) and the diagonal cells' Everett values (grid).
P_RISING, P_M, P_GRID, P_HEAD = 3, 4, 5, 6
MEMORY_CAP = MAX_MEMORY + 1  # one reversal more than kept, before the innermost pair goes
# Bouc-Wen: the internal variable h and the scaled coefficients.
BW_H, BW_A, BW_BETA, BW_GAMMA, BW_N, BW_PER_RANGE, BW_SIZE = 3, 4, 5, 6, 7, 8, 9
BW_MAX_STEP = 1e-3


@kernel
def _everett(hs, table, a, b):
    """Normalised Everett function T(a, b), 1 >= a >= b >= 0: bilinear off the diagonal, linear
    on the lower triangle of a diagonal cell (so T(a, a) = 0 exactly)."""
    n = int(hs[P_GRID])
    fa = a * n
    i = int(fa)
    if i >= n:
        i = n - 1
    ta = fa - i
    fb = b * n
    j = int(fb)
    if j >= n:
        j = n - 1
    tb = fb - j
    if i == j:
        return (ta - tb) * hs[P_HEAD + 2 * MEMORY_CAP + i]
    k = i * (n + 1) + j
    e00 = table[k]
    e01 = table[k + 1]
    lower = e00 + ta * (table[k + n + 1] - e00)
    upper = e01 + ta * (table[k + n + 2] - e01)
    return lower + tb * (upper - lower)


@kernel
def _preisach_reset(hs):
    hs[H_X] = 0.0
    hs[H_Y] = 0.0
    hs[P_RISING] = 1.0
    hs[P_M] = 1.0
    hs[P_HEAD] = 0.0  # the staircase starts at the minimum 0 ...
    hs[P_HEAD + MEMORY_CAP] = 0.0  # ... with nothing summed


@kernel
def _preisach_step(hs, table, x):
    """See ``PreisachHysteresis``: extrema at ``hs[E:E+m]``, running sums at ``hs[S:S+m]``."""
    last = hs[H_X]
    if x == last:
        return hs[H_Y]
    e = P_HEAD
    sm = P_HEAD + MEMORY_CAP
    m = int(hs[P_M])
    rising = hs[P_RISING] != 0.0
    if rising and x < last:  # reversal at a maximum
        hs[sm + m] = hs[sm + m - 1] + _everett(hs, table, last, hs[e + m - 1])
        hs[e + m] = last
        m += 1
        rising = False
    elif not rising and x > last:  # reversal at a minimum
        hs[sm + m] = hs[sm + m - 1] - _everett(hs, table, hs[e + m - 1], last)
        hs[e + m] = last
        m += 1
        rising = True
    if m > MAX_MEMORY:  # forget the pair just before the latest reversal point, re-sum that point
        hs[e + m - 3] = hs[e + m - 1]
        m -= 2
        start, end = hs[e + m - 2], hs[e + m - 1]
        if end > start:
            hs[sm + m - 1] = hs[sm + m - 2] + _everett(hs, table, end, start)
        else:
            hs[sm + m - 1] = hs[sm + m - 2] - _everett(hs, table, start, end)
    if rising:
        while m > 1 and x >= hs[e + m - 2]:  # wipe out the passed maximum
            m -= 2
        y = hs[sm + m - 1] + _everett(hs, table, x, hs[e + m - 1])
    else:
        while m > 1 and x <= hs[e + m - 2]:  # wipe out the passed minimum
            m -= 2
        if m == 0:  # fell back to 0 from the staircase's floor: the virgin state
            _preisach_reset(hs)
            return 0.0
        y = hs[sm + m - 1] - _everett(hs, table, hs[e + m - 1], x)
    hs[P_M] = m
    hs[P_RISING] = 1.0 if rising else 0.0
    hs[H_X] = x
    hs[H_Y] = y
    return y


@kernel
def _bouc_wen_step(hs, x):
    """See ``BoucWenHysteresis``: Euler sub-steps of at most ``BW_MAX_STEP``."""
    dx = x - hs[H_X]
    if dx != 0.0:
        substeps = int(abs(dx) / BW_MAX_STEP) + 1
        d = dx / substeps
        a, beta, gamma, n1 = hs[BW_A] * d, hs[BW_BETA] * abs(d), hs[BW_GAMMA] * d, hs[BW_N] - 1.0
        h = hs[BW_H]
        for _ in range(substeps):
            power = abs(h) ** n1
            h += a - (beta * h + gamma * abs(h)) * power
        hs[BW_H] = h
        hs[H_X] = x
    return (x - hs[BW_H]) * hs[BW_PER_RANGE]


@kernel
def hysteresis_step(hs, table, x):
    """Normalised output after the input moved (monotonically) from its last value to x in [0, 1]."""
    kind = int(hs[H_KIND])
    if kind == KIND_PREISACH:
        return _preisach_step(hs, table, x)
    if kind == KIND_BOUC_WEN:
        return _bouc_wen_step(hs, x)
    return x


_NO_TABLE = np.zeros(1)  # the table argument of the hysteresis models that have none


class PreisachHysteresis:
    r"""Classical Preisach model with a smooth density, evaluated exactly through its memory.

    Relays have up-switching threshold :math:`\alpha \ge` down-switching threshold
    :math:`\beta`, output 0 or 1, and are all off at rest (``x = 0``). The state is the memory
    staircase: the alternating dominant extrema ``m0 = 0, M1, m1, M2, ...`` (maxima
    decreasing, minima increasing). The output is a sum of Everett triangles, one per
    monotone segment of the staircase followed by the current segment to ``x``:

    .. math::  H(x) = \sum_k \bigl[T(M_k, m_{k-1}) - T(M_k, m_k)\bigr]
               \;\pm\; T(\cdot,\cdot)_{\text{current}}

    a rising segment from ``m`` to ``x`` adding :math:`T(x, m)`, a falling one from ``M`` to
    ``x`` subtracting :math:`T(M, x)`. Running sums of the stored segments are kept, so a step
    costs one Everett look-up (two at a reversal). Wiping-out: passing an earlier maximum
    (rising) or minimum (falling) erases that extremum and the one after it, so returning to
    a reversal point restores its output exactly (bit for bit, on any machine: the same stored
    running sum and the same look-up as when the point was first reached). Should nested
    reversals ever fill ``MAX_MEMORY`` entries, the innermost stored pair is dropped (a loss
    of memory of a minor loop that small).

    ``T`` is interpolated in an ``EVERETT_GRID`` x ``EVERETT_GRID`` table over the
    normalised plane: bilinearly off the diagonal, linearly on the lower triangle of a
    diagonal cell, so that :math:`T(a, a) = 0` exactly (no jump at a reversal) and ``T`` stays
    continuous and monotone (rising in ``a``, falling in ``b``). The width scale ``s`` of the
    density (``preisach_cells``) is solved for with ``brentq`` so that the major loop at full
    stroke has width ``width_frac`` of the output range.

    Parameters
    ----------
    width_frac : major-loop width at full stroke, as a fraction of the output range (0.12).
    asymmetry : density tilt ``a`` along alpha + beta, |a| < 1.
    grid : cells per axis of the Everett table.
    """

    def __init__(self, width_frac: float, asymmetry: float = 0.0, *, grid: int = EVERETT_GRID) -> None:
        self.width_scale, self.table, diag = _calibrated_everett(float(width_frac), float(asymmetry), grid)
        self.state = np.zeros(P_HEAD + 2 * MEMORY_CAP + grid)
        self.state[H_KIND] = KIND_PREISACH
        self.state[P_GRID] = grid
        self.state[P_HEAD + 2 * MEMORY_CAP :] = diag
        self.reset()

    def reset(self) -> None:
        _preisach_reset(self.state)

    @property
    def memory(self) -> tuple[float, ...]:
        """The stored reversal points (normalised input), oldest first, starting with 0."""
        m = int(self.state[P_M])
        return tuple(self.state[P_HEAD : P_HEAD + m].tolist())

    def everett(self, a: float, b: float) -> float:
        """Normalised Everett function ``T(a, b)`` for ``1 >= a >= b >= 0``."""
        return _everett(self.state, self.table, a, b)

    def step(self, x: float) -> float:
        """Output (0..1) after the input moved monotonically from its last value to ``x`` in [0, 1]."""
        return _preisach_step(self.state, self.table, _unit_input(x))


def _unit_input(x: float) -> float:
    """``x`` as a float in [0, 1]; anything else is a ``ParameterError`` (the kernels index with it)."""
    x = finite_scalar("x", x)
    if not 0.0 <= x <= 1.0:
        raise ParameterError(f"the normalised hysteresis input must lie in [0, 1], got {x}")
    return x


# --------------------------------------------------------------------------------------------
# Bouc-Wen and linear
# --------------------------------------------------------------------------------------------


class BoucWenHysteresis:
    r"""Rate-independent Bouc-Wen hysteresis in normalised units.

    .. math::  \Delta h = A\,\Delta x - \beta\,|\Delta x|\,h\,|h|^{n-1} - \gamma\,\Delta x\,|h|^n,
               \qquad H = (x - h) / r

    an explicit Euler step of :math:`dh/dx` per input change, sub-stepped so that no step
    exceeds ``MAX_STEP`` (a large jump is integrated as accurately as a slow ramp). ``r`` is
    the output range of the settled major loop (full-stroke triangles from the virgin
    state), so the full-stroke range of ``H`` is 1. The defaults (A, beta, gamma, n) =
    (0.29, 2.0, 1.0, 1.0) give a measured major-loop width of 12.0 % of the range
    (``major_loop``); unlike the Preisach model the settled loop does not close at the
    origin: at ``x = 0`` the output stays at about 10 % of the range.
    """

    MAX_STEP = BW_MAX_STEP
    table = _NO_TABLE

    def __init__(self, a: float, beta: float, gamma: float, n: float) -> None:
        self.state = np.zeros(BW_SIZE)
        st = self.state
        st[H_KIND] = KIND_BOUC_WEN
        st[BW_A], st[BW_BETA], st[BW_GAMMA], st[BW_N] = float(a), float(beta), float(gamma), float(n)
        st[BW_PER_RANGE] = 1.0
        _, output_range = major_loop(self)
        st[BW_PER_RANGE] = 1.0 / output_range
        self.reset()

    def reset(self) -> None:
        self.state[H_X] = 0.0
        self.state[BW_H] = 0.0

    def step(self, x: float) -> float:
        """Normalised output after the input moved from its last value to ``x`` in [0, 1]."""
        return _bouc_wen_step(self.state, _unit_input(x))


class NoHysteresis:
    """Linear actuator: ``H = x``."""

    table = _NO_TABLE

    def __init__(self) -> None:
        self.state = np.zeros(H_Y + 1)  # the common slots only
        self.state[H_KIND] = KIND_NONE

    def reset(self) -> None:
        """Stateless."""

    def step(self, x: float) -> float:
        return _unit_input(x)


def major_loop(hysteresis: Hysteresis, *, points: int = 2000, cycles: int = 3) -> tuple[float, float]:
    """Width (fraction of the range) and output range of the settled full-stroke loop.

    Drives ``cycles`` triangles 0 -> 1 -> 0 from the virgin state, sampled at ``points + 1``
    levels, and measures the last one: width ``max_x (descending - ascending) / range``.
    The hysteresis is reset before and after.
    """
    levels = np.linspace(0.0, 1.0, points + 1).tolist()
    hysteresis.reset()
    for _ in range(cycles):
        ascending = np.array([hysteresis.step(x) for x in levels])
        descending = np.array([hysteresis.step(x) for x in reversed(levels)])[::-1]
    hysteresis.reset()
    both = np.concatenate((ascending, descending))
    output_range = float(both.max() - both.min())
    return float(np.max(descending - ascending)) / output_range, output_range


def make_hysteresis(kind: str, *, hysteresis_pct: float, asymmetry: float, bw_a: float, bw_beta: float,
                    bw_gamma: float, bw_n: float) -> Hysteresis:
    """The hysteresis named by the option ``hysteresis``: "preisach", "bouc-wen" or "none"."""
    if kind == "preisach":
        return PreisachHysteresis(hysteresis_pct / 100.0, asymmetry)
    if kind == "bouc-wen":
        return BoucWenHysteresis(bw_a, bw_beta, bw_gamma, bw_n)
    if kind == "none":
        return NoHysteresis()
    raise ParameterError(f"unknown hysteresis {kind!r}; use 'preisach', 'bouc-wen' or 'none'")


# --------------------------------------------------------------------------------------------
# The whole stage
# --------------------------------------------------------------------------------------------


class StagePhysics:
    r"""Piezo stage: hysteresis, then creep, then the mechanical resonance.

    Creep (log type). With weight :math:`c` = ``creep_pct_per_decade`` / 100 and one
    relaxation mode per decade (``CREEP_TIME_CONSTANTS_S``, :math:`K` = 5 modes),

    .. math::  x_c = (1 - cK)\,h + c \sum_k z_k, \qquad
               z_k \leftarrow h + (z_k - h)\,e^{-dt/\tau_k}

    (exact for ``h`` held over a period; the resonance sees :math:`x_c` at the start of the
    period). After a step in ``h`` each mode adds about ``c`` h during the decade around its
    time constant, so the output rises by about ``c`` per decade of time from ~10 ms to
    ~100 s, starting at :math:`(1 - cK)\,h` and settling at ``h``: the static gain is
    unchanged, and a periodic input sees a gain lower by about ``c`` per mode slower than it.

    Resonance. ``stagehil.numerics.plant.resonance_state_space`` (exact ZOH of the unit-gain
    second-order system): :math:`[y, \dot y](k+1) = A_d [y, \dot y](k) + B_d x_c(k)`.

    Parameters
    ----------
    options : a ``SimOptions`` (only its physical fields are used).
    dt_s : the period (s) for which the input is held per ``step``; the resonance must lie
        below the Nyquist frequency ``0.5 / dt_s`` (``ParameterError`` otherwise).
    """

    def __init__(self, options: SimOptions, dt_s: float) -> None:
        self.dt_s = finite_scalar("dt_s", dt_s)
        ad, bd, _ = resonance_state_space(options.resonance_hz, options.damping_ratio, self.dt_s)
        self.hysteresis = make_hysteresis(
            options.hysteresis,
            hysteresis_pct=options.hysteresis_pct,
            asymmetry=options.asymmetry,
            bw_a=options.bw_a,
            bw_beta=options.bw_beta,
            bw_gamma=options.bw_gamma,
            bw_n=options.bw_n,
        )
        creep_weight = options.creep_pct_per_decade / 100.0
        taus = CREEP_TIME_CONSTANTS_S if creep_weight > 0.0 else ()
        st = self.state = np.zeros(S_HEAD + 2 * len(taus))
        (st[S_A00], st[S_A01]), (st[S_A10], st[S_A11]) = ad.tolist()
        st[S_B0], st[S_B1] = bd.tolist()
        st[S_PER_U_MAX] = 1.0 / options.u_max_v
        st[S_STROKE] = options.gain_um_per_v * options.u_max_v
        st[S_CREEP_W] = creep_weight
        st[S_CREEP_DIRECT] = 1.0 - creep_weight * len(taus)
        st[S_MODES] = len(taus)
        st[S_HEAD : S_HEAD + len(taus)] = [math.exp(-self.dt_s / tau) for tau in taus]
        self.reset()

    def reset(self) -> None:
        """Back to rest: zero volts since forever, everything at 0."""
        self.hysteresis.reset()
        st = self.state
        n = int(st[S_MODES])
        st[S_HEAD + n :] = 0.0
        st[S_Y] = st[S_V] = 0.0

    @property
    def position_um(self) -> float:
        """True position (um) after the last ``step``."""
        return float(self.state[S_Y])

    def step(self, u_piezo_v: float) -> float:
        """True position (um) one period after applying ``u_piezo_v`` (clipped to 0..u_max_v)."""
        return physics_step(self.state, self.hysteresis.state, self.hysteresis.table, finite_scalar("u_piezo_v", u_piezo_v))

    def run(self, u_piezo_v) -> np.ndarray:
        """Positions (um) for a sequence of piezo voltages, one ``step`` each, from the current state."""
        u = finite_array("u_piezo_v", u_piezo_v)
        return np.array([self.step(value) for value in u.tolist()])


# The stage's state vector: the resonance's ZOH matrices, the scalings, the creep, [y, y'],
# then the creep modes' decays and their states (S_MODES of each).
(S_A00, S_A01, S_A10, S_A11, S_B0, S_B1, S_PER_U_MAX, S_STROKE, S_CREEP_W, S_CREEP_DIRECT, S_MODES,
 S_Y, S_V, S_HEAD) = range(14)


@kernel
def physics_step(st, hs, table, u_piezo_v):
    """``StagePhysics.step`` on the state vectors: hysteresis, creep, resonance, one period."""
    x = u_piezo_v * st[S_PER_U_MAX]
    if not x > 0.0:  # also a NaN, which the kernels must never index with
        x = 0.0
    elif x > 1.0:
        x = 1.0
    h = hysteresis_step(hs, table, x) * st[S_STROKE]
    n = int(st[S_MODES])
    total = 0.0
    for i in range(n):
        total += st[S_HEAD + n + i]
    drive = st[S_CREEP_DIRECT] * h + st[S_CREEP_W] * total
    for i in range(n):
        z = S_HEAD + n + i
        st[z] = h + (st[z] - h) * st[S_HEAD + i]
    y = st[S_Y]
    v = st[S_V]
    y_next = st[S_A00] * y + st[S_A01] * v + st[S_B0] * drive
    st[S_V] = st[S_A10] * y + st[S_A11] * v + st[S_B1] * drive
    st[S_Y] = y_next
    return y_next
