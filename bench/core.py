"""Benchmarks of the numeric core and the simulated stage (L = 17). JSON out; never asserted in tests.

    .venv/bin/python bench/core.py [--out bench/results/core.json] [--repeat 15]

Each figure is the median over ``--repeat`` timing runs, and each is quoted beside a
baseline timed in the same run on the same machine, as a ratio, because a shared VM's
absolute numbers drift from minute to minute:

- ``kp_step_us``: one KP recursion step (171 kernels); baseline: the same recursion written
  the obvious way with ``np.clip`` and array bounds.
- ``inverse_us``: the exact inverse for the current memory; baseline: bisection on
  ``KPModel.output`` to 1e-9 V, what the exact inverse replaces.
- ``run_samples_per_s``: ``KPModel.run`` and ``KPOperator.run`` (T x N kernel outputs,
  fresh array and with ``out=``) over the identification excitation; baseline: stepping
  sample by sample.
- ``nnls_100k_s``: ``identify_nnls`` on 100k samples including the operator run;
  baseline: scipy NNLS on the dense centred matrix.
- ``sim_step_us``: one write + read cycle of the simulated stage driver (default options);
  baseline: the same two calls on a driver that does nothing.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

from _out import emit
from stagehil.config import Config
from stagehil.runtime.rig import Rig
from stagehil.numerics.excitation import identification_turning_points, through_points
from stagehil.numerics.hysteresis import KPModel, KPOperator, identify_nnls


def per_call_us(fn, *, number: int, repeat: int) -> float:
    """Median over ``repeat`` runs of the mean time of one call, in microseconds."""
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        runs.append((time.perf_counter() - t0) / number * 1e6)
    return statistics.median(runs)


def median_s(fn, *, repeat: int) -> float:
    runs = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def textbook_step(op: KPOperator):
    k = np.zeros(op.size)

    def step(u: float) -> None:
        np.clip(k, (u - op.beta) / op.spacing, (u - op.alpha) / op.spacing, out=k)
        np.clip(k, 0.0, 1.0, out=k)

    return step


def bisect_inverse(model: KPModel, h: float, tol: float = 1e-9) -> float:
    lo, hi = model.operator.u_min, model.operator.u_max
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if model.output(mid) < h:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class NullDriver:
    def write(self, ao_v):
        pass

    def read(self, ai_v):
        pass


def bench(repeat: int) -> dict:
    rng = np.random.default_rng(0)
    op = KPOperator(0.0, 100.0, 17)
    model = KPModel(KPOperator(0.0, 100.0, 17), rng.uniform(0.0, 1.0, op.size) * (rng.uniform(size=op.size) < 0.6))
    history = rng.uniform(0.0, 100.0, 50)
    op.run(history)
    model.run(history)
    us = rng.uniform(0.0, 100.0, 4096).tolist()
    it = iter(us * 1000)

    res: dict = {}
    step = per_call_us(lambda: op.step(next(it)), number=4000, repeat=repeat)
    base = textbook_step(op)
    step_base = per_call_us(lambda: base(next(it)), number=4000, repeat=repeat)
    res["kp_step_us"] = {"median": step, "baseline_textbook_clip": step_base, "ratio": step / step_base}
    model_step = per_call_us(lambda: model.step(next(it)), number=4000, repeat=repeat)
    res["kp_model_step_us"] = {"median": model_step}

    lo, hi = model.output_range
    targets = iter((lo + (hi - lo) * rng.uniform(0.05, 0.95, 4096)).tolist() * 100)
    inv = per_call_us(lambda: model.inverse(next(targets)), number=2000, repeat=repeat)
    inv_base = per_call_us(lambda: bisect_inverse(model, next(targets)), number=100, repeat=repeat)
    res["inverse_us"] = {"median": inv, "baseline_bisection": inv_base, "ratio": inv / inv_base}

    u = through_points(identification_turning_points(0.0, 100.0, reversals=120, seed=1), slew_per_s=200.0, rate_hz=10_000.0)
    u100k = u[:100_000]
    out = np.empty((u100k.size, op.size))
    t_model = median_s(lambda: model.run(u100k), repeat=repeat)
    t_op_fresh = median_s(lambda: KPOperator(0.0, 100.0, 17).run(u100k), repeat=max(3, repeat // 3))
    t_op_out = median_s(lambda: KPOperator(0.0, 100.0, 17).run(u100k, out=out), repeat=repeat)
    short = u100k[:5000]
    t_loop = median_s(lambda: [op.step(x) for x in short.tolist()], repeat=max(3, repeat // 3)) * (u100k.size / short.size)
    res["run_samples_per_s"] = {
        "signal": f"identification excitation, {u100k.size} samples",
        "model_run": u100k.size / t_model,
        "operator_run_fresh_array": u100k.size / t_op_fresh,
        "operator_run_out": u100k.size / t_op_out,
        "baseline_step_loop": u100k.size / t_loop,
        "ratio_model_run": t_loop / t_model,
    }

    truth = model.run(u100k) + rng.normal(0.0, 0.01, u100k.size)
    t_nnls = median_s(lambda: identify_nnls(KPOperator(0.0, 100.0, 17), u100k, truth), repeat=max(3, repeat // 3))

    def dense_nnls():
        k = KPOperator(0.0, 100.0, 17).run(u100k, out=out)
        kc = k - k.mean(axis=0)
        nnls(kc, truth - truth.mean(), maxiter=50 * op.size)

    t_dense = median_s(dense_nnls, repeat=3)
    res["nnls_100k_s"] = {"median": t_nnls, "baseline_dense_scipy_nnls": t_dense, "ratio": t_nnls / t_dense}

    rig = Rig(Config()).open()  # the default config: the simulated stage's defaults at 10 kHz
    drv = rig.driver
    ao, ai = np.zeros(1), np.zeros(1)
    volts = iter((np.clip(rng.normal(5.0, 2.0, 4096), 0.0, 10.0)).tolist() * 1000)

    def cycle(d):
        ao[0] = next(volts)
        d.write(ao)
        d.read(ai)

    sim = per_call_us(lambda: cycle(drv), number=4000, repeat=repeat)
    null = NullDriver()
    sim_base = per_call_us(lambda: cycle(null), number=4000, repeat=repeat)
    rig.close()
    res["sim_step_us"] = {"median": sim, "baseline_null_driver": sim_base, "ratio": sim / sim_base}
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path)
    ap.add_argument("--repeat", type=int, default=15)
    args = ap.parse_args()
    result = {
        "benchmark": "core",
        "levels": 17,
        "kernels": 171,
        "repeat": args.repeat,
        "python": sys.version.split()[0],
        "numpy": np.__version__,
        "machine": platform.machine(),
        "results": bench(args.repeat),
    }
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
