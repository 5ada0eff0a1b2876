"""`stagehil simulate` (and `stagehil report` on its recordings) through the real command line.

Every run is short (2 s of simulated time, 0.5 s settle) and there are few of them: one KP
model per session from the real `stagehil identify`, then a handful of closed-loop runs.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from harness import run_cli, run_cli_at_once, run_cli_json, set_args
from stagehil.control import controller_class
from stagehil.runtime.cycle import BASE_FIELDS, TRUTH_SIGNALS
from stagehil.workflows.record import read_recording

DURATION, SETTLE = "2", "0.5"
RATE_HZ = 10_000.0
RESULT_KEYS = {
    "controller", "reference", "rate_hz", "duration_s", "settle_s", "samples", "mean_abs_error_um",
    "rms_error_um", "max_abs_error_um", "reference_range_um", "rms_error_pct", "floor_rms_um", "realtime_factor",
    "true_rms_error_um", "true_max_abs_error_um",
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="session")
def sim_config(kp_config):
    return kp_config[1]


def simulate_args(config, controller, reference, *extra, duration=DURATION, settle=SETTLE) -> tuple[str, ...]:
    return ("simulate", "--config", str(config), "--controller", controller, "--reference", str(reference),
            "--duration", duration, "--settle", settle, *extra, "--json")


def simulate(config, controller, reference, *extra, **kw):
    return run_cli(*simulate_args(config, controller, reference, *extra, **kw))


def one_result(proc) -> dict:
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert len(lines) == 1, proc.stdout  # exactly one JSON object, nothing else on stdout
    result = json.loads(lines[0])
    assert isinstance(result, dict)
    return result


def simulate_json(config, controller, reference, *extra, **kw) -> dict:
    return one_result(simulate(config, controller, reference, *extra, **kw))


@pytest.fixture(scope="module")
def runs(sim_config, tmp_path_factory):
    """The recorded runs the tests below share: (result, recording path) by controller (three
    `simulate` processes, started together)."""
    out = tmp_path_factory.mktemp("simulate")
    controllers = ("adaptive-kp-inverse", "adaptive-kp", "open-loop")
    recs = [out / f"{controller}.h5" for controller in controllers]
    procs = run_cli_at_once(*(simulate_args(sim_config, controller, "paper-triangle", "--record", str(rec))
                              for controller, rec in zip(controllers, recs)))
    return {controller: (one_result(proc), rec) for controller, proc, rec in zip(controllers, procs, recs)}


# ---------------------------------------------------------------------------------------------
# The JSON result


def test_the_json_result_has_every_key_of_the_contract(runs):
    for controller, (result, _) in runs.items():
        assert RESULT_KEYS <= set(result), RESULT_KEYS - set(result)
        assert result["controller"] == controller
        assert result["reference"] == "paper-triangle"
        assert result["rate_hz"] == RATE_HZ
        assert result["duration_s"] == 2.0 and result["settle_s"] == 0.5
        assert result["samples"] == round((2.0 - 0.5) * RATE_HZ) == 15_000
        assert result["floor_rms_um"] > 0
        assert result["realtime_factor"] > 0
        # 1 Hz triangle 2..50 um, every sample after the settle time: both extremes are in it.
        assert result["reference_range_um"] == pytest.approx(48.0, abs=0.01)
        assert result["rms_error_pct"] == pytest.approx(100.0 * result["rms_error_um"] / result["reference_range_um"])
        assert 0 < result["mean_abs_error_um"] <= result["rms_error_um"] <= result["max_abs_error_um"]


def test_adaptive_kp_inverse_tracks_the_paper_triangle_and_open_loop_does_not(runs):
    best = runs["adaptive-kp-inverse"][0]
    worst = runs["open-loop"][0]
    # Measured: 0.031 um RMS (0.065 % of 48 um), floor 0.0077 um; open loop 3.31 um. The bound
    # is about twice the measurement, still well under the 0.1 um the comparison is about.
    assert best["rms_error_um"] < 0.06
    assert best["rms_error_um"] > best["floor_rms_um"]  # nothing beats the sensor
    # A sanity check that the comparison discriminates: measured ratio about 100.
    assert worst["rms_error_um"] > 10.0 * best["rms_error_um"]


def test_the_same_command_twice_gives_the_same_result(sim_config):
    args = simulate_args(sim_config, "adaptive-kp-inverse", "paper-complex", duration="1", settle="0.5")
    a, b = (one_result(proc) for proc in run_cli_at_once(args, args))  # two processes, at the same time
    # Exact: both runs on this machine, the same code, seed and numpy (deterministic, not
    # a claim about other CPUs, where the figures agree only within rounding).
    assert a["rms_error_um"] == b["rms_error_um"]
    assert a["max_abs_error_um"] == b["max_abs_error_um"]


# ---------------------------------------------------------------------------------------------
# Recordings and reports


@pytest.mark.parametrize("controller", ["adaptive-kp-inverse", "adaptive-kp", "open-loop"])
def test_the_recording_holds_every_cycle_and_reproduces_the_result(runs, controller):
    result, rec = runs[controller]
    data, meta = read_recording(rec)
    expected = list(BASE_FIELDS) + list(controller_class(controller).fields) + ["y_true_um"]
    assert list(BASE_FIELDS) == ["t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v", "fault_code"]
    assert [s.name for s in TRUTH_SIGNALS] == ["y_true_um"]
    assert list(data.dtype.names) == expected
    assert meta["fields"] == expected
    assert meta["controller"] == controller
    assert data.size == round(2.0 * RATE_HZ)
    np.testing.assert_array_equal(data["k"], np.arange(data.size))
    # The loop computes these its own way (k * dt, y - yd, u / gain): equal up to an ulp or
    # two (t <= 2 s: 4e-16; e, y <= ~60 um: 1e-14; a relative 2e-16 for ao_v).
    np.testing.assert_allclose(data["t"], data["k"] / RATE_HZ, rtol=0, atol=1e-12)
    np.testing.assert_allclose(data["e_um"], data["y_um"] - data["yd_um"], rtol=0, atol=1e-12)
    assert np.all((data["u_v"] >= 0.0) & (data["u_v"] <= 100.0))  # [safety] of sim.toml
    np.testing.assert_allclose(data["ao_v"], data["u_v"] / 10.0, rtol=1e-12)  # [io] amplifier_gain
    assert np.all(data["fault_code"] == 0.0) and result["fault"] is None
    after = data["e_um"][round(0.5 * RATE_HZ) :]
    assert after.size == result["samples"]
    # The same formula in another process over a strided column of the file: numpy may sum
    # in another order, ~log2(15000) eps = 3e-15 relative at most. The maximum is exact.
    assert float(np.sqrt(np.mean(after**2))) == pytest.approx(result["rms_error_um"], rel=1e-12)
    assert float(np.max(np.abs(after))) == result["max_abs_error_um"]
    # The true error, from the stage's true position in the same rows.
    true_after = (data["y_true_um"] - data["yd_um"])[round(0.5 * RATE_HZ) :]
    assert float(np.sqrt(np.mean(true_after**2))) == pytest.approx(result["true_rms_error_um"], rel=1e-12)
    assert float(np.max(np.abs(true_after))) == result["true_max_abs_error_um"]


@pytest.mark.parametrize(
    ("controller", "figures"),
    [
        ("adaptive-kp", ["tracking.png", "control.png", "estimates.png", "hysteresis.png"]),
        ("open-loop", ["tracking.png", "control.png", "hysteresis.png"]),  # no estimates to plot
    ],
)
def test_report_draws_the_recording(runs, tmp_path, controller, figures):
    _, rec = runs[controller]
    out = tmp_path / "figures"
    result = run_cli_json("report", str(rec), "--out", str(out))
    assert [p.split("/")[-1] for p in result["figures"]] == figures
    assert sorted(p.name for p in out.iterdir()) == sorted(figures)
    for name in figures:
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5_000, name


# ---------------------------------------------------------------------------------------------
# CSV references


def test_a_csv_reference_file_is_tracked(sim_config, tmp_path):
    t = np.linspace(0.0, 2.0, 401)
    yd = 20.0 + 10.0 * np.sin(2.0 * np.pi * 1.5 * t)
    csv = tmp_path / "wave.csv"
    # Columns in any order, an extra one ignored.
    csv.write_text("note,yd,t\n" + "".join(f"x,{b!r},{a!r}\n" for a, b in zip(t.tolist(), yd.tolist())))
    result = simulate_json(sim_config, "adaptive-kp-inverse", csv)
    assert result["reference"] == str(csv)
    assert result["samples"] == 15_000
    assert result["reference_range_um"] == pytest.approx(20.0, abs=0.01)
    # Measured 0.030 um RMS on this wave.
    assert result["rms_error_um"] < 0.06


# ---------------------------------------------------------------------------------------------
# Bad input: exit 2, a message naming the problem, nothing on stdout, no recording


def _csv(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


BAD = [
    pytest.param(lambda p: ("bang-bang", "paper-triangle", DURATION, SETTLE, None),
                 ["unknown controller 'bang-bang'", "adaptive-kp-inverse"], id="unknown-controller"),
    pytest.param(lambda p: ("pid", "paper-square", DURATION, SETTLE, None),
                 ["unknown reference 'paper-square'", "paper-triangle"], id="unknown-reference"),
    pytest.param(lambda p: ("pid", _csv(p, "nocol.csv", "t,y\n0,1\n1,2\n"), DURATION, SETTLE, None),
                 ["nocol.csv", "no column 'yd'"], id="csv-missing-column"),
    pytest.param(lambda p: ("pid", _csv(p, "nan.csv", "t,yd\n0,1\n0.5,nan\n1,2\n"), DURATION, SETTLE, None),
                 ["nan.csv, line 3", "'yd'", "NaN"], id="csv-nan-cell"),
    pytest.param(lambda p: ("pid", _csv(p, "order.csv", "t,yd\n0,1\n0.5,3\n0.4,2\n1,2\n"), DURATION, SETTLE, None),
                 ["order.csv, line 4", "strictly increasing"], id="csv-time-not-increasing"),
    pytest.param(lambda p: ("pid", "paper-triangle", "0", "0", None), ["0 < duration"], id="duration-zero"),
    pytest.param(lambda p: ("pid", "paper-triangle", "-1", "0", None), ["0 < duration"], id="duration-negative"),
    pytest.param(lambda p: ("pid", "paper-triangle", "1", "1", None), ["settle < duration"], id="settle-equals-duration"),
    pytest.param(lambda p: ("pid", "paper-triangle", "1", "1.5", None), ["settle < duration"], id="settle-beyond-duration"),
    pytest.param(lambda p: ("pid", "paper-triangle", DURATION, SETTLE, {"loop.rate_hzz": 10000}),
                 ["loop.rate_hzz", "unknown key"], id="unknown-config-key"),
]


@pytest.fixture(scope="module")
def bad_runs(sim_config, tmp_path_factory):
    """`simulate --record` on each case of BAD, in a directory of its own, the processes all
    started together: ``(the finished process, the recording it must not write)`` by case."""
    cases, commands = [], []
    for param in BAD:
        case = param.values[0]
        directory = tmp_path_factory.mktemp("bad-input")
        controller, reference, duration, settle, overrides = case(directory)
        rec = directory / "never.h5"
        cases.append((case, rec))
        commands.append(simulate_args(sim_config, controller, reference, *set_args(overrides or {}), "--record", str(rec),
                                      duration=duration, settle=settle))
    return {case: (proc, rec) for (case, rec), proc in zip(cases, run_cli_at_once(*commands))}


@pytest.mark.parametrize(("case", "messages"), BAD)
def test_bad_input_exits_2_with_a_message_and_writes_nothing(bad_runs, case, messages):
    proc, rec = bad_runs[case]
    assert proc.returncode == 2, proc.stderr
    for text in messages:
        assert text in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
    assert not rec.exists()


def test_an_infinite_duration_with_a_csv_reference_is_bad_input(sim_config, tmp_path):
    csv = _csv(tmp_path, "ok.csv", "t,yd\n0,10\n1,30\n2,10\n")
    proc = simulate(sim_config, "pid", csv, duration="inf", settle="0")
    assert proc.returncode == 2, proc.stderr
    assert "duration" in proc.stderr and "Traceback" not in proc.stderr
    assert proc.stdout == ""


def test_a_settle_time_that_leaves_no_samples_is_bad_input(sim_config, tmp_path):
    rec = tmp_path / "never.h5"
    proc = simulate(sim_config, "pid", "paper-triangle", "--record", str(rec), duration="1", settle="0.99996")
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
    assert not rec.exists()
