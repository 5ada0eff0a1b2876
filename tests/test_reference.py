"""Reference trajectories: built-ins and their defaults, REF parsing, CSV files, ramp-in."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stagehil.errors import ParameterError
from stagehil.numerics.reference import BUILTINS, Reference, ReferenceFileError, parse_reference, with_ramp_in

DT = 1e-4  # 10 kHz, the default loop rate


def ref(spec: str, duration_s: float = 2.0, dt_s: float = DT, **kw) -> Reference:
    return parse_reference(spec, dt_s=dt_s, duration_s=duration_s, **kw)


def at(r: Reference, t_s: float) -> float:
    return float(r.yd_um[int(round(t_s / r.dt_s))])


# --- the grid -------------------------------------------------------------------------------


def test_ten_seconds_at_ten_khz_is_exactly_100000_samples():
    r = ref("paper-triangle", duration_s=10.0)
    assert r.yd_um.shape == (100_000,) and r.yd_um.dtype == np.float64
    assert r.dt_s == DT
    assert r.duration_s == pytest.approx(10.0)
    assert r.name == "paper-triangle"


def test_setpoints_are_read_only_and_the_reference_is_frozen():
    r = ref("sine")
    with pytest.raises(ValueError):
        r.yd_um[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.dt_s = 1.0


def test_padded_holds_the_last_value():
    r = ref("step", duration_s=1.0)
    p = r.padded()
    assert p.shape == (r.yd_um.size + 2,)
    np.testing.assert_array_equal(p[: r.yd_um.size], r.yd_um)
    np.testing.assert_array_equal(p[-3:], [30.0, 30.0, 30.0])
    assert r.padded(5)[-5:].tolist() == [r.yd_um[-1]] * 5
    np.testing.assert_array_equal(r.padded(0), r.yd_um)
    # Every k of the loop can take yd[k:k+3].
    assert all(p[k : k + 3].size == 3 for k in (0, r.yd_um.size - 1))
    with pytest.raises(ParameterError, match="lookahead"):
        r.padded(-1)


def test_range_is_max_minus_min():
    assert ref("triangle").range_um == pytest.approx(40.0)


# --- built-ins and their defaults -----------------------------------------------------------


def test_paper_triangle_defaults_2_to_50_um_at_1_hz_starting_low_and_rising():
    r = ref("paper-triangle", duration_s=3.0)
    assert r.yd_um.min() == pytest.approx(2.0)
    assert r.yd_um.max() == pytest.approx(50.0)
    assert r.yd_um[0] == pytest.approx(2.0) and r.yd_um[1] > r.yd_um[0]
    assert at(r, 0.5) == pytest.approx(50.0)
    period = int(round(1.0 / DT))
    # Periodic up to the rounding of the phase t f mod 1 (t <= 3 s: ~1e-15, times 96 um/period)
    np.testing.assert_allclose(r.yd_um[period:], r.yd_um[:-period], atol=1e-9)
    assert r.params == {"low": 2.0, "high": 50.0, "freq": 1.0}


def test_paper_complex_defaults_span_2_to_58_25_um_and_start_at_2():
    r = ref("paper-complex", duration_s=2.0)
    assert r.yd_um[0] == pytest.approx(2.0)
    assert r.yd_um.min() == pytest.approx(2.0)
    assert r.yd_um.max() == pytest.approx(2.0 + 0.75 * 75.0)  # 58.25
    assert r.params == {"gain": 0.75, "offset": 2.0}
    # The paper's wave through the gain: 22.5 sin(10 pi t - pi/2) + 15 sin(2 pi t - pi/2) + 37.5 V.
    t = 0.13
    u = 22.5 * np.sin(10 * np.pi * t - np.pi / 2) + 15 * np.sin(2 * np.pi * t - np.pi / 2) + 37.5
    assert at(r, t) == pytest.approx(2.0 + 0.75 * u)


def test_paper_complex_gain_and_offset_override():
    r = ref("paper-complex:gain=0.5,offset=0")
    assert r.yd_um.min() == pytest.approx(0.0)
    assert r.yd_um.max() == pytest.approx(37.5)
    assert r.name == "paper-complex:gain=0.5,offset=0"
    assert r.params == {"gain": 0.5, "offset": 0.0}


def test_sine_defaults_start_at_the_minimum():
    r = ref("sine")
    assert r.yd_um[0] == pytest.approx(5.0)
    assert r.yd_um.max() == pytest.approx(45.0)
    assert at(r, 0.5) == pytest.approx(45.0)
    assert r.params == {"center": 25.0, "amplitude": 20.0, "freq": 1.0, "phase": -90.0}


def test_sine_overrides():
    r = ref("sine:center=10,amplitude=2,freq=5,phase=0")
    assert r.yd_um[0] == pytest.approx(10.0)
    assert at(r, 0.05) == pytest.approx(12.0)  # quarter period of 5 Hz
    assert r.range_um == pytest.approx(4.0)


def test_triangle_defaults_and_overrides():
    r = ref("triangle")
    assert (r.yd_um.min(), r.yd_um.max(), r.yd_um[0]) == pytest.approx((5.0, 45.0, 5.0))
    r = ref("triangle:low=5,high=20,freq=2")
    assert (r.yd_um.min(), r.yd_um.max()) == pytest.approx((5.0, 20.0))
    assert at(r, 0.25) == pytest.approx(20.0)
    assert at(r, 0.5) == pytest.approx(5.0)
    assert r.params == {"low": 5.0, "high": 20.0, "freq": 2.0}


def test_chirp_starts_at_its_minimum_and_sweeps_f0_to_f1_over_the_duration():
    r = ref("chirp", duration_s=2.0)
    assert r.yd_um[0] == pytest.approx(5.0)
    assert r.yd_um.min() >= 5.0 - 1e-9 and r.yd_um.max() <= 45.0 + 1e-9
    # Linear sweep 0.5 -> 20 Hz over 2 s: (0.5 + 20) / 2 * 2 = 20.5 cycles.
    above = r.yd_um > 25.0
    upward_crossings = int(np.count_nonzero(above[1:] & ~above[:-1]))
    assert upward_crossings in (20, 21)
    # Slow at the start, fast at the end: far fewer crossings in the first quarter.
    q = r.yd_um.size // 4
    first = np.count_nonzero(above[1:q] & ~above[: q - 1])
    last = np.count_nonzero(above[-q + 1 :] & ~above[-q:-1])
    assert first < last


def test_chirp_overrides():
    r = ref("chirp:center=10,amplitude=1,f0=1,f1=2", duration_s=1.0)
    assert r.yd_um[0] == pytest.approx(9.0)
    assert r.params == {"center": 10.0, "amplitude": 1.0, "f0": 1.0, "f1": 2.0}


def test_multisine_peaks_are_exactly_center_plus_minus_amplitude_and_deterministic():
    r = ref("multisine", duration_s=3.0)
    # Mapped affinely onto [center - amplitude, center + amplitude] from its own sampled extremes:
    # exact by construction up to one or two roundings of numbers ~50 (~1e-14), whatever the
    # CPU's np.sin gives for the samples in between.
    assert r.yd_um.max() == pytest.approx(45.0, abs=1e-12)
    assert r.yd_um.min() == pytest.approx(5.0, abs=1e-12)
    np.testing.assert_array_equal(r.yd_um, ref("multisine", duration_s=3.0).yd_um)  # same code, same process
    assert r.params == {"center": 25.0, "amplitude": 20.0, "n": 5, "f0": 0.5, "f1": 10.0}


def test_multisine_overrides():
    r = ref("multisine:n=8,center=10,amplitude=3,f0=1,f1=50", duration_s=1.0)
    assert r.yd_um.max() == pytest.approx(13.0, abs=1e-12)
    assert r.yd_um.min() == pytest.approx(7.0, abs=1e-12)
    assert r.params["n"] == 8 and isinstance(r.params["n"], int)
    assert ref("multisine:n=1", duration_s=4.0).range_um == pytest.approx(40.0)


def test_step_defaults():
    r = ref("step", duration_s=1.0)
    assert at(r, 0.0) == 10.0 and at(r, 0.4999) == 10.0
    assert at(r, 0.5) == 30.0 and r.yd_um[-1] == 30.0
    r = ref("step:low=3,high=1,at=0.1", duration_s=1.0)
    assert at(r, 0.05) == 3.0 and at(r, 0.2) == 1.0


@pytest.mark.parametrize("turn", [0.02, 0.1, 0.3, 0.8])
def test_raster_stays_in_range_turns_at_rest_and_scans_the_rest_of_the_line_at_one_speed(turn):
    low, high, freq = 5.0, 45.0, 100.0
    r = ref(f"raster:low={low},high={high},freq={freq},turn={turn}", duration_s=0.05, dt_s=1e-6)
    y, dt = r.yd_um, r.dt_s
    assert r.period_s == pytest.approx(1.0 / freq)
    assert y[0] == low and y.min() >= low and y.max() <= high + 1e-12
    assert y.max() == pytest.approx(high, abs=1e-6)  # it reaches both ends
    v = np.diff(y) / dt
    speed = 2 * (high - low) * freq / (1 - turn / 2)  # the module's derivation: v = 2 span / (T (1 - turn / 2))
    accel = 2 * speed / (turn / (2 * freq))
    # No step in velocity anywhere: consecutive slopes differ by at most the turnaround's
    # acceleration times a sample (plus round-off), where a triangle's would jump by 2 v.
    assert np.max(np.abs(np.diff(v))) <= accel * dt * 1.01 + 1e-6
    at_speed = np.isclose(np.abs(v), speed, rtol=1e-6)
    assert at_speed.mean() == pytest.approx(1 - turn, abs=0.002)
    # Every line alike: it repeats with its period.
    n_period = round(r.period_s / dt)
    np.testing.assert_allclose(y[n_period:], y[:-n_period], atol=1e-9)


def test_raster_without_turnarounds_is_the_triangle_and_a_bad_turn_is_refused():
    np.testing.assert_allclose(ref("raster:turn=0,freq=3").yd_um, ref("triangle:freq=3").yd_um, atol=1e-9)
    for bad in ("1", "-0.1", "1.5"):
        with pytest.raises(ParameterError, match=r"raster: turn .* must be in \[0, 1\)"):
            ref(f"raster:turn={bad}")


@pytest.mark.parametrize("spec, period_s", [("sine:freq=100", 0.01), ("triangle:freq=20", 0.05), ("raster", 0.1),
                                            ("paper-triangle", 1.0), ("paper-complex", 1.0), ("chirp", None),
                                            ("multisine", None), ("step", None)])
def test_a_builtin_knows_its_period_and_a_ramp_in_keeps_it(spec, period_s):
    r = ref(spec)
    assert r.period_s == (None if period_s is None else pytest.approx(period_s))
    assert with_ramp_in(r, 0.0, ramp_s=0.1).period_s == r.period_s
    if period_s is not None:  # it does repeat with it
        n = round(period_s / DT)
        np.testing.assert_allclose(r.yd_um[n:], r.yd_um[:-n], atol=1e-9)


def test_a_csv_file_declares_no_period(tmp_path):
    path = tmp_path / "ref.csv"
    path.write_text("t,yd\n0,1\n0.01,2\n")
    assert ref(str(path)).period_s is None


@pytest.mark.parametrize("name", sorted(BUILTINS))
def test_every_builtin_documents_its_defaults_and_giving_them_changes_nothing(name):
    b = BUILTINS[name]
    assert b.doc and set(b.units) == set(b.defaults)
    spec = name + ":" + ",".join(f"{k}={v}" for k, v in b.defaults.items())
    np.testing.assert_array_equal(ref(spec, duration_s=1.0).yd_um, ref(name, duration_s=1.0).yd_um)
    # The generator is usable directly, on any time vector.
    t = np.arange(100) * 1e-2
    np.testing.assert_allclose(b(t, duration_s=1.0), ref(name, duration_s=1.0, dt_s=1e-2).yd_um)


def test_spaces_around_parameters_are_tolerated():
    r = ref(" triangle: low = 1 , high = 2 ")
    assert (r.yd_um.min(), r.yd_um.max()) == pytest.approx((1.0, 2.0))


# --- errors in the REF ----------------------------------------------------------------------


def test_unknown_name_lists_the_builtins():
    with pytest.raises(ParameterError, match=r"unknown reference 'sawtooth'.*paper-triangle.*multisine"):
        ref("sawtooth")


def test_unknown_key_names_it_and_the_accepted_keys():
    with pytest.raises(ParameterError, match=r"unknown parameter 'freqency'.*low, high, freq"):
        ref("triangle:freqency=2")


@pytest.mark.parametrize(
    "spec, match",
    [
        ("sine:freq=fast", r"freq='fast' is not a finite number"),
        ("sine:amplitude=nan", r"amplitude='nan' is not a finite number"),
        ("sine:center=inf", r"center='inf' is not a finite number"),
        ("sine:freq=", r"freq='' is not a finite number"),
        ("sine:freq", r"'freq' is not key=value"),
        ("sine:freq=1,freq=2", r"'freq' is given twice"),
        ("multisine:n=2.5", r"n must be an integer"),
        ("multisine:n=0", r"n must be an integer in 1\.\.1000"),
    ],
)
def test_bad_values_name_the_key(spec, match):
    with pytest.raises(ParameterError, match=match):
        ref(spec)


@pytest.mark.parametrize(
    "spec, match",
    [
        ("triangle:low=20,high=20", r"high > low"),
        ("paper-triangle:low=60", r"high > low"),
        ("triangle:freq=0", r"freq must be > 0"),
        ("sine:freq=-1", r"freq must be > 0"),
        ("sine:amplitude=-1", r"amplitude must be >= 0"),
        ("chirp:f0=5,f1=5", r"f1 > f0"),
        ("chirp:f0=0", r"f0 must be > 0"),
        ("multisine:f1=0.1", r"f1 > f0"),
        ("paper-complex:gain=0", r"gain must be > 0"),
        ("step:at=-1", r"at must be >= 0"),
        ("chirp:f1=5000", r"Nyquist"),
    ],
)
def test_out_of_bounds_parameters(spec, match):
    with pytest.raises(ParameterError, match=match):
        ref(spec)


@pytest.mark.parametrize(
    "dt_s, duration_s, match",
    [(0.0, 1.0, "dt_s"), (float("nan"), 1.0, "dt_s"), (DT, 0.0, "duration_s"), (DT, -1.0, "duration_s")],
)
def test_grid_arguments_must_be_positive(dt_s, duration_s, match):
    with pytest.raises(ParameterError, match=match):
        parse_reference("sine", dt_s=dt_s, duration_s=duration_s)


def test_empty_spec():
    with pytest.raises(ParameterError, match="built-in name or a .csv path"):
        ref("  ")


# --- CSV files ------------------------------------------------------------------------------


def write(tmp_path, text: str, name: str = "traj.csv"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_csv_is_interpolated_onto_the_grid_and_sets_the_length(tmp_path):
    path = write(tmp_path, "t,yd\n0,0\n1,10\n2,30\n")
    r = parse_reference(str(path), dt_s=0.1, duration_s=99.0)  # duration_s is ignored for CSVs
    assert r.yd_um.size == 21  # k = 0..20, t = k * 0.1 <= 2
    assert r.yd_um[0] == 0.0 and r.yd_um[-1] == pytest.approx(30.0)
    assert at(r, 0.5) == pytest.approx(5.0)
    assert at(r, 1.5) == pytest.approx(20.0)
    np.testing.assert_allclose(r.yd_um, np.interp(np.arange(21) * 0.1, [0, 1, 2], [0, 10, 30]))
    assert r.name == str(path)
    assert r.params["rows"] == 3 and r.params["t_last_s"] == 2.0 and r.params["file"] == str(path)


def test_csv_column_order_is_free_and_other_columns_are_ignored(tmp_path):
    path = write(tmp_path, "note, yd ,volts,t\na,1,9,0\nb,3,9,0.002\n\n")
    r = parse_reference(str(path), dt_s=1e-3, duration_s=1.0)
    np.testing.assert_allclose(r.yd_um, [1.0, 2.0, 3.0])


def test_csv_relative_to_base_dir_and_starting_after_zero_holds_the_first_value(tmp_path):
    write(tmp_path, "t,yd\n0.5,4\n1.0,8\n", name="late.csv")
    r = parse_reference("late.csv", dt_s=0.25, duration_s=1.0, base_dir=tmp_path)
    np.testing.assert_allclose(r.yd_um, [4.0, 4.0, 4.0, 6.0, 8.0])


def test_csv_with_nonuniform_times_at_the_loop_rate(tmp_path):
    t = np.array([0.0, 0.013, 0.4, 0.41, 1.0])
    y = np.array([2.0, 7.0, 40.0, 41.0, 3.0])
    write(tmp_path, "t,yd\n" + "".join(f"{float(a)!r},{float(b)!r}\n" for a, b in zip(t, y)))
    r = parse_reference("traj.csv", dt_s=DT, duration_s=1.0, base_dir=tmp_path)
    assert r.yd_um.size == 10_001
    np.testing.assert_allclose(r.yd_um, np.interp(np.arange(10_001) * DT, t, y), atol=1e-9)


def test_csv_missing_file(tmp_path):
    with pytest.raises(ReferenceFileError, match=r"nope\.csv does not exist"):
        parse_reference("nope.csv", dt_s=DT, duration_s=1.0, base_dir=tmp_path)


def test_csv_missing_column_says_which_columns_were_found(tmp_path):
    path = write(tmp_path, "time,yd\n0,1\n1,2\n")
    with pytest.raises(ReferenceFileError, match=r"no column 't'.*columns found: \['time', 'yd'\]"):
        parse_reference(str(path), dt_s=DT, duration_s=1.0)
    path = write(tmp_path, "t;yd\n0;1\n1;2\n")
    with pytest.raises(ReferenceFileError, match=r"no column 't'.*\['t;yd'\].*comma-separated"):
        parse_reference(str(path), dt_s=DT, duration_s=1.0)
    path = write(tmp_path, "t,y\n0,1\n1,2\n")
    with pytest.raises(ReferenceFileError, match=r"no column 'yd'"):
        parse_reference(str(path), dt_s=DT, duration_s=1.0)


@pytest.mark.parametrize(
    "text, match",
    [
        ("t,yd\n0,1\n0.5,nan\n1,2\n", r"line 3: column 'yd' is 'nan'"),
        ("t,yd\n0,1\n0.5,\n1,2\n", r"line 3: column 'yd' is empty"),
        ("t,yd\n0,1\n0.5\n1,2\n", r"line 3: column 'yd' is empty"),
        ("t,yd\n0,1\n,3\n1,2\n", r"line 3: column 't' is empty"),
        ("t,yd\n0,1\n0.5,abc\n", r"line 3: column 'yd' is 'abc', not a number"),
        ("t,yd\n0,1\n1,2\n1,3\n", r"line 4: t=1\.0 s does not increase"),
        ("t,yd\n0,1\n2,2\n1,3\n", r"line 4: t=1\.0 s does not increase"),
        ("t,yd\n0,1\n", r"1 data row\(s\).*at least 2"),
        ("t,yd\n", r"0 data row\(s\)"),
        ("", r"is empty"),
        ("t,yd\n-0.1,1\n1,2\n", r"line 2: the first time is t=-0\.1 s.*at or after 0"),
    ],
)
def test_csv_errors_name_the_file_and_line(tmp_path, text, match):
    path = write(tmp_path, text)
    with pytest.raises(ReferenceFileError, match=match) as info:
        parse_reference(str(path), dt_s=DT, duration_s=1.0)
    assert str(path) in str(info.value)


def test_reference_file_error_is_a_parameter_error_and_a_value_error():
    assert issubclass(ReferenceFileError, ParameterError)
    assert issubclass(ReferenceFileError, ValueError)


# --- ramp-in --------------------------------------------------------------------------------


def test_ramp_in_starts_at_the_stage_and_joins_the_reference_smoothly():
    base = ref("sine", duration_s=1.0)
    r = with_ramp_in(base, 60.0, ramp_s=0.2)
    assert r.yd_um[0] == 60.0
    k_end = int(round(0.2 / DT))
    np.testing.assert_array_equal(r.yd_um[k_end:], base.yd_um[k_end:])
    # No jump: steps stay small, and the second difference stays at the size the quintic allows
    # (|s''| <= 10/sqrt(3)), far from the 55 um a jump would give.
    delta = 60.0 - 5.0
    bound = delta * 10 / np.sqrt(3) * (DT / 0.2) ** 2 + np.abs(np.diff(base.yd_um, 2)).max()
    assert np.abs(np.diff(r.yd_um, 2)).max() <= 1.01 * bound
    assert bound < 1e-2
    # Zero blend velocity at both ends: the first steps follow the reference's own slope.
    assert abs((r.yd_um[1] - r.yd_um[0]) - (base.yd_um[1] - base.yd_um[0])) < 1e-6
    assert abs((r.yd_um[k_end] - r.yd_um[k_end - 1]) - (base.yd_um[k_end] - base.yd_um[k_end - 1])) < 1e-6
    # Midway the blend is half done.
    assert at(r, 0.1) == pytest.approx(at(base, 0.1) + delta / 2)


def test_ramp_in_keeps_the_name_and_records_itself():
    base = ref("paper-triangle", duration_s=1.0)
    r = with_ramp_in(base, 0.0)
    assert r.name == base.name and r.dt_s == base.dt_s
    assert r.params == {**base.params, "ramp_in_s": 0.2, "ramp_from_um": 0.0}
    assert "ramp_in_s" not in base.params  # the original is untouched
    assert r.yd_um.size == base.yd_um.size


def test_ramp_in_from_the_reference_start_changes_nothing():
    base = ref("paper-complex", duration_s=1.0)
    np.testing.assert_array_equal(with_ramp_in(base, 2.0).yd_um, base.yd_um)


def test_ramp_in_errors():
    base = ref("step", duration_s=0.1)
    with pytest.raises(ParameterError, match="ramp_s=0.2 s is longer than the reference"):
        with_ramp_in(base, 0.0)
    with pytest.raises(ParameterError, match="ramp_s must be > 0"):
        with_ramp_in(base, 0.0, ramp_s=0.0)
    with pytest.raises(ParameterError, match="y0_um must be finite"):
        with_ramp_in(base, float("nan"), ramp_s=0.05)


def test_reference_rejects_bad_setpoints():
    with pytest.raises(ParameterError, match="yd_um must be finite; entry 1"):
        Reference(name="x", dt_s=DT, yd_um=np.array([1.0, np.nan]), params={})
    with pytest.raises(ParameterError, match="at least one setpoint"):
        Reference(name="x", dt_s=DT, yd_um=np.array([]), params={})
    with pytest.raises(ParameterError, match="dt_s must be > 0"):
        Reference(name="x", dt_s=0.0, yd_um=np.array([1.0]), params={})
