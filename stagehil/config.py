"""The TOML configuration, validated by pydantic: unknown or mistyped keys are errors.

Every section is a frozen model with ``extra="forbid"``, so a typo is reported with its key
path (``safety.u_max_v: ...``) before anything touches the hardware. Relative paths in a
file are relative to that file. The driver's own options (``[driver.options]``) are
validated by the driver's model when the driver is created (``stagehil.runtime.daq``), and so are an
amplifier's (``[amplifier.options]``, ``stagehil.runtime.amplifier``).
"""

from __future__ import annotations

import re
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal

import annotated_types
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from stagehil.errors import ConfigError, format_validation_error

DEFAULT_CONFIG = Path("config/sim.toml")


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LoopConfig(_Section):
    """The control loop's rate and how it asks the OS for real-time scheduling (docs/architecture.md)."""

    rate_hz: float = Field(10_000.0, gt=0, le=100_000, description="control loop rate, Hz")
    realtime: Literal["auto", "off", "require"] = Field(
        "auto", description="real-time set-up of the loop process (SCHED_FIFO, CPU pinning, locked memory): auto: "
        "what the OS grants, reported; off: none; require: refuse to start without it")
    cpu: int | None = Field(None, ge=0, description="CPU to pin the loop to (none: not pinned)")
    priority: int = Field(80, ge=1, le=99, description="SCHED_FIFO priority of the loop (1)")
    max_consecutive_overruns: int | None = Field(
        100, ge=0, description="more overrunning cycles in a row than this latch a fault (outputs safe); none: only count"
    )


class DriverConfig(_Section):
    """The DAQ driver: the simulated stage, the model stage or a real card."""

    name: str = Field("sim", description="an entry point in the stagehil.drivers group (sim, model, pci1710, ...)")
    options: dict[str, Any] = Field(
        default_factory=dict, description="the driver's own options, validated by it (below, per driver)")


class IoConfig(_Section):
    """Which channels the loop uses and how their volts become micrometres and piezo volts."""

    ao_channel: int = Field(0, ge=0, description="analog output that drives the amplifier (channel number)")
    ai_channel: int = Field(0, ge=0, description="analog input that reads the position sensor (channel number)")
    sensor_um_per_v: float = Field(10.0, gt=0, description="position sensor scale, um per AI volt")
    sensor_offset_um: float = Field(0.0, description="position at 0 V on the sensor input, um")
    # Not in the first contract list: the loop needs it to turn piezo volts into DAQ volts.
    amplifier_gain: float = Field(10.0, gt=0, description="piezo volts per DAQ volt (the amplifier)")
    sensor_delay_samples: int = Field(
        0, ge=0, le=16,
        description="the position sensor's own delay in loop periods (its filter and conversion), where it is known: "
                    "learning control then learns where the stage is, y(k) against yd(k - delay), not where the "
                    "sensor says it is (docs/fast-scans.md); 0: the error as measured")


class ModelConfig(_Section):
    """The stage model the controllers are built on."""

    path: Path = Field(
        Path("../models/sim-kp.json"),
        description="the stage-model file `stagehil identify` writes (KP weights, dynamics, tuned parameters)",
    )


class IdentifyConfig(_Section):
    """How `stagehil identify` excites the stage and fits the model."""

    method: Literal["nnls", "lms"] = Field(
        "nnls", description="fit: non-negative least squares, or the paper's gradient descent (eq 11)")
    levels: int = Field(
        60, ge=1, le=200,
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
    eta_g: float | None = Field(
        None, gt=0, le=1,
        description="LMS learning factor (paper eq 11: 0.01 at L = 17); stable below 2 / (1 + |k|^2), which falls as the "
        "mesh grows; default: 0.85 of that bound on the training signal",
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
        default_factory=dict, description="the amplifier driver's own options, validated by it (stagehil.runtime.amplifier)"
    )
    on_link_lost: Literal["fault", "warn"] = Field(
        "fault", description="when the daemon loses the amplifier's link (a status read fails): \"fault\" latches a fault "
        "(cause amplifier: the output to the safe value, reset_fault refused until the link is back), \"warn\" only logs "
        "it and the loop goes on with the amplifier unsupervised (docs/amplifier.md)"
    )


class ControllerConfig(_Section):
    """The controller the daemon runs (`stagehil simulate --help` lists them; docs/control.md)."""

    name: str = Field("inverse-feedforward+pid", description="a controller's name")
    params: dict[str, Any] = Field(
        default_factory=dict, description="its parameters over the ones `stagehil tune` saved with the stage model "
        "(docs/control.md lists each controller's, with units)")


class SafetyConfig(_Section):
    """The limits the loop enforces and the supervisor's faults (docs/safety.md)."""

    u_min_v: float = Field(0.0, description="lowest piezo voltage the loop may command, V (below u_max_v)")
    u_max_v: float = Field(100.0, description="highest piezo voltage the loop may command, V")
    slew_v_per_s: float = Field(1.0e6, gt=0, description="largest piezo voltage rate, V/s")
    y_min_um: float = Field(-5.0, description="position below which the loop faults, um")
    y_max_um: float = Field(105.0, description="position above which the loop faults, um")
    # The supervisor of a tracking loop (stagehil/runtime/safety.py, docs/safety.md): oscillation,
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


_TCP = re.compile(r"tcp://(\*|\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.:-]*[A-Za-z0-9_.-]):(\d+|\*)\Z")


def check_endpoint(value: str) -> str:
    """A ZeroMQ bind address the daemon can use: ``tcp://HOST:PORT`` (port 1-65535, or 0 or
    ``*``: a free port the system picks, which the daemon reports once bound) or
    ``ipc://PATH``. Caught here, a typo is a config error naming its key, not a failure
    of the running daemon."""
    m = _TCP.match(value)
    if m:
        if m.group(2) != "*" and not 0 <= int(m.group(2)) <= 65535:
            raise ValueError(f"port {m.group(2)} is outside 0..65535 (0 or *: a free port, reported when bound)")
        return value
    if value.startswith("ipc://") and len(value) > len("ipc://"):
        return value
    raise ValueError(
        f"{value!r} is not an address the daemon can bind: use tcp://HOST:PORT (e.g. tcp://127.0.0.1:5556) "
        "or ipc:///run/stagehil/NAME"
    )


def _any_port(endpoint: str) -> bool:
    """Whether ``endpoint`` asks for a free port (``tcp://HOST:0`` or ``tcp://HOST:*``): two such
    binds get two ports."""
    m = _TCP.match(endpoint)
    return m is not None and (m.group(2) == "*" or int(m.group(2)) == 0)


class TelemetryConfig(_Section):
    """The telemetry publisher (docs/protocol.md)."""

    pub: str = Field("tcp://127.0.0.1:5555", description="where the PUB socket binds: tcp://HOST:PORT or ipc://PATH "
                     "(port 0: a free port, which the daemon's ready line and status.telemetry.pub report)")
    batch_hz: float = Field(100.0, gt=0, le=10_000, description="binary batches (topic tel) per second, Hz")
    json_hz: float = Field(50.0, gt=0, le=1_000, description="decimated JSON rows (topic tel.json) per second, Hz")
    # ZeroMQ CURVE on the telemetry socket (stagehil.wire.auth, docs/protocol.md#authentication):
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
    """The command socket (docs/protocol.md)."""

    bind: str = Field("tcp://127.0.0.1:5556", description="where the REP socket binds: tcp://HOST:PORT or ipc://PATH "
                      "(port 0: a free port, which the daemon's ready line reports); CURVE is required when it is not a "
                      "loopback address")
    # ZeroMQ CURVE on the command socket (stagehil.wire.auth, docs/protocol.md#authentication);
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
        if self.telemetry.pub == self.command.bind and not _any_port(self.command.bind):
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


def load_config(path: str | Path = DEFAULT_CONFIG, *, overrides: Mapping[str, Any] | None = None) -> Config:
    """Read and validate a TOML config file, with ``overrides`` set over it.

    ``overrides`` maps a dotted key path to a value, as the file would hold it:
    ``{"loop.realtime": "off", "command.bind": "tcp://127.0.0.1:0", "driver.options.seed": 3}``
    (the command line's ``--set KEY=VALUE``, :func:`parse_override`). Each is set into the
    document before it is validated, so an override is checked exactly as the file is (an
    unknown key is the same error), and a relative path it gives is relative to the file.
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file (the default is {DEFAULT_CONFIG})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    for key, value in (overrides or {}).items():
        _set_key(doc, key, value, where=path)
    return parse_config(doc, source=path.resolve())


def _set_key(doc: dict[str, Any], key: str, value: Any, *, where: Path) -> None:
    """``doc[a][b][c] = value`` for ``key = "a.b.c"``, making the tables on the way."""
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"{where}: override {key!r}: a key path is names separated by dots, e.g. loop.realtime")
    table = doc
    for i, part in enumerate(parts[:-1]):
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: override {key!r}: {'.'.join(parts[:i + 1])} is a value, not a table")
    table[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--set``: the dotted key path, and VALUE as a TOML value when it is
    one (``10000``, ``1e-3``, ``true``, ``"5556"``, ``[1, 2]``), else as the text itself
    (``off``, ``tcp://127.0.0.1:0``). Raises ``ValueError`` without an ``=``."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"an override is KEY=VALUE with a dotted key path, e.g. loop.realtime=off, got {text!r}")
    try:
        doc = tomllib.loads(f"v = {value}")
    except tomllib.TOMLDecodeError:
        return key, value
    return key, doc["v"] if list(doc) == ["v"] else value


# -- the command line's --set -------------------------------------------------------------

SET_HELP = ("set a config key over the file, as KEY=VALUE with the key's dotted path (e.g. --set loop.realtime=off "
            "--set command.bind=tcp://127.0.0.1:0); VALUE is read as TOML when it is a TOML value (10000, true, "
            "\"5556\"), else as text; checked as the file is; repeatable")


def _override_argument(text: str) -> tuple[str, Any]:
    import argparse

    try:
        return parse_override(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_override_option(parser) -> None:
    """``--set KEY=VALUE`` (repeatable) on an ``argparse`` parser of a command that reads a
    config; :func:`config_of` loads the config with them."""
    parser.add_argument("--set", dest="overrides", action="append", type=_override_argument, default=[],
                        metavar="KEY=VALUE", help=SET_HELP)


def config_of(args, path: str | Path | None = None) -> Config:
    """The config of a command's ``args``: ``--config`` (or ``path``) with its ``--set`` overrides."""
    return load_config(args.config if path is None else path, overrides=dict(getattr(args, "overrides", ())))


# -- the reference of every key (docs/config.md) ---------------------------------------------

REFERENCE_COMMAND = "stagehil config reference > docs/config.md"

_UNIT_WORDS = {"hz": "Hz", "um": "um", "nm": "nm", "v": "V", "s": "s", "us": "us", "pct": "%", "db": "dB",
               "deg": "deg", "samples": "samples", "bits": "bits", "decade": "decade"}


def unit_of(key: str) -> str:
    """The unit a key's name ends in (design notes, "Units and names"): ``rate_hz`` -> Hz,
    ``slew_v_per_s`` -> V/s, ``noise_nm_rms`` -> nm RMS; "" when the name carries none."""
    words = key.split("_")
    rms = words[-1] == "rms"
    if rms:
        words = words[:-1]
    i = len(words)
    while i > 1 and (words[i - 1] in _UNIT_WORDS or (words[i - 1] == "per" and i < len(words))):
        i -= 1
    tail = words[i:]
    if not tail or tail[0] == "per":
        return ""
    unit = "/".join(_UNIT_WORDS[w] for w in tail if w != "per")
    if words[i - 1] == "per":  # q_per_s: a rate of a count
        unit = "1/" + unit
    return f"{unit} RMS" if rms else unit


def _type_name(annotation: Any) -> str:
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is Literal:
        return " \\| ".join(f'`"{a}"`' if isinstance(a, str) else f"`{a}`" for a in args)
    if origin in (typing.Union, types.UnionType):
        kinds = [_type_name(a) for a in args if a is not type(None)]
        return " or ".join(kinds) + (" or none" if type(None) in args else "")
    if origin is tuple:
        return "[" + ", ".join(_type_name(a) for a in args) + "]"
    if origin is dict:
        key, value = args
        if value is Any:
            return "table"
        return f"table of {'tables' if _nested(value)[0] else _type_name(value)} by {_type_name(key)}"
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return "table"
    if annotation is Path:
        return "path"
    return getattr(annotation, "__name__", str(annotation))


def _num(x: float) -> str:
    """``10000``, ``1000000``, ``0.002``: whole numbers in full, others as short as exact."""
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _toml(value: Any) -> str:
    if value is None:
        return "none (leave it out)"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, float):
        return f"`{_num(value)}`"
    if isinstance(value, (str, Path)):
        return f'`"{value}"`'
    if isinstance(value, tuple):
        return "`[" + ", ".join(_toml(v).strip("`") for v in value) + "]`"
    if isinstance(value, dict) and not value:
        return "empty"
    return f"`{value}`"


def _default(field: FieldInfo) -> str:
    if field.default_factory is not None:
        value = field.default_factory()
        return "its keys' defaults" if isinstance(value, BaseModel) else _toml(value)
    if field.default is PydanticUndefined:
        return "required"
    return _toml(field.default)


def _range(field: FieldInfo) -> str:
    """The bounds of a key as ``0 < x <= 100000``, ``>= 0`` or ``< 1`` (pydantic's ge, gt, le, lt)."""
    low = high = None
    for c in field.metadata:
        if isinstance(c, annotated_types.Ge):
            low = ("<=", c.ge)
        elif isinstance(c, annotated_types.Gt):
            low = ("<", c.gt)
        elif isinstance(c, annotated_types.Le):
            high = ("<=", c.le)
        elif isinstance(c, annotated_types.Lt):
            high = ("<", c.lt)
        elif isinstance(c, annotated_types.MinLen):
            return f"at least {c.min_length} characters"
    if low and high:
        return f"{_num(low[1])} {low[0]} x {high[0]} {_num(high[1])}"
    if low:
        return f"{low[0].replace('<', '>')} {_num(low[1])}"
    if high:
        return f"{high[0]} {_num(high[1])}"
    return ""


def _nested(annotation: Any) -> tuple[type[BaseModel] | None, str]:
    """The model a key's value is made of, and the table suffix it gets: ``(Model, "")`` for a
    sub-table, ``(Model, ".N")`` for a table of them by key, else ``(None, "")``."""
    for a in (annotation, *typing.get_args(annotation)):
        if isinstance(a, type) and issubclass(a, BaseModel):
            return a, ""
        if typing.get_origin(a) is dict:
            value = typing.get_args(a)[1]
            if isinstance(value, type) and issubclass(value, BaseModel):
                return value, ".N"
    return None, ""


def _doc(model: type[BaseModel]) -> str:
    doc = model.__dict__.get("__doc__") or ""
    return " ".join(line.strip() for line in doc.strip().splitlines()).replace("``", "`")


def _model_tables(table: str, model: type[BaseModel], seen: dict[type, str], *, ref: str | None = None) -> list[str]:
    """The Markdown of ``[table]`` (the keys of ``model``) and of the tables nested in it;
    a model already shown under another table is referred to (by its ``ref``, default the
    table's name), not repeated."""
    rows = ["| key | type | unit | default | range | description |", "|---|---|---|---|---|---|"]
    nested: list[tuple[str, type[BaseModel]]] = []
    for key, field in model.model_fields.items():
        if field.exclude:
            continue
        sub, suffix = _nested(field.annotation)
        description = (field.description or "").replace("|", "\\|")
        if sub is not None:
            where = seen.get(sub)
            description += (" " if description else "") + (
                f"(the keys of {where})" if where else f"(`[{table}.{key}{suffix}]` below)")
            if where is None:
                seen[sub] = f"`[{table}.{key}{suffix}]`"
                nested.append((f"{table}.{key}{suffix}", sub))
        rows.append(f"| `{key}` | {_type_name(field.annotation)} | {unit_of(key)} | {_default(field)} | "
                    f"{_range(field)} | {description} |")
    seen.setdefault(model, ref or f"`[{table}]`")
    out = [f"### `[{table}]`", ""]
    if _doc(model):
        out += [_doc(model), ""]
    out += [*rows, ""]
    for sub_table, sub in nested:
        out += _model_tables(sub_table, sub, seen)
    return out


def reference_markdown(plugins: Iterable[tuple[str, str, type[BaseModel]]] = ()) -> str:
    """docs/config.md: every section and key of the config, with its type, unit, default,
    range and description, from the models above; then the options of each of ``plugins``,
    ``(table, name, Options)`` such as ``("driver", "sim", SimOptions)`` (the command line
    passes those stagehil ships, from the entry points: `stagehil config reference`)."""
    out = [
        "# Configuration reference",
        "",
        f"Generated from the pydantic models by `{REFERENCE_COMMAND}`: edit the models",
        "(`stagehil/config.py`, the drivers' `options.py`), not this page. A config file is TOML;",
        "unknown keys are errors, relative paths are relative to the file, and a section or key left",
        "out takes its default. The unit is the one the key's name ends in (`_hz`, `_um`, `_v`, ...);",
        "the description says it where the name does not. Ranges are checked when the file loads.",
        "",
        "Every command that reads a config (`run`, `identify`, `tune`, `simulate`, `config check`,",
        "`bench loop`, `ioc`, ...) takes `--set KEY=VALUE` over the file, repeatable: the key by its",
        "dotted path (`--set loop.realtime=off`, `--set driver.options.seed=3`), the value read as a",
        "TOML value when it is one (`10000`, `true`, `\"5556\"`), else as text (`tcp://127.0.0.1:0`).",
        "It is checked as the file is (an unknown key is the same error), and a relative path it",
        "gives is relative to the file. In Python: `load_config(path, overrides={...})`.",
        "",
        "## Sections",
        "",
    ]
    seen: dict[type, str] = {}
    for key, field in Config.model_fields.items():
        model, _ = _nested(field.annotation)
        if model is None or field.exclude:
            continue
        tables = _model_tables(key, model, seen)
        if field.default is None:
            tables[2:2] = [f"Optional, absent by default{': ' + field.description if field.description else ''}.", ""]
        out += tables
    for table, name, options in plugins:
        out += [f"## `[{table}.options]` when `[{table}] name = \"{name}\"`", ""]
        out += _model_tables(f"{table}.options", options, seen, ref=f"`[{table}.options]` of `{name}`")[2:]
    return "\n".join(out).rstrip() + "\n"
