"""Compiled per-sample kernels of the KP operator: the control loop's hot path.

One KP step over 171 kernels is about ten numpy calls of half a microsecond each; compiled
(numba), it is a fraction of one. These functions take plain arrays and floats, allocate
nothing, and are the only implementation of the per-sample recursion, the output for a
trial input and the exact inverse; ``stagehil.hysteresis`` wraps them with checks and
documents the mathematics. ``cache=True`` keeps the machine code between runs.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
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


@njit(cache=True, nogil=True)
def advance(k, alpha_s, beta_s, t):
    """Every kernel one step to t = u / a, in place."""
    for i in range(k.size):
        k[i] = _kernel(k[i], t, alpha_s[i], beta_s[i])


@njit(cache=True, nogil=True)
def advance_dot(k, alpha_s, beta_s, t, w):
    """``advance`` and return w . k."""
    acc = 0.0
    for i in range(k.size):
        x = _kernel(k[i], t, alpha_s[i], beta_s[i])
        k[i] = x
        acc += w[i] * x
    return acc


@njit(cache=True, nogil=True)
def peek(k, alpha_s, beta_s, t, out):
    """Kernel outputs that t = u / a would give from memory k, into ``out``; k unchanged."""
    for i in range(k.size):
        out[i] = _kernel(k[i], t, alpha_s[i], beta_s[i])


@njit(cache=True, nogil=True)
def peek_dot(k, alpha_s, beta_s, t, w):
    """w . (kernel outputs that t = u / a would give); k unchanged."""
    acc = 0.0
    for i in range(k.size):
        acc += w[i] * _kernel(k[i], t, alpha_s[i], beta_s[i])
    return acc


@njit(cache=True, nogil=True)
def dot(w, k):
    acc = 0.0
    for i in range(k.size):
        acc += w[i] * k[i]
    return acc


@njit(cache=True, nogil=True)
def inverse(k, w, level, cell, u_lo, spacing, levels, delta, rising, cell_sum, kinks, slopes):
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
