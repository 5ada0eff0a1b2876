"""The PCI-1710 driver against the card's documented behaviour, through its register emulator,
a sysfs tree made of real files, and the command line.

The expected register sequences below are written out from the fact sheet (the kernel's
comedi driver, reference/pci1710.md), not from the driver's code, so that the two can disagree.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from harness import ROOT, run_cli, run_cli_json
from stagehil.config import load_config
from stagehil.runtime.daq import create_driver
from stagehil.errors import ConfigError, DriverStateError, UnavailableError
from stagehil.workflows.simulate import run_simulation
from stagehil_pci1710 import registers as reg
from stagehil_pci1710.card import RegisterCard
from stagehil_pci1710.comedi_card import ComediCard
from stagehil_pci1710.emulator import EmulatedPci1710
from stagehil_pci1710.errors import (
    CardUnavailableError,
    ChannelMismatch,
    ConversionTimeout,
    FifoOverrun,
    HardwareEstop,
    RegisterAccessError,
)
from stagehil_pci1710.ports import SysfsPort, TracingPort, find_card

EMULATED = ROOT / "config" / "pci1710-emulated.toml"
REAL = ROOT / "config" / "pci1710.toml"
W, R = "w", "r"

# The fact sheet's "Reset at attach": 8254 counters 0, 1, 2 to mode 0 (control word at 0x1E,
# counter << 6 | LSB-then-MSB 0x30 | mode 0); control 0; clear FIFO (byte); clear interrupt
# (byte); D/A reference 0 (byte); D/A 0 and 1 code 0; digital outputs 0.
RESET = [(W, 0x1E, 2, 0x30), (W, 0x1E, 2, 0x70), (W, 0x1E, 2, 0xB0), (W, 0x06, 2, 0x00), (W, 0x09, 1, 0),
         (W, 0x08, 1, 0), (W, 0x0E, 1, 0), (W, 0x0A, 2, 0), (W, 0x0C, 2, 0), (W, 0x10, 2, 0)]


def single_read(channel: int, range_bits: int, control_before: int = 0) -> tuple[list, list]:
    """The fact sheet's software-triggered single read of ``channel``: (before the status polls,
    after them). Steps 1-3, the trigger; then the polls; then the data read and step 5."""
    mux = (channel << 8) | channel
    before = [(W, 0x06, 2, control_before | 1), (W, 0x09, 1, 0), (W, 0x08, 1, 0), (W, 0x04, 2, mux),
              (W, 0x02, 2, range_bits), (W, 0x04, 2, mux), (W, 0x00, 2, 0)]
    after = [(W, 0x06, 2, control_before & ~1), (W, 0x09, 1, 0), (W, 0x08, 1, 0)]
    return before, after


def as_tuples(accesses: list[dict]) -> list[tuple]:
    return [(a["op"], a["offset"], a["width"], a["value"]) for a in accesses]


def split_read(trace: list[tuple]) -> tuple[list, list, list, int]:
    """A traced single read: the accesses up to the trigger, the status polls, the data word,
    and what follows."""
    trig = trace.index((W, 0x00, 2, 0)) + 1
    i = trig
    while trace[i][:3] == (R, 0x06, 2):
        i += 1
    assert trace[i][:3] == (R, 0x00, 2), trace[i]
    return trace[:trig], trace[trig:i], trace[i + 1:], trace[i][3]


class Pins:
    """Fixed voltages on the card's inputs; records the outputs (in place of the stage)."""

    def __init__(self, ai_v: dict[int, float] | None = None):
        self.ai = dict(ai_v or {})
        self.ao = [0.0, 0.0]

    def ai_v(self, channel):
        return self.ai.get(channel, 0.0)

    def ao_v(self, channel, volts):
        self.ao[channel] = volts

    def close(self):
        pass


def traced_card(pins=None, **kw) -> tuple[RegisterCard, TracingPort, EmulatedPci1710]:
    emu = EmulatedPci1710(pins or Pins(), conversion_s=kw.pop("conversion_s", 0.0), **kw)
    port = TracingPort(emu)
    return RegisterCard(port, conversion_timeout_s=0.01), port, emu


def emulated_driver(**options):
    return create_driver("pci1710", {"backend": "emulated", **options})


# ---------------------------------------------------------------------------------------------
# Conformance: the sequences, offset by offset and bit by bit


def test_daq_trace_prints_the_reset_read_and_write_of_the_fact_sheet():
    out = run_cli_json("daq", "trace", "--config", str(EMULATED), "--ao", "0=2.5", "--ai", "1")
    assert set(out["accesses"][0]) == {"op", "offset", "width", "value"}
    opened = as_tuples(out["open"])
    assert opened[:len(RESET)] == RESET
    trace = as_tuples(out["accesses"])
    # The D/A write: the reference shadow (AO 0 on the internal 10 V reference: bits 1..0 = 1),
    # 16-bit to 0x0E, then the code to 0x0A. 2.5 V of 10 V is code 1024.
    assert trace[:2] == [(W, 0x0E, 2, 0x0001), (W, 0x0A, 2, 1024)]
    # The A/D read of AI 1 on 0..10 V (unipolar bit 4, gain code 0), with control's bit 0 set
    # and cleared again; the sample word carries channel 1 in bits 15..12.
    before, polls, after, word = split_read(trace[2:])
    exp_before, exp_after = single_read(1, 0x10)
    assert before == exp_before and after == exp_after
    assert len(polls) >= 1 and all(v & reg.STATUS_FIFO_EMPTY for *_, v in polls[:-1])
    assert not polls[-1][3] & reg.STATUS_FIFO_EMPTY
    assert word >> 12 == 1 and out["ai"]["code"] == word & 0xFFF
    # AI 1 is the amplifier monitor: it reads back the 2.5 V just written, to the LSB
    assert out["ai"]["code"] == 1024 and out["ai"]["volts"] == pytest.approx(2.5)
    # and the outputs are back at 0 V when the command ends
    assert (W, 0x0A, 2, 0) in as_tuples(out["close"])


@pytest.mark.parametrize("board", ["pci1710", "pci1710hg"])
def test_every_range_selects_its_bits_and_converts_end_and_middle_codes(board):
    for rng in reg.AI_RANGES[board]:
        gain_code = rng.bits & 0x7
        unipolar = bool(rng.bits & 0x10)
        assert (rng.lo_v == 0.0) == unipolar
        lsb = (rng.hi_v - rng.lo_v) / 4096
        for volts, code in ((rng.lo_v, 0), ((rng.lo_v + rng.hi_v) / 2, 2048), (rng.hi_v - lsb, 4095),
                            (rng.hi_v, 4095), (rng.hi_v + 1.0, 4095), (rng.lo_v - 1.0, 0), (rng.lo_v + 0.49 * lsb, 0),
                            (rng.lo_v + 0.51 * lsb, 1)):
            pins = Pins({3: volts})
            card, port, _ = traced_card(pins, board=board)
            card.reset()
            port.accesses.clear()
            got = card.read_ai_single(3, rng.bits)
            assert got == code, (board, rng, volts)
            before, _, after, word = split_read([(a.op, a.offset, a.width, a.value) for a in port.accesses])
            assert before[4] == (W, 0x02, 2, (0x10 if unipolar else 0) | gain_code)
            assert word == (3 << 12) | code
            assert reg.ai_code_to_v(code, rng.lo_v, rng.hi_v) == pytest.approx(
                {0: rng.lo_v, 2048: (rng.lo_v + rng.hi_v) / 2, 4095: rng.hi_v - lsb, 1: rng.lo_v + lsb}[code])


@pytest.mark.parametrize("reference,full_scale", [("internal-5v", 5.0), ("internal-10v", 10.0), ("external", 7.5)])
def test_every_dac_reference_sets_its_bits_and_converts_end_and_middle_codes(reference, full_scale):
    drv = emulated_driver(ao_reference=reference, ao_external_ref_v=7.5)
    drv.start_trace()
    drv.open(1e-4, (0,), (0, 1))
    try:
        ref_bits = {"internal-5v": 0, "internal-10v": 1, "external": 2}[reference]
        opened = as_tuples(drv.take_trace())
        # after the reset, each output's reference into the shadow and the register, code 0
        assert opened[len(RESET):len(RESET) + 4] == [(W, 0x0E, 2, ref_bits), (W, 0x0A, 2, 0),
                                                     (W, 0x0E, 2, ref_bits | ref_bits << 2), (W, 0x0C, 2, 0)]
        lsb = full_scale / 4096
        for volts, code in ((0.0, 0), (full_scale / 2, 2048), (full_scale - lsb, 4095), (full_scale, 4095),
                            (-1.0, 0), (full_scale + 5, 4095)):
            assert drv.write_ao_once(1, volts) == code
            assert as_tuples(drv.take_trace()) == [(W, 0x0E, 2, ref_bits | ref_bits << 2), (W, 0x0C, 2, code)]
            assert drv.emulator.ao_v(1) == pytest.approx(min(max(volts, 0.0), full_scale - lsb))
    finally:
        drv.close()


def test_the_loop_cycle_is_the_single_reads_step_4_and_one_dac_write():
    drv = emulated_driver()
    drv.start_trace()
    drv.open(1e-4, (0,), (0,))
    try:
        drv.take_trace()
        drv.write(np.array([5.0]))
        drv.read(np.zeros(1))
        trace = as_tuples(drv.take_trace())
        assert trace[0] == (W, 0x0A, 2, 2048)
        assert trace[1] == (W, 0x00, 2, 0)  # the trigger: MUX, range and control stay as open set them
        assert all(a[:3] == (R, 0x06, 2) for a in trace[2:-1]) and trace[-1][:3] == (R, 0x00, 2)
        report = drv.io_report(exchanges=50)
        assert report["accesses_per_cycle"] == 3 + report["status_polls_per_cycle"]
        assert report["exchange_us"]["n"] == 50 and report["exchange_us"]["p50"] > 0
    finally:
        drv.close()


def test_a_contiguous_scan_reads_each_channel_in_order_with_its_channel_bits():
    pins = Pins({4: 1.0, 5: 2.0, 6: 3.0})
    card, port, emu = traced_card(pins)
    card.reset()
    card.configure((4, 5, 6), (reg.find_ai_range("pci1710", 0.0, 10.0),) * 3, False, (0,), reg.DAREF_INTERNAL_10V)
    codes = [0, 0, 0]
    for _ in range(3):
        card.read_scan(codes)
        assert codes == [410, 819, 1229]  # round(V * 4096 / 10)
    assert emu.ranges[4:7] == [0x10, 0x10, 0x10]


# ---------------------------------------------------------------------------------------------
# Faults: typed errors, and the next cycle is right again


def test_a_conversion_that_never_finishes_is_a_timeout_and_the_scan_recovers():
    drv = emulated_driver(conversion_timeout_us=500)
    drv.open(1e-4, (0,), (0,))
    try:
        ai = np.zeros(1)
        drv.emulator.faults.no_conversion = True
        t0 = time.monotonic()
        with pytest.raises(ConversionTimeout, match="not finished after 500 us"):
            drv.read(ai)
        assert time.monotonic() - t0 < 5.0  # gave up (a bound against a hang, not a timing claim)
        drv.emulator.faults.no_conversion = False
        drv.read(ai)
    finally:
        drv.close()


def test_a_sample_from_another_channel_is_a_dropout_error_and_the_next_read_is_right():
    pins = Pins({0: 4.0, 1: 6.0})
    card, _, emu = traced_card(pins)
    card.reset()
    card.configure((0, 1), (reg.find_ai_range("pci1710", 0.0, 10.0),) * 2, False, (0,), 1)
    emu.faults.wrong_channel_every = 3
    codes = [0, 0]
    card.read_scan(codes)  # conversions 1, 2
    with pytest.raises(ChannelMismatch, match="from channel 1, expected 0"):
        card.read_scan(codes)  # conversion 3 is AI 0 tagged as AI 1
    emu.faults.wrong_channel_every = 0
    card.read_scan(codes)  # resynchronised: FIFO cleared, MUX back at the first channel
    assert codes == [1638, 2458]


def test_fifo_overrun_and_a_disabled_trigger_are_typed_errors():
    card, _, emu = traced_card()
    card.reset()
    card.configure((0,), (reg.find_ai_range("pci1710", 0.0, 10.0),), False, (0,), 1)
    emu.faults.fifo_full = True
    with pytest.raises(FifoOverrun):
        card.read_scan([0])
    emu.faults.fifo_full = False
    card.read_scan([0])
    emu.control = 0  # as if something cleared the software-trigger enable behind the driver's back
    with pytest.raises(ConversionTimeout):
        card.read_scan([0])
    card.read_scan([0])  # the resynchronisation turns it on again


def test_the_emulator_refuses_accesses_the_card_does_not_have():
    emu = EmulatedPci1710(Pins())
    with pytest.raises(RegisterAccessError):
        emu.read(0x02, 2)  # the range register is write-only
    with pytest.raises(RegisterAccessError):
        emu.write(0x09, 2, 0)  # clear FIFO is a byte register
    with pytest.raises(RegisterAccessError):
        emu.write(0x0A, 2, 4096)  # 12-bit D/A


def test_hardware_estop_puts_the_outputs_at_0_v_and_the_enable_line_off():
    drv = emulated_driver(estop_di_bit=3, enable_do_bit=5)
    drv.open(1e-4, (0,), (0,))
    try:
        emu, ai = drv.emulator, np.zeros(1)
        assert not emu.do_bits & (1 << 5)  # open leaves the amplifier disabled
        drv.write(np.array([4.0]))
        drv.read(ai)
        assert emu.do_bits & (1 << 5) and emu.da_codes[0] == 1638
        drv.write_do(0)  # the enable line stays the driver's
        assert emu.do_bits & (1 << 5)
        emu.di_lines = 1 << 3  # the e-stop loop opens
        with pytest.raises(HardwareEstop, match="DI 3 is high"):
            drv.read(ai)
        assert emu.da_codes == [0, 0] and not emu.do_bits & (1 << 5)
    finally:
        drv.close()


def test_calibration_corrects_inputs_and_outputs_and_moves_the_rails():
    drv = emulated_driver(ai_calibration={"0": {"gain": 1.01, "offset_v": 0.02}}, ao_calibration={"0": {"gain": 0.99, "offset_v": -0.01}})
    caps = drv.capabilities()
    assert caps.ai_range_v == pytest.approx((0.02, 10.12)) and caps.simulated
    drv.open(1e-4, (0,), (0,))
    try:
        drv.write(np.array([4.99]))  # the card is sent (4.99 + 0.01) / 0.99 = 5.0505 V
        assert drv.emulator.da_codes[0] == round(5.0505 * 409.6)
        code, volts = drv.read_ai_once(1)
        assert volts == pytest.approx(reg.ai_code_to_v(code, 0.0, 10.0))  # AI 1 has no calibration
    finally:
        drv.close()


# ---------------------------------------------------------------------------------------------
# Without the card: each backend fails at open, says why, and is left as never opened


def fake_sysfs(root: Path, address="0000:05:00.0", *, vendor="0x13fe", device="0x1710", enable="1", subsystem="0x0000"):
    d = root / address
    d.mkdir(parents=True)
    for name, value in (("vendor", vendor), ("device", device), ("enable", enable), ("subsystem_device", subsystem)):
        (d / name).write_text(value + "\n")
    (d / "resource").write_text("0x00000000f7d00000 0x00000000f7d0007f 0x0000000000040200\n"
                                "0x0000000000000000 0x0000000000000000 0x0000000000000000\n"
                                "0x000000000000e000 0x000000000000e01f 0x0000000000040101\n")
    (d / "resource2").write_bytes(bytes(32))
    return d


def test_sysfs_port_does_exact_width_little_endian_accesses_at_the_register_offset(tmp_path):
    d = fake_sysfs(tmp_path)
    port = SysfsPort(find_card(str(tmp_path)))
    port.write(0x0A, 2, 0x0ABC)
    port.write(0x09, 1, 0x5A)
    assert (d / "resource2").read_bytes()[0x09:0x0C] == bytes([0x5A, 0xBC, 0x0A])
    assert port.read(0x0A, 2) == 0x0ABC
    port.close()
    assert find_card(str(tmp_path)).board == "pci1710"


@pytest.mark.parametrize("setup,match", [
    (lambda root: None, "no PCI-1710 .* is the card seated"),
    (lambda root: fake_sysfs(root, device="0x1711"), "no PCI-1710"),
    (lambda root: fake_sysfs(root, enable="0"), "not enabled"),
    (lambda root: (fake_sysfs(root), fake_sysfs(root, "0000:06:00.0")), "several PCI-1710 cards"),
])
def test_sysfs_without_a_usable_card_fails_at_open_saying_what_to_do(tmp_path, setup, match):
    setup(tmp_path)
    drv = create_driver("pci1710", {"backend": "sysfs", "sysfs_root": str(tmp_path)})
    with pytest.raises(CardUnavailableError, match=match) as info:
        drv.open(1e-4, (0,), (0,))
    assert isinstance(info.value, UnavailableError)  # the daemon exits 2: restarting cannot help
    with pytest.raises(DriverStateError):
        drv.read(np.zeros(1))  # nothing half-open
    drv.close()


def test_sysfs_with_the_wrong_address_says_what_is_there(tmp_path):
    fake_sysfs(tmp_path, device="0x1711")
    drv = create_driver("pci1710", {"backend": "sysfs", "sysfs_root": str(tmp_path), "address": "0000:05:00.0"})
    with pytest.raises(CardUnavailableError, match="is 13fe:1711, not a PCI-1710"):
        drv.open(1e-4, (0,), (0,))


def test_sysfs_without_permission_says_so():
    # A directory an unprivileged user can reach (pytest's tmp_path is its owner's alone).
    with tempfile.TemporaryDirectory() as tmp:
        _without_permission(Path(tmp))


def _without_permission(tmp_path: Path) -> None:
    fake_sysfs(tmp_path)
    res = tmp_path / "0000:05:00.0" / "resource2"
    os.chmod(res, 0o600)
    os.chmod(tmp_path, 0o755)
    # As an unprivileged user, as the service runs (root opens any file): the child drops to
    # nobody once everything is imported, then opens.
    drop = "os.setgid(65534); os.setuid(65534)" if os.geteuid() == 0 else f"os.chmod({str(res)!r}, 0)"
    code = (
        "import os\n"
        "from stagehil.runtime.daq import create_driver\n"
        "import stagehil_pci1710.card, stagehil_pci1710.ports\n"
        f"drv = create_driver('pci1710', {{'backend': 'sysfs', 'sysfs_root': {str(tmp_path)!r}}})\n"
        f"{drop}\n"
        "try:\n    drv.open(1e-4, (0,), (0,))\n"
        "except Exception as exc:\n    print(type(exc).__name__, exc)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert "CardUnavailableError no permission to open" in proc.stdout, proc.stdout + proc.stderr


def test_comedi_without_comedilib_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "comedi", None)  # import comedi -> ImportError
    drv = create_driver("pci1710", {"backend": "comedi"})
    with pytest.raises(CardUnavailableError, match="python3-comedilib"):
        drv.open(1e-4, (0,), (0,))
    with pytest.raises(ConfigError, match="nothing to trace"):
        drv.start_trace()


def test_comedi_without_the_device_node_says_to_load_the_kernel_driver(tmp_path):
    with pytest.raises(CardUnavailableError, match="modprobe adv_pci1710"):
        ComediCard(str(tmp_path / "comedi0"), comedi_module=object())


class FakeComedilib:
    """comedilib's SWIG calls as python3-comedilib names them, over an adv_pci1710-like device:
    subdevices AI 0, AO 1, DI 2, DO 3; the kernel's range tables; a recorded call log."""

    COMEDI_SUBD_AI, COMEDI_SUBD_AO, COMEDI_SUBD_DI, COMEDI_SUBD_DO = 1, 2, 3, 4
    UNIT_volt, AREF_GROUND, AREF_DIFF = 0, 0, 2
    AI_RANGES = [(-5, 5), (-2.5, 2.5), (-1.25, 1.25), (-0.625, 0.625), (-10, 10), (0, 10), (0, 5), (0, 2.5), (0, 1.25)]

    def __init__(self):
        self.calls, self.ao = [], {}

    def comedi_open(self, path):
        return "handle"

    def comedi_get_board_name(self, dev):
        return "pci1710"

    def comedi_find_subdevice_by_type(self, dev, kind, start):
        return {1: 0, 2: 1, 3: 2, 4: 3}[kind]

    def comedi_find_range(self, dev, subdev, chan, unit, lo, hi):
        return self.AI_RANGES.index((lo, hi)) if (lo, hi) in self.AI_RANGES else -1

    def comedi_data_read(self, dev, subdev, chan, rng, aref):
        self.calls.append(("read", subdev, chan, rng, aref))
        return 1, 3000

    def comedi_data_write(self, dev, subdev, chan, rng, aref, data):
        self.calls.append(("write", subdev, chan, rng, aref, data))
        self.ao[chan] = (rng, data)
        return 1

    def comedi_dio_bitfield2(self, dev, subdev, mask, bits, base):
        self.calls.append(("dio", subdev, mask, bits))
        return 1, 0x0002

    def comedi_close(self, dev):
        self.calls.append(("close",))

    def comedi_errno(self):
        return 0

    def comedi_strerror(self, n):
        return "no error"


def test_the_comedi_backend_makes_comedilibs_single_sample_calls(tmp_path):
    node = tmp_path / "comedi0"
    node.write_bytes(b"")
    fake = FakeComedilib()
    card = ComediCard(str(node), comedi_module=fake)
    card.reset()
    card.configure((0,), (reg.find_ai_range("pci1710", 0.0, 10.0),), False, (0,), reg.DAREF_INTERNAL_10V)
    codes = [0]
    card.read_scan(codes)
    card.write_ao(0, 2048)
    assert codes == [3000] and card.read_di() == 2
    assert ("read", 0, 0, 5, 0) in fake.calls  # 0..10 V is the kernel's range 5
    assert fake.ao[0] == (1, 2048)  # AO range 1 = the internal 10 V reference
    card.close()
    assert fake.calls[-1] == ("close",)


def test_real_card_config_without_a_card_exits_2_with_one_line():
    proc = run_cli("daq", "trace", "--config", str(REAL), "--ai", "0")
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "no PCI-1710" in proc.stderr


def test_bad_channel_lists_and_ranges_are_config_errors_before_any_access():
    drv = emulated_driver()
    for ai, ao, match in (((0, 2), (0,), "contiguous"), ((16,), (0,), "AI 0..15"), ((0,), (2,), "AO 0 and 1")):
        with pytest.raises(ConfigError, match=match):
            drv.open(1e-4, ai, ao)
    with pytest.raises(ConfigError, match="has no A/D range 0..3 V; it has"):
        emulated_driver(ai_range_v=[0, 3]).open(1e-4, (0,), (0,))


def test_the_two_configs_differ_in_the_backend_alone():
    real, emulated = REAL.read_text().splitlines(), EMULATED.read_text().splitlines()
    diff = [(a, b) for a, b in zip(real, emulated) if a != b]
    assert len(real) == len(emulated) and diff == [('backend = "sysfs"', 'backend = "emulated"')]


# ---------------------------------------------------------------------------------------------
# The loop through the emulated card


def test_simulate_through_the_emulated_card_tracks_as_the_plain_simulated_stage(kp_config, tmp_path):
    model_path, sim_config = kp_config
    runs = {}
    for name, cfg in (("sim", load_config(sim_config)), ("card", load_config(EMULATED, overrides={"model.path": str(model_path)}))):
        r, _, _ = run_simulation(cfg, controller="adaptive-kp-inverse", reference="paper-triangle",
                                 duration_s=2.0, settle_s=1.0)
        runs[name] = r
    assert runs["card"]["rms_error_um"] == pytest.approx(runs["sim"]["rms_error_um"], rel=0.10)
    assert runs["card"]["floor_rms_um"] == pytest.approx(runs["sim"]["floor_rms_um"], rel=1e-6)


def test_the_daemon_runs_through_the_emulated_card(kp_config, spawn_daemon, tmp_path):
    from harness import ANY_PORT, stop_daemon, wait_state

    model_path, sim_config = kp_config
    d = spawn_daemon(EMULATED, tmp_path, {"model.path": str(model_path), "command.bind": ANY_PORT, "telemetry.pub": ANY_PORT,
                                          "loop.realtime": "off", "loop.max_consecutive_overruns": 1_000_000})
    try:
        c = d["client"]
        status = c.status()
        assert status.state == "idle"
        assert '"driver": "pci1710"' in d["log"].read_text()  # the daemon.ready line
        c.load_builtin("paper-triangle", duration_s=10.0)
        k_start = c.start().k_start
        rows, missed = c.telemetry(seconds=120.0, until_k=k_start + 30_000)
        c.estop()  # the card's outputs at 0 V, the fault latched
        assert wait_state(c, "fault").fault_cause == "estop"
        k = rows["k"]
        settled = rows.where((k >= k_start + 10_000) & (k < k_start + 30_000))
        assert len(settled) == 20_000 and missed == 0
        e = settled["e_um"]
        rms_daemon = float(np.sqrt(np.mean(e * e)))
        offline, _, _ = run_simulation(load_config(sim_config), controller="adaptive-kp-inverse", reference="paper-triangle",
                                       duration_s=3.0, settle_s=1.0)
        assert rms_daemon == pytest.approx(offline["rms_error_um"], rel=0.5)  # as tests/test_daemon.py allows the sim
        assert rms_daemon < 0.05
    finally:
        stop_daemon(d)
