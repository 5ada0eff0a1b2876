"""What a lab installs: the wheel built from the committed tree holds every module of the source
tree (stagehil and its subpackages, the driver packages), found by the build, not listed by hand.

`make wheel-smoke` (run by .ci/run) goes further: it installs that wheel into a fresh virtual
environment and runs the daemon from it. Here the wheel's file list is compared with git's.
"""

from __future__ import annotations

import pytest

import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

from harness import ROOT

pytestmark = pytest.mark.slow  # builds the wheel

SOURCE_TOPS = ("stagehil/", "drivers/stagehil_")


def source_modules() -> set[str]:
    """Every .py file git tracks under stagehil/ and drivers/<package>/, as the path it has
    in an installed tree (drivers/stagehil_sim/driver.py -> stagehil_sim/driver.py)."""
    tracked = subprocess.run(["git", "ls-files", "stagehil", "drivers"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.split()
    return {p.removeprefix("drivers/") for p in tracked if p.endswith(".py") and p.startswith(SOURCE_TOPS)}


def test_the_wheel_holds_every_module_of_the_source_tree(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    archive = tmp_path / "head.tar"
    subprocess.run(["git", "archive", "--format=tar", "-o", str(archive), "HEAD"], cwd=ROOT, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(src, filter="data")  # the committed tree, nothing untracked
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(tmp_path / "dist"),
                            str(src)], capture_output=True, text=True, timeout=600)
    assert build.returncode == 0, build.stderr[-4000:]
    (wheel,) = (tmp_path / "dist").glob("stagehil-*.whl")
    in_wheel = {n for n in zipfile.ZipFile(wheel).namelist() if n.endswith(".py")}
    expected = source_modules()
    assert {"stagehil/control/pid.py", "stagehil/daemon/service.py", "stagehil_sim/driver.py"} <= expected
    assert in_wheel == expected, {"missing from the wheel": sorted(expected - in_wheel),
                                  "in the wheel, not in the source tree": sorted(in_wheel - expected)}
    entry_points = zipfile.ZipFile(wheel).read(next(n for n in zipfile.ZipFile(wheel).namelist()
                                                    if n.endswith("entry_points.txt"))).decode()
    assert "stagehil = stagehil.cli:main" in entry_points and "sim = stagehil_sim:SimDriver" in entry_points
