"""Tracking metrics (numeric core): what results quote, computed one way everywhere.

:class:`TrackingTally` accumulates the figures over batches of samples (the daemon feeds it a
run's telemetry as it is published); :func:`tracking_metrics` is the same tally over one
batch, so the two never disagree. A sample counts when its error ``e`` and its setpoint
``yd`` are both finite: a NaN row (a tripping cycle's, a dropout's) is skipped, not
propagated. Over N counted samples:

    mean_abs_error_um  = sum |e| / N
    rms_error_um       = sqrt(sum e^2 / N)
    max_abs_error_um   = max |e|
    reference_range_um = max yd - min yd
    rms_error_pct      = 100 rms_error_um / reference_range_um   (NaN when the range is 0)

With no sample counted every figure is NaN (and ``samples`` 0); nothing raises.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_KEYS = ("mean_abs_error_um", "rms_error_um", "max_abs_error_um", "reference_range_um", "rms_error_pct")
"""The keys of :func:`tracking_metrics` (and of :meth:`TrackingTally.metrics`, with ``samples``)."""


class TrackingTally:
    """The tracking figures over samples that come in batches: :meth:`add` each batch, read
    :meth:`metrics` at any time. Keeps six numbers, whatever the number of samples."""

    __slots__ = ("samples", "_sum_abs", "_sum_sq", "_max_abs", "_yd_min", "_yd_max")

    def __init__(self) -> None:
        self.samples = 0
        self._sum_abs = 0.0
        self._sum_sq = 0.0
        self._max_abs = -math.inf
        self._yd_min = math.inf
        self._yd_max = -math.inf

    def add(self, e_um: np.ndarray, yd_um: np.ndarray) -> None:
        """One batch: errors ``e_um`` and setpoints ``yd_um`` (um, same length). Samples with
        a non-finite ``e`` or ``yd`` are skipped."""
        e = np.asarray(e_um, dtype=np.float64).ravel()
        yd = np.asarray(yd_um, dtype=np.float64).ravel()
        if e.shape != yd.shape:
            raise ValueError(f"e_um and yd_um differ in length ({e.size} and {yd.size})")
        ok = np.isfinite(e) & np.isfinite(yd)
        if not ok.all():
            e, yd = e[ok], yd[ok]
        if not e.size:
            return
        a = np.abs(e)
        self.samples += int(e.size)
        self._sum_abs += float(a.sum())
        self._sum_sq += float(np.dot(e, e))
        self._max_abs = max(self._max_abs, float(a.max()))
        self._yd_min = min(self._yd_min, float(yd.min()))
        self._yd_max = max(self._yd_max, float(yd.max()))

    def metrics(self) -> dict[str, float]:
        """``METRIC_KEYS`` (NaN each with no sample) and ``samples``."""
        n = self.samples
        if n == 0:
            return {**dict.fromkeys(METRIC_KEYS, math.nan), "samples": 0}
        rms = math.sqrt(self._sum_sq / n)
        span = self._yd_max - self._yd_min
        return {
            "mean_abs_error_um": self._sum_abs / n,
            "rms_error_um": rms,
            "max_abs_error_um": self._max_abs,
            "reference_range_um": span,
            "rms_error_pct": 100.0 * rms / span if span > 0 else math.nan,
            "samples": n,
        }


def tracking_metrics(e_um: np.ndarray, yd_um: np.ndarray) -> dict[str, float]:
    """Mean absolute, RMS and maximum absolute error (um), the reference range and RMS in %
    (``METRIC_KEYS``), over the finite samples: a :class:`TrackingTally` of one batch."""
    tally = TrackingTally()
    tally.add(e_um, yd_um)
    out = tally.metrics()
    del out["samples"]
    return out


def measurement_floor_um(*, noise_v_rms: float, lsb_v: float, um_per_v: float) -> float:
    """RMS error a perfect controller would still show: sensor noise and ADC quantisation."""
    return um_per_v * math.sqrt(noise_v_rms**2 + lsb_v**2 / 12.0)
