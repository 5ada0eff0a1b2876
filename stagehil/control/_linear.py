"""The straight line through a KP model's major loop: what a controller without hysteresis sees."""

from __future__ import annotations

import numpy as np

from stagehil.numerics.hysteresis import KPModel


def major_loop(model: KPModel, points: int = 101) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u, ascending, descending)``: the major loop's branches at ``points`` inputs, from a
    copy of the model driven over full strokes first (the model itself is not touched)."""
    probe = model.copy()
    op = probe.operator
    grid = np.linspace(op.u_min, op.u_max, points)
    probe.run([op.u_min, op.u_max, op.u_min])
    ascending = probe.run(grid)
    descending = probe.run(grid[::-1])[::-1]
    return grid, ascending, descending


def major_loop_line(model: KPModel) -> tuple[float, float]:
    """``(gain_um_per_v, offset_um)``: least-squares line through the middle of the major loop,
    the mean of its ascending and descending branches."""
    grid, ascending, descending = major_loop(model)
    gain, offset = np.polyfit(grid, 0.5 * (ascending + descending), 1)
    return float(gain), float(offset)
