"""Register access: the small ``Port`` interface and its backends.

A port does 1- and 2-byte reads and writes at offsets of the card's 32-byte I/O BAR and
nothing else: the sequences (what to write where, in which order) live in
:mod:`stagehil_pci1710.card`, once, for every backend that gives register access.

- :class:`SysfsPort`: the I/O BAR through ``/sys/bus/pci/devices/<BDF>/resource2``, one
  ``os.pread``/``os.pwrite`` of exactly the access width per access (the kernel turns each
  into one ``inb``/``inw``/``outb``/``outw``), the device found by its PCI ID or given by address.
- :class:`stagehil_pci1710.emulator.EmulatedPci1710`: a register-level model of the card.
- :class:`TracingPort`: wraps either and records every access, for ``stagehil daq trace``
  and the conformance tests.

(The comedi backend is not a port: the kernel's adv_pci1710 driver owns the registers
there, and :mod:`stagehil_pci1710.comedi_card` goes through comedilib's calls instead.)
"""

from __future__ import annotations

import errno
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from stagehil_pci1710.errors import CardUnavailableError, RegisterAccessError
from stagehil_pci1710.registers import BAR_SIZE, DEVICE_PCI1710, HG_SUBSYSTEM_DEVICES, VENDOR_ADVANTECH

SYSFS_PCI_DEVICES = "/sys/bus/pci/devices"
IORESOURCE_IO = 0x100  # the flag of an I/O-port BAR in the sysfs `resource` file


class Port(Protocol):
    """Register access to the card's I/O BAR. ``width`` is 1 or 2 bytes, little-endian."""

    def read(self, offset: int, width: int) -> int: ...

    def write(self, offset: int, width: int, value: int) -> None: ...

    def close(self) -> None: ...


@dataclass(frozen=True, slots=True)
class Access:
    """One register access as ``stagehil daq trace`` prints it."""

    op: str  # "r" or "w"
    offset: int
    width: int
    value: int

    def as_dict(self) -> dict:
        return {"op": self.op, "offset": self.offset, "width": self.width, "value": self.value}


class TracingPort:
    """A port that records every access to ``accesses`` (in order) and passes it on."""

    def __init__(self, inner: Port) -> None:
        self.inner = inner
        self.accesses: list[Access] = []

    def read(self, offset: int, width: int) -> int:
        value = self.inner.read(offset, width)
        self.accesses.append(Access("r", offset, width, value))
        return value

    def write(self, offset: int, width: int, value: int) -> None:
        self.inner.write(offset, width, value)
        self.accesses.append(Access("w", offset, width, value))

    def close(self) -> None:
        self.inner.close()


# ---------------------------------------------------------------------------------------------
# sysfs


@dataclass(frozen=True, slots=True)
class PciDevice:
    """A PCI-1710 found under sysfs."""

    address: str  # domain:bus:device.function, e.g. 0000:05:00.0
    path: Path
    board: str  # "pci1710" or "pci1710hg" (from the subsystem device ID)


def _hex_file(path: Path) -> int | None:
    try:
        return int(path.read_text().strip(), 16)
    except (OSError, ValueError):
        return None


def _board_of(path: Path) -> str:
    return "pci1710hg" if _hex_file(path / "subsystem_device") in HG_SUBSYSTEM_DEVICES else "pci1710"


def find_card(sysfs_root: str = SYSFS_PCI_DEVICES, address: str | None = None) -> PciDevice:
    """The PCI-1710 at ``address``, or the only one present; ``CardUnavailableError`` otherwise.

    Reads sysfs attribute files only (vendor, device, subsystem_device): no register access.
    """
    root = Path(sysfs_root)
    if address is not None:
        path = root / address
        if not path.is_dir():
            raise CardUnavailableError(
                f"no PCI device {address} (no {path}); list the Advantech cards with `lspci -D -d 13fe:` "
                "and set [driver.options] address to one of them"
            )
        ids = (_hex_file(path / "vendor"), _hex_file(path / "device"))
        if ids != (VENDOR_ADVANTECH, DEVICE_PCI1710):
            got = ":".join("????" if i is None else f"{i:04x}" for i in ids)
            raise CardUnavailableError(
                f"PCI device {address} is {got}, not a PCI-1710 (13fe:1710); check [driver.options] address "
                "against `lspci -D -d 13fe:1710`"
            )
        return PciDevice(address, path, _board_of(path))
    try:
        entries = sorted(root.iterdir())
    except OSError as exc:
        raise CardUnavailableError(f"cannot list PCI devices in {root}: {exc.strerror}; is sysfs mounted?") from None
    found = [p for p in entries
             if (_hex_file(p / "vendor"), _hex_file(p / "device")) == (VENDOR_ADVANTECH, DEVICE_PCI1710)]
    if not found:
        raise CardUnavailableError(
            f"no PCI-1710 (PCI ID 13fe:1710) in {root}: is the card seated and seen by the kernel "
            "(`lspci -d 13fe:1710`)? Without the card, use backend = \"emulated\""
        )
    if len(found) > 1:
        names = ", ".join(p.name for p in found)
        raise CardUnavailableError(f"several PCI-1710 cards ({names}): set [driver.options] address to the one this stage uses")
    return PciDevice(found[0].name, found[0], _board_of(found[0]))


class SysfsPort:
    """The card's I/O BAR through sysfs ``resource2``: every access one pread/pwrite of exactly
    its width at file offset = register offset.

    Opening checks, in order, and says what to do for each: the device exists and is a
    PCI-1710, BAR2 is an I/O BAR of 32 bytes, the device is enabled, the file can be opened
    read-write (root only by default: mode 0600), and one status read goes through (a kernel
    in lockdown refuses it). Nothing is written at open; the card's reset is the driver's.
    """

    def __init__(self, device: PciDevice) -> None:
        self.device = device
        self._fd = -1
        path = device.path
        res = path / "resource2"
        if not res.exists():
            raise CardUnavailableError(f"{res} does not exist: this kernel exposes no BAR2 for {device.address}")
        self._check_bar(path)
        enable = _hex_file(path / "enable")
        if enable == 0:
            raise CardUnavailableError(
                f"PCI device {device.address} is not enabled (no kernel driver bound): as root, "
                f"`echo 1 > {path / 'enable'}` (the systemd drop-in systemd/pci1710.conf.example does it at start)"
            )
        try:
            self._fd = os.open(res, os.O_RDWR | os.O_CLOEXEC)
        except PermissionError:
            raise CardUnavailableError(
                f"no permission to open {res} read-write (it is root's, mode 0600, re-created at every boot): "
                "run as root, or let the service's group have it at each start (systemd/pci1710.conf.example, "
                "docs/hardware.md \"Permissions\")"
            ) from None
        except OSError as exc:
            raise CardUnavailableError(f"cannot open {res}: {exc.strerror}") from None
        try:
            self.read(0x06, 2)  # the status register: harmless to read, and proves access works
        except RegisterAccessError:
            self.close()
            raise

    @staticmethod
    def _check_bar(path: Path) -> None:
        try:
            line = (path / "resource").read_text().splitlines()[2].split()
            start, end, flags = (int(x, 16) for x in line[:3])
        except (OSError, IndexError, ValueError):
            return  # no resource table to check against: the open and the probe read still do
        if not flags & IORESOURCE_IO:
            raise CardUnavailableError(f"BAR2 of {path.name} is not an I/O-port BAR (flags {flags:#x}): not a PCI-1710?")
        if end - start + 1 < BAR_SIZE:
            raise CardUnavailableError(f"BAR2 of {path.name} is {end - start + 1} bytes, a PCI-1710's is {BAR_SIZE}")

    def read(self, offset: int, width: int) -> int:
        try:
            data = os.pread(self._fd, width, offset)
        except OSError as exc:
            raise _access_error("read", offset, width, exc) from None
        if len(data) != width:
            raise RegisterAccessError(f"short read at {offset:#04x}: {len(data)} of {width} bytes")
        return int.from_bytes(data, "little")

    def write(self, offset: int, width: int, value: int) -> None:
        try:
            n = os.pwrite(self._fd, value.to_bytes(width, "little"), offset)
        except OSError as exc:
            raise _access_error("write", offset, width, exc) from None
        if n != width:
            raise RegisterAccessError(f"short write at {offset:#04x}: {n} of {width} bytes")

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _access_error(op: str, offset: int, width: int, exc: OSError) -> Exception:
    if exc.errno == errno.EPERM:
        return CardUnavailableError(
            f"the kernel refused a {width}-byte register {op} at {offset:#04x} (EPERM): kernel lockdown "
            "(`cat /sys/kernel/security/lockdown`, Secure Boot) forbids user-space I/O-port access; "
            "use backend = \"comedi\" with the kernel's adv_pci1710 driver"
        )
    if exc.errno == errno.EROFS:
        return CardUnavailableError(
            f"register {op} at {offset:#04x}: /sys is read-only here (systemd's ProtectKernelTunables=yes); "
            "the PCI-1710 drop-in sets it to no (docs/hardware.md)"
        )
    return RegisterAccessError(f"{width}-byte register {op} at {offset:#04x} failed: {exc.strerror}")
