"""A stage simulated from its identified stage-model file: the identified model as a DAQ driver.

Registered as ``model`` in the ``stagehil.drivers`` group. `stagehil tune` designs every
controller on it (a closed-loop simulation of what `stagehil identify` measured, not of the
simulator's truth), and a lab can run the daemon on it to try a controller on a copy of its
own stage before the real one. Signal chain, one loop period per ``read``::

    ao_v -> DAC -> x amplifier_gain (clipped to the model's input range) = u_piezo_v
    -> KP model + creep (the model's hysteresis part, um) -> the identified modes
    (sum of w_i P_i(z), unit DC gain) -> transport delay -> + white noise -> ADC

with the same converter conventions as the ``sim`` driver (0..10 V, ``b``-bit codes, AI 0 the
sensor at ``sensor_um_per_v``). Each mode ``P_i(z) = (b0 z + b1) / (z^2 + a1 z + a2)`` is the
exact ZOH discretisation of the identified resonance (``stagehil.numerics.plant``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import ClassVar

import numpy as np
from stagehil.jit import kernel
from pydantic import BaseModel, ConfigDict, Field

from stagehil.numerics._kpjit import model_step
from stagehil.runtime.daq import Capabilities
from stagehil.errors import ConfigError, DriverStateError, ParameterError
from stagehil.numerics.hysteresis import KPModel
from stagehil.runtime.stagefile import load_stage_model
from stagehil.numerics.plant import discretize_resonance

from stagehil_sim.driver import delay_push, quantize

RANGE_V = (0.0, 10.0)
NOISE_BLOCK = 256


class ModelStageOptions(BaseModel):
    """``[driver.options]`` of the ``model`` driver."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    path: str = Field(description="the stage-model file (`stagehil identify` writes it)")
    seed: int = Field(0, ge=0, description="seed of the sensor-noise generator")
    noise_nm_rms: float | None = Field(
        None, ge=0.0, le=10_000.0,
        description="white sensor noise before the ADC, nm RMS (default: the identified noise floor less the ADC's share)",
    )
    sensor_um_per_v: float = Field(10.0, gt=0.0, description="sensor scale, um per AI volt")
    amplifier_gain: float = Field(10.0, gt=0.0, le=1000.0, description="piezo volts per DAQ volt")
    dac_bits: int = Field(12, ge=1, le=24, description="DAC resolution over 0..10 V (bits)")
    adc_bits: int = Field(12, ge=1, le=24, description="ADC resolution over 0..10 V (bits)")


# State vector: converters, amplifier, the modes' coefficients and histories, the creep lags,
# the delay line, the noise block.
(M_U, M_DAC_PER_LSB, M_DAC_LSB, M_DAC_TOP, M_ADC_PER_LSB, M_ADC_LSB, M_ADC_TOP, M_GAIN, M_U_LO, M_U_HI,
 M_V_PER_UM, M_X1, M_NMODES, M_NCREEP, M_SPAN, M_DELAY_N, M_DELAY_I, M_NOISE_I, M_TRUE_Y, M_HEAD) = range(20)
MODE_SLOTS = 7  # w, a1, a2, b0, b1, y1, y2
CREEP_SLOTS = 3  # decay a, weight c, lag z


@kernel
def _model_read(ms, fb, noise):
    """One period with the held voltage: hysteresis + creep, the modes, delay, noise, ADC."""
    u = ms[M_U]
    x = model_step(fb, u)
    nm, nc = int(ms[M_NMODES]), int(ms[M_NCREEP])
    c0 = M_HEAD + MODE_SLOTS * nm
    span = ms[M_SPAN]
    for i in range(nc):
        j = c0 + CREEP_SLOTS * i
        z = ms[j + 2] = ms[j] * ms[j + 2] + (1.0 - ms[j]) * u
        x += ms[j + 1] * (z - u) / span
    x1 = ms[M_X1]
    y = 0.0
    for i in range(nm):
        j = M_HEAD + MODE_SLOTS * i
        yi = -ms[j + 1] * ms[j + 5] - ms[j + 2] * ms[j + 6] + ms[j + 3] * x + ms[j + 4] * x1
        ms[j + 6] = ms[j + 5]
        ms[j + 5] = yi
        y += ms[j] * yi
    ms[M_X1] = x
    ms[M_TRUE_Y] = y
    delayed = delay_push(ms, c0 + CREEP_SLOTS * nc, M_DELAY_N, M_DELAY_I, y)
    k = int(ms[M_NOISE_I])
    ms[M_NOISE_I] = k + 1
    return quantize(delayed * ms[M_V_PER_UM] + noise[k], ms[M_ADC_PER_LSB], ms[M_ADC_LSB], ms[M_ADC_TOP])


class ModelStageDriver:
    """The identified stage model behind the ``DaqDriver`` protocol (module docstring)."""

    Options: ClassVar[type[ModelStageOptions]] = ModelStageOptions

    def __init__(self, options: ModelStageOptions) -> None:
        self.options = options
        self._ms: np.ndarray | None = None
        self._model: KPModel | None = None
        try:
            stage = load_stage_model(options.path)
        except Exception as exc:  # a ModelFileError with the path and what is wrong
            raise ConfigError(f"driver.options.path: {exc}") from None
        self._stage: KPModel = stage.kp
        self._dynamics = stage.dynamics
        if self._dynamics is None:
            raise ConfigError(
                f"driver.options.path: {options.path} has no identified dynamics; run `stagehil identify` to measure them"
            )
        lsb_v = (RANGE_V[1] - RANGE_V[0]) / 2**options.adc_bits
        if options.noise_nm_rms is not None:
            self._noise_nm = options.noise_nm_rms
        else:  # the floor identify measured includes the ADC's quantisation: take it out again
            floor = self._dynamics.noise_floor_nm_rms
            q_nm = lsb_v * options.sensor_um_per_v * 1e3 / math.sqrt(12.0)
            self._noise_nm = math.sqrt(max(floor * floor - q_nm * q_nm, 0.0)) if math.isfinite(floor) else 0.0
        self._do_bits = 0

    def capabilities(self) -> Capabilities:
        o = self.options
        return Capabilities(
            name="model", ai_channels=1, ao_channels=1, ai_range_v=RANGE_V, ao_range_v=RANGE_V,
            ai_bits=o.adc_bits, ao_bits=o.dac_bits, di_bits=16, do_bits=16,
            ai_noise_v_rms=self._noise_nm * 1e-3 / o.sensor_um_per_v, simulated=True,
        )

    def device_id(self) -> str:
        return f"model:{Path(self.options.path).resolve()}"

    def open(self, period_s: float, ai_channels: tuple[int, ...], ao_channels: tuple[int, ...]) -> None:
        if self._ms is not None:
            raise DriverStateError("the model stage is already open; close() it first")
        if tuple(ai_channels) != (0,) or tuple(ao_channels) != (0,):
            raise ConfigError(f"the model stage has AI 0 (position) and AO 0 (amplifier) only, got {ai_channels}, {ao_channels}")
        o, dyn = self.options, self._dynamics
        try:
            modes = [(m.weight, discretize_resonance(m.resonance_hz, m.damping_ratio, period_s)) for m in dyn.modes]
        except ParameterError as exc:
            raise ConfigError(f"the identified dynamics do not fit a {1.0 / period_s:g} Hz loop: {exc}") from None
        model = self._stage.copy()
        model.reset()
        op = model.operator
        creep = model.creep
        taus = [] if creep is None else list(zip(creep.time_constants_s.tolist(), creep.weights.tolist()))
        n_delay = dyn.delay_samples + 1
        ms = np.zeros(M_HEAD + MODE_SLOTS * len(modes) + CREEP_SLOTS * len(taus) + n_delay)
        for slot, bits in ((M_DAC_PER_LSB, o.dac_bits), (M_ADC_PER_LSB, o.adc_bits)):
            lsb = (RANGE_V[1] - RANGE_V[0]) / 2**bits
            ms[slot], ms[slot + 1], ms[slot + 2] = 1.0 / lsb, lsb, 2**bits - 1
        ms[M_GAIN], ms[M_U_LO], ms[M_U_HI] = o.amplifier_gain, op.u_min, op.u_max
        ms[M_V_PER_UM] = 1.0 / o.sensor_um_per_v
        ms[M_NMODES], ms[M_NCREEP], ms[M_SPAN] = len(modes), len(taus), op.u_max - op.u_min
        ms[M_DELAY_N] = n_delay
        x0 = model.step(op.u_min)  # at rest at the bottom of the range since forever
        ms[M_U], ms[M_X1] = op.u_min, x0
        for i, (w, p) in enumerate(modes):
            j = M_HEAD + MODE_SLOTS * i
            ms[j : j + MODE_SLOTS] = (w, p.a1, p.a2, p.b0, p.b1, x0, x0)
        c0 = M_HEAD + MODE_SLOTS * len(modes)
        for i, (tau, c) in enumerate(taus):
            ms[c0 + CREEP_SLOTS * i : c0 + CREEP_SLOTS * (i + 1)] = (math.exp(-period_s / tau), c, op.u_min)
        ms[c0 + CREEP_SLOTS * len(taus) :] = x0 * sum(w for w, _ in modes)
        self._rng = np.random.default_rng(o.seed)
        self._noise = np.zeros(NOISE_BLOCK)
        self._noise_v = self._noise_nm * 1e-3 / o.sensor_um_per_v
        self._model, self._fb = model, model.jit_buffers[0]
        self._ms = ms
        self._refill()
        self._do_bits = 0

    def _refill(self) -> None:
        self._noise[:] = self._rng.standard_normal(NOISE_BLOCK) * self._noise_v
        self._ms[M_NOISE_I] = 0

    def read(self, ai_v: np.ndarray) -> None:
        ms = self._ms
        if ms is None:
            raise DriverStateError("read() on a model stage that is not open; call open() first")
        if ms[M_NOISE_I] == NOISE_BLOCK:
            self._refill()
        ai_v[0] = _model_read(ms, self._fb, self._noise)

    def write(self, ao_v: np.ndarray) -> None:
        ms = self._ms
        if ms is None:
            raise DriverStateError("write() on a model stage that is not open; call open() first")
        v = float(ao_v[0])
        if not math.isfinite(v):
            raise ParameterError(f"ao_v[0] must be finite, got {v!r}; output left unchanged")
        u = quantize(v, ms[M_DAC_PER_LSB], ms[M_DAC_LSB], ms[M_DAC_TOP]) * ms[M_GAIN]
        ms[M_U] = min(max(u, ms[M_U_LO]), ms[M_U_HI])

    def read_di(self) -> int:
        return self._do_bits

    def write_do(self, bits: int) -> None:
        self._do_bits = int(bits)

    def safe_state(self) -> None:
        if self._ms is not None:
            self._ms[M_U] = self._ms[M_U_LO]

    def close(self) -> None:
        self.safe_state()
        self._ms = None

    @property
    def true_position_um(self) -> float:
        return 0.0 if self._ms is None else float(self._ms[M_TRUE_Y])
