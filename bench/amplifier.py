"""How long the MDT69xB driver takes to turn a bad reply into a typed error, against its timeout.

    .venv/bin/python bench/amplifier.py [--timeout 1.0] [--repeat 5] [--out bench/results/amplifier.json]

The simulated MDT693B on a pseudo-terminal (what the tests use, through pyserial), echo on and
off; for each fault one ``output_v("x")`` (an ``xvoltage?``) is timed from the call to the
exception: a unit gone silent, a unit sending garbage or noise from now on (no reply to the
resynchronisation either: the port is closed), one garbled reply (resynchronised), and
``CMD_NOT_DEFINED`` (at once). Medians and maxima over ``--repeat`` runs, and their ratio to
``timeout_s``. Not asserted anywhere.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

from _out import emit
from stagehil.runtime.amplifier import create_amplifier
from stagehil_mdt69x import SimulatedMdt69x

FAULTS = (("silent", None), ("garbled", None), ("noise", None), ("garbled", "xvoltage?"), ("cmd_not_defined", "xvoltage?"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--timeout", type=float, default=1.0)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    rows = []
    for echo in (True, False):
        for fault, commands in FAULTS:
            times, errors = [], set()
            for _ in range(args.repeat):
                with SimulatedMdt69x(echo=echo) as sim:
                    amp = create_amplifier("mdt69x", {"port": sim.port, "timeout_s": args.timeout})
                    amp.open()
                    sim.set_fault(fault, commands=commands, count=1 if commands else None)
                    t0 = time.monotonic()
                    try:
                        amp.output_v("x")
                        errors.add(None)
                    except Exception as exc:  # the typed error is what is measured
                        errors.add(type(exc).__name__)
                    times.append(time.monotonic() - t0)
                    amp.close()
            rows.append({"echo": echo, "fault": fault, "commands": commands, "errors": sorted(map(str, errors)),
                         "seconds_median": statistics.median(times), "seconds_max": max(times),
                         "ratio_to_timeout_max": max(times) / args.timeout})
    emit({"benchmark": "amplifier", "timeout_s": args.timeout, "repeat": args.repeat, "results": rows}, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
