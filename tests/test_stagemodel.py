"""The stage model and its file: today's format round-trips, the files of earlier versions load
migrated to what they gave, and anything else is refused with a message that says what to do.

``tests/fixtures/kp-model-v2.json`` is a stage-model file as stagehil wrote it before the
stage model got its own format (``"stagehil.kp-model"`` version 2, made by the real
`stagehil identify` and `stagehil tune`: see ``kp-model-v2.toml``), and
``kp-model-v2.expected.json`` what the code of that time computed from it. Nothing here writes
into ``tests/fixtures``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from stagehil.config import load_config
from stagehil.control import ControllerContext, ControllerRefused, controller_names, create_controller, resolve_params
from stagehil.errors import ModelFileError, ParameterError
from stagehil.numerics.stagemodel import FORMAT, VERSION, StageModel, TunedController
from stagehil.runtime.stagefile import load_stage_model, load_stage_model_if_any, save_stage_model

FIXTURES = Path(__file__).resolve().parent / "fixtures"
V2_FILE = FIXTURES / "kp-model-v2.json"
V2_CONFIG = FIXTURES / "kp-model-v2.toml"
EXPECTED = json.loads((FIXTURES / "kp-model-v2.expected.json").read_text())


@pytest.fixture
def v2_file(tmp_path) -> Path:
    """A copy of the version 2 file (the migration reads it; a test may write beside it)."""
    return Path(shutil.copy(V2_FILE, tmp_path / "kp.json"))


@pytest.fixture(scope="module")
def cfg():
    return load_config(V2_CONFIG)  # the config that made the file: its loop rate is the one it was tuned at


def _kp_outputs(model: StageModel) -> tuple[np.ndarray, np.ndarray]:
    """``run`` and ``predict`` of the KP model on the fixture's voltages, each from a reset memory."""
    u = np.asarray(EXPECTED["u_v"])
    model.kp.reset()
    h = model.kp.run(u)
    model.kp.reset()
    p = model.kp.predict(u)
    model.kp.reset()
    return h, p


# The KP output is a sum of a few kernel weights that come back from the file exactly; the
# expected values were computed by the same arithmetic on another run (possibly another CPU,
# whose BLAS may sum in another order): equal within rounding, 1e-9 um on outputs below 100 um.
KP_ATOL_UM = 1e-9


def _same_as_before(model: StageModel, cfg) -> None:
    """``model`` gives what the code that wrote the version 2 file computed from it."""
    h, p = _kp_outputs(model)
    assert_allclose(h, EXPECTED["kp_um"], rtol=0, atol=KP_ATOL_UM)
    assert_allclose(p, EXPECTED["predict_um"], rtol=0, atol=KP_ATOL_UM)
    assert_allclose(model.kp.output_range, EXPECTED["output_range_um"], rtol=0, atol=KP_ATOL_UM)
    assert model.dynamics.as_dict() == EXPECTED["dynamics"]  # numbers read from the file, not computed
    ctx = ControllerContext.from_config(cfg, model)
    assert ctx.delay_samples == EXPECTED["plant"]["delay_samples"]
    # the same closed form of the same resonance: within rounding of exp and cos
    assert_allclose([ctx.plant.a1, ctx.plant.a2, ctx.plant.b0, ctx.plant.b1], EXPECTED["plant"]["coefficients"],
                    rtol=1e-12)
    for name in controller_names():
        before = EXPECTED["controllers"][name]
        if "refused" in before:
            with pytest.raises(ControllerRefused) as info:
                resolve_params(name, None, ctx)
            assert str(info.value) == before["refused"]
        else:
            assert resolve_params(name, None, ctx) == before["params"]


def test_a_version_2_file_loads_migrated_and_gives_what_it_gave(v2_file, cfg):
    model = load_stage_model(v2_file)
    _same_as_before(model, cfg)
    assert model.provenance.migrated_from == "stagehil.kp-model 2"
    assert model.provenance.method == "nnls" and model.provenance.levels == 4
    assert model.provenance.fitted_on.driver == "sim" and model.provenance.fitted_on.lag_samples == 10
    assert model.provenance.validation.signal == "paper complex wave"
    assert model.provenance.notes == {}  # every key of the file went to a typed part
    pid = model.tuned("pid")
    assert pid.source == "tune" and pid.rate_hz == 10_000.0 and pid.refused is None
    assert pid.margins.gain_margin_db == pytest.approx(9.2, abs=0.1)
    assert json.loads(v2_file.read_text())["version"] == 2  # reading migrates in memory only


def test_a_version_1_file_loads_as_a_kp_model_with_its_fit(v2_file):
    # What version 1 held (no dynamics, no controllers; the KP part and the fit beside it),
    # written as the version 1 code wrote its files, with one key no version knew
    doc = json.loads(v2_file.read_text())
    doc = {k: v for k, v in doc.items() if k not in ("dynamics", "controllers")} | {"version": 1, "lab": "B12"}
    v2_file.write_text(json.dumps(doc))
    model = load_stage_model(v2_file)
    h, _ = _kp_outputs(model)
    assert_allclose(h, EXPECTED["kp_um"], rtol=0, atol=KP_ATOL_UM)
    assert model.dynamics is None and dict(model.controllers) == {}
    assert model.provenance.migrated_from == "stagehil.kp-model 1" and model.provenance.method == "nnls"
    assert model.provenance.notes == {"lab": "B12"}  # kept, and written again with the model
    assert save_stage_model(model, v2_file.with_name("v3.json"))
    assert load_stage_model(v2_file.with_name("v3.json")).provenance.notes == {"lab": "B12"}


def test_the_current_format_round_trips(v2_file, tmp_path, cfg):
    model = load_stage_model(v2_file)
    path = save_stage_model(model, tmp_path / "deeper" / "kp.json")  # the directory is made
    doc = json.loads(path.read_text())
    assert (doc["format"], doc["version"]) == (FORMAT, VERSION) == ("stagehil.stage-model", 3)
    assert set(doc) == {"format", "version", "kp", "dynamics", "controllers", "provenance"}
    back = load_stage_model(path)
    assert back.to_dict() == model.to_dict()
    assert_array_equal(back.kp.weights, model.kp.weights)
    assert back.kp.offset == model.kp.offset
    assert back.provenance == model.provenance and dict(back.controllers) == dict(model.controllers)
    _same_as_before(back, cfg)
    assert not list(path.parent.glob("*.tmp"))  # written beside it and renamed over it


def test_saving_replaces_the_file_whole(v2_file, tmp_path):
    model = load_stage_model(v2_file)
    path = save_stage_model(model, tmp_path / "kp.json")
    entry = TunedController(params={"lead_samples": 1}, source="tune", rate_hz=10_000.0)
    save_stage_model(model.with_controllers({"open-loop": entry}), path)
    back = load_stage_model(path)
    assert back.tuned("open-loop") == entry
    assert back.tuned("pid") == model.tuned("pid")  # the others kept
    assert model.tuned("open-loop") != entry  # with_controllers made a new model


@pytest.mark.parametrize(("doc", "words"), [
    ({"format": "stagehil.stage-model", "version": 4}, ["stagehil.stage-model version 4 is not one this stagehil reads",
                                                        "newer stagehil", "stagehil identify"]),
    ({"format": "stagehil.kp-model", "version": 3}, ["stagehil.kp-model version 3 is not one", "stagehil identify"]),
    ({"format": "stagehil.stage-model"}, ["version None is not one"]),
    ({"format": "ophyd.device", "version": 1}, ["not a stagehil stage model", "'ophyd.device'",
                                                 "point [model] path at the file `stagehil identify` writes"]),
    ({"weights": [1.0]}, ["not a stagehil stage model", "format\" is None"]),
    ([1, 2, 3], ["not a stagehil stage model", "a JSON object was expected"]),
])
def test_a_file_of_an_unknown_version_or_a_foreign_format_is_refused_with_what_to_do(tmp_path, doc, words):
    refused(tmp_path / "m.json", doc, words)


def refused(path: Path, doc, words: list[str]) -> None:
    """``doc`` written at ``path`` is refused by the loader, in a message that starts with the
    path and says each of ``words``."""
    path.write_text(json.dumps(doc))
    with pytest.raises(ModelFileError) as info:
        load_stage_model(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    for w in words:
        assert w in message, message


def test_a_missing_or_unreadable_file(tmp_path):
    with pytest.raises(ModelFileError, match=r"absent.json: no such stage-model file; run `stagehil identify`"):
        load_stage_model(tmp_path / "absent.json")
    assert load_stage_model_if_any(tmp_path / "absent.json") is None
    path = tmp_path / "m.json"
    path.write_text("weights = [1, 2]\n")
    with pytest.raises(ModelFileError, match="not a JSON stage-model file"):
        load_stage_model(path)
    with pytest.raises(ModelFileError, match="not a JSON stage-model file"):
        load_stage_model_if_any(path)  # there but defective: never taken for a missing one
    with pytest.raises(ModelFileError, match="a directory, not a stage-model file"):
        load_stage_model(tmp_path)


@pytest.mark.parametrize(("change", "words"), [
    (lambda d: d["controllers"]["pid"].update(params=[1, 2]),
     ["controllers.pid.params", "stagehil tune"]),
    (lambda d: d["controllers"]["pid"].update(gain=3.0), ["controllers.pid.gain: unknown key"]),
    (lambda d: d["dynamics"].update(delay_samples=-1), ["identified dynamics are malformed", "stagehil identify"]),
    (lambda d: d["kp"].update(weights=d["kp"]["weights"][:-1]), ["needs 15 kernels"]),
    (lambda d: d["provenance"].update(levels="four"), ["provenance.levels", "stagehil identify"]),
    (lambda d: d.update(comment="hi"), ["unknown key(s) comment"]),
    (lambda d: d.pop("kp"), ["no \"kp\" object"]),
])
def test_a_malformed_part_names_the_file_the_part_and_the_fix(v2_file, tmp_path, change, words):
    doc = load_stage_model(v2_file).to_dict()
    change(doc)
    refused(tmp_path / "bad.json", doc, words)


def test_tuned_parameters_are_used_only_at_the_loop_rate_they_were_tuned_at(v2_file, cfg):
    model = load_stage_model(v2_file)
    slower = cfg.model_copy(update={"loop": cfg.loop.model_copy(update={"rate_hz": 5_000.0})})
    ctx = ControllerContext.from_config(slower, model)
    with pytest.raises(ParameterError, match="designed for a 10000 Hz loop, this one runs at 5000 Hz; run `stagehil tune`"):
        create_controller("pid", None, ctx)
    # explicit parameters are the user's: they run, without the tuned ones beneath
    assert resolve_params("pid", {"ki_per_s": 100.0}, ctx) == {"ki_per_s": 100.0}
    assert create_controller("pid", {"ki_per_s": 100.0}, ctx).params.ki_per_s == 100.0
    # at the rate they were tuned at, the tuned ones are beneath the explicit ones
    at_rate = ControllerContext.from_config(cfg, model)
    assert resolve_params("pid", {"kp": 0.0}, at_rate) == {**model.tuned("pid").params, "kp": 0.0}


def test_a_full_size_model_of_the_old_format_loads(cfg):
    """tests/fixtures/sim-kp-v2-full.json: a full-size model (L = 60, every controller tuned)
    that the code before the stage model's own format wrote (`stagehil reproduce` left it in
    docs/reproduce/ then), as a lab has them."""
    path = Path(__file__).resolve().parent / "fixtures" / "sim-kp-v2-full.json"
    doc = json.loads(path.read_text())
    assert (doc["format"], doc["version"]) == ("stagehil.kp-model", 2)
    model = load_stage_model(path)
    assert model.kp.operator.levels == 60 and model.kp.weights.tolist() == doc["weights"]
    assert model.dynamics.as_dict() == doc["dynamics"]
    # every value of the file in a typed field (exclude_unset: the keys the file had)
    assert {n: c.model_dump(exclude_unset=True) for n, c in model.controllers.items()} == doc["controllers"]
    assert model.provenance.fitted_on.model_dump(exclude_unset=True) == doc["fitted_on"]
    assert model.provenance.training.model_dump() == doc["fit"]["training"]


def test_the_public_hysteresis_path_keeps_the_contracts_save_and_load(tmp_path):
    """design.md's ``stagehil.hysteresis``: ``identify_nnls(...)`` gives a model with ``save(path)``,
    ``KPModel.load(path)`` reads it back (or the KP part of any stage-model file, migrated), and
    what was saved is a stage-model file stagehil loads (the numeric core itself writes nothing)."""
    import numpy as np

    from stagehil.hysteresis import KPModel, KPOperator, identify_nnls
    from stagehil.runtime.stagefile import load_stage_model

    u = np.concatenate([np.linspace(0.0, 100.0, 400), np.linspace(100.0, 20.0, 300), np.linspace(20.0, 70.0, 200)])
    model = identify_nnls(KPOperator(0.0, 100.0, 10), u, 0.75 * u + 0.002 * u**1.5)
    path = model.save(tmp_path / "kp.json")
    again = KPModel.load(path)
    assert isinstance(again, KPModel)
    np.testing.assert_array_equal(again.weights, model.weights)
    stage = load_stage_model(path)
    assert stage.dynamics is None and not stage.controllers
    np.testing.assert_array_equal(stage.kp.weights, model.weights)
    older = KPModel.load(FIXTURES / "kp-model-v2.json")  # a file of an earlier format, migrated
    assert older.weights.size == older.operator.size
