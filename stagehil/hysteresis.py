"""The public import path of the KP hysteresis API (the design contract), for outside code.

It re-exports :mod:`stagehil.numerics.hysteresis`, and keeps the contract's file methods:
``model.save(path)`` and ``KPModel.load(path)`` read and write a stage-model file (its KP part)
through :mod:`stagehil.runtime.stagefile`, since the numeric core itself does no I/O. stagehil
imports from the modules themselves.

    from stagehil.hysteresis import KPModel, KPOperator, identify_nnls
    model = identify_nnls(KPOperator(0.0, 100.0, 60), u, y)
    model.save("kp.json")                    # a stage-model file holding this KP model
    again = KPModel.load("kp.json")          # the KP model of any stage-model file, migrated
"""

from __future__ import annotations

import os
from pathlib import Path

from stagehil.numerics import hysteresis as _core
from stagehil.numerics.hysteresis import KPOperator, kernel_count
from stagehil.numerics.stagemodel import StageModel
from stagehil.runtime.stagefile import load_stage_model, save_stage_model

__all__ = ["KPModel", "KPOperator", "identify_lms", "identify_nnls", "kernel_count"]


class KPModel(_core.KPModel):
    """:class:`stagehil.numerics.hysteresis.KPModel`, with the contract's ``save`` and ``load``."""

    def save(self, path: str | os.PathLike) -> Path:
        """Write a stage-model file holding this KP model alone (no dynamics, nothing tuned);
        atomic. Returns the path."""
        return save_stage_model(StageModel(kp=self), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "KPModel":
        """The KP model of the stage-model file at ``path`` (of any version: migrated)."""
        return _public(load_stage_model(path).kp)


def _public(model: _core.KPModel) -> KPModel:
    # The same object, seen through the subclass that adds only methods (no state): no copy of
    # the weights or of the operator's memory.
    model.__class__ = KPModel
    return model


def identify_nnls(*args, **kwargs) -> KPModel:
    """:func:`stagehil.numerics.hysteresis.identify_nnls`, its model with ``save``."""
    return _public(_core.identify_nnls(*args, **kwargs))


def identify_lms(*args, **kwargs) -> KPModel:
    """:func:`stagehil.numerics.hysteresis.identify_lms`, its model with ``save``."""
    return _public(_core.identify_lms(*args, **kwargs))


identify_nnls.__doc__ = f"{identify_nnls.__doc__}\n\n{_core.identify_nnls.__doc__}"
identify_lms.__doc__ = f"{identify_lms.__doc__}\n\n{_core.identify_lms.__doc__}"
