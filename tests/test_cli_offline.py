"""The offline verbs from the command line: help texts, what `simulate --help` lists, the
recording a simulation refuses to overwrite, the report's titles and labels, progress on
stderr with `--json` on stdout, and docs/config.md against the models it is generated from.

Runs are short (0.3 s of simulated time): these test the shell around the numerics, which
tests/test_simulate.py and tests/test_record.py test in depth.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil

import numpy as np
import pytest

from harness import ROOT, run_cli, run_cli_json
from stagehil.cli import build_parser
from stagehil.control import controller_class, controller_names
from stagehil.runtime.cycle import BASE_SIGNALS
from stagehil.workflows.record import Recorder, read_recording
from stagehil.numerics.reference import BUILTINS
from stagehil.workflows.report import report_figures

CONTROLLER = "adaptive-kp-inverse"  # one with adaptive estimates (*_hat fields) to plot
SIMULATE = ("simulate", "--controller", CONTROLLER, "--reference", "paper-triangle", "--settle", "0.1")


def _one_json_object(stdout: str) -> dict:
    """stdout is exactly one JSON object and a newline: nothing else was printed there."""
    assert stdout.endswith("\n") and stdout.count("\n") == 1, stdout[:500]
    result = json.loads(stdout)
    assert isinstance(result, dict)
    return result


@pytest.fixture(scope="module")
def recording(tiny_model, tmp_path_factory):
    """A short simulated run recorded through the command line: ``(path, simulate's JSON result)``."""
    _, config = tiny_model
    path = tmp_path_factory.mktemp("recording") / "run.h5"
    result = run_cli_json(*SIMULATE, "--config", str(config), "--duration", "0.3", "--record", str(path))
    return path, result


# -- help --------------------------------------------------------------------------------------

def _missing_help(parser: argparse.ArgumentParser, prog: str) -> list[str]:
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        if isinstance(action, argparse._SubParsersAction):
            described = {a.dest: a.help for a in action._choices_actions}
            for verb, sub in action.choices.items():
                if not described.get(verb):
                    missing.append(f"{prog} {verb}")
                missing += _missing_help(sub, f"{prog} {verb}")
        elif not action.help:
            missing.append(f"{prog} {'/'.join(action.option_strings) or action.dest}")
    return missing


def test_every_verb_and_option_has_help():
    """The whole parser, every verb's included: `stagehil X --help` explains each option."""
    assert _missing_help(build_parser(), "stagehil") == []


def test_simulate_help_lists_every_registered_controller_and_reference():
    proc = run_cli("simulate", "--help")
    assert proc.returncode == 0, proc.stderr
    listed = set(re.findall(r"^  (\S+) ", proc.stdout, re.MULTILINE))
    assert set(controller_names()) <= listed, proc.stdout
    assert set(BUILTINS) <= listed, proc.stdout
    assert "--force" in proc.stdout


# -- simulate --record -------------------------------------------------------------------------

def test_simulate_record_refuses_an_existing_file_and_force_replaces_it(tiny_model, recording, tmp_path):
    _, config = tiny_model
    path = tmp_path / "run.h5"
    shutil.copy(recording[0], path)
    before = path.read_bytes()
    args = (*SIMULATE, "--config", str(config), "--duration", "0.25", "--record", str(path), "--json")

    refused = run_cli(*args)
    assert refused.returncode == 2, refused.stderr  # bad input: running it again cannot help
    assert "exists" in refused.stderr and "--force" in refused.stderr
    assert refused.stdout == ""
    assert path.read_bytes() == before

    replaced = run_cli(*args, "--force")
    assert replaced.returncode == 0, replaced.stderr
    _one_json_object(replaced.stdout)
    data, meta = read_recording(path)
    assert data.size == 2500 and meta["duration_s"] == 0.25  # the new run's, at 10 kHz


# -- report ------------------------------------------------------------------------------------

def test_report_titles_carry_the_error_figures_and_the_run(recording):
    path, result = recording
    figures = report_figures(path)
    assert list(figures) == ["tracking", "control", "estimates", "hysteresis"]
    for fig in figures.values():
        title = fig._suptitle.get_text()
        assert f"controller {CONTROLLER}, reference paper-triangle" in title
        # the same samples simulate measured (after settle_s), printed as the title prints them
        assert f"RMS {result['rms_error_um'] * 1e3:.3g} nm" in title, title
        assert f"max |e| {result['max_abs_error_um'] * 1e3:.3g} nm after 0.1 s settle" in title, title


def test_report_labels_every_signal_with_its_unit_and_meaning(recording):
    path, _ = recording
    figures = report_figures(path)
    signals = {s.name: s for s in (*BASE_SIGNALS, *controller_class(CONTROLLER).signals)}

    estimates = figures["estimates"].axes
    hats = [name for name in signals if name.endswith("_hat")]
    assert len(estimates) == len(hats)
    for ax, name in zip(estimates, hats):
        assert ax.get_ylabel() == f"{name} ({signals[name].unit})"
        assert ax.get_title(loc="left") == signals[name].meaning

    top, bottom = figures["tracking"].axes
    legend = [t.get_text() for t in top.get_legend().get_texts()]
    assert f"yd_um: {signals['yd_um'].meaning}" in legend and f"y_um: {signals['y_um'].meaning}" in legend
    assert top.get_ylabel() == "position (um)" and bottom.get_ylabel() == "e_um (nm)"
    assert figures["control"].axes[0].get_ylabel() == "u_v (V)"
    loop = figures["hysteresis"].axes[0]
    assert loop.get_xlabel().startswith("u_v (V): ") and loop.get_ylabel().startswith("y_um (um): ")
    for fig in figures.values():
        assert fig.axes[-1].get_xlabel() in ("time from the run's start (s)", loop.get_xlabel())


def test_report_of_a_daemon_recording_counts_time_from_its_first_row(tmp_path):
    """A daemon's t is the loop's time since it started; its reference is an object; a latched
    fault ends the settled part."""
    rate, n, t_first = 1000.0, 1000, 123.4
    t = t_first + np.arange(n) / rate
    e = np.where(np.arange(n) % 2 == 0, 0.01, -0.01)  # |e| = 10 nm throughout
    e[900:] = 5.0  # the ramp after a fault: not part of the run's error
    fault = np.where(np.arange(n) >= 900, 3.0, 0.0)
    yd = np.full(n, 20.0)
    cols = {"t": t, "k": np.arange(n) + 123_400.0, "yd_um": yd, "y_um": yd + e, "e_um": e, "u_v": np.full(n, 30.0),
            "ao_v": np.full(n, 3.0), "fault_code": fault, "p_i_v": np.linspace(0, 1, n)}
    path = tmp_path / "daemon-run.h5"
    meta = {"kind": "daemon", "controller": "pid", "params": {}, "reference": {"name": "sine:freq=2", "samples": n}}
    with Recorder(path, list(cols), meta=meta) as rec:
        rec.append(np.column_stack(list(cols.values())))

    figures = report_figures(path)
    assert "estimates" not in figures  # pid has no *_hat fields
    tracking = figures["tracking"]
    title = tracking._suptitle.get_text()
    assert "controller pid, reference sine:freq=2" in title
    assert "RMS 10 nm, max |e| 10 nm" in title, title
    xlabel = tracking.axes[-1].get_xlabel()
    assert "recorded t - 123.4000 s" in xlabel, xlabel
    assert tracking.axes[0].lines[0].get_xdata()[0] == pytest.approx(0.0)


# -- progress ----------------------------------------------------------------------------------

def test_progress_goes_to_stderr_and_json_stdout_is_one_object(tiny_model, tmp_path):
    """`tune` of the cheapest controller, on a copy of a stage model (tune saves into it)."""
    model, config = tiny_model
    shutil.copy(model, tmp_path / "kp.json")
    proc = run_cli("tune", "--config", str(config), "--set", f"model.path={tmp_path / 'kp.json'}", "--controller",
                   "open-loop", "--json")
    assert proc.returncode == 0, proc.stderr
    assert _one_json_object(proc.stdout)["controller"] == "open-loop"
    assert re.search(r"tune open-loop: lead_samples=\d -> rms [\d.]+ nm: \d/\d", proc.stderr), proc.stderr


def test_drive_open_loop_reports_the_samples_played():
    from stagehil.config import IoConfig
    from stagehil.runtime.daq import create_driver
    from stagehil.workflows.identify import PROGRESS_SAMPLES, drive_open_loop

    calls = []
    n = 2 * PROGRESS_SAMPLES + 7
    driver = create_driver("sim", {})
    driver.open(1e-4, (0,), (0,))
    try:
        y = drive_open_loop(driver, IoConfig(), np.full(n, 10.0), progress=lambda *call: calls.append(call),
                            what="playing")
    finally:
        driver.close()
    assert y.shape == (n,) and np.isfinite(y).all()
    assert calls == [(0, n, "playing"), (PROGRESS_SAMPLES, n, "playing"), (2 * PROGRESS_SAMPLES, n, "playing"),
                     (n, n, "playing")]


# -- docs/config.md ----------------------------------------------------------------------------

def test_docs_config_md_is_the_generated_reference():
    proc = run_cli("config", "reference")
    assert proc.returncode == 0, proc.stderr
    committed = (ROOT / "docs" / "config.md").read_text()
    assert proc.stdout == committed, (
        "docs/config.md is not what the config models generate: run `stagehil config reference > docs/config.md`"
    )
    rows = [line for line in committed.splitlines() if line.startswith("| `")]
    assert len(rows) > 100
    undescribed = [row.split("|")[1].strip() for row in rows if not re.split(r"(?<!\\)\|", row)[6].strip()]
    assert undescribed == [], f"keys without a description: {undescribed}"
    for section in ("[loop]", "[safety]", "[driver.options]` when `[driver] name = \"sim\"",
                    "[amplifier.options]` when `[amplifier] name = \"mdt69x\""):
        assert section in committed
