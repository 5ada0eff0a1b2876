"""Options of the MDT69xB driver: the ``[amplifier.options]`` table when ``[amplifier] name =
"mdt69x"``. Unknown keys are an error; every key says its unit."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: The channels each model has, in the order the unit names them.
MODEL_CHANNELS = {"693B": ("x", "y", "z"), "694B": ("x",)}


class Mdt69xOptions(BaseModel):
    """How to reach the amplifier, which of its channels the loop drives, and how hard to clamp them."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    port: str = Field(
        min_length=1,
        description="serial device of the amplifier: /dev/ttyACM0, better a stable /dev/serial/by-id/usb-Thorlabs_... "
        "name; the simulator (`stagehil sim-amplifier`) prints its /dev/pts/N",
    )
    model: Literal["693B", "694B", "auto"] = Field(
        "auto", description="the unit expected: MDT693B (3 channels), MDT694B (1), or auto (whatever `id?` says); "
        "a unit that is not the one named is refused at connect",
    )
    channels: str = Field(
        "x", description="the channels whose EXT input the DAQ drives, e.g. \"x\" or \"xyz\" (693B): the clamp is set "
        "and the output verified on these",
    )
    safe_channels: Literal["all", "used"] = Field(
        "all", description="which channels the safe state sets to 0 V: every channel of the unit (default), or only "
        "`channels` (when other channels drive axes that someone else positions)",
    )
    timeout_s: float = Field(
        1.0, gt=0.0, le=30.0, description="how long to wait for a reply (s); open-source drivers use 1-5 s",
    )
    clamp_v: float | None = Field(
        None, gt=0.0, description="the hardware output limit set on the used channels (xmax=, piezo V): at most "
        "[safety] u_max_v and the limit switch; default [safety] u_max_v",
    )
    offset_tolerance_v: float = Field(
        0.5, gt=0.0, le=5.0, description="largest |measured output| (V) taken as 0 V when the offset is verified "
        "at start; a real unit reads 0.21-0.24 V with 0 V set",
    )
    clamp_tolerance_v: float = Field(
        0.25, gt=0.0, le=5.0, description="largest difference (V) between a limit set and the limit read back",
    )
    status_hz: float = Field(
        1.0, gt=0.0, le=20.0, description="how often the daemon reads the amplifier's status (Hz); each read is "
        "a few commands of a few ms each",
    )

    @field_validator("channels")
    @classmethod
    def _channels(cls, value: str) -> str:
        chans = value.strip().lower()
        if not chans or set(chans) - set("xyz") or len(set(chans)) != len(chans):
            raise ValueError(f"channels must be distinct letters of x, y, z (e.g. \"x\" or \"xyz\"), got {value!r}")
        return "".join(c for c in "xyz" if c in chans)

    @model_validator(mode="after")
    def _channels_exist(self):
        if self.model != "auto" and set(self.channels) - set(MODEL_CHANNELS[self.model]):
            raise ValueError(f"the MDT{self.model} has only channel(s) {''.join(MODEL_CHANNELS[self.model])}, "
                             f"not {self.channels!r}: fix channels or model")
        return self
