"""The KP operator, its exact inverse, identification and model files (stagehil.numerics.hysteresis)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba.core.dispatcher import Dispatcher
from numpy.testing import assert_allclose, assert_array_equal

from stagehil.numerics import _kpjit
from stagehil.errors import ModelFileError, ParameterError
from stagehil.numerics.excitation import identification_turning_points, through_points, triangle
from stagehil.numerics.hysteresis import CreepModel, KPModel, KPOperator, identify_lms, identify_nnls, kernel_count, nnls_lag_residuals

U_MIN, U_MAX, LEVELS = 0.0, 100.0, 17

inputs = st.lists(st.floats(U_MIN - 5.0, U_MAX + 5.0, allow_nan=False), min_size=1, max_size=60)


def random_model(seed: int, *, sparsity: float = 0.5, offset: float = -1.5) -> KPModel:
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.0, 1.0, kernel_count(LEVELS))
    w[rng.uniform(size=w.size) < sparsity] = 0.0
    return KPModel(KPOperator(U_MIN, U_MAX, LEVELS), w, offset=offset)


def output_rounding(model: KPModel) -> float:
    """A bound on how far two evaluations of one output h0 + w . k (|k| <= 1) can differ in
    rounding alone, whatever order and instructions compute them (a compiled loop, numpy,
    BLAS, which sums in a CPU-dependent order and uses FMA where the CPU has it): each is
    within n u sum|w| of the exact value (u = eps / 2, n terms, plus the offset), so the two
    within n eps sum|w|; twice that for margin. About 3e-12 for the models here."""
    n = model.weights.size + 1
    return 2.0 * n * np.finfo(float).eps * (np.abs(model.weights).sum() + abs(model.offset))


# -- construction and bad input ----------------------------------------------------------


def test_mesh_matches_the_paper_kernel_count():
    op = KPOperator(U_MIN, U_MAX, LEVELS)
    assert op.size == 171 == kernel_count(17)
    assert op.spacing == pytest.approx((U_MAX - U_MIN) / LEVELS)
    assert (op.alpha <= op.beta).all()
    # Thresholds tile [u_min - a, u_max - a]; every ramp cell lies inside [u_min - a, u_max].
    assert op.beta.min() == pytest.approx(U_MIN - op.spacing)
    assert op.beta.max() + op.spacing == pytest.approx(U_MAX)


@pytest.mark.parametrize(
    "args, match",
    [
        ((0.0, 100.0, 0), "levels must be an integer >= 1"),
        ((0.0, 100.0, 2.5), "levels must be an integer >= 1"),
        ((100.0, 100.0, 17), "u_min < u_max"),
        ((100.0, 0.0, 17), "u_min < u_max"),
        ((float("nan"), 100.0, 17), "u_min must be finite"),
        ((0.0, float("inf"), 17), "u_max must be finite"),
    ],
)
def test_bad_construction_is_a_clear_error(args, match):
    with pytest.raises(ParameterError, match=match):
        KPOperator(*args)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_input_is_refused_and_changes_no_state(bad):
    model = random_model(1)
    model.run([10.0, 60.0, 30.0])
    before, out_before = model.state, model.current
    for call in (model.step, model.output, model.inverse, model.operator.step):
        with pytest.raises(ParameterError, match="finite"):
            call(bad)
    with pytest.raises(ParameterError, match="entry 1"):
        model.run([40.0, bad, 50.0])
    assert_array_equal(model.state, before)
    assert model.current == out_before


def test_wrong_weight_count_is_refused():
    with pytest.raises(ParameterError, match="171 entries"):
        KPModel(KPOperator(U_MIN, U_MAX, LEVELS), np.ones(170))


# -- properties of the operator ----------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(inputs)
def test_kernel_outputs_stay_in_the_ridge_range(us):
    k = KPOperator(U_MIN, U_MAX, LEVELS).run(us)
    assert k.min() >= 0.0 and k.max() <= 1.0


@settings(max_examples=60, deadline=None)
@given(inputs)
def test_run_equals_stepping_sample_by_sample(us):
    """Exact on any IEEE-754 machine, although ``run`` broadcasts with numpy and ``step`` runs a
    compiled kernel: both compute each kernel from the same correctly rounded u / a and
    (u / a) - threshold with min/max only, and those give the same bits in any order, SIMD or not."""
    a, b = KPOperator(U_MIN, U_MAX, LEVELS), KPOperator(U_MIN, U_MAX, LEVELS)
    assert_array_equal(a.run(us), np.array([b.step(u) for u in us]))
    assert_array_equal(a.state, b.state)


@settings(max_examples=60, deadline=None)
@given(inputs)
def test_no_jump_at_a_reversal(us):
    """Each kernel moves by at most |du| / a: the output is Lipschitz in the input, reversals included."""
    op = KPOperator(U_MIN, U_MAX, LEVELS)
    k = op.run(us)
    du = np.abs(np.diff(us))
    # 1e-12: the rounding of u / a and of one subtraction (u / a <= 19 here: ~4e-15).
    assert (np.abs(np.diff(k, axis=0)).max(axis=1, initial=0.0) <= du / op.spacing + 1e-12).all()


@settings(max_examples=40, deadline=None)
@given(st.floats(5.0, 95.0), st.floats(5.0, 95.0))
def test_loops_are_counter_clockwise(lo, hi):
    lo, hi = min(lo, hi), max(lo, hi)
    model = random_model(3)
    up = np.linspace(lo, hi, 200)
    model.run(np.concatenate((np.linspace(U_MIN, lo, 50), up)))
    descending = model.run(up[::-1])[::-1]
    model.run(up)  # ascend again over the same stretch (the loop closes: wiping-out)
    ascending = model.run(np.concatenate((up[::-1], up)))[200:]
    # Where the branches meet (the loop's ends) they are equal up to rounding, and the
    # outputs are BLAS dot products: allow exactly that rounding.
    assert (descending >= ascending - output_rounding(model)).all()


@settings(max_examples=60, deadline=None)
@given(inputs, st.floats(20.0, 80.0), st.floats(0.0, 1.0))
def test_wiping_out_restores_the_state_exactly(history, peak, depth):
    """Rise to a peak, make any excursion below it, rise back: the memory is as at the peak."""
    op = KPOperator(U_MIN, U_MAX, LEVELS)
    op.run(history + [U_MIN])
    at_peak = op.step(peak)
    op.run([peak - depth * 20.0, peak - depth * 5.0, peak - depth * 12.0])
    # Kernels in [0, 1] from the same u / a and thresholds: equal up to ~1e-15 at most.
    assert_allclose(op.step(peak), at_peak, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(inputs, st.integers(1, 7))
def test_rate_independence(us, extra):
    """Extra samples inside each monotone stretch change nothing at the original samples."""
    us = np.asarray(us)
    fine = np.concatenate([np.linspace(a, b, extra + 1, endpoint=False) for a, b in zip(us[:-1], us[1:])] + [us[-1:]])
    coarse = KPOperator(U_MIN, U_MAX, LEVELS).run(us)
    dense = KPOperator(U_MIN, U_MAX, LEVELS).run(fine)
    # At the original samples both compute clip((u / a) - threshold) from the same u: rounding only.
    assert_allclose(dense[:: extra + 1], coarse, atol=1e-12)


def test_state_save_and_restore():
    model = random_model(4)
    model.run([0.0, 80.0, 35.0])
    saved = model.state
    expected = model.run([50.0, 20.0, 65.0])
    model.run([100.0, 0.0])
    model.state = saved
    # The same code from the same restored memory: equal (1e-12 is far below anything else).
    assert_allclose(model.run([50.0, 20.0, 65.0]), expected, atol=1e-12)
    with pytest.raises(ParameterError, match=r"shape \(171,\)"):
        model.state = np.zeros(3)
    with pytest.raises(ParameterError, match=r"\[0, 1\]"):
        model.state = np.full(171, 2.0)


# -- exact inverse -----------------------------------------------------------------------


@settings(max_examples=80, deadline=None)
@given(inputs, st.floats(U_MIN, U_MAX), st.integers(0, 50))
def test_inverse_of_output_is_the_input_where_output_is_strictly_increasing(history, u, seed):
    model = random_model(seed)
    model.run(history)
    h = model.output(u)
    u_back = model.inverse(h)
    assert model.output(u_back) == pytest.approx(h, abs=1e-9)
    eps = 1e-6
    if model.output(u + eps) > h and model.output(u - eps) < h:  # strictly increasing at u
        assert u_back == pytest.approx(u, abs=1e-7)


def test_inverse_does_not_change_the_memory_and_saturates_out_of_reach():
    model = random_model(7)
    model.run([0.0, 70.0, 40.0])
    before = model.state
    lo, hi = model.output_range
    assert model.inverse(hi + 10.0) == U_MAX
    assert model.inverse(lo - 10.0) == U_MIN
    assert model.inverse(model.current) == 40.0
    assert_array_equal(model.state, before)


def test_inverse_refuses_a_non_monotone_model():
    w = np.ones(171)
    w[5] = -0.1
    model = KPModel(KPOperator(U_MIN, U_MAX, LEVELS), w)
    with pytest.raises(ParameterError, match="non-negative weights"):
        model.inverse(3.0)
    assert not model.monotone


def test_two_models_built_on_one_operator_keep_their_own_memory_and_weights():
    op = KPOperator(U_MIN, U_MAX, LEVELS)
    first = KPModel(op, np.full(op.size, 0.1))
    second = KPModel(op, np.full(op.size, 0.2), offset=1.0)
    first.step(60.0)
    assert second.current == 1.0  # the second model's kernels are still at rest
    # A compiled dot against numpy's sum: rounding apart, ~1e-15 relative; rel=1e-6 is ample.
    assert first.current == pytest.approx(0.1 * float(first.state.sum()), rel=1e-6)
    assert_array_equal(first.weights, np.full(op.size, 0.1))
    assert first.operator is op and second.operator is not op


def test_the_packed_buffers_are_the_models_live_state():
    model = random_model(3)
    fb, _ = model.jit_buffers
    before = fb.copy()
    model.step(55.0)
    assert not np.array_equal(fb, before)  # the step moved the memory in the buffer itself
    assert model.operator.last_input == 55.0
    model.reset()
    assert model.operator.last_input is None


# -- identification ----------------------------------------------------------------------

THREE_KERNELS = [0.2, 0.6, 0.3]  # the paper's Section 4.1 system: L = 1 gives 3 kernels


@pytest.mark.parametrize(
    "signal",
    [
        lambda t: triangle(t, low=0.0, high=1.0, freq_hz=0.5),
        lambda t: 0.5 - 0.5 * np.cos(np.pi * t),
    ],
    ids=["triangle", "sine"],
)
def test_paper_section_4_1_three_kernels_identified_by_gradient_descent(signal):
    t = np.arange(0.0, 200.0, 0.01)
    u = signal(t)
    y = KPModel(KPOperator(0.0, 1.0, 1), THREE_KERNELS).run(u)
    model = identify_lms(KPOperator(0.0, 1.0, 1), u, y, eta_g=0.01)
    # The error of the online estimate, sample by sample, as the paper plots it.
    err = np.abs(KPModel(KPOperator(0.0, 1.0, 1), THREE_KERNELS).run(u) - model.run(u))
    period = 200  # samples per period
    assert err[-period:].max() < 1e-3 * np.ptp(y)
    # Kernels 1 (always 1 once u >= u_min) and 2 (stays at 1 after the first rise) share a
    # regressor after the first rise, so only their sum plus the offset is identifiable.
    assert model.weights[2] == pytest.approx(0.3, abs=1e-3)
    assert model.weights[0] + model.weights[1] + model.offset == pytest.approx(0.8, abs=1e-3)


def test_nnls_recovers_the_three_kernel_weights_exactly():
    u = triangle(np.arange(0.0, 4.0, 0.01), low=0.0, high=1.0, freq_hz=0.5)
    y = KPModel(KPOperator(0.0, 1.0, 1), THREE_KERNELS).run(u)
    model = identify_nnls(KPOperator(0.0, 1.0, 1), u, y, ridge=0.0)
    # An exact fit up to the least-squares solve's rounding (measured 4e-13, LAPACK-dependent).
    assert_allclose(model.run(u), y, atol=1e-9)


def test_nnls_recovers_a_random_171_kernel_model_from_the_excitation():
    u = through_points(identification_turning_points(U_MIN, U_MAX, reversals=150, seed=2), slew_per_s=400.0, rate_hz=2000.0)
    truth = random_model(11, offset=2.0)
    y = truth.run(u)
    model = identify_nnls(KPOperator(U_MIN, U_MAX, LEVELS), u, y, ridge=0.0)
    assert (model.weights >= 0).all()
    # Exact up to the solve's rounding: measured 8e-12 of the range (LAPACK-dependent).
    assert np.abs(model.run(u) - y).max() < 1e-6 * np.ptp(y)


def test_nnls_keeps_weights_non_negative_on_noisy_data():
    u = through_points(identification_turning_points(U_MIN, U_MAX, reversals=40, seed=3), slew_per_s=400.0, rate_hz=2000.0)
    truth = random_model(12).run(u)
    y = truth + np.random.default_rng(0).normal(0.0, 0.5, u.size)
    model = identify_nnls(KPOperator(U_MIN, U_MAX, LEVELS), u, y, fit_from=100, stride=3)
    assert (model.weights >= 0).all()
    h = model.run(u)
    assert np.sqrt(np.mean((h - y) ** 2)) == pytest.approx(0.5, rel=0.05)  # fits the model, not the noise
    assert np.sqrt(np.mean((h - truth)[100:] ** 2)) < 0.1


def test_the_lag_search_finds_the_lag_and_its_residuals_are_the_fits_own():
    u = through_points(identification_turning_points(U_MIN, U_MAX, reversals=60, seed=4), slew_per_s=400.0, rate_hz=2000.0)
    h = random_model(13, offset=1.0).run(u)
    lag = 3
    y = np.concatenate((np.full(lag, h[0]), h[:-lag])) + np.random.default_rng(1).normal(0.0, 0.05, u.size)
    res = nnls_lag_residuals(KPOperator(U_MIN, U_MAX, LEVELS), u, y, max_lag=6, fit_from=50, stride=2)
    ridge = nnls_lag_residuals(KPOperator(U_MIN, U_MAX, LEVELS), u, y, max_lag=6, fit_from=50, stride=2, nonnegative=False)
    assert int(np.argmin(ridge)) == lag  # the unconstrained ridge fit ranks the lags the same
    assert int(np.argmin(res)) == lag
    assert res[lag] == pytest.approx(0.05**2, rel=0.1)  # what is left is the noise
    assert res[0] > 4 * res[lag]
    # the same as fitting that lag on its own rows and measuring the residual directly
    n = u.size - 6
    model = identify_nnls(KPOperator(U_MIN, U_MAX, LEVELS), u[:n], y[lag : n + lag], fit_from=50, stride=2)
    direct = np.mean((model.run(u[:n]) - y[lag : n + lag])[50::2] ** 2)
    assert res[lag] == pytest.approx(direct, rel=1e-6)


def test_samples_the_sensor_read_at_its_rail_are_left_out_of_the_fit():
    u = through_points(identification_turning_points(U_MIN, U_MAX, reversals=60, seed=5), slew_per_s=400.0, rate_hz=2000.0)
    truth = random_model(14, offset=0.0).run(u)
    rail = np.quantile(truth, 0.8)  # the top fifth of the stroke beyond the sensor's range
    y = np.minimum(truth, rail)
    inside = y < rail
    masked = identify_nnls(KPOperator(U_MIN, U_MAX, LEVELS), u, y, usable=inside, ridge=1e-9)
    naive = identify_nnls(KPOperator(U_MIN, U_MAX, LEVELS), u, y, ridge=1e-9)
    err_masked = np.abs(masked.run(u) - truth)[inside].max()
    err_naive = np.abs(naive.run(u) - truth)[inside].max()
    assert err_masked < 1e-3 * np.ptp(truth)  # where the sensor reads, the model is the stage
    assert err_naive > 10 * err_masked  # the clipped readings bend the fit everywhere
    with pytest.raises(ParameterError, match="usable must be a boolean array"):
        identify_nnls(KPOperator(U_MIN, U_MAX, LEVELS), u, y, usable=inside[:-1])


@pytest.mark.parametrize(
    "kwargs, match",
    [({"fit_from": -1}, "fit_from"), ({"stride": 0}, "stride")],
)
def test_nnls_bad_arguments(kwargs, match):
    with pytest.raises(ParameterError, match=match):
        identify_nnls(KPOperator(0, 1, 2), [0.0, 1.0, 0.5], [0.0, 1.0, 0.7], **kwargs)


@pytest.mark.parametrize("levels", [6, 24])
def test_lms_without_a_step_takes_a_fraction_of_its_bound_on_any_mesh(levels):
    # The bound 2 / (1 + |k|^2) falls as the mesh grows: one fixed step cannot suit both meshes.
    t = np.arange(0.0, 40.0, 0.01)
    u = 0.5 + 0.45 * np.sin(2 * np.pi * 0.5 * t) * np.sin(2 * np.pi * 0.03 * t)  # reversals of every size
    truth = KPModel(KPOperator(0.0, 1.0, levels), np.random.default_rng(levels).uniform(0.0, 1.0, kernel_count(levels)))
    y = truth.run(u)
    k2_max = float(np.max(np.sum(KPOperator(0.0, 1.0, levels).run(u) ** 2, axis=1)))
    with pytest.raises(ParameterError, match="diverge"):  # a step beyond the bound is refused, as before
        identify_lms(KPOperator(0.0, 1.0, levels), u, y, eta_g=2.05 / (1.0 + k2_max))
    model = identify_lms(KPOperator(0.0, 1.0, levels), u, y, eta_g=None, epochs=20)
    err = model.run(u) - y
    assert np.all(np.isfinite(err)) and np.sqrt(np.mean(err[-1000:] ** 2)) < 0.05 * np.ptp(y)


def test_identification_refuses_nan_and_mismatched_lengths():
    op = KPOperator(0, 1, 2)
    with pytest.raises(ParameterError, match="y must be finite"):
        identify_nnls(op, [0.0, 0.5, 1.0], [0.0, math.nan, 1.0])
    with pytest.raises(ParameterError, match="same length"):
        identify_lms(op, [0.0, 0.5, 1.0], [0.0, 1.0])


# -- the KP model's part of the stage-model document (the file: tests/test_stagemodel.py) -------


def _through_json(doc: dict) -> dict:
    return json.loads(json.dumps(doc))


def test_kp_model_document_round_trip():
    model = random_model(5)
    back = KPModel.from_dict(_through_json(model.to_dict()))
    assert_array_equal(back.weights, model.weights)
    assert back.offset == model.offset
    u = [0.0, 90.0, 10.0, 55.0]
    # The weights came back exactly (above), so this is one computation done twice: equal up
    # to rounding at most.
    assert_allclose(back.run(u), model.run(u), rtol=0, atol=output_rounding(model))


def test_kp_model_document_with_the_wrong_kernel_count():
    doc = random_model(6).to_dict()
    doc["weights"] = doc["weights"][:-1]
    with pytest.raises(ModelFileError, match="needs 171 kernels"):
        KPModel.from_dict(doc, source="m.json")


def test_kp_model_document_missing_a_part():
    doc = random_model(6).to_dict()
    del doc["mesh"]
    with pytest.raises(ModelFileError, match="m.json: missing or malformed field 'mesh'"):
        KPModel.from_dict(doc, source="m.json")


def test_inverse_does_not_walk_along_a_flat_stretch():
    """Regression: round-off left plateau slopes of 1e-17 and the inverse jumped across them."""
    rng = np.random.default_rng(1)
    rng.uniform(0, 100, 350)
    w = rng.uniform(0, 1, 171)
    w[rng.uniform(size=171) < 0.5] = 0.0
    model = KPModel(KPOperator(U_MIN, U_MAX, LEVELS), w, offset=-1.0)
    model.run(np.linspace(0.0, 100.0, 500)[:256])
    h = model.output(41.698781101675245)
    assert model.output(model.inverse(h)) == pytest.approx(h, abs=1e-9)
    worst = 0.0
    for u in np.linspace(U_MIN, U_MAX, 2001):
        h = model.output(u)
        worst = max(worst, abs(model.output(model.inverse(h)) - h))
    assert worst < 1e-9


def test_creep_terms_are_identified_beside_the_kernels():
    """A stage that keeps creeping after each move: KP plus creep terms fit it, KP alone cannot."""
    dt = 1e-3
    pts = identification_turning_points(U_MIN, U_MAX, reversals=60, seed=4)
    slews = np.where(np.arange(pts.size - 1) % 2, 100.0, 300.0)
    u = through_points(pts, slew_per_s=slews, rate_hz=1 / dt)
    truth = random_model(13)
    creep = CreepModel([0.1, 1.0], [0.8, 0.5], dt_s=dt, span=U_MAX - U_MIN)
    y = truth.run(u) + creep.run(u)
    with_creep = identify_nnls(KPOperator(U_MIN, U_MAX, LEVELS), u, y, creep_time_constants_s=(0.1, 1.0), dt_s=dt)
    assert_allclose(with_creep.creep.weights, [0.8, 0.5], rtol=0.02)
    err_with = np.abs(with_creep.predict(u) - y).max()
    assert err_with < 2e-3 * np.ptp(y)
    without = identify_nnls(KPOperator(U_MIN, U_MAX, LEVELS), u, y)
    assert np.abs(without.predict(u) - y).max() > 10 * err_with


def test_kp_model_document_keeps_the_creep_terms():
    model = KPModel(
        KPOperator(U_MIN, U_MAX, LEVELS),
        random_model(14).weights,
        creep=CreepModel([0.1, 1.0, 10.0], [0.2, 0.1, 0.05], dt_s=1e-4, span=U_MAX - U_MIN),
    )
    back = KPModel.from_dict(_through_json(model.to_dict()))
    u = np.linspace(0.0, 80.0, 400)
    # Floats round-trip exactly through the JSON file: the same computation twice, equal up
    # to rounding at most (outputs up to 33: 1e-12 is ~140 ulps).
    assert_allclose(back.predict(u), model.predict(u), rtol=0, atol=1e-12)


# -- the compiled kernels against their own Python originals -----------------------------


def test_the_compiled_kp_kernels_give_what_their_python_originals_give(monkeypatch):
    """``stagehil.numerics._kpjit`` compiles the model's per-sample step, trial output and exact inverse;
    each kernel's ``.py_func`` is the same function as plain Python. Run both here, in one
    process, on the same model and inputs: only the kernels' code differs."""
    points = identification_turning_points(U_MIN, U_MAX, reversals=8, seed=5)
    u = through_points(points, slew_per_s=800.0, rate_hz=100.0)  # 309 samples
    k = np.arange(u.size)
    trial = np.clip(u + 15.0 * np.sin(0.7 * k), U_MIN, U_MAX)  # inputs tried from each memory
    offset = 4.0 * np.sin(0.3 * k)  # outputs to invert, around the present one

    def run() -> np.ndarray:
        model = random_model(21)
        out = np.empty((u.size, 4))
        for i in range(u.size):
            h = model.step(u[i])
            u_inv = model.inverse(h + offset[i])
            out[i] = h, model.output(trial[i]), u_inv, model.output(u_inv)
        return out

    compiled = run()
    with monkeypatch.context() as m:
        swapped = set()
        for name, obj in list(vars(_kpjit).items()):
            if isinstance(obj, Dispatcher):  # the kernels call each other through these names
                m.setattr(_kpjit, name, obj.py_func)
                swapped.add(name)
        assert swapped >= {"advance", "advance_dot", "peek", "peek_dot", "dot", "inverse", "regions",
                           "model_current", "model_output", "model_step", "model_inverse"}
        python = run()
    assert isinstance(_kpjit.model_step, Dispatcher)  # compiled again for the next test

    # Step and trial outputs: one dot product each, in the same order in both; on one machine
    # they agree to the last bit, and a compiler may change rounding at most (see output_rounding).
    tol = output_rounding(random_model(21))
    assert_allclose(python[:, :2], compiled[:, :2], rtol=0, atol=tol)
    # The inverse: what matters is the output it reaches, which both reach to within that
    # rounding plus the inverse's own tolerance (1e-12 of the change asked for), unless the
    # target is out of reach and the input saturates. The inputs themselves are not compared:
    # where the output is flat, a rounding difference may pick another point of the stretch.
    reached = np.isin(compiled[:, 2], (U_MIN, U_MAX), invert=True)
    assert reached.mean() > 0.5
    assert_allclose(python[:, 3], compiled[:, 3], rtol=0, atol=4 * tol)
    target = compiled[:, 0] + offset
    assert_allclose(compiled[reached, 3], target[reached], rtol=0, atol=2 * tol + 1e-11)


def test_the_creep_inverse_makes_the_whole_model_follow_its_target():
    """``CreepInverse``: the input for which the KP model *and* its creep give the target, sample
    by sample (a 100 Hz sine at 10 kHz, where the creep makes the model about 3 % weaker than the
    KP part alone). Checked against ``KPModel.predict`` of the inputs it chose."""
    from stagehil.numerics.hysteresis import CreepInverse, CreepModel, KPModel, KPOperator

    dt = 1e-4
    op = KPOperator(0.0, 100.0, 20)
    weights = np.full(op.size, 75.0 / op.size)
    creep = CreepModel((0.1, 1.0, 10.0), (0.8, 0.8, 0.9), dt_s=dt, span=100.0)
    model = KPModel(op, weights, creep=creep)
    t = np.arange(3000) * dt
    target = 37.5 - 15.0 * np.cos(2 * np.pi * 100.0 * t)
    inv = CreepInverse(model.copy(), dt)
    inv.reset(model.copy().inverse(target[0]))  # the creep settled where the run starts, as predict has it
    u = np.empty_like(target)
    for k, y in enumerate(target):
        u[k] = inv.inverse(y)
        inv.model.step(u[k])
        inv.applied(u[k])
    err = (model.copy().predict(u) - target)[100:]
    # um, against 30 um peak to peak; the most just after each reversal, where the KP branch is
    # flat and the fixed point (module docstring) contracts least
    assert np.sqrt(np.mean(err**2)) < 5e-3 and np.max(np.abs(err)) < 0.02
    plain, kp_only = model.copy(), np.empty_like(target)
    for k, y in enumerate(target):
        kp_only[k] = plain.inverse(y)
        plain.step(kp_only[k])
    assert np.max(np.abs(model.copy().predict(kp_only) - target)[100:]) > 0.3  # short by the creep
