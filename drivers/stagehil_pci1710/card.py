"""The card's register sequences, once, over any :class:`~stagehil_pci1710.ports.Port`.

Two kinds of operation:

- the fact sheet's sequences exactly as the kernel's comedi driver does them: the reset at
  attach (:meth:`RegisterCard.reset`), one software-triggered A/D read
  (:meth:`RegisterCard.read_ai_single`) and one D/A write (:meth:`RegisterCard.write_ao_single`).
  ``stagehil daq trace`` runs these, and the conformance tests compare them access by access;
- the loop's per-cycle path. The single read's steps 1-3 (software trigger on, FIFO and
  interrupt cleared, MUX and range) and step 5 (trigger off) do not change from one cycle to
  the next, so :meth:`RegisterCard.configure_scan` does them once at open and
  :meth:`RegisterCard.read_scan` is step 4 alone: trigger, poll the status until the FIFO is
  not empty, read the data word, check its channel bits. The D/A reference is set at open,
  so a cycle's D/A write is the data register alone. A cycle with one input and one output
  is then 4 accesses (trigger, status, data, D/A) plus the status polls while the conversion
  runs (up to 10 us on the card).

A conversion that times out, a FIFO overrun or a sample from the wrong channel raises its
typed error and marks the scan for a resynchronisation (FIFO cleared, MUX rewritten) at the
start of the next read (the scan set up again), so one bad sample never shifts the channels of
the next cycle.
"""

from __future__ import annotations

import time

from stagehil_pci1710 import registers as reg
from stagehil_pci1710.errors import ChannelMismatch, ConversionTimeout, FifoOverrun
from stagehil_pci1710.ports import Port


class RegisterCard:
    """A PCI-1710 driven register by register through ``port``.

    Holds the shadows of the write-only registers the sequences modify (control, D/A
    reference, digital outputs), as the kernel driver does.
    """

    def __init__(self, port: Port, *, conversion_timeout_s: float, clock=time.perf_counter) -> None:
        self.port = port
        self.conversion_timeout_s = conversion_timeout_s
        self._clock = clock
        self.control = 0
        self.daref = 0
        self.do_bits = 0
        self._scan: tuple[int, ...] = ()
        self._scan_word = 0
        self._resync = False

    # -- the fact sheet's sequences ------------------------------------------------------------

    def reset(self) -> None:
        """The reset at attach: 8254 counters to mode 0, triggers and IRQ off, FIFO and interrupt
        cleared, D/A reference 0 (0..5 V) and both D/A codes 0 (0 V), digital outputs 0."""
        w = self.port.write
        for counter in range(3):
            w(reg.W_COUNTER_CONTROL, 2, reg.counter_mode0_word(counter))
        self.control = 0
        w(reg.W_CONTROL, 2, 0)
        w(reg.W_CLRFIFO, 1, 0)
        w(reg.W_CLRINT, 1, 0)
        self.daref = 0
        w(reg.W_DAREF, 1, 0)
        w(reg.W_DA0, 2, 0)
        w(reg.W_DA1, 2, 0)
        self.do_bits = 0
        w(reg.W_DO, 2, 0)
        self._scan = ()

    def read_ai_single(self, channel: int, range_bits: int) -> int:
        """One software-triggered A/D read of ``channel`` with ``range_bits`` (range register):
        the sample code 0..4095. Leaves the software trigger off, as the sequence ends; a scan
        set up by :meth:`configure_scan` is set up again at the next :meth:`read_scan`."""
        w = self.port.write
        self.control |= reg.CONTROL_SOFTWARE_TRIGGER
        w(reg.W_CONTROL, 2, self.control)
        w(reg.W_CLRFIFO, 1, 0)
        w(reg.W_CLRINT, 1, 0)
        mux = reg.mux_word(channel, channel)
        w(reg.W_MUX, 2, mux)
        w(reg.W_RANGE, 2, range_bits)
        w(reg.W_MUX, 2, mux)
        try:
            w(reg.W_SOFTTRG, 2, 0)
            return self._await_sample(channel)
        finally:
            self.control &= ~reg.CONTROL_SOFTWARE_TRIGGER
            w(reg.W_CONTROL, 2, self.control)
            w(reg.W_CLRFIFO, 1, 0)
            w(reg.W_CLRINT, 1, 0)
            self._resync = bool(self._scan)  # the MUX and the trigger enable changed under the scan

    def write_ao_single(self, channel: int, code: int, reference: int) -> None:
        """One D/A write: the channel's reference bits into the shadow, the shadow to 0x0E, the
        code to the channel's data register."""
        self.daref = (self.daref & ~reg.daref_mask(channel)) | reg.daref_bits(channel, reference)
        self.port.write(reg.W_DAREF, 2, self.daref)
        self.port.write(reg.da_register(channel), 2, code)

    # -- the loop's path -------------------------------------------------------------------------

    def configure(self, ai_channels: tuple[int, ...], ai_ranges: tuple[reg.AiRange, ...], differential: bool,
                  ao_channels: tuple[int, ...], ao_reference: int) -> None:
        """At open, after :meth:`reset`: each output's reference set (its code still 0: 0 V),
        then the input scan (:meth:`configure_scan`)."""
        for channel in ao_channels:
            self.write_ao_single(channel, 0, ao_reference)
        diff = reg.RANGE_DIFFERENTIAL if differential else 0
        self.configure_scan(ai_channels, tuple(r.bits | diff for r in ai_ranges))

    def configure_scan(self, channels: tuple[int, ...], range_bits: tuple[int, ...]) -> None:
        """Steps 1-3 of the single read, once, for a contiguous run of ``channels``: software
        trigger on, FIFO and interrupt cleared, each channel's range stored (MUX on that channel
        alone while its range is written, as Advantech advises), then the MUX on the whole run."""
        w = self.port.write
        self.control |= reg.CONTROL_SOFTWARE_TRIGGER
        w(reg.W_CONTROL, 2, self.control)
        w(reg.W_CLRFIFO, 1, 0)
        w(reg.W_CLRINT, 1, 0)
        for channel, bits in zip(channels, range_bits):
            w(reg.W_MUX, 2, reg.mux_word(channel, channel))
            w(reg.W_RANGE, 2, bits)
        self._scan_word = reg.mux_word(channels[0], channels[-1])
        w(reg.W_MUX, 2, self._scan_word)
        self._scan = tuple(channels)
        self._scan_ranges = tuple(range_bits)
        self._resync = False

    def read_scan(self, codes: list[int]) -> None:
        """One conversion per scanned channel, in scan order, into ``codes``."""
        if self._resync:
            self._resynchronise()
        w = self.port.write
        for i, channel in enumerate(self._scan):
            w(reg.W_SOFTTRG, 2, 0)
            codes[i] = self._await_sample(channel)

    def write_ao(self, channel: int, code: int) -> None:
        """The D/A code alone (its reference was set at open)."""
        self.port.write(reg.da_register(channel), 2, code)

    def read_di(self) -> int:
        return self.port.read(reg.R_DI, 2)

    def write_do(self, bits: int) -> None:
        self.do_bits = bits
        self.port.write(reg.W_DO, 2, bits)

    def stop_scan(self) -> None:
        """Step 5 of the single read: software trigger off, FIFO and interrupt cleared."""
        w = self.port.write
        self.control &= ~reg.CONTROL_SOFTWARE_TRIGGER
        w(reg.W_CONTROL, 2, self.control)
        w(reg.W_CLRFIFO, 1, 0)
        w(reg.W_CLRINT, 1, 0)
        self._scan = ()

    def close(self) -> None:
        self.port.close()

    # -- internals -------------------------------------------------------------------------------

    def _await_sample(self, channel: int) -> int:
        """Poll the status until the FIFO holds a sample (or the timeout), check it, return it."""
        read = self.port.read
        status = read(reg.R_STATUS, 2)
        if status & reg.STATUS_FIFO_EMPTY:
            deadline = self._clock() + self.conversion_timeout_s
            while True:
                status = read(reg.R_STATUS, 2)
                if not status & reg.STATUS_FIFO_EMPTY:
                    break
                if self._clock() > deadline:
                    # once more after the deadline: a process preempted between its last poll and
                    # the clock would otherwise call a finished conversion a timeout
                    status = read(reg.R_STATUS, 2)
                    if not status & reg.STATUS_FIFO_EMPTY:
                        break
                    self._resync = True
                    raise ConversionTimeout(
                        f"A/D conversion of channel {channel} not finished after "
                        f"{self.conversion_timeout_s * 1e6:.0f} us (FIFO still empty, status {status:#06x}): "
                        "is the software trigger enabled, is the card powered and the range register written?"
                    )
        if status & reg.STATUS_FIFO_FULL:
            self._resync = True
            raise FifoOverrun(
                f"A/D FIFO full (status {status:#06x}): samples were lost; something else is triggering "
                "conversions (pacer or external trigger enabled?)"
            )
        word = read(reg.R_AD_DATA, 2)
        if word >> 12 != channel:
            self._resync = True
            raise ChannelMismatch(
                f"A/D data dropout: the sample came from channel {word >> 12}, expected {channel} "
                f"(data word {word:#06x}); the scan is set up again at the next read"
            )
        return word & reg.TOP_CODE

    def _resynchronise(self) -> None:
        """After an error: the whole scan set up again (trigger enable, FIFO and interrupt
        cleared, ranges, MUX at the first channel). The control register is write-only, so
        whatever changed it is not seen; writing it again costs nothing in an error path."""
        self.configure_scan(self._scan, self._scan_ranges)
