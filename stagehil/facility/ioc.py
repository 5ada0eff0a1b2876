"""`stagehil ioc`: the stage on EPICS Channel Access (docs/epics.md).

A separate process and a plain client of the daemon (docs/protocol.md, through
:class:`stagehil.wire.client.Client`): it never touches the loop, and killing it leaves a run as it
is. It serves, under a prefix (default ``STAGEHIL:``), a motor record ``{P}pos`` that ophyd's
``EpicsMotor`` drives, the daemon's state, fault, e-stop, controller, the error and loop-timing
figures, and the last second of telemetry as waveforms. The server is caproto's asyncio one.

A move (a put to ``{P}pos``, i.e. ``.VAL``) is made as :mod:`stagehil.facility.moves` makes every
positioner's: a ramp at peak velocity VELO, then a hold, fed in chunks; ``.STOP`` stops the
feed (the stage holds where the loaded part ends; the daemon's ``stop``, which would ramp the
output to 0 V, is not sent); ``.DMOV`` returns to 1 once ``|y - y_1| <= RDBD`` has held for
``{P}pos:SettleTime`` of loop time.

Every daemon request runs in a worker thread with a short timeout, so the event loop never
waits on the daemon; e-stop has a thread and a socket of its own. A daemon that does not
answer makes ``{P}State`` ``disconnected`` (alarm COMM/INVALID); the IOC keeps trying.
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

import numpy as np

from stagehil.config import DEFAULT_CONFIG, add_override_option, config_of
from stagehil.errors import ParameterError, UnavailableError

DEFAULT_PREFIX = "STAGEHIL:"
WAVEFORM_POINTS = 1000
WAVEFORM_S = 1.0
REF_MAX_POINTS = 1_000_000
"""The longest ``{P}Ref:Setpoints_um`` (100 s at 10 kHz, 8 MB: a CA client sends it only with
``EPICS_CA_MAX_ARRAY_BYTES`` above that)."""



def client_endpoint(bind: str) -> str:
    """Where a client on this machine connects for a daemon bound at ``bind``
    (``tcp://*:5556`` and ``tcp://0.0.0.0:5556`` are reached on the loopback address)."""
    for wildcard in ("tcp://*:", "tcp://0.0.0.0:"):
        if bind.startswith(wildcard):
            return "tcp://127.0.0.1:" + bind[len(wildcard):]
    return bind


def resample(y_um: np.ndarray, *, dt_s: float, to_dt_s: float) -> np.ndarray:
    """Setpoints ``y_um``, ``dt_s`` apart, on the loop's grid ``to_dt_s`` (linear interpolation
    over the same span; the last sample is kept). The daemon takes trajectories only on its
    own period (docs/protocol.md), so a waveform written at another period is resampled here."""
    y = np.asarray(y_um, dtype=np.float64).ravel()
    if y.size == 0:
        raise ValueError("an empty trajectory: write at least one setpoint")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"setpoint {int(np.argmin(np.isfinite(y)))} is not finite")
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise ValueError(f"the setpoints' period must be > 0 s, got {dt_s!r}")
    if math.isclose(dt_s, to_dt_s, rel_tol=1e-9) or y.size == 1:
        return y
    span_s = (y.size - 1) * dt_s
    t_new = np.arange(int(math.floor(span_s / to_dt_s + 1e-9)) + 1) * to_dt_s
    out = np.interp(t_new, np.arange(y.size) * dt_s, y)
    if span_s - t_new[-1] > 1e-6 * to_dt_s:  # the span is not a whole number of loop periods
        out = np.append(out, y[-1])
    return out


def add_ioc_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``stagehil ioc``."""
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG, metavar="PATH",
                   help="the daemon's config: its [command] bind and [telemetry] pub are where the IOC connects, "
                        "its [safety] y_min_um/y_max_um the soft limits")
    add_override_option(p)
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"the PV name prefix (default {DEFAULT_PREFIX})")
    p.add_argument("--velocity", type=float, default=100.0, metavar="UM_PER_S",
                   help="initial .VELO: the peak velocity of a move, um/s (default 100)")
    p.add_argument("--tolerance", type=float, default=0.1, metavar="UM",
                   help="initial .RDBD: a move is done when |y - target| stays within this, um (default 0.1)")
    p.add_argument("--settle", type=float, default=0.02, metavar="S",
                   help="initial {P}pos:SettleTime: how long it must stay within .RDBD, s of loop time (default 0.02)")
    p.add_argument("--margin", type=float, default=1.0, metavar="UM",
                   help="the soft limits .HLM/.LLM are [safety] y_max_um/y_min_um moved inwards by this, um (default 1)")
    p.add_argument("--key", type=Path, metavar="FILE",
                   help="this client's secret certificate, for a daemon with CURVE; with --server-key")
    p.add_argument("--server-key", type=Path, metavar="FILE", help="the daemon's public certificate (its .key file)")


def run(args) -> dict:
    """``stagehil ioc``: serve until SIGINT/SIGTERM."""
    try:
        import caproto  # noqa: F401
    except ImportError as exc:
        raise UnavailableError("stagehil ioc needs caproto: pip install 'stagehil[epics]'") from exc
    from stagehil.wire.auth import CurveKeys

    config = config_of(args)
    curve = CurveKeys.from_options(args.key, args.server_key)
    margin = float(args.margin)
    lo, hi = config.safety.y_min_um + margin, config.safety.y_max_um - margin
    if not lo < hi:
        raise ParameterError(f"--margin {margin} um leaves no travel inside [safety] "
                             f"{config.safety.y_min_um}..{config.safety.y_max_um} um")
    for name, value in (("--velocity", args.velocity), ("--tolerance", args.tolerance), ("--settle", args.settle)):
        if not (math.isfinite(value) and value > 0):
            raise ParameterError(f"{name} must be > 0, got {value!r}")
    # EPICS base: EPICS_CAS_SERVER_PORT, when set, is the server's port (overriding
    # EPICS_CA_SERVER_PORT); caproto's server reads only the latter, so pass it on.
    if os.environ.get("EPICS_CAS_SERVER_PORT"):
        os.environ["EPICS_CA_SERVER_PORT"] = os.environ["EPICS_CAS_SERVER_PORT"]
    from stagehil.facility import _ioc_server

    _ioc_server.serve(
        prefix=args.prefix,
        command=client_endpoint(config.command.bind),
        telemetry=client_endpoint(config.telemetry.pub),
        curve=curve,
        limits=(lo, hi),
        velocity=args.velocity,
        tolerance=args.tolerance,
        settle_s=args.settle,
    )
    return {}


def print_result(result: dict) -> None:
    pass
