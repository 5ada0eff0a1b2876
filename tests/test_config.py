"""Config files: validation with key paths, defaults, relative paths, the `config check` command."""

from __future__ import annotations

import pytest

from conftest import SIM_CONFIG, run_cli_at_once
from stagehil.config import load_config
from stagehil.runtime.daq import create_driver
from stagehil.errors import ConfigError


def test_the_default_config_is_valid_and_means_what_it_says():
    cfg = load_config(SIM_CONFIG)
    assert cfg.loop.rate_hz == 10_000
    assert cfg.driver.name == "sim"
    assert cfg.identify.levels == 60
    assert cfg.model_path == (SIM_CONFIG.parent / "../models/sim-kp.json").resolve()
    create_driver(cfg.driver.name, cfg.driver.options)  # its [driver.options] validate too


@pytest.mark.parametrize(
    "text, match",
    [
        ("[loop]\nrate_hz = 10000\nratehz = 5\n", r"loop\.ratehz: unknown key"),
        ("[safety]\nu_max_v = 'lots'\n", r"safety\.u_max_v: Input should be a valid number"),
        ("[safety]\nu_min_v = 50.0\nu_max_v = 10.0\n", r"u_min_v \(50.0\) must be below u_max_v"),
        ("[identify]\nlevels = 0\n", r"identify\.levels: Input should be greater than or equal to 1"),
        ("[loop]\nrealtime = 'sometimes'\n", r"loop\.realtime"),
        ("[telemetery]\npub = 'tcp://*:5555'\n", r"telemetery: unknown key"),
        ("[loop\nrate_hz = 1\n", r"not valid TOML"),
    ],
)
def test_bad_config_names_the_key_path(config_file, text, match):
    with pytest.raises(ConfigError, match=match):
        load_config(config_file(text))


def test_driver_options_are_validated_by_the_driver_with_their_key_path():
    with pytest.raises(ConfigError, match=r"driver\.options\.resonanse_hz: unknown key"):
        create_driver("sim", {"resonanse_hz": 800.0})
    with pytest.raises(ConfigError, match=r"driver\.options\.noise_nm_rms"):
        create_driver("sim", {"noise_nm_rms": "quiet"})


def test_unknown_driver_lists_the_registered_ones():
    with pytest.raises(LookupError, match=r"no DAQ driver named 'pci9999'.*registered: .*sim"):
        create_driver("pci9999", {})


def test_relative_model_path_is_relative_to_the_config_file(config_file, tmp_path):
    cfg = load_config(config_file("[model]\npath = 'models/x.json'\n"))
    assert cfg.model_path == (tmp_path / "models" / "x.json").resolve()


def test_config_check_command(config_file, kp_config):
    ok, bad = run_cli_at_once(  # both at once
        ("config", "check", str(kp_config[1])),  # the shipped config, with an identified model
        ("config", "check", str(config_file("[driver.options]\nhysteresis = 'magic'\n"))))
    assert ok.returncode == 0 and "ok" in ok.stdout
    assert bad.returncode == 2
    assert "driver.options.hysteresis" in bad.stderr
    assert bad.stdout == ""
