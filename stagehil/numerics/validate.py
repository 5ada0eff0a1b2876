"""Argument checks shared by the numeric core: each names the argument and what was expected."""

from __future__ import annotations

import math

import numpy as np

from stagehil.errors import ParameterError


def finite_scalar(name: str, value: float) -> float:
    """Return ``value`` as a float, or raise ``ParameterError`` if it is NaN, inf or not a number."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a real number, got {value!r}") from None
    if not math.isfinite(x):
        raise ParameterError(f"{name} must be finite, got {x!r}")
    return x


def finite_array(name: str, values, *, ndim: int = 1) -> np.ndarray:
    """Return ``values`` as a float64 array of ``ndim`` dimensions with only finite entries."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != ndim:
        raise ParameterError(f"{name} must be a {ndim}-D array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr.ravel()))[0])
        raise ParameterError(
            f"{name} must be finite; entry {bad} is {arr.ravel()[bad]!r} (clean or drop NaN/inf samples)"
        )
    return arr
