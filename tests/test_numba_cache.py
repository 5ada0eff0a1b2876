"""The compiled kernels' on-disk cache is kept per version of the sources (``stagehil.__init__``).

numba checks a cached kernel only against the file that defines it; a kernel that compiled in
another module's kernels or constants would otherwise run stale code after that module changed.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys

SHOW = (
    "import os, stagehil, numpy as np\n"
    "from stagehil.control._surface import surface_polynomial, SurfaceLaw\n"
    "law = SurfaceLaw(c1=-1.0, c2=0.25, theta0=(0.1, 0.0, 1.0, 0.0), kappa=0.0, gamma=0.2, mu=1.0,\n"
    "                 dead_zone=0.0, g0_bounds=(0.5, 2.0))\n"
    "law.observe(1.0, 1.0)\n"  # compiles (and caches) a kernel
    "print(os.environ['NUMBA_CACHE_DIR'])\n"
)


def _run(env: dict) -> str:
    out = subprocess.run([sys.executable, "-c", SHOW], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_kernels_are_cached_under_a_fingerprint_of_the_sources_and_children_share_it(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    path = _run(env)
    assert re.fullmatch(re.escape(str(tmp_path)) + r"/[0-9a-f]{16}", path), path
    assert any(p.suffix == ".nbi" for p in (tmp_path / os.path.basename(path)).rglob("*"))
    # a process started with the parent's setting (the daemon's loop process) keeps it
    assert _run({**os.environ, "NUMBA_CACHE_DIR": path}) == path
    # and the same sources give the same place
    assert _run(env) == path
