"""What a stage can follow (``stagehil.numerics.reach``), judged from the committed small stage
model (tests/fixtures/sim-kp-tiny.json: the default simulated stage, 800 Hz, damping 0.1,
0.75 um/V), and refused offline in `stagehil simulate` as the daemon refuses it at load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from harness import FIXTURES, run_cli
from stagehil.errors import ParameterError
from stagehil.numerics.reach import MAX_SHARE_ABOVE_RESONANCE, ReachLimits, ReferenceUnreachable, check_reach, demand
from stagehil.numerics.reference import parse_reference
from stagehil.runtime.stagefile import load_stage_model

DT = 1e-4


@pytest.fixture(scope="module")
def stage():
    return load_stage_model(FIXTURES / "sim-kp-tiny.json")


def limits(stage, **safety) -> ReachLimits:
    return ReachLimits.of(stage, dt_s=DT, **{"u_min_v": 0.0, "u_max_v": 100.0, "slew_v_per_s": 1e6, **safety})


def refusal(stage, spec: str, **safety) -> ReferenceUnreachable:
    ref = parse_reference(spec, dt_s=DT, duration_s=1.0)
    with pytest.raises(ReferenceUnreachable) as info:
        check_reach(ref.yd_um, limits(stage, **safety), name=spec, period_s=ref.period_s)
    assert isinstance(info.value, ParameterError)  # bad input: exit 2 on the command line
    return info.value


def test_the_limits_are_the_models(stage):
    lim = limits(stage)
    assert lim.resonance_hz == pytest.approx(800.0, rel=0.01)
    lo, hi = lim.h_range_um
    assert lo == pytest.approx(0.0, abs=0.5) and hi == pytest.approx(75.0, rel=0.02)  # 0..100 V at 0.75 um/V
    assert lim.gain_um_per_v == pytest.approx(0.75, rel=0.02)
    assert ReachLimits.from_dict(json.loads(json.dumps(lim.as_dict()))) == lim  # the daemon passes it as JSON


# A fifth of the 0..100 um travel either side of its middle (40 %), at fr/8 and fr/10 (the
# fast-scan bars), the paper's references, the default raster at 100 Hz, a chirp and a step.
@pytest.mark.parametrize("spec", ["sine:center=37.5,amplitude=15,freq=100", "triangle:low=22.5,high=52.5,freq=80",
                                  "sine:center=25,amplitude=20,freq=100", "triangle:low=5,high=45,freq=100",
                                  "raster:freq=100", "paper-triangle", "paper-complex", "chirp", "step"])
def test_what_the_stage_can_follow_is_admitted(stage, spec):
    ref = parse_reference(spec, dt_s=DT, duration_s=1.0)
    d = check_reach(ref.yd_um, limits(stage), name=spec, period_s=ref.period_s)
    assert d.share_above_resonance <= MAX_SHARE_ABOVE_RESONANCE


def test_a_fast_sine_is_refused_naming_its_harmonic_the_resonance_and_the_rate_that_would_do(stage):
    exc = refusal(stage, "sine:center=25,amplitude=20,freq=1000")
    assert exc.reach == "bandwidth"
    message = str(exc)
    assert "20 um at 1000 Hz" in message and "first resonance, 800 Hz" in message
    assert "100.0 %" not in message and "at most 1 %" in message
    assert "the same shape at 800 Hz or less" in message


def test_a_triangle_too_fast_for_its_corners_is_refused_and_the_rounded_raster_is_not(stage):
    assert refusal(stage, "triangle:low=5,high=45,freq=250").reach == "bandwidth"
    ref = parse_reference("raster:low=5,high=45,freq=150,turn=0.3", dt_s=DT, duration_s=1.0)
    check_reach(ref.yd_um, limits(stage), period_s=ref.period_s)


def test_a_drive_beyond_the_amplifier_is_refused_with_both_ranges(stage):
    # 5..95 um needs about 7..127 V at 0.75 um/V: past the 100 V the safety limits allow.
    exc = refusal(stage, "sine:center=50,amplitude=45,freq=50")
    assert exc.reach == "range" and "0..100 V ([safety] u_min_v, u_max_v) reach" in str(exc)
    # Narrower safety limits narrow what can be reached.
    assert refusal(stage, "sine:center=25,amplitude=20,freq=10", u_max_v=50.0).reach == "range"


def test_a_slew_beyond_the_limit_is_refused_with_the_factor(stage):
    ref = parse_reference("sine:center=25,amplitude=20,freq=100", dt_s=DT, duration_s=1.0)
    needed = demand(ref.yd_um, limits(stage)).slew_v_per_s
    # 20 um at 100 Hz through 0.75 um/V: about 2 pi 100 * 26.7 V = 17 kV/s (less with the resonance's help).
    assert 1.2e4 < needed < 2.0e4
    exc = refusal(stage, "sine:center=25,amplitude=20,freq=100", slew_v_per_s=needed / 2)
    assert exc.reach == "slew" and "2x slower" in str(exc) and "[safety] slew_v_per_s" in str(exc)


def test_a_long_reference_is_judged_over_all_of_it(stage):
    slow = parse_reference("sine:center=25,amplitude=20,freq=5", dt_s=DT, duration_s=20.0).yd_um
    fast = parse_reference("sine:center=25,amplitude=20,freq=1000", dt_s=DT, duration_s=2.0).yd_um
    with pytest.raises(ReferenceUnreachable, match="1000 Hz"):  # the fast part sits in a later segment
        check_reach(np.concatenate((slow, fast)), limits(stage))


def test_simulate_refuses_what_the_stage_cannot_follow_before_it_runs(tiny_model, tmp_path):
    _, config = tiny_model
    out = tmp_path / "run.h5"
    proc = run_cli("simulate", "--config", str(config), "--controller", "adaptive-kp-inverse", "--reference",
                   "sine:center=25,amplitude=20,freq=1000", "--duration", "0.5", "--record", str(out), "--json")
    assert proc.returncode == 2 and proc.stdout == "", proc.stderr
    assert "cannot be followed" in proc.stderr and "1000 Hz" in proc.stderr
    assert not out.exists()


@pytest.mark.parametrize("damping", [0.02, 0.1, 0.7])
@pytest.mark.parametrize("resonance_hz", [150.0, 800.0, 3900.0])
def test_on_any_stage_the_fast_scan_bars_are_admitted_and_a_sine_above_the_resonance_is_not(stage, resonance_hz,
                                                                                           damping):
    import dataclasses

    lim = dataclasses.replace(limits(stage), modes=((resonance_hz, damping, 1.0),))
    for spec in (f"sine:center=37,amplitude=20,freq={resonance_hz / 8}",  # 40 % of the travel at fr/8
                 f"triangle:low=17,high=57,freq={resonance_hz / 10}",  # and at fr/10
                 f"raster:low=17,high=57,freq={resonance_hz / 8}"):
        ref = parse_reference(spec, dt_s=DT, duration_s=1.0)
        check_reach(ref.yd_um, lim, name=spec, period_s=ref.period_s)
    ref = parse_reference(f"sine:center=37,amplitude=20,freq={min(1.25 * resonance_hz, 4900.0)}", dt_s=DT,
                          duration_s=1.0)
    with pytest.raises(ReferenceUnreachable, match="above the stage's first resonance"):
        check_reach(ref.yd_um, lim)


def claimed(stage, controller: str, follows_hz: float | None) -> ReachLimits:
    """The limits with ``controller`` running, `tune` having found it following to ``follows_hz``."""
    entry = stage.tuned(controller)
    model = stage.with_controllers({controller: entry.model_copy(update={"follows_hz": follows_hz})})
    return ReachLimits.of(model, dt_s=DT, u_min_v=0.0, u_max_v=100.0, slew_v_per_s=1e6, controller=controller)


@pytest.mark.parametrize("spec, rate_hz", [("sine:center=37.5,amplitude=15,freq=50", 50.0),
                                            ("triangle:low=22.5,high=52.5,freq=50", 50.0),
                                            ("raster:low=22.5,high=52.5,freq=40", 40.0),
                                            ("paper-complex", 5.0)])
def test_a_references_rate_is_where_most_of_its_content_lies(stage, spec, rate_hz):
    """A triangle's and a raster's harmonics carry under 5 % of their content: their rate is the line rate."""
    ref = parse_reference(spec, dt_s=DT, duration_s=1.0)
    assert demand(ref.yd_um, limits(stage)).rate_hz == pytest.approx(rate_hz, rel=0.02)


def test_a_reference_faster_than_the_controller_follows_is_refused_for_it_alone(stage):
    """`tune` found the adaptive law following to 50 Hz here: a 100 Hz sine is refused for it,
    naming the rate, the claim and what would pass; at 50 Hz, and for a controller that
    follows faster, it is admitted."""
    fast = parse_reference("sine:center=37.5,amplitude=15,freq=100", dt_s=DT, duration_s=1.0)
    with pytest.raises(ReferenceUnreachable) as info:
        check_reach(fast.yd_um, claimed(stage, "adaptive-kp-inverse", 50.0), name="the sine", period_s=fast.period_s)
    exc = info.value
    assert exc.reach == "controller"
    message = str(exc)
    assert "controller 'adaptive-kp-inverse'" in message and "following up to 50 Hz" in message
    assert "below 100" in message and "(the same shape at 50 Hz or less would pass this test)" in message
    check_reach(fast.yd_um, claimed(stage, "inverse-feedforward+pid", 400.0), period_s=fast.period_s)
    check_reach(fast.yd_um, claimed(stage, "adaptive-kp-inverse", None), period_s=fast.period_s)  # not judged
    at_claim = parse_reference("sine:center=37.5,amplitude=15,freq=50", dt_s=DT, duration_s=1.0)
    check_reach(at_claim.yd_um, claimed(stage, "adaptive-kp-inverse", 50.0), period_s=at_claim.period_s)
    lim = claimed(stage, "adaptive-kp-inverse", 50.0)
    assert ReachLimits.from_dict(json.loads(json.dumps(lim.as_dict()))) == lim  # the daemon passes it as JSON
