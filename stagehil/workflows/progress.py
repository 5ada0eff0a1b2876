"""Progress of long offline work (identify, tune, reproduce): one callback, no I/O.

The long functions take ``progress: Progress | None`` and call it as
``progress(done, total, what)``: ``done`` of ``total`` steps of the work described by
``what``, a short phrase that may change on every call (``"tune pid: 3/26 ki_per_s=41.9 ->
GM 12.1 dB PM 61 deg, rms 35.2 nm"``). A count that starts again (``done`` below the last
call's, or another ``total``) is the next stretch of work. They never print: the command line
draws the calls as a progress bar on stderr (``stagehil.cli``), a test collects them.
"""

from __future__ import annotations

from typing import Callable

Progress = Callable[[int, int, str], None]
"""``progress(done, total, what)``; see the module docstring."""


def report_to(progress: Progress | None) -> Progress:
    """``progress``, or a callback that does nothing when there is none."""
    return progress if progress is not None else _ignore


def _ignore(done: int, total: int, what: str) -> None:
    pass
