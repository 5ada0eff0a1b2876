"""The numeric core: plain functions and small classes over numpy, no I/O, no clock.

KP hysteresis (``hysteresis``, its compiled kernels ``_kpjit``), the second-order stage model
(``plant``), the measured dynamics (``dynamics``) and margins on them (``margins``), open-loop
signals (``excitation``), setpoint trajectories (``reference``), tracking metrics (``metrics``),
the stage model that holds them all (``stagemodel``) and the argument checks they share
(``validate``). It imports nothing of stagehil but ``errors`` and ``jit``.
"""
