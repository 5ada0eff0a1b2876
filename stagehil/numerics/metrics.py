"""Tracking metrics (numeric core): what results quote, computed one way everywhere.

:class:`TrackingTally` accumulates the figures over batches of samples (the daemon feeds it a
run's telemetry as it is published, ``stagehil client stream`` the rows it receives, the IOC
and the Bluesky device their last second of rows, ``stagehil report`` a recording's settled
part); :func:`tracking_metrics` is the same tally over one batch, so none of them disagree.
Which samples count is one mask, :func:`tracked`: the error ``e`` and the setpoint ``yd``
finite (a tripping cycle's NaN row, a dropout's, is skipped, not propagated), ``fault_code``
0 when it is given (a latched fault's rows hold the output, they do not track), and the cycle
``k`` inside a run's span ``k_start <= k < k_stop`` when those are given. Over the N tracked
samples:

    mean_abs_error_um  = sum |e| / N
    rms_error_um       = sqrt(sum e^2 / N)
    max_abs_error_um   = max |e|
    reference_range_um = max yd - min yd
    rms_error_pct      = 100 rms_error_um / reference_range_um   (NaN when the range is 0)

With no sample tracked every figure is NaN (and ``samples`` 0); nothing raises.
"""

from __future__ import annotations

import math

import numpy as np

METRIC_KEYS = ("mean_abs_error_um", "rms_error_um", "max_abs_error_um", "reference_range_um", "rms_error_pct")
"""The keys of :func:`tracking_metrics` (and of :meth:`TrackingTally.metrics`, with ``samples``)."""


def tracked(e_um: np.ndarray, yd_um: np.ndarray, *, fault_code: np.ndarray | None = None,
            k: np.ndarray | None = None, k_start: float | None = None, k_stop: float | None = None) -> np.ndarray:
    """The samples that count in the tracking figures: a boolean mask, ``(n,)``.

    .. math::  \\mathrm{tracked} = \\mathrm{finite}(e) \\wedge \\mathrm{finite}(y_d)
               \\wedge (c = 0) \\wedge (k_\\mathrm{start} \\le k < k_\\mathrm{stop})

    Parameters
    ----------
    e_um, yd_um : numpy.ndarray
        ``(n,)`` tracking errors ``e = y - yd`` and setpoints (um), the telemetry's ``e_um``
        and ``yd_um``.
    fault_code : numpy.ndarray, optional
        ``(n,)`` the telemetry's ``fault_code``: a row with a code other than 0 (a latched
        fault's, the tripping one included) does not count. None: no condition.
    k : numpy.ndarray, optional
        ``(n,)`` the rows' cycle indices; needed with ``k_start`` or ``k_stop``.
    k_start, k_stop : float, optional
        A run's first cycle (``start``'s ``k_start``) and the first cycle it no longer tracks
        (``stop``'s ``k_stop``, or the fault's ``k_end``): only ``k_start <= k < k_stop``
        count. None: no bound on that side (a run not yet stopped, or rows of no known run).

    The rows of a stop's ramp and of the hold after it have ``e`` 0 and ``fault_code`` 0: only
    a run's span (``k_stop``) tells them apart, so a figure over rows of no known run (a
    rolling window) counts them.
    """
    e = np.asarray(e_um, dtype=np.float64).ravel()
    yd = np.asarray(yd_um, dtype=np.float64).ravel()
    if e.shape != yd.shape:
        raise ValueError(f"e_um and yd_um differ in length ({e.size} and {yd.size})")
    ok = np.isfinite(e) & np.isfinite(yd)
    if fault_code is not None:
        code = np.asarray(fault_code, dtype=np.float64).ravel()
        if code.shape != e.shape:
            raise ValueError(f"fault_code has {code.size} samples, e_um {e.size}")
        ok &= code == 0.0
    if k_start is not None or k_stop is not None:
        if k is None:
            raise ValueError("k_start and k_stop need k, the rows' cycle indices")
        kk = np.asarray(k, dtype=np.float64).ravel()
        if kk.shape != e.shape:
            raise ValueError(f"k has {kk.size} samples, e_um {e.size}")
        if k_start is not None:
            ok &= kk >= k_start
        if k_stop is not None:
            ok &= kk < k_stop
    return ok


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

    def add(self, e_um: np.ndarray, yd_um: np.ndarray, *, fault_code: np.ndarray | None = None,
            k: np.ndarray | None = None, k_start: float | None = None, k_stop: float | None = None) -> None:
        """One batch: errors ``e_um`` and setpoints ``yd_um`` (um, same length); only its
        :func:`tracked` samples count (the other arguments are that mask's)."""
        e = np.asarray(e_um, dtype=np.float64).ravel()
        yd = np.asarray(yd_um, dtype=np.float64).ravel()
        ok = tracked(e, yd, fault_code=fault_code, k=k, k_start=k_start, k_stop=k_stop)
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


def tracking_metrics(e_um: np.ndarray, yd_um: np.ndarray, *, fault_code: np.ndarray | None = None,
                     k: np.ndarray | None = None, k_start: float | None = None,
                     k_stop: float | None = None) -> dict[str, float]:
    """Mean absolute, RMS and maximum absolute error (um), the reference range and RMS in %
    (``METRIC_KEYS``), over the :func:`tracked` samples: a :class:`TrackingTally` of one batch."""
    tally = TrackingTally()
    tally.add(e_um, yd_um, fault_code=fault_code, k=k, k_start=k_start, k_stop=k_stop)
    out = tally.metrics()
    del out["samples"]
    return out


def measurement_floor_um(*, noise_v_rms: float, lsb_v: float, um_per_v: float) -> float:
    """RMS error a perfect controller would still show: sensor noise and ADC quantisation."""
    return um_per_v * math.sqrt(noise_v_rms**2 + lsb_v**2 / 12.0)
