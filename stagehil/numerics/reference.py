r"""Setpoint trajectories (um) sampled on the control loop's grid (numeric core; reads CSV only).

A reference is ``yd_um[k]``, the setpoint at :math:`t_k = k\,dt` for ``k = 0..n-1``. The loop's
two-step-ahead law reads ``yd[k:k+3]``; :meth:`Reference.padded` appends copies of the last
setpoint so it can, and so the loop holds the last setpoint after the end.

A REF (the ``--reference`` of ``stagehil simulate`` and ``load_reference`` of the command socket)
is one of

* a built-in name, optionally with parameters: ``triangle``, ``triangle:low=5,high=20,freq=2``
  (see :data:`BUILTINS` for each one's parameters, units and defaults; the defaults are what
  results quote);
* a path to a CSV file (anything ending in ``.csv``): a header row naming the columns ``t`` (s)
  and ``yd`` (um), comma separated, other columns ignored. It is interpolated linearly onto the
  grid for every ``k`` with :math:`t_k \le t_{last}`; before the first time the first setpoint is
  held. The file sets the length; the caller holds the last setpoint after it.

Built-in references are ``n = ceil(duration_s / dt_s)`` samples long (a relative tolerance of
1e-9 absorbs rounding, so 10 s at 10 kHz is exactly 100 000 samples), and
``Reference.duration_s`` is ``n * dt_s``.

:func:`with_ramp_in` blends the start of a reference from where the stage is, so the loop never
starts with a jump in the setpoint.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from stagehil.errors import ParameterError
from stagehil.numerics.excitation import paper_complex_voltage, triangle
from stagehil.numerics.validate import finite_array, finite_scalar

_GRID_TOL = 1e-9  # relative slack when counting grid points, so 1.0 / 1e-4 gives 10000


class ReferenceFileError(ParameterError):
    """A reference CSV file cannot be used. The message names the file, the line and the fix."""


@dataclass(frozen=True, eq=False)
class Reference:
    """A setpoint trajectory on the loop's grid.

    Parameters
    ----------
    name : str
        The REF it came from, e.g. ``"paper-triangle"`` or ``"triangle:low=5,high=20"``.
    dt_s : float
        Grid period (s), the loop's period.
    yd_um : numpy.ndarray
        ``(n,)`` float64 setpoints (um) at ``t = k * dt_s``, ``k = 0..n-1``, n >= 1. Stored as a
        read-only copy.
    params : dict
        Resolved parameters, defaults included (JSON-serialisable, for results).
    period_s : float or None
        The time after which the trajectory repeats itself (s), when it does: a built-in knows
        it (a sine's ``1 / freq``); None for one that does not repeat (a step, a chirp) or
        whose period nobody declared (a CSV file). Learning control learns per period.

    Notes
    -----
    Instances compare by identity (``eq=False``): element-wise array equality has no single
    truth value. Compare ``yd_um`` with ``numpy.array_equal`` where needed.
    """

    name: str
    dt_s: float
    yd_um: np.ndarray
    params: dict = field(default_factory=dict)
    period_s: float | None = None

    def __post_init__(self) -> None:
        dt = finite_scalar("dt_s", self.dt_s)
        if dt <= 0:
            raise ParameterError(f"dt_s must be > 0 (the loop period in seconds), got {dt!r}")
        if self.period_s is not None:
            period = finite_scalar("period_s", self.period_s)
            if period < 2 * dt:
                raise ParameterError(f"period_s must be at least two loop periods ({2 * dt:g} s), got {period!r}")
            object.__setattr__(self, "period_s", period)
        yd = finite_array("yd_um", self.yd_um).copy()
        if yd.size < 1:
            raise ParameterError("yd_um must hold at least one setpoint")
        yd.setflags(write=False)
        object.__setattr__(self, "dt_s", dt)
        object.__setattr__(self, "yd_um", yd)
        object.__setattr__(self, "params", dict(self.params))

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.yd_um.size)

    @property
    def duration_s(self) -> float:
        """``n * dt_s``: the time the samples cover, each held for one period."""
        return self.n * self.dt_s

    @property
    def range_um(self) -> float:
        """``max(yd) - min(yd)`` (um); the denominator of ``rms_error_pct``."""
        return float(self.yd_um.max() - self.yd_um.min())

    def padded(self, lookahead: int = 2) -> np.ndarray:
        """``yd_um`` followed by ``lookahead`` copies of its last value (a new, writable array).

        With the default the loop can take ``yd[k:k+3]`` for every ``k < n`` (the two-step-ahead
        law), and the setpoint is held after the end.
        """
        if isinstance(lookahead, bool) or not isinstance(lookahead, (int, np.integer)) or lookahead < 0:
            raise ParameterError(f"lookahead must be an integer >= 0, got {lookahead!r}")
        return np.concatenate((self.yd_um, np.full(int(lookahead), self.yd_um[-1])))


# ---------------------------------------------------------------------------------------------
# Built-in references


@dataclass(frozen=True)
class Builtin:
    """A built-in reference generator with its parameters.

    Parameters
    ----------
    generate : callable
        ``generate(t_s, duration_s, p) -> yd_um``, with ``p`` the resolved parameters. Checks the
        parameters' bounds and raises ``ParameterError``; vectorised over ``t_s``.
    defaults : dict
        Parameter name -> default value (these are the values results quote).
    units : dict
        Parameter name -> unit, for help texts.
    doc : str
        One line on what the trajectory is.
    freq_keys : tuple of str
        Parameters that are frequencies (Hz); each must be below the grid's Nyquist frequency.
    int_keys : tuple of str
        Parameters that must be integers.
    period : callable, optional
        ``period(p) -> seconds``: the time after which the trajectory repeats, for the resolved
        parameters ``p``; None for one that does not repeat.
    """

    generate: Callable[[np.ndarray, float, dict], np.ndarray]
    defaults: dict
    units: dict
    doc: str
    freq_keys: tuple = ()
    int_keys: tuple = ()
    period: Callable[[dict], float] | None = None

    def __call__(self, t_s, *, duration_s: float, **params) -> np.ndarray:
        """The trajectory at times ``t_s`` (s) with ``params`` overriding the defaults."""
        unknown = sorted(set(params) - set(self.defaults))
        if unknown:
            raise ParameterError(f"unknown parameter(s) {unknown}; accepted: {sorted(self.defaults)}")
        p = {**self.defaults, **params}
        return self.generate(np.asarray(t_s, dtype=np.float64), float(duration_s), p)


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ParameterError(message)


def _check_triangle(p: dict, name: str) -> None:
    _require(p["high"] > p["low"], f"{name}: need high > low, got low={p['low']}, high={p['high']}")
    _require(p["freq"] > 0, f"{name}: freq must be > 0 Hz, got {p['freq']}")


def _gen_paper_triangle(t: np.ndarray, duration_s: float, p: dict) -> np.ndarray:
    """Symmetric triangle from ``low`` rising to ``high`` and back, ``freq`` periods per second."""
    _check_triangle(p, "paper-triangle")
    return triangle(t, low=p["low"], high=p["high"], freq_hz=p["freq"])


def _gen_triangle(t: np.ndarray, duration_s: float, p: dict) -> np.ndarray:
    """Symmetric triangle from ``low`` rising to ``high`` and back, ``freq`` periods per second."""
    _check_triangle(p, "triangle")
    return triangle(t, low=p["low"], high=p["high"], freq_hz=p["freq"])


def _gen_paper_complex(t: np.ndarray, duration_s: float, p: dict) -> np.ndarray:
    r"""The paper's complex voltage wave mapped to um through the stage's nominal gain.

    .. math::  y_d = \mathrm{offset} + \mathrm{gain}\,\big(22.5 \sin(10\pi t - \pi/2)
               + 15 \sin(2\pi t - \pi/2) + 37.5\big)

    The bracket is the paper's wave in piezo volts (0..75 V, 1 s period, 0 V at t = 0);
    ``gain`` (um/V, default 0.75 = the default simulated stage's mean slope) maps it to
    micrometres and ``offset`` (um, default 2) keeps it clear of the 0 V floor, so the
    defaults span 2..58.25 um and start at 2 um.
    """
    _require(p["gain"] > 0, f"paper-complex: gain must be > 0 um/V, got {p['gain']}")
    return p["offset"] + p["gain"] * paper_complex_voltage(t)


def _gen_sine(t: np.ndarray, duration_s: float, p: dict) -> np.ndarray:
    """``center + amplitude * sin(2 pi freq t + phase)``, phase in degrees (-90: starts at min)."""
    _require(p["amplitude"] >= 0, f"sine: amplitude must be >= 0 um, got {p['amplitude']}")
    _require(p["freq"] > 0, f"sine: freq must be > 0 Hz, got {p['freq']}")
    return p["center"] + p["amplitude"] * np.sin(2.0 * np.pi * p["freq"] * t + np.deg2rad(p["phase"]))


def _gen_chirp(t: np.ndarray, duration_s: float, p: dict) -> np.ndarray:
    r"""Linear chirp from ``f0`` to ``f1`` over the duration T, starting at its minimum.

    .. math::  y_d = c - A\cos\phi(t),\qquad \phi(t) = 2\pi\big(f_0 t + (f_1 - f_0)\,t^2 / (2T)\big)

    so the instantaneous frequency :math:`\dot\phi / 2\pi` runs linearly from f0 at t = 0 to f1
    at t = T, and :math:`y_d(0) = c - A`.
    """
    _require(p["amplitude"] >= 0, f"chirp: amplitude must be >= 0 um, got {p['amplitude']}")
    _require(p["f0"] > 0, f"chirp: f0 must be > 0 Hz, got {p['f0']}")
    _require(p["f1"] > p["f0"], f"chirp: need f1 > f0, got f0={p['f0']}, f1={p['f1']}")
    phi = 2.0 * np.pi * (p["f0"] * t + (p["f1"] - p["f0"]) * t * t / (2.0 * duration_s))
    return p["center"] - p["amplitude"] * np.cos(phi)


def _gen_multisine(t: np.ndarray, duration_s: float, p: dict) -> np.ndarray:
    r"""Sum of ``n`` unit sines at log-spaced frequencies ``f0..f1`` with Schroeder phases.

    .. math::  s(t) = \sum_{i=1}^{n} \sin(2\pi f_i t + \varphi_i),\quad
               f_i = f_0 (f_1/f_0)^{(i-1)/(n-1)},\quad \varphi_i = -\pi\,i(i-1)/n

    then mapped affinely so that its sampled minimum is exactly ``center - amplitude`` and its
    sampled maximum exactly ``center + amplitude`` (the mean is then near, not at, ``center``).
    Deterministic: no random phases. With ``n = 1`` it is one sine at ``f0``.
    """
    n = p["n"]
    _require(1 <= n <= 1000, f"multisine: n must be an integer in 1..1000, got {n}")
    _require(p["amplitude"] >= 0, f"multisine: amplitude must be >= 0 um, got {p['amplitude']}")
    _require(p["f0"] > 0, f"multisine: f0 must be > 0 Hz, got {p['f0']}")
    _require(p["f1"] > p["f0"], f"multisine: need f1 > f0, got f0={p['f0']}, f1={p['f1']}")
    freqs = np.geomspace(p["f0"], p["f1"], n)
    i = np.arange(1, n + 1)
    phases = -np.pi * i * (i - 1) / n
    s = np.zeros_like(t)
    for f, ph in zip(freqs, phases):  # a loop over the n components, vectorised over samples
        s += np.sin(2.0 * np.pi * f * t + ph)
    lo, hi = (float(s.min()), float(s.max())) if s.size else (0.0, 0.0)
    if hi - lo <= 0.0:
        return np.full_like(t, p["center"])
    return p["center"] + p["amplitude"] * (2.0 * (s - lo) / (hi - lo) - 1.0)


def _gen_raster(t: np.ndarray, duration_s: float, p: dict) -> np.ndarray:
    r"""A fast-axis raster line: a triangle ``low -> high -> low`` at ``freq`` lines per second
    (a line is the trace and the retrace), its turnarounds rounded into parabolas.

    A share ``turn`` of each half-line (trace or retrace) is spent turning, at constant
    acceleration, so the velocity reverses without a step and the position never leaves
    ``low..high``. With :math:`T = 1/f`, :math:`\tau = \mathrm{turn}\,T/2` the time of one
    turnaround and :math:`v` the scan speed, a half-line covers half a turn at each end
    (:math:`v\tau/4` each: decelerating from :math:`v` to rest at :math:`a = 2v/\tau`) and the
    straight part between, so

    .. math::  \mathrm{high} - \mathrm{low} = v\,(T/2 - \tau) + v\tau/2
               \quad\Rightarrow\quad v = \frac{2(\mathrm{high} - \mathrm{low})}{T\,(1 - \mathrm{turn}/2)}

    and with :math:`s` the time since the last apex at ``low`` (:math:`0 \le s \le T/2`)

    .. math::  y = \begin{cases} \mathrm{low} + a s^2/2 & s < \tau/2 \\
               \mathrm{low} + v\tau/4 + v(s - \tau/2) & \tau/2 \le s < T/2 - \tau/2 \\
               \mathrm{high} - a (T/2 - s)^2/2 & \text{after} \end{cases}

    the retrace the mirror image, :math:`y(T - s) = y(s)`. ``turn = 0`` is the triangle, whose
    straight part is the whole line. The share of the line scanned at the constant speed ``v``
    is ``1 - turn``. Starts at ``low``, at rest.
    """
    _check_triangle(p, "raster")
    turn = p["turn"]
    _require(0.0 <= turn < 1.0, f"raster: turn (the share of a line spent turning) must be in [0, 1), got {turn}")
    period = 1.0 / p["freq"]
    half = 0.5 * period
    tau = turn * half
    v = (p["high"] - p["low"]) / (half - 0.5 * tau)
    s = np.mod(t, period)
    s = np.where(s > half, period - s, s)  # the retrace mirrors the trace
    if tau == 0.0:
        return p["low"] + v * s
    a = 2.0 * v / tau
    straight = p["low"] + v * tau / 4.0 + v * (s - 0.5 * tau)
    y = np.where(s < 0.5 * tau, p["low"] + 0.5 * a * s * s, straight)
    return np.where(s >= half - 0.5 * tau, p["high"] - 0.5 * a * (half - s) ** 2, y)


def _one_over_freq(p: dict) -> float:
    return 1.0 / p["freq"]


def _gen_step(t: np.ndarray, duration_s: float, p: dict) -> np.ndarray:
    """``low`` for t < ``at``, ``high`` from ``at`` on (either may be the larger)."""
    _require(p["at"] >= 0, f"step: at must be >= 0 s, got {p['at']}")
    return np.where(t < p["at"], p["low"], p["high"]).astype(np.float64)


BUILTINS: dict[str, Builtin] = {
    "paper-triangle": Builtin(
        _gen_paper_triangle,
        defaults={"low": 2.0, "high": 50.0, "freq": 1.0},
        units={"low": "um", "high": "um", "freq": "Hz"},
        doc="the paper's 1 Hz triangle, 2..50 um (about 0-70 V on the default stage), starting at low and rising",
        freq_keys=("freq",),
        period=_one_over_freq,
    ),
    "paper-complex": Builtin(
        _gen_paper_complex,
        defaults={"gain": 0.75, "offset": 2.0},
        units={"gain": "um/V", "offset": "um"},
        doc="offset + gain * (22.5 sin(10 pi t - pi/2) + 15 sin(2 pi t - pi/2) + 37.5): the paper's "
        "0..75 V wave through the stage's nominal gain; 2..58.25 um by default",
        period=lambda p: 1.0,  # its 5 Hz and 1 Hz sines repeat together every second
    ),
    "sine": Builtin(
        _gen_sine,
        defaults={"center": 25.0, "amplitude": 20.0, "freq": 1.0, "phase": -90.0},
        units={"center": "um", "amplitude": "um", "freq": "Hz", "phase": "deg"},
        doc="center + amplitude sin(2 pi freq t + phase); phase -90 deg starts at the minimum",
        freq_keys=("freq",),
        period=_one_over_freq,
    ),
    "triangle": Builtin(
        _gen_triangle,
        defaults={"low": 5.0, "high": 45.0, "freq": 1.0},
        units={"low": "um", "high": "um", "freq": "Hz"},
        doc="symmetric triangle low..high, starting at low and rising",
        freq_keys=("freq",),
        period=_one_over_freq,
    ),
    "raster": Builtin(
        _gen_raster,
        defaults={"low": 5.0, "high": 45.0, "freq": 10.0, "turn": 0.1},
        units={"low": "um", "high": "um", "freq": "Hz", "turn": ""},
        doc="a fast-axis raster line low..high..low at freq lines/s, a share turn of each half-line spent in "
        "rounded (constant-acceleration) turnarounds",
        freq_keys=("freq",),
        period=_one_over_freq,
    ),
    "chirp": Builtin(
        _gen_chirp,
        defaults={"center": 25.0, "amplitude": 20.0, "f0": 0.5, "f1": 20.0},
        units={"center": "um", "amplitude": "um", "f0": "Hz", "f1": "Hz"},
        doc="linear chirp f0 -> f1 over the duration, center +- amplitude, starting at the minimum",
        freq_keys=("f0", "f1"),
    ),
    "multisine": Builtin(
        _gen_multisine,
        defaults={"center": 25.0, "amplitude": 20.0, "n": 5, "f0": 0.5, "f1": 10.0},
        units={"center": "um", "amplitude": "um", "n": "", "f0": "Hz", "f1": "Hz"},
        doc="n sines at log-spaced f0..f1 with Schroeder phases, peaks exactly center +- amplitude",
        freq_keys=("f0", "f1"),
        int_keys=("n",),
    ),
    "step": Builtin(
        _gen_step,
        defaults={"low": 10.0, "high": 30.0, "at": 0.5},
        units={"low": "um", "high": "um", "at": "s"},
        doc="low until at, then high",
    ),
}
"""Built-in references: name -> :class:`Builtin` (generator, defaults, units, one-line doc)."""


def _grid_count(span_s: float, dt_s: float) -> int:
    return int(math.ceil(span_s / dt_s * (1.0 - _GRID_TOL)))


def parse_params(name: str, text: str, builtin: Builtin) -> dict:
    """``key=value,key=value`` -> dict of overrides, each checked against the builtin's keys."""
    out: dict = {}
    accepted = ", ".join(builtin.defaults)
    for item in text.split(","):
        item = item.strip()
        if not item:
            continue
        key, sep, raw = item.partition("=")
        key, raw = key.strip(), raw.strip()
        if not sep or not key:
            raise ParameterError(
                f"reference {name!r}: parameter {item!r} is not key=value; "
                f"write e.g. {name}:{key or next(iter(builtin.defaults))}=... (accepted keys: {accepted})"
            )
        if key not in builtin.defaults:
            raise ParameterError(f"reference {name!r}: unknown parameter {key!r}; accepted keys: {accepted}")
        if key in out:
            raise ParameterError(f"reference {name!r}: parameter {key!r} is given twice; give it once")
        try:
            value = float(raw)
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise ParameterError(
                f"reference {name!r}: parameter {key}={raw!r} is not a finite number; "
                f"write e.g. {key}={builtin.defaults[key]}"
            )
        if key in builtin.int_keys:
            if value != int(value):
                raise ParameterError(f"reference {name!r}: parameter {key} must be an integer, got {raw!r}")
            value = int(value)
        out[key] = value
    return out


def parse_reference(spec: str, *, dt_s: float, duration_s: float, base_dir: Path | None = None) -> Reference:
    """Build the reference a REF names, sampled every ``dt_s``.

    Parameters
    ----------
    spec : str
        A built-in name with optional parameters (``"paper-triangle"``,
        ``"triangle:low=5,high=20,freq=2"``), or a path to a CSV file (ends in ``.csv``).
    dt_s : float
        Grid period (s), > 0.
    duration_s : float
        Length of a built-in reference (s), > 0. Ignored for CSV files, whose own last time
        sets the length.
    base_dir : Path, optional
        Directory a relative CSV path is relative to (e.g. the config file's directory);
        the working directory if not given.

    Returns
    -------
    Reference
        ``name`` is ``spec`` as given (stripped); ``params`` holds every resolved parameter
        (for a CSV: ``file``, ``rows``, ``t_first_s``, ``t_last_s``).

    Raises
    ------
    ParameterError
        Unknown name (the message lists the built-ins), unknown or repeated parameter key,
        a value that is not a finite number, a value out of bounds (``freq > 0``,
        ``amplitude >= 0``, ``high > low`` for triangles, ``f1 > f0``, frequencies below the
        grid's Nyquist frequency), or ``dt_s``/``duration_s`` not > 0.
    ReferenceFileError
        The CSV file is missing or malformed (see :func:`read_reference_csv`).
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ParameterError(
            f"reference must be a built-in name or a .csv path, got {spec!r}; known built-ins: {', '.join(BUILTINS)}"
        )
    spec = spec.strip()
    dt = finite_scalar("dt_s", dt_s)
    if dt <= 0:
        raise ParameterError(f"dt_s must be > 0 (the loop period in seconds), got {dt!r}")
    if spec.lower().endswith(".csv"):
        path = Path(spec)
        if base_dir is not None and not path.is_absolute():
            path = Path(base_dir) / path
        return _reference_from_csv(spec, path, dt)

    name, _, param_text = spec.partition(":")
    name = name.strip()
    builtin = BUILTINS.get(name)
    if builtin is None:
        raise ParameterError(
            f"unknown reference {name!r}; known built-ins: {', '.join(BUILTINS)} "
            "(or give a path to a CSV file ending in .csv, with columns t and yd)"
        )
    duration = finite_scalar("duration_s", duration_s)
    if duration <= 0:
        raise ParameterError(f"duration_s must be > 0 s for a built-in reference, got {duration!r}")
    overrides = parse_params(name, param_text, builtin)
    params = {**builtin.defaults, **overrides}
    nyquist = 0.5 / dt
    for key in builtin.freq_keys:
        if params[key] >= nyquist:
            raise ParameterError(
                f"reference {name!r}: {key}={params[key]} Hz is at or above the grid's Nyquist "
                f"frequency {nyquist:g} Hz (dt_s={dt:g}); lower {key} or raise the loop rate"
            )
    t = np.arange(_grid_count(duration, dt), dtype=np.float64) * dt
    yd = builtin.generate(t, duration, params)
    period = None if builtin.period is None else builtin.period(params)
    return Reference(name=spec, dt_s=dt, yd_um=yd, params=params, period_s=period)


# ---------------------------------------------------------------------------------------------
# CSV files

_CSV_FORMAT_HINT = "a comma-separated file with a header row naming columns t (s) and yd (um)"


def read_reference_csv(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read the ``t`` (s) and ``yd`` (um) columns of a reference CSV file.

    Parameters
    ----------
    path : Path
        The file: comma separated, a header row naming the columns (order free, other
        columns ignored, blank lines skipped, a UTF-8 byte-order mark tolerated).

    Returns
    -------
    t_s, yd_um : numpy.ndarray
        The two columns as float64.

    Raises
    ------
    ReferenceFileError
        The file is missing or unreadable; has no ``t`` or ``yd`` column (the message lists
        the columns found); a cell is empty, not a number, NaN or inf; the time does not
        increase strictly; fewer than two data rows; or the first time is negative.
        Line numbers count the header as line 1.
    """
    path = Path(path)
    try:
        fh = open(path, newline="", encoding="utf-8-sig")
    except FileNotFoundError:
        raise ReferenceFileError(
            f"reference file {path} does not exist; check the path (a relative path is taken "
            "relative to the config file's directory, or the working directory)"
        ) from None
    except OSError as exc:
        raise ReferenceFileError(
            f"reference file {path} cannot be read ({exc.strerror}); check that it is a readable file"
        ) from None
    with fh:
        try:
            reader = csv.reader(fh)
            rows = [(reader.line_num, row) for row in reader if any(c.strip() for c in row)]
        except (csv.Error, UnicodeDecodeError) as exc:
            raise ReferenceFileError(
                f"reference file {path} is not a readable CSV ({exc}); it must be {_CSV_FORMAT_HINT}"
            ) from None
    if not rows:
        raise ReferenceFileError(f"reference file {path} is empty; it must be {_CSV_FORMAT_HINT}")
    header_line, header = rows[0]
    names = [c.strip() for c in header]
    cols = {}
    for col in ("t", "yd"):
        hits = [i for i, c in enumerate(names) if c == col]
        if not hits:
            raise ReferenceFileError(
                f"reference file {path} has no column {col!r} in its header (line {header_line}); "
                f"columns found: {names}. It must be {_CSV_FORMAT_HINT}"
            )
        if len(hits) > 1:
            raise ReferenceFileError(
                f"reference file {path} has column {col!r} {len(hits)} times in its header; keep one"
            )
        cols[col] = hits[0]
    data = rows[1:]
    if len(data) < 2:
        raise ReferenceFileError(
            f"reference file {path} has {len(data)} data row(s); a reference needs at least 2 (t, yd) rows"
        )
    out = {col: np.empty(len(data)) for col in cols}
    for j, (line, row) in enumerate(data):
        for col, i in cols.items():
            cell = row[i].strip() if i < len(row) else ""
            if not cell:
                raise ReferenceFileError(
                    f"reference file {path}, line {line}: column {col!r} is empty; fill it or delete the row"
                )
            try:
                x = float(cell)
            except ValueError:
                raise ReferenceFileError(
                    f"reference file {path}, line {line}: column {col!r} is {cell!r}, not a number; "
                    "fix or delete the row"
                ) from None
            if not math.isfinite(x):
                raise ReferenceFileError(
                    f"reference file {path}, line {line}: column {col!r} is {cell!r}; clean or delete NaN/inf rows"
                )
            out[col][j] = x
    t, yd = out["t"], out["yd"]
    if t[0] < 0:
        raise ReferenceFileError(
            f"reference file {path}, line {data[0][0]}: the first time is t={float(t[0])!r} s; "
            "times must start at or after 0 (shift the time column)"
        )
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        j = int(bad[0]) + 1
        raise ReferenceFileError(
            f"reference file {path}, line {data[j][0]}: t={float(t[j])!r} s does not increase "
            f"(previous row t={float(t[j - 1])!r} s); times must be strictly increasing -- "
            "sort the rows or drop duplicates"
        )
    return t, yd


def _reference_from_csv(spec: str, path: Path, dt: float) -> Reference:
    t, yd = read_reference_csv(path)
    n = int(math.floor(t[-1] / dt * (1.0 + _GRID_TOL))) + 1
    grid = np.arange(n, dtype=np.float64) * dt
    yd_grid = np.interp(grid, t, yd)  # holds yd[0] before t[0]
    params = {"file": str(path), "rows": int(t.size), "t_first_s": float(t[0]), "t_last_s": float(t[-1])}
    return Reference(name=spec, dt_s=dt, yd_um=yd_grid, params=params)


# ---------------------------------------------------------------------------------------------
# Ramp-in


def with_ramp_in(ref: Reference, y0_um: float, *, ramp_s: float = 0.2) -> Reference:
    r"""Blend the start of ``ref`` from the stage's position ``y0_um`` so the setpoint never jumps.

    .. math::  y_d'(t) = y_d(t) + (y_0 - y_d(0))\,\big(1 - s(t / T_r)\big)\quad (t < T_r),
               \qquad s(x) = 10x^3 - 15x^4 + 6x^5

    and :math:`y_d' = y_d` from :math:`T_r` on. The quintic has zero velocity and acceleration at
    both ends, so the blend adds no step in velocity or acceleration beyond those ``ref`` has.

    Parameters
    ----------
    ref : Reference
        The trajectory to start.
    y0_um : float
        Where the stage is (um); ``yd'(0) = y0_um``.
    ramp_s : float
        Blend time :math:`T_r` (s), > 0 and no longer than the reference (its last sample time).

    Returns
    -------
    Reference
        Same ``name`` and ``dt_s``; ``params`` adds ``ramp_in_s`` and ``ramp_from_um``.
    """
    y0 = finite_scalar("y0_um", y0_um)
    ramp = finite_scalar("ramp_s", ramp_s)
    if ramp <= 0:
        raise ParameterError(f"ramp_s must be > 0 s, got {ramp!r}")
    t_last = (ref.n - 1) * ref.dt_s
    if ramp > t_last * (1.0 + _GRID_TOL):
        raise ParameterError(
            f"ramp_s={ramp:g} s is longer than the reference {ref.name!r} ({t_last:g} s to its last "
            "sample); use a shorter ramp_s or a longer reference"
        )
    yd = np.array(ref.yd_um)
    blend = ramp_in_blend(y0 - yd[0], dt_s=ref.dt_s, ramp_s=ramp, n_max=ref.n)
    yd[: blend.size] += blend
    params = {**ref.params, "ramp_in_s": ramp, "ramp_from_um": y0}
    return Reference(name=ref.name, dt_s=ref.dt_s, yd_um=yd, params=params, period_s=ref.period_s)


def ramp_in_blend(delta_um: float, *, dt_s: float, ramp_s: float, n_max: int) -> np.ndarray:
    r"""The additive blend of :func:`with_ramp_in`: ``delta_um * (1 - s(t / T_r))`` for ``t < T_r``.

    One sample per loop period from ``t = 0``, at most ``n_max`` of them; ``delta_um`` is
    :math:`y_0 - y_d(0)`. Adding it to the first samples of a trajectory blends the start
    from :math:`y_0` (the daemon adds it to a copy of the first samples, so the loaded
    trajectory itself is never changed by a start).
    """
    k_end = min(int(n_max), _grid_count(ramp_s, dt_s))  # samples with t < ramp
    x = np.arange(k_end, dtype=np.float64) * dt_s / ramp_s
    s = x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
    return delta_um * (1.0 - s)
