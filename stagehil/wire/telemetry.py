"""Telemetry framing, sans-I/O: the one place that knows where a column sits in a row.

Topic ``tel``: ``[b"tel", header_json, payload]``, the payload ``n`` rows of ``len(fields)``
little-endian float64, row-major (docs/protocol.md, Telemetry). :func:`encode_telemetry` makes
the frames of one batch; :func:`decode_telemetry` turns them back into a :class:`Batch`: its
:class:`TelemetryHeader` and its rows, read **by name** (``batch["y_um"]``), never by
position, since the columns change with the controller (and with the axes). :class:`Rows` is
the same named access for rows a client has kept or stacked. Gaps between batches:
:func:`gap_between`, :func:`batches_missed`.

Topic ``tel.json``: ``[b"tel.json", object_json]``, one decimated row per message, for
generic plotters (:func:`encode_telemetry_json` / :func:`decode_telemetry_json`).
:func:`encode_batch`: both, for one batch, as a publisher sends them.

The schema, every column's name and unit, is ``status.telemetry.columns``
(:class:`~stagehil.wire.replies.Column`). Nothing is ever pickled.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from stagehil.errors import ParameterError
from stagehil.wire.errors import ProtocolError, short

TELEMETRY_ENDPOINT = "tcp://127.0.0.1:5555"
"""Default bind address of the telemetry socket (PUB); ``[telemetry] pub`` in the config."""

TOPIC_TEL = b"tel"
"""Binary telemetry batches: ``[b"tel", header, payload]``."""

TOPIC_TEL_JSON = b"tel.json"
"""Decimated JSON rows: ``[b"tel.json", object]``. Note that a ZeroMQ subscription is a
prefix match, so subscribing to ``b"tel"`` also delivers ``tel.json``: check frame 0."""

DTYPE = "<f8"
"""The only array encoding on the wire: little-endian IEEE-754 float64."""

INTEGER_FIELDS = frozenset({"k", "fault_code"})
"""Columns that hold integers (as float64 on the wire, exact up to 2^53)."""


def _check_fields(fields: Sequence[str]) -> tuple[str, ...]:
    fields = tuple(fields)
    if not fields or not all(isinstance(f, str) and f for f in fields):
        raise ParameterError(f"fields must be a non-empty list of non-empty names, got {list(fields)!r}")
    if len(set(fields)) != len(fields):
        dup = sorted({f for f in fields if fields.count(f) > 1})
        raise ParameterError(f"fields must be unique; repeated: {dup}")
    return fields


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


# ---------------------------------------------------------------------------------------------
# Rows by name


class Rows:
    """Telemetry rows with named columns: ``rows["y_um"]`` is the ``y_um`` column (a view).

    Parameters
    ----------
    fields : sequence of str
        The column names, unique, in the order of ``array``'s columns (none: no rows known yet).
    array : numpy.ndarray
        ``(n, len(fields))`` float64.

    Every client of the telemetry reads columns through this (or :class:`Batch`, which is
    one), so a column is found by its name wherever it sits.
    """

    __slots__ = ("fields", "array", "_index")

    def __init__(self, fields: Sequence[str], array: np.ndarray):
        self.fields = tuple(fields)
        if len(set(self.fields)) != len(self.fields):
            raise ParameterError(f"fields must be unique, got {list(self.fields)}")
        array = np.asarray(array, dtype=np.float64)
        if array.ndim != 2 or array.shape[1] != len(self.fields):
            raise ParameterError(f"rows must have shape (n, {len(self.fields)}) for fields {list(self.fields)}, "
                                 f"got {array.shape}")
        self.array = array
        self._index = {name: i for i, name in enumerate(self.fields)}

    @classmethod
    def empty(cls, fields: Sequence[str]) -> "Rows":
        """No rows, these columns."""
        return cls(fields, np.empty((0, len(tuple(fields)))))

    def __len__(self) -> int:
        return self.array.shape[0]

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __getitem__(self, name: str) -> np.ndarray:
        """The column ``name`` (a view into the rows, ``(n,)``); ``KeyError`` naming the columns there are."""
        try:
            return self.array[:, self._index[name]]
        except KeyError:
            raise KeyError(f"no telemetry column {name!r}; the columns are {list(self.fields)}") from None

    def select(self, names: Iterable[str]) -> "Rows":
        """A copy of the columns ``names``, in that order (``KeyError`` for one not there)."""
        names = tuple(names)
        missing = [n for n in names if n not in self._index]
        if missing:
            raise KeyError(f"no telemetry column {missing[0]!r}; the columns are {list(self.fields)}")
        return Rows(names, self.array[:, [self._index[n] for n in names]])

    def where(self, keep: np.ndarray | slice) -> "Rows":
        """The rows ``keep`` selects (a boolean mask, indices or a slice), same columns."""
        return Rows(self.fields, self.array[keep])

    def last(self, n: int) -> "Rows":
        """The last ``n`` rows (all of them when there are fewer)."""
        return self.where(slice(max(0, len(self) - int(n)), None))

    def row(self, i: int) -> dict[str, float]:
        """Row ``i`` as ``{name: value}``."""
        return dict(zip(self.fields, self.array[i].tolist()))

    @staticmethod
    def concat(parts: Sequence["Rows"], fields: Sequence[str] | None = None) -> "Rows":
        """The rows of ``parts`` one after the other; they must have the same columns
        (``fields``: the columns of an empty result)."""
        parts = list(parts)
        if not parts:
            if fields is None:
                raise ParameterError("concat of no rows needs the fields of the result")
            return Rows.empty(fields)
        first = parts[0].fields
        for p in parts[1:]:
            if p.fields != first:
                raise ParameterError(f"rows with other columns cannot be stacked: {list(first)} and {list(p.fields)}")
        return Rows(first, np.concatenate([p.array for p in parts]) if len(parts) > 1 else parts[0].array)


# ---------------------------------------------------------------------------------------------
# One batch


@dataclass(frozen=True)
class TelemetryHeader:
    """The header of one ``tel`` batch (docs/protocol.md, Topic ``tel``).

    ``seq`` batch counter (+1 per batch, from 0 at the daemon's start); ``k0`` cycle index of
    row 0; ``n`` rows; ``dt`` loop period (s); ``t0`` time of row 0 (s, ``k0 dt``); ``fields``
    the column names; ``dtype`` always ``"<f8"``.
    """

    seq: int
    k0: int
    n: int
    dt: float
    t0: float
    fields: tuple[str, ...]
    dtype: str = DTYPE

    KEYS = ("seq", "k0", "n", "dt", "t0", "fields", "dtype")

    @property
    def k_end(self) -> int:
        """The cycle after the batch's last row, ``k0 + n``."""
        return self.k0 + self.n

    def to_json(self) -> bytes:
        return json.dumps({"seq": self.seq, "k0": self.k0, "n": self.n, "dt": self.dt, "t0": self.t0,
                           "fields": list(self.fields), "dtype": self.dtype}).encode()

    @classmethod
    def from_json(cls, frame: Any) -> "TelemetryHeader":
        """The header of a received frame; ProtocolError ``bad_telemetry`` for anything malformed."""
        try:
            doc = json.loads(bytes(memoryview(frame)).decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ProtocolError("bad_telemetry", f"header is not UTF-8 JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise ProtocolError("bad_telemetry", f"header must be a JSON object, got {short(doc)}")
        missing = [k for k in cls.KEYS if k not in doc]
        if missing:
            raise ProtocolError("bad_telemetry", f"header lacks {missing}")
        if doc["dtype"] != DTYPE:
            raise ProtocolError("bad_telemetry", f"dtype {doc['dtype']!r} is not supported; only {DTYPE!r}")
        fields = doc["fields"]
        ok = (_is_int(doc["n"]) and doc["n"] >= 0 and _is_int(doc["seq"]) and _is_int(doc["k0"])
              and isinstance(fields, list) and fields and all(isinstance(f, str) for f in fields)
              and isinstance(doc["dt"], (int, float)) and isinstance(doc["t0"], (int, float)))
        if not ok:
            raise ProtocolError("bad_telemetry", f"header has a malformed seq, k0, n, dt, t0 or fields: {short(doc, 200)}")
        return cls(seq=doc["seq"], k0=doc["k0"], n=doc["n"], dt=float(doc["dt"]), t0=float(doc["t0"]),
                   fields=tuple(fields))


class Batch(Rows):
    """One received ``tel`` batch: its :class:`TelemetryHeader` and its rows by name.

    The rows are a read-only view of the received payload (no copy): copy what is kept
    beyond the frame's life (``Rows.select`` and ``Rows.where`` copy).
    """

    __slots__ = ("header",)

    def __init__(self, header: TelemetryHeader, array: np.ndarray):
        super().__init__(header.fields, array)
        self.header = header


def encode_telemetry(seq: int, k0: int, dt: float, t0: float, fields: Sequence[str], rows: np.ndarray) -> list:
    """Frames of one telemetry batch: ``[b"tel", header_json, payload]``.

    Parameters
    ----------
    seq : int
        Batch counter, >= 0, +1 per batch published.
    k0 : int
        Cycle index of the first row, >= 0.
    dt : float
        Loop period (s), > 0.
    t0 : float
        Time of the first row (s), on the loop's clock (the first row's ``t``, ``k0 * dt``).
    fields : sequence of str
        Column names, unique (``t, k, yd_um, y_um, e_um, u_v, ao_v`` and the controller's).
    rows : numpy.ndarray
        ``(n, len(fields))`` values, n >= 0.

    Returns
    -------
    list
        ``[b"tel", header, payload]``: the payload is the rows row-major as little-endian
        float64, a memoryview of ``rows`` itself when it already is C-contiguous
        little-endian float64 (zero copy: do not modify ``rows`` until the frames are sent).

    Raises
    ------
    ParameterError
        A header value out of range, or ``rows`` not of shape ``(n, len(fields))``.
    """
    fields = _check_fields(fields)
    if not (_is_int(seq) and seq >= 0):
        raise ParameterError(f"seq must be an integer >= 0, got {seq!r}")
    if not (_is_int(k0) and k0 >= 0):
        raise ParameterError(f"k0 must be an integer >= 0, got {k0!r}")
    try:
        dt, t0 = float(dt), float(t0)
    except (TypeError, ValueError):
        raise ParameterError(f"dt and t0 must be real numbers, got {dt!r}, {t0!r}") from None
    if not (math.isfinite(dt) and dt > 0):
        raise ParameterError(f"dt must be a finite period > 0 s, got {dt!r}")
    if not math.isfinite(t0):
        raise ParameterError(f"t0 must be finite, got {t0!r}")
    rows = np.asarray(rows)
    if rows.ndim != 2 or rows.shape[1] != len(fields):
        raise ParameterError(f"rows must have shape (n, {len(fields)}) for fields {list(fields)}, got {rows.shape}")
    rows = np.ascontiguousarray(rows, dtype=DTYPE)  # no copy if it already is
    header = TelemetryHeader(seq=int(seq), k0=int(k0), n=int(rows.shape[0]), dt=dt, t0=t0, fields=fields)
    payload = memoryview(rows).cast("B") if rows.size else b""
    return [TOPIC_TEL, header.to_json(), payload]


def decode_telemetry(frames: Sequence[Any]) -> Batch:
    """The :class:`Batch` of one ``tel`` message (its rows a read-only view of the payload).

    Raises ProtocolError ``bad_telemetry`` for anything that does not fit the layout.
    """
    frames = list(frames)
    if len(frames) != 3:
        raise ProtocolError("bad_telemetry", f"a tel message has 3 frames [topic, header, payload], got {len(frames)}")
    topic = bytes(memoryview(frames[0]))
    if topic != TOPIC_TEL:
        raise ProtocolError("bad_telemetry", f"topic is {topic!r}, not {TOPIC_TEL!r}")
    header = TelemetryHeader.from_json(frames[1])
    try:
        size = memoryview(frames[2]).nbytes
    except TypeError:
        raise ProtocolError("bad_telemetry", f"the payload must be bytes-like, got {type(frames[2]).__name__}") from None
    want = header.n * len(header.fields) * 8
    if size != want:
        raise ProtocolError("bad_telemetry", f"payload is {size} bytes; n={header.n} rows x {len(header.fields)} "
                                             f"fields x 8 bytes is {want}")
    if len(set(header.fields)) != len(header.fields):
        raise ProtocolError("bad_telemetry", f"header repeats a field: {list(header.fields)}")
    rows = np.frombuffer(frames[2], dtype=DTYPE).reshape(header.n, len(header.fields))
    return Batch(header, rows)


def batches_missed(prev: TelemetryHeader, header: TelemetryHeader) -> int:
    """Batches lost between two consecutive received ``tel`` messages: ``seq - prev.seq - 1``.

    Raises ProtocolError ``bad_telemetry`` if ``seq`` did not increase (the publisher
    restarted: start over from ``header``).
    """
    gap = header.seq - prev.seq - 1
    if gap < 0:
        raise ProtocolError(
            "bad_telemetry",
            f"seq went from {prev.seq} to {header.seq}: the publisher restarted; resynchronise on this batch",
        )
    return gap


def gap_between(prev: TelemetryHeader, header: TelemetryHeader) -> int:
    """Rows (loop cycles) missing between two consecutive received ``tel`` batches.

    .. math::  \\mathrm{gap} = k_0 - (k_{0,\\mathrm{prev}} + n_\\mathrm{prev})

    0 when the batches are contiguous. It counts rows lost anywhere: batches dropped on the
    way (``seq`` also jumps, see :func:`batches_missed`) and rows the publisher could not
    drain from the loop's ring in time (``seq`` contiguous, ``k0`` jumps).

    Raises ProtocolError ``bad_telemetry`` if ``seq`` did not increase or ``k0`` went back
    (the daemon restarted: start over from ``header``).
    """
    batches_missed(prev, header)
    gap = header.k0 - prev.k_end
    if gap < 0:
        raise ProtocolError(
            "bad_telemetry",
            f"k0={header.k0} is before the end of the previous batch (k0={prev.k0}, n={prev.n}): the daemon "
            "restarted; resynchronise on this batch",
        )
    return gap


# ---------------------------------------------------------------------------------------------
# tel.json


def encode_telemetry_json(fields: Sequence[str], rows: np.ndarray, decimate: int) -> list[list[bytes]]:
    """Decimated rows as ``tel.json`` messages, ONE row per message: ``[[b"tel.json", object], ...]``.

    Each object maps every field to its value, ``{"t": 0.0123, "k": 123, "y_um": 12.3, ...}``
    (``k`` as an integer, NaN/inf as null). One object per
    message because that is what a generic subscriber parses as one sample: PlotJuggler's JSON
    parser reads the timestamp field (``t``) only at the top level of a message and turns
    arrays into indexed series.

    Rows are kept where ``k % decimate == 0`` when there is a ``k`` field, so decimation is
    regular across batches of any size; without ``k``, every ``decimate``-th row of ``rows``.

    Parameters
    ----------
    fields : sequence of str
        Column names; must include ``t``.
    rows : numpy.ndarray
        ``(n, len(fields))`` values.
    decimate : int
        Keep one cycle in ``decimate`` (>= 1), e.g. ``round(rate_hz / json_hz)``.
    """
    fields = _check_fields(fields)
    if "t" not in fields:
        raise ParameterError(f"fields must include 't' (the timestamp plotters use), got {list(fields)}")
    if not (_is_int(decimate) and decimate >= 1):
        raise ParameterError(f"decimate must be an integer >= 1, got {decimate!r}")
    table = Rows(fields, rows)
    if "k" in table:
        k = table["k"]
        kept = table.where(np.isfinite(k) & (np.fmod(k, decimate) == 0))
    else:
        kept = table.where(slice(None, None, decimate))
    out = []
    for row in kept.array.tolist():
        obj = {f: (v if math.isfinite(v) else None) for f, v in zip(fields, row)}
        if obj.get("k") is not None:
            obj["k"] = int(obj["k"])
        out.append([TOPIC_TEL_JSON, json.dumps(obj, allow_nan=False).encode()])
    return out


def encode_batch(seq: int, k0: int, dt: float, fields: Sequence[str], rows: np.ndarray, *, json_decimate: int) -> list[list]:
    """Every message one drained batch of rows makes, in the order a publisher sends them:
    the ``tel`` batch (:func:`encode_telemetry`, ``t0 = k0 * dt``), then its decimated
    ``tel.json`` rows (:func:`encode_telemetry_json`). The daemon's publisher sends exactly
    this, and so does ``stagehil bench loop``'s, so that the bench measures the same work."""
    return [encode_telemetry(seq, k0, dt, k0 * dt, fields, rows), *encode_telemetry_json(fields, rows, json_decimate)]


def decode_telemetry_json(frames: Sequence[Any]) -> dict:
    """The row object of one ``tel.json`` message; ProtocolError ``bad_telemetry`` if malformed."""
    frames = list(frames)
    if len(frames) != 2 or bytes(memoryview(frames[0])) != TOPIC_TEL_JSON:
        raise ProtocolError("bad_telemetry", 'a tel.json message is 2 frames [b"tel.json", object]')
    try:
        obj = json.loads(bytes(memoryview(frames[1])).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError("bad_telemetry", f"tel.json payload is not UTF-8 JSON ({exc})") from None
    if not isinstance(obj, dict) or "t" not in obj:
        raise ProtocolError("bad_telemetry", f'tel.json payload must be an object with "t", got {short(obj)}')
    return obj
