"""PNG figures of a recorded closed-loop run (``stagehil.workflows.record`` files).

``report_figures(recording)`` draws them as matplotlib ``Figure`` objects and
``make_report(recording, out_dir)`` writes them as PNG:

- ``tracking``: desired ``yd_um`` and measured ``y_um`` against time, and below them
  the tracking error ``e_um`` in nm;
- ``control``: the piezo voltage ``u_v`` against time (with the safety limits when the
  recorded config has them);
- ``estimates``: one panel per adaptive estimate (fields ending in ``_hat``, as in the
  paper's Figures 8 and 10); only when the recording has such fields;
- ``hysteresis``: the loop ``y_um`` against ``u_v``.

Every title names the controller and the reference (from ``meta``, when the recording has
them) and the run's error figures, RMS and max |e| in nm, computed from the recording itself
over its settled part, from ``settle_s`` after the first row on: its tracked rows there
(``stagehil.numerics.metrics.TrackingTally``: finite ``e_um`` and ``yd_um``, ``fault_code`` 0,
so a latched fault's rows are left out). Every plotted signal carries its unit and meaning from where it is
declared (``stagehil.runtime.cycle.BASE_SIGNALS`` and the controller's ``signals``). Time is from
the first row: a daemon's ``t`` counts from the loop's start, not the run's, and the axis
label says what was subtracted. The settle interval is shaded grey on the time plots and
drawn grey in the loop.

Rendering uses matplotlib's Agg canvas on ``matplotlib.figure.Figure`` objects directly:
no pyplot, no ``matplotlib.use()``, so nothing changes in the caller's matplotlib state.
The recording is read in blocks and each line is decimated to at most ``max_points``
points (min/max per bucket for time plots, so peaks and spikes survive; plain striding for
the loop), so memory stays bounded however long the run.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from stagehil.control import Signal, controller_class, controller_names
from stagehil.errors import ParameterError
from stagehil.numerics.dynamics import StageDynamics
from stagehil.numerics.metrics import TrackingTally
from stagehil.runtime.cycle import row_signals
from stagehil.workflows.record import RecordingError, open_recording, recording_meta

REQUIRED_FIELDS = ("t", "yd_um", "y_um", "e_um", "u_v")
FIGSIZE_IN = (8.0, 5.0)
DPI = 120
BLOCK_ROWS = 1 << 18  # rows read from the file at a time
SETTLE_COLOR = "0.6"


def _minmax_indices(y: np.ndarray, bucket: int) -> np.ndarray:
    """Indices into ``y`` of the minimum and maximum of each ``bucket`` samples, in order.

    NaN counts as neither (an all-NaN bucket keeps its first sample, a gap in the plot).
    """
    n = y.size
    if bucket <= 1 or n <= 2:
        return np.arange(n)
    nb = -(-n // bucket)
    pad = np.full(nb * bucket, np.nan)
    pad[:n] = y
    grid = pad.reshape(nb, bucket)
    nan = np.isnan(grid)
    lo = np.where(nan, np.inf, grid).argmin(axis=1)
    hi = np.where(nan, -np.inf, grid).argmax(axis=1)
    base = np.arange(nb) * bucket
    idx = np.sort(np.stack([lo, hi], axis=1), axis=1) + base[:, None]
    idx = idx.ravel()
    idx = idx[idx < n]
    return idx[np.concatenate(([True], np.diff(idx) != 0))]


class _Series:
    """Accumulates a min/max-decimated (t, y) line block by block."""

    def __init__(self, bucket: int):
        self.bucket = bucket
        self.t: list[np.ndarray] = []
        self.y: list[np.ndarray] = []

    def add(self, t: np.ndarray, y: np.ndarray) -> None:
        idx = _minmax_indices(y, self.bucket)
        self.t.append(t[idx])
        self.y.append(y[idx])

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return np.concatenate(self.t), np.concatenate(self.y)


@dataclass(frozen=True)
class ErrorFigures:
    """The tracking error over the settled part of a recording (``samples`` rows), um;
    None when no row is settled."""

    rms_um: float | None
    max_abs_um: float | None
    samples: int

    def text(self, settle_s: float | None) -> str:
        """``"RMS 12.3 nm, max |e| 45.6 nm after 1 s settle"``, as the titles show it."""
        if self.rms_um is None:
            return "no settled samples to measure the error on"
        after = f" after {settle_s:g} s settle" if settle_s else ""
        return f"RMS {_nm(self.rms_um)} nm, max |e| {_nm(self.max_abs_um)} nm{after}"


def _read_decimated(ds, time_fields: list[str], max_points: int, settle_s: float):
    """One pass over the dataset: decimated time series and a strided (u, y) loop, both on
    the time from the first row; the error figures from ``settle_s`` after it."""
    n = int(ds.shape[0])
    bucket = max(1, math.ceil(2 * n / max_points))  # two points (min, max) per bucket
    stride = max(1, math.ceil(n / max_points))
    block = max(bucket, (BLOCK_ROWS // bucket) * bucket)  # whole buckets per block
    series = {name: _Series(bucket) for name in time_fields}
    loop_t, loop_u, loop_y = [], [], []
    t_first = float(ds[0]["t"])
    t_first = t_first if math.isfinite(t_first) else 0.0
    has_fault_code = "fault_code" in ds.dtype.names
    tally = TrackingTally()
    for s0 in range(0, n, block):
        rows = ds[s0 : min(n, s0 + block)]
        t = np.asarray(rows["t"], dtype=float) - t_first
        for name, s in series.items():
            s.add(t, np.asarray(rows[name], dtype=float))
        pick = slice((-s0) % stride, None, stride)
        loop_t.append(t[pick])
        loop_u.append(np.asarray(rows["u_v"], dtype=float)[pick])
        loop_y.append(np.asarray(rows["y_um"], dtype=float)[pick])
        settled = t >= settle_s
        tally.add(np.asarray(rows["e_um"], dtype=float)[settled], np.asarray(rows["yd_um"], dtype=float)[settled],
                  fault_code=np.asarray(rows["fault_code"], dtype=float)[settled] if has_fault_code else None)
    lines = {name: s.arrays() for name, s in series.items()}
    loop = (np.concatenate(loop_t), np.concatenate(loop_u), np.concatenate(loop_y))
    m = tally.metrics()
    errors = (ErrorFigures(m["rms_error_um"], m["max_abs_error_um"], m["samples"]) if m["samples"]
              else ErrorFigures(None, None, 0))
    return lines, loop, errors, t_first


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    x = float(value)
    return x if math.isfinite(x) else None


def _safety_limits(meta: dict) -> tuple[float | None, float | None]:
    cfg = meta.get("config")
    safety = cfg.get("safety") if isinstance(cfg, dict) else None
    if not isinstance(safety, dict):
        return None, None
    return _number(safety.get("u_min_v")), _number(safety.get("u_max_v"))


def _run_name(meta: dict, recording: Path) -> str:
    """``"controller NAME, reference REF"`` from ``meta`` (a daemon's reference is an object
    with its ``name``, simulate's the REF string), or the file's name without either."""
    controller, reference = meta.get("controller"), meta.get("reference")
    if isinstance(reference, dict):
        reference = reference.get("name")
    parts = [f"controller {controller}" if controller else None, f"reference {reference}" if reference else None]
    parts = [p for p in parts if p]
    return ", ".join(parts) if parts else recording.name


def signal_table(meta: dict) -> dict[str, Signal]:
    """Unit and meaning of every field a recording may have: the recorded controller's own
    declarations first, then those of any other controller that declares the name."""
    table: dict[str, Signal] = {}
    for name in controller_names():
        table |= row_signals(controller_class(name))
    try:
        table |= row_signals(controller_class(str(meta.get("controller"))))
    except ParameterError:  # not recorded, or a controller this stagehil does not have
        pass
    return table


def _describe(table: dict[str, Signal], name: str) -> Signal:
    return table.get(name) or Signal(name, "?", "a field this stagehil does not describe")


def _new_figure(height_in: float = FIGSIZE_IN[1]) -> Figure:
    fig = Figure(figsize=(FIGSIZE_IN[0], height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)  # explicit non-interactive canvas; no pyplot involved
    return fig


def _shade_settle(ax, settle_s: float, *, label: bool) -> None:
    if settle_s > 0.0:
        ax.axvspan(0.0, settle_s, color=SETTLE_COLOR, alpha=0.2, lw=0, label="settle (excluded)" if label else None)


def _legend_above(ax) -> None:
    """The legend entries just above the axes, where they never hide data."""
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=1 if len(handles) > 2 else len(handles),
                  frameon=False, fontsize="small", borderaxespad=0.2)


def _save(fig: Figure, path: Path) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    fig.savefig(tmp, format="png", dpi=DPI)
    os.replace(tmp, path)
    return path


def _fmt(x: float) -> str:
    return f"{x:.3g}"


def _nm(x_um: float) -> str:
    return f"{x_um * 1e3:.3g}"


def _time_label(t_first: float) -> str:
    if t_first == 0.0:
        return "time from the run's start (s)"
    return f"time from the run's start (s): recorded t - {t_first:.4f} s, the loop's time at the first row"


def report_figures(
    recording_path: str | os.PathLike,
    *,
    settle_s: float | None = None,
    max_points: int = 20_000,
) -> dict[str, Figure]:
    """The figures of a recording, by name (``tracking``, ``control``, ``estimates`` if the
    recording has ``*_hat`` fields, ``hysteresis``), not yet written; parameters and errors
    as :func:`make_report`."""
    recording_path = Path(recording_path)
    if isinstance(max_points, bool) or not isinstance(max_points, int) or max_points < 100:
        raise RecordingError(f"max_points must be an integer >= 100, got {max_points!r}")
    with open_recording(recording_path) as f:
        meta = recording_meta(f)
        fields = meta["fields"]
        missing = [name for name in REQUIRED_FIELDS if name not in fields]
        if missing:
            raise RecordingError(
                f"{recording_path}: a report needs the fields {list(REQUIRED_FIELDS)}; "
                f"missing {missing} (the recording has {fields})"
            )
        ds = f["signals"]
        if ds.shape[0] == 0:
            raise RecordingError(f"{recording_path}: the recording has no rows yet; nothing to plot")
        if settle_s is None:
            settle_s = _number(meta.get("settle_s"))
        else:
            settle_s = _number(settle_s)
            if settle_s is None:
                raise RecordingError("settle_s must be a finite number of seconds")
        settle = settle_s if settle_s is not None else 0.0
        hats = [name for name in fields if name.endswith("_hat")]
        lines, loop, errors, t_first = _read_decimated(ds, ["yd_um", "y_um", "e_um", "u_v", *hats], max_points, settle)

    sig = signal_table(meta)
    title = f"{_run_name(meta, recording_path)}\n{errors.text(settle_s)}"
    time_label = _time_label(t_first)
    figures: dict[str, Figure] = {}

    # -- tracking ------------------------------------------------------------------
    yd, y, e = (_describe(sig, name) for name in ("yd_um", "y_um", "e_um"))
    fig = _new_figure()
    ax1, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=[3, 2])
    ax1.plot(*lines["yd_um"], color="C1", lw=2.0, alpha=0.6, label=f"{yd.name}: {yd.meaning}")
    ax1.plot(*lines["y_um"], color="C0", lw=0.8, label=f"{y.name}: {y.meaning}")
    _shade_settle(ax1, settle, label=True)
    ax1.set_ylabel(f"position ({yd.unit})")
    _legend_above(ax1)
    fig.suptitle(f"Tracking: {title}")
    te, ev = lines["e_um"]
    ax2.plot(te, ev * 1e3, color="C3", lw=0.6, label=f"{e.name}: {e.meaning}, shown in nm")
    ax2.axhline(0.0, color="0.3", lw=0.5)
    _shade_settle(ax2, settle, label=False)
    if settle > 0.0 and np.isfinite(ev).any():
        # Zoom on the error after settling; the transient may be far larger.
        after = ev[(te >= settle) & np.isfinite(ev)] * 1e3
        if after.size:
            lo, hi = float(after.min()), float(after.max())
            pad = 0.1 * (hi - lo) or max(abs(hi), 1e-3)
            ax2.set_ylim(lo - pad, hi + pad)
    ax2.set_ylabel(f"{e.name} (nm)")
    ax2.set_xlabel(time_label)
    _legend_above(ax2)
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.4)
    figures["tracking"] = fig

    # -- control -------------------------------------------------------------------
    u = _describe(sig, "u_v")
    fig = _new_figure()
    ax = fig.subplots()
    ax.plot(*lines["u_v"], color="C2", lw=0.8, label=f"{u.name}: {u.meaning}")
    _shade_settle(ax, settle, label=True)
    limits = [x for x in _safety_limits(meta) if x is not None]
    for i, limit in enumerate(limits):
        label = f"[safety] limits ({', '.join(_fmt(x) for x in limits)} V)" if i == 0 else None
        ax.axhline(limit, color="C3", ls="--", lw=0.8, label=label)
    fig.suptitle(f"Control: {title}")
    ax.set_xlabel(time_label)
    ax.set_ylabel(f"{u.name} ({u.unit})")
    ax.grid(True, alpha=0.4)
    _legend_above(ax)
    figures["control"] = fig

    # -- adaptive estimates ----------------------------------------------------------
    if hats:
        fig = _new_figure(max(FIGSIZE_IN[1], 1.6 * len(hats) + 1.2))
        axes = np.atleast_1d(fig.subplots(len(hats), 1, sharex=True))
        for i, (ax, name) in enumerate(zip(axes, hats)):
            s = _describe(sig, name)
            ax.plot(*lines[name], color=f"C{i % 10}", lw=0.8)
            _shade_settle(ax, settle, label=False)
            ax.set_title(s.meaning, fontsize="small", loc="left")
            ax.set_ylabel(f"{name} ({s.unit})")
            ax.grid(True, alpha=0.4)
        fig.suptitle(f"Adaptive estimates: {title}")
        axes[-1].set_xlabel(time_label)
        figures["estimates"] = fig

    # -- hysteresis loop -------------------------------------------------------------
    lt, lu, ly = loop
    fig = _new_figure()
    ax = fig.subplots()
    early = lt < settle
    if early.any():
        # NaN where the other part is drawn keeps each part one unbroken path.
        ax.plot(np.where(early, lu, np.nan), np.where(early, ly, np.nan), color=SETTLE_COLOR, lw=0.5, label="settle (excluded)")
        ax.plot(np.where(early, np.nan, lu), np.where(early, np.nan, ly), color="C0", lw=0.5, label="after settle")
        _legend_above(ax)
    else:
        ax.plot(lu, ly, color="C0", lw=0.5)
    fig.suptitle(f"Hysteresis loop: {title}")
    ax.set_xlabel(f"{u.name} ({u.unit}): {u.meaning}")
    ax.set_ylabel(f"{y.name} ({y.unit}): {y.meaning}")
    ax.grid(True, alpha=0.4)
    figures["hysteresis"] = fig
    return figures


def make_report(
    recording_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    settle_s: float | None = None,
    max_points: int = 20_000,
) -> list[Path]:
    """Write the PNG figures of a recording into ``out_dir`` and return their paths.

    Parameters
    ----------
    recording_path : str or os.PathLike
        A file written by ``stagehil.workflows.record.Recorder`` with at least the fields
        ``t, yd_um, y_um, e_um, u_v`` (it may still be being written: the rows so far).
    out_dir : str or os.PathLike
        Directory for the figures; created if missing. Existing figures are replaced.
    settle_s : float, optional
        The start-up interval (s from the first row) excluded from the error figures,
        shaded in the plots. Default: ``meta["settle_s"]`` of the recording, else none.
    max_points : int
        Most points drawn per line (>= 100); longer signals are decimated.

    Returns
    -------
    list of Path
        ``tracking.png``, ``control.png``, ``estimates.png`` (only if the recording has
        ``*_hat`` fields) and ``hysteresis.png``, in that order.

    Raises
    ------
    RecordingError
        Not a recording, no rows, or a required field is missing.
    """
    figures = report_figures(recording_path, settle_s=settle_s, max_points=max_points)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [_save(fig, out / f"{name}.png") for name, fig in figures.items()]


def bode_figure(dyn: StageDynamics, path: Path, *, margins: dict[str, dict] | None = None) -> Path:
    """The identified stage's Bode plot: the measured response (each operating point's gain
    divided out) beside the fitted model, with the resonance, damping and delay in the title."""
    meas = dyn.extra.get("measured") or {}
    f = np.asarray(meas.get("f_hz", []), dtype=float)
    g = np.asarray(meas.get("re", []), dtype=float) + 1j * np.asarray(meas.get("im", []), dtype=float)
    dt = 1.0 / dyn.rate_hz
    f_model = np.geomspace(max(1.0, f[0] if f.size else 1.0), 0.499 * dyn.rate_hz, 2000)
    model = dyn.response(f_model, dt, gain=1.0)
    fig = _new_figure(6.5)
    ax_mag, ax_ph = fig.subplots(2, 1, sharex=True)
    if f.size:
        ax_mag.semilogx(f, 20 * np.log10(np.abs(g)), ".", ms=2, color="0.5", label="measured")
        ax_ph.semilogx(f, np.degrees(np.unwrap(np.angle(g))), ".", ms=2, color="0.5")
    ax_mag.semilogx(f_model, 20 * np.log10(np.abs(model)), color="C0", label="model")
    ax_ph.semilogx(f_model, np.degrees(np.unwrap(np.angle(model))), color="C0")
    for m in dyn.modes:
        for ax in (ax_mag, ax_ph):
            ax.axvline(m.resonance_hz, color="C3", lw=0.8, ls=":")
    ax_mag.set_ylabel("|y/h| (dB, unit DC gain)")
    ax_ph.set_ylabel("phase (deg)")
    ax_ph.set_xlabel("frequency (Hz)")
    ax_mag.legend(loc="lower left")
    ax_mag.set_title(
        f"stage dynamics: {dyn.resonance_hz:.1f} Hz, damping {dyn.damping_ratio:.3f}, delay {dyn.delay_samples} "
        f"samples, fit {dyn.fit_pct:.1f} %", fontsize=9,
    )
    for ax in (ax_mag, ax_ph):
        ax.grid(True, which="both", alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig).print_png(str(path))
    return path
