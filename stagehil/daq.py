"""The public import path of the DAQ driver protocol, for third-party drivers and scripts.

It only re-exports :mod:`stagehil.runtime.daq`; stagehil and its own drivers import from there.
"""

from stagehil.runtime.daq import Capabilities, DaqDriver, available_drivers, create_driver, driver_class

__all__ = ["Capabilities", "DaqDriver", "available_drivers", "create_driver", "driver_class"]
