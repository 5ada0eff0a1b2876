"""`stagehil simulate`: the closed loop against the configured simulated stage, flat out.

The same ``Cycle`` as the daemon's, driven without a clock: the simulated driver advances
its physics one period per read, so a run takes as long as the CPU needs.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from stagehil.config import Config
from stagehil.control import ControllerContext, create_controller
from stagehil.cycle import Cycle
from stagehil.daq import create_driver
from stagehil.errors import ConfigError, ParameterError
from stagehil.hysteresis import KPModel, load_model_if_any
from stagehil.metrics import measurement_floor_um, tracking_metrics
from stagehil.reference import parse_reference, with_ramp_in


def run_simulation(
    cfg: Config,
    *,
    controller: str,
    reference: str,
    duration_s: float,
    settle_s: float = 0.0,
    params: dict[str, Any] | None = None,
    model: KPModel | None = None,
    record: Path | None = None,
    base_dir: Path | None = None,
) -> tuple[dict[str, Any], np.ndarray, tuple[str, ...]]:
    """Run one closed-loop case; returns (the `simulate --json` result, telemetry rows, fields).

    ``params`` default to ``[controller.params]`` when ``controller`` is the configured one.
    Everything is validated before the driver is opened or a file is written.
    """
    dt = cfg.period_s
    if not (0 < duration_s < 1e6 and 0 <= settle_s < duration_s):
        raise ParameterError(
            f"need 0 < duration < 1e6 s and 0 <= settle < duration, got duration {duration_s}, settle {settle_s}"
        )
    if int(round(duration_s / dt)) - int(round(settle_s / dt)) < 1:
        raise ParameterError(
            f"duration {duration_s} s with settle {settle_s} s leaves no sample to measure at {cfg.loop.rate_hz:g} Hz"
        )
    if params is None:
        params = cfg.controller.params if controller == cfg.controller.name else {}
    ref = parse_reference(reference, dt_s=dt, duration_s=duration_s, base_dir=base_dir)
    model = model if model is not None else load_model_if_any(cfg.model_path)
    driver = create_driver(cfg.driver.name, cfg.driver.options)
    caps = driver.capabilities()
    ctx = ControllerContext.from_config(cfg, model, caps)
    ctl = create_controller(controller, params, ctx)
    if not caps.simulated:
        raise ConfigError(f"simulate needs a simulated driver; [driver] name = {cfg.driver.name!r} is real hardware")

    n = int(round(duration_s / dt))
    try:
        driver.open(dt, (cfg.io.ai_channel,), (cfg.io.ao_channel,))
        cycle = Cycle.from_config(cfg, driver=driver, controller=ctl)
        y0 = cycle.read_position()
        ref = with_ramp_in(ref, y0)
        yd = ref.padded(2)
        if yd.size < n + 2:  # hold the last setpoint after the end of the reference
            yd = np.concatenate((yd, np.full(n + 2 - yd.size, yd[-1])))
        rows = np.zeros((n, len(cycle.fields)))
        step = cycle.step
        t0 = time.perf_counter()
        for k in range(n):
            step(k, yd[k : k + 3], rows[k])
        wall = time.perf_counter() - t0
        driver.safe_state()
    finally:
        driver.close()

    first = int(round(settle_s / dt))
    fields = cycle.fields
    e, ydm = rows[first:, fields.index("e_um")], rows[first:, fields.index("yd_um")]
    lsb = (caps.ai_range_v[1] - caps.ai_range_v[0]) / 2**caps.ai_bits
    result = {
        "controller": controller,
        "reference": reference,
        "rate_hz": cfg.loop.rate_hz,
        "duration_s": duration_s,
        "settle_s": settle_s,
        "samples": int(e.size),
        **tracking_metrics(e, ydm),
        "floor_rms_um": measurement_floor_um(noise_v_rms=caps.ai_noise_v_rms, lsb_v=lsb, um_per_v=cfg.io.sensor_um_per_v),
        "realtime_factor": duration_s / wall,
        "params": ctl.params.model_dump(),
        "final": ctl.telemetry(),
    }
    if record is not None:
        from stagehil.record import Recorder

        with Recorder(record, fields, meta={"kind": "simulate", **{k: v for k, v in result.items()}}) as rec:
            rec.append(rows)
    return result, rows, fields
