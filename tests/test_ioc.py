"""`stagehil ioc` against a real daemon on the simulated stage, through Channel Access clients
that stagehil does not contain (caproto's sync client; ophyd's EpicsMotor with Bluesky)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from stagehil.ioc import client_endpoint, ramp, settle_index

from conftest import ROOT
from test_daemon import daemon_config, free_port, start_daemon, stop_daemon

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


def test_client_endpoint_reaches_a_wildcard_bind_on_loopback():
    assert client_endpoint("tcp://*:5556") == "tcp://127.0.0.1:5556"
    assert client_endpoint("tcp://0.0.0.0:5555") == "tcp://127.0.0.1:5555"
    assert client_endpoint("tcp://10.0.0.2:5556") == "tcp://10.0.0.2:5556"


# -- the IOC on a daemon ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def ioc(kp_config, tmp_path_factory):
    pytest.importorskip("caproto")
    directory = tmp_path_factory.mktemp("ioc")
    cmd_port, pub_port, ca_port = free_port(), free_port(), free_port()
    config = daemon_config(kp_config[1], directory, cmd_port=cmd_port, pub_port=pub_port, seed=61)
    daemon = start_daemon(config, cmd_port, pub_port)
    env = dict(os.environ, EPICS_CA_SERVER_PORT=str(ca_port), EPICS_CA_ADDR_LIST="127.0.0.1",
               EPICS_CA_AUTO_ADDR_LIST="NO", EPICS_CAS_INTF_ADDR_LIST="127.0.0.1",
               EPICS_CAS_BEACON_ADDR_LIST="127.0.0.1", EPICS_CAS_AUTO_BEACON_ADDR_LIST="NO")
    log = directory / "ioc.log"
    proc = subprocess.Popen([sys.executable, "-m", "stagehil.cli", "ioc", "--config", str(config), "--prefix", PREFIX,
                             "--tolerance", str(TOLERANCE_UM)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=log.open("w"))
    # The sync client reads these when it makes its sockets: this test process is the CA client.
    saved = {key: os.environ.get(key) for key in ("EPICS_CA_SERVER_PORT", "EPICS_CA_ADDR_LIST",
                                                  "EPICS_CA_AUTO_ADDR_LIST")}
    os.environ.update(EPICS_CA_SERVER_PORT=str(ca_port), EPICS_CA_ADDR_LIST="127.0.0.1", EPICS_CA_AUTO_ADDR_LIST="NO")
    from caproto.sync.client import read

    deadline = time.monotonic() + TIMEOUT_S
    while True:
        try:
            if read(PREFIX + "State", timeout=1.0, repeater=False).data[0] in (b"idle", 0):
                break
        except Exception:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            stop_daemon(daemon)
            pytest.fail(f"the IOC did not come up: {log.read_text()[-3000:]}")
        time.sleep(0.3)
    yield {"daemon": daemon, "proc": proc, "log": log, "ca_port": ca_port, "env": env}
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
    stop_daemon(daemon)
    print(f"--- the IOC's log:\n{log.read_text()[-3000:]}")
    for key, value in saved.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value


def get(name, **kwargs):
    from caproto.sync.client import read

    return read(PREFIX + name, timeout=5.0, repeater=False, **kwargs)  # spawn no CA repeater that outlives the test


def value(name):
    data = get(name).data
    return data[0] if len(data) == 1 else data


def put(name, v, **kwargs):
    from caproto.sync.client import write

    return write(PREFIX + name, v, notify=True, timeout=5.0, repeater=False, **kwargs)


def state():
    from caproto import ChannelType

    return get("State", data_type=ChannelType.STRING).data[0].decode()


def wait_for(predicate, what: str, timeout_s: float = TIMEOUT_S):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.05)


def test_every_pv_reads(ioc):
    names = ["pos", "pos.VAL", "pos.RBV", "pos.DMOV", "pos.MOVN", "pos.STOP", "pos.EGU", "pos.HLM", "pos.LLM",
             "pos.PREC", "pos.VELO", "pos.RDBD", "pos.TDIR", "pos.HLS", "pos.LLS", "pos:SettleTime", "State", "Fault",
             "Fault:Cause", "ResetFault", "Estop", "Controller", "Error:RMS_nm", "Loop:JitterP99_us", "Loop:Overruns",
             "Tel:T_s", "Tel:Y_um", "Tel:Yd_um", "Tel:E_nm", "Tel:U_V"]
    for name in names:
        get(name)
    assert value("pos.EGU") in (b"um", "um")
    assert value("pos.HLM") == 104.0 and value("pos.LLM") == -4.0  # [safety] -5..105 um, 1 um inside
    assert value("Controller") == b"adaptive-kp-inverse"
    wait_for(lambda: len(get("Tel:Y_um").data) > 100, "the telemetry waveforms")
    assert len(get("Tel:Y_um").data) <= 1000
    assert value("Loop:Overruns") >= 0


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
    fields, rows, _ = ioc["daemon"]["client"].telemetry(seconds=0.3)
    y = rows[:, fields.index("y_um")]
    assert abs(np.mean(y) - 30.0) <= TOLERANCE_UM and np.all(rows[:, fields.index("yd_um")] == 30.0)
    assert abs(np.mean(y) - rbv) <= TOLERANCE_UM


def test_a_put_outside_the_limits_is_refused_with_an_alarm_and_changes_nothing(ioc):
    from caproto import ChannelType, ErrorResponseReceived

    before = value("pos")
    reference = ioc["daemon"]["client"].status()["reference"]
    with pytest.raises(ErrorResponseReceived):
        put("pos", 104.5)
    assert value("pos") == before and value("pos.DMOV") == 1
    assert get("pos", data_type=ChannelType.TIME_DOUBLE).metadata.severity != 0
    assert ioc["daemon"]["client"].status()["reference"]["samples"] == reference["samples"]


def test_estop_faults_refuses_a_move_and_reset_clears_it(ioc):
    from caproto import ChannelType, ErrorResponseReceived

    put("Estop", 1)
    wait_for(lambda: state() == "fault", "State fault")
    assert "estop" in value("Fault:Cause").decode()
    with pytest.raises(ErrorResponseReceived):
        put("pos", 20.0)
    assert get("pos", data_type=ChannelType.TIME_DOUBLE).metadata.severity != 0
    assert ioc["daemon"]["client"].status()["state"] == "fault"
    put("ResetFault", 1)
    wait_for(lambda: state() == "idle", "State idle after ResetFault")
    put("pos", 10.0)
    wait_for(lambda: value("pos.DMOV") == 1, "DMOV=1 after the move to 10 um")
    assert abs(value("pos.RBV") - 10.0) <= TOLERANCE_UM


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
    docs = []
    RE = RunEngine({})
    RE(scan([det], motor, 10, 40, 7), lambda name, doc: docs.append((name, doc)))
    names = [name for name, _ in docs]
    assert names == ["start", "descriptor"] + ["event"] * 7 + ["stop"]
    assert docs[-1][1]["exit_status"] == "success"
    readbacks = [doc["data"]["stage"] for name, doc in docs if name == "event"]
    np.testing.assert_allclose(readbacks, np.linspace(10, 40, 7), atol=TOLERANCE_UM)
    # the daemon holds the last point: its own telemetry agrees with the last readback
    fields, rows, _ = ioc["daemon"]["client"].telemetry(seconds=0.3)
    assert abs(np.mean(rows[:, fields.index("y_um")]) - 40.0) <= TOLERANCE_UM
