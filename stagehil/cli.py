"""The `stagehil` command line. `--json` prints exactly one JSON object on stdout; logs go to stderr.

Exit codes: 0 success; 2 when running the same command again cannot help (bad input: config,
arguments, model file; a stage or address held by another process); 1 a runtime failure (driver
or hardware, a process that died), which systemd's ``Restart=on-failure`` retries.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from stagehil import log
from stagehil.config import DEFAULT_CONFIG, load_config
from stagehil.errors import ParameterError, StagehilError, restart_cannot_fix

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
EXIT_FAULT = 3  # the command ran and reports a safety fault (its output says which)


def _cmd_identify(args) -> dict:
    from stagehil.identify import run_identification

    cfg = load_config(args.config)
    logger = log.get_logger("identify")
    logger.info("identify.start", config=str(args.config), driver=cfg.driver.name, method=args.method or cfg.identify.method)
    result = run_identification(cfg, method=args.method, out_path=args.out,
                                progress=lambda line: print(line, file=sys.stderr, flush=True))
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
    from stagehil.simulate import run_simulation

    cfg = load_config(args.config)
    if args.record is not None and args.record.exists() and not args.record.is_file():
        raise ParameterError(f"--record {args.record}: not a file")
    result, _, _ = run_simulation(
        cfg,
        controller=args.controller,
        reference=args.reference,
        duration_s=args.duration,
        settle_s=args.settle,
        record=args.record,
        base_dir=Path.cwd(),
        on_fault="report",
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
        f"{r['realtime_factor']:.1f}x real time"
    )


def _cmd_report(args) -> dict:
    from stagehil.report import make_report

    paths = make_report(args.file, args.out)
    return {"figures": [str(p) for p in paths]}


def _cmd_tune(args):
    from stagehil.control import controller_class
    from stagehil.tune import tune_all

    cfg = load_config(args.config)
    if args.controller is not None:
        controller_class(args.controller)  # an unknown name is a usage error before any work
    results = tune_all(cfg, None if args.controller is None else [args.controller],
                       progress=lambda line: print(line, file=sys.stderr, flush=True))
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
        print(f"{r['controller']:<24} GM {gm:>8}  PM {pm:>7}  |S| peak {m['sensitivity_peak_db']:.1f} dB  "
              f"model rms {rms}")
    print("saved with the stage model; simulate and the daemon use these parameters by default")


def _cmd_reproduce(args) -> dict:
    from stagehil.reproduce import reproduce

    cfg = load_config(args.config)
    summary = reproduce(cfg, args.out, log=lambda line: print(line, file=sys.stderr, flush=True))
    return {"out": str(args.out), "results": str(args.out / "results.md"), **summary["complex_reduction_vs_smc_pct"]}


def _cmd_run(args) -> dict:
    from stagehil.daemon import run_daemon

    run_daemon(args.config)
    return {}


def _cmd_safe_state(args) -> dict:
    """Open the configured driver, put its outputs in the safe state, close; then the
    amplifier's setpoints to 0 V when the config has an [amplifier] (systemd's ExecStopPost)."""
    from stagehil.amplifier import amplifier_safe_state
    from stagehil.daq import create_driver

    cfg = load_config(args.config)
    driver = create_driver(cfg.driver.name, cfg.driver.options)
    daq_error = None
    try:
        driver.open(cfg.period_s, (cfg.io.ai_channel,), (cfg.io.ao_channel,))
        driver.safe_state()
    except StagehilError as exc:  # the amplifier is still put safe; this error is raised after
        daq_error = exc
    finally:
        driver.close()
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
    Ctrl-C or SIGTERM (stagehil.amplifier.run_simulator)."""
    from stagehil.amplifier import run_simulator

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

    from stagehil.daq import create_driver, trace_registers

    cfg = load_config(args.config)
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
    driver = create_driver(cfg.driver.name, cfg.driver.options)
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

    checked = check_config(load_config(args.file))
    return {"ok": True, "file": str(args.file), "driver": checked.cfg.driver.name, "device": checked.device,
            "rate_hz": checked.cfg.loop.rate_hz, "controller": checked.controller, "model": checked.model_path}


def _add_client_parser(sub) -> None:
    """``stagehil client``: a ``stagehil.client.Client`` from the command line."""
    from stagehil import protocol

    p = sub.add_parser("client", help="talk to a running daemon")
    p.add_argument("--command", default=protocol.COMMAND_ENDPOINT, help="the daemon's command endpoint")
    p.add_argument("--telemetry", default=protocol.TELEMETRY_ENDPOINT, help="the daemon's telemetry endpoint")
    p.add_argument("--timeout", type=float, default=5.0)
    p.add_argument("--key", type=Path, metavar="FILE",
                   help="this client's secret certificate (NAME.key_secret of `stagehil keys generate`), for a daemon "
                        "with CURVE; with --server-key")
    p.add_argument("--server-key", type=Path, metavar="FILE", help="the daemon's public certificate (its .key file)")
    p.add_argument("--telemetry-curve", action="store_true", default=None,
                   help="subscribe with CURVE too (default: as the daemon's status says; give it for a "
                        "telemetry-only key)")
    p.add_argument("--json", action="store_true")
    verbs = p.add_subparsers(dest="verb", required=True)
    verbs.add_parser("status")
    load = verbs.add_parser("load", help="load a built-in REF or a CSV file (t, yd)")
    load.add_argument("ref", help="built-in name[:key=value,...] or a .csv file")
    load.add_argument("--duration", type=float, help="length of a built-in, s")
    load.add_argument("--dt", type=float, default=1e-4, help="loop period the CSV is resampled to, s")
    for verb in ("start", "stop", "estop", "reset-fault"):
        verbs.add_parser(verb)
    stream = verbs.add_parser("stream", help="print telemetry to the terminal")
    stream.add_argument("--seconds", type=float, default=5.0)
    rec = verbs.add_parser("record", help="record telemetry to an HDF5 file as it arrives (the recording format, "
                                          "with the run's controller, parameters, reference and model; flushed 4 "
                                          "times a second, complete on Ctrl-C)")
    rec.add_argument("file", type=Path, help="the recording to write (.h5)")
    rec.add_argument("--seconds", type=float, default=5.0, help="how long to record, s (default 5)")
    rec.add_argument("--forever", dest="seconds", action="store_const", const=None, help="record until Ctrl-C")
    rec.add_argument("--wait", type=float, default=5.0, help="give up when no telemetry comes within this, s")
    rec.add_argument("--force", action="store_true", help="replace FILE if it exists (default: refuse)")
    p.set_defaults(func=_cmd_client, show=_show_client)


def _cmd_client(args) -> dict:
    import numpy as np

    from stagehil.client import Client, CurveKeys

    curve = None
    if args.key is not None or args.server_key is not None:
        if args.key is None or args.server_key is None:
            raise ParameterError("--key and --server-key go together: this client's NAME.key_secret and the "
                                 "daemon's public .key file")
        curve = CurveKeys.load(args.key, args.server_key)
    with Client(args.command, args.telemetry, timeout_s=args.timeout, curve=curve,
                telemetry_curve=args.telemetry_curve) as c:
        verb = args.verb
        if verb == "status":
            return c.status()
        if verb == "load":
            if args.ref.endswith(".csv"):
                from stagehil.reference import parse_reference

                ref = parse_reference(args.ref, dt_s=args.dt, duration_s=1.0, base_dir=Path.cwd())
                return c.load_setpoints(ref.yd_um, args.dt)
            return c.load_builtin(args.ref, duration_s=args.duration)
        if verb in ("start", "stop", "estop"):
            return getattr(c, verb)()
        if verb == "reset-fault":
            return c.reset_fault()
        if verb == "record":
            return _record(c, args)
        fields, rows, missed = c.telemetry(seconds=args.seconds)
        summary = {"rows": int(rows.shape[0]), "missed_rows": missed, "fields": fields}
        if rows.size and "e_um" in fields:
            e = rows[:, fields.index("e_um")]
            summary |= {"rms_error_um": float(np.sqrt(np.mean(e * e))), "max_abs_error_um": float(np.max(np.abs(e)))}
        return summary


RECORD_STATUS_TIMEOUT_S = 1.0  # a recording does not wait longer for the run's metadata


def _record(c, args) -> dict:
    """``client record``: telemetry into the recording format as it arrives
    (``stagehil.record.StreamRecorder``: flushed at least every ``STREAM_FLUSH_S``, complete on
    Ctrl-C, gaps written into ``/gaps``), with the run's metadata from the daemon's status.
    The file is created with the first batch; none arrives within ``--wait`` s: an error
    asking whether the daemon runs, and no file."""
    import time

    from tqdm import tqdm

    from stagehil.client import Client, DaemonTimeout
    from stagehil.protocol import CommandError, ProtocolError, run_meta
    from stagehil.record import StreamRecorder

    if not args.force and args.file.exists():
        raise ParameterError(f"{args.file} exists; give another file name, or --force to replace it")
    # What ran, from the daemon's status; a recording is made without it (said in its meta)
    # when the command socket is not ours to ask (a telemetry-only key) or does not answer.
    status, no_status = {}, None
    if args.telemetry_curve:
        no_status = "recorded with a telemetry-only key, which may not ask for status"
    else:
        try:
            with Client(c.command_addr, c.telemetry_addr, timeout_s=RECORD_STATUS_TIMEOUT_S, curve=c.curve) as probe:
                status = probe.status()
        except (DaemonTimeout, CommandError) as exc:
            no_status = f"the daemon did not answer status: {exc}"
    meta = {**run_meta(status), "command": c.command_addr, "telemetry": c.telemetry_addr}
    if no_status:
        meta["run_meta_missing"] = no_status
    stream = StreamRecorder(args.file, meta, overwrite=args.force)
    ended = "the time given (--seconds)"
    t_first = time.monotonic()
    bar = tqdm(total=args.seconds, unit="s", desc=f"recording {args.file.name}", leave=False,
               bar_format="{desc}: {n:.1f}/{total_fmt} s {postfix}" if args.seconds else "{desc}: {n:.1f} s {postfix}")
    try:
        for header, rows, gap in c.batches(seconds=None if args.seconds is None else args.seconds + args.wait):
            now = time.monotonic()
            if header is None:
                if not stream.started and now - t_first > args.wait:
                    raise ParameterError(f"no telemetry from {c.telemetry_addr} within {args.wait:g} s: is the daemon "
                                         "running, and is that its [telemetry] pub address? (no file written)")
                stream.tick()
                continue
            if not stream.started:
                t_first = now
            if not stream.add(header, rows, gap):
                ended = "the daemon's telemetry fields changed (set-controller): record again for the new ones"
                break
            bar.update(now - t_first - bar.n)
            bar.set_postfix_str(f"{stream.rows_received} rows, "
                                f"{stream.missed_rows} missed", refresh=False)
            if args.seconds is not None and now - t_first >= args.seconds:
                break
    except KeyboardInterrupt:
        ended = "Ctrl-C"
    except ProtocolError as exc:  # k0 went back: the daemon restarted; what came before is kept
        ended = f"the telemetry stream restarted ({exc.message})"
    finally:
        bar.close()
        summary = stream.close(ended_by=ended) if stream.started else None
    return {"file": str(args.file), "rows": summary["rows"], "missed_rows": summary["missed_rows"], "ended_by": ended}


def _show_client(r: dict) -> None:
    print(json.dumps(r, indent=1, default=str))


def _add_keys_parser(sub) -> None:
    """``stagehil keys generate``: a CURVE key pair in the ZeroMQ certificate format (stagehil.auth)."""
    keys = sub.add_parser("keys", help="CURVE keys for the daemon and its clients (docs/protocol.md, Authentication)")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True)
    gen = keys_sub.add_parser("generate", help="write a new key pair: NAME.key (public, mode 644: give it out) and "
                                               "NAME.key_secret (mode 600: keep it)")
    gen.add_argument("--out", type=Path, required=True, help="the directory to write to (created, mode 700, if missing)")
    gen.add_argument("--name", help="the files' name (default: this machine's host name); never overwritten")
    gen.add_argument("--json", action="store_true")
    gen.set_defaults(func=_cmd_keys_generate, show=lambda r: print(
        f"public key {r['public_key']}\n  {r['public_file']}: the public certificate (give it out: into a daemon's "
        f"curve_allowed_clients, or to its clients as --server-key)\n  {r['secret_file']}: the secret one (mode 600: "
        "keep it; a daemon's [command] curve_secret_key, or a client's --key)"))


def _cmd_keys_generate(args) -> dict:
    from stagehil.auth import default_key_name, generate_keypair

    return generate_keypair(args.out, args.name or default_key_name())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="stagehil", description=__doc__.splitlines()[0])
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    sub = p.add_subparsers(dest="command", required=True)

    ident = sub.add_parser("identify", help="identify the stage's KP hysteresis model")
    ident.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    ident.add_argument("--out", type=Path, help="model file (default: [model] path of the config)")
    ident.add_argument("--method", choices=["nnls", "lms"], help="fit method (default: [identify] method)")
    ident.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    ident.set_defaults(func=_cmd_identify, show=_print_identify)

    sim = sub.add_parser("simulate", help="closed loop against the simulated stage, offline")
    sim.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    sim.add_argument("--controller", required=True, help="controller name (see docs/control.md)")
    sim.add_argument("--reference", required=True, help="built-in name[:key=value,...] or a CSV file (t, yd)")
    sim.add_argument("--duration", type=float, required=True, help="seconds")
    sim.add_argument("--settle", type=float, default=0.0, help="seconds excluded from the error figures")
    sim.add_argument("--record", type=Path, help="write the run's signals to this HDF5 file")
    sim.add_argument("--json", action="store_true")
    sim.set_defaults(func=_cmd_simulate, show=_print_simulate, exit_on_fault=True)

    rep = sub.add_parser("report", help="PNG figures from a recording")
    rep.add_argument("file", type=Path)
    rep.add_argument("--out", type=Path, required=True)
    rep.add_argument("--json", action="store_true")
    rep.set_defaults(func=_cmd_report, show=lambda r: print("\n".join(r["figures"])))

    tun = sub.add_parser(
        "tune", help="design the controllers' parameters for the identified stage, with stability margins; saved with the stage model"
    )
    tun.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    tun.add_argument("--controller", help="tune only this one (default: every controller)")
    tun.add_argument("--json", action="store_true", help="one JSON object (a list without --controller) on stdout")
    tun.set_defaults(func=_cmd_tune, show=_print_tune)

    rp = sub.add_parser("reproduce", help="the paper's experiments in simulation: tables and figures")
    rp.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    rp.add_argument("--out", type=Path, required=True)
    rp.add_argument("--json", action="store_true")
    rp.set_defaults(func=_cmd_reproduce, show=lambda r: print(f"written {r['results']}"))

    run = sub.add_parser("run", help="the daemon, in the foreground (what systemd runs)")
    run.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    run.set_defaults(func=_cmd_run, show=lambda r: None)

    from stagehil.benchloop import add_bench_parser

    add_bench_parser(sub)
    _add_client_parser(sub)
    _add_keys_parser(sub)

    safe = sub.add_parser("safe-state", help="put the configured driver's outputs in the safe state and exit")
    safe.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    safe.add_argument("--json", action="store_true")
    safe.set_defaults(func=_cmd_safe_state, show=_print_safe_state)

    sim_amp = sub.add_parser("sim-amplifier", help="a simulated MDT69xB amplifier on a pseudo-terminal: prints its "
                                                   "/dev/pts/N, serves until Ctrl-C or SIGTERM")
    sim_amp.add_argument("--echo", choices=["on", "off"], default="on", help="echo at power-up (real units come up either way)")
    sim_amp.add_argument("--model", choices=["693B", "694B"], default="693B")
    sim_amp.add_argument("--amplifier", default="mdt69x", help="the amplifier driver whose simulator to run")
    sim_amp.set_defaults(func=_cmd_sim_amplifier, show=lambda r: None)

    daq = sub.add_parser("daq", help="the DAQ card itself")
    daq_sub = daq.add_subparsers(dest="daq_command", required=True)
    trace = daq_sub.add_parser(
        "trace", help="one D/A write and/or one A/D read through the configured driver, printing every register access "
                      "in order (register-level drivers); the outputs go back to 0 V at exit")
    trace.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    trace.add_argument("--ai", type=int, metavar="CH", help="read this analog input once")
    trace.add_argument("--ao", type=_parse_ao, metavar="CH=VOLTS",
                       help="write this analog output once (checked against [safety] when it drives the amplifier)")
    trace.add_argument("--json", action="store_true", help='print {"accesses": [...], ...} on stdout')
    trace.set_defaults(func=_cmd_daq_trace, show=_print_daq_trace)

    cfg = sub.add_parser("config", help="configuration files")
    cfg_sub = cfg.add_subparsers(dest="config_command", required=True)
    check = cfg_sub.add_parser("check", help="check a config file as `run` would, without touching the stage")
    check.add_argument("file", type=Path)
    check.add_argument("--json", action="store_true")
    check.set_defaults(func=_cmd_config_check, show=lambda r: print(
        f"{r['file']}: ok (driver {r['driver']}, {r['rate_hz']:g} Hz, controller {r['controller']}, model {r['model']})"))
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
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        args.show(result)
    if getattr(args, "exit_on_fault", False) and result.get("fault"):
        return EXIT_FAULT
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
