r"""Stability margins of a controller on an identified stage (numeric core, no I/O).

The loop is broken at the actuator, in the units of the hysteresis output ``h`` (um): the
stage is :math:`h \to y`, the identified linear dynamics with unit DC gain (its modes and
delay, ``StageDynamics``), and the controller is :math:`y \to h`. The loop gain is measured
rather than derived, so one procedure serves every controller, nonlinear ones included, and
measured in closed loop, so a controller that is unstable on its own (a model-based law on a
resonance near the Nyquist frequency is) is measured as well as any:

1. the controller is built with adaptation off (its nominal linearisation) and no DAC
   rounding, and closed around the identified stage at rest at ``y = y_d = y0``;
2. a small binary sequence :math:`d` (a maximum-length sequence, flat spectrum) is added to
   what it applies, :math:`h_a = h_c + d`, the setpoint held;
3. its own output :math:`h_c` is the ``h_um`` it publishes where it inverts the KP model (so
   the inverse's local slope is the model's own), else the voltage times the slope of the
   model's major loop (the nominal gain of a controller that does not invert);
4. since :math:`h_c = -L\,h_a`, :math:`L(f) = -H_c(f)/H_a(f)` over the periods after the
   first. A loop that runs away is unstable on the identified stage and has no margins.

Then, for negative feedback: the phase margin is the angle
between :math:`L` and -1 where :math:`|L|` crosses 1, :math:`180^\circ - |\angle L|` (the
smallest over all crossings; a lightly damped resonance can add crossings of its own), the gain margin :math:`-20\log_{10}|L|` where :math:`L` crosses the negative real
axis inside the unit circle (the smallest, i.e. how much more gain the loop takes), and the
sensitivity peak :math:`\max_f 20\log_{10}|1/(1 + L)|`. A controller with no feedback has no
crossing and no margins to lose (None, None, 0 dB).

Why not python-control: its margins work on the same sampled response; the few lines here
avoid a dependency and let the crossings of a measured (not rational) response be
interpolated the way this module documents.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from stagehil.errors import ParameterError
from stagehil.numerics.plant import NominalStage

MIN_GAIN_MARGIN_DB = 6.0
MIN_PHASE_MARGIN_DEG = 40.0
PROBE_BITS = 13  # 8191-sample binary probe (0.8 s at 10 kHz)
PROBE_PERIODS = 3  # the first is dropped
PROBE_UM = 0.05  # probe amplitude, um: inside any boundary layer, well above round-off
SETTLE_SAMPLES = 2000
NO_FEEDBACK = 1e-6  # |L| below this everywhere: a feedforward controller, nothing to lose


@dataclass(frozen=True)
class Margins:
    gain_margin_db: float | None  # None: the loop never crosses the negative real axis inside |L| = 1
    phase_margin_deg: float | None  # None: |L| never crosses 1 (no feedback to speak of)
    sensitivity_peak_db: float
    crossover_hz: float | None = None
    phase_crossover_hz: float | None = None
    encirclements: int = 0  # of -1, clockwise (Nyquist): the closed loop's unstable poles

    def meets(self, gm_db: float = MIN_GAIN_MARGIN_DB, pm_deg: float = MIN_PHASE_MARGIN_DEG) -> bool:
        """The margins are met (the closed loop's stability is the measurement's: a loop that
        runs away has no margins; ``encirclements`` is the Nyquist count of an open-loop
        stable ``L``, reported, decisive only for such a loop)."""
        return (self.gain_margin_db is None or self.gain_margin_db >= gm_db) and (
            self.phase_margin_deg is None or self.phase_margin_deg >= pm_deg
        )

    def shortfall(self, gm_db: float = MIN_GAIN_MARGIN_DB, pm_deg: float = MIN_PHASE_MARGIN_DEG) -> str:
        """What misses, in words ('' if nothing)."""
        out = []
        if self.gain_margin_db is not None and self.gain_margin_db < gm_db:
            out.append(f"gain margin {self.gain_margin_db:.1f} dB < {gm_db:g} dB")
        if self.phase_margin_deg is not None and self.phase_margin_deg < pm_deg:
            out.append(f"phase margin {self.phase_margin_deg:.1f} deg < {pm_deg:g} deg")
        return ", ".join(out)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def loop_margins(f_hz: np.ndarray, loop: np.ndarray) -> Margins:
    """Margins of the negative-feedback loop with open-loop response ``loop`` at ``f_hz``
    (ascending), crossings linearly interpolated between samples."""
    f = np.asarray(f_hz, dtype=np.float64)
    L = np.asarray(loop, dtype=complex)
    if not np.max(np.abs(L)) > NO_FEEDBACK:
        return Margins(None, None, 0.0)
    mag_db = 20.0 * np.log10(np.maximum(np.abs(L), 1e-300))
    sens_db = float(np.max(-20.0 * np.log10(np.maximum(np.abs(1.0 + L), 1e-300))))
    pm, f_c = None, None
    for i in np.nonzero(np.diff(np.sign(mag_db)) != 0)[0]:
        t = mag_db[i] / (mag_db[i] - mag_db[i + 1])
        z = L[i] + t * (L[i + 1] - L[i])
        margin = 180.0 - abs(math.degrees(math.atan2(z.imag, z.real)))  # the angle from -1 on the unit circle
        if pm is None or margin < pm:
            pm, f_c = margin, float(f[i] + t * (f[i + 1] - f[i]))
    gm, f_p = None, None
    im = L.imag
    for i in np.nonzero(np.diff(np.sign(im)) != 0)[0]:
        t = im[i] / (im[i] - im[i + 1])
        z = L[i] + t * (L[i + 1] - L[i])
        if z.real < 0 and abs(z.real) < 1.0:
            g = -20.0 * math.log10(max(abs(z.real), 1e-300))
            if gm is None or g < gm:
                gm, f_p = g, float(f[i] + t * (f[i + 1] - f[i]))
    return Margins(gm, pm, sens_db, f_c, f_p, encirclements(L))


def encirclements(L: np.ndarray) -> int:
    """Clockwise encirclements of -1 by the Nyquist contour of ``L`` (sampled densely from
    near DC to near the Nyquist frequency, open loop stable but for integrators).

    The contour is the samples, their mirror image (negative frequencies) and the two closing
    pieces: through DC (or round an integrator's pole, clockwise at infinity) and through the
    Nyquist frequency, where ``1 + L`` is real. Each closing piece turns ``arg(1 + L)`` the
    short way between a sample and its mirror image, so the whole contour's turning is
    ``2 * 2 pi k``, ``k`` being the whole turns the unwrapped ``arg(1 + L)`` makes beyond the
    wrapped difference of its ends; a stable closed loop has none (Nyquist, P = 0)."""
    phase = np.unwrap(np.angle(1.0 + L))
    total = phase[-1] - phase[0]
    wrapped = math.remainder(total, 2.0 * math.pi)
    k = int(round((total - wrapped) / (2.0 * math.pi)))
    return -2 * k


def probe_sequence(nbits: int = PROBE_BITS) -> np.ndarray:
    from scipy.signal import max_len_seq

    return 2.0 * max_len_seq(nbits)[0].astype(np.float64) - 1.0


def loop_response(controller, dynamics, *, y0_um: float, dt_s: float, h_per_v: float) -> tuple[np.ndarray, np.ndarray]:
    """``(f_hz, L)``: the loop gain broken at the actuator, measured in closed loop on the
    identified dynamics (module docstring). ``controller`` is a freshly built
    ``ControllerBase`` (adaptation off, no DAC rounding); ``dynamics`` a ``StageDynamics``;
    ``h_per_v`` the nominal um per volt for a controller that publishes no ``h_um``.

    Raises ``ParameterError`` when the closed loop runs away (to the actuator's limits, or
    growing from period to period): it is unstable on the identified stage."""
    probe = probe_sequence()
    n = probe.size
    fields = tuple(controller.fields)
    h_index = fields.index("h_um") if "h_um" in fields else None
    stage = NominalStage(dynamics, dt_s, y0_um)
    window = np.full(3, y0_um)
    controller.reset()
    step, tel = controller.step, controller.tel
    u_lo, u_hi = controller.ctx.u_min_v, controller.ctx.u_max_v
    total = SETTLE_SAMPLES + n * PROBE_PERIODS
    h_c = np.empty(total)
    h_a = np.empty(total)
    railed = 0
    for k in range(total):
        u = step(stage.read(), window)
        railed += k >= SETTLE_SAMPLES and (u <= u_lo or u >= u_hi)  # the start may touch them
        hc = tel[h_index] if h_index is not None else u * h_per_v
        ha = hc + (PROBE_UM * probe[(k - SETTLE_SAMPLES) % n] if k >= SETTLE_SAMPLES else 0.0)
        h_c[k], h_a[k] = hc, ha
        stage.hold(ha)  # one period of the stage with ha held: the next reading
    seg_c = h_c[SETTLE_SAMPLES + n :].reshape(PROBE_PERIODS - 1, n)
    seg_a = h_a[SETTLE_SAMPLES + n :].reshape(PROBE_PERIODS - 1, n)
    if railed or not (np.isfinite(seg_c).all() and np.isfinite(seg_a).all()):
        raise ParameterError(f"{controller.name}: unstable on the identified stage (its output ran to the actuator's limits)")
    spread = [float(np.std(seg_c[i])) for i in range(seg_c.shape[0])]
    if spread[-1] > 2.0 * spread[0] + PROBE_UM:
        raise ParameterError(f"{controller.name}: unstable on the identified stage (the response grows period by period)")
    spec_c = np.fft.rfft(seg_c.mean(axis=0))[1:]
    spec_a = np.fft.rfft(seg_a.mean(axis=0))[1:]
    f = np.arange(1, spec_c.size + 1) / (n * dt_s)
    keep = f < 0.4999 / dt_s
    return f[keep], -(spec_c / spec_a)[keep]
