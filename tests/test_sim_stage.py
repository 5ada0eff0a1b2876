"""The simulated stage (``stagehil_sim``): the driver contract and the physics it claims.

Everything goes through the public interface: ``stagehil.runtime.daq.create_driver("sim", ...)`` and
the driver's read/write, or the physics classes directly where a property is exact only for
the hysteresis alone (wiping-out). Fixed periods, fixed seeds, no wall-clock assertions.
"""

from __future__ import annotations

import math

import numpy as np
import pydantic
import pytest
from numba.core.dispatcher import Dispatcher
from numpy.testing import assert_allclose, assert_array_equal

import stagehil_sim.driver as sim_driver
import stagehil_sim.physics as sim_physics
from stagehil.runtime.daq import DaqDriver, create_driver
from stagehil.errors import ConfigError, DriverStateError, ParameterError
from stagehil_sim import SimDriver, SimOptions
from stagehil_sim.physics import MAX_MEMORY, BoucWenHysteresis, PreisachHysteresis, major_loop

PERIOD_S = 1e-4  # a 10 kHz loop
QUIET = {"noise_nm_rms": 0.0, "creep_pct_per_decade": 0.0}  # the deterministic core of the stage
FINE_ADC = {"adc_bits": 24}


def opened(period_s: float = PERIOD_S, ai=(0,), ao=(0,), **options) -> SimDriver:
    driver = create_driver("sim", options)
    driver.open(period_s, ai, ao)
    return driver


def drive(driver: SimDriver, ao_v) -> np.ndarray:
    """Write each DAQ voltage, then read one period: sensor readings in um (AI 0 first opened)."""
    ao = np.zeros(1)
    ai = np.zeros(1)
    um_per_v = driver.options.travel_um / 10.0
    out = np.empty(len(ao_v))
    for k, v in enumerate(ao_v):
        ao[0] = v
        driver.write(ao)
        driver.read(ai)
        out[k] = ai[0] * um_per_v
    return out


def hold(driver: SimDriver, samples: int) -> np.ndarray:
    """Read ``samples`` periods without writing: sensor readings in um."""
    ai = np.zeros(1)
    um_per_v = driver.options.travel_um / 10.0
    out = np.empty(samples)
    for k in range(samples):
        driver.read(ai)
        out[k] = ai[0] * um_per_v
    return out


def full_stroke_loop(driver: SimDriver, samples_per_stroke: int = 5000, cycles: int = 2):
    """Slow 0 -> 10 -> 0 V triangles; the last cycle as (u ascending, y, u descending, y)."""
    stroke = np.linspace(0.0, 10.0, samples_per_stroke)
    wave = np.tile(np.concatenate((stroke, stroke[::-1])), cycles)
    y = drive(driver, wave)
    latency = driver.options.delay_samples + 1  # the held sample, plus the transport delay
    y = y[latency:]
    u = wave[: y.size] * driver.options.amplifier_gain
    last = slice(y.size - 2 * samples_per_stroke + latency, y.size)
    u, y = u[last], y[last]
    top = int(np.argmax(u))
    return u[:top], y[:top], u[top:][::-1], y[top:][::-1]


def loop_width_pct(driver: SimDriver) -> tuple[float, float]:
    """Measured major-loop width (% of the output range) and mean slope (um/V)."""
    u_up, y_up, u_down, y_down = full_stroke_loop(driver)
    y_down_on_up = np.interp(u_up, u_down, y_down)
    output_range = max(y_up.max(), y_down.max()) - min(y_up.min(), y_down.min())
    slope = output_range / (u_up.max() - u_up.min())
    return 100.0 * float(np.max(y_down_on_up - y_up)) / output_range, slope


# -- discovery and options -----------------------------------------------------------------


def test_entry_point_creates_the_sim_driver():
    driver = create_driver("sim", {"seed": 3, "resonance_hz": 900.0})
    assert isinstance(driver, SimDriver)
    assert isinstance(driver, DaqDriver)
    assert driver.options == SimOptions(seed=3, resonance_hz=900.0)
    caps = driver.capabilities()
    assert caps.simulated and caps.ao_channels == 2 and caps.ai_channels >= 2
    assert caps.ai_range_v == (0.0, 10.0) and caps.ao_range_v == (0.0, 10.0)
    assert (caps.ai_bits, caps.ao_bits) == (12, 12)


@pytest.mark.parametrize(
    ("options", "key"),
    [
        ({"resonanse_hz": 800.0}, "driver.options.resonanse_hz"),
        ({"hysteresis": "kp"}, "driver.options.hysteresis"),
        ({"damping_ratio": -0.1}, "driver.options.damping_ratio"),
        ({"adc_bits": 32}, "driver.options.adc_bits"),
        ({"asymmetry": 1.0}, "driver.options.asymmetry"),
    ],
)
def test_bad_options_are_config_errors_naming_the_key(options, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        create_driver("sim", options)


def test_options_are_frozen():
    with pytest.raises(pydantic.ValidationError, match="frozen"):
        SimOptions().seed = 1


def test_resonance_at_or_above_nyquist_is_rejected_at_open():
    driver = create_driver("sim", {"resonance_hz": 800.0})
    with pytest.raises(ConfigError, match=r"driver\.options\.resonance_hz"):
        driver.open(1e-3, (0,), (0,))  # Nyquist 500 Hz
    driver.open(5e-4, (0,), (0,))  # Nyquist 1 kHz: fine
    driver.close()


@pytest.mark.parametrize(("ai", "ao"), [((2,), (0,)), ((0,), (2,)), ((0, 0), (0,)), ((-1,), (0,))])
def test_channels_are_checked_against_the_capabilities(ai, ao):
    driver = create_driver("sim")
    with pytest.raises(ConfigError, match="channel"):
        driver.open(PERIOD_S, ai, ao)
    with pytest.raises(DriverStateError):  # a failed open leaves it closed ...
        driver.read(np.zeros(1))
    driver.open(PERIOD_S, (0,), (0,))  # ... and openable
    driver.close()


def test_bad_period_is_a_config_error():
    with pytest.raises(ConfigError, match="period"):
        create_driver("sim").open(0.0, (0,), (0,))


# -- lifecycle -------------------------------------------------------------------------------


def test_io_before_open_is_a_state_error():
    driver = create_driver("sim")
    for call in (
        lambda: driver.read(np.zeros(1)),
        lambda: driver.write(np.zeros(1)),
        driver.read_di,
        lambda: driver.write_do(1),
    ):
        with pytest.raises(DriverStateError, match="open"):
            call()


def test_open_twice_is_a_state_error():
    driver = opened()
    with pytest.raises(DriverStateError, match="already open"):
        driver.open(PERIOD_S, (0,), (0,))


def test_close_is_idempotent_and_safe_even_if_never_opened():
    create_driver("sim").close()
    driver = opened()
    drive(driver, [5.0] * 10)
    driver.safe_state()
    assert driver.piezo_v == 0.0
    driver.close()
    driver.close()
    with pytest.raises(DriverStateError):
        driver.read(np.zeros(1))


def test_safe_state_puts_the_outputs_to_zero_volts():
    driver = opened(**QUIET, **FINE_ADC)
    drive(driver, [6.0] * 100)
    assert driver.piezo_v > 0.0
    driver.safe_state()
    assert driver.piezo_v == 0.0
    assert hold(driver, 2000)[-1] == pytest.approx(0.0, abs=1e-6)  # the stage returns to 0


def test_nan_write_raises_and_changes_nothing():
    twin, driver = opened(), opened()
    drive(twin, [3.0] * 5)
    drive(driver, [3.0] * 5)
    held = driver.piezo_v
    for bad in (math.nan, math.inf):
        with pytest.raises(ParameterError, match="finite"):
            driver.write(np.array([bad]))
        assert driver.piezo_v == held
    # Exact: the same compiled code on the same numbers in one process, on any machine.
    assert_array_equal(hold(driver, 50), hold(twin, 50))


def test_wrong_array_length_is_a_parameter_error():
    driver = opened()
    with pytest.raises(ParameterError, match="entries"):
        driver.write(np.zeros(2))
    with pytest.raises(ParameterError, match="entries"):
        driver.read(np.zeros(3))


def test_digital_outputs_loop_back_to_the_inputs():
    driver = opened()
    assert driver.read_di() == 0
    driver.write_do(0xA5F0)
    assert driver.read_di() == 0xA5F0
    with pytest.raises(ParameterError):
        driver.write_do(1 << 16)


def test_channel_lists_map_to_physical_channels():
    driver = opened(ai=(1, 0), ao=(1, 0), **QUIET)
    driver.write(np.array([7.0, 2.5]))  # AO 1 (unconnected) = 7 V, AO 0 (amplifier) = 2.5 V
    assert driver.piezo_v == pytest.approx(25.0)
    ai = np.zeros(2)
    for _ in range(2000):
        driver.read(ai)
    assert ai[0] == pytest.approx(2.5, abs=10.0 / 4096)  # amplifier monitor, u / gain
    assert ai[1] * 10.0 == pytest.approx(driver.true_position_um, abs=2 * 100.0 / 4096)


# -- determinism, delay, converters ------------------------------------------------------------


def test_same_seed_same_readings_and_reopen_replays():
    wave = 5.0 + 4.0 * np.sin(np.linspace(0.0, 20.0, 2000))
    a = drive(opened(seed=7, **FINE_ADC), wave)
    b = drive(opened(seed=7, **FINE_ADC), wave)
    c = drive(opened(seed=8, **FINE_ADC), wave)
    assert_array_equal(a, b)  # exact: the same code, seed and numpy in one process
    assert not np.array_equal(a, c)
    # 3 nm RMS each; the standard deviation of 2000 samples is good to ~1.6 %: rel=0.1 is 6 sigma.
    assert np.std(a - c) == pytest.approx(3e-3 * math.sqrt(2), rel=0.1)
    driver = opened(seed=7, **FINE_ADC)
    drive(driver, wave[:100])
    driver.close()
    driver.open(PERIOD_S, (0,), (0,))
    assert_array_equal(drive(driver, wave), a)


@pytest.mark.parametrize("delay", [0, 1, 7])
def test_delay_samples_shifts_the_response_exactly(delay):
    wave = 5.0 + 4.0 * np.sin(np.linspace(0.0, 30.0, 1500))
    reference = drive(opened(delay_samples=0, **QUIET), wave)
    delayed = drive(opened(delay_samples=delay, **QUIET), wave)
    assert_array_equal(delayed[:delay], 0.0)
    # Exact on any machine: both stages compute the same numbers with the same code, and the
    # delay line only copies them (no noise here to draw).
    assert_array_equal(delayed[delay:], reference[: reference.size - delay])


def test_dac_quantisation_holds_sub_lsb_changes():
    driver = opened(dac_bits=8, **QUIET)
    lsb_v = 10.0 / 2**8
    driver.write(np.array([100 * lsb_v]))
    u0 = driver.piezo_v
    assert u0 == pytest.approx(100 * lsb_v * 10.0)
    driver.write(np.array([100.4 * lsb_v]))
    assert driver.piezo_v == u0
    driver.write(np.array([101.0 * lsb_v]))
    assert driver.piezo_v == pytest.approx(u0 + lsb_v * 10.0)
    driver.write(np.array([12.0]))  # above the range: the top code
    assert driver.piezo_v == pytest.approx(255 * lsb_v * 10.0)
    driver.write(np.array([-3.0]))
    assert driver.piezo_v == 0.0


def test_amplifier_clips_at_u_max():
    driver = opened(amplifier_gain=20.0, u_max_v=100.0, **QUIET)
    driver.write(np.array([8.0]))
    assert driver.piezo_v == 100.0


def test_adc_readback_moves_in_lsb_steps():
    driver = opened(adc_bits=8, **QUIET)
    lsb_v = 10.0 / 2**8
    volts = drive(driver, np.linspace(0.0, 10.0, 3000)) / 10.0  # travel 100 um: 10 um per V
    codes = volts / lsb_v
    # Readings are code * LSB, here scaled by 10 and back: a few roundings, ~1e-13 of a code.
    assert_allclose(codes, np.round(codes), atol=1e-9)
    steps = np.diff(np.round(codes))
    assert set(np.unique(steps)) <= {0.0, 1.0}  # a slow ramp: never skips a code
    assert volts.max() <= 255 * lsb_v + 1e-12


# -- physics: hysteresis -----------------------------------------------------------------------


@pytest.mark.parametrize(("pct", "asymmetry"), [(12.0, 0.0), (5.0, 0.5), (25.0, -0.5)])
def test_preisach_loop_width_and_mean_slope_at_full_stroke(pct, asymmetry):
    driver = opened(hysteresis_pct=pct, asymmetry=asymmetry, **QUIET)
    width, slope = loop_width_pct(driver)
    assert width == pytest.approx(pct, abs=1.0)
    assert slope == pytest.approx(0.75, rel=0.01)


def test_bouc_wen_defaults_give_about_twelve_percent():
    width, slope = loop_width_pct(opened(hysteresis="bouc-wen", **QUIET))
    assert width == pytest.approx(12.0, abs=1.5)
    assert slope == pytest.approx(0.75, rel=0.02)
    assert major_loop(BoucWenHysteresis(0.29, 2.0, 1.0, 1.0))[0] == pytest.approx(0.12, abs=0.005)


def test_no_hysteresis_is_linear():
    driver = opened(hysteresis="none", **QUIET, **FINE_ADC)
    width, slope = loop_width_pct(driver)
    assert width < 0.1
    assert slope == pytest.approx(0.75, rel=1e-3)


def test_loops_are_counter_clockwise():
    u_up, y_up, u_down, y_down = full_stroke_loop(opened(**QUIET))
    assert np.all(np.interp(u_up, u_down, y_down) >= y_up - 0.05)  # descending above ascending


def ramp(start: float, end: float, samples: int = 50) -> list[float]:
    return np.linspace(start, end, samples)[1:].tolist()


def test_preisach_wiping_out_restores_reversal_points_exactly():
    h = PreisachHysteresis(0.12, 0.3)
    for x in ramp(0.0, 0.9) + ramp(0.9, 0.2):
        h.step(x)
    at_min = h.step(0.2)
    memory_at_min = h.memory
    for x in ramp(0.2, 0.7):
        at_max = h.step(x)
    # Nested minor loops inside (0.2, 0.7), then back to the reversal points.
    for x in ramp(0.7, 0.4) + ramp(0.4, 0.6) + ramp(0.6, 0.45) + ramp(0.45, 0.7):
        y = h.step(x)
    # Exact on any machine: back at a reversal point the output is the same stored running
    # sum plus the same Everett look-up as when the point was first reached.
    assert y == at_max
    for x in ramp(0.7, 0.3) + ramp(0.3, 0.5) + ramp(0.5, 0.2):
        y = h.step(x)
    assert y == at_min
    assert h.memory == memory_at_min
    # Above the first maximum the whole history is wiped: back on the virgin branch.
    for x in ramp(0.2, 1.0):
        y = h.step(x)
    assert y == pytest.approx(1.0, abs=1e-12)  # T(1, 0) / T(1, 0): a few roundings of numbers <= 1
    assert h.memory == (0.0,)


def test_preisach_is_continuous_at_reversals_and_rate_independent():
    h = PreisachHysteresis(0.12)
    for x in ramp(0.0, 0.8):
        h.step(x)
    y_top = h.step(0.8)
    # Continuous: a 1e-9 step moves the output by at most the Everett slope (< 10) times 1e-9.
    assert h.step(0.8 - 1e-9) == pytest.approx(y_top, abs=1e-8)
    coarse = PreisachHysteresis(0.12)
    fine = PreisachHysteresis(0.12)
    path = [0.0, 0.8, 0.3, 0.6]
    for start, end in zip(path, path[1:]):
        y_coarse = coarse.step(end)
        for x in ramp(start, end, 500):
            y_fine = fine.step(x)
        # The same reversal points give the same stored sums and one look-up each: any
        # difference is the rounding of a few additions of numbers <= 1 (~1e-16).
        assert y_fine == pytest.approx(y_coarse, abs=1e-12)


def test_preisach_memory_stays_bounded():
    h = PreisachHysteresis(0.12)
    for k in range(400):  # ever-narrower nested reversals around 0.5
        h.step(0.5 + 0.45 * (-0.98) ** k)
        assert len(h.memory) <= MAX_MEMORY
    assert 0.0 <= h.step(0.5) <= 1.0


def test_preisach_output_is_monotone_on_each_branch():
    h = PreisachHysteresis(0.12, 0.7)
    ys = [h.step(x) for x in ramp(0.0, 1.0, 801) + ramp(1.0, 0.35, 401) + ramp(0.35, 0.9, 401)]
    d = np.diff(ys)
    assert np.all(d[:799] >= 0) and np.all(d[799:1199] <= 0) and np.all(d[1199:] >= 0)


# -- physics: resonance and creep --------------------------------------------------------------


def test_step_response_overshoot_and_ringing_match_the_resonance():
    driver = opened(hysteresis="none", delay_samples=0, **QUIET, **FINE_ADC)
    y = np.concatenate((drive(driver, [5.0]), hold(driver, 600)))
    final = 0.75 * 50.0
    zeta, fn = 0.1, 800.0
    overshoot = (y.max() - final) / final
    assert overshoot == pytest.approx(math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2)), abs=0.015)
    # The ZOH discretisation is exact: samples lie on the continuous step response.
    t = np.arange(1, y.size + 1) * PERIOD_S
    wn, wd = 2 * math.pi * fn, 2 * math.pi * fn * math.sqrt(1 - zeta**2)
    exact = final * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * np.sin(wd * t)))
    # What separates them is the 24-bit ADC's rounding, half an LSB = 3e-6 um (measured 3.0e-6);
    # np.exp/np.cos rounding (CPU-dependent, ~1e-14 um) is far below. 1e-4 um: ~30x margin.
    assert_allclose(y, exact, atol=1e-4)
    # Ringing frequency from the zero crossings of y - final.
    e = y - final
    k = np.flatnonzero(np.sign(e[1:]) != np.sign(e[:-1]))[:12]
    crossings = t[k] - e[k] * PERIOD_S / (e[k + 1] - e[k])
    ringing_hz = 0.5 / np.mean(np.diff(crossings))
    assert ringing_hz == pytest.approx(fn, rel=0.02)


def test_creep_rises_about_its_percentage_per_decade():
    period = 5e-4  # 2 kHz keeps 10 s short; the resonance is still below Nyquist
    driver = opened(period, hysteresis="none", noise_nm_rms=0.0, delay_samples=0, creep_pct_per_decade=1.0, **FINE_ADC)
    y = drive(driver, [5.0]).tolist() + hold(driver, 20_000).tolist()
    static = 0.75 * 50.0
    at = lambda t_s: y[round(t_s / period) - 1]  # noqa: E731
    per_decade_pct = 100.0 * (at(10.0) - at(0.1)) / static / 2.0
    assert per_decade_pct == pytest.approx(1.0, abs=0.15)
    assert at(1.0) - at(0.1) == pytest.approx(at(10.0) - at(1.0), rel=0.2)  # logarithmic, not exponential
    assert at(10.0) < static  # still creeping towards the static gain


# -- the compiled stage against its own Python original ---------------------------------------


def _python_kernels(monkeypatch) -> set[str]:
    """Rebind every compiled kernel of the stage's modules to its ``.py_func``, numba's
    pure-Python original of the same function. The kernels reach each other through these
    module-level names (the driver's ``read`` calls ``_read``, which calls ``physics_step``,
    which calls ``hysteresis_step`` ...), so with all of them swapped the whole stage runs as
    Python, in this process, with this numpy. Returns the names swapped."""
    swapped = set()
    for module in (sim_physics, sim_driver):
        for name, obj in list(vars(module).items()):
            if isinstance(obj, Dispatcher):
                monkeypatch.setattr(module, name, obj.py_func)
                swapped.add(f"{module.__name__}.{name}")
    return swapped


STAGE_KERNELS = {
    "stagehil_sim.physics." + name
    for name in ("_everett", "_preisach_reset", "_preisach_step", "_bouc_wen_step", "hysteresis_step", "physics_step")
} | {"stagehil_sim.driver." + name for name in ("physics_step", "quantize", "_read", "_write_ao0")}


def _rich_drive(n: int = 3000) -> np.ndarray:
    """DAQ volts at 10 kHz: a triangle with a fast sine on top, reversing on every scale,
    clipped past both ends of the DAC range."""
    t = np.arange(n) * 1e-4
    tri = 5.0 + 4.5 * (2 * np.abs((t * 13.0) % 1.0 - 0.5) * 2 - 1)
    return np.clip(tri + 0.8 * np.sin(2 * np.pi * 130 * t) + 0.3 * np.sin(2 * np.pi * 11 * t), -0.5, 10.5)


def _stage_readings(options: dict) -> np.ndarray:
    """Per sample of ``_rich_drive``: AI 0 (sensor, V), AI 1 (monitor, V), the true position
    (um) and the piezo voltage (V); default seed, so noise and creep are on."""
    drive_v = _rich_drive()
    driver = opened(ai=(0, 1), **options)
    ai, ao = np.zeros(2), np.zeros(1)
    out = np.empty((drive_v.size, 4))
    for k, v in enumerate(drive_v):
        ao[0] = v
        driver.write(ao)
        driver.read(ai)
        out[k] = ai[0], ai[1], driver.true_position_um, driver.piezo_v
    return out


def _assert_same_codes(got: np.ndarray, want: np.ndarray, lsb: float, what: str) -> None:
    """Converter outputs (multiples of ``lsb``) from inputs that agree within rounding.

    A code can differ only where the unquantised value lies within that rounding (~1e-13 V
    for the sensor, from the ~1e-12 um bound below) of a code boundary (one every 2.4 mV):
    about 1e-10 of the samples, so in practice never. Allowed: a difference of exactly one
    code, on at most one sample in a thousand.
    A real fault (a sample of delay, a wrong noise draw, a wrong scale) moves several codes
    or many samples."""
    steps = np.round((got - want) / lsb)
    assert_allclose(got - want, steps * lsb, rtol=0, atol=1e-9 * lsb, err_msg=f"{what}: not whole codes apart")
    assert np.abs(steps).max() <= 1, (what, np.abs(steps).max())
    assert np.count_nonzero(steps) <= got.size // 1000, (what, np.count_nonzero(steps))


@pytest.mark.parametrize(
    "options",
    [
        pytest.param({}, id="preisach"),
        pytest.param({"hysteresis_pct": 25.0, "asymmetry": -0.5}, id="preisach-wide-asymmetric"),
        pytest.param({"hysteresis": "bouc-wen"}, id="bouc-wen"),
        pytest.param({"hysteresis": "bouc-wen", "bw_n": 2.5}, id="bouc-wen-n2.5"),  # a real pow() per sub-step
        pytest.param({"hysteresis": "none", "delay_samples": 3}, id="none-delay3"),
    ],
)
def test_the_compiled_stage_reads_what_its_python_original_reads(options, monkeypatch):
    """The per-sample stage (hysteresis, creep, resonance, delay, noise, converters) runs as
    compiled kernels; each kernel's ``.py_func`` is the same function as plain Python. Both
    run here, in one process with one numpy, so the Everett table, the ZOH matrices, the
    exp() of the creep decays and the noise stream are the same numbers for both: only the
    kernels' code differs."""
    compiled = _stage_readings(options)
    with monkeypatch.context() as m:
        assert _python_kernels(m) >= STAGE_KERNELS
        python = _stage_readings(options)
    assert sim_driver._read is not sim_driver._read.py_func  # compiled again for the next test

    # The true position (um; up to ~130 here, the clipped drive makes the resonance ring).
    # Same IEEE-754 operations in the same order, so on one machine the two agree to the last
    # bit; what a compiler may legitimately change is rounding, an ulp (2.8e-14 um at 128 um)
    # here and there, e.g. with its own pow() in Bouc-Wen.
    # The hysteresis is continuous in its input and the rest is linear and stable (the
    # resonance's impulse response sums to about 1 / (zeta wn dt) = 20 in magnitude, the creep
    # modes are unit-gain lags), so an ulp per sample stays around 1e-12 um over the run.
    # 1e-9 um leaves a factor 1000 and is 7 orders below one ADC step (0.024 um).
    assert_allclose(python[:, 2], compiled[:, 2], rtol=0, atol=1e-9)
    adc_lsb_v = 10.0 / 2**12
    _assert_same_codes(python[:, 0], compiled[:, 0], adc_lsb_v, "AI 0, the sensor")
    _assert_same_codes(python[:, 1], compiled[:, 1], adc_lsb_v, "AI 1, the monitor")
    _assert_same_codes(python[:, 3], compiled[:, 3], 10.0 / 2**12 * 10.0, "piezo volts (DAC x amplifier)")
    # The comparison has teeth: the drive clips at 0 V, nearly spans the stroke, and moves.
    assert compiled[:, 3].min() == 0.0 and compiled[:, 3].max() > 95.0
    assert np.ptp(compiled[:, 2]) > 50.0 and np.unique(compiled[:, 0]).size > 1000


@pytest.mark.parametrize("x", [-0.1, 1.5, math.nan, math.inf])
@pytest.mark.parametrize("model", [lambda: PreisachHysteresis(0.12), lambda: BoucWenHysteresis(0.29, 2.0, 1.0, 1.0)])
def test_a_hysteresis_refuses_inputs_outside_the_unit_interval(model, x):
    h = model()
    with pytest.raises(ParameterError):
        h.step(x)
    assert h.step(0.5) == model().step(0.5)  # and nothing changed


@pytest.mark.parametrize("damping_ratio", [0.0, 0.02, 0.1, 0.7, 1.0, 1.0 - 1e-12, 3.0])
@pytest.mark.parametrize("resonance_hz", [50.0, 800.0, 4000.0])
def test_the_resonance_state_space_is_the_exact_zoh_of_the_matrix_exponential(resonance_hz, damping_ratio):
    from scipy.linalg import expm

    from stagehil.numerics.plant import resonance_state_space

    dt = 1e-4
    wn = 2 * np.pi * resonance_hz
    augmented = np.zeros((3, 3))  # expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, 1]]
    augmented[:2, :2] = [[0.0, 1.0], [-wn * wn, -2.0 * damping_ratio * wn]]
    augmented[:2, 2] = [0.0, wn * wn]
    exact = expm(augmented * dt)
    ad, bd, c = resonance_state_space(resonance_hz, damping_ratio, dt)
    assert_allclose(ad, exact[:2, :2], rtol=1e-9, atol=1e-12 * np.abs(exact[:2, :2]).max())
    assert_allclose(bd, exact[:2, 2], rtol=1e-9, atol=1e-12 * np.abs(exact[:2, 2]).max())
    assert_array_equal(c, [1.0, 0.0])
