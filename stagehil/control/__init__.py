"""Controllers: one interface, one module per controller, selected by name.

Every controller implements::

    reset()                       # forget history, estimates back to their initial values
    step(y_um, ref) -> u_v        # ref = (yd(k), yd(k+1), yd(k+2)), um; returns piezo volts
    telemetry() -> dict           # a few internal values by name (estimates, sigma, ...)

and keeps the same values in ``tel`` (a float64 array, order ``fields``) so the loop can
copy them into its telemetry row without building a dict every cycle. A controller declares
those values as ``signals``, each with its unit and a line on what it is (``Signal``);
``fields`` are their names, derived, and `stagehil report` labels its plots from them. ``step`` never
returns NaN or a value outside ``[u_min_v, u_max_v]``, whatever it is fed: the base class
turns the inputs into plain floats, treats a non-finite or absurd position (beyond
``INPUT_LIMIT_UM``) as a failed read (``y`` is NaN for the controller: hold, learn nothing)
and an absurd setpoint window as no new setpoint (the last good one is kept).

A controller is added by adding one module to this package that defines a subclass of
``ControllerBase`` with a ``name``; ``create_controller`` finds it by that name.
"""

from __future__ import annotations

import importlib
import math
import pkgutil
from dataclasses import dataclass
from functools import cache
from typing import Any, ClassVar, NamedTuple

import numpy as np
import pydantic

from stagehil.control._surface import surface_polynomial
from stagehil.errors import ParameterError, format_validation_error
from stagehil.jit import kernel
from stagehil.numerics.hysteresis import KPModel
from stagehil.numerics.plant import DiscreteSecondOrder, discretize_resonance, preview_inverse
from stagehil.numerics.stagemodel import StageModel, TunedController


PREVIEW_PAST = 2  # past setpoints in the dynamics inverse (``ControllerContext.preview_inverse``)


@dataclass(frozen=True)
class ControllerContext:
    """What every controller is told about the loop it runs in.

    ``plant`` is the nominal discrete plant (unit DC gain) that gains are initialised and
    tuned on: the dynamics `stagehil identify` measured (the stage model's ``dynamics``), or
    ``[plant]`` where the config overrides them; None when neither is known (a controller
    that needs it says so, ``require_plant``). ``delay_samples`` the samples from a written
    output to the first sample of the measurement it moves (read-then-write cycle plus the
    stage's transport delay); ``stage`` the identified stage model, or None, and ``model`` its
    KP model (piezo V -> um).
    """

    dt_s: float
    u_min_v: float
    u_max_v: float
    plant: DiscreteSecondOrder | None
    delay_samples: int = 2
    stage: StageModel | None = None
    u_step_v: float = 0.0  # the output's resolution in piezo volts (DAC step x amplifier gain), 0: none
    resonance_hz: float = math.nan  # the nominal plant's resonance (NaN without one)
    plant_from_stage: bool = False  # the nominal plant is the stage model's dynamics (not [plant])

    @property
    def model(self) -> KPModel | None:
        """The stage model's KP model, or None (a controller takes a copy, ``require_model``)."""
        return None if self.stage is None else self.stage.kp

    @classmethod
    def from_config(cls, cfg, stage: StageModel | None, caps=None) -> "ControllerContext":
        """The context for a loop configured by ``cfg`` (a ``stagehil.config.Config``): the rate,
        the actuator range of ``[safety]``, the nominal plant (``[plant]`` if the config has
        one, else the stage model's identified dynamics), the stage model, and (from the
        driver's ``Capabilities``) the output's resolution in piezo volts."""
        dt = cfg.period_s
        u_step = 0.0
        if caps is not None and caps.ao_bits:
            u_step = (caps.ao_range_v[1] - caps.ao_range_v[0]) / 2**caps.ao_bits * cfg.io.amplifier_gain
        nominal = cfg.plant if cfg.plant is not None else (None if stage is None else stage.dynamics)
        plant, delay = None, 1
        if nominal is not None:
            try:
                plant = discretize_resonance(nominal.resonance_hz, nominal.damping_ratio, dt)
            except ParameterError as exc:
                where = "[plant]" if cfg.plant is not None else "the stage model's dynamics"
                raise ParameterError(f"{where}: {exc}") from None
            delay = nominal.delay_samples
        return cls(
            resonance_hz=math.nan if nominal is None else float(nominal.resonance_hz),
            plant_from_stage=cfg.plant is None and nominal is not None,
            dt_s=dt,
            u_min_v=cfg.safety.u_min_v,
            u_max_v=cfg.safety.u_max_v,
            plant=plant,
            delay_samples=1 + delay,
            stage=stage,
            u_step_v=u_step,
        )

    def require_plant(self, controller: str) -> DiscreteSecondOrder:
        """The nominal plant, or an error that says how to get one."""
        if self.plant is None:
            raise ParameterError(
                f"controller {controller!r} is built on the stage's dynamics, which are unknown: run "
                "`stagehil identify` (it measures them into the [model] path), or give [plant] in the config"
            )
        return self.plant

    def nominal_response(self, f_hz: np.ndarray) -> np.ndarray | None:
        """The loop's response from the output to the measured position at unit DC gain, at
        ``f_hz``: the identified dynamics (every mode, the delay), or ``[plant]``'s resonance
        and delay where the config gives one; None when neither is known."""
        f = np.asarray(f_hz, dtype=np.float64)
        if self.plant is None:
            return None
        dynamics = None if self.stage is None else self.stage.dynamics
        if dynamics is not None and self.plant_from_stage:
            return dynamics.response(f, self.dt_s, gain=1.0)
        z = np.exp(2j * np.pi * f * self.dt_s)
        p = self.plant
        return (p.b0 * z + p.b1) / (z * z + p.a1 * z + p.a2) * z ** (-(self.delay_samples - 1))

    def preview_inverse(self, past: int = PREVIEW_PAST) -> tuple[float, ...] | None:
        """The taps on ``yd(k - past .. k + 2)`` that invert the nominal response over the band
        to a quarter of the resonance (``stagehil.numerics.plant.preview_inverse``), or None
        when the dynamics are unknown."""
        if self.plant is None:
            return None
        fr = self.resonance_hz
        if not fr > 0:  # a context built by hand: the resonance of the plant's poles
            p = self.plant
            fr = float(np.abs(np.log(np.roots([1.0, p.a1, p.a2]).astype(complex))).max() / (2 * np.pi * self.dt_s))
        band = min(0.25 * fr, 0.1 / self.dt_s)
        return tuple(float(c) for c in preview_inverse(self.nominal_response, self.dt_s, band, past=past))

    def require_model(self, controller: str, *, invertible: bool = False) -> KPModel:
        """A private copy of the KP model (a controller's memory is its own); ``invertible``:
        one whose inverse exists (non-negative weights), checked now rather than in the loop."""
        if self.model is None:
            raise ParameterError(
                f"controller {controller!r} needs a KP model: run `stagehil identify` to write the "
                "[model] path of the config, or pick a controller without hysteresis inversion"
            )
        if invertible:
            try:
                self.model.require_monotone()
            except ParameterError as exc:
                raise ParameterError(f"controller {controller!r}: {exc}") from None
        return self.model.copy()

    def surface(self, bandwidth_hz: float) -> tuple[float, float]:
        """``(c1, c2)`` of the error surface, or an error naming the parameter."""
        try:
            return surface_polynomial(bandwidth_hz, self.dt_s)
        except ParameterError as exc:
            raise ParameterError(f"controller.params.surface_hz: {exc}") from None


class Signal(NamedTuple):
    """One telemetry field: its ``name``, its ``unit`` ("um", "V", "s"; "1" for a pure number)
    and its ``meaning`` in one line, for plots and documentation."""

    name: str
    unit: str
    meaning: str


INPUT_LIMIT_UM = 1.0e6  # a metre: no stage reads or targets that; beyond it an input is garbage


class ControllerBase:
    """Shared plumbing: input sanitising, parameter model, output guard, telemetry array.

    Subclasses implement ``_step(y, yd0, yd1, yd2) -> u`` on plain floats, where ``y`` is
    NaN when the read failed.
    """

    name: ClassVar[str] = ""
    Params: ClassVar[type[pydantic.BaseModel]]
    signals: ClassVar[tuple[Signal, ...]] = ()  # the values ``telemetry()`` and ``tel`` carry, in order
    fields: ClassVar[tuple[str, ...]] = ()  # their names, derived from ``signals``
    safe_keys: ClassVar[frozenset[str]] = frozenset()  # parameters `set_params` may change while running
    # True for a controller whose ``_step`` ends in ``guard_output`` itself (a compiled step):
    # the base class then does not guard the same value twice.
    step_guards_output: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls.fields = tuple(s.name for s in cls.signals)

    def __init__(self, params: pydantic.BaseModel, ctx: ControllerContext):
        self.params = params
        self.ctx = ctx
        self.tel = np.zeros(len(self.fields))
        self._u_last = ctx.u_min_v
        self.reset()

    def reset(self) -> None:
        self._u_last = self.ctx.u_min_v
        self._ref_ok = False  # a good setpoint window seen since the reset (kept in _r0.._r2)
        self._r0 = self._r1 = self._r2 = 0.0
        self.tel[:] = 0.0

    def step(self, y_um: float, ref) -> float:
        """One sample: position y(k) (um) and setpoints ref = (yd(k), yd(k+1), yd(k+2)) -> piezo volts."""
        lim = INPUT_LIMIT_UM
        y = float(y_um)
        if not -lim < y < lim:
            y = math.nan
        if type(ref) is np.ndarray and ref.shape == (3,):  # the loop's window: one conversion for all three
            r0, r1, r2 = ref.tolist()
        else:
            r0, r1, r2 = float(ref[0]), float(ref[1]), float(ref[2])
        if -lim < r0 < lim and -lim < r1 < lim and -lim < r2 < lim:
            self._r0, self._r1, self._r2 = r0, r1, r2
            self._ref_ok = True
        elif self._ref_ok:
            r0, r1, r2 = self._r0, self._r1, self._r2
        else:  # no good setpoint yet: hold the output
            return self._guard(self._u_last)
        u = self._step(y, r0, r1, r2)
        return u if self.step_guards_output else self._guard(u)

    def _step(self, y: float, yd0: float, yd1: float, yd2: float) -> float:
        raise NotImplementedError

    def tracking_response(self, f_hz) -> np.ndarray | None:
        """The nominal closed loop from the setpoint to the measured position at ``f_hz``
        (complex, on the identified dynamics, hysteresis compensated), for learning control's
        prior; None where the controller cannot say (learning then takes the stage's own
        response)."""
        return None

    def telemetry(self) -> dict[str, float]:
        return dict(zip(self.fields, self.tel.tolist()))

    def _guard(self, u: float) -> float:
        """The output contract: finite and inside the actuator range (else hold the last output).

        The output is also rounded to the DAC's grid, so that what a controller remembers
        having applied (its KP memory, its estimator histories) is what the stage got.
        """
        ctx = self.ctx
        u = self._u_last = _guard_py(u, self._u_last, ctx.u_step_v, ctx.u_min_v, ctx.u_max_v)
        return u


@kernel
def guard_output(u, u_last, u_step, u_min, u_max):
    """The output contract of ``ControllerBase._guard``, compiled for controllers whose whole
    step is one kernel (``_guard`` runs the same code as Python, which is quicker to call):
    non-finite -> ``u_last``; clipped to the range; rounded to the grid ``u_step`` (0: none),
    and clipped again in case the range's ends are off the grid."""
    if not math.isfinite(u):
        u = u_last
    if u < u_min:  # first, so that round() never sees a huge value
        u = u_min
    elif u > u_max:
        u = u_max
    if u_step > 0.0:
        u = round(u / u_step) * u_step
        if u < u_min:
            u = u_min
        elif u > u_max:
            u = u_max
    return u


_guard_py = guard_output.py_func


@cache
def _registry() -> dict[str, type[ControllerBase]]:
    found: dict[str, type[ControllerBase]] = {}
    for info in pkgutil.iter_modules(__path__):
        module = importlib.import_module(f"{__name__}.{info.name}")
        for obj in vars(module).values():
            if isinstance(obj, type) and issubclass(obj, ControllerBase) and obj.name and obj.__module__ == module.__name__:
                found[obj.name] = obj
    return found


def controller_names() -> list[str]:
    return sorted(_registry())


def controller_class(name: str) -> type[ControllerBase]:
    reg = _registry()
    if name not in reg:
        raise ParameterError(f"unknown controller {name!r}; choose one of: {', '.join(sorted(reg))}")
    return reg[name]


def validate_params(name: str, params: dict[str, Any] | None, *, where: str = "controller.params") -> pydantic.BaseModel:
    cls = controller_class(name)
    try:
        return cls.Params.model_validate(params or {})
    except pydantic.ValidationError as exc:
        raise ParameterError(format_validation_error(exc, where=where)) from None


class ControllerRefused(ParameterError):
    """`stagehil tune` found no parameters of this controller that meet the stability margins
    on this stage, and none were given explicitly."""


def resolve_params(name: str, params: dict[str, Any] | None, ctx: ControllerContext) -> dict[str, Any]:
    """The parameters controller ``name`` runs with: ``params`` (explicit, e.g.
    ``[controller.params]``) over the ones saved for this stage by `stagehil tune`.

    Raises ``ControllerRefused`` when the stage model says the controller cannot meet the
    stability margins here and no parameters were given; ``ParameterError`` when the saved
    parameters are for another loop rate.
    """
    explicit = dict(params or {})
    entry: TunedController | None = None if ctx.stage is None else ctx.stage.tuned(name)
    if entry is None:
        return explicit
    rate = entry.rate_hz
    if rate is not None and abs(float(rate) * ctx.dt_s - 1.0) > 1e-9:
        if explicit:
            return explicit
        raise ParameterError(
            f"controller {name!r}: the stage model's parameters were designed for a {float(rate):g} Hz loop, "
            f"this one runs at {1.0 / ctx.dt_s:g} Hz; run `stagehil tune` for this config"
        )
    if entry.refused and not explicit:
        raise ControllerRefused(
            f"controller {name!r} is refused on this stage: {entry.refused}. Choose another controller "
            "(`stagehil tune` lists those that meet the margins), or give [controller.params] explicitly"
        )
    return {**entry.params, **explicit}


def create_controller(name: str, params: dict[str, Any] | None, ctx: ControllerContext) -> ControllerBase:
    """Build the controller ``name`` for the loop ``ctx``, with ``params`` over the ones tuned
    for this stage (``resolve_params``), validated."""
    return controller_class(name)(validate_params(name, resolve_params(name, params, ctx)), ctx)


class Params(pydantic.BaseModel):
    """Base of every controller's parameter model: frozen, unknown keys are errors."""

    model_config = pydantic.ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)
