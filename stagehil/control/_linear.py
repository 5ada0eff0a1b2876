"""The straight line through a KP model's major loop: what a controller without hysteresis sees."""

from __future__ import annotations

import numpy as np

from stagehil.hysteresis import KPModel


def major_loop_line(model: KPModel) -> tuple[float, float]:
    """``(gain_um_per_v, offset_um)``: least-squares line through the middle of the major loop.

    A copy of the model is driven over full strokes; the middle of the loop is the mean of
    its ascending and descending branches.
    """
    probe = model.copy()
    op = probe.operator
    grid = np.linspace(op.u_min, op.u_max, 101)
    probe.run([op.u_min, op.u_max, op.u_min])
    ascending = probe.run(grid)
    descending = probe.run(grid[::-1])[::-1]
    gain, offset = np.polyfit(grid, 0.5 * (ascending + descending), 1)
    return float(gain), float(offset)
