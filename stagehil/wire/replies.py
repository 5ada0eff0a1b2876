"""Replies: what the daemon answers, as types, and the reply frames, sans-I/O.

A reply is one JSON frame, ``{"ok": true, "result": ...}`` or ``{"ok": false, "error":
{"code", "message"}}`` (:func:`encode_reply_ok`, :func:`encode_reply_error`,
:func:`decode_reply`, :func:`reply_result`). Its ``result`` is one of the models here: the
daemon builds them, a client reads them (:class:`stagehil.wire.client.Client` returns them),
and the reply tables of docs/protocol.md are generated from them (:func:`reply_tables`), so
the three cannot drift apart.

Every model keeps keys it does not know (``extra="allow"``): a client reads a newer daemon's
replies, and one of its extra keys survives a round trip (the CLI's ``--json`` prints the
reply as the daemon sent it). The daemon's own replies carry no extra key (a test checks).
"""

from __future__ import annotations

import json
import math
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import PurePath
from typing import Any, Literal

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict

from stagehil.wire.errors import ERROR_CODES, CommandError, ProtocolError, short
from stagehil.wire.states import State

# ---------------------------------------------------------------------------------------------
# The models


class Reply(BaseModel):
    """Base of every reply model: keys it does not know are kept (a newer daemon's)."""

    model_config = ConfigDict(extra="allow", frozen=True, use_attribute_docstrings=True)

    def to_json(self) -> dict[str, Any]:
        """The reply as JSON data, with exactly the keys it was made or received with (a key
        left out stays out, one the model does not know is kept): the daemon sends this, and
        the CLI's ``--json`` prints it."""
        return self.model_dump(mode="json", exclude_unset=True)

    def unknown_keys(self) -> list[str]:
        """The key paths of this reply (and its parts) that no model declares."""
        found = [str(k) for k in (self.model_extra or {})]
        for name in type(self).model_fields:
            found += [f"{name}.{k}" for k in _unknown_in(getattr(self, name))]
        return found


def _unknown_in(value: Any) -> list[str]:
    if isinstance(value, Reply):
        return value.unknown_keys()
    if isinstance(value, (list, tuple)):
        return [f"{i}.{k}" for i, v in enumerate(value) for k in _unknown_in(v)]
    if isinstance(value, dict):
        return [f"{key}.{k}" for key, v in value.items() for k in _unknown_in(v)]
    return []


class Column(Reply):
    """One telemetry column (``status.telemetry.columns``)."""

    name: str
    """the column's name in the header's `fields`"""
    unit: str
    """its unit: `um`, `V`, `s`, `1` (a pure number), ..."""
    meaning: str
    """what it is, in one line"""


class ControllerInfo(Reply):
    """The loop's controller, as ``set_controller``'s and ``set_params``' results give it."""

    name: str
    """the controller's name (docs/control.md)"""
    params: dict[str, Any]
    """all its parameters, defaults resolved"""
    fields: list[str]
    """its own telemetry columns (after the loop's in `tel`)"""
    safe_keys: list[str]
    """the parameters `set_params` may change while running"""


class ControllerStatus(ControllerInfo):
    """``status.controller``: as :class:`ControllerInfo`, with the controller's values now."""

    values: dict[str, float | None]
    """its telemetry values in the newest row (0 before its first row)"""


class ReferenceInfo(Reply):
    """The loaded trajectory (``status.reference``, and in every command's result)."""

    name: str | None
    """the REF it was generated from, or `"binary"` (sent as setpoints)"""
    samples: int
    """samples loaded, appended chunks included"""
    dt: float
    """its sample period, the loop period (s)"""
    duration_s: float
    """`samples` x `dt` (s)"""
    remaining: int
    """samples not yet played; 0 when idle or held at the end"""


class JobProgress(Reply):
    """``status.job``: the identification excitation the loop is playing."""

    name: Literal["identify"]
    """always `"identify"`"""
    progress: float
    """0..1, the share of the excitation played"""
    done: bool
    """the excitation is over (or was aborted)"""
    aborted: bool
    """an estop or a fault ended it"""


class FitSummary(Reply):
    """How well the KP model fits one signal (identify's ``training`` and ``validation``)."""

    signal: str
    """what was fitted or predicted"""
    max_error_pct: float
    """largest error, % of the output range"""
    rms_error_pct: float
    """RMS error, % of the output range"""
    samples: int
    """samples compared"""
    max_error_um: float
    """largest error (um)"""
    rms_error_um: float
    """RMS error (um)"""
    output_range_um: float
    """the output's range on this signal (um)"""


class JobResult(Reply):
    """``status.job_result``: the running or last identification job; once done, the
    ``stagehil identify --json`` object too (its keys in docs/protocol.md, identify)."""

    state: Literal["collecting", "fitting", "done", "failed", "aborted"]
    """where the job is"""
    progress: float | None = None
    """0..1, while it runs"""
    model_path: str | None = None
    """the stage-model file it writes (on the daemon's machine)"""
    samples: int | None = None
    """samples of the excitation"""
    duration_s: float | None = None
    """the excitation's length (s), while collecting"""
    error: str | None = None
    """why it failed"""
    model_loaded: bool | None = None
    """once done: the loop switched to the new model"""
    reload_error: str | None = None
    """once done: why the loop could not use the new model"""
    method: str | None = None
    """identify: nnls or lms"""
    levels: int | None = None
    """identify: L of the KP mesh"""
    kernels: int | None = None
    """identify: N = (L+1)(L+2)/2"""
    fit_seconds: float | None = None
    """identify: the fit's time (s)"""
    sensor_rail_pct: float | None = None
    """identify: samples at the sensor's rails (%)"""
    lag_samples: int | None = None
    """identify: the response's lag behind the input"""
    creep_weights_um: list[float] | None = None
    """identify: the creep model's weights"""
    training: FitSummary | None = None
    """identify: the fit on the training signal"""
    validation: FitSummary | None = None
    """identify: the prediction of the held-out signal"""
    dynamics: dict[str, Any] | None = None
    """identify: the measured dynamics (first mode, `modes`)"""
    hysteresis_width_pct: float | None = None
    """identify: the major loop's width, % of the range"""
    travel_um: list[float] | None = None
    """identify: the model's output range (um)"""
    bode_figure: str | None = None
    """identify: the Bode plot it wrote"""
    controllers: Any = None
    """identify: the default controllers evaluated on the new model"""


class Percentiles(Reply):
    """Timing percentiles of the loop (us); all null before its first cycle."""

    p50: float | None
    """median"""
    p99: float | None
    """99th percentile"""
    p999: float | None
    """99.9th percentile"""
    max: float | None
    """largest seen"""


class LoopStatus(Reply):
    """``status.loop``: the loop's rate and timing."""

    rate_hz: float
    """the loop rate (Hz)"""
    dt: float
    """the loop period (s): send trajectories on this grid"""
    cycles: int
    """cycles run since the daemon started"""
    overruns: int
    """cycles that missed their deadline"""
    overruns_late_start: int
    """of those, the cycle began late"""
    max_consecutive_overruns: int
    """the longest run of overruns in a row"""
    jitter_us: Percentiles
    """wake-up lateness (us)"""
    compute_us: Percentiles
    """time from wake-up to the output written (us)"""


class TelemetryStatus(Reply):
    """``status.telemetry``: where the telemetry is published and what its rows hold."""

    pub: str
    """the PUB endpoint, as bound"""
    fields: list[str]
    """the column names of `tel`, in order (they change with `set_controller`)"""
    columns: list[Column]
    """the schema: every column of `fields`, in order, with its unit and meaning"""
    seq: int
    """the next batch's `seq`"""
    batch_hz: float
    """`tel` batches a second"""
    json_hz: float
    """`tel.json` rows a second"""
    dropped: int
    """rows the publisher could not drain in time"""
    curve: bool
    """true: subscribe with CURVE ([Authentication](#authentication))"""

    def unit(self, name: str) -> str:
        """The unit of column ``name`` ("" for a pure number)."""
        for column in self.columns:
            if column.name == name:
                return "" if column.unit == "1" else column.unit
        raise KeyError(f"no telemetry column {name!r}; the columns are {self.fields}")


class AuthStatus(Reply):
    """``status.auth``: the command socket's authentication."""

    curve: bool
    """false: the command socket has no authentication (then the other keys are null)"""
    command_clients: int | None = None
    """how many keys the command socket's allow-list holds"""
    telemetry_clients: int | None = None
    """how many keys the telemetry's allow-list holds; null when the telemetry has no CURVE"""
    refused: int | None = None
    """connections refused since the start"""


class Limits(Reply):
    """``status.limits``: what a trajectory and a request must keep to."""

    y_min_um: float
    """[safety] y_min_um: the lowest setpoint accepted (um)"""
    y_max_um: float
    """[safety] y_max_um: the highest setpoint accepted (um)"""
    u_min_v: float
    """[safety] u_min_v: the lowest piezo voltage (V)"""
    u_max_v: float
    """[safety] u_max_v: the highest piezo voltage (V)"""
    max_bytes: int
    """the largest request accepted (bytes, all frames)"""
    max_samples: int
    """the longest trajectory kept (samples, appended chunks included)"""


class AmplifierStatus(Reply):
    """``status.amplifier``: the serial amplifier as the daemon last saw it (docs/amplifier.md)."""

    name: str
    """its driver (`[amplifier] name`)"""
    port: str
    """its serial port"""
    on_link_lost: str | None = None
    """what losing its serial link does: `fault` (latch fault `amplifier`, the default) or `warn`"""
    state: str
    """unconnected, ok, lost, closed"""
    status_hz: float
    """how often it is asked for its status"""
    status: dict[str, Any] | None
    """its last status (the driver's: model, channels, warnings)"""
    status_age_s: float | None
    """how old that status is (s)"""
    error: str | None
    """while lost: why"""
    last_error: str | None
    """the last thing that went wrong"""
    last_error_age_s: float | None
    """how long ago (s)"""
    safe_state: dict[str, Any] | None
    """the last safe state it was put in: reason, ok, age_s"""
    busy: dict[str, Any] | None
    """the serial call in flight: operation, for_s"""
    polls: int
    """status polls made"""
    errors: int
    """polls that failed"""
    reconnects: int
    """reconnections"""
    safe_states: int
    """safe states applied"""


class DaemonInfo(Reply):
    """``status.daemon``: what this daemon is, for a recording's metadata."""

    version: str
    """stagehil's version"""
    pid: int
    """the service process's pid"""
    config: str | None
    """the config file's path"""
    model: str | None
    """the stage-model file's path, or null"""
    driver: str
    """[driver] name"""
    started_utc: str
    """when it started (ISO 8601, UTC)"""


class RecorderStatus(Reply):
    """``status.recorder``: the daemon's own recorder (docs/safety.md, Recording)."""

    dir: str
    """where it writes"""
    alive: bool
    """its process up and connected"""
    pid: int | None
    """its process"""
    file: str | None
    """the run being recorded, or null"""
    runs: int
    """run files begun since the start"""
    dropped: int
    """batches of a run it had no room for (each a gap in the file)"""
    error: str | None
    """the last thing that went wrong, or null"""


class LastRun(Reply):
    """``status.last_run``: the last completed run (docs/protocol.md, last_run). Its figures
    are ``stagehil.numerics.metrics``' over the run's tracked rows."""

    reference: str | None
    """the reference's name at the start (the REF, or `"binary"`)"""
    controller: str | None
    """the controller's name at the start"""
    k_start: int
    """the run's first cycle (what `start` returned)"""
    k_stop: int | None
    """the stop ramp's first cycle (what `stop` returned); null when no stop was accepted (a fault ended the
    run)"""
    k_end: int
    """the first cycle after the run: the first `idle` cycle after a stop's ramp, or the first `fault` cycle
    (a trip's NaN row, or the cycle after an `estop`)"""
    tracked_samples: int
    """the tracked rows the figures are over"""
    rows_missing: int
    """rows of the tracked span (`k_start <= k < min(k_stop, k_end)`) the publisher could not drain in time
    (as `telemetry.dropped`): not in the figures. `tracked_samples + rows_missing = min(k_stop, k_end) -
    k_start`"""
    end_state: State
    """`idle` or `fault`: the state the run ended in"""
    ended_by: Literal["stop", "fault"]
    """`stop` (it ended in `idle`) or `fault` (a fault ended it, during the run or its stop ramp)"""
    fault_cause: str | None
    """null unless `end_state` is `fault`; then as `status.fault_cause`"""
    mean_abs_error_um: float | None
    """mean of \\|e\\| over the tracked rows, um (null with no tracked row, as every figure)"""
    rms_error_um: float | None
    """root mean square of e, um"""
    max_abs_error_um: float | None
    """maximum of \\|e\\|, um"""
    reference_range_um: float | None
    """max yd - min yd over the tracked rows, um"""
    rms_error_pct: float | None
    """100 `rms_error_um` / `reference_range_um` (null when the range is 0)"""
    ended_utc: str
    """when the daemon completed the run (ISO 8601, UTC, ms)"""


class LearningStatus(Reply):
    """Learning control on the loaded reference (``status.learning``): what it has learned."""

    key: str
    """the learned table's key: the reference's content, the loop rate, the controller and its parameters"""
    frame_periods: int
    """periods of the reference in a frame (the fewest whole periods that are whole loop periods)"""
    frame_samples: int
    """samples in a frame"""
    periods_per_iteration: int
    """periods an iteration takes: the new table blended in, then measured"""
    iteration: int
    """iterations measured so far (over every run of this reference since it was loaded)"""
    table: int
    """the table the loop plays: 0 the one learning started from, one more per iteration"""
    started_from: str
    """`saved` (the table saved for this reference, rate and controller), `none`, or `stale: ...` (why a saved
    one was not used)"""
    restarted: str | None
    """null, or why learning started afresh (the saved table's error far over what it had reached: the stage
    changed)"""
    rms_error_um: float | None
    """the last iteration's RMS measured error over its measured frames; null before the first"""
    best_rms_error_um: float | None
    """the lowest so far"""
    unlearned_rms_error_um: float | None
    """the first iteration's, without a learned table (null when it started from a saved one)"""
    errors_um: list[float]
    """every iteration's RMS error, in order (the last 200)"""
    saved: str | None
    """the file the best table was last written to (beside the stage model), or null"""


class Status(Reply):
    """The ``status`` result: everything a client needs to know of the daemon, built without
    waiting for the loop."""

    state: State
    """`idle`, `running`, `stopping`, `fault` ([States](#states))"""
    controller: ControllerStatus
    """the loop's controller"""
    reference: ReferenceInfo | None
    """the loaded trajectory; null if none is loaded"""
    fault: str | None
    """null, or what latched the fault: what was seen and what to do"""
    fault_cause: str | None
    """null, or the fault's cause: `position_range`, `oscillation`, `following_error`, `sensor_rail`, `estop`,
    `overrun` (of `max_consecutive_overruns`), `error` (a driver error or another failure in a cycle), `amplifier` (the amplifier's serial
    link lost, docs/amplifier.md); the telemetry's `fault_code`"""
    job: JobProgress | None
    """the identification job the loop is playing, or null"""
    job_result: JobResult | None
    """the running or last identification job, or null"""
    loop: LoopStatus
    """the loop's rate and timing statistics"""
    telemetry: TelemetryStatus
    """the telemetry: its endpoint and its schema (every column's name and unit)"""
    auth: AuthStatus
    """the command socket's authentication ([Authentication](#authentication))"""
    limits: Limits
    """the safety range and the request limits"""
    amplifier: AmplifierStatus | None
    """null without `[amplifier]` in the config; else the serial amplifier as the daemon last saw it, without
    waiting for it (every key in docs/amplifier.md)"""
    daemon: DaemonInfo
    """what this daemon is, for a recording's metadata"""
    recorder: RecorderStatus | None
    """null without `[recorder]`; else the daemon's own recorder (docs/safety.md, Recording)"""
    last_run: LastRun | None
    """null until a run has ended; else the last completed run (a run still running or stopping is not
    completed: `last_run` keeps the one before)"""
    builtins: list[str]
    """the built-in REF names `load_reference` generates (`builtin`)"""
    learning: LearningStatus | None = None
    """null, or learning control on the loaded reference (`load_reference` with `learn`)"""

    def run_meta(self) -> dict[str, Any]:
        """The metadata of a daemon run: what a reader of a recording needs to know what was
        run (controller and its parameters, reference, model, config, daemon version and
        start, loop rate). ``stagehil client record`` and the daemon's recorder put it into
        their files. Missing parts are left out, never guessed."""
        meta: dict[str, Any] = {"kind": "daemon", "controller": self.controller.name,
                                "params": dict(self.controller.params)}
        if self.reference is not None:
            meta["reference"] = {"name": self.reference.name, "samples": self.reference.samples,
                                 "dt": self.reference.dt, "duration_s": self.reference.duration_s}
        meta["rate_hz"] = self.loop.rate_hz
        # "version" is the file format's own attribute: the daemon's is "stagehil_version"
        names = {"version": "stagehil_version", "config": "config", "model": "model", "driver": "driver",
                 "started_utc": "daemon_started_utc"}
        for key, name in names.items():
            value = getattr(self.daemon, key)
            if value is not None:
                meta[name] = value
        return meta


class CommandResult(Reply):
    """The result of a command that changes something: the state after it (docs/protocol.md,
    Commands)."""

    state: State
    """the state after the command"""
    fault: str | None
    """null, or what latched the fault"""
    fault_cause: str | None
    """null, or the fault's cause"""
    reference: ReferenceInfo | None
    """the loaded trajectory; null if none"""


class LoadResult(CommandResult):
    """``load_reference``."""

    appended: int
    """samples this request added"""


class StartResult(CommandResult):
    """``start``."""

    k_start: int
    """the run's first cycle"""


class StopResult(CommandResult):
    """``stop``."""

    k_stop: int
    """the stop ramp's first cycle"""


class ControllerResult(CommandResult):
    """``set_controller`` and ``set_params``."""

    controller: ControllerInfo
    """the controller now, its parameters resolved"""


RESULTS: dict[str, type[Reply]] = {
    "status": Status,
    "load_reference": LoadResult,
    "start": StartResult,
    "stop": StopResult,
    "set_controller": ControllerResult,
    "set_params": ControllerResult,
    "estop": CommandResult,
    "reset_fault": CommandResult,
    "identify": Status,
}
"""Command -> the model of its result."""


# ---------------------------------------------------------------------------------------------
# The frames


def _jsonable(obj: Any) -> Any:
    """Plain JSON types: numpy scalars and arrays, paths, pydantic models converted; NaN/inf -> null."""
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return _jsonable(float(obj))
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, Reply):
        return _jsonable(obj.model_dump(mode="python", exclude_unset=True))
    if isinstance(obj, BaseModel):
        return _jsonable(obj.model_dump(mode="json"))
    raise TypeError(f"cannot put a {type(obj).__name__} in a JSON reply: {short(obj)}")


def encode_reply_ok(result: Any = None) -> list[bytes]:
    """``[{"ok": true, "result": result}]``: a reply model (its :meth:`Reply.to_json` keys), or
    plain data. Non-finite floats become null; numpy is unwrapped."""
    if isinstance(result, Reply):  # pydantic's own serialiser: NaN and inf are null (ser_json_inf_nan)
        return [b'{"ok": true, "result": ' + result.model_dump_json(exclude_unset=True).encode() + b"}"]
    return [json.dumps({"ok": True, "result": _jsonable(result)}, allow_nan=False).encode()]


def encode_reply_error(code: str, message: str) -> list[bytes]:
    """``[{"ok": false, "error": {"code": code, "message": message}}]``; ``code`` from
    :data:`~stagehil.wire.errors.ERROR_CODES`."""
    if code not in ERROR_CODES:
        raise ValueError(f"{code!r} is not a protocol error code; use one of {', '.join(ERROR_CODES)}")
    return [json.dumps({"ok": False, "error": {"code": code, "message": str(message)}}).encode()]


def decode_reply(frames: Sequence[Any]) -> dict:
    """The reply as a dict, checked against the protocol (client side).

    Returns ``{"ok": True, "result": ...}`` or ``{"ok": False, "error": {"code", "message"}}``
    exactly as sent. A reply that does not fit raises ProtocolError ``bad_reply``.
    """
    frames = list(frames)
    if len(frames) != 1:
        raise ProtocolError("bad_reply", f"a reply is one frame, got {len(frames)}")
    try:
        doc = json.loads(bytes(memoryview(frames[0])).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError("bad_reply", f"reply is not UTF-8 JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("ok"), bool):
        raise ProtocolError("bad_reply", f'reply must be an object with a boolean "ok", got {short(doc)}')
    if doc["ok"]:
        if "result" not in doc:
            raise ProtocolError("bad_reply", 'an ok reply must have a "result"')
    else:
        err = doc.get("error")
        if not (isinstance(err, dict) and isinstance(err.get("code"), str) and isinstance(err.get("message"), str)):
            raise ProtocolError("bad_reply", f'an error reply must have "error": {{"code", "message"}}, got {short(err)}')
    return doc


def reply_result(frames: Sequence[Any]) -> Any:
    """The ``result`` of an ok reply, as sent (JSON); raises
    :class:`~stagehil.wire.errors.CommandError` (with the code) for an error reply.

    A code this client does not know (a newer daemon) is raised as ``internal`` with the
    original code in the message.
    """
    doc = decode_reply(frames)
    if doc["ok"]:
        return doc["result"]
    code, message = doc["error"]["code"], doc["error"]["message"]
    if code not in ERROR_CODES:
        code, message = "internal", f"[{code}] {message}"
    raise CommandError(code, message)


def parse_result(cmd: str, result: Any) -> Reply:
    """The result of ``cmd`` as its model (:data:`RESULTS`); ProtocolError ``bad_reply``
    naming the key when it does not fit."""
    try:
        return RESULTS[cmd].model_validate(result)
    except pydantic.ValidationError as exc:
        where = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'result'}: {e['msg']}" for e in exc.errors()[:5])
        raise ProtocolError("bad_reply", f"the {cmd} result does not fit the protocol: {where}") from None


# ---------------------------------------------------------------------------------------------
# The reply tables of docs/protocol.md


def _type_text(annotation: Any) -> str:
    """A JSON type for a field's annotation: ``string``, ``number or null``, a link to the
    table of a reply model it holds, ..."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(annotation)
        parts = [_type_text(a) for a in args if a is not type(None)]
        text = " or ".join(dict.fromkeys(parts))
        return text + " or null" if type(None) in args else text
    if origin is Literal:
        return "string"
    if origin in (list, tuple, Sequence):
        (inner,) = typing.get_args(annotation)[:1] or (Any,)
        return "list" if inner is Any else f"list of {_type_text(inner)}"
    if origin in (dict, Mapping):
        return "object"
    if isinstance(annotation, type):
        if issubclass(annotation, Reply):
            return f"[`{annotation.__name__}`](#reply-{annotation.__name__.lower()})"
        if issubclass(annotation, State):
            return "string"
        return {bool: "bool", int: "int", float: "number", str: "string"}.get(annotation, annotation.__name__)
    return "any"


def _contents(field: Any) -> str:
    text = " ".join((field.description or "").split())
    if typing.get_origin(field.annotation) is Literal:
        values = typing.get_args(field.annotation)
        if not all(f"`{v}`" in text for v in values):
            text += " (" + ", ".join(f"`{v}`" for v in values) + ")"
    return text


def reply_table(model: type[Reply]) -> str:
    """The Markdown table of one reply model: key, type, contents."""
    lines = ["| key | type | contents |", "|---|---|---|"]
    for name, field in model.model_fields.items():
        lines.append(f"| `{name}` | {_type_text(field.annotation)} | {_contents(field)} |")
    return "\n".join(lines)


def _models_in(model: type[Reply], seen: dict[type[Reply], None]) -> None:
    """``model`` and every reply model its fields hold, depth first, into ``seen`` (in order)."""
    if model in seen:
        return
    seen[model] = None
    for field in model.model_fields.values():
        stack = [field.annotation]
        while stack:
            annotation = stack.pop(0)
            if isinstance(annotation, type) and issubclass(annotation, Reply):
                _models_in(annotation, seen)
            stack.extend(typing.get_args(annotation))


def reply_tables() -> str:
    """docs/protocol.md's generated part: each command's result model, then every model they
    hold, each with its table."""
    lines = ["| command | result |", "|---|---|"]
    lines += [f"| `{cmd}` | [`{model.__name__}`](#reply-{model.__name__.lower()}) |" for cmd, model in RESULTS.items()]
    seen: dict[type[Reply], None] = {}
    for model in RESULTS.values():
        _models_in(model, seen)
    parts = ["\n".join(lines) + "\n"]
    for model in seen:
        doc = " ".join((model.__doc__ or "").strip().split("\n\n")[0].split())
        parts.append(f"### Reply `{model.__name__}`\n\n{doc}\n\n{reply_table(model)}\n")
    return "\n".join(parts)


GENERATED_BEGIN = ("<!-- The reply tables below are generated from stagehil/wire/replies.py "
                   "(python -m stagehil.wire.replies docs/protocol.md); edit the models, not the tables. -->")
GENERATED_END = "<!-- End of the generated reply tables. -->"


def generated_part(text: str) -> str:
    """What lies between the generated part's markers of ``text`` (docs/protocol.md)."""
    try:
        return text.split(GENERATED_BEGIN + "\n\n", 1)[1].split("\n" + GENERATED_END, 1)[0]
    except IndexError:
        raise ValueError("no generated reply tables in the text: their markers are missing") from None


def with_generated_part(text: str) -> str:
    """``text`` with its generated part replaced by :func:`reply_tables`."""
    old = generated_part(text)
    return text.replace(GENERATED_BEGIN + "\n\n" + old + "\n" + GENERATED_END,
                        GENERATED_BEGIN + "\n\n" + reply_tables() + "\n" + GENERATED_END, 1)


if __name__ == "__main__":  # python -m stagehil.wire.replies docs/protocol.md: rewrite its generated part
    import sys
    from pathlib import Path

    for name in sys.argv[1:]:
        doc = Path(name)
        doc.write_text(with_generated_part(doc.read_text()))
