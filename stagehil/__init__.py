"""stagehil: hardware-in-the-loop control of piezoelectric nano-positioning stages.

The numeric core (``hysteresis``, ``plant``, ``signals``, ``metrics``) is plain functions and
small classes over numpy and does no I/O. Drivers (``daq``), configuration (``config``) and
the command line (``cli``) sit around it.
"""

__version__ = "0.1.0"
