"""`stagehil ioc` against a real daemon on the simulated stage, through Channel Access clients
that stagehil does not contain (caproto's sync client; ophyd's EpicsMotor with Bluesky)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from stagehil.wire.client import Client
from stagehil.wire.telemetry import Rows
from stagehil.facility.ioc import client_endpoint, resample
from stagehil.facility.moves import ramp, settle_index

from harness import ROOT, daemon_settings, reset_daemon, set_args, silent_endpoint, stop_daemon, wait_log_event

PREFIX = "TESTHIL:"
TOLERANCE_UM = 0.1
TIMEOUT_S = 60.0  # bounds a hang; nothing here is timed


# -- the pure helpers (no caproto, no daemon) -------------------------------------------------

def test_ramp_starts_after_y0_ends_exactly_on_y1_and_never_overshoots():
    path = ramp(2.0, 30.0, velocity_um_s=100.0, dt=1e-4)
    assert path[-1] == 30.0 and len(path) == 5600  # T = 2 * 28 / 100 s
    assert np.all(np.diff(path) >= 0) and path[0] > 2.0 and path.max() == 30.0
    np.testing.assert_allclose(np.max(np.diff(path)) / 1e-4, 100.0, rtol=1e-3)  # the peak velocity is VELO


def test_settle_index_needs_the_run_in_a_row():
    k = np.arange(10.0)
    y = np.array([0, 1, 1, 0, 1, 1, 1, 1, 0, 0], float)
    assert settle_index(k, y, target=1.0, tolerance=0.1, settle_n=3) == 6
    assert settle_index(k, y, target=1.0, tolerance=0.1, settle_n=5) is None
    k_gap = np.array([0, 1, 2, 3, 4, 9, 10, 11, 12, 13], float)
    assert settle_index(k_gap, np.ones(10), target=1.0, tolerance=0.1, settle_n=6) is None


def test_resample_keeps_the_span_and_the_last_setpoint():
    out = resample(np.array([0.0, 1.0, 2.0]), dt_s=1e-3, to_dt_s=1e-4)
    np.testing.assert_allclose(out, np.linspace(0.0, 2.0, 21), atol=1e-12)
    np.testing.assert_allclose(resample(np.arange(11.0), dt_s=1e-4, to_dt_s=3e-4), [0.0, 3.0, 6.0, 9.0, 10.0])
    assert resample(np.array([5.0]), dt_s=1e-3, to_dt_s=1e-4).tolist() == [5.0]
    for bad in (np.array([]), np.array([1.0, np.nan])):
        with pytest.raises(ValueError):
            resample(bad, dt_s=1e-3, to_dt_s=1e-4)


def test_client_endpoint_reaches_a_wildcard_bind_on_loopback():
    assert client_endpoint("tcp://*:5556") == "tcp://127.0.0.1:5556"
    assert client_endpoint("tcp://0.0.0.0:5555") == "tcp://127.0.0.1:5555"
    assert client_endpoint("tcp://10.0.0.2:5556") == "tcp://10.0.0.2:5556"


# -- the IOC on a daemon ----------------------------------------------------------------------

# Channel Access on loopback only. The IOC takes a UDP port no one else holds
# (EPICS_CA_SERVER_PORT=0, stagehil's extension) and says which in its ioc.ready line: no other
# IOC on this machine (one the user runs on 5064, another test session's) shares its searches.
IOC_ENV = dict(EPICS_CA_SERVER_PORT="0", EPICS_CA_ADDR_LIST="127.0.0.1", EPICS_CA_AUTO_ADDR_LIST="NO",
               EPICS_CAS_INTF_ADDR_LIST="127.0.0.1", EPICS_CAS_BEACON_ADDR_LIST="127.0.0.1",
               EPICS_CAS_AUTO_BEACON_ADDR_LIST="NO")
CLIENT_ENV_KEYS = ("EPICS_CA_SERVER_PORT", "EPICS_CA_ADDR_LIST", "EPICS_CA_AUTO_ADDR_LIST")


def use_ioc(ca_port: int) -> None:
    """Make this test process a CA client of the IOC on ``ca_port`` (the sync client and ophyd's
    read these when they make their sockets)."""
    os.environ.update(EPICS_CA_SERVER_PORT=str(ca_port), EPICS_CA_ADDR_LIST="127.0.0.1", EPICS_CA_AUTO_ADDR_LIST="NO")


def start_ioc(args: list[str], directory, *, ready_states=("idle",)) -> tuple[subprocess.Popen, int]:
    """`stagehil ioc ARGS` in a subprocess (its log a new file in ``directory``); returns it and
    its CA port once its State reads one of ``ready_states``, this process its CA client."""
    from caproto.sync.client import read

    log = directory / f"ioc-{time.monotonic_ns()}.log"
    with log.open("w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "stagehil.cli", "ioc", *args, "--prefix", PREFIX,
                                 "--tolerance", str(TOLERANCE_UM)],
                                cwd=ROOT, env=dict(os.environ, **IOC_ENV), stdout=subprocess.DEVNULL, stderr=err)
    ca_port = wait_log_event(proc, log, "ioc.ready", timeout_s=TIMEOUT_S)["ca_port"]
    use_ioc(ca_port)
    deadline = time.monotonic() + TIMEOUT_S
    while True:
        try:
            got = read(PREFIX + "State", timeout=1.0, repeater=False, data_type=_string_type())
            if got.data[0].decode() in ready_states:
                return proc, ca_port
        except Exception:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"the IOC did not come up in {ready_states}: {log.read_text()[-3000:]}")
        time.sleep(0.3)


def end_ioc(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def _string_type():
    from caproto import ChannelType

    return ChannelType.STRING


@pytest.fixture(scope="module")
def module_ioc(kp_config, spawn_daemon, tmp_path_factory):
    pytest.importorskip("caproto")
    directory = tmp_path_factory.mktemp("ioc")
    daemon = spawn_daemon(kp_config[1], directory, daemon_settings(seed=61))
    saved = {key: os.environ.get(key) for key in CLIENT_ENV_KEYS}
    # The IOC connects where the daemon bound (its config with the endpoints as bound).
    args = ["--config", str(kp_config[1]), *set_args({"command.bind": daemon["cmd"], "telemetry.pub": daemon["pub"]})]
    state = {"daemon": daemon, "args": args, "directory": directory}
    try:
        state["proc"], state["ca_port"] = start_ioc(args, directory)
        yield state
    finally:
        if "proc" in state:
            end_ioc(state["proc"])
        stop_daemon(daemon)
        for log in sorted(directory.glob("ioc-*.log")):
            print(f"--- the IOC's log {log.name}:\n{log.read_text()[-3000:]}")
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.fixture
def ioc(module_ioc):
    """The module's IOC and daemon, the daemon put back as it started (idle, no fault, its first
    controller) and the IOC showing it, before each test; an IOC a test killed is started again."""
    reset_daemon(module_ioc["daemon"])
    if module_ioc["proc"].poll() is not None:
        module_ioc["proc"], module_ioc["ca_port"] = start_ioc(module_ioc["args"], module_ioc["directory"])
    use_ioc(module_ioc["ca_port"])
    wait_for(lambda: state() == "idle" and value("pos.DMOV") == 1, "the IOC to show the daemon idle")
    return module_ioc


SEARCH_TRIES = 3  # a CA search is one UDP round trip: a lost datagram is a timeout, so it is asked again


def _found(call):
    """``call()``, again when only the channel's search timed out (nothing was read or written
    then, so asking again changes nothing); any other error as it came. caproto's sync client
    searches afresh on every call: one lost UDP answer failed a run (CI, 2026-12-25)."""
    from caproto import CaprotoTimeoutError

    for attempt in range(SEARCH_TRIES):
        try:
            return call()
        except CaprotoTimeoutError as exc:
            if "from the search for" not in str(exc) or attempt == SEARCH_TRIES - 1:
                raise


def get(name, **kwargs):
    from caproto.sync.client import read

    # spawn no CA repeater that outlives the test
    return _found(lambda: read(PREFIX + name, timeout=5.0, repeater=False, **kwargs))


def value(name):
    data = get(name).data
    return data[0] if len(data) == 1 else data


def put(name, v, **kwargs):
    from caproto.sync.client import write

    return _found(lambda: write(PREFIX + name, v, notify=True, timeout=5.0, repeater=False, **kwargs))


def state():
    from caproto import ChannelType

    return get("State", data_type=ChannelType.STRING).data[0].decode()


def text(name) -> str:
    """A long string (a CHAR waveform), as `caget -S` shows it."""
    return bytes(get(name).data).rstrip(b"\0").decode()


def alarm(name) -> tuple[int, int]:
    """(status, severity) of a PV."""
    md = get(name, data_type="time").metadata
    return int(md.status), int(md.severity)


def wait_for(predicate, what: str, timeout_s: float = TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def held_rows(client, n: int = 3000) -> Rows:
    """The next ``n`` rows the daemon publishes (0.3 s of loop time at 10 kHz), however long a
    loaded machine takes to run them."""
    k_now = client.status().loop.cycles
    rows, _ = client.telemetry(seconds=TIMEOUT_S, until_k=k_now + n)
    return rows.where(rows["k"] >= k_now)


def readback_updates(n: int) -> None:
    """Wait until the IOC's readback loop has written ``pos.RBV`` ``n`` more times (by its time stamps)."""
    from caproto import ChannelType

    def stamp():
        return get("pos.RBV", data_type=ChannelType.TIME_DOUBLE).metadata.timestamp

    seen = {stamp()}
    wait_for(lambda: seen.add(stamp()) or len(seen) > n, f"{n} updates of pos.RBV")


def test_every_pv_reads(ioc):
    names = ["pos", "pos.VAL", "pos.RBV", "pos.DMOV", "pos.MOVN", "pos.STOP", "pos.EGU", "pos.HLM", "pos.LLM",
             "pos.PREC", "pos.VELO", "pos.RDBD", "pos.TDIR", "pos.HLS", "pos.LLS", "pos:SettleTime", "State", "Fault",
             "Fault:Cause", "ResetFault", "Estop", "Controller", "Error:RMS_nm", "Loop:JitterP99_us", "Loop:Overruns",
             "Loop:JitterMax_us", "Loop:ComputeP99_us", "Loop:Rate_Hz",
             "Tel:T_s", "Tel:Y_um", "Tel:Yd_um", "Tel:E_nm", "Tel:U_V", "Controller:Params", "Ref:Setpoints_um",
             "Ref:Dt_s", "Ref:Builtin", "Ref:Duration_s", "Ref:Name", "Ref:Samples", "Ref:Remaining", "Ref:Start",
             "Ref:Stop", "LastRun:Reference", "LastRun:Controller", "LastRun:EndedBy", "LastRun:RMS_nm",
             "LastRun:MaxAbs_nm", "LastRun:Samples", "LastRun:Json"]
    for name in names:
        get(name)
    assert value("pos.EGU") in (b"um", "um")
    assert value("pos.HLM") == 104.0 and value("pos.LLM") == -4.0  # [safety] -5..105 um, 1 um inside
    assert value("Controller") == b"inverse-feedforward+pid"  # the default
    wait_for(lambda: len(get("Tel:Y_um").data) > 100, "the telemetry waveforms")
    assert len(get("Tel:Y_um").data) <= 1000
    assert value("Loop:Overruns") >= 0
    wait_for(lambda: value("Loop:Rate_Hz") == ioc["daemon"]["client"].status().loop.rate_hz, "Loop:Rate_Hz")


def test_controller_params_read_as_json_and_are_set_while_idle(ioc):
    from caproto import ErrorResponseReceived

    client = ioc["daemon"]["client"]
    params = json.loads(text("Controller:Params"))
    assert params == client.status().controller.params
    key = next(k for k, v in params.items() if isinstance(v, float) and v > 0)
    put("Controller:Params", json.dumps({key: params[key] * 0.9}).encode())
    assert client.status().controller.params[key] == pytest.approx(params[key] * 0.9)
    wait_for(lambda: json.loads(text("Controller:Params"))[key] == pytest.approx(params[key] * 0.9),
             "Controller:Params to show the new value")
    assert alarm("Controller:Params")[1] == 0
    for bad in ("not json", "[1, 2]", json.dumps({"no_such_key": 1.0})):
        with pytest.raises(ErrorResponseReceived):
            put("Controller:Params", bad.encode())
        assert alarm("Controller:Params")[1] != 0
        assert client.status().controller.params[key] == pytest.approx(params[key] * 0.9)
    put("Controller:Params", json.dumps({key: params[key]}).encode())  # back as it was; the alarm goes
    assert alarm("Controller:Params")[1] == 0


def test_a_reference_waveform_at_its_own_dt_loads_plays_and_reports_its_run(ioc):
    client = ioc["daemon"]["client"]
    loop_dt = client.status().loop.dt
    # 0.3 s of a 5 -> 15 um ramp, 1 ms apart: the IOC resamples it to the loop's period
    put("Ref:Dt_s", 1e-3)
    waveform = np.linspace(5.0, 15.0, 301)
    put("Ref:Setpoints_um", waveform)
    ref = client.status().reference
    assert ref.name == "binary" and ref.samples == round(0.3 / loop_dt) + 1
    wait_for(lambda: value("Ref:Samples") == ref.samples, "Ref:Samples")
    put("Ref:Start", 1)
    wait_for(lambda: state() == "running", "State running")
    assert value("pos.DMOV") == 0 and value("pos.MOVN") == 1  # a trajectory plays: the positioner moves
    wait_for(lambda: value("Ref:Remaining") == 0, "the end of the trajectory (held)")
    wait_for(lambda: value("pos.DMOV") == 1, "DMOV=1 once held")
    put("Ref:Stop", 1)
    wait_for(lambda: state() == "idle", "State idle after Ref:Stop")
    last = client.status().last_run
    assert last.ended_by == "stop" and last.reference == "binary"
    wait_for(lambda: value("LastRun:Samples") == last.tracked_samples, "LastRun:Samples")
    assert value("LastRun:EndedBy") == b"stop"
    assert value("LastRun:RMS_nm") == pytest.approx(last.rms_error_um * 1000.0)
    assert value("LastRun:MaxAbs_nm") == pytest.approx(last.max_abs_error_um * 1000.0)
    assert json.loads(text("LastRun:Json"))["k_start"] == last.k_start
    # a built-in by name, its duration from Ref:Duration_s
    put("Ref:Duration_s", 0.5)
    put("Ref:Builtin", "paper-triangle")
    ref = client.status().reference
    assert ref.name == "paper-triangle" and ref.duration_s == pytest.approx(0.5)


def test_a_move_settles_within_tolerance_and_the_daemon_agrees(ioc):
    put("pos", 30.0)
    # DMOV drops at the put (ophyd watches that edge), and comes back once settled
    assert value("pos.DMOV") == 0
    wait_for(lambda: value("pos.DMOV") == 1, "DMOV=1 after the move to 30 um")
    assert state() == "running"  # holding the target
    rbv = value("pos.RBV")
    assert abs(rbv - 30.0) <= TOLERANCE_UM
    from caproto import ChannelType

    assert get("pos.RBV", data_type=ChannelType.TIME_DOUBLE).metadata.severity == 0
    rows = held_rows(ioc["daemon"]["client"])
    y = rows["y_um"]
    assert abs(np.mean(y) - 30.0) <= TOLERANCE_UM and np.all(rows["yd_um"] == 30.0)
    assert abs(np.mean(y) - rbv) <= TOLERANCE_UM


def test_a_put_outside_the_limits_or_of_the_wrong_type_is_refused_with_an_alarm_and_changes_nothing(ioc):
    from caproto import AlarmStatus, ErrorResponseReceived

    client = ioc["daemon"]["client"]
    put("pos", 30.0)  # held there: the daemon running this IOC's move
    wait_for(lambda: value("pos.DMOV") == 1, "DMOV=1 after the move to 30 um")
    before = value("pos")
    reference = client.status().reference
    with pytest.raises(ErrorResponseReceived):
        put("pos", 104.5)
    assert value("pos") == before and value("pos.DMOV") == 1
    assert alarm("pos") == (AlarmStatus.SOFT, 1)
    readback_updates(3)  # the readback loop (20 Hz) goes on, and keeps a refusal's alarm until the next accepted put
    assert alarm("pos") == (AlarmStatus.SOFT, 1)
    with pytest.raises(ErrorResponseReceived):
        put("pos", "thirty", data_type=_string_type())  # not a number
    assert value("pos") == before and alarm("pos") == (AlarmStatus.WRITE, 1)
    # the soft limits narrow, and widen back, but never past [safety] less the margin
    put("pos.HLM", 50.0)
    with pytest.raises(ErrorResponseReceived):
        put("pos", 60.0)
    assert value("pos") == before
    with pytest.raises(ErrorResponseReceived):
        put("pos.HLM", 104.5)
    assert value("pos.HLM") == 50.0
    put("pos.HLM", 104.0)
    for name in ("pos.VELO", "pos.RDBD", "pos:SettleTime"):
        kept = value(name)
        with pytest.raises(ErrorResponseReceived):
            put(name, 0.0)
        assert value(name) == kept
    dt_before = value("Ref:Dt_s")
    with pytest.raises(ErrorResponseReceived):
        put("Ref:Dt_s", -1.0)
    assert alarm("Ref:Dt_s")[1] != 0 and value("Ref:Dt_s") == dt_before
    with pytest.raises(ErrorResponseReceived):
        put("Ref:Setpoints_um", np.full(10, 20.0))  # running: only this IOC's moves append
    assert alarm("Ref:Setpoints_um")[1] != 0
    assert client.status().reference.samples == reference.samples
    assert client.status().state == "running"


def test_estop_faults_refuses_a_move_and_reset_clears_it(ioc):
    from caproto import ChannelType, ErrorResponseReceived

    put("Estop", 1)
    wait_for(lambda: state() == "fault", "State fault")
    assert "estop" in value("Fault:Cause").decode()
    with pytest.raises(ErrorResponseReceived):
        put("pos", 20.0)
    assert get("pos", data_type=ChannelType.TIME_DOUBLE).metadata.severity != 0
    params = ioc["daemon"]["client"].status().controller.params
    key = next(iter(params))
    with pytest.raises(ErrorResponseReceived):
        put("Controller:Params", json.dumps({key: params[key]}).encode())
    assert alarm("Controller:Params")[1] != 0
    with pytest.raises(ErrorResponseReceived):
        put("Ref:Start", 1)
    assert ioc["daemon"]["client"].status().state == "fault"
    put("ResetFault", 1)
    wait_for(lambda: state() == "idle", "State idle after ResetFault")
    put("pos", 10.0)
    wait_for(lambda: value("pos.DMOV") == 1, "DMOV=1 after the move to 10 um")
    assert abs(value("pos.RBV") - 10.0) <= TOLERANCE_UM


def test_killing_the_ioc_mid_move_leaves_the_stage_holding_and_a_new_ioc_shows_the_truth(ioc):
    client = ioc["daemon"]["client"]
    put("pos.VELO", 20.0)  # 10 -> 40 um takes 3 s
    put("pos", 40.0)
    wait_for(lambda: value("pos.RBV") > 15.0, "the move under way")
    ioc["proc"].kill()
    ioc["proc"].wait(10)
    wait_for(lambda: client.status().reference.remaining == 0, "the loaded chunks played out")
    assert client.status().state == "running"  # the run goes on: the daemon holds the last setpoint
    rows = held_rows(client)  # from the cycle that status shows on (it runs ahead of the telemetry)
    yd, y = rows["yd_um"], rows["y_um"]
    held = yd[-1]
    assert 15.0 < held < 40.0 and np.all(yd == held)  # stopped where the feed stopped, not at 0 V
    assert abs(np.mean(y) - held) <= TOLERANCE_UM

    ioc["proc"], ioc["ca_port"] = start_ioc(ioc["args"], ioc["directory"], ready_states=("running",))
    wait_for(lambda: value("pos") == held, "VAL to show the held setpoint")
    assert value("pos.DMOV") == 1 and value("pos.MOVN") == 0
    assert abs(value("pos.RBV") - held) <= TOLERANCE_UM and alarm("pos")[1] == 0
    put("pos", 20.0)  # and it moves on from there
    wait_for(lambda: value("pos.DMOV") == 1, "DMOV=1 after the move to 20 um")
    assert abs(value("pos.RBV") - 20.0) <= TOLERANCE_UM

    # a daemon in fault while no IOC watched: the new one shows it
    ioc["proc"].kill()
    ioc["proc"].wait(10)
    client.estop()
    ioc["proc"], ioc["ca_port"] = start_ioc(ioc["args"], ioc["directory"], ready_states=("fault",))
    assert alarm("State")[1] != 0 and "estop" in value("Fault:Cause").decode()
    put("ResetFault", 1)
    wait_for(lambda: state() == "idle", "State idle after ResetFault")


def test_an_ioc_without_a_daemon_says_disconnected_with_a_comm_alarm(ioc, kp_config, tmp_path):
    from caproto import AlarmStatus

    proc = None
    with silent_endpoint() as command, silent_endpoint() as telemetry:  # no daemon answers there
        try:
            args = ["--config", str(kp_config[1]), *set_args({"command.bind": command, "telemetry.pub": telemetry})]
            proc, _ = start_ioc(args, tmp_path, ready_states=("disconnected",))
            wait_for(lambda: alarm("State") == (AlarmStatus.COMM, 3) and alarm("pos")[0] == AlarmStatus.COMM,
                     "COMM alarms on State and pos")
        finally:
            use_ioc(ioc["ca_port"])  # back to the module's IOC
            if proc is not None:
                end_ioc(proc)


def test_a_bluesky_scan_with_ophyd_epicsmotor_settles_at_every_point(ioc):
    pytest.importorskip("ophyd")
    pytest.importorskip("bluesky")
    import ophyd

    ophyd.set_cl("caproto")  # no libca: ophyd on caproto's client
    from bluesky import RunEngine
    from bluesky.plans import scan
    from ophyd import EpicsMotor, EpicsSignalRO

    motor = EpicsMotor(PREFIX + "pos", name="stage")
    det = EpicsSignalRO(PREFIX + "Error:RMS_nm", name="error_rms_nm")
    motor.wait_for_connection(timeout=20.0)
    det.wait_for_connection(timeout=20.0)
    # The daemon's own telemetry over the whole scan, to check the documents against
    rows_seen, done, receiving = [], threading.Event(), threading.Event()
    newest_k = [-1.0]

    def subscribe():
        with Client(ioc["daemon"]["cmd"], ioc["daemon"]["pub"], timeout_s=5.0) as sub:
            for batch, _gap in sub.batches(idle_s=0.2):
                if done.is_set():
                    return
                if batch is not None:
                    rows_seen.append(batch.select(batch.fields))  # a copy: the frame is not ours
                    newest_k[0] = batch.header.k0 + batch.header.n - 1
                    receiving.set()

    thread = threading.Thread(target=subscribe, daemon=True)
    thread.start()
    assert receiving.wait(TIMEOUT_S), "no telemetry batch for the scan's subscriber"  # subscribed before the first move
    docs = []
    RE = RunEngine({})
    try:
        RE(scan([det], motor, 10, 40, 7), lambda name, doc: docs.append((name, doc)))
    finally:
        k_end = ioc["daemon"]["client"].status().loop.cycles
        wait_for(lambda: newest_k[0] >= k_end or not thread.is_alive(), "the subscriber to receive the scan's last rows")
        done.set()
        thread.join(10)
    names = [name for name, _ in docs]
    assert names == ["start", "descriptor"] + ["event"] * 7 + ["stop"]
    assert docs[-1][1]["exit_status"] == "success" and docs[0][1]["num_points"] == 7
    assert set(docs[1][1]["data_keys"]) >= {"stage", "stage_user_setpoint", "error_rms_nm"}
    assert docs[1][1]["data_keys"]["stage"]["units"] == "um"
    events = [doc for name, doc in docs if name == "event"]
    readbacks = np.array([doc["data"]["stage"] for doc in events])
    np.testing.assert_allclose(readbacks, np.linspace(10, 40, 7), atol=TOLERANCE_UM)
    # Each readback is what the daemon's telemetry shows while it held that point
    fields = rows_seen[-1].fields
    tel = Rows.concat([rows for rows in rows_seen if rows.fields == fields])
    yd, y = tel["yd_um"], tel["y_um"]
    for doc, rbv in zip(events, readbacks):
        target = doc["data"]["stage_user_setpoint"]
        held = y[yd == target]
        held = held[len(held) // 2:]  # after the settle transient
        assert len(held) > 0, f"no telemetry row held {target} um"
        assert abs(rbv - np.mean(held)) <= TOLERANCE_UM
        assert held.min() - TOLERANCE_UM <= rbv <= held.max() + TOLERANCE_UM
    # the daemon holds the last point: its own telemetry agrees with the last readback
    rows = held_rows(ioc["daemon"]["client"])
    assert abs(np.mean(rows["y_um"]) - 40.0) <= TOLERANCE_UM
