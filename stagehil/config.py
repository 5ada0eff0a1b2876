"""The TOML configuration, validated by pydantic: unknown or mistyped keys are errors.

Every section is a frozen model with ``extra="forbid"``, so a typo is reported with its key
path (``safety.u_max_v: ...``) before anything touches the hardware. Relative paths in a
file are relative to that file. The driver's own options (``[driver.options]``) are
validated by the driver's model when the driver is created (``stagehil.daq``), and so are an
amplifier's (``[amplifier.options]``, ``stagehil.amplifier``).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from stagehil.errors import ConfigError, format_validation_error

DEFAULT_CONFIG = Path("config/sim.toml")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LoopConfig(_Section):
    rate_hz: float = Field(10_000.0, gt=0, le=100_000, description="control loop rate, Hz")
    realtime: Literal["auto", "off", "require"] = "auto"
    cpu: int | None = Field(None, ge=0, description="CPU to pin the loop to")
    priority: int = Field(80, ge=1, le=99, description="SCHED_FIFO priority")
    max_consecutive_overruns: int | None = Field(
        100, ge=0, description="more overrunning cycles in a row than this latch a fault (outputs safe); none: only count"
    )


class DriverConfig(_Section):
    name: str = Field("sim", description="an entry point in the stagehil.drivers group")
    options: dict[str, Any] = Field(default_factory=dict)


class IoConfig(_Section):
    ao_channel: int = Field(0, ge=0)
    ai_channel: int = Field(0, ge=0)
    sensor_um_per_v: float = Field(10.0, gt=0, description="position sensor scale, um per AI volt")
    sensor_offset_um: float = Field(0.0, description="position at 0 V on the sensor input, um")
    # Not in the first contract list: the loop needs it to turn piezo volts into DAQ volts.
    amplifier_gain: float = Field(10.0, gt=0, description="piezo volts per DAQ volt (the amplifier)")


class ModelConfig(_Section):
    path: Path = Field(
        Path("../models/sim-kp.json"),
        description="the stage-model file `stagehil identify` writes (KP weights, dynamics, tuned parameters)",
    )


class IdentifyConfig(_Section):
    """How `stagehil identify` excites the stage and fits the model."""

    method: Literal["nnls", "lms"] = "nnls"
    levels: int = Field(
        40, ge=1, le=200,
        description="L; N = (L+1)(L+2)/2 kernels (the paper: 17; a finer mesh models small reversals, docs/identification.md)",
    )
    u_min_v: float = Field(0.0, description="model input range, piezo volts")
    u_max_v: float = Field(100.0, description="model input range, piezo volts")
    seed: int = Field(1, ge=0, description="seed of the random reversals in the excitation")
    slew_v_per_s: float = Field(200.0, gt=0, le=10_000, description="excitation slew rate, V/s")
    reversals: int = Field(120, ge=0, le=10_000, description="random reversals in the excitation")
    validation_s: float = Field(3.0, gt=0, le=600, description="length of the held-out complex wave, s")
    dynamics_levels: int = Field(3, ge=1, le=9, description="operating points of the small-signal dynamics test, spread over the range")
    dynamics_amplitude_pct: float = Field(
        2.0, gt=0, le=20, description="amplitude of the binary small-signal excitation, % of the model input range"
    )
    dynamics_periods: int = Field(3, ge=2, le=50, description="measured periods (about 1.6 s each) per operating point")
    eta_g: float = Field(
        0.002, gt=0, le=1,
        description="LMS learning factor (paper eq 11: 0.01 at L = 17; stable below 2 / (1 + |k|^2), so lower for more kernels)",
    )
    epochs: int = Field(400, ge=1, le=10_000, description="LMS passes over the (thinned) training signal")

    @model_validator(mode="after")
    def _range(self):
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"u_min_v ({self.u_min_v}) must be below u_max_v ({self.u_max_v})")
        return self


class PlantConfig(_Section):
    """An override of the identified dynamics (the stage-model file's ``dynamics``): the
    nominal stage the controllers are built on. Leave ``[plant]`` out to use what
    `stagehil identify` measured."""

    resonance_hz: float = Field(gt=0, description="first resonance, Hz")
    damping_ratio: float = Field(ge=0, description="its damping ratio")
    delay_samples: int = Field(1, ge=0, le=100, description="transport delay of the sensor path, loop periods")


class AmplifierConfig(_Section):
    """A serial piezo amplifier the daemon configures and forces safe (docs/amplifier.md).
    Leave ``[amplifier]`` out when the amplifier has no serial link to the daemon."""

    name: str = Field(description="an entry point in the stagehil.amplifiers group, e.g. \"mdt69x\"")
    options: dict[str, Any] = Field(
        default_factory=dict, description="the amplifier driver's own options, validated by it (stagehil.amplifier)"
    )


class ControllerConfig(_Section):
    name: str = "adaptive-kp-inverse"
    params: dict[str, Any] = Field(default_factory=dict)


class SafetyConfig(_Section):
    u_min_v: float = Field(0.0, description="lowest piezo voltage the loop may command")
    u_max_v: float = Field(100.0, description="highest piezo voltage the loop may command")
    slew_v_per_s: float = Field(1.0e6, gt=0, description="largest piezo voltage rate")
    y_min_um: float = Field(-5.0, description="position below which the loop faults")
    y_max_um: float = Field(105.0, description="position above which the loop faults")
    # The supervisor of a tracking loop (stagehil/safety.py, docs/safety.md): oscillation,
    # following error, sensor at the converter's rails.
    oscillation_v_rms: float | None = Field(
        None, gt=0, description="fault when the RMS of the piezo voltage in the oscillation band exceeds this (V); "
        "default 5 % of u_max_v - u_min_v")
    oscillation_um_rms: float | None = Field(
        None, gt=0, description="fault when the RMS of the tracking error in the oscillation band exceeds this (um); "
        "default 1 % of y_max_um - y_min_um")
    oscillation_hz: float | None = Field(
        None, gt=0, description="lower edge of the oscillation band (Hz); default half the stage's resonance ([plant] or identified), "
        "at least 50 Hz; the band's upper edge is 4x this (none above 0.4x the loop rate)")
    following_error_um: float = Field(
        20.0, gt=0, description="fault when |tracking error| stays above this (um) for following_error_s")
    following_error_s: float = Field(0.1, gt=0, le=60.0, description="how long the following error may last (s)")
    rail_samples: int = Field(
        10, ge=1, le=1_000_000, description="fault after this many samples in a row at the sensor ADC's "
        "full-scale codes while the setpoint is inside the sensor's range")
    fault_ramp_s: float = Field(
        0.01, ge=0, le=1.0, description="after an oscillation, following-error or sensor-rail fault, the output "
        "ramps to the safe value over this time (s), the controller out of the loop; 0: at once")

    @model_validator(mode="after")
    def _ranges(self):
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"u_min_v ({self.u_min_v}) must be below u_max_v ({self.u_max_v})")
        if not self.y_min_um < self.y_max_um:
            raise ValueError(f"y_min_um ({self.y_min_um}) must be below y_max_um ({self.y_max_um})")
        return self

    @property
    def oscillation_limits(self) -> tuple[float, float]:
        """``(oscillation_v_rms, oscillation_um_rms)`` with their defaults resolved."""
        v = self.oscillation_v_rms if self.oscillation_v_rms is not None else 0.05 * (self.u_max_v - self.u_min_v)
        um = self.oscillation_um_rms if self.oscillation_um_rms is not None else 0.01 * (self.y_max_um - self.y_min_um)
        return v, um


_TCP = re.compile(r"tcp://(\*|\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.:-]*[A-Za-z0-9_.-]):(\d+)\Z")


def check_endpoint(value: str) -> str:
    """A ZeroMQ bind address the daemon can use: ``tcp://HOST:PORT`` (port 1-65535) or
    ``ipc://PATH``. Caught here, a typo is a config error naming its key, not a failure
    of the running daemon."""
    m = _TCP.match(value)
    if m:
        if not 1 <= int(m.group(2)) <= 65535:
            raise ValueError(f"port {m.group(2)} is outside 1..65535")
        return value
    if value.startswith("ipc://") and len(value) > len("ipc://"):
        return value
    raise ValueError(
        f"{value!r} is not an address the daemon can bind: use tcp://HOST:PORT (e.g. tcp://127.0.0.1:5556) "
        "or ipc:///run/stagehil/NAME"
    )


class TelemetryConfig(_Section):
    pub: str = "tcp://127.0.0.1:5555"
    batch_hz: float = Field(100.0, gt=0, le=10_000)
    json_hz: float = Field(50.0, gt=0, le=1_000)
    # ZeroMQ CURVE on the telemetry socket (stagehil.auth, docs/protocol.md#authentication):
    # the server key is [command] curve_secret_key; a subscriber's key must be in this
    # allow-list or in [command] curve_allowed_clients (commanding implies reading).
    curve: bool = Field(False, description="encrypt the telemetry and accept only allow-listed subscribers")
    curve_allowed_clients: Path | None = Field(
        None, description="a directory of public .key files of clients that may only subscribe (none: "
        "only those of [command] curve_allowed_clients)")

    _pub = field_validator("pub")(check_endpoint)

    @model_validator(mode="after")
    def _curve(self):
        if self.curve_allowed_clients is not None and not self.curve:
            raise ValueError("curve_allowed_clients is set but curve is not: set curve = true, or remove the allow-list")
        return self


class CommandConfig(_Section):
    bind: str = "tcp://127.0.0.1:5556"
    # ZeroMQ CURVE on the command socket (stagehil.auth, docs/protocol.md#authentication);
    # required when bind is not a loopback address. The files are read and their
    # permissions checked by `stagehil config check` and at start, not when the config loads.
    curve_secret_key: Path | None = Field(
        None, description="the daemon's secret certificate (a .key_secret file of `stagehil keys generate`, mode 600)")
    curve_allowed_clients: Path | None = Field(
        None, description="a directory of the public .key files of the clients allowed to send commands")

    _bind = field_validator("bind")(check_endpoint)

    @model_validator(mode="after")
    def _curve(self):
        if (self.curve_secret_key is None) != (self.curve_allowed_clients is None):
            given, missing = (("curve_secret_key", "curve_allowed_clients") if self.curve_allowed_clients is None
                              else ("curve_allowed_clients", "curve_secret_key"))
            raise ValueError(f"{given} is set but {missing} is not: CURVE needs both the daemon's secret key and "
                             "the allow-list of client keys (stagehil keys generate)")
        return self

    @property
    def curve(self) -> bool:
        """Whether the command socket uses CURVE."""
        return self.curve_secret_key is not None


class RecorderConfig(_Section):
    """The daemon's own recorder: every run (start to done, stop or fault) into a file of its
    own, written by a process beside the service (stagehil.daemon.recorder)."""

    dir: Path = Field(Path("../recordings"), description="where the run files go (relative to the config file); "
                      "created if missing")
    tail_s: float = Field(0.2, ge=0, le=10, description="how long after a run ends its file keeps recording the "
                          "wind-down (the ramp to the safe value after a fault), s")


class Config(_Section):
    loop: LoopConfig = LoopConfig()
    driver: DriverConfig = DriverConfig()
    amplifier: AmplifierConfig | None = None
    io: IoConfig = IoConfig()
    model: ModelConfig = ModelConfig()
    identify: IdentifyConfig = IdentifyConfig()
    plant: PlantConfig | None = None
    controller: ControllerConfig = ControllerConfig()
    safety: SafetyConfig = SafetyConfig()
    telemetry: TelemetryConfig = TelemetryConfig()
    command: CommandConfig = CommandConfig()
    recorder: RecorderConfig | None = Field(None, description="the daemon records every run itself (absent: "
                                            "only clients record, `stagehil client record`)")
    source: Path | None = Field(None, exclude=True, description="the file this was read from")

    @model_validator(mode="after")
    def _distinct_endpoints(self):
        if self.telemetry.pub == self.command.bind:
            raise ValueError(f"telemetry.pub and command.bind are both {self.command.bind!r}: give each its own address")
        return self

    @model_validator(mode="after")
    def _telemetry_curve_needs_the_server_key(self):
        if self.telemetry.curve and not self.command.curve:
            raise ValueError("telemetry.curve = true needs the daemon's key: set [command] curve_secret_key and "
                             "curve_allowed_clients (the telemetry uses the same server key)")
        return self

    @model_validator(mode="after")
    def _oscillation_band(self):
        f, nyquist = self.safety.oscillation_hz, 0.5 * self.loop.rate_hz
        if f is not None and not f < 0.8 * nyquist:
            raise ValueError(f"safety.oscillation_hz ({f:g} Hz) must be below 0.8x the Nyquist frequency "
                             f"({0.8 * nyquist:g} Hz) of loop.rate_hz = {self.loop.rate_hz:g}")
        return self

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop.rate_hz

    @property
    def model_path(self) -> Path:
        return self._resolve(self.model.path)

    @property
    def recorder_dir(self) -> Path | None:
        """``[recorder] dir`` resolved against the config file (None without ``[recorder]``)."""
        return None if self.recorder is None else self._resolve(self.recorder.dir)

    def _resolve(self, path: Path) -> Path:
        if path.is_absolute() or self.source is None:
            return path
        return (self.source.parent / path).resolve()


def parse_config(doc: dict[str, Any], *, source: Path | None = None) -> Config:
    """Validate a parsed TOML document; errors name every offending key path."""
    if "source" in doc:
        raise ConfigError("source: unknown key (check its spelling against the documentation)")
    try:
        return Config.model_validate({**doc, "source": source})
    except ValidationError as exc:
        where = f"{source}: " if source else ""
        raise ConfigError(where + format_validation_error(exc)) from None


def load_config(path: str | Path = DEFAULT_CONFIG) -> Config:
    """Read and validate a TOML config file."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file (the default is {DEFAULT_CONFIG})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    return parse_config(doc, source=path.resolve())
