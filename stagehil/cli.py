"""The `stagehil` command line. `--json` prints exactly one JSON object on stdout; logs go to stderr.

Exit codes: 0 success; 2 when running the same command again cannot help (bad input: config,
arguments, model file; a stage or address held by another process); 1 a runtime failure (driver
or hardware, a process that died), which systemd's ``Restart=on-failure`` retries.

Each verb imports its workflow when it runs: the workflows bring matplotlib, h5py, scipy and
the compiled kernels, 1.3 s of imports that `stagehil --version`, `stagehil client status` or
`stagehil config check` do not need (0.8 s to start, not 2.1 s). Elsewhere a module of stagehil
is imported inside a function only to keep something cheap that must be: the stage claimed
before any heavy import (``daemon``, ``daemon.startup``, ``runtime.rig``), a spawned child's
start (``workflows.benchloop``, ``daemon.jobs``), an optional extra's stack (``facility.ioc``,
``facility.scope``), h5py and matplotlib for the runs that write a file or a figure
(``workflows.simulate``, ``workflows.identify``).
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import sys
from pathlib import Path

from stagehil import __version__, log
from stagehil.config import DEFAULT_CONFIG, add_override_option, config_of
from stagehil.errors import ParameterError, StagehilError, restart_cannot_fix
from stagehil.wire.replies import (CommandResult, ControllerResult, JobResult, LoadResult, Reply, StartResult,
                                   Status, StopResult)
from stagehil.wire.states import State
from stagehil.wire.telemetry import Batch

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
EXIT_FAULT = 3  # the command ran and reports a safety fault (its output says which)


class _CtrlC:
    """Ctrl-C as a request to stop at the next safe point, not an exception wherever it lands:
    while it is held, SIGINT sets ``pressed`` and the loop that follows a daemon checks it
    between batches or polls, so that no write into a recording, no request on a socket and no
    progress bar is cut in half. A second Ctrl-C interrupts at once (KeyboardInterrupt)."""

    def __init__(self):
        self.pressed = False
        self._previous = None

    def _on_sigint(self, signum, frame) -> None:
        if self.pressed:
            raise KeyboardInterrupt
        self.pressed = True

    def __enter__(self) -> "_CtrlC":
        self._previous = signal.getsignal(signal.SIGINT)
        if self._previous is not signal.SIG_IGN:  # started with SIGINT ignored (`cmd &` in a script): left so
            signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def __exit__(self, *exc_info) -> None:
        signal.signal(signal.SIGINT, self._previous)


class _ProgressBar:
    """Draws ``stagehil.workflows.progress`` calls as a tqdm bar on stderr, the line cleared when the
    work is done (``leave=False``): stdout keeps exactly what the command prints. A count that
    starts again (``done`` below the last, or another ``total``) gets a fresh bar."""

    def __init__(self):
        self._bar = None

    def __call__(self, done: int, total: int, what: str) -> None:
        from tqdm import tqdm

        bar = self._bar
        if bar is None or bar.total != total or done < bar.n:
            self.close()
            bar = self._bar = tqdm(total=total, initial=done, desc=what, file=sys.stderr, leave=False,
                                   dynamic_ncols=True, bar_format="{desc}: {n}/{total} {bar} {elapsed}<{remaining}")
        else:
            bar.set_description_str(what, refresh=False)
            bar.update(done - bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> "_ProgressBar":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _cmd_identify(args) -> dict:
    from stagehil.workflows.identify import run_identification

    cfg = config_of(args)
    logger = log.get_logger("identify")
    logger.info("identify.start", config=str(args.config), driver=cfg.driver.name, method=args.method or cfg.identify.method)
    with _ProgressBar() as progress:
        result = run_identification(cfg, method=args.method, out_path=args.out, progress=progress)
    logger.info(
        "identify.done",
        model=result["model_path"],
        validation_max_error_pct=round(result["validation"]["max_error_pct"], 3),
    )
    return result


def _print_identify(result: dict) -> None:
    print(f"KP model ({result['method']}, L={result['levels']}, {result['kernels']} kernels) "
          f"fitted on {result['samples']} samples in {result['fit_seconds']:.2f} s, lag {result['lag_samples']} samples")
    for part in ("training", "validation"):
        r = result[part]
        print(f"  {part:<10} {r['signal']:<26} max {r['max_error_pct']:6.3f} %  rms {r['rms_error_pct']:6.3f} %"
              f"  ({r['max_error_um']:.3f} um max of {r['output_range_um']:.1f} um)")
    d = result["dynamics"]
    lo, hi = result["travel_um"]
    print(f"stage: travel {lo:.1f}..{hi:.1f} um, gain {d['dc_gain_um_per_v']:.3f} um/V, hysteresis "
          f"{result['hysteresis_width_pct']:.1f} % wide, noise floor {d['noise_floor_nm_rms']:.1f} nm RMS")
    if result.get("sensor_rail_pct", 0.0) >= 0.05:  # a stage at rest at the bottom of its stroke reads the rail, briefly
        print(f"  the sensor read at its rails for {result['sensor_rail_pct']:.1f} % of the excitation (the stroke "
              "exceeds its range there): those samples were left out of the fit, and the loop cannot go there")
    modes = ", ".join(f"{m['resonance_hz']:.1f} Hz (damping {m['damping_ratio']:.3f})" for m in d["modes"])
    print(f"  dynamics: {modes}, delay {d['delay_samples']} samples, fit {d['fit_pct']:.1f} % "
          f"({d['band_hz'][0]:.0f}..{d['band_hz'][1]:.0f} Hz); Bode figure {result['bode_figure']}")
    print("  controllers with their default parameters (run `stagehil tune` to design them for this stage):")
    for c in result["controllers"]:
        m = c["margins"]
        gm = "-" if m["gain_margin_db"] is None else f"{m['gain_margin_db']:.1f} dB"
        pm = "-" if m["phase_margin_deg"] is None else f"{m['phase_margin_deg']:.0f} deg"
        state = "refused" if c["refused"] else "ok"
        print(f"    {c['controller']:<24} GM {gm:>8}  PM {pm:>7}  {state}")
    print(f"  written to {result['model_path']}")


def _cmd_simulate(args) -> dict:
    from stagehil.workflows.simulate import run_simulation

    cfg = config_of(args)
    if args.record is not None and args.record.exists() and not args.record.is_file():
        raise ParameterError(f"--record {args.record}: not a file")
    result, _, _ = run_simulation(
        cfg,
        controller=args.controller,
        reference=args.reference,
        duration_s=args.duration,
        settle_s=args.settle,
        record=args.record,
        overwrite=args.force,
        base_dir=Path.cwd(),
        on_fault="report",
        learn=args.learn,
        learn_saved=not args.fresh,
    )
    return result


def _print_simulate(r: dict) -> None:
    if r.get("fault"):
        f = r["fault"]
        print(f"{r['controller']} on {r['reference']}: FAULT ({f['cause']}) at t = {f['t_s']:.4f} s: {f['message']}")
        if r["rms_error_um"] is None:
            return
        print("  before the fault:", end=" ")
    print(
        f"{r['controller']} on {r['reference']}: rms {r['rms_error_um'] * 1e3:.1f} nm, mean |e| "
        f"{r['mean_abs_error_um'] * 1e3:.1f} nm, max {r['max_abs_error_um'] * 1e3:.1f} nm "
        f"({r['rms_error_pct']:.3f} % of {r['reference_range_um']:.1f} um); floor {r['floor_rms_um'] * 1e3:.1f} nm; "
        + ("" if r.get("true_rms_error_um") is None else
           f"true rms {r['true_rms_error_um'] * 1e3:.1f} nm, max {r['true_max_abs_error_um'] * 1e3:.1f} nm; ")
        + f"{r['realtime_factor']:.1f}x real time"
    )
    learning = r.get("learning")
    if learning:
        print(f"  learning ({learning['periods_per_iteration']} periods an iteration, from {learning['started_from']} "
              f"table){': ' + learning['restarted'] if learning['restarted'] else ''}:")
        for it in learning["iterations"]:
            true = it.get("true_rms_error_um")
            print(f"    {it['iteration']:>3}  rms {it['rms_error_um'] * 1e3:8.1f} nm ({it['rms_error_pct']:.4f} %), "
                  f"repeating {it['repeating_rms_um'] * 1e3:7.1f} nm"
                  + ("" if true is None else f", true {true * 1e3:8.1f} nm")
                  + (" (undone)" if it["undone"] else ""))


def _cmd_report(args) -> dict:
    from stagehil.workflows.report import make_report

    paths = make_report(args.file, args.out, settle_s=args.settle)
    return {"figures": [str(p) for p in paths]}


def _cmd_tune(args):
    from stagehil.control import controller_class
    from stagehil.workflows.tune import tune_all

    cfg = config_of(args)
    if args.controller is not None:
        controller_class(args.controller)  # an unknown name is a usage error before any work
    with _ProgressBar() as progress:
        results = tune_all(cfg, None if args.controller is None else [args.controller], progress=progress)
    return results[0] if args.controller is not None else results


def _print_tune(result) -> None:
    for r in result if isinstance(result, list) else [result]:
        m = r["margins"]
        if r["refused"]:
            print(f"{r['controller']:<24} refused: {r['refused']}")
            continue
        gm = "-" if m["gain_margin_db"] is None else f"{m['gain_margin_db']:.1f} dB"
        pm = "-" if m["phase_margin_deg"] is None else f"{m['phase_margin_deg']:.0f} deg"
        rms = "-" if r.get("rms_error_um") is None else f"{r['rms_error_um'] * 1e3:.1f} nm"
        follows = "-" if r.get("follows_hz") is None else f"{r['follows_hz']:.4g} Hz"
        print(f"{r['controller']:<24} GM {gm:>8}  PM {pm:>7}  |S| peak {m['sensitivity_peak_db']:.1f} dB  "
              f"model rms {rms}  follows up to {follows}")
    print("saved with the stage model; simulate and the daemon use these parameters by default")


def _cmd_reproduce(args) -> dict:
    from stagehil.workflows.reproduce import reproduce

    cfg = config_of(args)
    with _ProgressBar() as progress:
        summary = reproduce(cfg, args.out, progress=progress)
    return {"out": str(args.out), "results": str(args.out / "results.md"), **summary["complex_reduction_vs_smc_pct"]}


def _cmd_run(args) -> dict:
    from stagehil.daemon import run_daemon

    run_daemon(args.config, overrides=dict(args.overrides))
    return {}


def _cmd_safe_state(args) -> dict:
    """Open the configured driver, put its outputs in the safe state, close; then the
    amplifier's setpoints to 0 V when the config has an [amplifier] (systemd's ExecStopPost)."""
    from stagehil.runtime.amplifier import amplifier_safe_state
    from stagehil.runtime.rig import Rig

    cfg = config_of(args)
    rig = Rig(cfg)  # the driver alone, constructed: no I/O yet
    daq_error = None
    try:
        rig.open().close()  # closing puts the outputs in the safe state first
    except StagehilError as exc:  # the amplifier is still put safe; this error is raised after
        daq_error = exc
    amplifier = amplifier_safe_state(cfg)  # None without [amplifier]; raises if it cannot be made safe
    if daq_error is not None:
        raise daq_error
    return {"ok": True, "driver": cfg.driver.name, "amplifier": amplifier}


def _print_safe_state(r: dict) -> None:
    amp = r["amplifier"]
    print(f"{r['driver']}: outputs in the safe state"
          + (f"; amplifier {amp['name']} on {amp['port']}: setpoints at 0 V" if amp else ""))


def _cmd_sim_amplifier(args) -> dict:
    """A simulated amplifier on a pseudo-terminal: its /dev/pts/N on stdout, served until
    Ctrl-C or SIGTERM (stagehil.runtime.amplifier.run_simulator)."""
    from stagehil.runtime.amplifier import run_simulator

    code = run_simulator(args.amplifier, ["--echo", args.echo, "--model", args.model])
    if code:
        raise SystemExit(code)
    return {}


def _parse_ao(text: str) -> tuple[int, float]:
    channel, sep, volts = text.partition("=")
    try:
        if not sep:
            raise ValueError
        return int(channel), float(volts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--ao takes CH=VOLTS, e.g. 0=2.5, got {text!r}") from None


def _cmd_daq_trace(args) -> dict:
    """One D/A write and/or one A/D read through the configured driver, its register accesses in order."""
    import math

    from stagehil.runtime.daq import trace_registers
    from stagehil.runtime.rig import Rig

    cfg = config_of(args)
    if args.ai is None and args.ao is None:
        raise ParameterError("give --ai CH, --ao CH=VOLTS, or both")
    if args.ao is not None:
        channel, volts = args.ao
        piezo_v = volts * cfg.io.amplifier_gain
        if channel == cfg.io.ao_channel and not (math.isfinite(volts) and cfg.safety.u_min_v <= piezo_v <= cfg.safety.u_max_v):
            raise ParameterError(
                f"--ao {channel}={volts:g}: AO {channel} drives the amplifier ([io] ao_channel), and {volts:g} V x "
                f"{cfg.io.amplifier_gain:g} = {piezo_v:g} V is outside [safety] u_min_v..u_max_v "
                f"({cfg.safety.u_min_v:g}..{cfg.safety.u_max_v:g} V)"
            )
    driver = Rig(cfg).driver  # constructed, not opened: the trace opens it itself, traced
    result = trace_registers(driver, cfg.period_s, ai_channel=args.ai, ao=args.ao,
                             open_ai=(cfg.io.ai_channel,), open_ao=(cfg.io.ao_channel,))
    return {"driver": cfg.driver.name, **result}


def _print_daq_trace(r: dict) -> None:
    def show(title: str, accesses: list[dict]) -> None:
        print(f"{title} ({len(accesses)} accesses):")
        for a in accesses:
            print(f"  {a['op']} {a['offset']:#04x} {8 * a['width']:>2}-bit {a['value']:#06x}")

    show("open: reset and set-up", r["open"])
    if "ao" in r:
        print(f"D/A write: AO {r['ao']['channel']} = {r['ao']['volts']:g} V (code {r['ao']['code']})")
    if "ai" in r:
        print(f"A/D read: AI {r['ai']['channel']} = code {r['ai']['code']}, {r['ai']['volts']:.4f} V")
    show("the write and the read", r["accesses"])
    show("close: outputs back to 0 V", r["close"])


def _cmd_config_check(args) -> dict:
    """Everything `stagehil run` checks before it touches the stage (the same function)."""
    from stagehil.daemon.startup import check_config

    checked = check_config(config_of(args, args.file))
    return {"ok": True, "file": str(args.file), "driver": checked.cfg.driver.name, "device": checked.device,
            "rate_hz": checked.cfg.loop.rate_hz, "controller": checked.controller, "model": checked.model_path}


def _cmd_config_reference(args) -> dict:
    """docs/config.md: the config's keys, then the options of every driver and amplifier that
    stagehil itself ships (entry points of its own distribution: a third party's installed
    beside it does not change the page)."""
    from stagehil.runtime import amplifier, daq
    from stagehil.config import DriverConfig, reference_markdown

    first = DriverConfig().name  # the default driver's options first: others refer to them
    plugins = [(table, ep.name, ep.load().Options)
               for table, group in (("driver", daq.ENTRY_POINT_GROUP), ("amplifier", amplifier.ENTRY_POINT_GROUP))
               for ep in sorted(daq.registered(group).values(), key=lambda ep: (ep.name != first, ep.name))
               if ep.dist is not None and ep.dist.name == "stagehil"]
    return {"markdown": reference_markdown(plugins)}


# The protocol's commands that the command line spells otherwise. A daemon's message names the
# protocol's commands (scripts read it too, so the daemon keeps its words); the command line
# shows it in its own verbs.
CLIENT_VERB_OF_COMMAND = {"load_reference": "load", "set_controller": "set-controller",
                          "set_params": "set-params", "reset_fault": "reset-fault"}
_PROTOCOL_COMMAND = re.compile(r"\b(" + "|".join(CLIENT_VERB_OF_COMMAND) + r")\b")


def _cli_words(message: str) -> str:
    """A daemon's message with the protocol's command names as the CLI's verbs (``reset_fault`` -> ``reset-fault``)."""
    return _PROTOCOL_COMMAND.sub(lambda m: CLIENT_VERB_OF_COMMAND[m.group(1)], message)


def _parse_param(text: str) -> tuple[str, object]:
    """``KEY=VALUE`` of ``set-params`` and ``set-controller --param``: VALUE as a JSON literal
    (``900``, ``1e-3``, ``true``), else as text."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"a parameter is KEY=VALUE, e.g. ki_per_s=900, got {text!r}")
    try:
        return key, json.loads(value)
    except ValueError:
        return key, value


def _add_client_parser(sub) -> None:
    """``stagehil client VERB``: a ``stagehil.wire.client.Client`` from the command line.

    Each verb sets ``run(client, args) -> dict``, the ``--json`` object (the daemon's reply;
    for stream, record and identify, their result), and ``describe(client, args, result) -> str``,
    what a person reads instead: one line saying what changed (``status``: a few lines)."""
    from stagehil.wire import commands, telemetry

    p = sub.add_parser(
        "client", help="talk to a running daemon: status, load, start, stop, stream, record, identify, ...",
        description="Talk to a running daemon (`stagehil run`) over its ZeroMQ sockets (docs/protocol.md). Each verb "
                    "prints what changed, in a line; --json prints the daemon's reply as one JSON object instead.",
        epilog="e.g. stagehil client load paper-triangle; stagehil client start; stagehil client stream; "
               "stagehil client stop")
    p.add_argument("--command", default=commands.COMMAND_ENDPOINT, metavar="ADDR",
                   help="the daemon's command endpoint, its [command] bind (default %(default)s)")
    p.add_argument("--telemetry", default=telemetry.TELEMETRY_ENDPOINT, metavar="ADDR",
                   help="the daemon's telemetry endpoint, its [telemetry] pub (default %(default)s)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="how long to wait for each reply of the daemon, s (default %(default)g)")
    p.add_argument("--key", type=Path, metavar="FILE",
                   help="this client's secret certificate (NAME.key_secret of `stagehil keys generate`), for a daemon "
                        "with CURVE; with --server-key")
    p.add_argument("--server-key", type=Path, metavar="FILE", help="the daemon's public certificate (its .key file)")
    p.add_argument("--telemetry-curve", action="store_true", default=None,
                   help="subscribe with CURVE too (default: as the daemon's status says; give it for a "
                        "telemetry-only key)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object on stdout and nothing else: the daemon's reply (stream, record, "
                        "identify: their result)")
    json_too = argparse.ArgumentParser(add_help=False)  # `client VERB --json` as well as `client --json VERB`
    json_too.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="as `stagehil client --json`")
    verbs = p.add_subparsers(dest="verb", required=True, metavar="VERB", help="what to do (`VERB --help` for each)")

    def verb(name: str, run, describe, text: str) -> argparse.ArgumentParser:
        v = verbs.add_parser(name, parents=[json_too], help=text, description=text[0].upper() + text[1:] + ".")
        v.set_defaults(run=run, describe=describe)
        return v

    verb("status", lambda c, a: c.status(), lambda c, a, r: "\n".join(_status_lines(r)),
         "the daemon's state, controller, reference, fault, loop timing (and amplifier, recorder), in a few lines")
    load = verb("load", _client_load, _describe_load,
                "load a built-in REF or a CSV file (t, yd) as the trajectory (idle)")
    load.add_argument("ref", help="built-in name[:key=value,...] (paper-triangle, paper-complex, sine, triangle, "
                                  "chirp, multisine, step) or a .csv file with columns t (s) and yd (um)")
    load.add_argument("--duration", type=float, metavar="S", help="length of a built-in, s (default 10)")
    load.add_argument("--dt", type=float, metavar="S",
                      help="the period a CSV file is resampled to, s (default: the daemon's loop period, from status)")
    load.add_argument("--learn", action="store_true",
                      help="learning control on the reference's period: a correction learned from the error, from "
                           "the table saved for it if there is one (status shows the iterations; docs/fast-scans.md)")
    load.add_argument("--period", type=float, metavar="S", help="with --learn and a CSV file: the time it repeats after, s")
    verb("start", lambda c, a: c.start(), _describe_start, "run the loaded trajectory from its first sample (idle)")
    verb("stop", lambda c, a: c.stop(), _describe_stop, "end the run: the output ramps to its safe value, then idle")
    verb("estop", lambda c, a: c.estop(), _describe_estop,
         "outputs to the safe state at once; a fault stays latched until reset-fault (aborts an identification)")
    verb("reset-fault", lambda c, a: c.reset_fault(), _describe_reset_fault,
         "clear a latched fault (its cause: `status`); the state goes to idle")
    setc = verb("set-controller", lambda c, a: c.set_controller(a.name, dict(a.params)), _describe_controller,
                "switch to another controller (idle); its telemetry columns come with it")
    setc.add_argument("name", help="adaptive-kp, adaptive-kp-inverse, smc, pid, inverse-feedforward, "
                                   "inverse-feedforward+pid, open-loop (docs/control.md)")
    setc.add_argument("--param", dest="params", action="append", type=_parse_param, default=[], metavar="KEY=VALUE",
                      help="one of its parameters (repeat for more); the others take what `stagehil tune` saved for "
                           "the stage, else the defaults")
    setp = verb("set-params", lambda c, a: c.set_params(dict(a.params)), _describe_controller,
                "change parameters of the current controller (idle; while running only the keys `status` lists as "
                "safe while running)")
    setp.add_argument("params", nargs="+", type=_parse_param, metavar="KEY=VALUE",
                      help="a parameter and its new value: a number, true or false")
    ident = verb("identify", _client_identify, _describe_identify,
                 "identify the stage in the daemon (its KP hysteresis model and dynamics, a job of a minute or more, "
                 "with progress); the daemon then uses the new model. Ctrl-C stops watching, the job goes on")
    ident.add_argument("--method", choices=["nnls", "lms"], help="the fit (default: the daemon's [identify] method)")
    ident.add_argument("--out", metavar="PATH",
                       help="the model file to write, a path on the daemon's machine (default: its [model] path)")
    stream = verb("stream", _client_stream, _describe_stream,
                  "print telemetry to the terminal as it arrives: a row per 0.1 s of loop time (t, yd, y, error, u) "
                  "and the daemon's state changes, then rows, missed rows and the RMS error (Ctrl-C ends it)")
    stream.add_argument("--seconds", type=float, default=5.0, metavar="S", help="how long to stream, s (default 5)")
    stream.add_argument("--forever", dest="seconds", action="store_const", const=None, help="stream until Ctrl-C")
    stream.add_argument("--wait", type=float, default=5.0, metavar="S",
                        help="give up when no telemetry comes within this, s (default 5)")
    rec = verb("record", _record, _describe_record,
               "record telemetry to an HDF5 file as it arrives (the recording format, with the run's controller, "
               "parameters, reference and model; flushed 4 times a second, complete on Ctrl-C)")
    rec.add_argument("file", type=Path, help="the recording to write (.h5)")
    rec.add_argument("--seconds", type=float, default=5.0, help="how long to record, s (default 5)")
    rec.add_argument("--forever", dest="seconds", action="store_const", const=None, help="record until Ctrl-C")
    rec.add_argument("--wait", type=float, default=5.0, help="give up when no telemetry comes within this, s")
    rec.add_argument("--force", action="store_true", help="replace FILE if it exists (default: refuse)")
    p.set_defaults(func=_cmd_client, show=lambda r: None)  # _cmd_client prints: its wording may ask the daemon


def _cmd_client(args) -> dict:
    """Run the verb; print its description unless ``--json``. A daemon that does not answer is
    a ``DaemonTimeout`` saying how to start one; a refusal is the daemon's ``CommandError``,
    naming the verb, in the CLI's words."""
    from stagehil.wire.client import Client, CurveKeys, DaemonTimeout
    from stagehil.wire.errors import CommandError

    curve = CurveKeys.from_options(args.key, args.server_key)
    with Client(args.command, args.telemetry, timeout_s=args.timeout, curve=curve,
                telemetry_curve=args.telemetry_curve) as c:
        try:
            result = args.run(c, args)
            if not args.json:
                print(args.describe(c, args, result))
        except DaemonTimeout as exc:
            raise DaemonTimeout(_no_daemon(args, exc), endpoint=exc.endpoint, timeout_s=exc.timeout_s) from None
        except CommandError as exc:
            raise CommandError(exc.code, f"{args.verb} refused: {_cli_words(exc.message)}") from None
    return result


def _no_daemon(args, exc) -> str:
    """The one hint for a daemon that does not answer, on either socket."""
    within = f" within {exc.timeout_s:g} s" if exc.timeout_s is not None else ""
    if exc.endpoint == args.telemetry:
        text = (f"no telemetry from {exc.endpoint} (--telemetry){within}: is the daemon running, and is that its "
                "[telemetry] pub?")
    else:
        text = f"no daemon answers at {exc.endpoint or args.command} (--command){within}: is it running?"
    text += (" start it with `make run` or `stagehil run --config FILE`; "
             "`systemctl status stagehil@NAME` for the service")
    if args.key is not None:
        text += "; a daemon with CURVE is silent to a key it does not allow (its log says auth.refused)"
    return text


def _rate(dt_s: float) -> str:
    hz = 1.0 / dt_s
    return f"{hz / 1e3:g} kHz" if hz >= 1e3 else f"{hz:g} Hz"


def _params_text(params: dict) -> str:
    return " ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={json.dumps(v)}" for k, v in params.items())


def _state_phrase(s: Status) -> str:
    """The daemon's state in a few words: ``running paper-triangle (pid)``, ``fault: ...``."""
    ref = s.reference
    if s.state == State.FAULT:
        return f"fault: {_cli_words(s.fault or s.fault_cause or 'latched')}"
    if s.state == State.RUNNING:
        text = f"running {ref.name} ({s.controller.name})"
    elif s.state == State.STOPPING:
        text = "stopping (the output ramps to its safe value)"
    else:
        text = "idle" + (f", {ref.name} loaded" if ref else ", no reference loaded")
    job = s.job
    return text + (f"; identification job {job.progress:.0%}" if job and not job.done else "")


def _status_lines(s: Status) -> list[str]:
    """``client status``: a line per part of the daemon (the parts it has)."""
    from stagehil.wire.client import JOB_ENDS

    c, ref, loop = s.controller, s.reference, s.loop
    lines = [f"state       {_state_phrase(s)}",
             f"controller  {c.name}: {_params_text(c.params)}"
             + (f" (safe while running: {', '.join(c.safe_keys)})" if c.safe_keys else "")]
    if ref:
        lines.append(f"reference   {ref.name}: {ref.samples} samples, {ref.duration_s:.1f} s at {_rate(ref.dt)}"
                     + (f", {ref.remaining} to go" if s.state == State.RUNNING else ""))
    jitter, compute = loop.jitter_us.p99, loop.compute_us.p99

    def us(x):
        return "-" if x is None else f"{x:.1f} us"

    lines.append(f"loop        {loop.rate_hz / 1e3:g} kHz, {loop.cycles} cycles; p99 jitter {us(jitter)}, "
                 f"compute {us(compute)}; {loop.overruns} overruns")
    job = s.job_result
    if job:
        lines.append(f"identify    {job.state}"
                     + ("" if job.state in JOB_ENDS else f" {job.progress or 0.0:.0%}")
                     + (f": {job.error}" if job.error else "")
                     + (f", model {job.model_path}" if job.model_path else "")
                     + ("" if job.model_loaded is None else " (in use)" if job.model_loaded else " (not loaded)"))
    amp = s.amplifier
    if amp:
        lines.append(f"amplifier   {amp.name} on {amp.port}: {amp.state}" + (f" ({amp.error})" if amp.error else ""))
    rec = s.recorder
    if rec:
        lines.append(f"recorder    {rec.dir}: " + (f"recording {rec.file}" if rec.file else "between runs")
                     + f"; {rec.runs} runs, {rec.dropped} batches dropped"
                     + ("" if rec.alive else "; restarting")
                     + (f"; {rec.error}" if rec.error else ""))
    return lines


def _client_load(c, args) -> dict:
    if not args.ref.endswith(".csv"):
        if args.period is not None:
            raise ParameterError("--period declares a CSV file's period; a built-in knows its own")
        return c.load_builtin(args.ref, duration_s=args.duration, learn=args.learn)
    from stagehil.numerics.reference import parse_reference

    if args.learn and args.period is None:
        raise ParameterError("--learn with a CSV file needs --period S: the time after which it repeats")
    dt = args.dt or c.status().loop.dt
    ref = parse_reference(args.ref, dt_s=dt, duration_s=1.0, base_dir=Path.cwd())
    return c.load_setpoints(ref.yd_um, dt, learn_period_s=args.period if args.learn else None)


def _describe_load(c, args, r: LoadResult) -> str:
    ref = r.reference
    text = (f"loaded {args.ref}: {ref.samples} samples, {ref.duration_s:.1f} s at {_rate(ref.dt)}; "
            f"{r.state}, `stagehil client start` runs it")
    if args.learn:
        learning = c.status().learning
        if learning is not None:
            text += (f"; learning on frames of {learning.frame_periods} period(s), {learning.periods_per_iteration} "
                     f"periods an iteration, from {learning.started_from} table")
    return text


def _describe_start(c, args, r: StartResult) -> str:
    return (f"started at cycle {r.k_start} ({c.status().controller.name}): {r.state} "
            f"{r.reference.name}, {r.reference.duration_s:.1f} s")


def _describe_stop(c, args, r: StopResult) -> str:
    return f"{r.state}: ramping to {c.status().limits.u_min_v:g} V, then idle"


def _describe_estop(c, args, r: CommandResult) -> str:
    return f"e-stop: {r.state} latched (outputs safe); clear with: stagehil client reset-fault"


def _describe_reset_fault(c, args, r: CommandResult) -> str:
    ref = r.reference
    return f"fault cleared: {r.state}" + (f", {ref.name} still loaded" if ref else "")


def _describe_controller(c, args, r: ControllerResult) -> str:
    """``set-controller`` and ``set-params``: the controller and the parameters given (all of
    them after a switch), and the state."""
    ctl = r.controller
    given = ctl.params if args.verb == "set-controller" else {k: ctl.params[k] for k, _ in args.params}
    return f"{ctl.name}: {_params_text(given)}; {r.state}"


def _client_identify(c, args) -> dict:
    """``client identify``: start the daemon's job and follow it with a progress bar (on stderr)
    until the fit is done; Ctrl-C stops following, and the job goes on."""
    c.identify(method=args.method, out=args.out)

    def on_status(status: Status) -> None:
        if ctrl_c.pressed:  # between two polls: no request is cut in half
            raise KeyboardInterrupt
        _job_progress(progress, status)

    with _ProgressBar() as progress, _CtrlC() as ctrl_c:
        try:
            return c.wait_identify(on_status=on_status)
        except KeyboardInterrupt:
            progress.close()
            print("stopped watching; the identification goes on in the daemon: `stagehil client status` shows it, "
                  "`stagehil client estop` aborts it (and latches a fault)", file=sys.stderr)
            raise SystemExit(130) from None


def _job_progress(progress, status: Status) -> None:
    """``client identify``'s progress: the excitation's samples played (``status.job``), then the fit."""
    job, result = status.job, status.job_result
    if job is not None and result.state == "collecting":
        progress(round(job.progress * result.samples), result.samples, "identify: collecting")
    else:
        progress(0, 1, f"identify: {result.state}")


def _describe_identify(c, args, r: JobResult) -> str:
    v, d = r.validation, r.dynamics
    use = "now in use" if r.model_loaded else f"not loaded: {r.reload_error or 'see the daemon log'}"
    return (f"identified: {r.method} KP model, {r.kernels} kernels, validation max {v.max_error_pct:.3f} % "
            f"rms {v.rms_error_pct:.3f} %; {d['resonance_hz']:.1f} Hz, damping {d['damping_ratio']:.3f}; "
            f"written to {r.model_path} (the daemon's machine), {use}; `stagehil tune --config "
            f"{c.status().daemon.config}` designs the controllers for it")


STREAM_ROW_S = 0.1  # client stream prints a row per this much loop time
STREAM_STATUS_S = 0.5  # and asks for the daemon's state this often (wall clock)
STREAM_COLUMNS = ("t", "yd_um", "y_um", "e_um", "u_v")
STREAM_LEARN_COLUMNS = ("learn_iter", "period_rms_um")  # and these, in nm, while a reference is learned
STREAM_FOR_SECONDS = "the time given (--seconds)"  # the ``ended_by`` of a stream that ran its course


def _stream_rows(batch: Batch) -> list[str]:
    """The rows ``client stream`` prints of a ``tel`` batch: those whose cycle is a multiple of
    ``STREAM_ROW_S`` (regular, whatever the batch size), error in nm."""
    import numpy as np

    every = max(1, round(STREAM_ROW_S / batch.header.dt))
    picked = batch.where(batch["k"] % every == 0)
    cols = picked.select(STREAM_COLUMNS).array * np.array([1, 1, 1, 1e3, 1])
    lines = [f"{t:12.4f} {yd:9.3f} {y:9.3f} {e:8.1f} {u:7.2f}" for t, yd, y, e, u in cols]
    if "learn_iter" in batch.fields:  # learning: the table played and the error of the last whole period
        learn = picked.select(STREAM_LEARN_COLUMNS).array
        lines = [f"{line} {int(it):6d} {rms * 1e3:8.1f}" for line, (it, rms) in zip(lines, learn)]
    return lines


def _client_stream(c, args) -> dict:
    """``client stream``: unless ``--json``, the rows of :func:`_stream_rows` as they come, and a
    ``#`` line for each change of the daemon's state (asked every ``STREAM_STATUS_S``; not
    with a telemetry-only key); returns the summary: rows, missed rows, RMS and largest
    tracking error over the tracked rows (``stagehil.numerics.metrics.TrackingTally``: finite
    ``e_um`` and ``yd_um``, ``fault_code`` 0; a fault's rows left out). The printed text loads with
    ``numpy.loadtxt``: all but the rows are comments. ``--seconds`` count from the first batch."""
    import time

    from stagehil.numerics.metrics import TrackingTally
    from stagehil.wire.client import DaemonTimeout
    from stagehil.wire.errors import ProtocolError

    def say(line: str) -> None:
        if not args.json:
            print(line, flush=True)

    ask_state = not args.telemetry_curve  # a telemetry-only key may not ask for status
    state = _state_phrase(c.status()) if ask_state else "(a telemetry-only key: no state shown)"
    say(f"# {state}")
    say("#" + " ".join(f"{name:>{w}}" for name, w in zip(("t s", "yd um", "y um", "e nm", "u V"), (11, 9, 9, 8, 7))))
    rows_n = missed = 0
    tally = TrackingTally()
    fields: list[str] = []
    t_subscribed = t_first = time.monotonic()
    next_ask, started, ended = t_subscribed + STREAM_STATUS_S, False, STREAM_FOR_SECONDS
    with _CtrlC() as ctrl_c:
        try:
            for batch, gap in c.batches():
                if ctrl_c.pressed:
                    ended = "Ctrl-C"
                    break
                now = time.monotonic()
                if ask_state and now >= next_ask:
                    next_ask, new = now + STREAM_STATUS_S, _state_phrase(c.status())
                    if new != state:
                        say(f"# {new}")
                        state = new
                if batch is not None:
                    if not started:
                        started, t_first = True, now
                    if gap:
                        say(f"# {gap} rows missed")
                    learning = "learn_iter" in batch.fields
                    if learning and "learn_iter" not in fields:
                        say("# learning: then the table played and the RMS error of the last whole period, nm")
                    fields, rows_n, missed = list(batch.fields), rows_n + len(batch), missed + gap
                    tally.add(batch["e_um"], batch["yd_um"], fault_code=batch["fault_code"])
                    for line in _stream_rows(batch):
                        say(line)
                elif not started and now - t_subscribed > args.wait:
                    raise DaemonTimeout("no telemetry", endpoint=c.telemetry_addr, timeout_s=args.wait)
                if started and args.seconds is not None and now - t_first >= args.seconds:
                    break
        except KeyboardInterrupt:
            ended = "Ctrl-C"
        except ProtocolError as exc:  # k0 went back: the daemon restarted
            ended = f"the telemetry stream restarted ({exc.message})"
    m = tally.metrics()  # NaN figures with no tracked row: null
    rms, peak = (m[key] if m["samples"] else None for key in ("rms_error_um", "max_abs_error_um"))
    return {"rows": rows_n, "missed_rows": missed, "fields": fields, "rms_error_um": rms, "max_abs_error_um": peak,
            "ended_by": ended}


def _describe_stream(c, args, r: dict) -> str:
    errors = ("" if r["rms_error_um"] is None else
              f"; tracking error RMS {r['rms_error_um'] * 1e3:.1f} nm, max {r['max_abs_error_um'] * 1e3:.1f} nm")
    ended = "" if r["ended_by"] == STREAM_FOR_SECONDS else f"; ended by {r['ended_by']}"
    return f"# {r['rows']} rows, {r['missed_rows']} missed{errors}{ended}"


def _describe_record(c, args, r: dict) -> str:
    return f"recorded {r['rows']} rows into {r['file']}, {r['missed_rows']} missed (ended by {r['ended_by']})"


RECORD_STATUS_TIMEOUT_S = 1.0  # a recording does not wait longer for the run's metadata


def _record(c, args) -> dict:
    """``client record``: telemetry into the recording format as it arrives
    (``stagehil.workflows.record.StreamRecorder``: flushed at least every ``STREAM_FLUSH_S``, complete on
    Ctrl-C, gaps written into ``/gaps``), with the run's metadata from the daemon's status.
    The file is created with the first batch; none arrives within ``--wait`` s: an error
    asking whether the daemon runs, and no file."""
    import time

    from tqdm import tqdm

    from stagehil.wire.client import Client, DaemonTimeout
    from stagehil.wire.errors import CommandError, ProtocolError
    from stagehil.workflows.record import StreamRecorder

    if not args.force and args.file.exists():
        raise ParameterError(f"{args.file} exists; give another file name, or --force to replace it")
    # What ran, from the daemon's status; a recording is made without it (said in its meta)
    # when the command socket is not ours to ask (a telemetry-only key) or does not answer.
    status, no_status = None, None
    if args.telemetry_curve:
        no_status = "recorded with a telemetry-only key, which may not ask for status"
    else:
        try:
            with Client(c.command_addr, c.telemetry_addr, timeout_s=RECORD_STATUS_TIMEOUT_S, curve=c.curve) as probe:
                status = probe.status()
        except (DaemonTimeout, CommandError) as exc:
            no_status = f"the daemon did not answer status: {exc}"
    meta = {**(status.run_meta() if status is not None else {"kind": "daemon"}), "command": c.command_addr,
            "telemetry": c.telemetry_addr}
    if no_status:
        meta["run_meta_missing"] = no_status
    stream = StreamRecorder(args.file, meta, overwrite=args.force)
    ended = "the time given (--seconds)"
    t_first = time.monotonic()
    bar = tqdm(total=args.seconds, unit="s", desc=f"recording {args.file.name}", leave=False,
               bar_format="{desc}: {n:.1f}/{total_fmt} s {postfix}" if args.seconds else "{desc}: {n:.1f} s {postfix}")
    with _CtrlC() as ctrl_c:  # the file is written batch by batch: Ctrl-C ends it between two batches
        try:
            for batch, gap in c.batches(seconds=None if args.seconds is None else args.seconds + args.wait):
                if ctrl_c.pressed:
                    ended = "Ctrl-C"
                    break
                now = time.monotonic()
                if batch is None:
                    if not stream.started and now - t_first > args.wait:
                        raise ParameterError(f"no telemetry from {c.telemetry_addr} within {args.wait:g} s: is the "
                                             "daemon running, and is that its [telemetry] pub address? (no file written)")
                    stream.tick()
                    continue
                if not stream.started:
                    t_first = now
                if not stream.add(batch, gap):
                    ended = "the daemon's telemetry fields changed (set-controller): record again for the new ones"
                    break
                bar.update(now - t_first - bar.n)
                bar.set_postfix_str(f"{stream.rows_received} rows, {stream.missed_rows} missed", refresh=False)
                if args.seconds is not None and now - t_first >= args.seconds:
                    break
        except KeyboardInterrupt:  # a second Ctrl-C: what was flushed is kept
            ended = "Ctrl-C"
        except ProtocolError as exc:  # k0 went back: the daemon restarted; what came before is kept
            ended = f"the telemetry stream restarted ({exc.message})"
        finally:
            bar.close()
            summary = stream.close(ended_by=ended) if stream.started else None
    return {"file": str(args.file), "rows": summary["rows"], "missed_rows": summary["missed_rows"], "ended_by": ended}


def _add_keys_parser(sub) -> None:
    """``stagehil keys generate``: a CURVE key pair in the ZeroMQ certificate format (stagehil.wire.auth)."""
    keys = sub.add_parser("keys", help="CURVE keys for the daemon and its clients (docs/protocol.md, Authentication)")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    gen = keys_sub.add_parser("generate", help="write a new key pair: NAME.key (public, mode 644: give it out) and "
                                               "NAME.key_secret (mode 600: keep it)")
    gen.add_argument("--out", type=Path, required=True, help="the directory to write to (created, mode 700, if missing)")
    gen.add_argument("--name", help="the files' name (default: this machine's host name); never overwritten")
    _add_json_option(gen, "the key's files")
    gen.set_defaults(func=_cmd_keys_generate, show=lambda r: print(
        f"public key {r['public_key']}\n  {r['public_file']}: the public certificate (give it out: into a daemon's "
        f"curve_allowed_clients, or to its clients as --server-key)\n  {r['secret_file']}: the secret one (mode 600: "
        "keep it; a daemon's [command] curve_secret_key, or a client's --key)"))


def _cmd_keys_generate(args) -> dict:
    from stagehil.wire.auth import default_key_name, generate_keypair

    return generate_keypair(args.out, args.name or default_key_name())


def _add_config_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, metavar="PATH",
                        help=f"the config file (TOML, docs/config.md; default {DEFAULT_CONFIG})")
    add_override_option(parser)


def _add_json_option(parser: argparse.ArgumentParser, what: str = "the result") -> None:
    parser.add_argument("--json", action="store_true",
                        help=f"print {what} as one JSON object on stdout and nothing else there (progress and logs go "
                             "to stderr)")


_REGISTRIES = "(the registered controllers and built-in references)"


class _SimulateHelp(argparse.RawDescriptionHelpFormatter):
    """``simulate --help``, whose epilog lists the controllers and the built-in references
    from their registries. Looked up only when the help is shown: importing every controller
    takes seconds, which every other command would pay."""

    def add_text(self, text):
        super().add_text(_registries_help() if text == _REGISTRIES else text)


def _registries_help() -> str:
    """The controllers (each module's first docstring line) and the built-in references (with
    their defaults), from ``stagehil.control``'s registry and ``stagehil.numerics.reference.BUILTINS``."""
    import inspect
    import textwrap

    from stagehil.control import controller_class, controller_names
    from stagehil.numerics.reference import BUILTINS

    NBSP = "\N{NO-BREAK SPACE}"

    def entry(name: str, text: str) -> str:
        return textwrap.fill(text, width=100, initial_indent=f"  {name:<24} ", subsequent_indent=" " * 27)

    lines = ["controllers (--controller NAME; docs/control.md):"]
    for name in controller_names():
        doc = inspect.getmodule(controller_class(name)).__doc__ or ""
        lines.append(entry(name, doc.splitlines()[0].removeprefix(f"`{name}`: ") if doc else ""))
    lines += ["", "built-in references (--reference NAME or NAME:key=value,...):"]
    for name, builtin in BUILTINS.items():
        defaults = ", ".join(f"{k}={v:g}{NBSP + builtin.units[k] if builtin.units.get(k) else ''}"
                             for k, v in builtin.defaults.items())  # a value and its unit stay on one line
        lines.append(entry(name, f"{builtin.doc} (defaults: {defaults})"))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="stagehil", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"stagehil {__version__}")
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                   help="the least severe log messages written to stderr (default info)")
    sub = p.add_subparsers(dest="command", required=True)

    ident = sub.add_parser("identify", help="identify the stage: drive the excitation through the configured driver, "
                                            "fit the KP hysteresis model and the dynamics, write the stage-model file")
    _add_config_option(ident)
    ident.add_argument("--out", type=Path, metavar="MODEL.json",
                       help="the stage-model file to write (default: [model] path of the config)")
    ident.add_argument("--method", choices=["nnls", "lms"],
                       help="fit method: non-negative least squares, or the paper's gradient descent (default: "
                            "[identify] method)")
    _add_json_option(ident)
    ident.set_defaults(func=_cmd_identify, show=_print_identify)

    sim = sub.add_parser("simulate", help="closed loop against the simulated stage, offline and as fast as the CPU "
                                          "allows (the daemon's cycle)",
                         epilog=_REGISTRIES, formatter_class=_SimulateHelp)
    _add_config_option(sim)
    sim.add_argument("--controller", required=True, metavar="NAME", help="the controller (listed below)")
    sim.add_argument("--reference", required=True, metavar="REF",
                     help="a built-in reference, NAME[:key=value,...] (listed below), or a CSV file (columns t in s, "
                          "yd in um)")
    sim.add_argument("--duration", type=float, required=True, metavar="S", help="how long to run, s")
    sim.add_argument("--settle", type=float, default=0.0, metavar="S",
                     help="the start excluded from the error figures, s (default 0)")
    sim.add_argument("--record", type=Path, metavar="FILE",
                     help="write the run's signals and metadata to this HDF5 recording (`stagehil report` plots it); "
                          "an existing FILE is refused without --force")
    sim.add_argument("--force", action="store_true", help="with --record: replace FILE if it exists")
    sim.add_argument("--learn", action="store_true",
                     help="learning control on the reference's period: a correction per harmonic learned from the "
                          "error, starting from the table saved beside the stage model for this reference, rate and "
                          "controller, and saved there (docs/fast-scans.md)")
    sim.add_argument("--fresh", action="store_true", help="with --learn: start from no table (the best one is still saved)")
    _add_json_option(sim)
    sim.set_defaults(func=_cmd_simulate, show=_print_simulate, exit_on_fault=True)

    rep = sub.add_parser("report", help="PNG figures of a recording (simulate --record, client record, the daemon's "
                                        "recorder): tracking, control, adaptive estimates, hysteresis loop")
    rep.add_argument("file", type=Path, help="the recording (.h5)")
    rep.add_argument("--out", type=Path, required=True, metavar="DIR",
                     help="the directory to write the figures to (created; figures there are replaced)")
    rep.add_argument("--settle", type=float, metavar="S",
                     help="the start excluded from the error figures, s from the first row (default: the recording's "
                          "settle_s, else none)")
    _add_json_option(rep, 'the figures written, {"figures": [...]},')
    rep.set_defaults(func=_cmd_report, show=lambda r: print("\n".join(r["figures"])))

    tun = sub.add_parser(
        "tune", help="design the controllers' parameters for the identified stage, with stability margins; saved with the stage model"
    )
    _add_config_option(tun)
    tun.add_argument("--controller", metavar="NAME", help="tune only this one (default: every controller)")
    _add_json_option(tun, "the result (a list of them without --controller)")
    tun.set_defaults(func=_cmd_tune, show=_print_tune)

    rp = sub.add_parser("reproduce", help="the paper's experiments in simulation: tables and figures")
    _add_config_option(rp)
    rp.add_argument("--out", type=Path, required=True, metavar="DIR",
                    help="the directory for results.md, results.json, the stage model and the figures (created)")
    _add_json_option(rp, "a summary")
    rp.set_defaults(func=_cmd_reproduce, show=lambda r: print(f"written {r['results']}"))

    run = sub.add_parser("run", help="the daemon, in the foreground (what systemd runs)")
    _add_config_option(run)
    run.set_defaults(func=_cmd_run, show=lambda r: None)

    from stagehil.workflows.benchloop import add_bench_parser

    add_bench_parser(sub)
    _add_client_parser(sub)
    _add_keys_parser(sub)

    from stagehil.facility import scope  # imports no Qt: that waits for the window (the `scope` extra)

    scope_parser = sub.add_parser("scope", help="live plots of a running daemon's telemetry, with Load/Start/Stop/"
                                                "E-stop buttons (docs/scope.md; pip install 'stagehil[scope]')")
    scope.add_scope_arguments(scope_parser)
    scope_parser.set_defaults(func=scope.run, show=scope.print_result)

    from stagehil.facility import ioc  # imports no caproto: that waits for the server (the `epics` extra)

    ioc_parser = sub.add_parser("ioc", help="the stage on EPICS Channel Access: a motor record and the daemon's "
                                            "state as PVs (docs/epics.md; pip install 'stagehil[epics]')")
    ioc.add_ioc_arguments(ioc_parser)
    ioc_parser.set_defaults(func=ioc.run, show=ioc.print_result)

    safe = sub.add_parser("safe-state", help="put the configured driver's outputs in the safe state and exit")
    _add_config_option(safe)
    _add_json_option(safe)
    safe.set_defaults(func=_cmd_safe_state, show=_print_safe_state)

    sim_amp = sub.add_parser("sim-amplifier", help="a simulated MDT69xB amplifier on a pseudo-terminal: prints its "
                                                   "/dev/pts/N, serves until Ctrl-C or SIGTERM")
    sim_amp.add_argument("--echo", choices=["on", "off"], default="on", help="echo at power-up (real units come up either way)")
    sim_amp.add_argument("--model", choices=["693B", "694B"], default="693B",
                         help="the unit simulated: MDT693B (3 channels) or MDT694B (1); default 693B")
    sim_amp.add_argument("--amplifier", default="mdt69x", help="the amplifier driver whose simulator to run")
    sim_amp.set_defaults(func=_cmd_sim_amplifier, show=lambda r: None)

    daq = sub.add_parser("daq", help="the DAQ card itself, through the configured driver")
    daq_sub = daq.add_subparsers(dest="daq_command", required=True)
    trace = daq_sub.add_parser(
        "trace", help="one D/A write and/or one A/D read through the configured driver, printing every register access "
                      "in order (register-level drivers); the outputs go back to 0 V at exit")
    _add_config_option(trace)
    trace.add_argument("--ai", type=int, metavar="CH", help="read this analog input once")
    trace.add_argument("--ao", type=_parse_ao, metavar="CH=VOLTS",
                       help="write this analog output once (checked against [safety] when it drives the amplifier)")
    _add_json_option(trace, '{"accesses": [...], ...}')
    trace.set_defaults(func=_cmd_daq_trace, show=_print_daq_trace)

    cfg = sub.add_parser("config", help="configuration files: check one, or print the reference of every key")
    cfg_sub = cfg.add_subparsers(dest="config_command", required=True)
    check = cfg_sub.add_parser("check", help="check a config file as `run` would, without touching the stage")
    check.add_argument("file", type=Path, help="the config file (TOML)")
    add_override_option(check)
    _add_json_option(check)
    check.set_defaults(func=_cmd_config_check, show=lambda r: print(
        f"{r['file']}: ok (driver {r['driver']}, {r['rate_hz']:g} Hz, controller {r['controller']}, model {r['model']})"))
    ref = cfg_sub.add_parser("reference", help="print the reference of every config section and key, and of the "
                                               "shipped drivers' and amplifiers' options, as Markdown (docs/config.md)")
    _add_json_option(ref, '{"markdown": ...}')
    ref.set_defaults(func=_cmd_config_reference, show=lambda r: print(r["markdown"], end=""))
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    log.configure(args.log_level)
    try:
        result = args.func(args)
    except StagehilError as exc:
        if restart_cannot_fix(exc):  # bad input or config, a stage or address taken: systemd must not retry
            print(f"stagehil: {exc}", file=sys.stderr)
            return EXIT_USAGE
        print(f"stagehil: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    if getattr(args, "json", False):
        json.dump(result.to_json() if isinstance(result, Reply) else result, sys.stdout)
        sys.stdout.write("\n")
    else:
        args.show(result)
    if getattr(args, "exit_on_fault", False) and result.get("fault"):
        return EXIT_FAULT
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
