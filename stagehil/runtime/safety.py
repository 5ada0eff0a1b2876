"""Safety limits applied to every command after the controller and before the driver, and the
supervisor of a tracking loop: oscillation, following error, sensor at the converter's rails.

Per cycle, allocation-free: the limits are a few float comparisons in Python; the supervisor is
one compiled kernel (:func:`_supervise`) over a float64 state array, as the controllers' laws are.
"""

from __future__ import annotations

import math

import numpy as np
from stagehil.jit import kernel

from stagehil.config import SafetyConfig
from stagehil.runtime.daq import ai_rails_v
from stagehil.errors import StagehilError


class SafetyFault(StagehilError, RuntimeError):
    """The loop left its safe envelope; outputs go to the safe state.

    ``cause`` names what tripped (``FAULT_CAUSES``); ``k`` is the cycle, or -1 where unknown.
    ``ramp_from_v`` is None when the outputs are already in the safe state (a cut), else the
    piezo voltage still on the output, which whoever runs the loop ramps to the safe value over
    ``[safety] fault_ramp_s`` with the controller out of the loop (``Cycle.hold``)."""

    cause = "position_range"

    def __init__(self, message: str, *, k: int = -1, ramp_from_v: float | None = None):
        super().__init__(message)
        self.k = k
        self.ramp_from_v = ramp_from_v


class PositionFault(SafetyFault):
    """The measured position left ``[y_min_um, y_max_um]`` (or was not a number)."""

    cause = "position_range"


class OscillationFault(SafetyFault):
    """Band-limited energy of the control voltage or of the error above its limit: unstable loop."""

    cause = "oscillation"


class FollowingErrorFault(SafetyFault):
    """|tracking error| above ``following_error_um`` for longer than ``following_error_s``."""

    cause = "following_error"


class SensorRailFault(SafetyFault):
    """The position sensor read at the ADC's full-scale codes for ``rail_samples`` in a row."""

    cause = "sensor_rail"


# Every cause a latched fault can have, with its code in telemetry (the ``fault_code`` field;
# 0 = no fault). The first four come from here; the loop adds the others. A new cause takes the
# next code: recorded runs keep their meaning.
FAULT_CAUSES: dict[str, int] = {
    "position_range": 1,
    "oscillation": 2,
    "following_error": 3,
    "sensor_rail": 4,
    "estop": 5,
    "overrun": 6,
    "error": 7,  # a driver error or any other failure inside a cycle
    "amplifier": 8,  # the daemon lost the amplifier's serial link ([amplifier] on_link_lost = "fault")
}

# -- the supervisor's kernel ------------------------------------------------------------------
# State array layout. Three biquads (two high-pass, one low-pass: the band) share one set of
# coefficients and filter both u and e, each with its own two delays per section.
_NSEC = 3
_COEF = 0  # 5 per section: b0, b1, b2, a1, a2
_ZU = _COEF + 5 * _NSEC  # 2 per section
_ZE = _ZU + 2 * _NSEC
_PU = _ZE + 2 * _NSEC  # envelopes: low-passed squares of the band-passed u and e
_PE = _PU + 1
_ALPHA = _PE + 1  # envelope smoothing per sample, dt / tau
_THR_U2 = _ALPHA + 1  # squared limits
_THR_E2 = _THR_U2 + 1
_PRIMED = _THR_E2 + 1  # 0 after a reset: the next sample sets the offsets
_U0 = _PRIMED + 1  # offsets subtracted before filtering (the first sample after a reset)
_E0 = _U0 + 1
_FE_UM = _E0 + 1  # following error: limit, samples allowed, samples so far
_FE_N = _FE_UM + 1
_FE_COUNT = _FE_N + 1
_RAIL_LO_V = _FE_COUNT + 1  # sensor rails: AI at or below / at or above; setpoint window; samples
_RAIL_HI_V = _RAIL_LO_V + 1
_YD_LO = _RAIL_HI_V + 1
_YD_HI = _YD_LO + 1
_RAIL_N = _YD_HI + 1
_RAIL_COUNT = _RAIL_N + 1
_RAIL_ON = _RAIL_COUNT + 1
_U_OUT = _RAIL_ON + 1  # the last u that passed (so was written): where a fault ramp starts
_AI = _U_OUT + 1  # the position input (V) as read this cycle: the cycle reads into this slot
_ZR = _AI + 1  # the setpoint through the same band (2 per section), its offset, its peak-hold
_R0 = _ZR + 2 * _NSEC
_PR = _R0 + 1
_DECAY_R = _PR + 1  # per-sample decay of the peak-hold
_SIZE = _DECAY_R + 1

_OK, _OSCILLATION, _FOLLOWING, _RAIL = 0, 1, 2, 3
REFERENCE_GATE = 4.0  # see _supervise: how far a setpoint's own band content raises the limits
REFERENCE_GATE_S = 0.02  # and the time constant of its decay (s): the loop's transient after a step


@kernel(inline="always")
def _biquad(s, c, z, x):
    """Transposed direct form II: y = b0 x + z1; z1 = b1 x - a1 y + z2; z2 = b2 x - a2 y."""
    y = s[c] * x + s[z]
    s[z] = s[c + 1] * x - s[c + 3] * y + s[z + 1]
    s[z + 1] = s[c + 2] * x - s[c + 4] * y
    return y


@kernel
def _supervise(s, y, yd, u):
    """One tracking cycle's checks; returns 0 (fine), 1 oscillation, 2 following error, 3 rail.

    .. math::  p \\mathrel{+}= \\alpha\\,(x_b^2 - p),\\qquad \\text{trip when } p > x_{max}^2

    where :math:`x_b` is u (V) or e = y - yd (um) through the band (4th-order Butterworth
    high-pass, 2nd-order low-pass), :math:`\\sqrt p` its RMS over about :math:`\\tau = dt/\\alpha`.
    A setpoint with content of its own in the band (a step) raises both limits while it lasts:
    they are multiplied by :math:`1 + G\\,r / e_{max}^2`, :math:`r` the peak of the band-passed
    setpoint's square, held and decaying with ``REFERENCE_GATE_S``, :math:`G` = ``REFERENCE_GATE``.
    """
    e = y - yd
    if s[_PRIMED] == 0.0:
        s[_PRIMED] = 1.0
        s[_U0] = u
        s[_E0] = e
        s[_R0] = yd
    xu = u - s[_U0]
    xe = e - s[_E0]
    xr = yd - s[_R0]
    for i in range(_NSEC):
        xu = _biquad(s, _COEF + 5 * i, _ZU + 2 * i, xu)
        xe = _biquad(s, _COEF + 5 * i, _ZE + 2 * i, xe)
        xr = _biquad(s, _COEF + 5 * i, _ZR + 2 * i, xr)
    a = s[_ALPHA]
    s[_PU] += a * (xu * xu - s[_PU])
    s[_PE] += a * (xe * xe - s[_PE])
    r2 = xr * xr
    s[_PR] = r2 if r2 > s[_PR] else s[_PR] * s[_DECAY_R]
    gate = 1.0 + REFERENCE_GATE * s[_PR] / s[_THR_E2]
    if s[_PU] > s[_THR_U2] * gate or s[_PE] > s[_THR_E2] * gate:
        return _OSCILLATION
    if abs(e) > s[_FE_UM]:
        s[_FE_COUNT] += 1.0
        if s[_FE_COUNT] > s[_FE_N]:
            return _FOLLOWING
    else:
        s[_FE_COUNT] = 0.0
    if s[_RAIL_ON] != 0.0:
        v = s[_AI]
        if (v <= s[_RAIL_LO_V] or v >= s[_RAIL_HI_V]) and s[_YD_LO] <= yd <= s[_YD_HI]:
            s[_RAIL_COUNT] += 1.0
            if s[_RAIL_COUNT] >= s[_RAIL_N]:
                return _RAIL
        else:
            s[_RAIL_COUNT] = 0.0
    s[_U_OUT] = u
    return _OK


def _clear_supervisor(s: np.ndarray) -> None:
    """The oscillation check's memory back to its start: the band's filters, the envelopes and
    the setpoint's peak-hold, unprimed (the next sample sets the offsets)."""
    s[_ZU:_ALPHA] = 0.0
    s[_PRIMED] = 0.0
    s[_ZR:_DECAY_R] = 0.0


def _section(kind: str, f_hz: float, q: float, fs_hz: float) -> tuple[float, float, float, float, float]:
    """A bilinear-transform biquad (the audio-EQ cookbook's), prewarped at ``f_hz``:
    ``(b0, b1, b2, a1, a2)`` normalised by ``a0``."""
    w0 = 2.0 * math.pi * f_hz / fs_hz
    cw, alpha = math.cos(w0), math.sin(w0) / (2.0 * q)
    a0 = 1.0 + alpha
    if kind == "hp":
        b = ((1.0 + cw) / 2.0, -(1.0 + cw), (1.0 + cw) / 2.0)
    else:
        b = ((1.0 - cw) / 2.0, 1.0 - cw, (1.0 - cw) / 2.0)
    return (b[0] / a0, b[1] / a0, b[2] / a0, -2.0 * cw / a0, (1.0 - alpha) / a0)


def oscillation_band(cfg: SafetyConfig, dt_s: float, resonance_hz: float | None) -> tuple[float, float | None]:
    """The band ``(f_lo, f_hi)`` (Hz; ``f_hi`` None: no upper edge) the detector watches.

    ``f_lo`` is ``[safety] oscillation_hz``, else half the resonance (an unstable loop on a
    resonant stage oscillates near the resonance or above it), at least 50 Hz so references
    (a few tens of Hz at most) stay out; 100 Hz when no resonance is known. ``f_hi = 4 f_lo``
    keeps broadband noise the controller passes on (which the stage filters out) from
    counting; there is none when it would come within 0.4x the loop rate.
    """
    fs = 1.0 / dt_s
    if cfg.oscillation_hz is not None:
        f_lo = cfg.oscillation_hz
    elif resonance_hz is not None:
        f_lo = max(0.5 * resonance_hz, 50.0)
    else:
        f_lo = 100.0
    f_lo = min(f_lo, 0.35 * fs)
    f_hi = 4.0 * f_lo
    return f_lo, (f_hi if f_hi < 0.4 * fs else None)


class SafetyLimits:
    """Clip the piezo voltage to ``[u_min_v, u_max_v]`` and its rate to ``slew_v_per_s``;
    check the measured position against ``[y_min_um, y_max_um]``; and, while a reference is
    tracked, supervise the loop (:meth:`supervise`). Pure floats, no allocation.

    Parameters
    ----------
    cfg : SafetyConfig
        The ``[safety]`` section.
    dt_s : float
        Loop period (s).
    resonance_hz : float, optional
        The stage's first resonance (``[plant]``, else the identified one): where the oscillation band sits.
    ai_range_v, ai_bits : optional
        The position sensor's ADC (the driver's ``Capabilities``): its rails. Without them the
        rail check is off.
    sensor_um_per_v, sensor_offset_um : float
        The ``[io]`` scaling, for the setpoint window in which a reading at a rail is a fault.
    """

    def __init__(self, cfg: SafetyConfig, dt_s: float, *, resonance_hz: float | None = None,
                 ai_range_v: tuple[float, float] | None = None, ai_bits: int | None = None,
                 sensor_um_per_v: float = 10.0, sensor_offset_um: float = 0.0):
        self.cfg = cfg
        self.dt_s = dt_s
        self.u_min, self.u_max = cfg.u_min_v, cfg.u_max_v
        self.y_min, self.y_max = cfg.y_min_um, cfg.y_max_um
        self.du_max = cfg.slew_v_per_s * dt_s
        self.u_last = cfg.u_min_v
        self.osc_v_rms, self.osc_um_rms = cfg.oscillation_limits
        self.band_hz = oscillation_band(cfg, dt_s, resonance_hz)
        self.fault_ramp_n = int(round(cfg.fault_ramp_s / dt_s))
        s = self.state = np.zeros(_SIZE)
        fs = 1.0 / dt_s
        f_lo, f_hi = self.band_hz
        sections = [_section("hp", f_lo, 0.5411961, fs), _section("hp", f_lo, 1.3065630, fs)]
        sections.append(_section("lp", f_hi, 1.0 / math.sqrt(2.0), fs) if f_hi is not None else (1.0, 0.0, 0.0, 0.0, 0.0))
        for i, c in enumerate(sections):
            s[_COEF + 5 * i : _COEF + 5 * i + 5] = c
        tau = min(max(2.0 / f_lo, 1e-3), 5e-3)  # about two periods of the band's lower edge, 1..5 ms
        self.envelope_s = tau
        s[_ALPHA] = min(1.0, dt_s / tau)
        s[_THR_U2], s[_THR_E2] = self.osc_v_rms**2, self.osc_um_rms**2
        s[_FE_UM] = cfg.following_error_um
        s[_FE_N] = max(1, int(round(cfg.following_error_s / dt_s)))
        self.rail_v: tuple[float, float] | None = None
        if ai_range_v is not None and ai_bits:
            lo, hi = ai_range_v
            s[_RAIL_LO_V], s[_RAIL_HI_V] = ai_rails_v(ai_range_v, ai_bits)  # the end codes
            self.rail_v = (lo, hi)
            ya, yb = sorted((lo * sensor_um_per_v + sensor_offset_um, hi * sensor_um_per_v + sensor_offset_um))
            margin = 0.1 * (yb - ya)  # closer to a rail, a stage at rest or slow to start reads at it legitimately
            s[_YD_LO], s[_YD_HI] = ya + margin, yb - margin
            s[_RAIL_N] = cfg.rail_samples
            s[_RAIL_ON] = 1.0
        s[_U_OUT] = cfg.u_min_v
        s[_DECAY_R] = math.exp(-dt_s / REFERENCE_GATE_S)
        self._kernel = _supervise

    @classmethod
    def from_config(cls, cfg, caps, stage=None) -> "SafetyLimits":
        """The limits of a loop configured by ``cfg`` (a ``stagehil.config.Config``) on a driver
        with ``caps`` (its ``Capabilities``): the oscillation band sits at ``[plant]``'s resonance,
        else at the one identified in ``stage`` (the ``StageModel``), else at its default."""
        nominal = cfg.plant if cfg.plant is not None else (None if stage is None else stage.dynamics)
        return cls(cfg.safety, cfg.period_s, resonance_hz=None if nominal is None else nominal.resonance_hz,
                   ai_range_v=caps.ai_range_v, ai_bits=caps.ai_bits,
                   sensor_um_per_v=cfg.io.sensor_um_per_v, sensor_offset_um=cfg.io.sensor_offset_um)

    def reset(self, u_now: float) -> None:
        """A new start: the slew limit goes on from ``u_now``; the supervisor starts afresh."""
        self.u_last = u_now
        s = self.state
        _clear_supervisor(s)
        s[_FE_COUNT] = s[_RAIL_COUNT] = 0.0
        s[_U_OUT] = u_now

    def warm_up(self) -> None:
        """Load the kernel now (compile it, on a fresh cache), on a copy of the state: it runs
        only in tracking cycles, and the first of those must not be the one that compiles it
        (measured on a fresh cache: a 0.5 s first cycle of the first run)."""
        self._kernel(self.state.copy(), 0.0, 0.0, self.u_min)

    def state_u_written(self) -> float:
        """The last piezo voltage a supervised cycle let through (the one on the output)."""
        return float(self.state[_U_OUT])

    def limit(self, u: float) -> float:
        lo, hi = self.u_last - self.du_max, self.u_last + self.du_max
        if u < lo:
            u = lo
        elif u > hi:
            u = hi
        if u < self.u_min:
            u = self.u_min
        elif u > self.u_max:
            u = self.u_max
        self.u_last = u
        return u

    @property
    def ai_buffer(self) -> np.ndarray:
        """The one-element array the position input is read into (a view of the supervisor's
        state, so the kernel sees the raw reading without another argument)."""
        return self.state[_AI : _AI + 1]

    def supervise(self, y_um: float, yd_um: float, u_v: float) -> int:
        """One tracking cycle's checks on the reading in :attr:`ai_buffer` and the output about to
        be written (nonzero: call :meth:`fault`). The cycle calls the kernel directly:
        ``_kernel(state, y, yd, u)``."""
        return self._kernel(self.state, y_um, yd_um, u_v)

    def oscillation_peak_ratio(self, y_um, yd_um, u_v) -> float:
        """How near a tracking run came to the oscillation limits: the largest factor ``c`` such
        that both limits (``oscillation_v_rms``, ``oscillation_um_rms``) scaled by ``c`` would
        have tripped it. Above 1 it tripped, and below 1 it did not. 0.25 means limits a quarter
        as high would just have tripped it.

        The kernel itself is replayed over the run's samples (y, yd, u as the cycle saw them),
        on a fresh copy of the state: the same arithmetic, the same setpoint gate. This object
        is left as it was. A scaled limit trips when the envelope exceeds ``c^2 x_max^2 + G r``
        (``_supervise``), so the factor is exact, not an estimate. For benches, and for a lab that
        wants to lower a limit against recorded runs.
        """
        s = self.state.copy()
        _clear_supervisor(s)
        s[_FE_UM], s[_RAIL_ON] = math.inf, 0.0  # only the oscillation check counts here
        thr_u2, thr_e2 = s[_THR_U2], s[_THR_E2]
        c2 = 0.0
        for y, yd, u in zip(np.asarray(y_um, float), np.asarray(yd_um, float), np.asarray(u_v, float)):
            if not (math.isfinite(y) and math.isfinite(yd) and math.isfinite(u)):
                continue  # a fault's row
            self._kernel(s, y, yd, u)
            gr = REFERENCE_GATE * s[_PR]  # the gate's part of the e limit's square, and u's share of it
            c2 = max(c2, (s[_PE] - gr) / thr_e2, (s[_PU] - gr * thr_u2 / thr_e2) / thr_u2)
        return math.sqrt(max(c2, 0.0))

    def fault(self, code: int, *, k: int, ai_v: float, y_um: float, yd_um: float, ramp_from_v: float | None) -> SafetyFault:
        """The exception for a nonzero :meth:`supervise` code at cycle ``k``: what was seen, what to do."""
        s, t = self.state, k * self.dt_s
        after = ("the controller was taken out of the loop and the output ramped to the safe value"
                 if ramp_from_v is not None else "outputs set to the safe state")
        if code == _OSCILLATION:
            f_lo, f_hi = self.band_hz
            band = f"{f_lo:.0f}..{f_hi:.0f} Hz" if f_hi is not None else f"above {f_lo:.0f} Hz"
            return OscillationFault(
                f"oscillation at cycle {k} (t = {t:.4f} s): in the band {band} the control voltage has "
                f"{math.sqrt(s[_PU]):.3g} V RMS (limit {self.osc_v_rms:.3g}) and the error {math.sqrt(s[_PE]):.3g} um RMS "
                f"(limit {self.osc_um_rms:.3g}); the loop is unstable, {after}. Lower the controller's gains or "
                "re-run `stagehil tune` (and `stagehil identify` again if the stage changed)", k=k, ramp_from_v=ramp_from_v)
        if code == _FOLLOWING:
            return FollowingErrorFault(
                f"following error at cycle {k} (t = {t:.4f} s): |y - yd| = {abs(y_um - yd_um):.3g} um stayed above "
                f"{self.cfg.following_error_um:g} um for {self.cfg.following_error_s:g} s; the stage is not following the "
                f"reference, {after}. Check the amplifier, the stage and the sensor; a reference beyond the stage's "
                "reach or bandwidth does this too ([safety] following_error_um, following_error_s)", k=k, ramp_from_v=ramp_from_v)
        lo, hi = self.rail_v or (math.nan, math.nan)
        return SensorRailFault(
            f"sensor at the converter's rail at cycle {k} (t = {t:.4f} s): the position input read {ai_v:.4g} V "
            f"(range {lo:g}..{hi:g} V) for {self.cfg.rail_samples} samples in a row while the setpoint {yd_um:.3g} um "
            f"is inside the sensor's range; the position is not known, {after}. Check the sensor, its cable and "
            "[io] sensor_um_per_v / sensor_offset_um", k=k, ramp_from_v=ramp_from_v)
