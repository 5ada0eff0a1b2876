"""A simulated MDT693B / MDT694B that speaks the serial protocol on a pseudo-terminal.

``SimulatedMdt69x`` opens a pseudo-terminal (``os.openpty``) and serves the protocol on its
master side from a thread; ``.port`` is the slave's ``/dev/pts/N`` path, which pyserial (or
minicom, picocom, ``python -m serial.tools.miniterm``) opens exactly as it would open the
real unit's ``/dev/ttyACM0``. So the driver's tests go through pyserial, termios and a real
file descriptor, and a timeout in them is a real timeout.

Its input is split into commands by :class:`CommandSplitter` (CR, LF, CR LF or LF CR end
one command; see there for a pair split across reads and for blank lines). The unit itself
is :class:`DeviceModel`, without I/O: a command line in, the bytes of the
reply out (echo, payload lines each ended by CR, the prompt). What it models, from
reference/mdt69xb.md and the captured replies of real units:

- echo on or off at power-up (``echo=``), the ``>`` prompt (configurable, to try a driver
  against a wrong one), compatibility mode (``cm=1``: prompt ``*``, values as ``[  50.3]``);
- ``id?`` as a 693B/694B with firmware 1.10 answers it; ``vlimit?`` as ``[ 100]``;
- per channel a setpoint, ``min``/``max`` limits (``max`` defaults to the limit switch +
  0.5 V, as read on real units), ``sysmin``/``sysmax``; master scan on the 693B;
- the output, as the unit would produce it, ``setpoint + G x EXT (+ msvoltage when master
  scan is on)``, capped by the limits and the switch (G = switch / 10 V; the EXT input is
  set by the test, ``set_ext_v``); read back with the measured offset of the captured
  units (0.24, 0.21, 0.22 V on a 693B's x, y, z with 0 V set; 0 on the 694Bs) plus a
  little noise. That the limits cap the sum with EXT, not the setpoint alone, is this
  simulator's assumption: the facts do not say;
- the previous setpoint restored at power-up (``offset_v``, ``power_cycle``).

Faults (``set_fault``), each for every command or only for some (``commands``, by
``protocol.command_key``: ``"xmax="``, ``"msenable?"``), for ever or the next ``count``:
``silent`` (the command is neither executed nor answered: a hung unit, a broken cable),
``garbled`` (executed, its reply replaced by noise bytes, the prompt kept), ``noise``
(executed, noise and no prompt: a wrong baud rate), ``cmd_not_defined`` (refused:
another firmware), ``slow`` (executed, answered after ``delay_s``).

A lost link: :meth:`SimulatedMdt69x.stop` closes the pseudo-terminal, which is what a
client sees when the USB cable is pulled (its reads fail, the device node goes away), and
``start()`` again plugs it back in, on a new ``/dev/pts/N``, the unit's state kept (it
stayed powered). ``link`` is a symlink kept pointing at the current pty, as udev keeps
``/dev/serial/by-id/usb-Thorlabs_...`` pointing at the unit's ``ttyACM``: removed at
``stop``, made again at ``start``, so a client configured with it finds the unit again.

``main(argv)`` is ``stagehil sim-amplifier``: it prints the pty path on stdout and serves
until SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import os
import random
import select
import signal
import sys
import threading
import tty
from dataclasses import dataclass, field

from stagehil_mdt69x.protocol import COMPAT_PROMPT, PROMPT, command_key
from stagehil_mdt69x.options import MODEL_CHANNELS

FAULT_KINDS = ("silent", "garbled", "noise", "cmd_not_defined", "slow")
#: Measured readback with 0 V set, per channel (the captured units).
READBACK_OFFSET_V = {"693B": (0.24, 0.21, 0.22), "694B": (0.0,)}
MAX_LINE = 256  # a longer command line is not a command (the unit answers CMD_NOT_DEFINED)


@dataclass
class Fault:
    kind: str
    commands: frozenset[str] | None = None  # command keys; None: every command, the blank line too
    count: int | None = None  # how many more matching commands it affects; None: until cleared
    delay_s: float = 2.0  # for "slow"

    def matches(self, line: str) -> bool:
        return self.commands is None or command_key(line) in self.commands


class CommandSplitter:
    """The unit's input side: bytes as they arrive in, command lines out, without I/O.

    The fact sheet says a command ends in CR, LF or both [MB], and that a blank line is
    answered ``CMD_NOT_DEFINED>``. What "both" means, as decided here:

    - CR, LF, CR LF and LF CR each end exactly one command. The second byte of a pair is
      its *companion*: the byte right after a terminator that is the other terminator byte
      is absorbed, silently (no command, no echo, no reply). So a client that probes with
      "\\n\\r" (echo off) gets one ``CMD_NOT_DEFINED>``, not two: "both" is one ending.
    - The same byte twice is two terminators: "\\r\\r" is a command and a blank line, and
      "xmax?\\r\\n\\r\\n" is ``xmax?`` and a blank line (a pair absorbs one companion, not a
      run of them). A blank line has to stay a command: it is how a driver resynchronises
      (this project's driver sends a bare CR).
    - The command is answered at its first terminator byte: the unit cannot know whether a
      companion follows, and a client that ends with CR alone must not wait for one.
    - Pairs are a matter of byte order only, not of timing: a companion split from its
      terminator across two reads (or two writes of the client) is still a companion. The
      facts document no timing, and USB delivers a client's single write in packets of its
      own choosing; the price is that a client which ends one command with LF and then
      sends a lone CR as a blank line gets no reply to that CR, a mix no client is known
      to use.

    :meth:`feed` returns ``(line, terminator)`` per command ended, the line as received
    (at most ``MAX_LINE + 1`` bytes kept: a longer one is refused whole), the terminator
    the byte that ended it (the echo repeats it).
    """

    _TERMINATORS = (0x0D, 0x0A)

    def __init__(self):
        self._line = bytearray()
        self._companion: int | None = None  # the byte that would complete the pair just ended

    def feed(self, data: bytes) -> list[tuple[bytes, bytes]]:
        out = []
        for byte in data:
            if byte == self._companion:
                self._companion = None
                continue
            if byte in self._TERMINATORS:
                self._companion = 0x0A if byte == 0x0D else 0x0D
                out.append((bytes(self._line), bytes((byte,))))
                self._line.clear()
                continue
            self._companion = None
            if len(self._line) <= MAX_LINE:
                self._line.append(byte)
        return out


@dataclass
class DeviceModel:
    """The unit's state and its replies, without I/O (see the module doc).

    ``respond(line, terminator)`` returns every byte the unit sends for one command line.
    """

    model: str = "693B"
    limit_v: float = 100.0  # the limit switch: 100 V fits config/sim.toml's amplifier_gain = 10
    echo: bool = True
    compat_mode: bool = False
    prompt: bytes = PROMPT
    firmware: str = "1.10"
    serial_number: str = "SIM-0001"
    friendly_name: str | None = None
    offset_v: float = 0.0  # the setpoint restored at power-up, every channel
    master_scan: bool = False
    has_sys_limits: bool = True
    readback_offset_v: tuple[float, ...] | None = None  # default READBACK_OFFSET_V[model]
    readback_noise_v: float = 0.005
    seed: int = 0
    ext_v: dict[str, float] = field(default_factory=dict)  # the EXT input of each channel, V

    def __post_init__(self):
        if self.model not in MODEL_CHANNELS:
            raise ValueError(f"model must be one of {sorted(MODEL_CHANNELS)}, got {self.model!r}")
        if self.limit_v not in (75.0, 100.0, 150.0):
            raise ValueError(f"limit_v must be 75, 100 or 150 (the unit's switch), got {self.limit_v!r}")
        self.channels = MODEL_CHANNELS[self.model]
        self.master_scan = self.master_scan and self.model == "693B"  # the 694B has none
        if self.readback_offset_v is None:
            self.readback_offset_v = READBACK_OFFSET_V[self.model]
        self.friendly_name = self.friendly_name if self.friendly_name is not None else f"MDT{self.model}"
        self._rng = random.Random(self.seed)
        self._power_up_echo, self._power_up_compat = self.echo, self.compat_mode
        self._factory_settings()
        self.setpoint_v = {ch: self._clip_setpoint(ch, self.offset_v) for ch in self.channels}
        self.ext_v = {ch: float(self.ext_v.get(ch, 0.0)) for ch in self.channels}

    # -- state -----------------------------------------------------------------------------

    def _factory_settings(self) -> None:
        self.min_v = {ch: 0.0 for ch in self.channels}
        self.max_v = {ch: self.limit_v + 0.5 for ch in self.channels}
        self.sysmin_v, self.sysmax_v = 0.0, self.limit_v + 0.5
        self.ms_voltage_v = 0.0
        self.intensity, self.dacstep, self.rotarymode, self.pushdisable = 10, 1, 0, 0

    def restore_defaults(self) -> None:
        """``restore``: factory limits, setpoints at 0 V, master scan off."""
        self._factory_settings()
        self.setpoint_v = {ch: 0.0 for ch in self.channels}
        self.master_scan = False

    def power_cycle(self) -> None:
        """Off and on: echo and compatibility mode as at power-up, the outputs restored."""
        self.echo, self.compat_mode = self._power_up_echo, self._power_up_compat

    @property
    def gain(self) -> float:
        """G, volts out per EXT volt: the switch / 10 V [MB 5.5-5.8]."""
        return self.limit_v / 10.0

    def output_v(self, ch: str) -> float:
        """What the channel outputs (not what it reads back)."""
        v = self.setpoint_v[ch] + self.gain * max(0.0, self.ext_v[ch]) + (self.ms_voltage_v if self.master_scan else 0.0)
        lo = max(self.min_v[ch], self.sysmin_v if self.has_sys_limits else 0.0, 0.0)
        hi = min(self.max_v[ch], self.sysmax_v if self.has_sys_limits else self.limit_v, self.limit_v)
        return min(max(v, lo), hi)

    def readback_v(self, ch: str) -> float:
        """What ``xvoltage?`` answers: the output, measured."""
        i = self.channels.index(ch)
        noise = self._rng.uniform(-self.readback_noise_v, self.readback_noise_v) if self.readback_noise_v else 0.0
        return max(0.0, self.output_v(ch) + self.readback_offset_v[i] + noise)

    def _clip_setpoint(self, ch: str, v: float) -> float:
        return min(max(v, self.min_v[ch], 0.0), self.max_v[ch], self.limit_v)

    # -- the protocol ----------------------------------------------------------------------

    def respond(self, line: str, terminator: bytes = b"\r") -> bytes:
        """Every byte the unit sends for ``line`` (its terminator ``terminator``)."""
        echo = (line.encode("ascii", "replace") + terminator) if self.echo else b""
        lines = self._execute(line.strip())
        return echo + self._frame(lines)

    def refuse(self, line: str, terminator: bytes = b"\r") -> bytes:
        """The bytes of a refusal of ``line`` (what a unit without the command sends)."""
        echo = (line.encode("ascii", "replace") + terminator) if self.echo else b""
        return echo + self._frame(None)

    def _frame(self, lines: list[str] | None) -> bytes:
        prompt = COMPAT_PROMPT if self.compat_mode else self.prompt
        if lines is None:
            return (b"!\r" if self.compat_mode else b"CMD_NOT_DEFINED") + prompt
        return b"".join(s.encode("ascii", "replace") + b"\r" for s in lines) + prompt

    def _value(self, v: float, fmt: str = "{:.2f}") -> str:
        return f"[{v:6.1f}]" if self.compat_mode else fmt.format(v)

    def _volts(self, v: float) -> str:
        return f"[{v:6.1f}]" if self.compat_mode else f"[{v:6.2f}]"

    def _execute(self, cmd: str) -> list[str] | None:  # noqa: C901 - one branch a command, as the unit's own table
        """The payload lines of the reply to ``cmd``, or None for ``CMD_NOT_DEFINED``."""
        c = cmd.lower()
        name, eq, arg = c.partition("=")
        try:
            num = float(arg) if eq and name not in ("friendly", "xyzvoltage") else None
        except ValueError:
            return None
        if c == "?":
            return ["?\t\tGets list of all available commands.", "ID?\t\tGets the product header and firmware version.",
                    "ECHO=\t\tSets echo status, (0=Off, 1=On).", "VLIMIT?\t\tGets output voltage limit switch setting.",
                    "XVOLTAGE?/XVOLTAGE=, XMIN?/XMIN=, XMAX?/XMAX=, SYSMIN?, SYSMAX?, CM?/CM=, RESTORE"
                    + (", Y.../Z..., XYZVOLTAGE?/=, ALLVOLTAGE=, MSENABLE?/=, MSVOLTAGE?/=" if self.model == "693B" else "")]
        if c == "id?":
            return [f"Model MDT{self.model} Piezo Control Module", f"Firmware Version: {self.firmware}",
                    "Voltage Range: 0V to 150V", f"Serial#:{self.serial_number}", f"Friendly Name:{self.friendly_name}",
                    "Thorlabs, Inc. Newton, NJ 07860", "www.thorlabs.com", ""]
        if c == "restore":
            self.restore_defaults()
            return []
        if c == "serial?":
            return [self.serial_number]
        if c == "friendly?":
            return [self.friendly_name]
        if name == "friendly" and eq:
            self.friendly_name = cmd.partition("=")[2][:64]
            return []
        if c == "vlimit?":
            return [f"[{self.limit_v:4.0f}]"]
        if c == "echo?":
            return [f"[Echo {'On' if self.echo else 'Off'}]"]
        if c == "cm?":
            return [f"[MDT{self.model[:3]}A Compatibility Mode {'On' if self.compat_mode else 'Off'}]"]
        if name in ("echo", "cm", "msenable", "pushdisable") and eq:
            if num not in (0.0, 1.0):
                return None
            if name == "echo":
                self.echo = bool(num)
            elif name == "cm":
                self.compat_mode = bool(num)
            elif name == "msenable":
                if self.model != "693B":
                    return None
                self.master_scan = bool(num)
            else:
                self.pushdisable = int(num)
            return []
        if c in ("intensity?", "dacstep?", "rotarymode?", "pushdisable?"):
            return [str(getattr(self, c[:-1]))]
        if name in ("intensity", "dacstep", "rotarymode") and eq:
            setattr(self, name, int(num))
            return []
        if self.has_sys_limits and c in ("sysmin?", "sysmax?"):
            return [self._value(self.sysmin_v if c == "sysmin?" else self.sysmax_v)]
        if self.has_sys_limits and name in ("sysmin", "sysmax") and eq:
            v = min(max(num, 0.0), self.limit_v + 0.5)
            if name == "sysmin":
                self.sysmin_v = v
            else:
                self.sysmax_v = v
            return []
        if self.model == "693B":
            if c == "msenable?":
                return [str(int(self.master_scan))]
            if c == "msvoltage?":
                return [self._volts(self.ms_voltage_v)]
            if name == "msvoltage" and eq:
                self.ms_voltage_v = min(max(num, 0.0), self.limit_v)
                return []
            if c == "xyzvoltage?":
                values = [self.readback_v(ch) for ch in self.channels]
                if self.compat_mode:
                    return ["[" + ",".join(f"{v:6.1f}" for v in values) + "]"]
                return ["[" + ", ".join(f"{v:6.2f}" for v in values) + "]"]
            if name == "xyzvoltage" and eq:
                try:
                    values = [float(x) for x in arg.split(",")]
                except ValueError:
                    return None
                if len(values) != 3:
                    return None
                for ch, v in zip(self.channels, values):
                    self.setpoint_v[ch] = self._clip_setpoint(ch, v)
                return []
            if name == "allvoltage" and eq:
                for ch in self.channels:
                    self.setpoint_v[ch] = self._clip_setpoint(ch, num)
                return []
        if len(name) > 1 and name[0] in self.channels:
            ch, what = name[0], name[1:]
            query = not eq and what.endswith("?")
            what = what.rstrip("?")
            if what == "voltage":
                if query:
                    return [self._volts(self.readback_v(ch))]
                if eq:
                    self.setpoint_v[ch] = self._clip_setpoint(ch, num)
                    return []
            if what in ("min", "max"):
                table = self.min_v if what == "min" else self.max_v
                if query:
                    return [self._value(table[ch])]
                if eq:
                    table[ch] = min(max(num, 0.0), self.limit_v + 0.5)
                    self.setpoint_v[ch] = self._clip_setpoint(ch, self.setpoint_v[ch])
                    return []
        return None


class SimulatedMdt69x:
    """A :class:`DeviceModel` served on a pseudo-terminal by a thread (see the module doc).

    Parameters
    ----------
    reply_delay_s : float
        Delay before every reply, s (a slow unit); the ``slow`` fault adds its own.
    log : callable, optional
        ``log(text)`` for each command received (``main`` prints them to stderr).
    link : str, optional
        A path kept as a symlink to the pty while it serves (see the module doc): the
        stable name a client configures, as ``/dev/serial/by-id/...`` for a real unit.
    **device
        :class:`DeviceModel`'s fields: ``model`` ("693B" | "694B"), ``limit_v`` (75, 100,
        150), ``echo``, ``compat_mode``, ``prompt`` (bytes), ``offset_v``, ``master_scan``,
        ``has_sys_limits``, ``readback_offset_v``, ``readback_noise_v``, ``seed``, ...

    Use as a context manager, or ``start()`` / ``stop()``. The state is read and changed
    under a lock (``snapshot``, ``set_setpoint_v``, ``set_ext_v``, ...), from any thread.
    """

    def __init__(self, *, reply_delay_s: float = 0.0, log=None, link: str | os.PathLike | None = None, **device):
        self.device = DeviceModel(**device)
        self.reply_delay_s = float(reply_delay_s)
        self._log = log
        self.link = None if link is None else os.fspath(link)
        self._lock = threading.Lock()
        self._fault: Fault | None = None
        self._received: list[str] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._master = self._slave = None
        self._wake_r = self._wake_w = None
        self.port: str | None = None

    # -- life ------------------------------------------------------------------------------

    def start(self) -> "SimulatedMdt69x":
        """Open the pseudo-terminal and serve it; ``.port`` is then its path."""
        if self._thread is not None:
            return self
        master, slave = os.openpty()
        tty.setraw(slave)  # a client that sets no termios still gets the bytes as sent (no line discipline echo)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave  # the slave stays open here: the pty never hangs up between clients
        self._wake_r, self._wake_w = os.pipe()
        self.port = os.ttyname(slave)
        if self.link is not None:  # made beside and renamed over: a client never sees a half-made link
            tmp = f"{self.link}.{os.getpid()}.tmp"
            os.symlink(self.port, tmp)
            os.replace(tmp, self.link)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name=f"sim-mdt69x {self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the pseudo-terminal: a client sees the port go away, as when
        the cable is pulled (``start()`` plugs it back in; the unit keeps its state)."""
        if self._thread is None:
            return
        if self.link is not None:
            try:
                os.unlink(self.link)
            except FileNotFoundError:
                pass
        self._stop.set()
        os.write(self._wake_w, b"x")
        self._thread.join(5.0)
        self._thread = None
        for fd in (self._master, self._slave, self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = self._wake_r = self._wake_w = None

    def __enter__(self) -> "SimulatedMdt69x":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- the knobs -------------------------------------------------------------------------

    def set_fault(self, kind: str | None, *, commands=None, count: int | None = None, delay_s: float = 2.0) -> None:
        """From now on, misbehave as ``kind`` (see the module doc); None clears it."""
        if kind is None:
            with self._lock:
                self._fault = None
            return
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault must be one of {FAULT_KINDS} or None, got {kind!r}")
        keys = None if commands is None else frozenset(command_key(c) for c in ([commands] if isinstance(commands, str) else commands))
        with self._lock:
            self._fault = Fault(kind, keys, count, float(delay_s))

    def set_setpoint_v(self, channel: str, volts: float) -> None:
        """Someone turns the front knob (or another program sets it)."""
        with self._lock:
            self.device.setpoint_v[channel] = self.device._clip_setpoint(channel, volts)

    def set_ext_v(self, channel: str, volts: float) -> None:
        """The voltage on the channel's EXT input (the DAQ output)."""
        with self._lock:
            self.device.ext_v[channel] = float(volts)

    def set_master_scan(self, enabled: bool, voltage_v: float | None = None) -> None:
        with self._lock:
            self.device.master_scan = bool(enabled) and self.device.model == "693B"
            if voltage_v is not None:
                self.device.ms_voltage_v = float(voltage_v)

    def set_limit_v(self, channel: str, *, min_v: float | None = None, max_v: float | None = None) -> None:
        """Change a channel's limits behind the driver's back (the front panel)."""
        with self._lock:
            if min_v is not None:
                self.device.min_v[channel] = float(min_v)
            if max_v is not None:
                self.device.max_v[channel] = float(max_v)

    def power_cycle(self) -> None:
        with self._lock:
            self.device.power_cycle()

    def snapshot(self) -> dict:
        """The unit's state now: per channel setpoint, output (true, not read back), limits;
        echo, compatibility mode, master scan."""
        with self._lock:
            d = self.device
            return {
                "model": d.model, "limit_v": d.limit_v, "echo": d.echo, "compat_mode": d.compat_mode,
                "master_scan": d.master_scan, "ms_voltage_v": d.ms_voltage_v,
                "channels": {ch: {"setpoint_v": d.setpoint_v[ch], "output_v": d.output_v(ch), "min_v": d.min_v[ch],
                                  "max_v": d.max_v[ch], "ext_v": d.ext_v[ch]} for ch in d.channels},
            }

    @property
    def received(self) -> list[str]:
        """Every command line received so far, in order (blank lines as "")."""
        with self._lock:
            return list(self._received)

    # -- the thread ------------------------------------------------------------------------

    def _serve(self) -> None:
        lines = CommandSplitter()  # a new link: no half line, no half terminator pair
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master, self._wake_r], [], [], 0.5)
            except (OSError, ValueError):
                return
            if self._wake_r in ready or self._master not in ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except BlockingIOError:
                continue
            except OSError:  # EIO: no client at the moment (cannot happen while we hold the slave)
                self._stop.wait(0.05)
                continue
            for raw, terminator in lines.feed(data):
                self._handle(raw, terminator)

    def _handle(self, raw: bytes, terminator: bytes) -> None:
        text = raw.decode("ascii", "replace")
        with self._lock:
            self._received.append(text)
            fault = self._fault
            if fault is not None and fault.matches(text):
                if fault.count is not None:
                    fault.count -= 1
                    if fault.count <= 0:
                        self._fault = None
            else:
                fault = None
            kind = fault.kind if fault else None
            if kind == "silent":
                reply = b""
            elif kind == "cmd_not_defined" or len(raw) > MAX_LINE:
                reply = self.device.refuse(text, terminator)
            else:
                reply = self.device.respond(text, terminator)
                if kind in ("garbled", "noise"):
                    rng = self.device._rng
                    body = reply[:-1] if kind == "garbled" else reply
                    noise = bytes(rng.randrange(0x80, 0x100) for _ in range(max(4, len(body))))
                    reply = noise + (reply[-1:] if kind == "garbled" else b"")
            delay = self.reply_delay_s + (fault.delay_s if kind == "slow" else 0.0)
        if self._log is not None:
            self._log(f"< {text!r}" + (f"  [{kind}]" if kind else ""))
        if not reply or (delay > 0 and self._stop.wait(delay)):
            return
        self._send(reply)

    def _send(self, data: bytes) -> None:
        view = memoryview(data)
        while view and not self._stop.is_set():
            try:
                _, writable, _ = select.select([], [self._master], [], 0.1)
                if writable:
                    view = view[os.write(self._master, view):]
            except BlockingIOError:
                continue
            except OSError:
                return


def main(argv: list[str] | None = None) -> int:
    """``stagehil sim-amplifier``: serve a simulated unit; print its pty path; end on SIGINT/SIGTERM."""
    p = argparse.ArgumentParser(prog="stagehil sim-amplifier", description=__doc__.splitlines()[0])
    p.add_argument("--echo", choices=["on", "off"], default="on", help="echo at power-up (default on)")
    p.add_argument("--model", choices=sorted(MODEL_CHANNELS), default="693B")
    p.add_argument("--limit-v", type=float, choices=[75.0, 100.0, 150.0], default=100.0,
                   help="the limit switch, V (default 100: EXT gain 10, as config/sim.toml's amplifier_gain)")
    p.add_argument("--compat-mode", action="store_true", help="power up in compatibility mode (prompt '*')")
    p.add_argument("--offset-v", type=float, default=0.0, help="the setpoint restored at power-up, V")
    p.add_argument("--prompt", default=">", help="the prompt (default '>'), to try a client against another")
    p.add_argument("--fault", choices=FAULT_KINDS, help="misbehave from the start (see the driver's docs)")
    p.add_argument("--quiet", action="store_true", help="do not print the commands received on stderr")
    args = p.parse_args(argv)
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    log = None if args.quiet else (lambda text: print(f"sim-amplifier {text}", file=sys.stderr, flush=True))
    sim = SimulatedMdt69x(model=args.model, limit_v=args.limit_v, echo=args.echo == "on", compat_mode=args.compat_mode,
                          offset_v=args.offset_v, prompt=args.prompt.encode(), log=log)
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        sim.start()
        if args.fault:
            sim.set_fault(args.fault)
        print(sim.port, flush=True)
        print(f"sim-amplifier: an MDT{args.model} (limit switch {args.limit_v:g} V, echo {args.echo}) on {sim.port}; "
              f"try `python -m serial.tools.miniterm {sim.port} 115200 --eol CR`, or [amplifier.options] port = "
              f"\"{sim.port}\"; Ctrl-C ends it", file=sys.stderr, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        sim.stop()
        for s, handler in old.items():
            signal.signal(s, handler)
    return 0

