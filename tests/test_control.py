"""Controllers through their public interface: registry, output contract, reset, parameters, surface maths.

In-process and fast: controllers are built with ``stagehil.control.create_controller`` on the
context ``ControllerContext.from_config`` gives the simulator, with a KP model that the
real ``stagehil identify`` writes once per session.
"""

from __future__ import annotations

import dataclasses

import math
import re
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stagehil.config import load_config
from stagehil.control import ControllerContext, controller_names, create_controller
from stagehil.control._surface import SurfaceLaw, diophantine, nominal_theta, resonance_notch, surface_polynomial
from stagehil.errors import ParameterError
from stagehil.numerics.stagemodel import StageModel
from stagehil.runtime.stagefile import load_stage_model, save_stage_model
from stagehil.numerics.plant import discretize_resonance

EXPECTED_CONTROLLERS = {
    "adaptive-kp",
    "adaptive-kp-inverse",
    "smc",
    "pid",
    "inverse-feedforward",
    "inverse-feedforward+pid",
    "open-loop",
}
NEEDS_MODEL = ("adaptive-kp", "adaptive-kp-inverse", "inverse-feedforward", "inverse-feedforward+pid")
MODEL_FREE = ("smc", "pid", "open-loop")

# Valid but aggressive parameters, so the fuzzing also reaches the code paths the defaults leave
# idle (large gains, every estimator option, a boundary layer far thinner than any error).
STRESS_PARAMS = {
    "adaptive-kp": {"kappa": 0.6, "gamma": 1.9, "bias": True, "bias_gain": 0.5, "leakage": 0.1,
                    "decorrelate": True, "zoh_tap": True, "eta_v_per_um": 1000.0, "dead_zone_um": 0.0},
    "adaptive-kp-inverse": {"kappa": 0.6, "gamma": 1.9, "bias": True, "bias_gain": 0.5, "leakage": 0.1,
                            "decorrelate": False, "zoh_tap": False, "dead_zone_um": 0.0,
                            "observer_gain": 0.01, "observer_offset_gain": 0.1},
    "smc": {"q_per_s": 4000.0, "eps_um_per_s": 1e6, "ki_per_s": 1e5, "phi_um": 1e-9},
    "pid": {"kp": 0.4, "ki_per_s": 1500.0, "kd_s": 1e-4, "lead_samples": 0},
    "inverse-feedforward": {"lead_samples": 0},
    "inverse-feedforward+pid": {"kp": 0.4, "ki_per_s": 1500.0, "kd_s": 1e-4},
    "open-loop": {"gain_um_per_v": 1e-300, "offset_um": 1e300},
}




@pytest.fixture(scope="session")
def cfg(tiny_model):
    """config/sim.toml on the committed small stage model (conftest's ``tiny_model``)."""
    return load_config(tiny_model[1])


@pytest.fixture(scope="session")
def model_doc(cfg):
    assert cfg.model_path.is_file()
    return load_stage_model(cfg.model_path).to_dict()


@pytest.fixture(scope="session")
def make_ctx(cfg, model_doc):
    """A fresh context with its own copy of the model (controllers advance the model's memory)."""

    def make(with_model: bool = True):
        ctx = ControllerContext.from_config(cfg, StageModel.from_dict(model_doc))
        # without the stage model, the plant is still the identified one (as with a [plant] override)
        return ctx if with_model else dataclasses.replace(ctx, stage=None)

    return make


def _window(yd: np.ndarray, k: int) -> np.ndarray:
    """``yd[k:k+3]`` as the loop passes it (a numpy slice), the last setpoint held past the end."""
    w = yd[k : k + 3]
    return w if w.size == 3 else np.full(3, yd[-1])


def _tracking_inputs(n: int = 100):
    """A smooth setpoint and a measurement near it, with one failed read (NaN) in the middle."""
    k = np.arange(n + 2)
    yd = 25.0 + 20.0 * np.sin(2.0 * np.pi * k / 80.0)
    y = yd[:n] + 0.4 * np.cos(k[:n] / 7.0)
    y[n // 2] = math.nan
    return y, yd


def _run(ctl, y, yd) -> list[float]:
    return [ctl.step(float(y[k]), _window(yd, k)) for k in range(y.size)]


# ---------------------------------------------------------------------------------------------
# Registry


def test_the_registry_holds_exactly_the_documented_controllers():
    names = controller_names()
    assert set(names) == EXPECTED_CONTROLLERS
    assert len(names) == len(set(names))


def test_an_unknown_controller_name_lists_the_known_ones(make_ctx):
    with pytest.raises(ParameterError, match="unknown controller 'bang-bang'") as info:
        create_controller("bang-bang", None, make_ctx())
    for name in EXPECTED_CONTROLLERS:
        assert name in str(info.value)


# ---------------------------------------------------------------------------------------------
# The output contract: finite, inside [u_min_v, u_max_v], never an exception, whatever it is fed

WILD = [math.nan, math.inf, -math.inf, 1e12, -1e12, 1e300, -1e300, 1.7e308, 5e-324, 0.0, -0.0]
wild_floats = st.one_of(
    st.floats(min_value=-10.0, max_value=110.0),  # where a stage actually is
    st.floats(allow_nan=True, allow_infinity=True),  # anything, huge and tiny included
    st.sampled_from(WILD),
)
steps = st.lists(st.tuples(wild_floats, st.tuples(wild_floats, wild_floats, wild_floats)), min_size=20, max_size=20)

CASES = [pytest.param(name, None, id=name) for name in sorted(EXPECTED_CONTROLLERS)] + [
    pytest.param(name, STRESS_PARAMS[name], id=f"{name}-stress") for name in sorted(EXPECTED_CONTROLLERS)
]


@pytest.mark.parametrize(("name", "params"), CASES)
@settings(max_examples=50, deadline=None, database=None)
@given(seq=steps)
def test_step_is_finite_and_inside_the_actuator_range_whatever_it_is_fed(make_ctx, name, params, seq):
    ctx = make_ctx()
    ctl = create_controller(name, params, ctx)
    with warnings.catch_warnings():
        # Numpy's floating-point warnings are a separate finding (see the next test); this one
        # checks the values and that nothing is raised.
        warnings.simplefilter("ignore", RuntimeWarning)
        for y, ref in seq:
            u = ctl.step(y, np.array(ref))
            assert isinstance(u, float), type(u)
            assert math.isfinite(u), (y, ref, u)
            assert ctx.u_min_v <= u <= ctx.u_max_v, (y, ref, u)
            tel = ctl.telemetry()
            assert list(tel) == list(ctl.fields)


# A fixed sequence of what a broken sensor or a bad trajectory could hand the controller, with
# the setpoint window as the loop passes it (a numpy slice).
BAD_SEQUENCE = [
    (25.0, (25.0, 25.0, 25.0)),
    (math.inf, (25.0, 25.0, 25.0)),
    (25.0, (25.0, 25.0, math.inf)),
    (-math.inf, (-math.inf, 25.0, 25.0)),
    (1e300, (1e300, -1e300, 1e300)),
    (math.nan, (math.nan, math.nan, math.nan)),
    (25.0, (1.7e308, -1.7e308, 1.7e308)),
    (25.0, (25.0, 25.0, 25.0)),
]
@pytest.mark.parametrize(
    "name",
    sorted(EXPECTED_CONTROLLERS),
)
def test_step_emits_no_floating_point_warning_on_non_finite_input(make_ctx, name):
    ctx = make_ctx()
    ctl = create_controller(name, None, ctx)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for y, ref in BAD_SEQUENCE:
            u = ctl.step(y, np.array(ref))
            assert math.isfinite(u) and ctx.u_min_v <= u <= ctx.u_max_v


# ---------------------------------------------------------------------------------------------
# Telemetry and reset


@pytest.mark.parametrize("name", sorted(EXPECTED_CONTROLLERS))
def test_telemetry_is_a_dict_of_floats_over_the_controllers_fields(make_ctx, name):
    ctl = create_controller(name, None, make_ctx())
    y, yd = _tracking_inputs()
    for k in range(y.size + 1):
        tel = ctl.telemetry()
        assert isinstance(tel, dict)
        assert tuple(tel) == tuple(ctl.fields)
        assert all(type(v) is float for v in tel.values()), tel
        # The loop copies ``tel`` into its rows: the same values, in the order of ``fields``.
        np.testing.assert_array_equal(np.array(list(tel.values()), dtype=float), ctl.tel)
        if k < y.size:
            ctl.step(float(y[k]), _window(yd, k))


@pytest.mark.parametrize("name", sorted(EXPECTED_CONTROLLERS))
def test_reset_restores_the_initial_telemetry_and_outputs(make_ctx, name):
    ctl = create_controller(name, None, make_ctx())
    initial = ctl.telemetry()
    y, yd = _tracking_inputs(100)
    first = _run(ctl, y, yd)
    after_first = ctl.telemetry()
    assert len(set(first)) > 1, "the sequence should move the output"
    ctl.reset()
    assert ctl.telemetry() == initial
    second = _run(ctl, y, yd)
    assert second == first  # exact: the same compiled code on the same numbers, on any machine
    np.testing.assert_array_equal(list(ctl.telemetry().values()), list(after_first.values()))


@pytest.mark.parametrize("name", sorted(EXPECTED_CONTROLLERS))
def test_two_controllers_on_one_context_do_not_share_state(make_ctx, name):
    y, yd = _tracking_inputs(200)
    alone = _run(create_controller(name, None, make_ctx()), y, yd)

    shared = make_ctx()
    first = create_controller(name, None, shared)
    out = [first.step(float(y[k]), _window(yd, k)) for k in range(100)]
    other = create_controller(name, None, shared)  # e.g. a candidate built to validate set_params
    _run(other, y[:37] + 3.0, yd + 3.0)
    out += [first.step(float(y[k]), _window(yd, k)) for k in range(100, 200)]
    assert out == alone


# ---------------------------------------------------------------------------------------------
# Parameters


@pytest.mark.parametrize(
    ("name", "key", "value"),
    [
        ("adaptive-kp", "kappa", 1.5),
        ("adaptive-kp", "gamma", 0.0),
        ("adaptive-kp", "eta_v_per_um", 0.0),
        ("adaptive-kp-inverse", "gamma", 2.0),
        ("adaptive-kp-inverse", "kappa", -0.1),
        ("smc", "phi_um", 0.0),
        ("smc", "surface_hz", -300.0),
        ("pid", "kp", -1.0),
        ("pid", "ki_per_s", math.nan),
        ("pid", "kpp", 1.0),  # unknown key
        ("inverse-feedforward+pid", "ki_per_s", -1.0),
        ("inverse-feedforward", "lead_samples", 3),
        ("open-loop", "gain_um_per_v", 0.0),
        ("open-loop", "gain", 1.0),  # unknown key
    ],
)
def test_out_of_range_or_unknown_parameters_name_their_key_path(make_ctx, name, key, value):
    with pytest.raises(ParameterError, match=re.escape(f"controller.params.{key}")):
        create_controller(name, {key: value}, make_ctx())




@pytest.mark.parametrize(
    ("name", "key", "value"),
    [
        pytest.param("adaptive-kp", "surface_hz", 5000.0, id="adaptive-kp-surface_hz-at-nyquist"),
        pytest.param("smc", "surface_hz", 5000.0, id="smc-surface_hz-at-nyquist"),
        pytest.param("pid", "kp", math.inf, id="pid-kp-inf"),
        pytest.param("smc", "eps_um_per_s", math.inf, id="smc-eps-inf"),
    ],
)
def test_parameters_at_the_edge_are_rejected_with_their_key_path(make_ctx, name, key, value):
    with pytest.raises(ParameterError, match=re.escape(f"controller.params.{key}")):
        create_controller(name, {key: value}, make_ctx())


def test_every_default_parameter_set_is_valid(make_ctx):
    for name in EXPECTED_CONTROLLERS:
        ctl = create_controller(name, None, make_ctx())
        assert ctl.name == name
        # The validated parameters are what the result files quote; the stress sets are valid too.
        create_controller(name, STRESS_PARAMS[name], make_ctx())


@pytest.mark.parametrize("name", NEEDS_MODEL)
def test_a_controller_that_inverts_the_hysteresis_without_a_model_says_how_to_make_one(make_ctx, name):
    with pytest.raises(ParameterError, match=re.escape("stagehil identify")) as info:
        create_controller(name, None, make_ctx(with_model=False))
    assert name in str(info.value)


@pytest.mark.parametrize("name", ("adaptive-kp-inverse", "inverse-feedforward", "inverse-feedforward+pid"))
def test_a_controller_that_inverts_refuses_a_non_monotone_model_when_built(cfg, model_doc, name):
    doc = dict(model_doc, kp=dict(model_doc["kp"], weights=[-0.01] + model_doc["kp"]["weights"][1:]))
    ctx = ControllerContext.from_config(cfg, StageModel.from_dict(doc))
    with pytest.raises(ParameterError, match="non-negative weights") as info:
        create_controller(name, None, ctx)  # now, not at the first step inside the loop
    assert name in str(info.value)


@pytest.mark.parametrize("name", sorted(EXPECTED_CONTROLLERS))
def test_the_setpoint_window_may_be_any_sequence_of_three(make_ctx, name):
    """The loop's numpy slice, a tuple, a list and a longer array's first three give one answer."""
    y, yd = _tracking_inputs(40)
    outputs = []
    for as_window in (lambda w: w, tuple, list, lambda w: np.concatenate((w, [1e9]))):
        ctl = create_controller(name, None, make_ctx())
        outputs.append([ctl.step(float(y[k]), as_window(_window(yd, k))) for k in range(y.size)])
    assert outputs[1:] == [outputs[0]] * 3


def test_live_parameter_changes_reach_the_compiled_law(make_ctx):
    ctl = create_controller("adaptive-kp-inverse", None, make_ctx())
    params = ctl.params.model_copy(update={"gamma": 0.05, "dead_zone_um": 0.5, "leakage": 0.0, "kappa": 0.3})
    ctl.apply_live(params)
    law = ctl.law
    assert (law.gamma, law.dead_zone, law.leakage, law.kappa) == (0.05, 0.5, 0.0, 0.3)
    from stagehil.control import _surface as sf

    assert (law.s[sf.GAMMA], law.s[sf.DEAD_ZONE], law.s[sf.LEAKAGE], law.s[sf.KAPPA]) == (0.05, 0.5, 0.0, 0.3)


@pytest.mark.parametrize("name", MODEL_FREE)
def test_controllers_without_inversion_run_without_a_model(make_ctx, name):
    ctx = make_ctx(with_model=False)
    ctl = create_controller(name, None, ctx)
    y, yd = _tracking_inputs()
    assert all(ctx.u_min_v <= u <= ctx.u_max_v for u in _run(ctl, y, yd))


# ---------------------------------------------------------------------------------------------
# Surface maths (stagehil.control._surface)

DT = 1e-4


@pytest.mark.parametrize("bandwidth_hz", [1.0, 50.0, 300.0, 1500.0, 4000.0, 4999.0])
def test_surface_polynomial_has_its_roots_inside_the_unit_circle(bandwidth_hz):
    c1, c2 = surface_polynomial(bandwidth_hz, DT)
    roots = np.roots([1.0, c1, c2])  # z^2 c(z^-1)
    assert np.all(np.abs(roots) < 1.0)
    # A double real pole at exp(-2 pi f dt): the error decays at the surface bandwidth.
    # np.roots finds it as eigenvalues of the companion matrix (LAPACK, CPU-dependent), and a
    # double root is only determined to about sqrt(eps) = 1.5e-8 relative (measured 1.3e-8):
    # rtol=1e-6 is that with margin.
    np.testing.assert_allclose(roots, math.exp(-2.0 * math.pi * bandwidth_hz * DT), rtol=1e-6)


@pytest.mark.parametrize("bandwidth_hz", [0.0, -10.0, 5000.0, 1e6, math.nan])
def test_surface_bandwidth_outside_zero_to_nyquist_is_refused(bandwidth_hz):
    with pytest.raises(ParameterError, match="surface bandwidth must lie in"):
        surface_polynomial(bandwidth_hz, DT)


@pytest.fixture(scope="module")
def paper_plant():
    paper = discretize_resonance(800.0, 0.1, DT).paper_form()
    # paper_form keeps the single b tap on the second delay: b of y(k) = ... + b H(k-2).
    assert paper.b0 == 0.0
    return paper.a1, paper.a2, paper.b1


@pytest.mark.parametrize("bandwidth_hz", [100.0, 300.0, 1500.0])
def test_diophantine_identity_holds_as_polynomials(paper_plant, bandwidth_hz):
    a1, a2, b = paper_plant
    c1, c2 = surface_polynomial(bandwidth_hz, DT)
    f0, f1, g0, g1 = diophantine(a1, a2, b, c1, c2)
    e1 = c1 - a1
    # c(z^-1) = (1 + e1 z^-1) a(z^-1) + z^-2 (f0 + f1 z^-1), coefficients of z^0..z^-3
    rhs = np.polymul([1.0, e1], [1.0, a1, a2]) + np.array([0.0, 0.0, f0, f1])
    # Coefficients of magnitude < 2, each a few products and sums: rounding is a few 1e-16
    # (measured <= 6e-17); 1e-14 leaves a factor 30 for other CPUs' instruction choices.
    np.testing.assert_allclose(rhs, [1.0, c1, c2, 0.0], atol=1e-14)
    # g = b e: one product each, the same one on both sides up to its rounding (1e-16 relative)
    np.testing.assert_allclose([g0, g1], np.polymul([b], [1.0, e1]), rtol=1e-14)


def _paper_plant_response(a1, a2, b, h):
    y = np.zeros_like(h)
    for k in range(h.size):
        y[k] = (-a1 * y[k - 1] if k >= 1 else 0.0) + (-a2 * y[k - 2] if k >= 2 else 0.0) + (b * h[k - 2] if k >= 2 else 0.0)
    return y


@pytest.mark.parametrize("bandwidth_hz", [300.0, 1500.0])
def test_the_predictor_is_exact_on_the_paper_form_plant(paper_plant, bandwidth_hz):
    a1, a2, b = paper_plant
    c1, c2 = surface_polynomial(bandwidth_hz, DT)
    f0, f1, g0, g1 = diophantine(a1, a2, b, c1, c2)
    h = np.random.default_rng(7).uniform(0.0, 75.0, 2000)
    y = _paper_plant_response(a1, a2, b, h)
    k = np.arange(3, h.size)
    lhs = y[k] + c1 * y[k - 1] + c2 * y[k - 2]  # c(z^-1) y(k)
    rhs = f0 * y[k - 2] + f1 * y[k - 3] + g0 * h[k - 2] + g1 * h[k - 3]
    # An identity, up to the rounding of sums of terms up to ~200 (y reaches 110): measured
    # 5e-14; 1e-9 is far from both that and any real prediction error (the plant's own scale).
    assert np.max(np.abs(lhs - rhs)) < 1e-9


def _multisine(n: int) -> np.ndarray:
    t = np.arange(n) * DT
    tones = (3.0, 17.0, 60.0, 150.0, 400.0, 900.0, 1700.0)
    return 25.0 + sum(3.0 * np.sin(2.0 * np.pi * f * t + i) for i, f in enumerate(tones))


@pytest.mark.parametrize("decorrelate", [False, True])
def test_the_estimator_converges_on_its_own_model(paper_plant, decorrelate):
    a1, a2, b = paper_plant
    c1, c2 = surface_polynomial(300.0, DT)
    true = np.array(diophantine(a1, a2, b, c1, c2))
    theta0 = tuple(true * np.array([1.3, 0.7, 1.3, 0.7]))  # every estimate 30 % off
    law = SurfaceLaw(
        c1=c1, c2=c2, theta0=theta0, kappa=0.0, gamma=0.5, mu=1.0, dead_zone=0.0,
        g0_bounds=(0.1 * theta0[2], 10.0 * theta0[2]), adapt=True, decorrelate=decorrelate,
    )
    n = 50_000  # 5 s at 10 kHz; measured: |eps| < 5e-7 of the scale after 20 000, ~1e-12 after 50 000
    h = _multisine(n)
    y = _paper_plant_response(a1, a2, b, h)
    eps = np.empty(n)
    for k in range(n):  # observe y(k), then commit H(k): the order the controllers use
        law.observe(float(y[k]), 0.0)
        eps[k] = law.error
        law.commit(float(h[k]))
    scale = float(np.sqrt(np.mean(y * y)))
    assert np.max(np.abs(eps[:1000])) > 1e-3 * scale  # it did start off
    assert np.max(np.abs(eps[-1000:])) < 1e-6 * scale
    np.testing.assert_allclose([law.f0, law.f1, law.g0, law.g1], true, rtol=1e-3)


def _z_response(num, den, f_hz):
    """Frequency response of num(z^-1) / den(z^-1) at ``f_hz`` (coefficients of z^0, z^-1, ...)."""
    zi = np.exp(-2j * np.pi * np.asarray(f_hz) * DT)
    return np.polyval(num[::-1], zi) / np.polyval(den[::-1], zi)


@pytest.mark.parametrize(("resonance_hz", "damping", "target"), [(500.0, 0.04, 0.5), (4000.0, 0.02, 0.3), (150.0, 0.2, 0.7)])
def test_the_notch_moves_the_resonance_to_the_requested_damping_at_unit_dc_gain(resonance_hz, damping, target):
    plant = discretize_resonance(resonance_hz, damping, DT)
    (a1, a2, d1, d2, k), shaped = resonance_notch(plant, target, DT)
    assert (a1, a2) == (plant.a1, plant.a2)
    # the shaped plant's poles are the same frequency's at the target damping
    s = np.log(np.roots([1.0, shaped.a1, shaped.a2])) / DT
    assert abs(s[0]) / (2 * np.pi) == pytest.approx(resonance_hz, rel=1e-9)
    assert -s[0].real / abs(s[0]) == pytest.approx(target, rel=1e-9)
    assert shaped.dc_gain == pytest.approx(plant.dc_gain, rel=1e-12)
    # N(z) P(z) is the shaped plant at every frequency (pole-zero cancellation, exactly)
    f = np.geomspace(1.0, 4900.0, 200)
    notch = _z_response(k * np.array([1.0, a1, a2]), np.array([1.0, d1, d2]), f)
    p = _z_response(np.array([0.0, plant.b0, plant.b1]), np.array([1.0, plant.a1, plant.a2]), f)
    ps = _z_response(np.array([0.0, shaped.b0, shaped.b1]), np.array([1.0, shaped.a1, shaped.a2]), f)
    # both sides are a few products of O(1) coefficients; near the resonance |P| ~ 1/(2 zeta)
    np.testing.assert_allclose(notch * p, ps, rtol=1e-9, atol=1e-12)


def test_a_notch_on_a_stage_without_a_resonance_is_refused_with_the_fix():
    overdamped = discretize_resonance(500.0, 1.5, DT)
    with pytest.raises(ParameterError, match="no resonance to notch.*set it to 0"):
        resonance_notch(overdamped, 0.5, DT)


def _notched_law(target=0.5):
    plant = discretize_resonance(500.0, 0.04, DT)
    notch, shaped = resonance_notch(plant, target, DT)
    c1, c2 = surface_polynomial(300.0, DT)
    theta0 = nominal_theta(shaped, c1, c2)
    law = SurfaceLaw(c1=c1, c2=c2, theta0=theta0, kappa=0.0, gamma=0.2, mu=1.0, dead_zone=0.0,
                     g0_bounds=(0.25 * theta0[2], 4 * theta0[2]), notch=notch)
    law.prime(10.0, 10.0, 10.0)
    return law, notch


def test_the_law_records_the_request_the_stage_saw_through_the_notch():
    """Unclipped, the h the notch asks for is committed back as the request itself; clipped,
    the recorded v is the one that N maps onto the h actually applied."""
    law, (a1, a2, d1, d2, k) = _notched_law()
    rng = np.random.default_rng(3)
    v_hist, h_hist = [10.0, 10.0], [10.0, 10.0]
    for i in range(400):
        v = 10.0 + float(rng.normal(0.0, 2.0))
        h = law.realize(v)
        clipped = i % 7 == 0
        applied = min(h, 10.5) if clipped else h
        law.commit(applied)
        # the notch's own difference equation: h(k) + d1 h(k-1) + d2 h(k-2) = k (v + a1 v(k-1) + a2 v(k-2))
        recorded = law.h1
        lhs = applied + d1 * h_hist[-1] + d2 * h_hist[-2]
        rhs = k * (recorded + a1 * v_hist[-1] + a2 * v_hist[-2])
        assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-9)
        if not clipped or applied == h:
            assert recorded == pytest.approx(v, rel=1e-9, abs=1e-9)
        v_hist.append(recorded)
        h_hist.append(applied)


def test_the_notch_lets_a_lightly_damped_stage_take_a_surface_it_otherwise_cannot(tiny_model, tmp_path):
    """On the identified default stage, re-labelled 4 kHz / 0.02 (a lightly damped resonance
    near the Nyquist frequency), the plain law has no phase margin at a fast surface and the
    notched one has plenty (measured by `stagehil.workflows.tune`'s margins: plain GM ~2 dB / PM ~8 deg,
    notched GM > 15 dB at surface 3 kHz)."""
    from stagehil.workflows.tune import Stage

    doc = load_stage_model(tiny_model[0]).to_dict()
    doc.pop("controllers", None)  # the default stage's tuning is not this stage's
    doc["dynamics"] = {**doc["dynamics"], "resonance_hz": 4000.0, "damping_ratio": 0.02,
                       "modes": [{"resonance_hz": 4000.0, "damping_ratio": 0.02, "weight": 1.0}]}
    path = tmp_path / "light.json"
    save_stage_model(StageModel.from_dict(doc), path)
    cfg = load_config(tiny_model[1], overrides={"model.path": str(path)})
    stage = Stage(cfg)
    assert stage.model.dynamics.damping_ratio == 0.02
    base = {"surface_hz": 3000.0, "observer_gain": 1.0, "bias_gain": 0.0}
    try:
        plain = stage.margins("adaptive-kp-inverse", base)
        assert not plain.meets()
    except ParameterError as exc:  # or it runs away outright
        assert "unstable on the identified stage" in str(exc)
    notched = stage.margins("adaptive-kp-inverse", {**base, "notch_damping": 0.5})
    assert notched.meets()
    assert notched.gain_margin_db > 10.0
    assert notched.phase_margin_deg is None or notched.phase_margin_deg > 60.0  # None: |L| < 1 throughout


@pytest.mark.parametrize("feedforward", ["dynamics", "lead"])
def test_the_feedforward_pids_tracking_response_is_its_closed_loop(make_ctx, feedforward):
    """``tracking_response`` (learning's prior) against the controller itself, closed around the
    nominal plant it is built on (its published model output ``h_um`` through the identified
    modes and delay): the measured y/yd of a small sine at four frequencies, from a twentieth
    of the resonance to past it (where the inverse's band has ended), within 0.05 of the formula."""
    from stagehil.control import create_controller
    from stagehil.numerics.plant import NominalStage

    ctx = make_ctx()
    ctl = create_controller("inverse-feedforward+pid", {"feedforward": feedforward, "kp": 0.2, "ki_per_s": 500.0}, ctx)
    dt, fr = ctx.dt_s, ctx.stage.dynamics.resonance_hz
    for f in (0.05 * fr, 0.2 * fr, 0.6 * fr, 1.5 * fr):
        n_per = max(4, round(1 / (f * dt)))
        f = 1 / (n_per * dt)
        n = n_per * max(20, round(0.06 * f))  # the PID's integrator settled
        k = np.arange(n + 2)
        yd = 37.5 + 0.2 * np.sin(2 * np.pi * f * k * dt)  # small: the KP model's local slope holds
        ctl.reset()
        stage = NominalStage(ctx.stage.dynamics, dt, 37.5)
        y_out = np.empty(n)
        for i in range(n):
            y_out[i] = stage.read()
            ctl.step(y_out[i], yd[i : i + 3])
            stage.hold(ctl.tel[0])
        last = slice(n - 10 * n_per, n)
        basis = np.exp(-2j * np.pi * f * k[last] * dt)
        measured = (y_out[last] * basis).sum() / (yd[last] * basis).sum()
        assert measured == pytest.approx(complex(ctl.tracking_response(np.array([f]))[0]), abs=0.05), f
