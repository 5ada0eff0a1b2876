"""Compiled per-sample kernels of the KP operator: the control loop's hot path.

One KP step over 171 kernels is about ten numpy calls of half a microsecond each; compiled
(numba), it is a fraction of one. These functions take plain arrays and floats, allocate
nothing, and are the only implementation of the per-sample recursion, the output for a
trial input and the exact inverse; ``stagehil.numerics.hysteresis`` wraps them with checks and
documents the mathematics. ``cache=True`` keeps the machine code between runs.

Packed layout
-------------
A compiled call pays for every array it is handed (about 0.1 us each to unbox), so a KP
model's arrays live in two flat buffers and the model-level kernels (``model_*``) take just
those: a float buffer ``fb`` of ``HEADER`` scalars followed by the regions named by
:func:`regions` (memory ``k``, thresholds ``alpha/a`` and ``beta/a``, weights, the inverse's
scratch), and an int buffer ``ib`` holding each kernel's falling-ramp cell and then its
rising-ramp cell. ``KPOperator`` and ``KPModel`` keep views into them, so the Python methods
and the fused controller kernels see one state.
"""

from __future__ import annotations

import numpy as np
from stagehil.jit import kernel


# Scalar slots at the head of the float buffer.
S_INV_A = 0  # 1 / a
S_U_MIN = 1
S_U_MAX = 2
S_SPACING = 3  # a
S_OFFSET = 4  # h0, the model's output with every kernel at 0
S_LAST = 5  # the last input applied (NaN: none since the last reset)
S_LEVELS = 6  # L
S_N = 7  # N, the number of kernels
HEADER = 8


@kernel(inline="always")
def regions(n):
    """Start offsets in the float buffer of a model with n kernels:
    ``(k, alpha/a, beta/a, weights, kinks, slopes, cell sums)``; each region is n long
    except the cell sums (L + 1 <= n)."""
    k = HEADER
    return k, k + n, k + 2 * n, k + 3 * n, k + 4 * n, k + 5 * n, k + 6 * n


def buffer_sizes(n: int, levels: int) -> tuple[int, int]:
    """Lengths of the float and int buffers of a model with n kernels on L = ``levels``."""
    return HEADER + 6 * n + levels + 1, 2 * n


@kernel(inline="always")
def _kernel(x, t, alpha_s, beta_s):
    """One kernel after t = u / a from state x: clip(min(max(x, t - beta/a), t - alpha/a), 0, 1)."""
    lo = t - beta_s
    if x < lo:
        x = lo
    hi = t - alpha_s
    if x > hi:
        x = hi
    if x < 0.0:
        return 0.0
    if x > 1.0:
        return 1.0
    return x


@kernel
def advance(k, alpha_s, beta_s, t):
    """Every kernel one step to t = u / a, in place."""
    for i in range(k.size):
        k[i] = _kernel(k[i], t, alpha_s[i], beta_s[i])


@kernel
def advance_dot(k, alpha_s, beta_s, t, w):
    """``advance`` and return w . k."""
    acc = 0.0
    for i in range(k.size):
        x = _kernel(k[i], t, alpha_s[i], beta_s[i])
        k[i] = x
        acc += w[i] * x
    return acc


@kernel
def peek(k, alpha_s, beta_s, t, out):
    """Kernel outputs that t = u / a would give from memory k, into ``out``; k unchanged."""
    for i in range(k.size):
        out[i] = _kernel(k[i], t, alpha_s[i], beta_s[i])


@kernel
def peek_dot(k, alpha_s, beta_s, t, w):
    """w . (kernel outputs that t = u / a would give); k unchanged."""
    acc = 0.0
    for i in range(k.size):
        acc += w[i] * _kernel(k[i], t, alpha_s[i], beta_s[i])
    return acc


@kernel
def dot(w, k):
    acc = 0.0
    for i in range(k.size):
        acc += w[i] * k[i]
    return acc


@kernel
def inverse(k, w, cell, u_lo, spacing, levels, delta, rising, cell_sum, kinks, slopes):
    """Exact input that moves the output by ``delta`` > 0 up (``rising``) or down; NaN if out of reach.

    Every kernel ramps inside one mesh cell: rising, kernel i climbs from its kink
    ``level_i + a k_i`` to the cell top ``level_i + a`` (level = beta), adding w_i (1 - k_i);
    falling, it descends from ``level_i + a k_i`` to the cell bottom ``level_i`` (level =
    alpha), removing w_i k_i. So the change reachable by the end of each cell is a cumulative
    sum over cells (``cell`` is each kernel's cell index, 0..levels), which locates the cell
    of the answer; inside it the output is piecewise linear with breakpoints at the kinks of
    that cell's kernels (at most levels + 1 of them), walked in sorted order. No bisection.
    Scratch arrays ``cell_sum`` (levels + 1), ``kinks`` and ``slopes`` (N) avoid allocation.
    Cell c spans [u_lo + (c - 1) a, u_lo + c a].
    """
    n = k.size
    for c in range(levels + 1):
        cell_sum[c] = 0.0
    for i in range(n):
        if w[i] > 0.0:
            cell_sum[cell[i]] += w[i] * ((1.0 - k[i]) if rising else k[i])
    tol = 1e-12 * (1.0 + abs(delta))
    # Walk cells in the direction of motion, accumulating the change reached at each far edge.
    done = 0.0
    target = -1
    for j in range(levels + 1):
        c = j if rising else levels - j
        if done + cell_sum[c] >= delta - tol:
            target = c
            break
        done += cell_sum[c]
    if target < 0:
        return np.nan
    bottom = u_lo + (target - 1) * spacing
    top = bottom + spacing
    # Kernels of this cell: (distance from the near edge to the kink, slope w / a).
    m = 0
    for i in range(n):
        if cell[i] == target and w[i] > 0.0:
            if rising:
                d = spacing * k[i]  # kink = bottom + a k
            else:
                d = spacing * (1.0 - k[i])  # kink = top - a (1 - k), walking down from top
            if d < spacing:
                # insertion sort by distance
                j = m
                while j > 0 and kinks[j - 1] > d:
                    kinks[j] = kinks[j - 1]
                    slopes[j] = slopes[j - 1]
                    j -= 1
                kinks[j] = d
                slopes[j] = w[i] / spacing
                m += 1
    need = delta - done
    slope = 0.0
    x = 0.0
    for j in range(m + 1):
        nxt = kinks[j] if j < m else spacing
        gain = slope * (nxt - x)
        if slope > 0.0 and gain >= need - tol:
            x += min(max(need / slope, 0.0), nxt - x)
            need = 0.0
            break
        need -= gain
        x = nxt
        if j < m:
            slope += slopes[j]
    if need > 0.0:
        x = spacing  # reached only at the far edge (round-off)
    return bottom + x if rising else top - x


# ---------------------------------------------------------------------------------------------
# Model-level kernels on the packed buffers (see the module docstring)


@kernel
def model_current(fb):
    """Output for the present memory: h0 + w . k."""
    n = int(fb[S_N])
    rk, _, _, rw, _, _, _ = regions(n)
    return fb[S_OFFSET] + dot(fb[rw : rw + n], fb[rk : rk + n])


@kernel
def model_output(fb, u):
    """Output that input u would give from the present memory (memory unchanged)."""
    n = int(fb[S_N])
    rk, ra, rb, rw, _, _, _ = regions(n)
    t = u * fb[S_INV_A]
    return fb[S_OFFSET] + peek_dot(fb[rk : rk + n], fb[ra : ra + n], fb[rb : rb + n], t, fb[rw : rw + n])


@kernel
def model_step(fb, u):
    """Apply input u (the memory advances, eq 5) and return the output h0 + w . k."""
    n = int(fb[S_N])
    rk, ra, rb, rw, _, _, _ = regions(n)
    fb[S_LAST] = u
    t = u * fb[S_INV_A]
    return fb[S_OFFSET] + advance_dot(fb[rk : rk + n], fb[ra : ra + n], fb[rb : rb + n], t, fb[rw : rw + n])


@kernel
def model_inverse(fb, ib, h):
    """The input that makes the output h from the present memory (memory unchanged).

    Rising if h is above the present output, falling if below; within round-off of it, the
    last input (u_min after a reset). Out of reach: u_max or u_min (the actuator saturates).
    Needs w >= 0 (``KPModel`` checks before it calls).
    """
    levels = int(fb[S_LEVELS])
    n = int(fb[S_N])
    rk, _, _, rw, rki, rsl, rcs = regions(n)
    k = fb[rk : rk + n]
    w = fb[rw : rw + n]
    u_min = fb[S_U_MIN]
    u_max = fb[S_U_MAX]
    delta = h - model_current(fb)
    if abs(delta) <= 1e-12 * (1.0 + abs(h)):
        last = fb[S_LAST]
        return u_min if last != last else last
    rising = delta > 0.0
    cell = ib[n:] if rising else ib[:n]
    u = inverse(k, w, cell, u_min, fb[S_SPACING], levels, abs(delta), rising,
                fb[rcs : rcs + levels + 1], fb[rki : rki + n], fb[rsl : rsl + n])
    if u != u:
        return u_max if rising else u_min
    return min(max(u, u_min), u_max)
