"""The public import path of the Python client of a daemon (docs/protocol.md), for scripts.

It only re-exports :mod:`stagehil.wire.client`; stagehil itself imports from there.
"""

from stagehil.wire.client import Client, CurveKeys, DaemonTimeout, JobError

__all__ = ["Client", "CurveKeys", "DaemonTimeout", "JobError"]
