"""stagehil: hardware-in-the-loop control of piezoelectric nano-positioning stages.

The numeric core (``hysteresis``, ``plant``, ``excitation``, ``reference``, ``metrics``,
``control``) is plain functions and small classes over numpy and does no I/O. Around it, in
layers: the loop (``loop``, ``cycle``, ``safety``, and ``daq``, the driver protocol), the wire
(``protocol``, ``client``), the daemon (``daemon``), the offline tools (``identify``,
``simulate``, ``tune``, ``reproduce``, ``record``, ``report``, ``benchloop``) and the shell
(``cli``, ``systemd``, and ``config`` and ``log``, which the loop uses too). What each layer
may import is written down, and checked, in ``tests/test_layers.py``.
"""

__version__ = "0.1.0"
