"""The compiled kernels' on-disk cache (``stagehil.jit``): kept per version of the sources, and
chosen without touching the importing process's own settings.

numba checks a cached kernel only against the file that defines it; a kernel that compiled in
another module's kernels or constants would otherwise run stale code after that module changed.
"""

from __future__ import annotations

import pytest

import json
import os
import re
import subprocess
import sys

pytestmark = pytest.mark.slow  # every kernel compiled from an empty cache, in subprocesses

SHOW = (
    "import json, os, numpy as np\n"
    "import numba\n"
    "from numba.core import config\n"
    "before = (os.environ.get('NUMBA_CACHE_DIR'), config.CACHE_DIR)\n"
    "import stagehil, stagehil.config, stagehil.wire.client\n"  # what a client imports: nothing compiled
    "after_import = (os.environ.get('NUMBA_CACHE_DIR'), config.CACHE_DIR)\n"
    "from stagehil.jit import cache_dir\n"
    "from stagehil.control._surface import surface_polynomial, SurfaceLaw\n"
    "law = SurfaceLaw(c1=-1.0, c2=0.25, theta0=(0.1, 0.0, 1.0, 0.0), kappa=0.0, gamma=0.2, mu=1.0,\n"
    "                 dead_zone=0.0, g0_bounds=(0.5, 2.0))\n"
    "law.observe(1.0, 1.0)\n"  # compiles (and caches) a kernel
    "print(json.dumps({'before': before, 'after_import': after_import,\n"
    "                  'after_compile': (os.environ.get('NUMBA_CACHE_DIR'), config.CACHE_DIR),\n"
    "                  'cache_dir': str(cache_dir())}))\n"
)


def _run(env: dict) -> dict:
    out = subprocess.run([sys.executable, "-c", SHOW], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_kernels_are_cached_under_a_fingerprint_of_the_sources_below_the_users_setting(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    seen = _run(env)
    path = seen["cache_dir"]
    assert re.fullmatch(re.escape(str(tmp_path)) + r"/stagehil-[0-9a-f]{16}", path), path
    assert any(p.suffix == ".nbi" for p in (tmp_path / os.path.basename(path)).rglob("*"))
    # the user's setting is theirs: neither importing nor compiling changes it
    assert seen["before"] == seen["after_import"] == seen["after_compile"] == [str(tmp_path), str(tmp_path)]
    # the same sources give the same place
    assert _run(env)["cache_dir"] == path


def test_importing_stagehil_leaves_numba_as_the_process_had_it(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path)
    seen = _run(env)
    assert seen["before"] == seen["after_import"] == seen["after_compile"]
    assert seen["before"][0] is None
    assert seen["cache_dir"].startswith(str(tmp_path / "stagehil" / "numba" / "stagehil-"))
    assert any(p.suffix == ".nbi" for p in (tmp_path / "stagehil").rglob("*"))
