"""Recording files (stagehil.workflows.record) and the PNG report drawn from them (stagehil.workflows.report)."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest

from stagehil.errors import StagehilError
from stagehil.workflows.record import RECORDING_FORMAT, Recorder, RecordingError, read_recording
from stagehil.workflows.report import _minmax_indices, make_report

FIELDS = ["t", "k", "yd_um", "y_um", "e_um", "u_v", "ao_v"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def rows_for(k0: int, n: int, ncol: int = len(FIELDS)) -> np.ndarray:
    return np.arange(k0 * ncol, (k0 + n) * ncol, dtype=float).reshape(n, ncol)


# -- round trip ----------------------------------------------------------------------


def test_round_trip_fields_values_meta(tmp_path):
    path = tmp_path / "run.h5"
    meta = {"controller": "adaptive-kp-inverse", "reference": "paper-triangle", "rate_hz": 10000,
            "config": {"loop": {"rate_hz": 10000}}, "gain": np.float64(0.7), "nan_value": float("nan")}
    data = np.random.default_rng(0).normal(size=(1000, len(FIELDS)))
    with Recorder(path, FIELDS, meta=meta, chunk_rows=256) as rec:
        rec.append(data)
        rec.update_meta(results={"rms_error_um": 0.0123, "samples": np.int64(1000)})
        assert rec.rows == 1000
    assert rec.closed

    got, m = read_recording(path)
    assert got.dtype.names == tuple(FIELDS)
    assert all(got.dtype[name] == np.float64 for name in FIELDS)
    np.testing.assert_array_equal(np.column_stack([got[f] for f in FIELDS]), data)
    assert m["fields"] == FIELDS
    assert m["controller"] == "adaptive-kp-inverse" and m["rate_hz"] == 10000
    assert m["config"] == {"loop": {"rate_hz": 10000}}
    assert m["gain"] == 0.7 and m["nan_value"] is None  # strict JSON: NaN stored as null
    assert m["results"] == {"rms_error_um": 0.0123, "samples": 1000}
    assert m["version"] == 1 and m["created"].endswith("+00:00")

    with h5py.File(path, "r") as f:  # the layout outside scripts rely on
        assert f.attrs["format"] == RECORDING_FORMAT
        assert int(f.attrs["version"]) == 1
        assert list(f.attrs["fields"]) == FIELDS
        assert json.loads(f.attrs["meta"])["reference"] == "paper-triangle"
        ds = f["signals"]
        assert ds.ndim == 1 and ds.maxshape == (None,) and ds.chunks == (256,)


def test_numpy_one_liner_and_single_row_and_structured_rows(tmp_path):
    path = tmp_path / "r.h5"
    with Recorder(path, ["t", "y_um"]) as rec:
        rec.append(np.array([0.0, 1.0]))  # one row as 1-D
        rec.append(np.array([(2, 3)], dtype=[("y_um", "f4"), ("t", "i4")]))  # by name, any order
        rec.append(np.empty((0, 2)))  # nothing
        rec.append([[4, 5]])  # integers convert exactly
    data = h5py.File(path, "r")["signals"][:]
    np.testing.assert_array_equal(data["t"], [0.0, 3.0, 4.0])
    np.testing.assert_array_equal(data["y_um"], [1.0, 2.0, 5.0])


def test_pandas_one_liner(tmp_path):
    pd = pytest.importorskip("pandas")
    path = tmp_path / "r.h5"
    with Recorder(path, FIELDS) as rec:
        rec.append(rows_for(0, 10))
    df = pd.DataFrame(h5py.File(path, "r")["signals"][:])
    assert list(df.columns) == FIELDS and len(df) == 10
    assert df["y_um"].iloc[1] == rows_for(1, 1)[0, 3]


def test_nan_is_recorded(tmp_path):
    path = tmp_path / "r.h5"
    with Recorder(path, ["t", "y_um"]) as rec:
        rec.append([[0.0, np.nan], [1.0, np.inf]])
    data, _ = read_recording(path)
    assert np.isnan(data["y_um"][0]) and np.isinf(data["y_um"][1])


# -- reading while the writer appends (SWMR) -------------------------------------------

READER = """
import sys, json
from stagehil.workflows.record import read_recording
data, meta = read_recording(sys.argv[1])
print(json.dumps({"n": int(data.size), "last_k": float(data["k"][-1]) if data.size else None,
                  "controller": meta.get("controller")}))
"""


def read_in_other_process(path) -> dict:
    proc = subprocess.run([sys.executable, "-c", READER, str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_reader_sees_rows_while_writer_is_open(tmp_path):
    path = tmp_path / "live.h5"
    rec = Recorder(path, FIELDS, meta={"controller": "pid"}, chunk_rows=64)
    try:
        seen = []
        for i, n in enumerate([100, 1, 250]):
            k0 = sum(seen[-1:]) if seen else 0
            block = rows_for(k0, n)
            rec.append(block)
            expected = k0 + n
            data, meta = read_recording(path)  # same process
            assert data.size == expected and meta["controller"] == "pid"
            np.testing.assert_array_equal(data[-n:]["k"], block[:, 1])
            if i != 1:  # another process, through SWMR (a plain h5py open would be refused)
                other = read_in_other_process(path)
                assert other["n"] == expected and other["last_k"] == block[-1, 1]
            seen.append(expected)
    finally:
        rec.close()
    assert read_recording(path)[0].size == 351


def test_live_reader_follows_with_refresh(tmp_path):
    path = tmp_path / "live.h5"
    with Recorder(path, ["t", "y_um"], chunk_rows=16) as rec:
        rec.append(np.zeros((5, 2)))
        with h5py.File(path, "r", swmr=True) as f:
            ds = f["signals"]
            assert ds.shape == (5,)
            rec.append(np.ones((40, 2)))
            ds.refresh()
            assert ds.shape == (45,)
            assert ds[-1]["y_um"] == 1.0


def test_recording_left_open_by_a_dead_writer_is_readable(tmp_path):
    path = tmp_path / "crash.h5"
    code = (
        "import os, sys, numpy as np\n"
        "from stagehil.workflows.record import Recorder\n"
        "rec = Recorder(sys.argv[1], ['t', 'y_um'])\n"
        "rec.append(np.ones((7, 2)))\n"
        "os._exit(0)\n"  # no close
    )
    subprocess.run([sys.executable, "-c", code, str(path)], check=True, timeout=60)
    data, _ = read_recording(path)
    assert data.size == 7


# -- errors --------------------------------------------------------------------------


def test_wrong_row_shape_names_the_columns(tmp_path):
    with Recorder(tmp_path / "r.h5", ["t", "y_um", "u_v"]) as rec:
        with pytest.raises(RecordingError, match=r"shape \(n, 3\).*\['t', 'y_um', 'u_v'\].*\(4, 2\)"):
            rec.append(np.zeros((4, 2)))
        with pytest.raises(RecordingError, match=r"shape \(n, 3\)"):
            rec.append(np.zeros(5))
        with pytest.raises(RecordingError, match=r"lack the fields \['u_v'\]"):
            rec.append(np.zeros(2, dtype=[("t", "f8"), ("y_um", "f8")]))
        assert rec.rows == 0


@pytest.mark.parametrize("bad", [np.array([["a", "b"]]), np.array([[1 + 2j, 0]]), np.array([[True, False]]),
                                 [[object(), 1.0]]])
def test_non_float_rows(tmp_path, bad):
    with Recorder(tmp_path / "r.h5", ["t", "y_um"]) as rec:
        with pytest.raises(RecordingError, match=r"real numbers \(float64\)"):
            rec.append(bad)


def test_error_types():
    assert issubclass(RecordingError, StagehilError) and issubclass(RecordingError, ValueError)


def test_bad_fields_and_meta(tmp_path):
    with pytest.raises(RecordingError, match="unique; repeated: \\['t'\\]"):
        Recorder(tmp_path / "a.h5", ["t", "y_um", "t"])
    with pytest.raises(RecordingError, match="sequence of names"):
        Recorder(tmp_path / "a.h5", "t")
    with pytest.raises(RecordingError, match="empty"):
        Recorder(tmp_path / "a.h5", [])
    with pytest.raises(RecordingError, match="chunk_rows"):
        Recorder(tmp_path / "a.h5", ["t"], chunk_rows=0)
    with pytest.raises(RecordingError, match=r"\['fields'\] are reserved"):
        Recorder(tmp_path / "a.h5", ["t"], meta={"fields": 1})
    with pytest.raises(RecordingError, match=r"meta value config.driver is a object.*convert it"):
        Recorder(tmp_path / "a.h5", ["t"], meta={"config": {"driver": object()}})
    with Recorder(tmp_path / "b.h5", ["t"]) as rec:
        with pytest.raises(RecordingError, match="reserved"):
            rec.update_meta(version=2)
    with pytest.raises(RecordingError, match="closed"):
        rec.append([[1.0]])
    with pytest.raises(RecordingError, match="closed"):
        rec.update_meta(a=1)


def test_not_a_recording(tmp_path):
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        f["signals"] = np.zeros(3)
    with pytest.raises(RecordingError, match=r"not a stagehil recording \(no format attribute"):
        read_recording(plain)
    with h5py.File(plain, "a") as f:
        f.attrs["format"] = "something.else"
    with pytest.raises(RecordingError, match=r"format 'something.else', expected 'stagehil.recording'"):
        read_recording(plain)
    text = tmp_path / "notes.h5"
    text.write_text("hello\n")
    with pytest.raises(RecordingError, match="not a readable HDF5 file"):
        read_recording(text)


def test_missing_file_and_missing_directory(tmp_path):
    with pytest.raises(RecordingError, match="no such recording"):
        read_recording(tmp_path / "nope.h5")
    with pytest.raises(RecordingError, match="directory .* does not exist"):
        read_recording(tmp_path / "no" / "dir" / "nope.h5")
    nested = tmp_path / "new" / "dir" / "r.h5"  # a recorder creates parent directories
    with Recorder(nested, ["t"]) as rec:
        rec.append([[0.0]])
    assert read_recording(nested)[0].size == 1


def test_recorder_replaces_an_existing_file(tmp_path):
    path = tmp_path / "r.h5"
    with Recorder(path, ["a", "b"]) as rec:
        rec.append(np.ones((9, 2)))
    with Recorder(path, ["t"]) as rec:
        rec.append([[2.0]])
    data, meta = read_recording(path)
    assert meta["fields"] == ["t"] and data.size == 1


# -- report --------------------------------------------------------------------------

def synthetic_recording(path, *, hats: bool = True, rate_hz: float = 2000.0, duration_s: float = 3.0,
                        meta_results: bool = True):
    """A 1 Hz triangle yd, y = yd + noise, a hysteretic-ish u, estimates that converge."""
    n = int(rate_hz * duration_s)
    t = np.arange(n) / rate_hz
    k = np.arange(n, dtype=float)
    phase = (t % 1.0)
    yd = 2.0 + 48.0 * np.where(phase < 0.5, 2 * phase, 2 - 2 * phase)
    rng = np.random.default_rng(1)
    y = yd + rng.normal(scale=0.02, size=n) + 0.3 * np.exp(-t / 0.2)
    e = y - yd
    rising = np.gradient(yd) > 0
    u = (yd - 2.0) / 0.7 + np.where(rising, -3.0, 3.0) * np.sin(np.pi * (yd - 2.0) / 48.0)
    cols = {"t": t, "k": k, "yd_um": yd, "y_um": y, "e_um": e, "u_v": u, "ao_v": u / 10.0}
    if hats:
        for name, final in (("f0_hat", 1.5), ("f1_hat", -0.4), ("g0_hat", 0.8), ("g1_hat", 0.1)):
            cols[name] = final * (1 - np.exp(-t / 0.5)) + 0.01 * rng.normal(size=n)
        cols["sigma"] = 0.1 * np.sin(2 * np.pi * t)
    meta = {"controller": "adaptive-kp-inverse", "reference": "paper-triangle", "rate_hz": rate_hz,
            "settle_s": 1.0, "config": {"safety": {"u_min_v": -10.0, "u_max_v": 100.0}}}
    with Recorder(path, list(cols), meta=meta) as rec:
        block = np.column_stack(list(cols.values()))
        for i0 in range(0, n, 5000):
            rec.append(block[i0 : i0 + 5000])
        if meta_results:
            after = e[t >= 1.0]
            rec.update_meta(results={"rms_error_um": float(np.sqrt(np.mean(after**2))),
                                     "mean_abs_error_um": float(np.mean(np.abs(after))),
                                     "max_abs_error_um": float(np.max(np.abs(after)))})
    return path


def assert_png(path):
    assert path.is_file()
    head = path.read_bytes()[:8]
    assert head == PNG_MAGIC, f"{path} is not a PNG"
    assert path.stat().st_size > 10_000, f"{path} is suspiciously small"


def test_report_writes_all_figures(tmp_path):
    rec = synthetic_recording(tmp_path / "run.h5")
    out = tmp_path / "figs" / "new"
    paths = make_report(rec, out)
    assert [p.name for p in paths] == ["tracking.png", "control.png", "estimates.png", "hysteresis.png"]
    for p in paths:
        assert p.parent == out
        assert_png(p)
    assert not list(out.glob("*.tmp"))


def test_report_skips_estimates_without_hat_fields(tmp_path):
    rec = synthetic_recording(tmp_path / "run.h5", hats=False, meta_results=False)
    paths = make_report(rec, tmp_path / "figs", settle_s=0.5)
    assert [p.name for p in paths] == ["tracking.png", "control.png", "hysteresis.png"]
    assert not (tmp_path / "figs" / "estimates.png").exists()
    for p in paths:
        assert_png(p)


def test_report_decimates_long_recordings(tmp_path):
    rec = synthetic_recording(tmp_path / "long.h5", rate_hz=20000.0, duration_s=6.0)  # 120k rows
    paths = make_report(rec, tmp_path / "figs", max_points=2000)
    for p in paths:
        assert_png(p)


def test_minmax_decimation_keeps_extremes():
    y = np.sin(np.linspace(0, 20, 100_001))
    y[12_345] = 5.0
    y[70_000] = np.nan
    idx = _minmax_indices(y, 100)
    assert idx.size <= 2 * 1001
    assert np.all(np.diff(idx) > 0)
    assert 12_345 in idx and np.nanmin(y[idx]) == np.nanmin(y)
    np.testing.assert_array_equal(_minmax_indices(y[:50], 1), np.arange(50))


def test_report_errors(tmp_path):
    path = tmp_path / "r.h5"
    with Recorder(path, ["t", "y_um"]) as rec:
        rec.append([[0.0, 1.0]])
    with pytest.raises(RecordingError, match=r"missing \['yd_um', 'e_um', 'u_v'\]"):
        make_report(path, tmp_path / "figs")
    empty = tmp_path / "empty.h5"
    Recorder(empty, ["t", "yd_um", "y_um", "e_um", "u_v"]).close()
    with pytest.raises(RecordingError, match="no rows"):
        make_report(empty, tmp_path / "figs")
    with pytest.raises(RecordingError, match="no such recording"):
        make_report(tmp_path / "missing.h5", tmp_path / "figs")
