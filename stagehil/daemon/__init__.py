"""`stagehil run`: the daemon, as two processes, one module a job.

=================  ==========================================================================
module             owns
=================  ==========================================================================
``startup``        the checks before anything touches a stage (``check_config``, shared with
                   ``stagehil config check``), the one-daemon-per-stage ``DeviceLock``, and
                   ``die_with_parent`` for the child processes
``service``        the service process: command socket (REP), request handling, the
                   composition of the parts below, systemd notification
``link``           the service's link to the loop process: spawning it, the shared memory,
                   calls with ids (late replies dropped), its events
``publisher``      the telemetry publisher (PUB): the ring drained into batches, the runs fed
``status``         the ``status`` reply, built from shared memory without a call to the loop
``loopproc``       the loop process: driver, controller and the fixed-rate cycle
                   (``LoopState``: the loop's state and its table of command handlers; ``loop_main``)
``messages``       the calls, replies and events between the two processes, the internal
                   commands' arguments
``trajectory``     the loaded trajectory in shared memory (``TrajectoryBuffer``) and the
                   loop's position in it (``Playback``: the ramp-in kept apart from the source)
``jobs``           the identification job (``IdentifyJob``) and its fit worker process
``runs``           the runs the service follows from the telemetry it publishes, and the
                   ``status.last_run`` each leaves (its tracking figures)
``amplifier``      the serial amplifier of ``[amplifier]`` (``AmplifierSupervisor``): its
                   one thread in the service process (connect, status, safe state)
=================  ==========================================================================

Start-up, in this order, so that a bad config or a stage already in use never reaches the
driver: the stage is claimed (exit 2 naming the daemon that holds it), the config is checked
whole (exit 2 and one line naming the problem), the sockets are bound (exit 2 naming the
address that is taken), the amplifier (if configured) is connected, checked against the
config and put at 0 V offset with its clamp set, the loop process opens the
driver, warms every controller's compiled code and starts cycling, and only then does the
service tell systemd ``READY=1``. Exit codes say what systemd should do: 0 after SIGTERM or
SIGINT, 2 when restarting cannot help (bad config, stage or address taken), 1 for a runtime
failure (the loop process died), which ``Restart=on-failure`` restarts.
"""

from __future__ import annotations

import signal
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stagehil import log, systemd
from stagehil.jit import compile_lock
from stagehil.config import load_config

__all__ = ["run_daemon"]


def run_daemon(config_path: Path, *, overrides: Mapping[str, Any] | None = None) -> int:
    """The foreground daemon on ``config_path`` with ``overrides`` (``config.load_config``'s);
    returns 0 after SIGTERM/SIGINT, raises a typed error otherwise."""
    from stagehil.daemon.startup import check_config, stage_claim

    logger = log.get_logger("daemon")
    cfg = load_config(config_path, overrides=overrides)
    with stage_claim(cfg):  # first: a second daemon on this stage exits before any heavy import
        with compile_lock():  # builds the controllers once: their kernels compile here on a fresh cache
            checked = check_config(cfg)
        from stagehil.daemon.service import Service

        service = Service(checked)

        def on_signal(signum, frame):
            service.stop_requested = True

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        hello = None
        try:
            service.bind()
            hello = service.start_loop()
            if hello is not None:
                # The endpoints as bound (a port 0 in the config is the one the system picked): a
                # supervisor or a test harness learns from this line where to connect.
                logger.info("daemon.ready", command=service.command_endpoint, telemetry=service.telemetry_endpoint,
                            driver=cfg.driver.name, device=checked.device, controller=cfg.controller.name,
                            realtime=hello["realtime"])
                systemd.ready(f"loop at {cfg.loop.rate_hz:g} Hz on {cfg.driver.name}, controller {cfg.controller.name}; "
                              f"command {service.command_endpoint}, telemetry {service.telemetry_endpoint}")
                service.serve()
        finally:
            service.shutdown()
            if hello is not None:  # a start that failed says why in one line, and nothing else
                logger.info("daemon.stopped")
    return 0
