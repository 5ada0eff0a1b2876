"""The tuning procedure: coordinate search on the tuning reference, the same for every controller."""

from __future__ import annotations

import math

import pytest

from conftest import SIM_CONFIG
from stagehil import tune
from stagehil.config import load_config


def test_coordinate_search_keeps_the_better_value(monkeypatch):
    monkeypatch.setattr(tune, "TUNING_GRIDS", {"pid": {"ki_per_s": [30.0, 1500.0], "lead_samples": [0, 2]}})
    monkeypatch.setattr(tune, "TUNING_DURATION_S", 1.5)
    monkeypatch.setattr(tune, "TUNING_SETTLE_S", 0.5)
    cfg = load_config(SIM_CONFIG)
    result = tune.tune(cfg, "pid", passes=1)
    assert result["reference"] == "multisine"  # never an evaluation reference
    assert result["params"]["ki_per_s"] == 1500.0  # the default: a weak integrator tracks worse
    # the default, two ki trials (one equal to the default is skipped), one lead trial
    assert result["evaluations"] == 3
    slow = tune.objective(cfg, "pid", {**result["params"], "ki_per_s": 30.0}, None, reference="multisine")
    assert result["rms_error_um"] < slow


def test_a_failing_candidate_counts_as_infinitely_bad():
    cfg = load_config(SIM_CONFIG)
    assert tune.objective(cfg, "pid", {"kp": -1.0}, None, reference="multisine") == math.inf


def test_every_controller_has_a_grid_over_its_own_parameters():
    from stagehil.control import controller_class, controller_names

    for name in controller_names():
        grid = tune.TUNING_GRIDS[name]
        fields = controller_class(name).Params.model_fields
        assert set(grid) <= set(fields), name
        for key, values in grid.items():
            assert len(values) >= 2, (name, key)


@pytest.mark.parametrize("name", ["adaptive-kp"])
def test_the_papers_law_is_tuned_over_the_papers_parameters_only(name):
    assert set(tune.TUNING_GRIDS[name]) == {"surface_hz", "eta_v_per_um", "kappa", "gamma", "dead_zone_um"}
