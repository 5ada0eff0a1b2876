r"""Physics of the simulated piezo stage: hysteresis, creep and the mechanical resonance.

The chain, one loop period ``dt`` at a time, with the piezo voltage ``u`` (V) held::

    x = u / u_max_v  ->  hysteresis H[x] (normalised, full-stroke range 1)
      ->  h = gain_um_per_v * u_max_v * H  (um)  ->  creep  ->  resonance  ->  y (um)

This is the "truth" the KP identification and the controllers are tested against, so its
hysteresis is deliberately *not* a KP operator: the default is a classical Preisach model
with a smooth density evaluated exactly through its memory staircase, and a Bouc-Wen
differential model is the alternative. Nothing here knows about DAQ volts, converters or
noise (see ``driver``); everything is deterministic. The per-sample ``step`` methods use
plain Python floats, which beat numpy scalars by far for this kind of scalar recursion.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Protocol

import numpy as np
from scipy.optimize import brentq

from stagehil.errors import ParameterError
from stagehil.plant import resonance_state_space
from stagehil.validate import finite_array, finite_scalar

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
def _calibrated_everett(width_frac: float, asymmetry: float, grid: int) -> tuple[float, list[float], list[float]]:
    """Width scale ``s`` giving the requested major-loop width, and the table as flat lists."""

    def excess(s: float) -> float:
        return preisach_major_loop_width(preisach_cells(s, asymmetry, grid)) - width_frac

    scale = brentq(excess, 1e-3, 1e3, xtol=1e-9, rtol=1e-10)
    table = everett_table(preisach_cells(scale, asymmetry, grid))
    diag = [float(table[i + 1, i]) for i in range(grid)]
    return scale, table.ravel().tolist(), diag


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
    a reversal point restores its output exactly (bit for bit). Should nested reversals ever
    fill ``MAX_MEMORY`` entries, the innermost stored pair is dropped (a loss of memory of a
    minor loop that small).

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
        self.width_scale, self._table, self._diag = _calibrated_everett(float(width_frac), float(asymmetry), grid)
        self._grid = grid
        self.reset()

    def reset(self) -> None:
        self._extrema = [0.0]  # memory staircase, ends with the latest reversal point
        self._sums = [0.0]  # output contributed by the staircase up to each extremum
        self._rising = True
        self._x = 0.0
        self._y = 0.0

    @property
    def memory(self) -> tuple[float, ...]:
        """The stored reversal points (normalised input), oldest first, starting with 0."""
        return tuple(self._extrema)

    def everett(self, a: float, b: float) -> float:
        """Normalised Everett function ``T(a, b)`` for ``1 >= a >= b >= 0``."""
        n = self._grid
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
            return (ta - tb) * self._diag[i]
        table = self._table
        k = i * (n + 1) + j
        e00 = table[k]
        e01 = table[k + 1]
        lower = e00 + ta * (table[k + n + 1] - e00)
        upper = e01 + ta * (table[k + n + 2] - e01)
        return lower + tb * (upper - lower)

    def step(self, x: float) -> float:
        """Output (0..1) after the input moved monotonically from its last value to ``x`` in [0, 1]."""
        last = self._x
        if x == last:
            return self._y
        extrema = self._extrema
        sums = self._sums
        if self._rising and x < last:  # reversal at a maximum
            sums.append(sums[-1] + self.everett(last, extrema[-1]))
            extrema.append(last)
            self._rising = False
        elif not self._rising and x > last:  # reversal at a minimum
            sums.append(sums[-1] - self.everett(extrema[-1], last))
            extrema.append(last)
            self._rising = True
        if len(extrema) > MAX_MEMORY:
            self._forget_innermost()
        if self._rising:
            while len(extrema) > 1 and x >= extrema[-2]:  # wipe out the passed maximum
                del extrema[-2:], sums[-2:]
            y = sums[-1] + self.everett(x, extrema[-1])
        else:
            while len(extrema) > 1 and x <= extrema[-2]:  # wipe out the passed minimum
                del extrema[-2:], sums[-2:]
            if extrema:
                y = sums[-1] - self.everett(extrema[-1], x)
            else:  # fell back to 0 from the staircase's floor: the virgin state
                self.reset()
                return 0.0
        self._x = x
        self._y = y
        return y

    def _forget_innermost(self) -> None:
        """Drop the stored pair just before the latest reversal point and re-sum that point."""
        extrema = self._extrema
        sums = self._sums
        del extrema[-3:-1], sums[-3:-1]
        start, end = extrema[-2], extrema[-1]
        if end > start:
            sums[-1] = sums[-2] + self.everett(end, start)
        else:
            sums[-1] = sums[-2] - self.everett(start, end)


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

    MAX_STEP = 1e-3

    def __init__(self, a: float, beta: float, gamma: float, n: float) -> None:
        self._a = float(a)
        self._beta = float(beta)
        self._gamma = float(gamma)
        self._n = float(n)
        self._per_range = 1.0
        _, output_range = major_loop(self)
        self._per_range = 1.0 / output_range
        self.reset()

    def reset(self) -> None:
        self._x = 0.0
        self._h = 0.0

    def step(self, x: float) -> float:
        """Normalised output after the input moved from its last value to ``x`` in [0, 1]."""
        dx = x - self._x
        if dx != 0.0:
            substeps = int(abs(dx) / self.MAX_STEP) + 1
            d = dx / substeps
            a, beta, gamma, n1 = self._a * d, self._beta * abs(d), self._gamma * d, self._n - 1.0
            h = self._h
            for _ in range(substeps):
                power = abs(h) ** n1
                h += a - (beta * h + gamma * abs(h)) * power
            self._h = h
            self._x = x
        return (x - self._h) * self._per_range


class NoHysteresis:
    """Linear actuator: ``H = x``."""

    def reset(self) -> None:
        """Stateless."""

    def step(self, x: float) -> float:
        return x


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

    Resonance. ``stagehil.plant.resonance_state_space`` (exact ZOH of the unit-gain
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
        (self._a00, self._a01), (self._a10, self._a11) = ad.tolist()
        self._b0, self._b1 = bd.tolist()
        self.hysteresis = make_hysteresis(
            options.hysteresis,
            hysteresis_pct=options.hysteresis_pct,
            asymmetry=options.asymmetry,
            bw_a=options.bw_a,
            bw_beta=options.bw_beta,
            bw_gamma=options.bw_gamma,
            bw_n=options.bw_n,
        )
        self._hysteresis_step = self.hysteresis.step
        self._per_u_max = 1.0 / options.u_max_v
        self._stroke_um = options.gain_um_per_v * options.u_max_v
        self._creep_weight = options.creep_pct_per_decade / 100.0
        taus = CREEP_TIME_CONSTANTS_S if self._creep_weight > 0.0 else ()
        self._creep_decay = [math.exp(-self.dt_s / tau) for tau in taus]
        self._creep_direct = 1.0 - self._creep_weight * len(taus)
        self.reset()

    def reset(self) -> None:
        """Back to rest: zero volts since forever, everything at 0."""
        self.hysteresis.reset()
        self._creep_modes = [0.0] * len(self._creep_decay)
        self._y = 0.0
        self._v = 0.0

    @property
    def position_um(self) -> float:
        """True position (um) after the last ``step``."""
        return self._y

    def step(self, u_piezo_v: float) -> float:
        """True position (um) one period after applying ``u_piezo_v`` (clipped to 0..u_max_v).

        Hot path: no argument check (a NaN input raises ``ValueError`` from the hysteresis).
        """
        x = u_piezo_v * self._per_u_max
        if x < 0.0:
            x = 0.0
        elif x > 1.0:
            x = 1.0
        h = self._hysteresis_step(x) * self._stroke_um
        modes = self._creep_modes
        drive = self._creep_direct * h + self._creep_weight * sum(modes)
        for k, decay in enumerate(self._creep_decay):
            modes[k] = h + (modes[k] - h) * decay
        y = self._y
        v = self._v
        self._y = y_next = self._a00 * y + self._a01 * v + self._b0 * drive
        self._v = self._a10 * y + self._a11 * v + self._b1 * drive
        return y_next

    def run(self, u_piezo_v) -> np.ndarray:
        """Positions (um) for a sequence of piezo voltages, one ``step`` each, from the current state."""
        u = finite_array("u_piezo_v", u_piezo_v)
        return np.array([self.step(value) for value in u.tolist()])
