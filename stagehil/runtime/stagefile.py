"""The stage-model file (``[model] path``): reading it, migrating it, writing it.

The one place a stage model meets the file system; the model and its document are
``stagehil.numerics.stagemodel``. A file of an earlier format is migrated in memory when read
and left as it is on disk until it is written again (``stagehil tune`` writes it in the
current format). Every defect is a ``ModelFileError`` naming the file and how to fix it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from stagehil.errors import ModelFileError
from stagehil.numerics.stagemodel import StageModel


def load_stage_model(path: str | os.PathLike) -> StageModel:
    """The stage model in the file at ``path``, migrated if it is of an earlier format."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ModelFileError(f"{path}: no such stage-model file; run `stagehil identify` to make one") from None
    except IsADirectoryError:
        raise ModelFileError(f"{path}: a directory, not a stage-model file; point [model] path at a file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{path}: not a JSON stage-model file ({exc}); run `stagehil identify` to make it again") from None
    return StageModel.from_dict(doc, source=str(path))


def load_stage_model_if_any(path: str | os.PathLike) -> StageModel | None:
    """The stage model at ``path``, or None if no file is there (yet).

    For the callers that can run without a model (the loop, `simulate`, `bench loop`, `tune`:
    a controller that needs one says so when it is built); a file that is there but defective
    is a ``ModelFileError``, never taken for a missing one. Pass ``cfg.model_path``.
    """
    path = Path(path)
    if not path.exists():
        return None
    return load_stage_model(path)


def save_stage_model(model: StageModel, path: str | os.PathLike) -> Path:
    """Write ``model`` at ``path`` in the current format, atomically (a temporary file beside
    it, then renamed over it: a crash never leaves half a file, and a reader sees the old
    model or the new one). Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(model.to_dict(), indent=1) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path
