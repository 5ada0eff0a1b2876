"""The PCI-1710's registers, its ranges, and the code <-> volt convention. Pure data and
arithmetic: no I/O.

Offsets are from the card's I/O BAR (BAR2, 32 bytes), as in the kernel's comedi driver
``adv_pci1710.c`` and the Advantech manual (facts collected in the project's PCI-1710 fact
sheet). ``R_`` names what a read returns, ``W_`` what a write does; several offsets do both.

Code <-> volt convention (one for the A/D and the D/A, the same as the simulated stage's):
a 12-bit converter over ``lo .. hi`` volts has an LSB of ``(hi - lo) / 4096`` and code ``c``
stands for ``lo + c * LSB``, so code 0 is ``lo`` exactly and the top code 4095 is ``hi`` minus
one LSB (Advantech's tables). comedilib's ``lo + c / 4095 * (hi - lo)`` differs from it by at
most one LSB at the top; this one is chosen because the card's own documentation uses it and
because a bipolar range then puts 0 V exactly on code 2048.
"""

from __future__ import annotations

from dataclasses import dataclass

# ---------------------------------------------------------------------------------------------
# Register map (BAR2 offsets) and access widths

R_AD_DATA = 0x00  # 16-bit: bits 15..12 the channel the sample came from, 11..0 the sample
W_SOFTTRG = 0x00  # 16-bit: any value starts one A/D conversion (software trigger enabled)
W_RANGE = 0x02  # 16-bit: A/D range of the channel(s) the MUX selects now
W_MUX = 0x04  # 16-bit: bits 7..0 start channel, 15..8 stop channel; resets the scan
R_STATUS = 0x06  # 16-bit
W_CONTROL = 0x06  # 16-bit
W_CLRINT = 0x08  # 8-bit, any value
W_CLRFIFO = 0x09  # 8-bit, any value
W_DA0 = 0x0A  # 16-bit, 12 bits used
W_DA1 = 0x0C
W_DAREF = 0x0E  # D/A reference control (byte at reset, 16-bit from the D/A write)
R_DI = 0x10  # 16-bit digital inputs
W_DO = 0x10  # 16-bit digital outputs (write-only: the driver keeps a shadow)
COUNTER = (0x18, 0x1A, 0x1C)  # 8254 counters 0, 1, 2 (16-bit accesses)
W_COUNTER_CONTROL = 0x1E  # 8254 control word
BAR_SIZE = 32


def da_register(channel: int) -> int:
    """The D/A data register of output ``channel`` (0 or 1)."""
    return W_DA0 + 2 * channel


# Range register bits
RANGE_DIFFERENTIAL = 1 << 5
RANGE_UNIPOLAR = 1 << 4
RANGE_GAIN_MASK = 0x7

# Status register bits
STATUS_FIFO_EMPTY = 1 << 8
STATUS_FIFO_HALF = 1 << 9
STATUS_FIFO_FULL = 1 << 10  # overrun: samples were lost (fatal)
STATUS_IRQ = 1 << 11

# Control register bits
CONTROL_SOFTWARE_TRIGGER = 1 << 0
CONTROL_PACER = 1 << 1
CONTROL_EXTERNAL_TRIGGER = 1 << 2
CONTROL_GATE = 1 << 3
CONTROL_IRQ_ENABLE = 1 << 4
CONTROL_IRQ_ON_HALF_FULL = 1 << 5
CONTROL_COUNTER0_EXTERNAL = 1 << 6

# D/A reference control: two bits per channel
DAREF_INTERNAL_5V = 0
DAREF_INTERNAL_10V = 1
DAREF_EXTERNAL = 2
DAREF_NAMES = {"internal-5v": DAREF_INTERNAL_5V, "internal-10v": DAREF_INTERNAL_10V, "external": DAREF_EXTERNAL}


def daref_bits(channel: int, reference: int) -> int:
    """The channel's two bits of the D/A reference register."""
    return (reference & 0x3) << (2 * channel)


def daref_mask(channel: int) -> int:
    return daref_bits(channel, 0x3)


def mux_word(start: int, stop: int) -> int:
    """The MUX register: scan ``start .. stop`` (start = stop: one channel)."""
    return ((stop & 0xFF) << 8) | (start & 0xFF)


# 8254 control word: counter select (bits 7..6), read/write LSB then MSB (bits 5..4 = 11),
# mode (bits 3..1), binary (bit 0 = 0). Mode 0 for counter c is (c << 6) | 0x30.
def counter_mode0_word(counter: int) -> int:
    return (counter << 6) | 0x30


# ---------------------------------------------------------------------------------------------
# Boards and ranges

VENDOR_ADVANTECH = 0x13FE
DEVICE_PCI1710 = 0x1710  # PCI-1710 and PCI-1710HG (told apart by the subsystem device)
HG_SUBSYSTEM_DEVICES = frozenset({0x0002, 0xB102, 0xB202, 0xC102, 0xC202, 0xD102})
BITS = 12
TOP_CODE = (1 << BITS) - 1
AI_CHANNELS_SINGLE_ENDED = 16
AO_CHANNELS = 2
DIO_BITS = 16
FIFO_SAMPLES = 4096


@dataclass(frozen=True, slots=True)
class AiRange:
    """One A/D range: the range-register bits (gain code, unipolar bit) and its volts."""

    lo_v: float
    hi_v: float
    bits: int  # what goes into W_RANGE (without the differential bit)

    @property
    def lsb_v(self) -> float:
        return (self.hi_v - self.lo_v) / (TOP_CODE + 1)

    def label(self) -> str:
        return f"{self.lo_v:g}..{self.hi_v:g} V"


def _bipolar(fs: float, code: int) -> AiRange:
    return AiRange(-fs, fs, code)


def _unipolar(fs: float, code: int) -> AiRange:
    return AiRange(0.0, fs, RANGE_UNIPOLAR | code)


AI_RANGES: dict[str, tuple[AiRange, ...]] = {
    "pci1710": (
        _bipolar(5, 0), _bipolar(2.5, 1), _bipolar(1.25, 2), _bipolar(0.625, 3), _bipolar(10, 4),
        _unipolar(10, 0), _unipolar(5, 1), _unipolar(2.5, 2), _unipolar(1.25, 3),
    ),
    "pci1710hg": (
        _bipolar(5, 0), _bipolar(0.5, 1), _bipolar(0.05, 2), _bipolar(0.005, 3), _bipolar(10, 4),
        _bipolar(1, 5), _bipolar(0.1, 6), _bipolar(0.01, 7),
        _unipolar(10, 0), _unipolar(1, 1), _unipolar(0.1, 2), _unipolar(0.01, 3),
    ),
}


def find_ai_range(board: str, lo_v: float, hi_v: float) -> AiRange:
    """The board's A/D range ``lo_v .. hi_v`` exactly, or ``LookupError`` listing the ranges it has."""
    for r in AI_RANGES[board]:
        if r.lo_v == lo_v and r.hi_v == hi_v:
            return r
    have = ", ".join(r.label() for r in AI_RANGES[board])
    raise LookupError(f"the {board} has no A/D range {lo_v:g}..{hi_v:g} V; it has {have}")


def ai_range_of_bits(board: str, bits: int) -> AiRange | None:
    """The range selected by range-register ``bits`` (differential bit ignored), if any."""
    bits &= RANGE_UNIPOLAR | RANGE_GAIN_MASK
    for r in AI_RANGES[board]:
        if r.bits == bits:
            return r
    return None


def ao_full_scale_v(reference: int, external_ref_v: float) -> float:
    """The D/A full scale (volts that code 4096 would give) for a reference setting."""
    if reference == DAREF_INTERNAL_5V:
        return 5.0
    if reference == DAREF_INTERNAL_10V:
        return 10.0
    return external_ref_v


# ---------------------------------------------------------------------------------------------
# Codes and volts (the module docstring's convention)


def ai_code_to_v(code: int, lo_v: float, hi_v: float) -> float:
    """The volts an A/D code stands for: ``lo + code * (hi - lo) / 4096``."""
    return lo_v + code * (hi_v - lo_v) / (TOP_CODE + 1)


def v_to_ai_code(v: float, lo_v: float, hi_v: float) -> int:
    """The code an ideal converter gives for ``v`` volts: the nearest, clipped to 0..4095."""
    code = int((v - lo_v) * (TOP_CODE + 1) / (hi_v - lo_v) + 0.5) if v > lo_v else 0
    return TOP_CODE if code > TOP_CODE else code


def ao_v_to_code(v: float, full_scale_v: float) -> int:
    """The D/A code nearest to ``v`` volts on a ``0 .. full_scale_v`` output, clipped to 0..4095
    (so the top is ``full_scale_v`` minus one LSB)."""
    if not v > 0.0:  # also NaN: the driver refuses non-finite values before this
        return 0
    code = int(v * (TOP_CODE + 1) / full_scale_v + 0.5)
    return TOP_CODE if code > TOP_CODE else code


def ao_code_to_v(code: int, full_scale_v: float) -> float:
    return code * full_scale_v / (TOP_CODE + 1)
