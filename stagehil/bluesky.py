"""The public import path of the ophyd-async device (docs/bluesky.md), for Bluesky sessions.

It only re-exports :mod:`stagehil.facility.bluesky` (which needs the ``bluesky`` extra).
"""

from stagehil.facility.bluesky import *  # noqa: F403
from stagehil.facility.bluesky import __all__  # noqa: F401
