"""The Thorlabs MDT693B / MDT694B piezo amplifier over its USB serial port (pyserial).

What the driver does to the unit, and why (the protocol facts are in ``protocol``):

``open()``
    1. Opens the port exclusively (115200 8N1, no flow control), so no second program can
       interleave commands with ours.
    2. Sends a blank line and waits for ``CMD_NOT_DEFINED`` and the prompt: that ends any
       half line another program left, drains any reply still owed, and shows the prompt.
    3. A ``*`` prompt is compatibility mode: ``cm=0``, then the blank line again, which must
       now end in ``>``.
    4. ``echo=0`` (the reply shows whether echo was on; it is tolerated either way, since a
       unit that was power-cycled comes back with echo as it was saved).
    5. ``id?`` (model, firmware, serial number).
    6. The safe state: every channel's setpoint to 0 V (the unit restores its last output at
       power-on, so 0 V is never a given) and master scan off on the 693B.
    7. ``vlimit?`` (the limit switch, read by the unit at power-on only), ``xmin?``/``xmax?``
       and the y/z forms on the 693B, ``sysmin?``/``sysmax?`` where the firmware has them. A
       unit that is not the configured model is refused.

``prepare_for_run(limits)``
    Refuses a unit whose EXT gain (limit switch / 10 V) differs from ``[io] amplifier_gain``
    (the loop's every voltage would be off by the ratio), or whose limit switch or
    ``sysmax`` is below the clamp; sets ``xmin=0`` and ``xmax=clamp`` on the used channels
    and reads them back, sets the setpoints to 0 V again, and reads the outputs back: each
    must be within ``offset_tolerance_v`` of 0 (the unit's readback is measured, 0.21-0.24 V
    with 0 V set, and includes G x EXT: the DAQ output must be at 0 V then too).

Errors are typed (``stagehil.runtime.amplifier``): nothing back within ``timeout_s`` is an
``AmplifierTimeout``, noise or a reply without a prompt an ``AmplifierProtocolError``,
``CMD_NOT_DEFINED`` or ``!`` an ``AmplifierCommandError``. ``timeout_s`` bounds a whole call,
recovery included: the reply is awaited for ``timeout_s`` less a resynchronisation budget
(a quarter of it, at most ``RESYNC_MAX_S``), and after a timeout or a garbled reply the driver
resynchronises within that budget (the blank line of step 2) before it raises; if even that
fails it closes the port. So the typed error comes within ``timeout_s``, and on return the
link is either in step with the unit or closed, never in between. A command is written whole in one ``write`` of a few
bytes; values are written so that a command cut short can only ask for less (``protocol.
format_volts``).
"""

from __future__ import annotations

import errno
import termios
import time
from typing import ClassVar

import serial

from stagehil.runtime.amplifier import (
    AmplifierCommandError, AmplifierError, AmplifierMismatchError, AmplifierProtocolError, AmplifierTimeout,
    AmplifierUnavailableError, RunLimits,
)
from stagehil.errors import ConfigError, DriverStateError, ParameterError

from stagehil_mdt69x import protocol as P
from stagehil_mdt69x.options import MODEL_CHANNELS, Mdt69xOptions
from stagehil_mdt69x.simulator import SimulatedMdt69x, main as _simulator_main

BAUD_RATE = 115200
READ_SLICE_S = 0.02  # one read() blocks at most this long; the reply's deadline is timeout_s
RESYNC_MAX_S = 0.25  # of a command's timeout_s, kept for resynchronising after a bad reply (a live unit answers in ms)
EXT_RANGE_V = (0.0, 10.0)  # the EXT input: 0-10 V into 10 kOhm, a negative input damages it [MB 5.5]
#: What a port whose device went away raises (the cable pulled, the unit off): pyserial's
#: errors, OSError (``in_waiting``), and ``termios.error`` from the input flush every command
#: starts with, which a hung-up tty fails with EIO and which is not an OSError: uncaught, it
#: escaped as an untyped error and left the dead port open, so no reconnect could succeed.
LINK_ERRORS = (serial.SerialException, OSError, termios.error)
EXT_GAINS = {75.0: 7.5, 100.0: 10.0, 150.0: 15.0}  # limit switch (V) -> EXT gain (V/V) [MB 5.5-5.8]


class Mdt69xAmplifier:
    """A Thorlabs MDT693B or MDT694B on a serial port (``[amplifier] name = "mdt69x"``).

    Parameters
    ----------
    options : Mdt69xOptions
        The validated ``[amplifier.options]``. Constructing does no I/O.

    Not thread-safe: one caller at a time (the daemon's supervisor thread serialises).
    """

    Options: ClassVar[type[Mdt69xOptions]] = Mdt69xOptions
    #: The simulated unit (a pseudo-terminal serving this protocol), a first-class backend.
    Simulator: ClassVar[type[SimulatedMdt69x]] = SimulatedMdt69x
    #: ``stagehil sim-amplifier``: ``simulator_main(argv) -> exit code``.
    simulator_main = staticmethod(_simulator_main)

    def __init__(self, options: Mdt69xOptions):
        self.options = options
        self._ser: serial.Serial | None = None
        self.opened = False  # open() completed: identity, limits read, safe state set
        self.identity: dict | None = None
        self.limit_v: float | None = None
        self.limits_v: dict[str, tuple[float, float]] = {}  # per channel of the unit, as read at open
        self.sys_limits_v: tuple[float | None, float | None] = (None, None)
        self.clamp_v: float | None = None  # what prepare_for_run set
        self.echo_at_connect: bool | None = None
        self.compat_mode_at_connect: bool | None = None
        self.echo: bool | None = None  # the last reply was echoed
        self.last_error: str | None = None

    # -- the Amplifier protocol ------------------------------------------------------------

    def device_id(self) -> str:
        return self.options.port

    def check_limits(self, limits: RunLimits) -> None:
        """The options against the loop's limits, without I/O: what no MDT69xB could honour
        is a ``ConfigError`` now rather than at the first power-on."""
        o = self.options
        if limits.u_min_v < 0.0:
            raise ConfigError(
                f"safety.u_min_v = {limits.u_min_v:g} V with [amplifier] {o.port}: the MDT69xB's EXT input takes "
                "0-10 V and a negative input damages it; set [safety] u_min_v >= 0")
        gains = sorted(EXT_GAINS.values())
        if not any(abs(limits.amplifier_gain - g) <= 1e-3 * g for g in gains):
            raise ConfigError(
                f"io.amplifier_gain = {limits.amplifier_gain:g}: an MDT69xB's EXT gain is 7.5, 10 or 15 V/V (limit "
                "switch at 75, 100 or 150 V); set [io] amplifier_gain to the one of its switch")
        ext_max_v = limits.u_max_v / limits.amplifier_gain
        if ext_max_v > EXT_RANGE_V[1] * (1 + 1e-3):
            raise ConfigError(
                f"safety.u_max_v = {limits.u_max_v:g} V is {ext_max_v:g} V on the MDT69xB's EXT input at "
                f"io.amplifier_gain = {limits.amplifier_gain:g}, above its 0-10 V range; lower [safety] u_max_v")
        if o.clamp_v is not None and o.clamp_v > limits.u_max_v:
            raise ConfigError(
                f"amplifier.options.clamp_v = {o.clamp_v:g} V is above safety.u_max_v = {limits.u_max_v:g} V: the "
                "hardware clamp must sit at or below the loop's own limit; lower clamp_v, or leave it out "
                "(it defaults to u_max_v)")
        clamp = self._clamp_for(limits)
        if clamp > max(EXT_GAINS):
            raise ConfigError(f"the amplifier clamp would be {clamp:g} V; no MDT69xB outputs more than 150 V: "
                              "set amplifier.options.clamp_v or lower [safety] u_max_v")

    def open(self) -> None:
        """Connect and bring the unit to a known, safe state (the module's steps 1-7).

        On an open driver it runs the steps again on the same port (a reconnect). Raises the
        typed errors; a unit that is not the configured one is an ``AmplifierMismatchError``
        after its outputs were set safe all the same.
        """
        self.opened = False
        self._link()
        self._read_identity()
        self._zero_outputs()  # first: whatever else this unit turns out to be, its outputs are at 0 V
        self._read_limits()
        self._check_identity()
        self.opened = True

    def prepare_for_run(self, limits: RunLimits, *, verify_output: bool = True) -> dict:
        """Check the unit against the config, set the clamp, set and verify the offset at 0 V.

        ``verify_output``: read each used channel's output back and require it within
        ``offset_tolerance_v`` of 0 V; only meaningful while the DAQ output (EXT) is at 0 V,
        which is why a reconnect in the middle of a run passes False. Returns ``status()``.
        """
        self._require_open()
        self.check_limits(limits)
        o = self.options
        limit = self.limit_v
        gain = EXT_GAINS[limit]
        if abs(gain - limits.amplifier_gain) > 1e-3 * gain:
            raise AmplifierMismatchError(
                f"{self._name()}'s limit switch is at {limit:g} V, so its EXT gain is {gain:g} V/V, but [io] "
                f"amplifier_gain = {limits.amplifier_gain:g}: every loop voltage would be off by "
                f"{gain / limits.amplifier_gain:.2f}x. Set the switch to {limits.amplifier_gain * 10:g} V (read at "
                f"power-on only: switch the unit off and on) or [io] amplifier_gain = {gain:g} (and identify the "
                "stage again)")
        clamp = self._clamp_for(limits)
        if clamp > limit:
            raise AmplifierMismatchError(
                f"the clamp of {clamp:g} V ([safety] u_max_v or amplifier.options.clamp_v) is above {self._name()}'s "
                f"limit switch at {limit:g} V: lower them, or set the switch higher (read at power-on only)")
        sysmax = self.sys_limits_v[1]
        if sysmax is not None and sysmax < clamp - o.clamp_tolerance_v:
            raise AmplifierMismatchError(
                f"{self._name()}'s system limit sysmax is {sysmax:g} V, below the clamp of {clamp:g} V: the loop "
                f"could not reach its range; raise it on the unit (sysmax={clamp:g}) or lower [safety] u_max_v")
        for ch in o.channels:
            self._set_and_check(f"{ch}min", 0.0)
        self._zero_outputs()
        for ch in o.channels:
            self._set_and_check(f"{ch}max", clamp)
        self.clamp_v = clamp
        if verify_output:
            for ch in o.channels:
                out = self.output_v(ch)
                if abs(out) > o.offset_tolerance_v:
                    raise AmplifierError(
                        f"{self._name()} channel {ch} reads {out:.2f} V with its setpoint at 0 V (tolerance "
                        f"{o.offset_tolerance_v:g} V): something drives its EXT input (the DAQ output is not at 0 V: "
                        "run `stagehil safe-state`), or the unit did not take the setpoint (check its front panel)")
        return self.status()

    def status(self) -> dict:
        """Identity, limit switch, and per used channel the measured output and its limits,
        read now (3 commands a channel, and ``msenable?`` on the 693B)."""
        self._require_open()
        o = self.options
        channels = {}
        warnings = []
        for ch in o.channels:
            out = self.output_v(ch)
            lo = P.parse_floats(self._transact(f"{ch}min?"))[0]
            hi = P.parse_floats(self._transact(f"{ch}max?"))[0]
            channels[ch] = {"output_v": out, "min_v": lo, "max_v": hi}
            if self.clamp_v is not None and abs(hi - self.clamp_v) > o.clamp_tolerance_v:
                warnings.append(f"channel {ch}: max is {hi:g} V, not the clamp of {self.clamp_v:g} V set at start "
                                "(changed from the front panel or by another program?)")
            if lo > o.clamp_tolerance_v:
                warnings.append(f"channel {ch}: min is {lo:g} V, so its output cannot go to 0 V")
        master_scan = None
        if self._model() == "693B":
            master_scan = P.parse_flag(self._transact("msenable?"))
            if master_scan:
                warnings.append("master scan is on: msvoltage adds to every channel (the safe state turns it off)")
        ident = self.identity or {}
        return {
            "port": o.port, "model": ident.get("model"), "firmware": ident.get("firmware"),
            "serial_number": ident.get("serial_number"), "friendly_name": ident.get("friendly_name"),
            "limit_v": self.limit_v, "ext_gain_v_per_v": EXT_GAINS.get(self.limit_v),
            "echo": self.echo, "echo_at_connect": self.echo_at_connect,
            "compat_mode_at_connect": self.compat_mode_at_connect, "clamp_v": self.clamp_v,
            "channels_used": list(o.channels), "channels": channels,
            "sysmin_v": self.sys_limits_v[0], "sysmax_v": self.sys_limits_v[1], "master_scan": master_scan,
            "warnings": warnings,
        }

    def safe_state(self) -> None:
        """Every safe channel's setpoint to 0 V and, on the 693B, master scan off (verified).

        Works in any state: on a closed or half-open driver it brings the link up first
        (steps 1-4 of ``open``) and asks ``id?`` if it has not yet, so that it zeroes the
        channels of the unit that is there, whatever the configured model says (a unit that
        does not answer ``id?`` is taken to be the configured one, or a 693B for "auto").
        Goes on after a refused command and raises the first error at the end, having done
        all it could; stops at a lost link.
        """
        if self._ser is None or self.echo_at_connect is None:
            self._link()
        if self.identity is None:
            try:
                self._read_identity()
            except (AmplifierCommandError, AmplifierProtocolError):
                if self._ser is None:  # the link went with it
                    raise
        self._zero_outputs()

    def close(self) -> None:
        """Close the port (no I/O that could block; never raises). The unit keeps its state:
        call ``safe_state`` first to leave it safe."""
        ser, self._ser = self._ser, None
        self.opened = False
        if ser is not None:
            try:
                ser.close()
            except Exception:  # closing a port whose device vanished: nothing left to release
                pass

    # -- more of the unit ------------------------------------------------------------------

    def set_offset_v(self, offset_v: float, *, channel: str = "x") -> None:
        """Set ``channel``'s serial setpoint (the offset added to G x EXT), piezo volts.

        Refuses a value outside 0 .. the clamp (or the limit switch before a clamp is set)."""
        self._require_open()
        self._check_channel(channel)
        top = self.clamp_v if self.clamp_v is not None else self.limit_v
        if not 0.0 <= offset_v <= top:
            raise ParameterError(f"offset_v = {offset_v!r} V for channel {channel}: must be within 0..{top:g} V "
                                 f"({'the clamp' if self.clamp_v is not None else 'the limit switch'})")
        self._transact(f"{channel}voltage={P.format_volts(offset_v)}")

    def output_v(self, channel: str = "x") -> float:
        """``channel``'s output as the unit measures it: setpoint + G x EXT (capped), read
        with a small offset (0.21-0.24 V with 0 V set on real units)."""
        self._check_channel(channel)
        return P.parse_floats(self._transact(f"{channel}voltage?"))[0]

    @property
    def is_open(self) -> bool:
        """The port is open (``opened``: and ``open()`` completed on it)."""
        return self._ser is not None

    def __enter__(self) -> "Mdt69xAmplifier":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self._ser is not None:
                self.safe_state()
        finally:
            self.close()

    # -- bring-up --------------------------------------------------------------------------

    def _link(self) -> None:
        """Steps 1-4 of ``open``: the port, the blank-line sync, compatibility mode off, echo off."""
        if self._ser is None:
            self._ser = self._open_port()
            self.echo_at_connect = self.compat_mode_at_connect = None
        tail = self._sync_or_raise("a blank line (the first thing sent)")
        self.compat_mode_at_connect = tail == P.COMPAT_PROMPT
        if tail == P.COMPAT_PROMPT:
            try:
                self._exchange("cm=0")
            except AmplifierCommandError:
                pass  # judged by the prompt below
            if self._sync_or_raise("a blank line after cm=0") == P.COMPAT_PROMPT:
                self._drop_port()
                raise AmplifierProtocolError(
                    f"{self.options.port}: the unit stays in compatibility mode (prompt '*') after cm=0; switch it "
                    "off in a terminal (`cm=0`) or from the front panel, then connect again")
        reply = self._transact("echo=0")
        self.echo_at_connect = reply.echoed

    def _read_identity(self) -> None:
        self.identity = P.parse_id(self._transact("id?"))

    def _read_limits(self) -> None:
        self.limit_v = P.parse_vlimit(self._transact("vlimit?"))
        self.limits_v = {}
        for ch in MODEL_CHANNELS.get(self._model() or "", ("x",)):
            lo = P.parse_floats(self._transact(f"{ch}min?"))[0]
            hi = P.parse_floats(self._transact(f"{ch}max?"))[0]
            self.limits_v[ch] = (lo, hi)
        self.sys_limits_v = (self._optional_value("sysmin?"), self._optional_value("sysmax?"))

    def _check_identity(self) -> None:
        """A unit other than the configured model, or without the used channels, is refused."""
        found = (self.identity or {}).get("model") or "?"
        model = self._model()
        if model not in MODEL_CHANNELS:
            raise AmplifierMismatchError(
                f"{self.options.port} is an {found}: this driver speaks the MDT693B/MDT694B protocol (an A model "
                "answers in the old one); use a B model, or another amplifier driver")
        if self.options.model != "auto" and model != self.options.model:
            raise AmplifierMismatchError(
                f"{self.options.port} is an {found}, but amplifier.options.model = {self.options.model!r}: connect the "
                "unit meant, or set model to the one found (or \"auto\")")
        missing = set(self.options.channels) - set(MODEL_CHANNELS[model])
        if missing:
            raise AmplifierMismatchError(
                f"{self.options.port} is an {found} with channel(s) {''.join(MODEL_CHANNELS[model])} only, but "
                f"amplifier.options.channels = {self.options.channels!r}")

    def _zero_outputs(self) -> None:
        """The safe state's commands, all of them even after a refusal; the first error raised last."""
        model = self._model() or "693B"  # unknown: every channel a unit may have (a 694B refuses y, z)
        unit_channels = MODEL_CHANNELS.get(model, ("x",))
        chans = unit_channels if self.options.safe_channels == "all" else \
            tuple(c for c in unit_channels if c in self.options.channels)
        first: AmplifierError | None = None
        steps = [f"{ch}voltage={P.format_volts(0.0)}" for ch in chans]
        if model == "693B":
            steps.append("msenable=0")
        for command in steps:
            try:
                self._transact(command)
            except AmplifierCommandError as exc:
                first = first or exc
            except AmplifierError as exc:  # the link is lost: nothing more can be sent
                raise type(exc)(f"safe state not confirmed: {exc}") from None
        if model == "693B" and first is None:
            if P.parse_flag(self._transact("msenable?")):
                first = AmplifierError(f"{self._name()} still reports master scan on after msenable=0")
        if first is not None:
            raise first

    def _set_and_check(self, name: str, volts: float) -> None:
        """``name=volts`` (``xmax=100.000``), then ``name?`` must read it back within the tolerance."""
        self._transact(f"{name}={P.format_volts(volts)}")
        got = P.parse_floats(self._transact(f"{name}?"))[0]
        if abs(got - volts) > self.options.clamp_tolerance_v:
            raise AmplifierError(
                f"{self._name()} did not take {name}={volts:g} V: it reads back {got:g} V (the unit may refuse values "
                "outside its range; check sysmin/sysmax and the limit switch)")
        ch = name[0]
        lo, hi = self.limits_v.get(ch, (0.0, self.limit_v or 0.0))
        self.limits_v[ch] = (got, hi) if name.endswith("min") else (lo, got)

    def _optional_value(self, command: str) -> float | None:
        """A value the firmware may not have (``sysmin?``): None when it says ``CMD_NOT_DEFINED``."""
        try:
            return P.parse_floats(self._transact(command))[0]
        except AmplifierCommandError:
            return None

    # -- the link --------------------------------------------------------------------------

    def _open_port(self) -> serial.Serial:
        port = self.options.port
        try:
            return serial.Serial(
                port=port, baudrate=BAUD_RATE, bytesize=serial.EIGHTBITS, parity=serial.PARITY_NONE,
                stopbits=serial.STOPBITS_ONE, timeout=READ_SLICE_S, write_timeout=self.options.timeout_s,
                xonxoff=False, rtscts=False, dsrdtr=False, exclusive=True,
            )
        except (serial.SerialException, OSError, ValueError) as exc:
            code = getattr(exc, "errno", None)
            if code in (errno.EACCES, errno.EPERM):
                raise AmplifierUnavailableError(
                    f"{port}: permission denied: add the daemon's user to the port's group (`ls -l {port}`, usually "
                    "dialout), or give it the port with a udev rule") from None
            if code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY):
                raise AmplifierUnavailableError(
                    f"{port} is held by another process (a running stagehil daemon? `fuser -v {port}`); while the "
                    "daemon runs, `stagehil client estop` makes it put the amplifier safe") from None
            if code == errno.ENOENT:
                raise AmplifierError(
                    f"{port}: no such serial device: is the amplifier plugged in and on? (`ls /dev/serial/by-id/`)") from None
            raise AmplifierError(f"cannot open serial port {port}: {exc}") from None

    def _exchange(self, command: str) -> P.Reply:
        """Send one command, return its reply (refusals included). A timeout or a garbled
        reply resynchronises the link or closes it before the typed error is raised."""
        ser = self._port_or_raise()
        timeout_s = self.options.timeout_s
        end = time.monotonic() + timeout_s
        try:
            ser.reset_input_buffer()
            self._write(ser, command)
            reply = P.split_reply(self._read_reply(ser, command, until=end - min(0.25 * timeout_s, RESYNC_MAX_S)), command)
        except (AmplifierTimeout, AmplifierProtocolError) as exc:
            raise self._recovered(exc, until=end) from None
        except AmplifierError:
            raise
        except LINK_ERRORS as exc:  # the device vanished mid-command
            self._drop_port()
            raise self._noted(AmplifierError(
                f"{self.options.port}: the link failed during {command!r} ({exc}); the port was closed: is the "
                "amplifier still plugged in? open() reconnects")) from None
        self.echo = reply.echoed
        return reply

    def _transact(self, command: str) -> P.Reply:
        """``_exchange``, with a ``*`` prompt (the unit slipped into compatibility mode) and a
        refusal raised."""
        reply = self._exchange(command)
        if reply.prompt == P.COMPAT_PROMPT.decode():
            self._drop_port()
            raise self._noted(AmplifierProtocolError(
                f"{self.options.port}: the unit answered {command!r} in compatibility mode (prompt '*'); the port was "
                "closed, and open() switches the mode off"))
        try:
            return P.check_refusal(reply)
        except AmplifierCommandError as exc:
            raise self._noted(exc)

    def _write(self, ser: serial.Serial, command: str) -> None:
        data = P.encode_command(command)
        try:
            n = ser.write(data)
        except serial.SerialTimeoutException:
            n = -1
        if n != len(data):
            self._drop_port()
            raise self._noted(AmplifierTimeout(
                f"{self.options.port}: could not send {command!r} within {self.options.timeout_s:g} s (the port takes no "
                "data: unplugged?); the port was closed"))

    def _read_reply(self, ser: serial.Serial, command: str, *, until: float) -> bytes:
        """Bytes up to and including the prompt, by the monotonic time ``until``."""
        t0 = time.monotonic()
        deadline = until
        buf = bytearray()
        while True:
            chunk = _read_some(ser, deadline)
            if chunk:
                buf += chunk
                if P.reply_complete(buf) and not ser.in_waiting:
                    return bytes(buf)
                if len(buf) > P.MAX_REPLY_BYTES:
                    raise AmplifierProtocolError(
                        f"reply to {command!r}: {len(buf)} bytes and no prompt ({P._show(buf)}): not an MDT69xB "
                        "at 115200 8N1, or line noise")
            if time.monotonic() >= deadline:
                timeout_s = round(time.monotonic() - t0, 3)
                if buf:
                    raise AmplifierProtocolError(
                        f"reply to {command!r} did not end with a prompt within {timeout_s:g} s: {P._show(buf)}: a "
                        "wrong baud rate (the unit uses 115200 8N1), line noise, or another device on this port")
                raise AmplifierTimeout(
                    f"no reply to {command!r} from {self.options.port} within {timeout_s:g} s: is the amplifier on, and "
                    "is this its port? (`ls -l /dev/serial/by-id/`; MDT69xB: USB, 115200 8N1)")

    def _sync(self, ser: serial.Serial, *, until: float | None = None) -> bytes:
        """A blank line, then everything up to the reply to it (``CMD_NOT_DEFINED`` and a prompt);
        returns the prompt byte. Raises ``AmplifierTimeout`` (nothing came) or
        ``AmplifierProtocolError`` (bytes, but never that reply) at the monotonic time ``until``
        (default: ``timeout_s`` from now)."""
        ser.reset_input_buffer()
        self._write(ser, "")
        t0 = time.monotonic()
        deadline = t0 + self.options.timeout_s if until is None else until
        timeout_s = round(max(0.0, deadline - t0), 3)
        buf = bytearray()
        while time.monotonic() < deadline:
            chunk = _read_some(ser, deadline)
            if chunk:
                buf += chunk
                if P.resync_complete(buf) and not ser.in_waiting:
                    return bytes(buf[-1:])
                if len(buf) > P.MAX_REPLY_BYTES:
                    del buf[: -64]
        if buf:
            raise AmplifierProtocolError(
                f"{self.options.port} sent {P._show(buf)} but never the reply to a blank line (CMD_NOT_DEFINED and a "
                f"prompt) within {timeout_s:g} s: a wrong baud rate (115200 8N1), line noise, or not an MDT69xB")
        raise AmplifierTimeout(
            f"no reply from {self.options.port} within {timeout_s:g} s: is the amplifier on, and is this its port? "
            "(`ls -l /dev/serial/by-id/`; MDT69xB: USB, 115200 8N1)")

    def _sync_or_raise(self, what: str) -> bytes:
        ser = self._port_or_raise()
        try:
            return self._sync(ser)
        except AmplifierError as exc:
            self._drop_port()
            raise self._noted(type(exc)(f"{exc} (waiting for the reply to {what}; the port was closed)")) from None
        except LINK_ERRORS as exc:
            self._drop_port()
            raise self._noted(AmplifierError(f"{self.options.port}: the link failed ({exc}); the port was closed")) from None

    def _recovered(self, exc: AmplifierError, *, until: float) -> AmplifierError:
        """After a timeout or a garbled reply: resynchronise by ``until``, or close the port.
        Returns the error to raise, saying which."""
        if self._ser is None:
            return self._noted(exc)
        try:
            self._sync(self._ser, until=until)
        except (AmplifierError, *LINK_ERRORS):
            self._drop_port()
            return self._noted(type(exc)(f"{exc} (nor a reply to a blank line after it: the port was closed; "
                                         "open() reconnects)"))
        return self._noted(type(exc)(f"{exc} (the link was resynchronised)"))

    def _noted(self, exc: AmplifierError) -> AmplifierError:
        self.last_error = f"{type(exc).__name__}: {exc}"
        return exc

    def _drop_port(self) -> None:
        """Close the port after a failure that left the link in an unknown state."""
        self.close()
        self.echo_at_connect = None

    def _port_or_raise(self) -> serial.Serial:
        if self._ser is None:
            raise DriverStateError(
                f"the amplifier on {self.options.port} is not connected"
                + (f" (closed after: {self.last_error})" if self.last_error else "") + "; call open()")
        return self._ser

    def _require_open(self) -> None:
        if not self.opened or self._ser is None:
            self._port_or_raise()
            raise DriverStateError(f"the amplifier on {self.options.port} is not fully connected; call open()")

    # -- small helpers ---------------------------------------------------------------------

    def _model(self) -> str | None:
        """``"693B"``/``"694B"`` as found (or as configured before ``id?``), else None."""
        found = (self.identity or {}).get("model")
        if found:
            return found.removeprefix("MDT")
        return None if self.options.model == "auto" else self.options.model

    def _name(self) -> str:
        return f"the {(self.identity or {}).get('model') or 'amplifier'} on {self.options.port}"

    def _check_channel(self, channel: str) -> None:
        chans = MODEL_CHANNELS.get(self._model() or "", ("x", "y", "z"))
        if channel not in chans:
            raise ParameterError(f"channel {channel!r}: {self._name()} has channel(s) {''.join(chans)}")

    def _clamp_for(self, limits: RunLimits) -> float:
        return float(self.options.clamp_v if self.options.clamp_v is not None else limits.u_max_v)


def _read_some(ser: serial.Serial, deadline: float) -> bytes:
    """What is waiting, or wait for one byte: at most ``READ_SLICE_S``, and never past
    ``deadline`` (the port's timeout is shortened for the last slice, so that an error
    comes within ``timeout_s``, not a slice later)."""
    remaining = deadline - time.monotonic()
    if remaining < READ_SLICE_S:
        ser.timeout = max(0.0, remaining)
        try:
            return ser.read(ser.in_waiting or 1)
        finally:
            ser.timeout = READ_SLICE_S
    return ser.read(ser.in_waiting or 1)
