"""A register-level model of the PCI-1710, with the simulated stage wired behind its pins.

It is a :class:`~stagehil_pci1710.ports.Port`: the driver talks to it exactly as to the real
card through sysfs, one 1- or 2-byte access at a time, and the same
:class:`~stagehil_pci1710.card.RegisterCard` sequences run on both. What it models:

- **A/D**: a conversion starts on a write to 0x00 only while the software trigger is enabled
  (control bit 0), converts the channel the MUX scan is at (then the scan advances from start
  to stop and wraps), quantises that channel's pin voltage in the range stored for it (the
  range register applies to the channels the MUX selects when it is written), and lands in
  the 4096-sample FIFO ``conversion_s`` later (wall clock: the status polls see the FIFO
  empty until then). Data words carry the channel in bits 15..12. A full FIFO sets the
  overrun bit and loses samples. Status: bit 8 FIFO empty, 9 half full, 10 full, 11 IRQ;
  its low byte reads back the control bits (as the 2013 driver documents).
- **D/A**: 12-bit codes on a 0..5 V, 0..10 V or external reference per channel (0x0E), the
  output held until the next write; a code above 4095 is refused.
- **Digital I/O**: the outputs' register (write-only; readable here as ``do_bits`` for tests)
  and the inputs' lines, ``di_lines`` (0 unless a test sets them: an e-stop pressed).
- **8254**: control words stored (the driver only ever puts the counters in mode 0).
- Accesses the card does not have (an unknown offset, a width it does not decode, a read of
  a write-only register) raise :class:`~stagehil_pci1710.errors.RegisterAccessError`: on the
  real card they would be silent nonsense, here they are a driver bug caught.
- **Faults** (:class:`EmulatorFaults`, changeable while running): conversions that never
  finish, samples with the wrong channel bits, the FIFO-full bit, a stuck input.

Behind the pins, :class:`StagePins`: the simulated stage (``stagehil_sim``) with converters
finer than the card's (24 bits), so the card's own 12-bit converters are what quantises. AO 0
drives the amplifier, AI 0 is the position sensor, AI 1 the amplifier monitor, other inputs
read 0 V. The stage is a sampled system: it advances one loop period at each conversion of
AI 0 (once per cycle in the loop), exactly as the simulated driver advances at each ``read``.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from stagehil_pci1710 import registers as reg
from stagehil_pci1710.errors import RegisterAccessError

#: Offsets and the widths the card decodes there, for reads and for writes.
READABLE = {reg.R_AD_DATA: (2,), reg.R_STATUS: (2,), reg.R_DI: (2,), **{o: (2,) for o in reg.COUNTER}}
WRITABLE = {
    reg.W_SOFTTRG: (2,), reg.W_RANGE: (2,), reg.W_MUX: (2,), reg.W_CONTROL: (2,),
    reg.W_CLRINT: (1,), reg.W_CLRFIFO: (1,), reg.W_DA0: (2,), reg.W_DA1: (2,), reg.W_DAREF: (1, 2),
    reg.W_DO: (2,), **{o: (2,) for o in reg.COUNTER}, reg.W_COUNTER_CONTROL: (2,),
}


@dataclass
class EmulatorFaults:
    """Faults the emulated card shows; a test may change them while the driver runs."""

    no_conversion: bool = False  # triggers start nothing: every read times out
    wrong_channel_every: int = 0  # every Nth sample carries the next channel's number (0: never)
    fifo_full: bool = False  # the overrun bit is set
    stuck_code: int | None = None  # every conversion gives this code (a dead input stage)


class StagePins:
    """The simulated stage behind the card's pins (AO 0 -> amplifier, AI 0 <- sensor, AI 1 <-
    amplifier monitor), advanced one ``period_s`` per conversion of AI 0."""

    def __init__(self, stage_options, period_s: float) -> None:
        from stagehil_sim import SimDriver, SimOptions

        opts = SimOptions.model_validate({**stage_options.model_dump(), "dac_bits": 24, "adc_bits": 24})
        self.stage = SimDriver(opts)
        self.stage.open(period_s, (0,), (0, 1))
        self._ai = np.zeros(1)
        self._ao = np.zeros(2)
        self._monitor_per_v = 1.0 / opts.amplifier_gain

    def ai_v(self, channel: int) -> float:
        if channel == 0:
            self.stage.read(self._ai)
            return float(self._ai[0])
        return self.stage.piezo_v * self._monitor_per_v if channel == 1 else 0.0

    def ao_v(self, channel: int, volts: float) -> None:
        self._ao[channel] = volts
        self.stage.write(self._ao)

    def close(self) -> None:
        self.stage.close()


class EmulatedPci1710:
    """The card's registers (see the module docstring); ``pins`` is what its connector drives."""

    def __init__(self, pins, *, board: str = "pci1710", conversion_s: float = 10e-6, external_ref_v: float = 10.0,
                 faults: EmulatorFaults | None = None, clock=time.perf_counter) -> None:
        self.pins = pins
        self.board = board
        self.conversion_s = conversion_s
        self.external_ref_v = external_ref_v
        self.faults = faults or EmulatorFaults()
        self._clock = clock
        self.di_lines = 0
        self.do_bits = 0
        self.control = 0
        self.mux_start = self.mux_stop = self.scan_channel = 0
        self.ranges = [0] * reg.AI_CHANNELS_SINGLE_ENDED
        self.fifo: deque[int] = deque()
        self._pending: deque[tuple[float, int]] = deque()
        self.overrun = False
        self.irq = False
        self.da_codes = [0, 0]
        self.daref = 0
        self.counter_control: list[int | None] = [None, None, None]
        self.conversions = 0
        self.closed = False

    # -- Port ------------------------------------------------------------------------------------

    def read(self, offset: int, width: int) -> int:
        self._check(READABLE, "read", offset, width)
        if offset == reg.R_STATUS:
            return self._status()
        if offset == reg.R_AD_DATA:
            self._land()
            return self.fifo.popleft() if self.fifo else 0
        if offset == reg.R_DI:
            return self.di_lines & 0xFFFF
        return 0  # a counter's count: the driver never runs them

    def write(self, offset: int, width: int, value: int) -> None:
        self._check(WRITABLE, "write", offset, width)
        if not 0 <= value < 1 << (8 * width):
            raise RegisterAccessError(f"value {value} does not fit a {width}-byte write at {offset:#04x}")
        if offset == reg.W_SOFTTRG:
            if self.control & reg.CONTROL_SOFTWARE_TRIGGER and not self.faults.no_conversion:
                self._convert()
        elif offset == reg.W_CONTROL:
            self.control = value
        elif offset == reg.W_MUX:
            self.mux_start, self.mux_stop = value & 0xFF, value >> 8
            self.scan_channel = self.mux_start
        elif offset == reg.W_RANGE:
            for channel in self._mux_run():
                self.ranges[channel] = value
        elif offset == reg.W_CLRFIFO:
            self.fifo.clear()
            self.overrun = False
        elif offset == reg.W_CLRINT:
            self.irq = False
        elif offset in (reg.W_DA0, reg.W_DA1):
            if value > reg.TOP_CODE:
                raise RegisterAccessError(f"D/A code {value} at {offset:#04x}: the D/A is 12-bit, codes 0..4095")
            channel = (offset - reg.W_DA0) // 2
            self.da_codes[channel] = value
            self._drive(channel)
        elif offset == reg.W_DAREF:
            self.daref = value & 0xF
            self._drive(0)
            self._drive(1)
        elif offset == reg.W_DO:
            self.do_bits = value
        elif offset == reg.W_COUNTER_CONTROL:
            counter = value >> 6
            if counter < 3:
                self.counter_control[counter] = value

    def close(self) -> None:
        self.closed = True
        self.pins.close()

    # -- what the pins see -----------------------------------------------------------------------

    def ao_v(self, channel: int) -> float:
        """The voltage D/A ``channel`` holds now."""
        ref = (self.daref >> (2 * channel)) & 0x3
        return reg.ao_code_to_v(self.da_codes[channel], reg.ao_full_scale_v(ref, self.external_ref_v))

    # -- internals -------------------------------------------------------------------------------

    def _check(self, table: dict, op: str, offset: int, width: int) -> None:
        widths = table.get(offset)
        if widths is None or width not in widths:
            what = "no such register" if widths is None else f"decodes {widths} bytes"
            raise RegisterAccessError(f"the PCI-1710 has no {width}-byte {op} at {offset:#04x} ({what})")

    def _mux_run(self) -> range:
        return range(self.mux_start, self.mux_stop + 1) if self.mux_start <= self.mux_stop else range(self.mux_start, self.mux_start + 1)

    def _convert(self) -> None:
        channel = self.scan_channel
        self.scan_channel = self.mux_start if channel >= self.mux_stop else channel + 1
        rng = reg.ai_range_of_bits(self.board, self.ranges[channel]) or reg.AI_RANGES[self.board][0]
        volts = self.pins.ai_v(channel)
        code = reg.v_to_ai_code(volts, rng.lo_v, rng.hi_v)
        f = self.faults
        if f.stuck_code is not None:
            code = f.stuck_code
        self.conversions += 1
        tag = channel
        if f.wrong_channel_every and self.conversions % f.wrong_channel_every == 0:
            tag = (channel + 1) & 0xF
        self._pending.append((self._clock() + self.conversion_s, (tag << 12) | code))

    def _land(self) -> None:
        """Conversions whose time has come into the FIFO."""
        pending = self._pending
        if not pending:
            return
        now = self._clock()
        while pending and pending[0][0] <= now:
            word = pending.popleft()[1]
            if len(self.fifo) >= reg.FIFO_SAMPLES:
                self.overrun = True
            else:
                self.fifo.append(word)
                if self.control & reg.CONTROL_IRQ_ENABLE:
                    self.irq = True

    def _status(self) -> int:
        self._land()
        n = len(self.fifo)
        status = self.control & 0xFF
        if n == 0:
            status |= reg.STATUS_FIFO_EMPTY
        if n >= reg.FIFO_SAMPLES // 2:
            status |= reg.STATUS_FIFO_HALF
        if self.overrun or self.faults.fifo_full:
            status |= reg.STATUS_FIFO_FULL
        if self.irq:
            status |= reg.STATUS_IRQ
        return status

    def _drive(self, channel: int) -> None:
        self.pins.ao_v(channel, self.ao_v(channel))
