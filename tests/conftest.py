"""Shared fixtures: the repository's own files and a way to run the real command line."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "config" / "sim.toml"


def run_cli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """Run ``stagehil ARGS`` in a subprocess, as a user would."""
    return subprocess.run(
        [sys.executable, "-m", "stagehil.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def run_cli_json(*args: str) -> dict:
    proc = run_cli(*args, "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)  # exactly one JSON object, nothing else on stdout


@pytest.fixture
def config_file(tmp_path):
    """Write a config file next to a private model path; returns a function(text) -> Path."""

    def write(text: str, name: str = "stage.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


@pytest.fixture(scope="session")
def kp_config(tmp_path_factory):
    """One KP model (the real `stagehil identify`) and a copy of sim.toml pointing at it, per session.

    Returns ``(model_path, config_path)``.
    """
    base = tmp_path_factory.getbasetemp() / "stagehil-kp-model"
    model_path, config_path = base / "kp.json", base / "sim.toml"
    if not config_path.exists():
        base.mkdir(exist_ok=True)
        run_cli_json("identify", "--config", str(SIM_CONFIG), "--out", str(model_path))
        text = SIM_CONFIG.read_text()
        line = 'path = "../models/sim-kp.json"'
        assert text.count(line) == 1, f"{SIM_CONFIG} no longer has the line {line!r}; update this fixture"
        config_path.write_text(text.replace(line, f'path = "{model_path}"'))
    return model_path, config_path
