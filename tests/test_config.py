"""Config files: validation with key paths, defaults, relative paths, the `config check` command."""

from __future__ import annotations

import argparse
import json

import pytest

from harness import SIM_CONFIG, run_cli_at_once
from stagehil.config import load_config, parse_override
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


# -- overrides (load_config's, the command line's --set) ------------------------------------


def test_overrides_set_keys_by_dotted_path_over_the_file():
    cfg = load_config(SIM_CONFIG, overrides={"loop.realtime": "off", "driver.options.seed": 7,
                                             "command.bind": "tcp://127.0.0.1:0", "recorder.dir": "runs"})
    assert cfg.loop.realtime == "off" and cfg.loop.rate_hz == 10_000  # the rest as the file says
    assert cfg.driver.options["seed"] == 7 and cfg.driver.options["travel_um"] == 100.0
    assert cfg.command.bind == "tcp://127.0.0.1:0"
    assert cfg.recorder_dir == (SIM_CONFIG.parent / "runs").resolve()  # a table the file lacks; relative to the file
    assert load_config(SIM_CONFIG) == load_config(SIM_CONFIG, overrides={})


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"loop.ratehz": 5}, r"loop\.ratehz: unknown key"),  # the same errors as in the file
        ({"safety.u_max_v": "lots"}, r"safety\.u_max_v: Input should be a valid number"),
        ({"telemetery.pub": "tcp://*:5555"}, r"telemetery: unknown key"),
        ({"loop.rate_hz.x": 1}, r"override 'loop\.rate_hz\.x': loop\.rate_hz is a value, not a table"),
        ({"loop..rate_hz": 1}, r"a key path is names separated by dots"),
    ],
)
def test_a_bad_override_is_the_error_the_file_would_give(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config(SIM_CONFIG, overrides=overrides)


@pytest.mark.parametrize(
    "text, expected",
    [
        ("loop.rate_hz=5000", ("loop.rate_hz", 5000)),
        ("safety.slew_v_per_s=1e5", ("safety.slew_v_per_s", 1e5)),
        ("telemetry.curve=true", ("telemetry.curve", True)),
        ('command.bind="tcp://127.0.0.1:0"', ("command.bind", "tcp://127.0.0.1:0")),
        ("command.bind=tcp://127.0.0.1:0", ("command.bind", "tcp://127.0.0.1:0")),  # not TOML: the text
        ("loop.realtime=off", ("loop.realtime", "off")),
        ('driver.options.seed="3"', ("driver.options.seed", "3")),  # quoted: a string
        ("controller.name=", ("controller.name", "")),
        ("model.path=a = 1", ("model.path", "a = 1")),  # only the first = splits
    ],
)
def test_parse_override_reads_toml_values_else_text(text, expected):
    assert parse_override(text) == expected


def test_parse_override_needs_key_and_value():
    for bad in ("loop.rate_hz", "=5"):
        with pytest.raises(ValueError, match="KEY=VALUE"):
            parse_override(bad)


def test_port_0_asks_the_system_for_a_port_and_two_such_binds_are_not_the_same_address():
    cfg = load_config(SIM_CONFIG, overrides={"command.bind": "tcp://127.0.0.1:0", "telemetry.pub": "tcp://127.0.0.1:0"})
    assert cfg.command.bind == cfg.telemetry.pub
    assert load_config(SIM_CONFIG, overrides={"telemetry.pub": "tcp://*:*"}).telemetry.pub == "tcp://*:*"
    with pytest.raises(ConfigError, match="both 'tcp://127.0.0.1:5556'"):
        load_config(SIM_CONFIG, overrides={"telemetry.pub": "tcp://127.0.0.1:5556"})
    with pytest.raises(ConfigError, match="port 65536 is outside 0..65535"):
        load_config(SIM_CONFIG, overrides={"command.bind": "tcp://127.0.0.1:65536"})


def test_set_on_the_command_line_is_checked_as_the_file_is(config_file):
    config = config_file("[controller]\nname = 'pid'\n[model]\npath = 'none.json'\n")
    ok, unknown, bad_value, no_equals = run_cli_at_once(  # all at once
        ("config", "check", str(config), "--set", "loop.rate_hz=5000", "--set", "controller.name=open-loop", "--json"),
        ("config", "check", str(config), "--set", "loop.realtim=off"),
        ("config", "check", str(config), "--set", "safety.u_max_v=lots"),
        ("config", "check", str(config), "--set", "loop.realtime"))
    assert ok.returncode == 0, ok.stderr
    result = json.loads(ok.stdout)
    assert result["rate_hz"] == 5000 and result["controller"] == "open-loop"
    assert unknown.returncode == 2 and "loop.realtim: unknown key" in unknown.stderr and "Traceback" not in unknown.stderr
    assert bad_value.returncode == 2 and "safety.u_max_v: Input should be a valid number" in bad_value.stderr
    assert no_equals.returncode == 2 and "KEY=VALUE" in no_equals.stderr  # argparse's usage error


def test_every_command_that_reads_a_config_takes_set():
    from stagehil.cli import build_parser

    def parsers(parser, path=()):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, sub in action.choices.items():
                    yield from parsers(sub, (*path, name))
        yield path, parser

    reads_a_config = {path: {a.dest for a in p._actions} for path, p in parsers(build_parser())
                      if "config" in {a.dest for a in p._actions} or path == ("config", "check")}
    assert {("run",), ("identify",), ("tune",), ("simulate",), ("config", "check"), ("bench", "loop"),
            ("ioc",)} <= set(reads_a_config)
    for path, dests in reads_a_config.items():
        assert "overrides" in dests, f"stagehil {' '.join(path)} reads a config but takes no --set"
