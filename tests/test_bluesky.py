"""`stagehil.facility.bluesky`: the ophyd-async device against a real daemon on the simulated stage, in
Bluesky's RunEngine; the rows a fly collects against the daemon's own recording of the run."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ophyd_async")
pytest.importorskip("bluesky")

import bluesky.plan_stubs as bps  # noqa: E402
import bluesky.plans as bp  # noqa: E402
import bluesky.preprocessors as bpp  # noqa: E402
from bluesky import RunEngine  # noqa: E402
from bluesky.run_engine import call_in_bluesky_event_loop  # noqa: E402
from ophyd_async.core import NotConnectedError, StoppedError, init_devices  # noqa: E402

from stagehil.facility.bluesky import (  # noqa: E402
    StageFaultError,
    StageLimitError,
    StagehilStage,
    StageState,
    TelemetryGapError,
    Trajectory,
    _check_rows,
)
from stagehil.errors import ParameterError  # noqa: E402
from stagehil.facility.moves import STATES  # noqa: E402
from stagehil.wire.telemetry import Rows  # noqa: E402
from stagehil.workflows.record import read_recording  # noqa: E402

from harness import ROOT, daemon_settings, reset_daemon, stop_daemon, wait_state  # noqa: E402

TOLERANCE_UM = 0.1
FLY_S = 0.5  # half a period of paper-triangle: 2 um up to 50 um (the RunEngine checks each row of a page)
TIMEOUT_S = 60.0  # bounds a hang; nothing here is timed


# -- without a daemon -------------------------------------------------------------------------

def test_the_core_imports_without_ophyd_async_and_the_extra_is_named_when_missing():
    code = ("import sys; sys.modules['ophyd_async'] = None\n"
            "import stagehil.wire.client, stagehil.facility.ioc, stagehil.facility.moves, stagehil.workflows.record, stagehil.cli\n"
            "assert 'stagehil.facility.bluesky' not in sys.modules\n"
            "try:\n    import stagehil.facility.bluesky\nexcept ImportError as exc:\n    print(exc)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "pip install 'stagehil[bluesky]'" in proc.stdout


def test_a_gap_in_k_is_named_never_skipped():
    _check_rows(np.arange(10, 20), 10, 19)
    with pytest.raises(TelemetryGapError) as info:
        _check_rows(np.r_[10:13, 15:18, 19], 10, 20)
    assert info.value.missing == [(13, 2), (18, 1), (20, 1)]
    assert "4 rows" in str(info.value) and "13..14" in str(info.value)
    with pytest.raises(TelemetryGapError):
        _check_rows(np.r_[10:15, 14:20], 10, 19)  # a row twice is not the run's rows either


def test_a_trajectory_is_a_builtin_or_setpoints_with_dt():
    assert Trajectory("paper-triangle").name == "paper-triangle"
    assert Trajectory(setpoints_um=[1.0, 2.0], dt_s=1e-4).setpoints_um.dtype == np.float64
    for bad in (dict(), dict(builtin="sine", setpoints_um=[1.0], dt_s=1e-4), dict(setpoints_um=[1.0]),
                dict(builtin="sine", duration_s=0.0), dict(builtin="sine", dt_s=1e-4)):
        with pytest.raises(ParameterError):
            Trajectory(**bad)
    assert tuple(s.value for s in StageState) == STATES  # the IOC's {P}State has the same five


def test_in_mock_mode_a_set_arrives_at_once_and_a_fly_is_refused():
    RunEngine({})

    async def go():
        stage = StagehilStage(name="mock_stage", limits_um=(0.0, 50.0))
        await stage.connect(mock=True)
        await stage.set(12.5)
        assert await stage.locate() == {"setpoint": 12.5, "readback": 12.5}
        with pytest.raises(StageLimitError):
            await stage.set(60.0)
        assert (await stage.read())["mock_stage"]["value"] == 12.5
        await stage.stage()
        with pytest.raises(NotConnectedError):
            await stage.prepare(Trajectory("paper-triangle"))
        await stage.unstage()

    call_in_bluesky_event_loop(go())


# -- on a daemon -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def module_rig(kp_config, spawn_daemon, tmp_path_factory):
    """A daemon (recording its runs into ``runs/``), a RunEngine, and the device on it."""
    directory = tmp_path_factory.mktemp("bluesky")
    daemon = spawn_daemon(kp_config[1], directory,
                          daemon_settings(seed=62, **{"recorder.dir": str(directory / "runs"), "recorder.tail_s": 0.2}))
    try:
        RE = RunEngine({})
        with init_devices():
            stage = StagehilStage(daemon["cmd"], daemon["pub"], tolerance_um=TOLERANCE_UM)
        yield {"daemon": daemon, "client": daemon["client"], "RE": RE, "stage": stage}
        call_in_bluesky_event_loop(stage.close())
    finally:
        stop_daemon(daemon)


@pytest.fixture
def rig(module_rig):
    """The module's rig, its daemon put back as it started before each test (idle, no fault)."""
    reset_daemon(module_rig["daemon"])
    return module_rig


def closed_recording(path: Path) -> tuple[np.ndarray, dict]:
    """The daemon's file of a run, once its recorder has closed it (its meta then says how it ended)."""
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        if path.exists():
            data, meta = read_recording(path)
            if "ended_by" in meta:
                return data, meta
        time.sleep(0.1)
    raise AssertionError(f"the recorder did not close {path}")


def newest_rows(client, n: int) -> Rows:
    """The next ``n`` rows the daemon publishes (contiguous), by name."""
    chunks = []
    for batch, gap in client.batches(seconds=TIMEOUT_S):
        if batch is None:
            continue
        assert gap == 0 or not chunks
        chunks.append(batch.select(batch.fields))  # a copy: the frame is not ours
        if sum(len(c) for c in chunks) >= n:
            break
    return Rows.concat(chunks).where(slice(0, n))


def test_a_plan_flies_paper_triangle_and_collects_every_row_of_the_run(rig):
    RE, stage, client = rig["RE"], rig["stage"], rig["client"]
    docs = []

    @bpp.stage_decorator([stage])
    def fly_triangle():
        yield from bps.prepare(stage, Trajectory("paper-triangle", duration_s=FLY_S, hold_at_end=False), wait=True)
        yield from bp.fly([stage], collect_flush_period=0.25)  # pages while it flies, and the rest at the end

    RE(fly_triangle(), lambda name, doc: docs.append((name, doc)))

    names = [name for name, _ in docs]
    assert names[0] == "start" and names[-1] == "stop" and "event" not in names
    assert names.count("descriptor") == 1 and names.count("event_page") >= 1
    assert docs[-1][1]["exit_status"] == "success"
    descriptor = next(doc for name, doc in docs if name == "descriptor")
    assert descriptor["name"] == "stage_telemetry"
    keys = descriptor["data_keys"]
    fields = client.status().telemetry.fields
    assert list(keys) == [f"stage-{f}" for f in fields]  # every field of the rows, in their order
    assert keys["stage-y_um"]["units"] == "um" and keys["stage-u_v"]["units"] == "V" and keys["stage-t"]["units"] == "s"
    assert keys["stage-k"]["dtype"] == "integer" and "units" not in keys["stage-k"]
    run_file = descriptor["configuration"]["stage"]["data"]["stage-run_file"]
    assert run_file, "the daemon records its runs: the device names the file"

    pages = [doc for name, doc in docs if name == "event_page"]
    collected = {key: np.concatenate([page["data"][key] for page in pages]) for key in keys}
    stamps = np.concatenate([page["timestamps"]["stage-y_um"] for page in pages])
    k = collected["stage-k"]
    dt = client.status().loop.dt
    samples = int(round(FLY_S / dt))
    assert len(k) == samples and np.all(np.diff(k) == 1)  # the whole trajectory, each cycle once
    np.testing.assert_allclose(np.diff(stamps), dt, atol=1e-6)  # stamped on the loop's clock
    assert abs(collected["stage-yd_um"][-1] - 50.0) < 0.5 and np.all(collected["stage-fault_code"] == 0)
    assert wait_state(client, "idle")  # hold_at_end=False: the run ended with the trajectory
    # the fly's rows came through the device's one telemetry tap: no subscriber of its own
    assert [t.name for t in threading.enumerate() if t.name.endswith("-telemetry")] == ["stagehil-bluesky-stage-telemetry"]

    # The daemon's own recording of that run holds exactly these rows, by k.
    data, meta = closed_recording(Path(run_file))
    assert meta["reference"]["name"] == "paper-triangle" and meta["gaps"] == []
    recorded = data[(data["k"] >= k[0]) & (data["k"] <= k[-1])]
    np.testing.assert_array_equal(recorded["k"], k)
    for f in fields:
        np.testing.assert_array_equal(recorded[f], collected[f"stage-{f}"], err_msg=f)


def test_mv_settles_within_tolerance_and_the_daemon_telemetry_agrees(rig):
    RE, stage, client = rig["RE"], rig["stage"], rig["client"]
    RE(bps.mv(stage, 20.0))
    rows = newest_rows(client, 500)
    y, yd = rows["y_um"], rows["yd_um"]
    assert np.all(yd == 20.0)  # the daemon holds the target (still running)
    assert np.all(np.abs(y - 20.0) <= TOLERANCE_UM)
    assert client.status().state == "running"
    location = call_in_bluesky_event_loop(stage.locate())
    assert location["setpoint"] == 20.0 and abs(location["readback"] - 20.0) <= TOLERANCE_UM

    # On from the hold, in a standard step plan that reads the device at each point.
    docs = []
    RE(bp.list_scan([], stage, [10.0, 30.0]), lambda name, doc: docs.append((name, doc)))
    events = [doc for name, doc in docs if name == "event"]
    assert [e["data"]["stage-setpoint_um"] for e in events] == [10.0, 30.0]
    for event, target in zip(events, (10.0, 30.0)):
        assert abs(event["data"]["stage"] - target) <= TOLERANCE_UM
        assert event["data"]["stage-state"] == "running"


def test_setpoints_fly_as_loaded_and_ones_outside_the_limits_are_refused_at_prepare(rig):
    RE, stage, client = rig["RE"], rig["stage"], rig["client"]
    dt = client.status().loop.dt
    n = 500  # 50 ms: one period of a 20 Hz sine
    setpoints = 10.0 + 5.0 * np.sin(2 * np.pi * 20.0 * dt * np.arange(n))
    high = call_in_bluesky_event_loop(stage.high_limit_um.get_value())
    before = client.status()
    with pytest.raises(Exception) as info:
        RE(bpp.stage_wrapper(bps.prepare(stage, Trajectory(setpoints_um=np.r_[setpoints, high + 0.5], dt_s=dt),
                                         wait=True), [stage]))
    assert "setpoint 500" in str(_cause(info.value, StageLimitError))
    assert same_reference(client.status(), before)  # nothing was sent

    docs = []

    @bpp.stage_decorator([stage])
    def fly_setpoints():
        yield from bps.prepare(stage, Trajectory(setpoints_um=setpoints, dt_s=dt), wait=True)
        yield from bp.fly([stage])

    RE(fly_setpoints(), lambda name, doc: docs.append((name, doc)))
    pages = [doc for name, doc in docs if name == "event_page"]
    yd = np.concatenate([page["data"]["stage-yd_um"] for page in pages])
    assert len(yd) == n
    # The daemon blends the start in from where the stage was (over half of so short a
    # trajectory); from there on the loop followed the setpoints as sent.
    np.testing.assert_array_equal(yd[n // 2:], setpoints[n // 2:])
    status = client.status()
    assert status.state == "running" and status.reference.remaining == 0  # held at the end


def test_a_builtin_the_daemon_does_not_have_is_refused_at_prepare(rig):
    RE, stage, client = rig["RE"], rig["stage"], rig["client"]
    before = client.status()
    with pytest.raises(Exception) as info:
        RE(bpp.stage_wrapper(bps.prepare(stage, Trajectory("no-such-wave:freq=2"), wait=True), [stage]))
    error = _cause(info.value, ParameterError)
    assert error and "'no-such-wave'" in str(error) and all(name in str(error) for name in before.builtins)
    assert same_reference(client.status(), before)  # nothing was sent


def test_stop_ends_a_move_where_its_loaded_part_ends_and_the_stage_holds_there(rig):
    stage, client = rig["stage"], rig["client"]
    start_um = call_in_bluesky_event_loop(stage.y_um.get_value())
    target_um = start_um + 20.0

    async def move_and_stop():
        await stage.velocity_um_s.set(20.0)  # a 2 s ramp (loop time)
        try:
            status = stage.set(target_um)
            deadline = time.monotonic() + TIMEOUT_S
            while await stage.y_um.get_value() < start_um + 1.0:  # under way
                assert time.monotonic() < deadline and not status.done, status
                await asyncio.sleep(0.01)
            await stage.stop()  # what the RunEngine does on a pause
            with pytest.raises(StoppedError):
                await status
        finally:
            await stage.velocity_um_s.set(100.0)

    call_in_bluesky_event_loop(move_and_stop())
    deadline = time.monotonic() + TIMEOUT_S
    while client.status().reference.remaining > 0:  # what was loaded plays out
        assert time.monotonic() < deadline
        time.sleep(0.02)
    # The status can run ahead of the telemetry: the first rows received may still be from
    # batches published before the loaded part ended, so only the last 500 of 2000 count.
    yd = newest_rows(client, 2000).last(500)["yd_um"]
    assert np.all(yd == yd[0]) and start_um + 1.0 < yd[0] < target_um - 5.0  # held, short of the target
    assert client.status().state == "running"  # not the daemon's stop: no fall to the rest position


def test_a_move_outside_the_limits_or_in_fault_raises_and_changes_nothing(rig):
    RE, stage, client = rig["RE"], rig["stage"], rig["client"]
    before = client.status()
    limits = before.limits
    high = call_in_bluesky_event_loop(stage.high_limit_um.get_value())
    assert high == limits.y_max_um - 1.0  # the daemon's [safety] range, 1 um inside
    with pytest.raises(Exception) as info:
        RE(bps.mv(stage, high + 0.5))
    assert _cause(info.value, StageLimitError), info.value
    after = client.status()
    assert after.state == before.state and same_reference(after, before)

    client.estop()
    try:
        faulted = wait_state(client, "fault")
        with pytest.raises(Exception) as info:
            RE(bps.mv(stage, 15.0))
        error = _cause(info.value, StageFaultError)
        assert error and error.fault_cause == "estop" and "reset" in str(error)
        with pytest.raises(Exception) as info:
            RE(bpp.stage_wrapper(bps.prepare(stage, Trajectory("paper-triangle"), wait=True), [stage]))
        assert _cause(info.value, StageFaultError)
        still = client.status()
        assert still.state == "fault" and same_reference(still, faulted)
    finally:
        client.reset_fault()
    wait_state(client, "idle")
    RE(bps.mv(stage, 5.0))  # cleared, the stage moves again
    # The readback once the move has settled, as a plan reads it right after (not a poll later);
    # and where the daemon has the stage.
    assert abs(call_in_bluesky_event_loop(stage.y_um.get_value()) - 5.0) <= TOLERANCE_UM
    rows = newest_rows(client, 200)
    assert np.all(np.abs(rows["y_um"] - 5.0) <= TOLERANCE_UM)


def same_reference(a, b) -> bool:
    """The same trajectory loaded (``remaining`` aside: a move's hold may still be playing)."""
    return all(getattr(a.reference, key, None) == getattr(b.reference, key, None) for key in ("name", "samples"))


def _cause(exc: BaseException, kind: type) -> BaseException | None:
    """``exc`` or the first of its causes and contexts that is a ``kind`` (the RunEngine wraps
    a failed status's error)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, kind):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None
