"""stagehil_sim: the simulated piezo stage, a first-class stagehil DAQ driver.

Registered as ``sim`` in the ``stagehil.drivers`` entry-point group. ``SimDriver`` wraps the
converters, amplifier and sensor around ``StagePhysics`` (Preisach or Bouc-Wen hysteresis,
log creep, mechanical resonance); ``SimOptions`` is its ``[driver.options]`` table.
"""

from stagehil_sim.driver import SimDriver
from stagehil_sim.options import SimOptions
from stagehil_sim.physics import StagePhysics

__all__ = ["SimDriver", "SimOptions", "StagePhysics"]
