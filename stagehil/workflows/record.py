"""Recordings of closed-loop runs: one HDF5 file per run, readable while it is being written.

``stagehil simulate --record FILE`` writes this format, and so do ``stagehil client record
FILE`` (the telemetry a client received from a running daemon) and the daemon's own recorder
(``[recorder]``: one file per run), both through :class:`StreamRecorder`. It needs only h5py
to read, in any language that has an HDF5 library.

File layout
-----------
``/gaps``
    (n, 2) int64: ``(k, rows)`` for each stretch of cycles the recorder never received (a
    telemetry gap: ``rows`` cycles from cycle ``k`` on are missing from ``/signals``). Empty
    when nothing was lost. Older files have no ``/gaps``.
``/signals``
    1-D dataset, one element per loop cycle, with a compound dtype of float64 fields, one
    per signal name: ``t`` (s), ``k`` (cycle index), ``yd_um``, ``y_um``, ``e_um``, ``u_v``,
    ``ao_v`` and the controller's own values (``f0_hat``, ``g0_hat``, ``sigma``, ...); see
    "Units and names" in the design notes. Chunked (``chunk_rows`` rows per chunk) and
    resizable (``maxshape=(None,)``). Rows not yet written read as NaN (the fill value).
File attributes
    ``format = "stagehil.recording"``, ``version = 1``, ``fields`` (the field names, in
    column order), ``meta`` (a JSON object as a string: controller, reference, rate_hz,
    config, results, ...; NaN and inf are stored as ``null`` so any JSON parser reads it) and
    ``created`` (ISO 8601 time, UTC).

Reading
-------
With numpy (a structured array; ``data["y_um"]`` is one signal)::

    data = h5py.File(path, "r")["signals"][:]

With pandas (one column per field)::

    df = pd.DataFrame(h5py.File(path, "r")["signals"][:])

or, with the metadata and format checks, ``data, meta = stagehil.workflows.record.read_recording(path)``.
For a recording too large for memory, slice the dataset instead of reading it whole
(``ds[i0:i1]``, or one field: ``ds["y_um"]``); ``open_recording`` opens and checks it.

While a recorder still has the file open, the plain ``h5py.File(path, "r")`` is refused
("file is already open for write"): open it with ``h5py.File(path, "r", swmr=True)``, which
``read_recording`` and ``open_recording`` do. A reader sees every row appended before it
opened the file; to follow a live recording keep the file open and call
``ds.refresh()`` before looking at ``ds.shape`` again.

Writing
-------
``Recorder`` creates (or truncates) the file at its final path, writes the attributes and
an empty ``/signals``, and switches to HDF5's single-writer/multiple-reader (SWMR) mode.
Each ``append`` extends the dataset and flushes, so readers and a crash see every row
appended so far, in a file that stays consistent (SWMR's guarantee). There is no temporary
file and rename: a live recording must be visible under its name. A recording whose writer
died is still readable through ``read_recording``; plain h5py refuses it until
``h5clear -s FILE`` clears the "open for write" flag.

``update_meta`` rewrites the ``meta`` attribute in place (final results at the end of a
run). Readers that opened the file before see the old ``meta`` until they reopen it.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from stagehil.errors import StagehilError
from stagehil.wire.telemetry import Batch

RECORDING_FORMAT = "stagehil.recording"
RECORDING_VERSION = 1
SIGNALS = "signals"
GAPS = "gaps"
# Names the file keeps as attributes of its own; ``read_recording`` adds them to meta.
RESERVED_META_KEYS = frozenset({"format", "version", "fields", "created"})


class RecordingError(StagehilError, ValueError):
    """A recording cannot be written or read: bad rows, bad metadata, or not a recording file."""


class RecordingExistsError(RecordingError, FileExistsError):
    """The recording's file exists and was not to be replaced."""


def refuse_existing(path: str | os.PathLike, *, overwrite: bool) -> None:
    """``RecordingExistsError`` when ``path`` exists and is not to be replaced: ``Recorder``'s
    own check, for a caller that checks before long work rather than after it."""
    if not overwrite and Path(path).exists():
        raise RecordingExistsError(f"{path} exists; give another file name, or --force to replace it")


def _now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _check_fields(fields: Sequence[str]) -> list[str]:
    if isinstance(fields, str):
        raise RecordingError(
            f"fields must be a sequence of names such as ['t', 'y_um'], got the string {fields!r}"
        )
    try:
        names = list(fields)
    except TypeError:
        raise RecordingError(f"fields must be a sequence of signal names, got {fields!r}") from None
    if not names:
        raise RecordingError("fields is empty; name at least one signal, for example ['t', 'y_um']")
    for name in names:
        if not isinstance(name, str) or not name:
            raise RecordingError(f"every field name must be a non-empty string, got {name!r} in {names}")
    dupes = sorted({n for n in names if names.count(n) > 1})
    if dupes:
        raise RecordingError(f"field names must be unique; repeated: {dupes}")
    return names


def _json_value(value: Any, where: str) -> Any:
    """``value`` as plain JSON types; non-finite floats become None. ``where`` names the key."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)) and not isinstance(value, np.bool_):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        x = float(value)
        return x if math.isfinite(x) else None
    if isinstance(value, Mapping):
        return {str(k): _json_value(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return [_json_value(v, f"{where}[{i}]") for i, v in enumerate(value.tolist())]
    if isinstance(value, (list, tuple)):
        return [_json_value(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (_dt.datetime, _dt.date)):
        return value.isoformat()
    raise RecordingError(
        f"meta value {where} is a {type(value).__name__}, which JSON cannot hold; "
        "convert it to a number, string, list or dict"
    )


def _check_meta(items: Mapping[str, Any]) -> dict[str, Any]:
    reserved = sorted(RESERVED_META_KEYS.intersection(items))
    if reserved:
        raise RecordingError(
            f"meta keys {reserved} are reserved (the file keeps them as attributes of its own); "
            "rename them"
        )
    return {str(k): _json_value(v, str(k)) for k, v in items.items()}


class Recorder:
    """Write one recording: a growing table of float64 signals plus JSON metadata.

    Parameters
    ----------
    path : str or os.PathLike
        The file to write (conventionally ``.h5``). Missing parent directories are created.
    overwrite : bool
        Replace an existing file (default); False refuses it with a ``RecordingExistsError``
        and leaves it as it was (what the command line does without ``--force``).
    fields : sequence of str
        Signal names, in the column order of the rows given to ``append``; unique.
    meta : dict, optional
        Run metadata (controller, reference, rate_hz, config, ...). Must be JSON-able
        (numpy scalars and arrays, paths and datetimes are converted). The keys
        ``format``, ``version``, ``fields`` and ``created`` are reserved.
    chunk_rows : int
        Rows per HDF5 chunk (the unit of I/O and compression-free growth), >= 1.

    Examples
    --------
    >>> with Recorder("run.h5", ["t", "y_um"], meta={"controller": "pid"}) as rec:  # doctest: +SKIP
    ...     rec.append(np.column_stack([t, y]))
    ...     rec.update_meta(results={"rms_error_um": 0.01})
    """

    def __init__(
        self,
        path: str | os.PathLike,
        fields: Sequence[str],
        *,
        meta: dict | None = None,
        chunk_rows: int = 4096,
        overwrite: bool = True,
    ):
        self.fields = _check_fields(fields)
        if isinstance(chunk_rows, bool) or not isinstance(chunk_rows, (int, np.integer)) or chunk_rows < 1:
            raise RecordingError(f"chunk_rows must be an integer >= 1, got {chunk_rows!r}")
        self._meta = _check_meta(meta or {})
        self.path = Path(path)
        self.dtype = np.dtype([(name, "<f8") for name in self.fields])
        refuse_existing(self.path, overwrite=overwrite)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"cannot create the directory {self.path.parent} for the recording: {exc}") from None
        try:
            f = h5py.File(self.path, "w", libver="latest")
        except OSError as exc:
            raise RecordingError(
                f"cannot create {self.path}: {exc}. Check the path is writable and that no other "
                "process (a recorder, or a reader) holds the file open"
            ) from None
        try:
            fill = np.array(tuple([np.nan] * len(self.fields)), dtype=self.dtype)
            self._ds = f.create_dataset(
                SIGNALS,
                shape=(0,),
                maxshape=(None,),
                chunks=(int(chunk_rows),),
                dtype=self.dtype,
                fillvalue=fill,
            )
            self._gaps = f.create_dataset(GAPS, shape=(0, 2), maxshape=(None, 2), chunks=(256, 2), dtype="<i8")
            f.attrs["format"] = RECORDING_FORMAT
            f.attrs["version"] = RECORDING_VERSION
            f.attrs["fields"] = self.fields
            f.attrs["created"] = _now_utc()
            f.attrs["meta"] = json.dumps(self._meta, allow_nan=False)
            # From here on no object or attribute may be created: only data and values change.
            f.swmr_mode = True
            f.flush()
        except BaseException:
            f.close()
            raise
        self._file: h5py.File | None = f

    def __repr__(self) -> str:
        state = "closed" if self._file is None else f"{self.rows} rows"
        return f"Recorder({str(self.path)!r}, fields={self.fields}, {state})"

    @property
    def closed(self) -> bool:
        return self._file is None

    @property
    def rows(self) -> int:
        """Rows appended so far."""
        if self._file is None:
            raise RecordingError(f"the recorder for {self.path} is closed")
        return int(self._ds.shape[0])

    @property
    def meta(self) -> dict[str, Any]:
        """A copy of the metadata as stored (JSON types)."""
        return json.loads(json.dumps(self._meta))

    def _open_file(self) -> h5py.File:
        if self._file is None:
            raise RecordingError(f"the recorder for {self.path} is closed; open a new Recorder to write again")
        return self._file

    def _as_rows(self, rows) -> np.ndarray:
        """``rows`` as a C-contiguous float64 (n, len(fields)) array, or a RecordingError."""
        ncol = len(self.fields)
        arr = np.asarray(rows)
        if arr.dtype.names is not None:
            missing = [f for f in self.fields if f not in arr.dtype.names]
            if missing:
                raise RecordingError(
                    f"structured rows lack the fields {missing}; this recording has columns {self.fields}"
                )
            arr = np.column_stack([np.asarray(arr[f]).ravel() for f in self.fields]) if arr.size else np.empty((0, ncol))
        if arr.dtype.kind not in "fiu":
            raise RecordingError(
                f"rows must be real numbers (float64), got dtype {arr.dtype}; "
                f"pass an (n, {ncol}) float array with columns {self.fields}"
            )
        if arr.ndim == 1 and arr.shape[0] == ncol:
            arr = arr.reshape(1, ncol)
        if arr.ndim != 2 or arr.shape[1] != ncol:
            raise RecordingError(
                f"rows must have shape (n, {ncol}), one column per field {self.fields}, got shape {arr.shape}"
            )
        return np.ascontiguousarray(arr, dtype="<f8")

    def append(self, rows: np.ndarray) -> None:
        """Append rows and flush them to the file, so readers and a crash see them.

        Parameters
        ----------
        rows : array (n, len(fields))
            One row per cycle, columns in the order of ``fields``. Float64 (integer and
            narrower float arrays are converted exactly); one row may be given as a 1-D
            array, and a structured array with the same field names is accepted. NaN and
            inf are recorded as they are: a recording records what happened.
        """
        f = self._open_file()
        arr = self._as_rows(rows)
        n = arr.shape[0]
        if n == 0:
            return
        ds = self._ds
        n0 = ds.shape[0]
        ds.resize((n0 + n,))
        ds[n0:] = arr.view(self.dtype).reshape(n)
        ds.flush()
        f.flush()

    def add_gap(self, k: int, rows: int) -> None:
        """Record that ``rows`` cycles from cycle ``k`` on never arrived (flushed now)."""
        f = self._open_file()
        if rows <= 0:
            return
        ds = self._gaps
        n0 = ds.shape[0]
        ds.resize((n0 + 1, 2))
        ds[n0] = (int(k), int(rows))
        ds.flush()
        f.flush()

    def update_meta(self, **items: Any) -> None:
        """Merge ``items`` into the metadata (top level) and rewrite it in the file now.

        For example ``update_meta(results={...}, settle_s=0.5)`` at the end of a run.
        Same rules as the ``meta`` argument of the constructor.
        """
        f = self._open_file()
        self._meta.update(_check_meta(items))
        # modify() writes the existing attribute in place (no attribute is created or
        # deleted, which a SWMR writer must not do).
        f.attrs.modify("meta", json.dumps(self._meta, allow_nan=False))
        f.flush()

    def close(self) -> None:
        """Flush and close the file; calling it again does nothing."""
        f, self._file = self._file, None
        if f is not None:
            f.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def open_recording(path: str | os.PathLike) -> h5py.File:
    """Open a recording read-only (SWMR, so it may still be being written) and check its format.

    Returns the open ``h5py.File``; the caller closes it (use it as a context manager).
    ``file["signals"]`` is the dataset, ``json.loads(file.attrs["meta"])`` the metadata.

    Raises
    ------
    RecordingError
        The file is missing, not HDF5, or not a stagehil recording of a version this
        stagehil can read.
    """
    path = Path(path)
    if not path.is_file():
        hint = "" if path.parent.is_dir() else f" (the directory {path.parent} does not exist either)"
        raise RecordingError(f"{path}: no such recording{hint}; record one with `stagehil simulate --record FILE`")
    try:
        f = h5py.File(path, "r", swmr=True)
    except OSError:
        try:  # files in older HDF5 formats cannot be opened for SWMR reading
            f = h5py.File(path, "r")
        except OSError as exc:
            raise RecordingError(f"{path}: not a readable HDF5 file ({exc}); is it a stagehil recording?") from None
    try:
        _check_format(f, path)
    except BaseException:
        f.close()
        raise
    return f


def _attr_str(value: Any) -> Any:
    return value.decode() if isinstance(value, bytes) else value


def _check_format(f: h5py.File, path: Path) -> None:
    fmt = _attr_str(f.attrs.get("format"))
    if fmt != RECORDING_FORMAT:
        found = "no format attribute" if fmt is None else f"format {fmt!r}"
        raise RecordingError(
            f"{path}: not a stagehil recording ({found}, expected {RECORDING_FORMAT!r}); "
            "recordings are written by stagehil.workflows.record.Recorder"
        )
    version = f.attrs.get("version")
    if version is None or int(version) > RECORDING_VERSION:
        raise RecordingError(
            f"{path}: recording version {version!r} is not one this stagehil reads "
            f"(up to {RECORDING_VERSION}); upgrade stagehil"
        )
    ds = f.get(SIGNALS)
    if not isinstance(ds, h5py.Dataset) or ds.dtype.names is None or ds.ndim != 1:
        raise RecordingError(f"{path}: a stagehil recording needs a 1-D compound dataset /{SIGNALS}; the file is damaged")


def recording_meta(f: h5py.File) -> dict[str, Any]:
    """The metadata of an open recording, with ``fields``, ``created`` and ``version`` added."""
    try:
        meta = json.loads(_attr_str(f.attrs.get("meta", "{}")))
    except (json.JSONDecodeError, TypeError) as exc:
        raise RecordingError(f"{f.filename}: the meta attribute is not JSON ({exc}); the file is damaged") from None
    if not isinstance(meta, dict):
        raise RecordingError(f"{f.filename}: the meta attribute is not a JSON object; the file is damaged")
    meta["fields"] = list(f[SIGNALS].dtype.names)
    meta["gaps"] = [[int(k), int(n)] for k, n in f[GAPS][:]] if GAPS in f else []
    meta["created"] = _attr_str(f.attrs.get("created"))
    meta["version"] = int(f.attrs["version"])
    return meta


def read_recording(path: str | os.PathLike) -> tuple[np.ndarray, dict[str, Any]]:
    """Read a whole recording (also one still being written: the rows appended so far).

    Returns
    -------
    data : structured ndarray (n,)
        One float64 field per signal, e.g. ``data["t"]``, ``data["y_um"]``.
    meta : dict
        The run metadata, plus ``fields`` (list of names in column order), ``created``
        (ISO UTC) and ``version`` from the file's attributes, and ``gaps`` (``[k, rows]``
        for each stretch of cycles that never arrived).

    Raises
    ------
    RecordingError
        Missing file, not HDF5, or not a stagehil recording.
    """
    with open_recording(path) as f:
        meta = recording_meta(f)
        data = f[SIGNALS][:]
    return data, meta


# -- telemetry as it arrives ---------------------------------------------------------------

STREAM_FLUSH_S = 0.25  # rows reach the file (and a reader, and a crash) at least this often


class StreamRecorder:
    """Telemetry batches, as they arrive, into one recording: the one writer of
    ``stagehil client record`` and of the daemon's own recorder (``[recorder]``).

    The file is created at the first batch (its fields name the columns), with ``meta`` plus
    ``dt``, ``k_first`` and ``started_utc``. Rows are buffered and appended at least every
    ``flush_s`` (:meth:`tick` flushes a due buffer while no batch comes), so a reader, and a
    file whose writer was killed, holds every row up to the last flush. A gap in ``k0``
    flushes what came before it and is written into ``/gaps``: never skipped silently.

    Parameters
    ----------
    path : str or os.PathLike
        The file.
    meta : dict
        Run metadata (``Status.run_meta()`` of the daemon's status, plus what the caller knows).
    overwrite : bool
        Replace an existing file; False refuses it (``RecordingExistsError``) at the first batch.
    flush_s : float
        The longest a row waits in memory, s.
    """

    def __init__(self, path: str | os.PathLike, meta: Mapping[str, Any] | None = None, *, overwrite: bool = False,
                 flush_s: float = STREAM_FLUSH_S):
        import time

        self.path = Path(path)
        self.meta = dict(meta or {})
        self.overwrite = overwrite
        self.flush_s = float(flush_s)
        self._clock = time.monotonic
        self.recorder: Recorder | None = None
        self.fields: list[str] | None = None
        self.rows_received = 0  # taken by add(); rows_written of them are in the file
        self.rows_written = 0
        self.missed_rows = 0
        self.k_next: int | None = None  # the cycle the next row should have
        self._buf: list[np.ndarray] = []
        self._last_flush = self._clock()

    @property
    def started(self) -> bool:
        """Whether the file exists yet (a first batch came)."""
        return self.recorder is not None

    def add(self, batch: Batch, gap: int = 0) -> bool:
        """Take one batch (:func:`stagehil.wire.telemetry.decode_telemetry`'s; ``gap`` the rows
        missing before it, :func:`~stagehil.wire.telemetry.gap_between`). Returns False, taking
        nothing, when its fields differ from the file's (the controller changed: a new
        recording is needed)."""
        header = batch.header
        if self.recorder is None:
            self.fields = list(header.fields)
            self.recorder = Recorder(self.path, self.fields, overwrite=self.overwrite, meta={
                **self.meta, "dt": header.dt, "k_first": header.k0, "started_utc": _now_utc()})
        elif list(header.fields) != self.fields:
            return False
        if gap > 0:
            self.flush()
            self.recorder.add_gap(header.k0 - gap, gap)
            self.missed_rows += gap
        self.rows_received += len(batch)
        if len(batch):
            self._buf.append(np.array(batch.array, dtype="<f8", copy=True))  # the frame's buffer is not ours to keep
        self.k_next = header.k_end
        self.tick()
        return True

    def tick(self) -> None:
        """Flush if the oldest buffered row has waited ``flush_s``."""
        if self._clock() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        """Append the buffered rows to the file now (flushed to disk by ``Recorder.append``)."""
        if self._buf and self.recorder is not None:
            rows = np.vstack(self._buf)
            self.recorder.append(rows)
            self.rows_written += rows.shape[0]
            self._buf = []
        self._last_flush = self._clock()

    def close(self, **final_meta: Any) -> dict[str, Any]:
        """Flush, add ``final_meta`` (and ``rows``, ``missed_rows``) to the metadata, close.
        Returns ``{"file", "rows", "missed_rows"}`` (``file`` None when no batch ever came)."""
        if self.recorder is not None:
            try:
                self.flush()
                self.recorder.update_meta(rows=self.rows_written, missed_rows=self.missed_rows, **final_meta)
            finally:
                self.recorder.close()
        return {"file": str(self.path) if self.recorder is not None else None, "rows": self.rows_written,
                "missed_rows": self.missed_rows}
