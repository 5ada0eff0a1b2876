"""stagehil: hardware-in-the-loop control of piezoelectric nano-positioning stages.

The numeric core (``hysteresis``, ``plant``, ``excitation``, ``reference``, ``metrics``,
``control``) is plain functions and small classes over numpy and does no I/O. Around it, in
layers: the loop (``loop``, ``cycle``, ``safety``, and ``daq``, the driver protocol), the wire
(``protocol``, ``client``), the daemon (``daemon``), the offline tools (``identify``,
``simulate``, ``tune``, ``reproduce``, ``record``, ``report``, ``benchloop``) and the shell
(``cli``, ``systemd``, and ``config`` and ``log``, which the loop uses too). What each layer
may import is written down, and checked, in ``tests/test_layers.py``.
"""

import hashlib as _hashlib
import os as _os
import sys as _sys
from importlib.util import find_spec as _find_spec
from pathlib import Path as _Path

__version__ = "0.1.0"


def _source_fingerprint() -> str:
    """A hash of every source file of this package and of the simulated-stage driver."""
    roots = [_Path(__file__).parent]
    sim = _find_spec("stagehil_sim")  # finds a top-level package without importing it
    if sim is not None and sim.submodule_search_locations:
        roots += [_Path(p) for p in sim.submodule_search_locations]
    h = _hashlib.blake2b(digest_size=8)
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def _numba_cache_dir() -> None:
    """Keep numba's on-disk cache per version of the sources.

    numba revalidates a cached kernel against the file that defines it only, not against the
    files whose kernels and constants it compiled in: the adaptive laws inline
    ``control._surface`` (its state's slot indices among them), the simulated stages inline
    ``_kpjit``. Change one of those and the others' cached kernels run the old code, silently
    (measured: a law reading the wrong slots oscillates). So the cache lives under a hash of all
    the sources, ``$NUMBA_CACHE_DIR`` (the service sets it) or the user's cache directory.
    """
    base = _os.environ.get("NUMBA_CACHE_DIR") or _os.path.join(
        _os.environ.get("XDG_CACHE_HOME") or _os.path.expanduser("~/.cache"), "stagehil", "numba"
    )
    fingerprint = _source_fingerprint()
    # a child process inherits the parent's setting, already under the fingerprint
    path = base if _os.path.basename(base.rstrip("/")) == fingerprint else _os.path.join(base, fingerprint)
    if "numba" in _sys.modules:  # imported first by someone else: set its parsed config too
        from numba.core import config

        config.CACHE_DIR = path
    _os.environ["NUMBA_CACHE_DIR"] = path


_numba_cache_dir()


class kernel_cache_lock:
    """Hold the compiled-kernel cache (``$NUMBA_CACHE_DIR``) for compiling into it: a
    ``with`` block that waits for any other process holding it.

    numba's cache is not safe against two processes compiling the same kernels into it at
    once: a kernel's index and its machine code are two files, written apart, and a process
    that loads one with the other's older version crashes (numba issues 4807 and 10128;
    seen here: a loop process killed by SIGSEGV while another daemon compiled beside it). Two
    daemons starting together on a fresh cache (instances at boot after an upgrade) therefore
    warm up one after the other: the second loads what the first compiled.
    """

    def __enter__(self) -> "kernel_cache_lock":
        import fcntl

        cache_dir = _os.environ["NUMBA_CACHE_DIR"]
        _os.makedirs(cache_dir, exist_ok=True)
        self._file = open(_os.path.join(cache_dir, ".compile.lock"), "a")
        fcntl.flock(self._file, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc_info) -> None:
        self._file.close()  # closing the file releases the lock
