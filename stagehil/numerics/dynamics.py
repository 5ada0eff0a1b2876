r"""The stage's linear dynamics, measured: small-signal multisine, frequency response, parametric fit.

Numeric core (no I/O). `stagehil identify` plays :func:`dynamics_excitation` after the KP
excitation, and :func:`identify_dynamics` turns the measured positions into a
:class:`StageDynamics`, saved in the stage-model file beside the KP weights.

**Excitation.** At a few operating points across the travel the piezo voltage is held (the
noise floor is measured there), then a periodic multisine is played around it: every DFT bin
of an ``N``-sample period from about 2 Hz to 45 % of the loop rate, equal amplitudes,
Schroeder phases (crest factor about 1.7), an RMS of ``amplitude_pct`` of the input range.
Small, so a minor loop of the hysteresis is nearly linear; periodic, so the response has no
leakage and the spread between periods measures the noise bin by bin. The first period of
each point is dropped (transients, the hysteresis closing its minor loop).

**Frequency response.** Per period ``p`` and excited bin ``k``,
:math:`G_p(f_k) = Y_p(f_k)/U(f_k)` (DFTs of the measured positions, after a quadratic trend,
the piezo's creep, is taken out, and of the commanded voltages), averaged over periods, with
its variance :math:`\sigma_k^2 = \mathrm{var}_p(G_p)/P` and the coherence
:math:`\gamma_k^2 = |\bar Y_k|^2 / \overline{|Y_k|^2}`. For a Hammerstein stage (hysteresis,
then linear mechanics) this is the best linear approximation: the mechanics' response times
the hysteresis's small-signal slope at that operating point.

**Parametric model.** The loop reads ``y(k)`` before it writes ``u(k)``, so the measured
response is

.. math::  G(z) = K_j\, z^{-d} \sum_i r_i\, P_i(z), \qquad \sum_i r_i = 1

with :math:`P_i` the exact zero-order-hold discretisation of the unit-gain resonance
:math:`\omega_i^2/(s^2 + 2\zeta_i\omega_i s + \omega_i^2)` (``stagehil.numerics.plant``, the paper's
second-order form eqs 1-3 and one sample of the hold), ``d`` the stage's transport delay in
loop periods (the ``[plant] delay_samples`` of the config) and :math:`K_j` the small-signal
gain at operating point ``j`` (um/V). Fitted by weighted nonlinear least squares
(``scipy.optimize.least_squares``) on the complex logarithm of the ratio model/measurement,
so a decade of frequency or of magnitude counts the same, each bin weighted by
:math:`1/\sqrt{(\sigma_k/|G_k|)^2 + 0.02^2}` (its noise, with a 2 % floor so that no handful
of quiet bins decides the fit). The delay is chosen by the data (every ``d`` from 0 to
``MAX_DELAY`` is fitted, the best kept); so is the number of modes (a second one is kept only
if it lowers the cost by a quarter and lies in the measured band). Why not ARX or a subspace
method: the sampled physics above is exact for a ZOH-driven resonance, has five parameters, and
gives resonance and damping directly; an ARX fit of the same data is biased by the coloured
noise and returns polynomial coefficients that still have to be mapped back.

``fit_pct`` is the usual normalised fit of the band-limited periodic response,
:math:`100\,(1 - \lVert Y - \hat Y\rVert / \lVert Y\rVert)` over the excited bins of all
operating points (Parseval: the same as in the time domain).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from stagehil.errors import ParameterError
from stagehil.numerics.plant import DiscreteSecondOrder, discretize_resonance
from stagehil.numerics.validate import finite_scalar

MAX_DELAY = 10  # transport delays tried, loop periods
F_LO_HZ = 5.0  # lowest frequency fitted (below it: creep and drift)
F_HI_FRAC = 0.45  # highest excited frequency, fraction of the loop rate
WEIGHT_FLOOR = 0.02  # relative error floor of a bin's weight
SECOND_MODE_GAIN = 0.75  # a second mode must bring the cost below this fraction


# -- excitation -----------------------------------------------------------------------------


@dataclass(frozen=True)
class DynamicsPlan:
    """Where in the played signal each operating point's hold and periods are (sample indices
    relative to the start of the dynamics part)."""

    rate_hz: float
    period_samples: int
    periods: int  # measured periods per point (one more is played first and dropped)
    bins: np.ndarray  # excited DFT bins of one period
    u_period_v: np.ndarray  # one period of the multisine, zero mean (piezo V)
    levels_v: tuple[float, ...]
    hold_starts: tuple[int, ...]
    hold_samples: int
    sine_starts: tuple[int, ...]  # first sample of the first *measured* period at each level

    @property
    def frequencies_hz(self) -> np.ndarray:
        return self.bins * (self.rate_hz / self.period_samples)


def binary_period(nbits: int, amplitude: float) -> np.ndarray:
    """One period (``2**nbits - 1`` samples) of a maximum-length binary sequence, +-``amplitude``:
    a perfectly flat spectrum at every bin but DC."""
    from scipy.signal import max_len_seq

    seq, _ = max_len_seq(nbits)
    return amplitude * (2.0 * seq.astype(np.float64) - 1.0)


def dynamics_excitation(
    u_min_v: float,
    u_max_v: float,
    *,
    rate_hz: float,
    start_v: float,
    levels: int = 3,
    amplitude_pct: float = 2.0,
    periods: int = 3,
    slew_v_per_s: float = 200.0,
    hold_s: float = 0.3,
) -> tuple[np.ndarray, DynamicsPlan]:
    """The small-signal excitation: from ``start_v`` ramp to each level, hold, play
    ``periods + 1`` periods of the multisine; finally ramp back to ``u_min_v``.

    Levels are evenly spread over the inner part of ``[u_min_v, u_max_v]`` (25..75 % for
    three). The period is about 1.6 s; ``amplitude_pct`` is the binary signal's amplitude, %
    of the input range.
    """
    lo, hi, rate = finite_scalar("u_min_v", u_min_v), finite_scalar("u_max_v", u_max_v), finite_scalar("rate_hz", rate_hz)
    if not (lo < hi and rate > 0 and levels >= 1 and periods >= 2 and amplitude_pct > 0):
        raise ParameterError("need u_min_v < u_max_v, rate_hz > 0, levels >= 1, periods >= 2, amplitude_pct > 0")
    nbits = int(round(math.log2(1.6 * rate)))
    u_period = binary_period(nbits, amplitude_pct / 100.0 * (hi - lo))
    n = u_period.size
    bins = np.arange(int(math.ceil(F_LO_HZ * n / rate)), int(F_HI_FRAC * n) + 1)
    level_values = tuple(float(v) for v in lo + (hi - lo) * (np.arange(1, levels + 1) / (levels + 1)))
    hold = int(round(hold_s * rate))
    parts, holds, sines = [], [], []
    pos, here = 0, float(start_v)
    for level in level_values:
        ramp = _ramp(here, level, slew_v_per_s, rate)
        parts.append(ramp)
        pos += ramp.size
        holds.append(pos)
        parts.append(np.full(hold, level))
        pos += hold
        sines.append(pos + n)
        parts.append(level + np.tile(u_period, periods + 1))
        pos += n * (periods + 1)
        here = level
    parts.append(_ramp(here, lo, slew_v_per_s, rate))
    plan = DynamicsPlan(rate, n, periods, bins, u_period, level_values, tuple(holds), hold, tuple(sines))
    return np.clip(np.concatenate(parts), lo, hi), plan


def _ramp(a: float, b: float, slew: float, rate: float) -> np.ndarray:
    n = max(1, int(math.ceil(abs(b - a) / slew * rate)))
    return np.linspace(a, b, n + 1)[1:]


# -- frequency response ---------------------------------------------------------------------


@dataclass(frozen=True)
class FrequencyResponse:
    """The measured response at each operating point: ``g[j, k]`` (um/V) at ``f_hz[k]``."""

    f_hz: np.ndarray
    g: np.ndarray  # (levels, bins) complex
    sigma: np.ndarray  # (levels, bins) standard deviation of g
    coherence: np.ndarray  # (levels, bins)
    u_spectrum: np.ndarray  # (bins,) DFT of one period of the input
    noise_um_rms: float
    levels_v: tuple[float, ...]


def detrended_periods(y: np.ndarray, n: int, periods: int, degree: int = 2) -> np.ndarray:
    """``y`` (``periods * n`` samples of a periodic response plus a slow drift) as
    ``(periods, n)`` with a polynomial drift of ``degree`` removed (two alternations of
    periodic mean and trend fit)."""
    t = np.linspace(-1.0, 1.0, y.size)
    trend = np.zeros_like(y)
    for _ in range(3):
        periodic = (y - trend).reshape(periods, n).mean(axis=0)
        resid = y - np.tile(periodic, periods)
        trend = np.polynomial.polynomial.polyval(t, np.polynomial.polynomial.polyfit(t, resid, degree))
    return (y - trend).reshape(periods, n)


GROUP_WIDTH = 0.01  # bins are averaged in groups at most this fraction of their frequency wide


def bin_groups(f_hz: np.ndarray) -> np.ndarray:
    """Start index of each group of adjacent bins no wider than ``GROUP_WIDTH`` of its
    frequency (one bin at least): about a hundred groups per decade, so the fit sees every
    resonance at its resolution and the distant bins' noise averaged."""
    starts, i = [], 0
    while i < f_hz.size:
        starts.append(i)
        j = int(np.searchsorted(f_hz, f_hz[i] * (1.0 + GROUP_WIDTH), side="right"))
        i = max(j, i + 1)
    return np.asarray(starts)


def _grouped(x: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The mean over each group of the last axis."""
    sums = np.add.reduceat(x, starts, axis=-1)
    counts = np.diff(np.append(starts, x.shape[-1]))
    return sums / counts


def estimate_response(y_um: np.ndarray, plan: DynamicsPlan) -> FrequencyResponse:
    """The frequency response from the positions measured during the dynamics excitation
    (``y_um[i]`` read while ``u[i]`` of :func:`dynamics_excitation` was about to be written)."""
    n, p, bins = plan.period_samples, plan.periods, plan.bins
    u_spec = np.fft.rfft(plan.u_period_v)[bins]
    groups = bin_groups(plan.frequencies_hz)
    u_grouped = np.sqrt(_grouped(np.abs(u_spec[None, :]) ** 2, groups)[0])
    gs, sig, coh, noise = [], [], [], []
    for hold0, s0 in zip(plan.hold_starts, plan.sine_starts):
        quiet = y_um[hold0 + plan.hold_samples // 2 : hold0 + plan.hold_samples]
        if quiet.size > 3:
            tt = np.arange(quiet.size)
            noise.append(float(np.std(quiet - np.polyval(np.polyfit(tt, quiet, 1), tt))))
        seg = detrended_periods(np.asarray(y_um[s0 : s0 + n * p], dtype=np.float64), n, p)
        y_spec = _grouped(np.fft.rfft(seg, axis=1)[:, bins] / u_spec, groups) * u_grouped
        g_p = y_spec / u_grouped
        gs.append(g_p.mean(axis=0))
        sig.append(np.sqrt(np.var(g_p, axis=0, ddof=1) / p))
        coh.append(np.abs(y_spec.mean(axis=0)) ** 2 / np.maximum(np.mean(np.abs(y_spec) ** 2, axis=0), 1e-300))
    return FrequencyResponse(
        f_hz=_grouped(plan.frequencies_hz[None, :], groups)[0], g=np.array(gs), sigma=np.array(sig), coherence=np.array(coh), u_spectrum=u_grouped,
        noise_um_rms=float(np.mean(noise)) if noise else math.nan, levels_v=plan.levels_v,
    )


# -- the parametric model -------------------------------------------------------------------


@dataclass(frozen=True)
class Mode:
    resonance_hz: float
    damping_ratio: float
    weight: float = 1.0  # share of the static gain (the weights sum to 1)


@dataclass(frozen=True)
class StageDynamics:
    """The identified linear dynamics: ``G(z) = K z^-d sum_i r_i P_i(z)`` (module docstring)."""

    dc_gain_um_per_v: float
    modes: tuple[Mode, ...]
    delay_samples: int
    fit_pct: float = math.nan
    noise_floor_nm_rms: float = math.nan
    operating_points: tuple[dict[str, float], ...] = ()
    band_hz: tuple[float, float] = (math.nan, math.nan)
    coherence_mean: float = math.nan
    rate_hz: float = math.nan
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def resonance_hz(self) -> float:
        return self.modes[0].resonance_hz

    @property
    def damping_ratio(self) -> float:
        return self.modes[0].damping_ratio

    def plant(self, dt_s: float) -> DiscreteSecondOrder:
        """The first mode as the controllers' nominal plant (unit DC gain, paper eq 2)."""
        return discretize_resonance(self.resonance_hz, self.damping_ratio, dt_s)

    def response(self, f_hz, dt_s: float, *, gain: float | None = None) -> np.ndarray:
        """The model's response ``y/u`` (um/V, measured as the loop sees it) at ``f_hz``."""
        return model_response(np.asarray(f_hz, dtype=np.float64), dt_s, self.modes, self.delay_samples,
                              self.dc_gain_um_per_v if gain is None else gain)

    def as_dict(self) -> dict[str, Any]:
        """The ``dynamics`` of `identify --json` and of the stage-model file."""
        return {
            "resonance_hz": self.resonance_hz,
            "damping_ratio": self.damping_ratio,
            "dc_gain_um_per_v": self.dc_gain_um_per_v,
            "delay_samples": self.delay_samples,
            "fit_pct": self.fit_pct,
            "modes": [{"resonance_hz": m.resonance_hz, "damping_ratio": m.damping_ratio, "weight": m.weight} for m in self.modes],
            "noise_floor_nm_rms": self.noise_floor_nm_rms,
            "operating_points": [dict(p) for p in self.operating_points],
            "band_hz": list(self.band_hz),
            "coherence_mean": self.coherence_mean,
            "rate_hz": self.rate_hz,
            **self.extra,
        }

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> "StageDynamics":
        """From ``as_dict`` output; ``KeyError``/``TypeError``/``ValueError`` on a malformed one."""
        modes = tuple(Mode(float(m["resonance_hz"]), float(m["damping_ratio"]), float(m.get("weight", 1.0)))
                      for m in doc.get("modes") or [{"resonance_hz": doc["resonance_hz"], "damping_ratio": doc["damping_ratio"]}])
        if not modes or any(not (m.resonance_hz > 0 and m.damping_ratio >= 0) for m in modes):
            raise ValueError("modes need resonance_hz > 0 and damping_ratio >= 0")
        d = doc["delay_samples"]
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 100:
            raise ValueError(f"delay_samples must be an integer 0..100, got {d!r}")
        return cls(
            dc_gain_um_per_v=float(doc["dc_gain_um_per_v"]),
            modes=modes,
            delay_samples=d,
            fit_pct=float(doc.get("fit_pct", math.nan)),
            noise_floor_nm_rms=float(doc.get("noise_floor_nm_rms", math.nan)),
            operating_points=tuple(doc.get("operating_points", ())),
            band_hz=tuple(doc.get("band_hz", (math.nan, math.nan))),
            coherence_mean=float(doc.get("coherence_mean", math.nan)),
            rate_hz=float(doc.get("rate_hz", math.nan)),
            extra={"measured": doc["measured"]} if isinstance(doc.get("measured"), dict) else {},
        )


def model_response(f_hz: np.ndarray, dt_s: float, modes, delay: int, gain: float) -> np.ndarray:
    """``gain * z^-delay * sum_i r_i (b0_i z + b1_i) / (z^2 + a1_i z + a2_i)`` at ``z = e^{j 2 pi f dt}``."""
    z = np.exp(2j * np.pi * f_hz * dt_s)
    total = np.zeros_like(z)
    for m in modes:
        p = discretize_resonance(m.resonance_hz, m.damping_ratio, dt_s)
        total += m.weight * (p.b0 * z + p.b1) / (z * z + p.a1 * z + p.a2)
    return gain * total * z ** (-delay)


def _mode_index(n_levels: int, i: int) -> int:
    """Where mode ``i``'s parameters start (after each level's log gain): log f, log zeta,
    and after the first mode its weight."""
    return n_levels + (0 if i == 0 else 2 + 3 * (i - 1))


def _unpack(theta: np.ndarray, n_levels: int, n_modes: int):
    gains = np.exp(theta[:n_levels])
    modes, rest = [], 1.0
    for i in range(n_modes):
        j = _mode_index(n_levels, i)
        fn, zeta = math.exp(theta[j]), math.exp(theta[j + 1])
        w = theta[j + 2] if i else 0.0
        rest -= w
        modes.append([fn, zeta, w])
    modes[0][2] = rest
    return gains, [Mode(*m) for m in modes]


def _fit(frf: FrequencyResponse, dt_s: float, delay: int, theta0: np.ndarray, n_modes: int, weights: np.ndarray):
    from scipy.optimize import least_squares

    n_levels = frf.g.shape[0]
    nyq = 0.5 / dt_s
    log_meas = np.log(frf.g)

    def residual(theta):
        gains, modes = _unpack(theta, n_levels, n_modes)
        shape = model_response(frf.f_hz, dt_s, modes, delay, 1.0)
        r = np.log(shape)[None, :] + np.log(gains)[:, None] - log_meas
        r = (r.real + 1j * np.angle(np.exp(1j * r.imag))) * weights
        return np.concatenate((r.real.ravel(), r.imag.ravel()))

    lo = np.full(theta0.size, -np.inf)
    hi = np.full(theta0.size, np.inf)
    for i in range(n_modes):
        j = _mode_index(n_levels, i)
        lo[j], hi[j] = math.log(0.1), math.log(0.998 * nyq)
        lo[j + 1], hi[j + 1] = math.log(1e-4), math.log(5.0)
        if i:
            lo[j + 2], hi[j + 2] = -2.0, 2.0
    theta0 = np.clip(theta0, lo + 1e-9, hi - 1e-9)
    sol = least_squares(residual, theta0, bounds=(lo, hi), x_scale="jac", max_nfev=200)
    return sol.x, float(np.sum(sol.fun**2))


def identify_dynamics(frf: FrequencyResponse, rate_hz: float, *, max_delay: int = MAX_DELAY, max_modes: int = 2) -> StageDynamics:
    """Fit :class:`StageDynamics` to a measured response (module docstring: model, weights,
    and how delay and order are chosen)."""
    dt = 1.0 / rate_hz
    n_levels = frf.g.shape[0]
    rel = frf.sigma / np.maximum(np.abs(frf.g), 1e-300)
    weights = 1.0 / np.sqrt(rel**2 + WEIGHT_FLOOR**2)
    mag = np.abs(frf.g).mean(axis=0)
    low = np.median(mag[: max(3, mag.size // 50)])
    k_peak = int(np.argmax(mag))
    fn0 = float(frf.f_hz[k_peak]) if mag[k_peak] > 1.2 * low else float(frf.f_hz[-1]) * 0.5
    # damping from the peak's height where there is one (|G| peak ~ 1 / (2 zeta))
    z0 = float(np.clip(0.5 * low / mag[k_peak], 0.005, 1.0)) if mag[k_peak] > 1.2 * low else 0.5
    log_k0 = np.log(np.maximum(np.abs(frf.g[:, : max(3, mag.size // 50)]).mean(axis=1), 1e-12))
    best = None
    for d in range(max_delay + 1):
        for zeta0 in sorted({z0, 0.05, 0.3}):
            theta0 = np.concatenate((log_k0, [math.log(fn0), math.log(zeta0)]))
            theta, cost = _fit(frf, dt, d, theta0, 1, weights)
            if best is None or cost < best[2]:
                best = (d, theta, cost, 1)
    d, theta, cost, n_modes = best
    if max_modes >= 2:
        gains, modes = _unpack(theta, n_levels, 1)
        resid = np.abs(np.log(np.abs(frf.g / (gains[:, None] * model_response(frf.f_hz, dt, modes, d, 1.0))))).mean(axis=0)
        f2 = float(frf.f_hz[int(np.argmax(resid * (np.abs(frf.f_hz - modes[0].resonance_hz) > 0.2 * modes[0].resonance_hz)))])
        theta2_0 = np.concatenate((theta, [math.log(max(f2, 1.0)), math.log(0.05), 0.1]))
        theta2, cost2 = _fit(frf, dt, d, theta2_0, 2, weights)
        _, modes2 = _unpack(theta2, n_levels, 2)
        separated = abs(modes2[1].resonance_hz - modes2[0].resonance_hz) > 0.1 * modes2[0].resonance_hz
        if cost2 < SECOND_MODE_GAIN * cost and separated and abs(modes2[1].weight) > 0.01 and modes2[1].resonance_hz < frf.f_hz[-1]:
            theta, cost, n_modes = theta2, cost2, 2
    gains, modes = _unpack(theta, n_levels, n_modes)
    modes = sorted(modes, key=lambda m: m.resonance_hz)
    y_meas = frf.g * frf.u_spectrum[None, :]
    y_model = gains[:, None] * model_response(frf.f_hz, dt, modes, d, 1.0)[None, :] * frf.u_spectrum[None, :]
    fit_pct = 100.0 * (1.0 - np.linalg.norm(y_meas - y_model) / np.linalg.norm(y_meas))
    return StageDynamics(
        dc_gain_um_per_v=float(np.mean(gains)),
        modes=tuple(modes),
        delay_samples=int(d),
        fit_pct=float(fit_pct),
        noise_floor_nm_rms=frf.noise_um_rms * 1e3,
        operating_points=tuple(
            {"u_v": float(u), "small_signal_gain_um_per_v": float(g)}
            for u, g in zip(frf.levels_v, gains)
        ),
        band_hz=(float(frf.f_hz[0]), float(frf.f_hz[-1])),
        coherence_mean=float(np.mean(frf.coherence)),
        rate_hz=float(rate_hz),
        extra={"measured": measured_response(frf, gains)},
    )


def measured_response(frf: FrequencyResponse, gains: np.ndarray) -> dict[str, list[float]]:
    """The measured response with each operating point's gain divided out, averaged: what the
    Bode figure and the margins' cross-check use (``f_hz``, ``re``, ``im``, ``coherence``)."""
    g = (frf.g / gains[:, None]).mean(axis=0)
    return {"f_hz": frf.f_hz.round(4).tolist(), "re": g.real.round(6).tolist(), "im": g.imag.round(6).tolist(),
            "coherence": frf.coherence.mean(axis=0).round(4).tolist()}
