"""The rig: one loop's parts on one stage, built one way for every caller.

    driver (constructed, no I/O) -> capabilities -> stage model ([model] path, or given)
      -> ControllerContext -> controller -> Cycle (its [io] scaling and [safety] supervisor)
    open -> read the position -> the reference blended in from there -> cycles -> close

`stagehil simulate`, `stagehil bench loop`, the daemon's loop process, its start-up check,
`stagehil tune`, identification and the benchmarks all build their loop here, so that what a
benchmark or a simulation measures is what the daemon runs. Every part is built before any
I/O: a controller that cannot be built never opens the driver. ``open`` / ``close`` (or
``with rig:``) bring the driver up and down; ``close`` puts the outputs in the safe state and
then closes, both always tried, also after a failed or half-done ``open``.

A rig of the driver alone (``Rig(cfg)``: no controller) is what identification, `stagehil
safe-state` and the stage lock's name need. Building one imports nothing heavy: the
controllers, the cycle and the stage-model file (compiled kernels, scipy) are imported when a
controller is first built, because systemd's ``ExecStopPost`` (`stagehil safe-state`) and a
second daemon learning that the stage is taken (``stagehil.daemon.startup.device_of``) must
not wait for them.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from stagehil.config import Config
from stagehil.errors import StagehilError
from stagehil.runtime.daq import Capabilities, DaqDriver, create_driver, device_key

WARMUP_STEPS = 200  # steps of every controller in ``warm_up``: its compiled code loaded


class _Stage(enum.Enum):
    FROM_CONFIG = "the stage model in the [model] path's file, if there is one"
    RIGS = "the rig's own stage model"


FROM_CONFIG = _Stage.FROM_CONFIG
"""``Rig.build(..., stage=FROM_CONFIG)``: the stage model of the config's ``[model] path``, or
none if no file is there (a file that is there but defective is an error)."""
_RIGS = _Stage.RIGS  # a method's ``stage`` left out: the rig's own

if TYPE_CHECKING:
    from stagehil.control import ControllerBase, ControllerContext
    from stagehil.numerics.reference import Reference
    from stagehil.numerics.stagemodel import StageModel
    from stagehil.runtime.cycle import Cycle
    from stagehil.runtime.safety import SafetyLimits

    StageGiven = StageModel | None | Literal[_Stage.FROM_CONFIG]  # what ``build`` takes
    StageOrRigs = StageModel | None | Literal[_Stage.RIGS]  # what the methods take


class Rig:
    """The driver of ``cfg`` (constructed: options validated, no I/O), its capabilities, the
    stage model ``stage`` (given in memory, or None), and once :meth:`use` has run, a
    controller and its cycle.

    ``max_fields``: the widest telemetry row the caller's buffers hold (the daemon's ring);
    a controller with more columns is refused when built.
    """

    def __init__(self, cfg: Config, *, stage: "StageModel | None" = None, max_fields: int | None = None):
        self.cfg = cfg
        self.driver: DaqDriver = create_driver(cfg.driver.name, cfg.driver.options)
        self.caps: Capabilities = self.driver.capabilities()
        self.stage = stage
        self.max_fields = max_fields
        self.controller: "ControllerBase | None" = None
        self.cycle: "Cycle | None" = None
        self._opened = False

    @classmethod
    def build(cls, cfg: Config, controller: str | None = None, params: dict[str, Any] | None = None, *,
              stage: "StageGiven" = FROM_CONFIG, max_fields: int | None = None) -> "Rig":
        """The whole rig, nothing opened: the stage model (``FROM_CONFIG``: the config's file, if
        any; or the one given, or None for none), the controller ``controller`` (default
        ``[controller] name``) with ``params`` (default: ``[controller.params]`` for the
        configured controller, none for another; the stage model's tuned ones beneath either),
        and its cycle."""
        if stage is FROM_CONFIG:
            from stagehil.runtime.stagefile import load_stage_model_if_any

            stage = load_stage_model_if_any(cfg.model_path)
        rig = cls(cfg, stage=stage, max_fields=max_fields)
        rig.use(controller, params)
        return rig

    @property
    def device(self) -> str:
        """The name of the stage this rig drives (``daq.device_key``): one daemon per stage."""
        return device_key(self.cfg.driver.name, self.driver)

    # -- the controller --------------------------------------------------------------------

    def params_for(self, name: str) -> dict[str, Any]:
        """The parameters a controller runs with when none are given: ``[controller.params]``
        for the configured controller, none for another (the stage model's tuned ones beneath)."""
        return dict(self.cfg.controller.params) if name == self.cfg.controller.name else {}

    def _stage(self, stage: "StageOrRigs") -> "StageModel | None":
        return self.stage if stage is _RIGS else stage

    def context(self, stage: "StageOrRigs" = _RIGS) -> "ControllerContext":
        """The controllers' context on this rig (``ControllerContext.from_config``): on the
        rig's stage model, or on ``stage`` where one is given."""
        from stagehil.control import ControllerContext

        return ControllerContext.from_config(self.cfg, self._stage(stage), self.caps)

    def make_controller(self, name: str | None = None, params: dict[str, Any] | None = None, *,
                        context: "ControllerContext | None" = None, rounded: bool = True) -> "ControllerBase":
        """A controller built on this rig's context (or ``context``), not put in the loop:
        ``name`` and ``params`` as for :meth:`build`. ``rounded`` False: its output is not
        rounded to the DAC's step (a probe of its small-signal response, as `stagehil tune`'s
        margins measure it)."""
        from stagehil.control import create_controller

        name = name or self.cfg.controller.name
        ctx = context or self.context()
        if not rounded:
            ctx = dataclasses.replace(ctx, u_step_v=0.0)
        return create_controller(name, self.params_for(name) if params is None else params, ctx)

    def reach_limits(self) -> "ReachLimits | None":
        """What the rig's stage can follow within its safety limits, with its controller
        (``stagehil.numerics.reach.ReachLimits``), or None without an identified stage model
        (no KP model or no dynamics: nothing to judge a reference by)."""
        if self.stage is None or self.stage.dynamics is None:
            return None
        from stagehil.numerics.reach import ReachLimits

        s = self.cfg.safety
        name = self.controller.name if self.controller is not None else self.cfg.controller.name
        return ReachLimits.of(self.stage, dt_s=self.cfg.period_s, u_min_v=s.u_min_v, u_max_v=s.u_max_v,
                              slew_v_per_s=s.slew_v_per_s, controller=name)

    def safety_limits(self, stage: "StageOrRigs" = _RIGS) -> "SafetyLimits":
        """The loop's safety supervisor on this rig (``SafetyLimits.from_config``), on the rig's
        stage model or ``stage``."""
        from stagehil.runtime.safety import SafetyLimits

        return SafetyLimits.from_config(self.cfg, self.caps, self._stage(stage))

    def use(self, controller: str | None = None, params: dict[str, Any] | None = None, *,
            stage: "StageOrRigs" = _RIGS) -> "Cycle":
        """Build the controller (``name`` and ``params`` as for :meth:`build`) and its cycle, on
        the rig's stage model or on ``stage`` (a new model: it becomes the rig's), and put them
        in the loop. A running rig keeps going from where its output is: the new cycle's slew
        limit starts at the old one's last output, and a latched fault's code stays in its
        rows. Raises, changing nothing, when they cannot be built."""
        from stagehil.runtime.cycle import Cycle

        new_stage = self._stage(stage)
        ctl = self.make_controller(controller, params, context=self.context(new_stage))
        cycle = Cycle(driver=self.driver, controller=ctl, io=self.cfg.io, safety=self.safety_limits(new_stage),
                      dt_s=self.cfg.period_s)
        if self.max_fields is not None and len(cycle.fields) > self.max_fields:
            raise StagehilError(f"controller {ctl.name!r} has more than {self.max_fields} telemetry fields")
        if self.cycle is not None:
            cycle.safety.reset(self.cycle.safety.u_last)
            cycle.fault_code = self.cycle.fault_code
        self.stage, self.controller, self.cycle = new_stage, ctl, cycle
        return cycle

    def warm_up(self, y_um: float, hold_u_v: float, *, steps: int = WARMUP_STEPS) -> None:
        """Step every controller this rig could be switched to, each a new one on the rig's
        context (the one in the loop with its parameters, the others with none given), ``steps``
        times around ``y_um``; then the safety supervisor's kernel, and two hold cycles of
        ``hold_u_v`` (the driver's kernels), which write that output. Their compiled kernels are
        then loaded (compiled, on a fresh cache) now, not inside a timed cycle. A controller
        that cannot be built here is skipped: it cannot be switched to either."""
        from stagehil.control import controller_names

        window = np.full(3, y_um)
        ctx = self.context()
        current = self.controller
        for name in controller_names():
            params = current.params.model_dump() if current is not None and name == current.name else {}
            try:
                ctl = self.make_controller(name, params, context=ctx)
            except StagehilError:
                continue
            for i in range(steps):
                ctl.step(y_um + 0.01 * math.sin(0.05 * i), window)
        cycle = self._require_cycle()
        cycle.safety.warm_up()
        scratch = np.empty(len(cycle.fields))
        for _ in range(2):
            cycle.hold(0, hold_u_v, scratch)

    # -- the driver ------------------------------------------------------------------------

    def open(self) -> "Rig":
        """Bring the driver up for the configured period and channels. If that fails, the
        outputs are put safe and the driver closed before the error is raised."""
        if self._opened:
            raise StagehilError("the rig is already open; close() it first")
        io = self.cfg.io
        self._opened = True  # from here on close() has something to undo, even a half-done open
        try:
            self.driver.open(self.cfg.period_s, (io.ai_channel,), (io.ao_channel,))
        except BaseException:
            self._close_after_error()
            raise
        return self

    def close(self) -> None:
        """The outputs to the safe state, then the driver closed: both always tried (a failed
        ``safe_state`` still closes; its error is raised after). Does nothing if not open."""
        if not self._opened:
            return
        self._opened = False
        try:
            self.driver.safe_state()
        finally:
            self.driver.close()

    def _close_after_error(self) -> None:
        """``close`` on the way out of an error: that error says more than one of these."""
        try:
            self.close()
        except Exception:
            pass

    def __enter__(self) -> "Rig":
        return self.open()

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self._close_after_error()

    def read_position(self) -> float:
        """One read of the position (um), outside the loop: where the stage is now."""
        return self._require_cycle().read_position()

    def ramp_in(self, ref: "Reference", cycles: int | None = None) -> np.ndarray:
        """The setpoints to play from where the stage is: the position read now, ``ref``
        blended in from it (``with_ramp_in``), with the look-ahead of the last sample
        (``Reference.padded``) and that sample held for as long as ``cycles`` needs, so that
        ``yd[k : k + 3]`` is the setpoint window of every cycle ``k < max(cycles, ref.n)``."""
        from stagehil.numerics.reference import with_ramp_in

        yd = with_ramp_in(ref, self.read_position()).padded(2)
        if cycles is not None and yd.size < cycles + 2:  # hold the last setpoint after the end of the reference
            yd = np.concatenate((yd, np.full(cycles + 2 - yd.size, yd[-1])))
        return yd

    def _require_cycle(self) -> "Cycle":
        if self.cycle is None:
            raise StagehilError("this rig has no controller yet: build it with Rig.build, or call use() first")
        return self.cycle
