"""Learned tables on disk, beside the stage model: ``<model>.learned/<key>.json``.

One file per reference, loop rate and controller (``stagehil.numerics.learning.reference_key``).
Each records the stage model it was learned on (:func:`stage_fingerprint`: the identified KP
model and dynamics); a table of another identification is stale and not used, so a new
`stagehil identify` invalidates every table without deleting anything. Written atomically.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from stagehil.errors import StagehilError
from stagehil.numerics.learning import LearnedTable
from stagehil.numerics.stagemodel import StageModel

FORMAT, VERSION = "stagehil-learned", 1


def stage_fingerprint(model: StageModel | None) -> str:
    """The identification a table was learned on: a hash of the KP model and the dynamics
    (not of the tuned controllers: the table's key names the controller)."""
    if model is None:
        return "none"
    doc = model.to_dict()
    text = json.dumps({"kp": doc.get("kp"), "dynamics": doc.get("dynamics")}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def table_path(model_path: str | os.PathLike, key: str) -> Path:
    """Where the table of ``key`` lives beside the stage-model file ``model_path``."""
    model_path = Path(model_path)
    return model_path.with_name(model_path.stem + ".learned") / f"{key}.json"


def load_table(path: Path, *, fingerprint: str) -> tuple[LearnedTable | None, str]:
    """The table at ``path`` and why (or why not): ``(table, "saved")``, ``(None, "none")``
    when there is none, ``(None, "stale: ...")`` when it was learned on another identification
    or cannot be read (it is then learned afresh and written over)."""
    if not path.exists():
        return None, "none"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        if doc.get("format") != FORMAT or doc.get("version") != VERSION:
            return None, f"stale: {path.name} is not a version-{VERSION} learned table"
        if doc.get("stage") != fingerprint:
            return None, "stale: learned on another identification of the stage"
        return LearnedTable.from_dict(doc["table"]), "saved"
    except (OSError, ValueError, KeyError, TypeError, StagehilError) as exc:
        return None, f"stale: {path.name} cannot be read ({exc})"


def save_table(path: Path, table: LearnedTable, *, fingerprint: str, meta: dict) -> Path:
    """Write ``table`` at ``path`` (its directory made), with what it is for in ``meta``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {"format": FORMAT, "version": VERSION, "stage": fingerprint, **meta, "table": table.to_dict()}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path
