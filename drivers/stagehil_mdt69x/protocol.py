"""The MDT69xB serial protocol as plain functions: bytes in, values or typed errors out.

No I/O here (the driver owns the port, the simulator its pseudo-terminal), so every rule the
driver relies on is written once and tested by feeding it bytes. The facts, from
reference/mdt69xb.md (Thorlabs' manual and replies captured from real units):

- a command is ASCII ended by CR, LF or both (CR LF or LF CR is one ending, not a command
  and a blank line); commands are not case-sensitive; the driver sends CR alone;
- a reply is its payload lines, each ended by a bare CR, then the prompt ``>`` with no
  newline: ``xmax?`` -> ``150.50\\r>``; ``id?`` has several lines and an empty one;
- an unknown command or a blank line gets ``CMD_NOT_DEFINED>``; the 693A (and compatibility
  mode) uses ``!`` for a bad argument;
- with echo on, the unit first sends back the command text with its terminator;
- in compatibility mode (``cm=1``) the prompt is ``*`` and values come as ``[  50.3]``;
- ``vlimit?`` answers a code (0, 1, 2 for 75, 100, 150 V) or the volts, ``[ 100]``;
- a voltage read back is measured: 0.21-0.24 V with 0 V set.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from stagehil.runtime.amplifier import AmplifierCommandError, AmplifierProtocolError

PROMPT = b">"
COMPAT_PROMPT = b"*"
PROMPTS = PROMPT + COMPAT_PROMPT
TERMINATOR = b"\r"
ERROR_REPLIES = ("CMD_NOT_DEFINED", "!")
LIMIT_SWITCH_CODES = {0: 75.0, 1: 100.0, 2: 150.0}
LIMIT_SWITCH_V = (75.0, 100.0, 150.0)
#: A reply longer than this without a prompt is not a reply (``id?`` and the help text are shorter).
MAX_REPLY_BYTES = 8192

_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)")


@dataclass(frozen=True, slots=True)
class Reply:
    """A reply split into its payload ``lines`` (echo, empty lines and prompt removed).

    ``echoed``: the unit sent the command back first (echo on); ``prompt``: ``">"``, or
    ``"*"`` in compatibility mode.
    """

    command: str
    lines: tuple[str, ...]
    prompt: str
    echoed: bool

    @property
    def text(self) -> str:
        return "\n".join(self.lines)


def encode_command(command: str) -> bytes:
    """The bytes to send for ``command``: ASCII with one CR. A CR only (not a pair), so that
    no terminator can be taken for a second, blank command by a unit that reads "both"
    differently than the simulator does (the facts do not say how it treats a pair)."""
    if any(c in command for c in "\r\n") or not command.isascii():
        raise ValueError(f"a command is one line of ASCII, got {command!r}")
    return command.encode("ascii") + TERMINATOR


def format_volts(volts: float) -> str:
    """A voltage as the driver sends it: fixed point, no sign, no exponent, 3 decimals.

    Why this form: every prefix of it reads as a smaller number ("100.000" -> "100.0", "10",
    "1"), so a command cut short by a failing link can only ask for less than was meant,
    never more."""
    if not math.isfinite(volts) or volts < 0.0:
        raise ValueError(f"a voltage for the amplifier must be finite and >= 0, got {volts!r}")
    return f"{volts:.3f}"


def command_key(line: str) -> str:
    """What identifies a command regardless of its value: ``"XVoltage=12.5"`` -> ``"xvoltage="``,
    ``"xmax?"`` -> ``"xmax?"``, a blank line -> ``""``."""
    s = line.strip().lower()
    return s[: s.index("=") + 1] if "=" in s else s


def reply_complete(buf: bytes | bytearray, prompts: bytes = PROMPTS) -> bool:
    """True when ``buf`` ends with a prompt: the unit has said all it will say."""
    return len(buf) > 0 and buf[-1] in prompts


def resync_complete(buf: bytes | bytearray) -> bool:
    """True when ``buf`` ends with the reply to a blank line (``CMD_NOT_DEFINED>``, or ``!``
    before a prompt): everything the unit owed before it has been received, since it
    answers in order."""
    if not reply_complete(buf):
        return False
    body = bytes(buf[:-1]).rstrip(b"\r\n ")
    return body.endswith(b"CMD_NOT_DEFINED") or body.endswith(b"!")


def split_reply(raw: bytes | bytearray, command: str) -> Reply:
    """Split a complete reply to ``command`` (ending with its prompt) into payload lines.

    Raises :class:`~stagehil.runtime.amplifier.AmplifierProtocolError` for bytes that are not
    printable ASCII (noise: a wrong baud rate, a bad cable, another device) and for a reply
    without a prompt.
    """
    raw = bytes(raw)
    if not reply_complete(raw):
        raise AmplifierProtocolError(
            f"reply to {command!r} has no prompt ('>' or '*'): {_show(raw)}; is this an MDT69xB at 115200 baud 8N1?")
    bad = [b for b in raw if b > 0x7E or (b < 0x20 and b not in (0x09, 0x0A, 0x0D))]
    if bad:
        raise AmplifierProtocolError(
            f"garbled reply to {command!r}: {len(bad)} of its {len(raw)} bytes are not printable ASCII "
            f"({_show(raw)}): a wrong baud rate (the unit uses 115200 8N1), a bad cable, or another device on this port")
    text = raw[:-1].decode("ascii")
    lines = [part.strip() for part in re.split(r"[\r\n]", text)]
    echoed = False
    first = next((i for i, line in enumerate(lines) if line), None)
    if command.strip() and first is not None and lines[first].lower() == command.strip().lower():
        echoed = True
        del lines[first]
    return Reply(command=command, lines=tuple(line for line in lines if line), prompt=chr(raw[-1]), echoed=echoed)


def check_refusal(reply: Reply) -> Reply:
    """``reply``, or :class:`~stagehil.runtime.amplifier.AmplifierCommandError` when the unit refused
    the command (``CMD_NOT_DEFINED`` or ``!``)."""
    for line in reply.lines:
        if line.endswith("CMD_NOT_DEFINED") or line == "!":
            raise AmplifierCommandError(
                f"the amplifier refused {reply.command!r} ({line}): this unit or firmware does not know the command, "
                "or does not accept its value", command=reply.command, reply=line)
    return reply


def parse_floats(reply: Reply, *, count: int | None = 1) -> list[float]:
    """The numbers of a value reply: ``150.50``, ``[  50.3]`` or ``[  0.24,  0.21,  0.22]``.
    Raises ``AmplifierProtocolError`` when there are not exactly ``count`` (None: any)."""
    text = " ".join(reply.lines)
    stripped = text.replace("[", " ").replace("]", " ").replace(",", " ").split()
    try:
        values = [float(tok) for tok in stripped]
    except ValueError:
        values = None
    if values is None or not values or (count is not None and len(values) != count) or \
            not all(math.isfinite(v) for v in values):
        want = "a number" if count == 1 else f"{count} numbers" if count else "numbers"
        raise AmplifierProtocolError(f"reply to {reply.command!r} is not {want}: {text!r}")
    return values


def parse_flag(reply: Reply) -> bool:
    """A 0/1 reply (``msenable?``), also as ``[1]`` or ``On``/``Off``."""
    text = " ".join(reply.lines).strip("[] ").lower()
    if text in ("0", "off"):
        return False
    if text in ("1", "on"):
        return True
    m = _NUMBER.search(text)
    if m is not None and m.group() in ("0", "1"):
        return m.group() == "1"
    raise AmplifierProtocolError(f"reply to {reply.command!r} is not 0 or 1: {text!r}")


def parse_vlimit(reply: Reply) -> float:
    """The limit switch in volts, from ``vlimit?``: a code (``0``, ``1``, ``2``, as the manual
    says) or the volts in brackets (``[ 100]``, as real units answer)."""
    (value,) = parse_floats(reply)
    if value in LIMIT_SWITCH_CODES:
        return LIMIT_SWITCH_CODES[int(value)]
    if value in LIMIT_SWITCH_V:
        return value
    raise AmplifierProtocolError(f"reply to {reply.command!r} is neither a limit switch code 0-2 nor 75/100/150 V: {reply.text!r}")


def parse_id(reply: Reply) -> dict:
    """``id?`` -> ``{"model", "firmware", "voltage_range", "serial_number", "friendly_name"}``.

    ``model`` is e.g. ``"MDT693B"``. Raises ``AmplifierProtocolError`` when the first line does
    not name an MDT69x (another instrument on this port)."""
    info: dict[str, str | None] = {"model": None, "firmware": None, "voltage_range": None, "serial_number": None,
                                   "friendly_name": None}
    for line in reply.lines:
        m = re.search(r"\bMDT\s*(69[34][A-Z]?)\b", line, re.IGNORECASE)
        if m and info["model"] is None:
            info["model"] = "MDT" + m.group(1).upper()
            continue
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key, value = key.strip().lower(), value.strip() or None
        if key.startswith("firmware"):
            info["firmware"] = value
        elif key.startswith("voltage range"):
            info["voltage_range"] = value
        elif key.startswith("serial"):
            info["serial_number"] = value
        elif key.startswith("friendly"):
            info["friendly_name"] = value
    if info["model"] is None:
        raise AmplifierProtocolError(
            f"'id?' did not name an MDT693/MDT694 (another instrument on this port?): {reply.text[:200]!r}")
    return info


def _show(raw: bytes, limit: int = 48) -> str:
    """``raw`` for a message: its first bytes, and how many there were."""
    head = bytes(raw[:limit])
    return f"{head!r}{'...' if len(raw) > limit else ''} ({len(raw)} bytes)"
