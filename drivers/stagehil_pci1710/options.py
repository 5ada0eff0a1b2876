"""Options of the PCI-1710 driver: the ``[driver.options]`` table when ``[driver] name = "pci1710"``.

``config/pci1710.toml`` (the real card) and ``config/pci1710-emulated.toml`` differ in
``backend`` alone: everything else means the same on the card and on the emulator.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from stagehil_sim import SimOptions


class ChannelCalibration(BaseModel):
    """A channel's correction, from a calibration against a reference meter:
    input: ``v = gain * v_card + offset_v``; output: the card is sent ``(v - offset_v) / gain``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gain: float = Field(1.0, gt=0.5, lt=2.0, description="volts per volt (1): a card within spec needs 0.99..1.01")
    offset_v: float = Field(0.0, ge=-0.5, le=0.5, description="volts added after the gain")


class EmulatorFaultOptions(BaseModel):
    """Faults of the emulated card from its first access (tests also change them while it runs)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    no_conversion: bool = Field(False, description="triggers start no conversion: every A/D read times out")
    wrong_channel_every: int = Field(0, ge=0, description="every Nth sample carries another channel's number (0: never)")
    fifo_full: bool = Field(False, description="the FIFO-full (overrun) status bit is set")
    stuck_code: int | None = Field(None, ge=0, le=4095, description="every conversion gives this code")


class EmulatorOptions(BaseModel):
    """The emulated card (``backend = "emulated"``) and the simulated stage behind its pins."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    stage: SimOptions = Field(default_factory=SimOptions,
                              description="the simulated stage wired to AO 0 / AI 0 / AI 1 (the `sim` driver's options, "
                                          "without dac_bits and adc_bits: the card's 12-bit converters quantise)")
    conversion_us: float = Field(10.0, ge=0.0, le=1000.0, description="A/D conversion time (us): 10 at the card's 100 kS/s")
    faults: EmulatorFaultOptions = Field(default_factory=EmulatorFaultOptions,
                                         description="faults of the emulated card, all off by default")

    @field_validator("stage", mode="before")
    @classmethod
    def _no_converter_bits(cls, value):
        if isinstance(value, dict) and {"dac_bits", "adc_bits"} & set(value):
            raise ValueError("dac_bits and adc_bits are the card's (12) behind the emulator, not the stage's: remove them")
        return value


class Pci1710Options(BaseModel):
    """How to reach the card, its ranges, its digital lines, and its calibration."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    backend: Literal["sysfs", "comedi", "emulated"] = Field(
        description="sysfs: registers through /sys/bus/pci/devices/<BDF>/resource2 (no kernel driver); "
                    "comedi: the kernel's adv_pci1710 driver through comedilib; emulated: a register-level model"
    )
    address: str | None = Field(
        None, pattern=r"^[0-9a-fA-F]{4}:[0-9a-fA-F]{2}:[0-9a-fA-F]{2}\.[0-7]$",
        description="sysfs: the card's PCI address (`lspci -D -d 13fe:1710`); unset: the only PCI-1710 present"
    )
    board: Literal["auto", "pci1710", "pci1710hg"] = Field(
        "auto", description="which ranges the card has; auto: from the PCI subsystem ID (sysfs) or the board name (comedi)"
    )
    comedi_device: str = Field("/dev/comedi0", description="comedi: the device node of the card")
    sysfs_root: str = Field("/sys/bus/pci/devices", description="sysfs: where PCI devices are listed (a container may differ)")
    ai_range_v: tuple[float, float] = Field(
        (0.0, 10.0), description="A/D range (V) of the opened inputs, one the board has (e.g. [0, 10], [-10, 10], [-5, 5])"
    )
    ai_differential: bool = Field(False, description="inputs as 8 differential pairs (even channel numbers) instead of 16 single-ended")
    ao_reference: Literal["internal-5v", "internal-10v", "external"] = Field(
        "internal-10v", description="D/A reference: 0..5 V, 0..10 V, or the external reference input"
    )
    ao_external_ref_v: float = Field(10.0, gt=0.0, le=10.0, description="the external reference's volts (ao_reference = external)")
    conversion_timeout_us: float = Field(
        200.0, ge=20.0, le=1.0e6,
        description="an A/D conversion not finished after this (us) is an error; the card needs 10 (the kernel waits 1 s, "
                    "which a 10 kHz loop cannot)"
    )
    estop_di_bit: int | None = Field(None, ge=0, le=15, description="digital input wired to the hardware e-stop (unset: none)")
    estop_active: Literal["high", "low"] = Field(
        "high", description="level of estop_di_bit that means stop (high: a normally-closed loop to ground that opens)"
    )
    enable_do_bit: int | None = Field(None, ge=0, le=15, description="digital output enabling the amplifier (unset: none)")
    enable_active: Literal["high", "low"] = Field("high", description="level of enable_do_bit that enables")
    ai_calibration: dict[int, ChannelCalibration] = Field(default_factory=dict, description="per input channel (0..15)")
    ao_calibration: dict[int, ChannelCalibration] = Field(default_factory=dict, description="per output channel (0, 1)")
    ai_noise_v_rms: float = Field(
        0.0, ge=0.0, le=1.0, description="input-referred noise of the sensor path (V RMS) for the measurement floor; "
                                         "0: unknown (the emulator knows its own)"
    )
    emulator: EmulatorOptions = Field(default_factory=EmulatorOptions, description="backend = emulated only")

    @field_validator("ai_calibration")
    @classmethod
    def _ai_channels(cls, value):
        bad = sorted(c for c in value if not 0 <= c <= 15)
        if bad:
            raise ValueError(f"input channels are 0..15, got {bad}")
        return value

    @field_validator("ao_calibration")
    @classmethod
    def _ao_channels(cls, value):
        bad = sorted(c for c in value if c not in (0, 1))
        if bad:
            raise ValueError(f"output channels are 0 and 1, got {bad}")
        return value

    @model_validator(mode="after")
    def _lines(self):
        lo, hi = self.ai_range_v
        if not lo < hi:
            raise ValueError(f"ai_range_v must be [low, high] with low < high, got {list(self.ai_range_v)}")
        return self
