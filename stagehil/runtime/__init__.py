"""What runs a loop: the fixed-rate engine and its telemetry ring (``loop``), the cycle
(``cycle``), safety limits and the supervisor (``safety``), the DAQ driver protocol (``daq``),
the serial amplifier protocol (``amplifier``) and the one rig builder (``rig``). The daemon's
loop process, ``stagehil simulate``, ``bench loop`` and ``tune`` all run what this builds.
"""
