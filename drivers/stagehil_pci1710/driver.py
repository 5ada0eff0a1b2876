"""The Advantech PCI-1710 as a ``stagehil.runtime.daq.DaqDriver``.

Channels are the card's: AI 0..15 single-ended (0, 2, ..., 14 differential), AO 0 and 1, 16
DI and 16 DO lines. The opened inputs must be a contiguous ascending run (the card's MUX
scans start..stop); all use ``ai_range_v``. Volts at the connector are computed with the
convention of :mod:`stagehil_pci1710.registers` and then the channel's calibration.

Open, in this order, so that nothing is half-initialised: the backend reached (device found,
permission, library), the card reset (outputs 0 V, DO 0), the D/A references and the A/D scan
set, the outputs put in the safe state. If any step fails the backend is released and the
error says what is missing; the driver is then as if never opened.

Safe state: both D/A outputs at code 0 (0 V) and the amplifier-enable line, if there is one,
inactive. The first ``write`` after it enables the amplifier again. Note the card holds its
D/A output when software stops, so a crash leaves the last voltage on the amplifier: that is
what systemd's ``ExecStopPost=stagehil safe-state`` is for.

Hardware e-stop: with ``estop_di_bit`` set, every ``read`` reads the digital inputs first
(one more register access a cycle) and an asserted e-stop puts the outputs safe and raises
``HardwareEstop``; the loop then latches a fault.
"""

from __future__ import annotations

import hashlib
import json
import math
import statistics
import time
from typing import ClassVar

import numpy as np

from stagehil.runtime.daq import Capabilities, check_period
from stagehil.errors import ConfigError, DriverStateError, ParameterError

from stagehil_pci1710 import registers as reg
from stagehil_pci1710.card import RegisterCard
from stagehil_pci1710.errors import HardwareEstop
from stagehil_pci1710.options import ChannelCalibration, Pci1710Options
from stagehil_pci1710.ports import TracingPort

_IDENTITY = ChannelCalibration()


class Pci1710Driver:
    """PCI-1710 driver; see the module docstring. ``Options``: :class:`Pci1710Options`."""

    Options: ClassVar[type[Pci1710Options]] = Pci1710Options

    def __init__(self, options: Pci1710Options) -> None:
        self.options = options
        self._card = None
        self._port = None  # the register port (sysfs, emulated), None for comedi
        self._emulator = None
        self._tracing = False
        self._trace_port: TracingPort | None = None
        self._board = options.board if options.board != "auto" else "pci1710"
        self._ai_channels: tuple[int, ...] = ()
        self._ao_channels: tuple[int, ...] = ()
        self._enabled = False

    # -- description -----------------------------------------------------------------------------

    def capabilities(self) -> Capabilities:
        """Ranges are those of ``ai_range_v`` and the D/A reference after the calibration of the
        first opened input and output (AI 0 and AO 0 before ``open``)."""
        o = self.options
        ai_cal = o.ai_calibration.get(self._ai_channels[0] if self._ai_channels else 0, _IDENTITY)
        ao_cal = o.ao_calibration.get(self._ao_channels[0] if self._ao_channels else 0, _IDENTITY)
        lo, hi = o.ai_range_v
        fs = reg.ao_full_scale_v(reg.DAREF_NAMES[o.ao_reference], o.ao_external_ref_v)
        noise = o.ai_noise_v_rms
        simulated = o.backend == "emulated"
        if simulated:  # the stage behind the pins knows its sensor noise (no I/O: it is only constructed)
            from stagehil_sim import SimDriver

            noise = SimDriver(o.emulator.stage).capabilities().ai_noise_v_rms
        return Capabilities(
            name=f"pci1710 ({o.backend})",
            ai_channels=reg.AI_CHANNELS_SINGLE_ENDED // (2 if o.ai_differential else 1),
            ao_channels=reg.AO_CHANNELS,
            ai_range_v=(ai_cal.gain * lo + ai_cal.offset_v, ai_cal.gain * hi + ai_cal.offset_v),
            ao_range_v=(ao_cal.offset_v, ao_cal.gain * fs + ao_cal.offset_v),
            ai_bits=reg.BITS,
            ao_bits=reg.BITS,
            di_bits=reg.DIO_BITS,
            do_bits=reg.DIO_BITS,
            ai_noise_v_rms=ai_cal.gain * noise,
            simulated=simulated,
        )

    def device_id(self) -> str:
        """What the daemon's one-daemon-per-card lock is named after (no register access)."""
        o = self.options
        if o.backend == "sysfs":
            from stagehil_pci1710.ports import find_card

            try:
                return f"pci:{find_card(o.sysfs_root, o.address).address}"
            except Exception:  # no card: the open will say why; lock on what the config names
                return f"pci:{o.address or 'first'}"
        if o.backend == "comedi":
            return f"comedi:{o.comedi_device}"
        digest = hashlib.sha256(json.dumps(o.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()[:16]
        return f"emulated:{digest}"

    # -- lifecycle -------------------------------------------------------------------------------

    def open(self, period_s: float, ai_channels: tuple[int, ...], ao_channels: tuple[int, ...]) -> None:
        """Reach the card, reset it, set the ranges and the scan; outputs at 0 V. See the module."""
        if self._card is not None:
            raise DriverStateError("the PCI-1710 is already open; close() it before opening it again")
        period = check_period(period_s)
        ai = self._check_inputs(ai_channels)
        ao = _check_outputs(ao_channels)
        o = self.options
        ai_range = self._ai_range()
        card = self._reach(period)
        try:
            card.reset()
            card.configure(ai, (ai_range,) * len(ai), o.ai_differential, ao, reg.DAREF_NAMES[o.ao_reference])
        except BaseException:
            card.close()
            self._port = self._emulator = None
            raise
        self._card = card
        self._ai_channels, self._ao_channels = ai, ao
        self._codes = [0] * len(ai)
        lo, hi = o.ai_range_v
        lsb = (hi - lo) / (reg.TOP_CODE + 1)
        self._ai_scale = [(lo, lsb, *_cal(o.ai_calibration, c)) for c in ai]
        fs = reg.ao_full_scale_v(reg.DAREF_NAMES[o.ao_reference], o.ao_external_ref_v)
        self._ao_scale = [(c, (reg.TOP_CODE + 1) / fs, *_cal(o.ao_calibration, c)) for c in ao]
        self._estop = None if o.estop_di_bit is None else (1 << o.estop_di_bit, o.estop_active == "high")
        self._enable = None if o.enable_do_bit is None else (1 << o.enable_do_bit, o.enable_active == "high")
        self.safe_state()

    def _reach(self, period_s: float):
        """The backend, reached and checked (no register written yet)."""
        o = self.options
        timeout_s = o.conversion_timeout_us * 1e-6
        if o.backend == "comedi":
            from stagehil_pci1710.comedi_card import ComediCard

            card = ComediCard(o.comedi_device)
            if o.board == "auto":
                self._board = "pci1710hg" if "hg" in str(card.board_name).lower() else "pci1710"
            return card
        if o.backend == "sysfs":
            from stagehil_pci1710.ports import SysfsPort, find_card

            device = find_card(o.sysfs_root, o.address)
            if o.board == "auto":
                self._board = device.board
            port = SysfsPort(device)
        else:
            from stagehil_pci1710.emulator import EmulatedPci1710, EmulatorFaults, StagePins

            e = o.emulator
            port = self._emulator = EmulatedPci1710(
                StagePins(e.stage, period_s), board=self._board, conversion_s=e.conversion_us * 1e-6,
                external_ref_v=o.ao_external_ref_v, faults=EmulatorFaults(**e.faults.model_dump()))
        if self._tracing:
            port = self._trace_port = TracingPort(port)
        self._port = port
        return RegisterCard(port, conversion_timeout_s=timeout_s)

    def safe_state(self) -> None:
        """Both D/A outputs to 0 V, the amplifier-enable line inactive. No-op when not open."""
        card = self._card
        if card is None:
            return
        for channel in range(reg.AO_CHANNELS):
            card.write_ao(channel, 0)
        if self._enable is not None:
            self._set_enable(False)

    def close(self) -> None:
        """Safe state, A/D scan stopped, backend released. Idempotent; works if never opened."""
        card = self._card
        if card is None:
            return
        try:
            self.safe_state()
            card.stop_scan()
        finally:
            card.close()
            self._card = None
            self._port = self._emulator = None
            self._ai_channels = self._ao_channels = ()

    # -- hot path --------------------------------------------------------------------------------

    def read(self, ai_v: np.ndarray) -> None:
        """One conversion per opened input (after the e-stop line, if one is wired), in volts."""
        card = self._card
        if card is None:
            raise DriverStateError("read() on a PCI-1710 that is not open; call open() first")
        if len(ai_v) != len(self._codes):
            raise ParameterError(f"ai_v must have {len(self._codes)} entries (one per opened AI channel), got {len(ai_v)}")
        if self._estop is not None:
            bit, high = self._estop
            if bool(card.read_di() & bit) == high:
                self.safe_state()
                raise HardwareEstop(
                    f"hardware e-stop: DI {self.options.estop_di_bit} is {'high' if high else 'low'}; outputs at 0 V. "
                    "Release the e-stop, then reset the fault"
                )
        codes = self._codes
        card.read_scan(codes)
        for i, (lo, lsb, gain, offset) in enumerate(self._ai_scale):
            ai_v[i] = (lo + codes[i] * lsb) * gain + offset

    def write(self, ao_v: np.ndarray) -> None:
        """Put ``ao_v`` (volts, one per opened output) on the D/A outputs; a non-finite value
        raises ``ParameterError`` and changes no output."""
        card = self._card
        if card is None:
            raise DriverStateError("write() on a PCI-1710 that is not open; call open() first")
        if len(ao_v) != len(self._ao_scale):
            raise ParameterError(f"ao_v must have {len(self._ao_scale)} entries (one per opened AO channel), got {len(ao_v)}")
        values = ao_v.tolist() if type(ao_v) is np.ndarray else [float(v) for v in ao_v]
        for slot, v in enumerate(values):
            if not math.isfinite(v):
                raise ParameterError(f"ao_v[{slot}] (AO {self._ao_channels[slot]}) must be finite, got {v!r}; outputs left unchanged")
        for (channel, per_v, gain, offset), v in zip(self._ao_scale, values):
            raw = (v - offset) / gain
            code = 0 if raw <= 0.0 else int(raw * per_v + 0.5)
            card.write_ao(channel, reg.TOP_CODE if code > reg.TOP_CODE else code)
        if self._enable is not None and not self._enabled:
            self._set_enable(True)

    # -- digital I/O -----------------------------------------------------------------------------

    def read_di(self) -> int:
        if self._card is None:
            raise DriverStateError("read_di() on a PCI-1710 that is not open; call open() first")
        return self._card.read_di()

    def write_do(self, bits: int) -> None:
        """Set the 16 digital outputs; the amplifier-enable line, if configured, stays the driver's."""
        if self._card is None:
            raise DriverStateError("write_do() on a PCI-1710 that is not open; call open() first")
        if isinstance(bits, bool) or not isinstance(bits, int) or not 0 <= bits < 1 << reg.DIO_BITS:
            raise ParameterError(f"digital output bits must be an int in 0..{(1 << reg.DIO_BITS) - 1}, got {bits!r}")
        if self._enable is not None:
            bit, high = self._enable
            bits = (bits & ~bit) | (bit if self._enabled == high else 0)
        self._card.write_do(bits)

    def _set_enable(self, on: bool) -> None:
        bit, high = self._enable
        card = self._card
        card.write_do((card.do_bits & ~bit) | (bit if on == high else 0))
        self._enabled = on

    # -- register-level extras: `stagehil daq trace`, the benchmark, the tests -------------------

    def start_trace(self) -> None:
        """Record every register access from the next ``open`` on (register backends only)."""
        if self.options.backend == "comedi":
            raise ConfigError(
                "backend = \"comedi\": the kernel's adv_pci1710 driver makes the register accesses, so there is "
                "nothing to trace here; trace with backend = \"sysfs\" (kernel driver unloaded) or \"emulated\""
            )
        if self._card is not None:
            raise DriverStateError("start_trace() before open(), so that the reset is traced too")
        self._tracing = True

    def take_trace(self) -> list[dict]:
        """The accesses recorded since the last call, in order (and forget them)."""
        port = self._trace_port  # kept after close(), whose accesses are part of the trace
        if port is None:
            raise DriverStateError("no trace: call start_trace() before open()")
        out = [a.as_dict() for a in port.accesses]
        port.accesses.clear()
        return out

    def read_ai_once(self, channel: int) -> tuple[int, float]:
        """One A/D read of ``channel`` by the fact sheet's whole sequence: ``(code, volts)``."""
        card = self._require_registers()
        if not 0 <= channel < reg.AI_CHANNELS_SINGLE_ENDED:
            raise ParameterError(f"AI channel {channel} does not exist: the card has AI 0..15")
        diff = reg.RANGE_DIFFERENTIAL if self.options.ai_differential else 0
        code = card.read_ai_single(channel, self._ai_range().bits | diff)
        lo, hi = self.options.ai_range_v
        gain, offset = _cal(self.options.ai_calibration, channel)
        return code, reg.ai_code_to_v(code, lo, hi) * gain + offset

    def write_ao_once(self, channel: int, volts: float) -> int:
        """One D/A write by the fact sheet's sequence (reference shadow, then code); returns the code."""
        card = self._require_registers()
        if channel not in (0, 1):
            raise ParameterError(f"AO channel {channel} does not exist: the card has AO 0 and 1")
        if not math.isfinite(volts):
            raise ParameterError(f"AO volts must be finite, got {volts!r}")
        o = self.options
        ref = reg.DAREF_NAMES[o.ao_reference]
        gain, offset = _cal(o.ao_calibration, channel)
        code = reg.ao_v_to_code((volts - offset) / gain, reg.ao_full_scale_v(ref, o.ao_external_ref_v))
        card.write_ao_single(channel, code, ref)
        return code

    def io_report(self, exchanges: int = 2000) -> dict:
        """Register accesses per loop cycle and the time of one A/D read + D/A write, measured
        now on the open driver holding its outputs at 0 V (for ``stagehil bench loop``)."""
        card = self._require_registers()
        ai = np.zeros(len(self._codes))
        ao = np.zeros(len(self._ao_scale))
        counted = TracingPort(card.port)
        plain, card.port = card.port, counted
        try:
            self.read(ai)
            self.write(ao)
        finally:
            card.port = plain
        polls = sum(1 for a in counted.accesses if a.op == "r" and a.offset == reg.R_STATUS)
        times_ns = []
        clock = time.perf_counter_ns
        for _ in range(exchanges):
            t0 = clock()
            self.read(ai)
            self.write(ao)
            times_ns.append(clock() - t0)
        self.safe_state()
        times_ns.sort()
        n = len(times_ns)
        return {
            "backend": self.options.backend,
            "accesses_per_cycle": len(counted.accesses),
            "status_polls_per_cycle": polls,
            "sequence": [a.as_dict() for a in counted.accesses],
            "exchange_us": {"p50": statistics.median(times_ns) / 1e3, "p99": times_ns[min(n - 1, int(0.99 * n))] / 1e3,
                            "max": times_ns[-1] / 1e3, "n": n},
        }

    @property
    def emulator(self):
        """The emulated card while open on ``backend = "emulated"`` (tests inject faults through it)."""
        return self._emulator

    # -- internals -------------------------------------------------------------------------------

    def _require_registers(self) -> RegisterCard:
        card = self._card
        if card is None:
            raise DriverStateError("the PCI-1710 is not open; call open() first")
        if not isinstance(card, RegisterCard):
            raise ConfigError("backend = \"comedi\" gives no register access (the kernel's driver does the sequences)")
        return card

    def _ai_range(self) -> reg.AiRange:
        lo, hi = self.options.ai_range_v
        try:
            return reg.find_ai_range(self._board, lo, hi)
        except LookupError as exc:
            raise ConfigError(f"driver.options.ai_range_v: {exc}") from None

    def _check_inputs(self, channels) -> tuple[int, ...]:
        diff = self.options.ai_differential
        legend = "0, 2, ..., 14 (differential pairs)" if diff else "0..15"
        try:
            chans = tuple(channels)
        except TypeError:
            raise ConfigError(f"AI channels must be a sequence of channel numbers, got {channels!r}") from None
        if not chans:
            raise ConfigError("open at least one AI channel")
        for c in chans:
            if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or not 0 <= c <= 15 or (diff and c % 2):
                raise ConfigError(f"AI channel {c!r} does not exist: the PCI-1710 has AI {legend}; check the [io] section")
        step = 2 if diff else 1
        if any(b - a != step for a, b in zip(chans, chans[1:])):
            raise ConfigError(
                f"AI channels {list(chans)}: the card's MUX scans a contiguous ascending run (e.g. 0, 1, 2); "
                "open such a run"
            )
        return tuple(int(c) for c in chans)


def _check_outputs(channels) -> tuple[int, ...]:
    try:
        chans = tuple(channels)
    except TypeError:
        raise ConfigError(f"AO channels must be a sequence of channel numbers, got {channels!r}") from None
    for c in chans:
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c not in (0, 1):
            raise ConfigError(f"AO channel {c!r} does not exist: the PCI-1710 has AO 0 and 1; check the [io] section")
    if len(set(chans)) != len(chans):
        raise ConfigError(f"AO channels {list(chans)} name a channel twice; each may be opened once")
    return tuple(int(c) for c in chans)


def _cal(table: dict[int, ChannelCalibration], channel: int) -> tuple[float, float]:
    c = table.get(channel, _IDENTITY)
    return c.gain, c.offset_v
