"""stagehil_mdt69x: the Thorlabs MDT693B / MDT694B piezo amplifier over USB serial, and its simulator.

Registered as ``mdt69x`` in the ``stagehil.amplifiers`` entry-point group. ``Mdt69xAmplifier``
is the driver (pyserial; ``Mdt69xOptions`` its ``[amplifier.options]``), ``SimulatedMdt69x``
a unit that speaks the same protocol on a pseudo-terminal (``stagehil sim-amplifier``), and
``protocol`` the protocol's rules as plain functions over bytes. See docs/amplifier.md.
"""

from stagehil_mdt69x.driver import Mdt69xAmplifier
from stagehil_mdt69x.options import Mdt69xOptions
from stagehil_mdt69x.simulator import DeviceModel, SimulatedMdt69x

__all__ = ["Mdt69xAmplifier", "Mdt69xOptions", "SimulatedMdt69x", "DeviceModel"]
