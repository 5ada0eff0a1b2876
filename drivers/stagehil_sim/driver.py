"""The simulated stage as a DAQ driver: converters, amplifier and sensor around ``StagePhysics``.

Signal chain, one loop period per ``read``::

    ao_v -> DAC (dac_bits over 0..10 V, clipped) -> amplifier (x amplifier_gain, clipped to
    0..u_max_v) = u_piezo_v -> StagePhysics -> y_um -> transport delay (delay_samples)
    -> sensor (travel_um per 10 V, + noise_nm_rms white noise) -> ADC (adc_bits over 0..10 V)

Channels (physical numbers; ``open`` maps the loop's channel lists onto them):

- AO 0 drives the amplifier; AO 1 exists and holds its value but drives nothing.
- AI 0 is the position sensor; AI 1 the amplifier monitor ``u_piezo_v / amplifier_gain``
  (ADC-quantised, no noise, no delay).
- 16 digital outputs, looped back to the 16 digital inputs (a loopback plug).

Faults can be injected (read and write errors, timeouts, slow calls, dropouts, a stuck
sensor: the ``fault_*`` options, ``stagehil_sim.faults``), all off by default.

A converter of ``b`` bits over 0..10 V has an LSB of ``10 / 2**b`` V and codes
``0 .. 2**b - 1`` (like the PCI-1710: full scale reads 10 V minus one LSB); values are
rounded to the nearest code and clipped. Before the first ``write`` the outputs are at 0 V.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np
from stagehil.jit import kernel

from stagehil.runtime.daq import Capabilities, check_period
from stagehil.errors import ConfigError, DriverStateError, ParameterError

from stagehil_sim.faults import SimFaults
from stagehil_sim.options import SimOptions
from stagehil_sim.physics import StagePhysics, physics_step

AI_CHANNELS = 2
AO_CHANNELS = 2
DIO_BITS = 16
RANGE_V = (0.0, 10.0)
#: Sensor noise is drawn this many samples at a time, so the hot path never calls the RNG.
NOISE_BLOCK = 256  # small: a refill costs ~10 us (4096 cost ~130-280 us, an overrun at 10 kHz); same stream either way


@kernel
def quantize(v, per_lsb, lsb_v, top_code):
    """A converter over 0..10 V: the nearest of the codes ``0 .. top_code`` (clipped), in volts."""
    code = v * per_lsb + 0.5  # round half up, after clipping below
    if code < 1.0:
        return 0.0
    if code >= top_code:
        return top_code * lsb_v
    return int(code) * lsb_v


# The driver's state vector: what is held and sensed, the converters (per LSB, LSB, top code),
# the amplifier, the delay line's and the noise block's cursors, then the delay line
# (delay_samples + 1 entries) and the noise block.
(D_U_PIEZO, D_MONITOR, D_AO0, D_AO1, D_TRUE_Y, D_V_PER_UM, D_ADC_PER_LSB, D_ADC_LSB, D_ADC_TOP,
 D_DAC_PER_LSB, D_DAC_LSB, D_DAC_TOP, D_GAIN, D_U_MAX, D_DELAY_I, D_DELAY_N, D_NOISE_I, D_HEAD) = range(18)


@kernel(inline="always")
def delay_push(s, head, n_slot, i_slot, y):
    """The sensor's transport delay: ``y`` into the ring ``s[head : head + s[n_slot]]`` at the
    cursor ``s[i_slot]``; returns the oldest entry (delay_samples periods old), the one read now."""
    n = int(s[n_slot])
    i = int(s[i_slot])
    s[head + i] = y
    i += 1
    if i == n:
        i = 0
    s[i_slot] = i
    return s[head + i]


@kernel
def _read(ds, st, hs, table):
    """One period of the stage with the held output, then the sensor through delay, noise and ADC."""
    y_um = physics_step(st, hs, table, ds[D_U_PIEZO])
    ds[D_TRUE_Y] = y_um
    delayed = delay_push(ds, D_HEAD, D_DELAY_N, D_DELAY_I, y_um)
    k = int(ds[D_NOISE_I])
    ds[D_NOISE_I] = k + 1
    sensor_v = delayed * ds[D_V_PER_UM] + ds[D_HEAD + int(ds[D_DELAY_N]) + k]
    return quantize(sensor_v, ds[D_ADC_PER_LSB], ds[D_ADC_LSB], ds[D_ADC_TOP])


@kernel
def _write_ao0(ds, v):
    """AO 0 through the DAC and the amplifier (clipped to u_max_v); the monitor follows."""
    ao = ds[D_AO0] = quantize(v, ds[D_DAC_PER_LSB], ds[D_DAC_LSB], ds[D_DAC_TOP])
    u = ao * ds[D_GAIN]
    u = ds[D_U_PIEZO] = u if u < ds[D_U_MAX] else ds[D_U_MAX]
    ds[D_MONITOR] = quantize(u / ds[D_GAIN], ds[D_ADC_PER_LSB], ds[D_ADC_LSB], ds[D_ADC_TOP])


_quantize_py = quantize.py_func


class SimDriver:
    """Simulated piezo stage implementing ``stagehil.runtime.daq.DaqDriver``.

    Constructing it only stores the options; ``open`` builds the physics for the loop's
    period (and draws the noise from a fresh generator seeded with ``options.seed``, so
    every open replays the same readings). ``read`` advances the physics by one period with
    the held output, then samples the inputs; ``write`` sets the held output.

    For tests and offline analysis the truth is exposed: ``true_position_um`` (the
    undelayed, noise-free position after the last ``read``) and ``piezo_v`` (the amplifier
    output now held).
    """

    Options: ClassVar[type[SimOptions]] = SimOptions

    def __init__(self, options: SimOptions) -> None:
        self.options = options
        self._physics: StagePhysics | None = None
        self._ds: np.ndarray | None = None  # the state vector (D_* slots), built by open()
        self._ai_map: tuple[int, ...] = ()
        self._ao_map: tuple[int, ...] = ()
        self._do_bits = 0
        self.faults: SimFaults | None = None  # the injected faults (options fault_*), built by open()

    # -- lifecycle ---------------------------------------------------------------------------

    def capabilities(self) -> Capabilities:
        return Capabilities(
            name="sim",
            ai_channels=AI_CHANNELS,
            ao_channels=AO_CHANNELS,
            ai_range_v=RANGE_V,
            ao_range_v=RANGE_V,
            ai_bits=self.options.adc_bits,
            ao_bits=self.options.dac_bits,
            di_bits=DIO_BITS,
            do_bits=DIO_BITS,
            ai_noise_v_rms=self.options.noise_nm_rms * 1e-3 / (self.options.travel_um / RANGE_V[1]),
            simulated=True,
        )

    def open(self, period_s: float, ai_channels: tuple[int, ...], ao_channels: tuple[int, ...]) -> None:
        """Build the stage for a loop of period ``period_s`` (s); outputs start at 0 V.

        Raises ``DriverStateError`` if already open and ``ConfigError`` for a bad period, a
        channel the stage does not have, or a resonance at or above the Nyquist frequency.
        """
        if self._physics is not None:
            raise DriverStateError("the simulated stage is already open; close() it before opening it again")
        opts = self.options
        period = check_period(period_s)
        nyquist_hz = 0.5 / period
        if opts.resonance_hz >= nyquist_hz:
            raise ConfigError(
                f"driver.options.resonance_hz = {opts.resonance_hz} Hz is at or above the Nyquist frequency "
                f"{nyquist_hz:g} Hz of a {1.0 / period:g} Hz loop; raise loop.rate_hz or lower resonance_hz"
            )
        ai_map = _check_channels("AI", ai_channels, AI_CHANNELS, "0: position sensor, 1: amplifier monitor")
        ao_map = _check_channels("AO", ao_channels, AO_CHANNELS, "0: amplifier input, 1: unconnected")

        physics = StagePhysics(opts, period)
        self._rng = np.random.default_rng(opts.seed)
        self._noise_v_rms = opts.noise_nm_rms * 1e-3 * 10.0 / opts.travel_um
        n_delay = opts.delay_samples + 1
        ds = np.zeros(D_HEAD + n_delay + NOISE_BLOCK)
        ds[D_V_PER_UM] = 10.0 / opts.travel_um
        for slot, bits in ((D_ADC_PER_LSB, opts.adc_bits), (D_DAC_PER_LSB, opts.dac_bits)):
            lsb_v = (RANGE_V[1] - RANGE_V[0]) / 2**bits
            ds[slot], ds[slot + 1], ds[slot + 2] = 1.0 / lsb_v, lsb_v, 2**bits - 1
        ds[D_GAIN] = opts.amplifier_gain
        ds[D_U_MAX] = opts.u_max_v
        ds[D_DELAY_N] = n_delay
        self._draw_noise(ds)
        self._ds = ds
        self._ai_map = ai_map
        self._ao_map = ao_map
        self._n_ai = len(ai_map)
        self._n_ao = len(ao_map)
        self._sensor_only = ai_map == (0,)
        self._do_bits = 0
        self.safe_state()
        self.faults = SimFaults(opts, period) if SimFaults.configured(opts) else None
        self._physics = physics
        self._kernel_args = (ds, physics.state, physics.hysteresis.state, physics.hysteresis.table)

    def safe_state(self) -> None:
        """All analog outputs to 0 V (amplifier off). Works in any state."""
        ds = self._ds
        if ds is not None:
            ds[D_AO0] = ds[D_AO1] = ds[D_U_PIEZO] = ds[D_MONITOR] = 0.0

    def close(self) -> None:
        """Go to the safe state and release the stage. Idempotent; works even if never opened."""
        self.safe_state()
        self._physics = None
        self._ai_map = ()
        self._ao_map = ()

    # -- hot path ----------------------------------------------------------------------------

    def read(self, ai_v: np.ndarray) -> None:
        """Advance the stage one period with the held output, then sample the opened inputs."""
        if self._physics is None:
            raise DriverStateError("read() on a simulated stage that is not open; call open() first")
        if len(ai_v) != self._n_ai:
            raise ParameterError(f"ai_v must have {self._n_ai} entries (one per opened AI channel), got {len(ai_v)}")
        ds = self._ds
        if ds[D_NOISE_I] == NOISE_BLOCK:
            self._draw_noise(ds)
        sensor_v = _read(*self._kernel_args)
        if self.faults is not None:
            sensor_v = self.faults.on_read(sensor_v)
        if self._sensor_only:
            ai_v[0] = sensor_v
        else:
            for slot, channel in enumerate(self._ai_map):
                ai_v[slot] = sensor_v if channel == 0 else ds[D_MONITOR]

    def write(self, ao_v: np.ndarray) -> None:
        """Hold ``ao_v`` (DAQ volts, one per opened AO channel) until the next write.

        A non-finite value raises ``ParameterError`` and leaves every output unchanged.
        """
        if self._physics is None:
            raise DriverStateError("write() on a simulated stage that is not open; call open() first")
        if len(ao_v) != self._n_ao:
            raise ParameterError(f"ao_v must have {self._n_ao} entries (one per opened AO channel), got {len(ao_v)}")
        values = ao_v.tolist() if type(ao_v) is np.ndarray else [float(v) for v in ao_v]
        for slot, v in enumerate(values):
            if not math.isfinite(v):
                raise ParameterError(
                    f"ao_v[{slot}] (AO {self._ao_map[slot]}) must be finite, got {v!r}; outputs left unchanged"
                )
        if self.faults is not None:
            self.faults.on_write()
        ds = self._ds
        for channel, v in zip(self._ao_map, values):
            if channel == 0:
                _write_ao0(ds, v)
            else:  # AO 1 holds its value and drives nothing
                ds[D_AO1] = _quantize_py(v, ds[D_DAC_PER_LSB], ds[D_DAC_LSB], ds[D_DAC_TOP])

    # -- digital I/O -------------------------------------------------------------------------

    def read_di(self) -> int:
        """The 16 digital inputs, looped back from the digital outputs."""
        if self._physics is None:
            raise DriverStateError("read_di() on a simulated stage that is not open; call open() first")
        return self._do_bits

    def write_do(self, bits: int) -> None:
        """Set the 16 digital outputs (bit i = line i)."""
        if self._physics is None:
            raise DriverStateError("write_do() on a simulated stage that is not open; call open() first")
        if isinstance(bits, bool) or not isinstance(bits, int) or not 0 <= bits < 1 << DIO_BITS:
            raise ParameterError(f"digital output bits must be an int in 0..{(1 << DIO_BITS) - 1}, got {bits!r}")
        self._do_bits = bits

    # -- truth, for tests and analysis -------------------------------------------------------

    @property
    def true_position_um(self) -> float:
        """Position (um) after the last ``read``: before delay, noise and ADC."""
        return 0.0 if self._ds is None else float(self._ds[D_TRUE_Y])

    @property
    def piezo_v(self) -> float:
        """Amplifier output (piezo volts) now held."""
        return 0.0 if self._ds is None else float(self._ds[D_U_PIEZO])

    def _draw_noise(self, ds: np.ndarray) -> None:
        """The next NOISE_BLOCK sensor-noise samples (V) into ``ds``, from the seeded generator."""
        start = D_HEAD + int(ds[D_DELAY_N])
        np.multiply(self._rng.standard_normal(NOISE_BLOCK), self._noise_v_rms, out=ds[start:])
        ds[D_NOISE_I] = 0.0


def _check_channels(kind: str, channels, available: int, legend: str) -> tuple[int, ...]:
    """The requested physical channels as a tuple, or ``ConfigError`` saying what exists."""
    try:
        mapped = tuple(channels)
    except TypeError:
        raise ConfigError(f"{kind} channels must be a sequence of channel numbers, got {channels!r}") from None
    for channel in mapped:
        if isinstance(channel, bool) or not isinstance(channel, (int, np.integer)) or not 0 <= channel < available:
            raise ConfigError(
                f"{kind} channel {channel!r} does not exist: the simulated stage has {kind} channels "
                f"0..{available - 1} ({legend}); check the [io] section"
            )
    if len(set(mapped)) != len(mapped):
        raise ConfigError(f"{kind} channels {mapped} name a channel twice; each may be opened once")
    return tuple(int(c) for c in mapped)
