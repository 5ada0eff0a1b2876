"""The PCI-1710 driver's typed errors. Each says what happened and what to do about it."""

from __future__ import annotations

from stagehil.errors import DriverError, UnavailableError


class Pci1710Error(DriverError):
    """The card did something the driver cannot accept (a runtime failure of the hardware path)."""


class CardUnavailableError(Pci1710Error, UnavailableError):
    """The card cannot be reached at all: no such device, no permission, the kernel forbids it,
    or the backend's library is missing. Starting again cannot help until someone acts, so
    the daemon exits with the "do not restart" code; the message says what to do."""


class ConversionTimeout(Pci1710Error, TimeoutError):
    """An A/D conversion did not finish (FIFO still empty) within ``conversion_timeout_us``."""


class FifoOverrun(Pci1710Error):
    """The A/D FIFO ran full (status bit 10): samples were lost, the data stream is not trusted."""


class ChannelMismatch(Pci1710Error):
    """An A/D sample carried another channel's number in bits 15..12 (a dropout): the scan
    and the driver disagree about which input was converted."""


class HardwareEstop(Pci1710Error):
    """The e-stop digital input is asserted: the driver refuses to go on driving the outputs."""


class RegisterAccessError(Pci1710Error):
    """A register access the card does not have (an offset, a width, or a direction): a
    driver bug caught by the emulator, or a port backend that could not do the access."""
