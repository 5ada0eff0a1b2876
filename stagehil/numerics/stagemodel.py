"""The stage model: what `stagehil identify` measured of a stage and what `stagehil tune`
designed for it, as one typed object, and its versioned document (no file I/O here: that is
``stagehil.runtime.stagefile``).

    StageModel
      kp           KPModel: the hysteresis and creep, piezo V -> um (``stagehil.numerics.hysteresis``)
      dynamics     StageDynamics or None: every identified mode, the delay, the noise floor and the
                   measured response (``stagehil.numerics.dynamics``)
      controllers  {name: TunedController}: the parameters, their stability margins, the loop
                   rate they hold for, the reason a controller is refused; who wrote them
      provenance   Provenance: the fit (method, levels, statistics), what it was fitted on, the
                   config it came from, stagehil's version, when

The document (JSON, ``to_dict`` / ``from_dict``)::

    {"format": "stagehil.stage-model", "version": 3,
     "kp": {"mesh": {"u_min", "u_max", "levels", "kernels"}, "weights", "offset", "creep"},
     "dynamics": {...} | null, "controllers": {name: {...}}, "provenance": {...}}

The version goes on from the files before it, which were KP models with a free-form dict
beside them: ``"stagehil.kp-model"`` version 1 (the KP part, ``fit`` and ``fitted_on`` at
the top level) and version 2 (also ``dynamics`` and ``controllers`` there). ``from_dict``
reads both and migrates them in memory (keys it does not know go to ``provenance.notes``, so
nothing a file held is lost); anything else, a later version included, is a
``ModelFileError`` that says what to do.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

import pydantic
from pydantic import BaseModel, ConfigDict

from stagehil.errors import ModelFileError, format_validation_error
from stagehil.numerics.dynamics import StageDynamics
from stagehil.numerics.hysteresis import FitStats, KPModel

FORMAT = "stagehil.stage-model"
VERSION = 3
LEGACY_FORMAT = "stagehil.kp-model"  # versions 1 and 2, migrated on reading
LEGACY_VERSIONS = (1, 2)
_KP_KEYS = ("mesh", "weights", "offset", "creep")  # the KP part, at the top level of a legacy file


class _Record(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SavedMargins(_Record):
    """A controller's stability margins as `stagehil tune` measured them
    (``stagehil.numerics.margins.Margins``): None where the loop has no such crossing (a
    controller without feedback has no crossings and a sensitivity peak of 0 dB); ``unstable``
    says why a candidate had no margins at all."""

    gain_margin_db: float | None = None
    phase_margin_deg: float | None = None
    sensitivity_peak_db: float | None = None
    crossover_hz: float | None = None
    phase_crossover_hz: float | None = None
    encirclements: int | None = None
    unstable: str | None = None


class TunedController(_Record):
    """What the stage model says about one controller: the parameters to run it with on this
    stage, at the loop rate ``rate_hz`` only (``stagehil.control.resolve_params`` refuses them
    at another), their margins, and ``refused`` (the reason, when no parameters meet the
    margins). ``source``: ``"identify"`` (its defaults judged) or ``"tune"`` (designed).
    ``follows_hz``: the fastest rate `stagehil tune` found it following on the identified
    model (a sine and a triangle over half the reachable range, no fault, the error under 10 %
    of the range); a reference faster than that is refused for it at load
    (``stagehil.numerics.reach``). None: not judged (`identify`'s defaults, or a file from
    before tune judged it)."""

    params: dict[str, Any]
    margins: SavedMargins | None = None
    refused: str | None = None
    source: str | None = None
    rate_hz: float | None = None
    follows_hz: float | None = None


class FitRecord(_Record):
    """How well the KP model reproduced one signal (``stagehil.numerics.hysteresis.FitStats``)."""

    signal: str
    samples: int
    max_error_pct: float
    rms_error_pct: float
    max_error: float
    rms_error: float
    output_range: float

    @classmethod
    def of(cls, stats: FitStats) -> "FitRecord":
        return cls(**stats.as_dict())


class FittedOn(_Record):
    """What the model was fitted on: the driver, the loop rate, the excitation played."""

    driver: str | None = None
    driver_options: dict[str, Any] = {}
    rate_hz: float | None = None
    samples: int | None = None
    lag_samples: int | None = None
    sensor_rail_pct: float | None = None  # of the KP samples, read at the sensor's rails
    excitation: dict[str, Any] = {}  # seed, reversals, slew_v_per_s
    units: dict[str, str] = {"input": "piezo V", "output": "um"}


class Provenance(_Record):
    """Where the model came from. Every field may be unknown (None) in a migrated file: the
    files before version 3 carried no config, version or time."""

    method: str | None = None  # "nnls" or "lms"
    levels: int | None = None  # [identify] levels: L of the KP mesh
    fit_seconds: float | None = None
    training: FitRecord | None = None
    validation: FitRecord | None = None
    fitted_on: FittedOn | None = None
    config: dict[str, Any] | None = None  # the config identify ran with (as the config's JSON)
    config_path: str | None = None
    stagehil_version: str | None = None
    created_utc: str | None = None  # ISO 8601
    migrated_from: str | None = None  # e.g. "stagehil.kp-model 2": the file's own format, read
    notes: dict[str, Any] = {}  # what a migrated file held that no field above is for


@dataclass(frozen=True)
class StageModel:
    """The identified stage (module docstring). The KP model is the one the loop runs on: a
    controller takes its own copy (``ControllerContext.require_model``)."""

    kp: KPModel
    dynamics: StageDynamics | None = None
    controllers: Mapping[str, TunedController] = field(default_factory=dict)
    provenance: Provenance = Provenance()

    def __repr__(self) -> str:
        dyn = "none" if self.dynamics is None else f"{self.dynamics.resonance_hz:.0f} Hz"
        return f"StageModel({self.kp!r}, dynamics {dyn}, controllers {sorted(self.controllers)})"

    def tuned(self, name: str) -> TunedController | None:
        """What the model says about controller ``name``, or None."""
        return self.controllers.get(name)

    def with_controllers(self, entries: Mapping[str, TunedController]) -> "StageModel":
        """A model with ``entries`` over its controllers (the others kept)."""
        return dataclasses.replace(self, controllers={**self.controllers, **entries})

    def to_dict(self) -> dict[str, Any]:
        """The document of the current version (module docstring); floats as they are (JSON
        numbers round-trip a float64 exactly)."""
        return {
            "format": FORMAT,
            "version": VERSION,
            "kp": self.kp.to_dict(),
            "dynamics": None if self.dynamics is None else self.dynamics.as_dict(),
            "controllers": {name: c.model_dump(mode="json") for name, c in self.controllers.items()},
            "provenance": self.provenance.model_dump(mode="json"),
        }

    @classmethod
    def from_dict(cls, doc: Any, *, source: str = "stage model") -> "StageModel":
        """The model of a document of this version, or of a legacy one migrated (module
        docstring). ``source`` names it in errors (the file's path). Raises ``ModelFileError``."""
        if not isinstance(doc, dict):
            raise ModelFileError(f"{source}: not a stagehil stage model (a JSON object was expected); {_REMAKE}")
        fmt, version = doc.get("format"), doc.get("version")
        if fmt == FORMAT and version == VERSION:
            return _current(doc, source)
        if fmt == LEGACY_FORMAT and version in LEGACY_VERSIONS:
            return _migrate(doc, source)
        if fmt in (FORMAT, LEGACY_FORMAT):
            raise ModelFileError(
                f"{source}: {fmt} version {version!r} is not one this stagehil reads ({_READS}): a file of a newer "
                f"stagehil needs that version; or run `stagehil identify` to make the model again")
        raise ModelFileError(f"{source}: not a stagehil stage model (\"format\" is {fmt!r}, expected {FORMAT!r}); {_REMAKE}")


_READS = f"{FORMAT} {VERSION}, {LEGACY_FORMAT} " + " and ".join(map(str, LEGACY_VERSIONS))
_REMAKE = "point [model] path at the file `stagehil identify` writes, or run `stagehil identify` to make one"


def _current(doc: dict[str, Any], source: str) -> StageModel:
    extra = sorted(set(doc) - {"format", "version", "kp", "dynamics", "controllers", "provenance"})
    if extra:
        raise ModelFileError(f"{source}: unknown key(s) {', '.join(extra)} in a {FORMAT} {VERSION} file; {_REMAKE}")
    kp = doc.get("kp")
    if not isinstance(kp, dict):
        raise ModelFileError(f"{source}: no \"kp\" object (the KP model); {_REMAKE}")
    return _assemble(source, kp, doc.get("dynamics"), doc.get("controllers"), doc.get("provenance") or {})


def _migrate(doc: dict[str, Any], source: str) -> StageModel:
    """A ``stagehil.kp-model`` 1 or 2 document: the KP part and the free-form keys at its top
    level, into the typed parts."""
    fit = doc.get("fit") if isinstance(doc.get("fit"), dict) else {}
    mesh = doc.get("mesh")
    known = {"format", "version", *_KP_KEYS, "dynamics", "controllers", "fit", "fitted_on"}
    notes = {k: v for k, v in doc.items() if k not in known}
    if "fit" in doc and not isinstance(doc["fit"], dict):
        notes["fit"] = doc["fit"]
    provenance = {
        "method": fit.get("method"),
        "levels": mesh.get("levels") if isinstance(mesh, dict) else None,
        "fit_seconds": fit.get("fit_seconds"),
        "training": fit.get("training"),
        "validation": fit.get("validation"),
        "fitted_on": doc.get("fitted_on"),
        "migrated_from": f"{LEGACY_FORMAT} {doc['version']}",
        "notes": notes,
    }
    kp = {k: doc[k] for k in _KP_KEYS if k in doc}
    return _assemble(source, kp, doc.get("dynamics"), doc.get("controllers"), provenance)


def _assemble(source: str, kp_doc: dict[str, Any], dynamics_doc: Any, controllers_doc: Any,
              provenance_doc: Any) -> StageModel:
    kp = KPModel.from_dict(kp_doc, source=source)
    dynamics = None
    if dynamics_doc:
        try:
            dynamics = StageDynamics.from_dict(dynamics_doc)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ModelFileError(f"{source}: the identified dynamics are malformed ({exc!r}); "
                                 "run `stagehil identify` again") from None
    if controllers_doc is not None and not isinstance(controllers_doc, dict):
        raise ModelFileError(f"{source}: \"controllers\" must be an object of controller names; "
                             "run `stagehil tune` again")
    controllers = {}
    for name, entry in (controllers_doc or {}).items():
        controllers[name] = _validated(TunedController, entry, f"controllers.{name}", source,
                                       "run `stagehil tune` again")
    provenance = _validated(Provenance, provenance_doc, "provenance", source, "run `stagehil identify` again")
    return StageModel(kp=kp, dynamics=dynamics, controllers=controllers, provenance=provenance)


def _validated(model: type[BaseModel], doc: Any, where: str, source: str, fix: str):
    try:
        return model.model_validate(doc)
    except pydantic.ValidationError as exc:
        raise ModelFileError(f"{source}: {format_validation_error(exc, where=where, subject='stage model')}; {fix}") from None
