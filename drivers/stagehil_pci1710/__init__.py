"""stagehil_pci1710: the Advantech PCI-1710 multifunction card, at register level.

Registered as ``pci1710`` in the ``stagehil.drivers`` entry-point group. Layout:

- ``registers``: the register map, the ranges, the code <-> volt convention (no I/O);
- ``ports``: the ``Port`` interface (1- and 2-byte register access), the sysfs backend and
  the tracing wrapper;
- ``card``: the register sequences (reset, A/D read, D/A write, the loop's scan), once, for
  every port;
- ``comedi_card``: the same operations through the kernel's comedi driver;
- ``emulator``: a register-level model of the card with the simulated stage behind its pins;
- ``options``, ``driver``: ``[driver.options]`` and ``Pci1710Driver`` (the ``DaqDriver``).
"""

from stagehil_pci1710.driver import Pci1710Driver
from stagehil_pci1710.options import Pci1710Options

__all__ = ["Pci1710Driver", "Pci1710Options"]
