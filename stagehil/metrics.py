"""Tracking metrics (numeric core): what results quote, computed one way everywhere."""

from __future__ import annotations

import math

import numpy as np


def tracking_metrics(e_um: np.ndarray, yd_um: np.ndarray) -> dict[str, float]:
    """Mean absolute, RMS and maximum absolute error (um), the reference range and RMS in %."""
    e = np.asarray(e_um, dtype=np.float64)
    yd = np.asarray(yd_um, dtype=np.float64)
    rms = float(np.sqrt(np.mean(e * e)))
    span = float(yd.max() - yd.min()) if yd.size else 0.0
    return {
        "mean_abs_error_um": float(np.mean(np.abs(e))),
        "rms_error_um": rms,
        "max_abs_error_um": float(np.max(np.abs(e))),
        "reference_range_um": span,
        "rms_error_pct": 100.0 * rms / span if span > 0 else math.nan,
    }


def measurement_floor_um(*, noise_v_rms: float, lsb_v: float, um_per_v: float) -> float:
    """RMS error a perfect controller would still show: sensor noise and ADC quantisation."""
    return um_per_v * math.sqrt(noise_v_rms**2 + lsb_v**2 / 12.0)
