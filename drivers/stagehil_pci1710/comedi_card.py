"""The card through the kernel's comedi driver (``adv_pci1710``) and comedilib.

Where the kernel driver is loaded it owns the registers (user-space register access beside
it would fight it over the card), so this backend is not a port: it makes comedilib's
single-sample calls (``comedi_data_read``, ``comedi_data_write``, ``comedi_dio_bitfield2``),
each of which the kernel turns into the same register sequences the fact sheet lists. The
A/D read, the D/A write and the reset are then the kernel's, and ``stagehil daq trace`` has
nothing to show (it says so).

comedilib's Python module is the SWIG binding Debian ships as ``python3-comedilib``
(``import comedi``); it is not on PyPI and is imported only when this backend opens.
Subdevices are found by type, ranges by their volts (``comedi_find_range``), so the
driver does not depend on the kernel's table order.
"""

from __future__ import annotations

import os
from typing import Any

from stagehil_pci1710.errors import CardUnavailableError, Pci1710Error
from stagehil_pci1710.registers import AiRange


def import_comedi() -> Any:
    """comedilib's Python module, or ``CardUnavailableError`` saying how to get it."""
    try:
        import comedi  # type: ignore[import-not-found]
    except ImportError:
        raise CardUnavailableError(
            "backend = \"comedi\" needs comedilib's Python module, which is not installed: on Debian/Ubuntu "
            "`apt install python3-comedilib libcomedi0` and create the venv with --system-site-packages "
            "(it is not on PyPI); or use backend = \"sysfs\" without the kernel driver"
        ) from None
    return comedi


class ComediCard:
    """The card-level operations of :class:`~stagehil_pci1710.card.RegisterCard`, made with comedilib."""

    def __init__(self, device: str, *, comedi_module: Any | None = None) -> None:
        c = self._c = comedi_module if comedi_module is not None else import_comedi()
        if not os.path.exists(device):
            raise CardUnavailableError(
                f"no {device}: load the kernel driver (`modprobe adv_pci1710`) and check `dmesg` for the card "
                "attaching, or set [driver.options] comedi_device"
            )
        if not os.access(device, os.R_OK | os.W_OK):
            raise CardUnavailableError(
                f"no permission on {device}: add the service's user to the device's group, or a udev rule "
                "(docs/hardware.md \"Permissions\"); under systemd also DeviceAllow= it in the drop-in"
            )
        self._dev = c.comedi_open(device)
        if not self._dev:
            raise CardUnavailableError(f"comedi_open({device}) failed: {self._error()}")
        try:
            self.board_name = c.comedi_get_board_name(self._dev)
            self._ai = self._subdevice(c.COMEDI_SUBD_AI, "analog input")
            self._ao = self._subdevice(c.COMEDI_SUBD_AO, "analog output")
            self._di = self._subdevice(c.COMEDI_SUBD_DI, "digital input")
            self._do = self._subdevice(c.COMEDI_SUBD_DO, "digital output")
        except BaseException:
            self.close()
            raise
        self.do_bits = 0
        self._scan: tuple[tuple[int, int, int], ...] = ()
        self._ao_range = [0, 0]

    def _error(self) -> str:
        c = self._c
        return str(c.comedi_strerror(c.comedi_errno()))

    def _subdevice(self, kind: int, what: str) -> int:
        index = self._c.comedi_find_subdevice_by_type(self._dev, kind, 0)
        if index < 0:
            raise CardUnavailableError(f"{self.board_name}: the comedi device has no {what} subdevice; is it a PCI-1710?")
        return index

    # -- the card-level operations ---------------------------------------------------------------

    def reset(self) -> None:
        """The kernel reset the card when it attached; here the outputs go to 0 V and the DO to 0."""
        self._ao_range = [0, 0]
        for channel in (0, 1):
            self._write(self._ao, channel, 0, 0)
        self.write_do(0)

    def configure(self, ai_channels: tuple[int, ...], ai_ranges: tuple[AiRange, ...], differential: bool,
                  ao_channels: tuple[int, ...], ao_reference: int) -> None:
        c = self._c
        aref = c.AREF_DIFF if differential else c.AREF_GROUND
        scan = []
        for channel, rng in zip(ai_channels, ai_ranges):
            index = c.comedi_find_range(self._dev, self._ai, channel, c.UNIT_volt, rng.lo_v, rng.hi_v)
            if index < 0:
                raise CardUnavailableError(f"{self.board_name}: comedi has no range {rng.label()} on AI {channel}")
            scan.append((channel, index, aref))
        self._scan = tuple(scan)
        for channel in ao_channels:  # the kernel's AO range index is the D/A reference setting itself
            self._ao_range[channel] = ao_reference
            self._write(self._ao, channel, ao_reference, 0)

    def read_scan(self, codes: list[int]) -> None:
        read = self._c.comedi_data_read
        for i, (channel, index, aref) in enumerate(self._scan):
            ret, value = read(self._dev, self._ai, channel, index, aref)
            if ret < 0:
                raise Pci1710Error(f"comedi_data_read of AI {channel} failed: {self._error()}")
            codes[i] = value

    def write_ao(self, channel: int, code: int) -> None:
        self._write(self._ao, channel, self._ao_range[channel], code)

    def read_di(self) -> int:
        ret, bits = self._c.comedi_dio_bitfield2(self._dev, self._di, 0, 0, 0)
        if ret < 0:
            raise Pci1710Error(f"reading the digital inputs failed: {self._error()}")
        return bits & 0xFFFF

    def write_do(self, bits: int) -> None:
        ret, _ = self._c.comedi_dio_bitfield2(self._dev, self._do, 0xFFFF, bits, 0)
        if ret < 0:
            raise Pci1710Error(f"writing the digital outputs failed: {self._error()}")
        self.do_bits = bits

    def stop_scan(self) -> None:
        self._scan = ()

    def close(self) -> None:
        if getattr(self, "_dev", None):
            self._c.comedi_close(self._dev)
            self._dev = None

    def _write(self, subdevice: int, channel: int, range_index: int, code: int) -> None:
        ret = self._c.comedi_data_write(self._dev, subdevice, channel, range_index, self._c.AREF_GROUND, code)
        if ret < 0:
            raise Pci1710Error(f"comedi_data_write of AO {channel} failed: {self._error()}")
