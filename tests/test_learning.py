"""Learning control's core (stagehil.numerics.learning) on closed loops known exactly.

The loop here is linear and in periodic steady state: each frame's position is the frame's
setpoint through a known frequency response, plus a repeating disturbance and white sensor
noise. What the learner must do on it is what the module docstring promises: converge to the
noise, learn no noise, stay within its bounds, undo a step that made things worse.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from stagehil.errors import ParameterError
from stagehil.numerics.learning import (LearnedTable, Learner, LearnSettings, amplitudes, frame_of, reference_key,
                                        synthesize)

DT = 1e-4  # 10 kHz


def loop_response(f_hz: np.ndarray, *, bw_hz: float = 400.0, delay_samples: float = 2.0, gain: float = 0.95):
    """A closed loop: second-order low-pass at ``bw_hz`` (damping 0.5) and a delay."""
    s = 2j * np.pi * f_hz
    w = 2 * np.pi * bw_hz
    return gain * w * w / (s * s + w * s + w * w) * np.exp(-s * delay_samples * DT)


class PeriodicLoop:
    """y = G r + d + noise, frame by frame in steady state."""

    def __init__(self, n: int, *, noise_um: float = 0.005, seed: int = 0, response=loop_response):
        self.n = n
        self.f = np.fft.rfftfreq(n, DT)
        self.G = response(self.f)
        self.rng = np.random.default_rng(seed)
        self.noise_um = noise_um
        k = np.arange(n)
        self.d = 0.05 * np.sin(2 * np.pi * 3 * k / n) + 0.02  # a repeating rest (hysteresis residue)

    def frame(self, r: np.ndarray) -> np.ndarray:
        y = np.fft.irfft(self.G * np.fft.rfft(r), n=self.n) + self.d
        return y + self.rng.normal(0.0, self.noise_um, self.n)

    def iteration(self, yd: np.ndarray, c: np.ndarray, frames: int = 2) -> np.ndarray:
        return np.concatenate([self.frame(yd + c) - yd for _ in range(frames)])


def triangle_frame(n: int, low: float = 30.0, high: float = 70.0) -> np.ndarray:
    x = (np.arange(n) / n) % 1.0
    return low + (high - low) * (1.0 - np.abs(2.0 * x - 1.0))


def learn(learner: Learner, loop: PeriodicLoop, yd: np.ndarray, iterations: int) -> list[float]:
    errors = []
    for _ in range(iterations):
        e = loop.iteration(yd, learner.correction(), learner.settings.measure_frames)
        errors.append(learner.update(e).rms_error_um)
    return errors


def test_frame_is_the_fewest_whole_periods_on_the_grid():
    assert frame_of(0.01, DT) == (1, 100)
    assert frame_of(1 / 30, DT) == (3, 1000)
    assert frame_of(1.0, DT) == (1, 10000)
    with pytest.raises(ParameterError, match="not a whole number"):
        frame_of(1 / np.pi, DT)
    with pytest.raises(ParameterError, match="four loop periods"):
        frame_of(2e-4, DT)


def test_amplitudes_and_synthesis_are_inverse():
    n = 200
    k = np.arange(n)
    x = 3.0 + 2.0 * np.cos(2 * np.pi * 4 * k / n + 0.3)
    a = amplitudes(x, np.array([0, 4]))
    assert a[0] == pytest.approx(3.0)
    assert abs(a[1]) == pytest.approx(2.0) and np.angle(a[1]) == pytest.approx(0.3)
    np.testing.assert_allclose(synthesize(a, np.array([0, 4]), n), x, atol=1e-12)


def band_floor_um(loop: PeriodicLoop, yd: np.ndarray, max_hz: float) -> float:
    """The error learning cannot remove: the sensor noise, and the reference's content above
    ``max_hz`` as the loop leaves it."""
    spec = np.fft.rfft(yd) * (loop.G - 1.0) * (loop.f > max_hz)
    rest = np.fft.irfft(spec, n=yd.size)
    return float(np.sqrt(np.mean(rest**2) + loop.noise_um**2))


@pytest.mark.parametrize("bw_hz", [400.0, 800.0, 1500.0])
@pytest.mark.parametrize("shape", ["triangle", "sine"])
def test_converges_to_the_floor_on_a_fast_reference(bw_hz, shape):
    n = 100  # 100 Hz at 10 kHz
    yd = triangle_frame(n) if shape == "triangle" else 50 + 20 * np.sin(2 * np.pi * np.arange(n) / n)
    loop = PeriodicLoop(n, response=lambda f: loop_response(f, bw_hz=bw_hz))
    learner = Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0)
    errors = learn(learner, loop, yd, 12)
    floor = band_floor_um(loop, yd, 2500.0)
    assert errors[0] > 10 * floor  # the loop alone is far off
    assert min(errors[:10]) < 1.5 * floor, (floor, errors)  # at the floor within ten iterations
    assert max(errors[1:]) <= 1.1 * errors[0]  # never worse than no learning


def test_learns_no_noise():
    """A loop that tracks exactly: the error is noise alone, and the table stays (near) zero."""
    n = 100
    yd = triangle_frame(n)
    loop = PeriodicLoop(n, noise_um=0.01, response=lambda f: np.ones_like(f, dtype=complex))
    loop.d[:] = 0.0
    learner = Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0)
    errors = learn(learner, loop, yd, 20)
    c = learner.correction()
    assert np.sqrt(np.mean(c * c)) < 0.2 * loop.noise_um  # a few harmonics' noise at most, gained down
    assert np.mean(errors[10:]) < 1.1 * np.mean(errors[:2])


def test_correction_stays_within_its_bounds():
    """A loop that hardly moves at all asks for corrections the caps refuse."""
    n = 100
    yd = triangle_frame(n)
    loop = PeriodicLoop(n, response=lambda f: 0.05 * loop_response(f))
    s = LearnSettings()
    learner = Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0, settings=s)
    learn(learner, loop, yd, 10)
    rng = yd.max() - yd.min()
    cap = s.cap_rel * np.abs(learner.yd_h) + s.cap_abs * rng
    assert np.all(np.abs(learner.C) <= cap * (1 + 1e-9))
    assert np.abs(learner.C[1:]).sum() <= s.cap_total * rng * (1 + 1e-9)


def test_a_step_that_makes_it_worse_is_undone():
    """Converge, then the loop's phase turns by 180 degrees (as if the stage changed): the
    next step grows the error, and it is undone, the best table back and the gains halved."""
    n = 100
    yd = triangle_frame(n)
    loop = PeriodicLoop(n)
    learner = Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0)
    learn(learner, loop, yd, 8)
    best = learner.learned_table().best_rms_um
    gain_before = learner.gain.copy()
    loop.G = loop.G * np.exp(1j * np.pi * (loop.f > 300))  # every harmonic above 300 Hz flips
    outcomes = []
    for _ in range(4):
        e = loop.iteration(yd, learner.correction())
        outcomes.append(learner.update(e))
    assert any(it.undone for it in outcomes)
    assert np.all(learner.gain <= gain_before)
    assert learner.learned_table().best_rms_um == pytest.approx(best)


def test_a_saved_table_starts_converged(tmp_path):
    n = 100
    yd = triangle_frame(n)
    loop = PeriodicLoop(n, seed=1)
    first = Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0)
    learn(first, loop, yd, 10)
    path = tmp_path / "t.json"
    path.write_text(json.dumps(first.learned_table().to_dict()))
    table = LearnedTable.from_dict(json.loads(path.read_text()))
    again = Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0, table=table)
    e = loop.iteration(yd, again.correction())
    assert again.update(e).rms_error_um < 1.5 * table.best_rms_um
    # a table of another frame is not applied
    other = Learner(triangle_frame(200), frame_periods=1, dt_s=DT, max_hz=2500.0, table=table)
    assert not other.from_table and np.all(other.correction() == 0)


def test_key_names_the_reference_rate_and_controller():
    yd = triangle_frame(100)
    k = reference_key(yd, rate_hz=1e4, controller="pid", params={"kp": 1.0})
    assert k == reference_key(yd.copy(), rate_hz=1e4, controller="pid", params={"kp": 1.0})
    assert k != reference_key(yd + 1e-9, rate_hz=1e4, controller="pid", params={"kp": 1.0})
    assert k != reference_key(yd, rate_hz=2e4, controller="pid", params={"kp": 1.0})
    assert k != reference_key(yd, rate_hz=1e4, controller="pid", params={"kp": 2.0})


def test_bad_input_is_refused():
    yd = triangle_frame(100)
    learner = Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0)
    with pytest.raises(ParameterError, match="two whole frames"):
        learner.update(np.zeros(150))
    with pytest.raises(ParameterError, match="finite"):
        learner.update(np.full(200, np.nan))
    assert learner.iterations == []
    with pytest.raises(ParameterError, match="gain"):
        LearnSettings(gain=1.5)
    with pytest.raises(ParameterError, match="fundamental"):
        Learner(yd, frame_periods=1, dt_s=DT, max_hz=50.0)


def test_with_the_sensors_delay_known_the_stage_not_the_sensor_is_where_it_was_commanded():
    """The sensor reads the stage one sample late. Learning the measured error puts the stage
    one sample ahead of the setpoint; learning it aligned by the delay puts it on the setpoint."""
    n = 100
    yd = 50 + 20 * np.sin(2 * np.pi * np.arange(n) / n)
    truth = PeriodicLoop(n, response=lambda f: loop_response(f, bw_hz=800.0, delay_samples=1.0), noise_um=0.0)
    truth.d[:] = 0.0
    sensor = np.exp(-2j * np.pi * truth.f * DT)  # one sample late

    def true_error(learner: Learner, iterations: int) -> float:
        for _ in range(iterations):
            r = yd + learner.correction()
            y_true = np.fft.irfft(truth.G * np.fft.rfft(r), n=n)
            y_meas = np.fft.irfft(sensor * np.fft.rfft(y_true), n=n) + np.random.default_rng(0).normal(0, 0.005, n)
            learner.update(np.tile(y_meas - yd, 2))
        return float(np.sqrt(np.mean((y_true - yd) ** 2)))

    lag = float(np.sqrt(np.mean((np.roll(yd, -1) - yd) ** 2)))  # the stage one sample ahead
    plain = true_error(Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0), 15)
    aligned = true_error(Learner(yd, frame_periods=1, dt_s=DT, max_hz=2500.0, align_samples=1), 15)
    assert plain == pytest.approx(lag, rel=0.2)
    assert aligned < 0.05 * lag
