"""Compiled kernels: the one decorator stagehil's per-sample kernels are compiled with, and
their on-disk cache.

Every kernel of the loop's hot path (the KP operator, the error-surface laws, the safety
supervisor, the simulated stages) is ``@kernel`` instead of ``@numba.njit``: compiled without
the GIL and cached on disk, in a directory of stagehil's own.

Why a directory of its own, under a fingerprint of the sources: numba revalidates a cached
kernel against the file that defines it only, not against the files whose kernels and
constants it compiled in (the adaptive laws inline ``control._surface`` and its state's slot
indices, the simulated stages inline ``numerics._kpjit``). Change one of those and the others'
cached kernels would run the old code, silently (measured: a law reading the wrong slots
oscillates). So the cache lives under a hash of all the sources.

Nothing happens at import: the directory is chosen when the first kernel is decorated, and
only for stagehil's kernels (numba's ``CACHE_DIR`` is set while a dispatcher picks its cache
locator, then put back), so a process that imports stagehil keeps its own numba settings. The
base directory is ``$NUMBA_CACHE_DIR`` when the user (or the service's unit) set it, else the
user's cache directory; stagehil's kernels go into ``stagehil-<fingerprint>`` below it.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import threading
from functools import cache
from importlib.util import find_spec
from pathlib import Path

_SOURCES = ("stagehil", "stagehil_sim")  # the packages whose kernels inline each other's
_decorating = threading.Lock()


@cache
def source_fingerprint() -> str:
    """A hash of every source file of stagehil and of the simulated-stage driver (16 hex digits)."""
    h = hashlib.blake2b(digest_size=8)
    for name in _SOURCES:
        spec = find_spec(name)  # finds a top-level package without importing it
        for root in map(Path, (spec.submodule_search_locations or ()) if spec else ()):
            for path in sorted(root.rglob("*.py")):
                h.update(f"{name}/{path.relative_to(root)}".encode())
                h.update(path.read_bytes())
    return h.hexdigest()


@cache
def cache_dir() -> Path:
    """Where stagehil's compiled kernels are cached: ``$NUMBA_CACHE_DIR`` (or
    ``$XDG_CACHE_HOME/stagehil/numba``, ``~/.cache/stagehil/numba``) / ``stagehil-<fingerprint>``."""
    base = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "stagehil", "numba")
    return Path(base) / f"stagehil-{source_fingerprint()}"


def kernel(fn=None, /, **options):
    """``numba.njit(cache=True, nogil=True, **options)``, cached in :func:`cache_dir`.

    Use as ``@kernel`` or ``@kernel(inline="always")``. The compiled function keeps its Python
    original as ``.py_func`` (numba's), which the tests compare the kernels against.
    """
    if fn is None:
        return lambda f: kernel(f, **options)
    from numba import njit
    from numba.core import config

    with _decorating:  # numba reads CACHE_DIR once, when the dispatcher picks its cache locator
        saved = config.CACHE_DIR
        config.CACHE_DIR = str(cache_dir())
        try:
            return njit(cache=True, nogil=True, **options)(fn)
        finally:
            config.CACHE_DIR = saved


class compile_lock:
    """Hold the compiled-kernel cache (:func:`cache_dir`) for compiling into it: a ``with``
    block that waits for any other process holding it.

    numba's cache is not safe against two processes compiling the same kernels into it at
    once: a kernel's index and its machine code are two files, written apart, and a process
    that loads one with the other's older version crashes (numba issues 4807 and 10128; seen
    here: a loop process killed by SIGSEGV while another daemon compiled beside it). Two
    daemons starting together on a fresh cache (instances at boot after an upgrade) therefore
    warm up one after the other: the second loads what the first compiled.
    """

    def __enter__(self) -> "compile_lock":
        directory = cache_dir()
        directory.mkdir(parents=True, exist_ok=True)
        self._file = open(directory / ".compile.lock", "a")
        fcntl.flock(self._file, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc_info) -> None:
        self._file.close()  # closing the file releases the lock
