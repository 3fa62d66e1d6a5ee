"""The MCAP experiment log of one tuning job: writer, crash-tolerant reader, repair and resume.

One file per job, zstd-chunked, channels and their JSON Schemas in :mod:`services.log_schemas`
(``json`` messages with ``jsonschema`` schemas, which Foxglove opens as they are).

Durability: ``write_experiment`` ends with ``Writer.flush()``, which closes the open chunk and hands
it to the OS, so an experiment is on disk before the caller counts it. A process killed before
``close()`` leaves a file without summary and footer that ``mcap.reader.make_reader`` refuses;
:func:`read_log` reads it sequentially with ``StreamReader`` and returns every complete chunk.
Messages still in the open chunk when the writer died are lost (feasibility verdicts and events are
buffered until the next flush); ``n_lost_bytes`` counts the torn tail record in the file.

MCAP files cannot be appended to, so :meth:`JobLog.resume` copies every readable record of the old
log into a new file, atomically replaces the old file with it, and continues writing there.
:func:`repair_log` does the same copy and finishes the file, after which seeking readers work.

The mcap ``Writer`` is not thread-safe: every write here takes one lock, so a job runner may log
from its worker thread while the API thread adds events.
"""

from __future__ import annotations

import functools
import io
import json
import math
import os
import struct
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, TypeVar

import numpy as np
import orjson
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer
from pydantic import BaseModel

from hal.messages import (
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    MessageError,
    validate_body,
)
from services import log_schemas as ls

MCAP_MAGIC = b"\x89MCAP0\r\n"
METADATA_NAME = "settle.job"
DEFAULT_CHUNK_SIZE = 1 << 20
_RECORD_PREFIX = 9  # opcode (1 byte) + record length (u64)
_TRACE_FIELDS = ("r", "y", "e", "u", "u_ff")

M = TypeVar("M", bound=BaseModel)
R = TypeVar("R")

# ---------------------------------------------------------------------------- JSON encoding


def _float_list(values: Any) -> np.ndarray:
    """A float64 array as :func:`_dumps` writes it: a JSON list, non-finite entries null."""
    return np.ascontiguousarray(values, dtype=np.float64)


def _jsonable(obj: Any, where: str) -> Any:
    """Plain JSON types for ``obj``; arrays become (nested) lists, non-finite floats null."""
    if isinstance(obj, BaseModel):
        return _jsonable(obj.model_dump(mode="python"), where)
    if isinstance(obj, np.ndarray):
        if np.iscomplexobj(obj):
            raise TypeError(f"{where}: complex arrays have no JSON form, log re and im separately")
        if obj.dtype.kind == "b":
            return obj.tolist()
        if obj.dtype.kind in "iu":
            return np.ascontiguousarray(obj, dtype=np.int64)
        return _float_list(obj)
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    if obj is None or isinstance(obj, str):
        return obj
    raise TypeError(f"{where}: cannot log a {type(obj).__name__} as JSON")


def _dumps(payload: Mapping[str, Any]) -> bytes:
    # orjson: the traces dominate a log's cost and the stdlib's float repr took ~9 ms per
    # experiment (31 % of a flat-out job); orjson is ~45x faster, exact, and writes NaN as null.
    return orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)


def _nan_array(values: Any) -> np.ndarray:
    """JSON list back to float64; null becomes NaN."""
    if values is None:
        return np.zeros(0)
    return np.array(values, dtype=np.float64).reshape(-1)


def _theta_json(
    theta: Sequence[float] | np.ndarray | None, names: Sequence[str] | None, where: str
) -> dict[str, Any] | None:
    if theta is None:
        if names is not None:
            raise ValueError(f"{where}_names: given without {where}")
        return None
    values = np.asarray(theta, dtype=np.float64).reshape(-1)
    name_list = [str(n) for n in names] if names is not None else []
    if names is not None and len(name_list) != values.size:
        raise ValueError(f"{where}_names: {len(name_list)} names for {values.size} values")
    return {"values": _float_list(values), "names": name_list}


def _theta_back(obj: Any) -> tuple[np.ndarray | None, list[str]]:
    if not obj:
        return None, []
    return _nan_array(obj.get("values")), list(obj.get("names") or [])


def _as_model(value: M | Mapping[str, Any], model: type[M], where: str) -> M:
    if isinstance(value, model):
        return value
    if not isinstance(value, Mapping):
        raise TypeError(f"{where}: expected {model.__name__} or a mapping, got {type(value)}")
    try:
        return validate_body(dict(value), model)
    except MessageError as exc:
        raise MessageError(f"{where}.{exc.field}", exc.reason) from None


# ---------------------------------------------------------------------------- read side types


@dataclass(frozen=True)
class LoggedFrf:
    """One ``/frf`` message: the FRF and how it was measured (``None`` when not logged)."""

    result: FrfResult
    measurement: FrfRequest | None
    log_time_ns: int


@dataclass(frozen=True)
class LoggedExperiment:
    """One experiment: request and result as hal models, theta and metrics of the optimiser."""

    index: int
    request: ExperimentRequest
    result: ExperimentResult
    theta: np.ndarray | None
    theta_names: list[str]
    metrics: dict[str, float]
    t: np.ndarray
    log_time_ns: int


@dataclass(frozen=True)
class FeasibilityRecord:
    theta: np.ndarray | None
    theta_names: list[str]
    accepted: bool
    reasons: list[str]
    details: dict[str, Any]
    log_time_ns: int


@dataclass(frozen=True)
class IterationRecord:
    """``tau_lo_s``/``tau_hi_s`` in s, ``best_j_m`` in m (NaN = none yet)."""

    iteration: int
    tau_lo_s: float
    tau_hi_s: float
    best_j_m: float
    counts: dict[str, int]
    best_theta: np.ndarray | None
    best_theta_names: list[str]
    extra: dict[str, Any]
    log_time_ns: int


@dataclass(frozen=True)
class EventRecord:
    kind: str
    message: str
    data: dict[str, Any]
    log_time_ns: int


#: experiment id suffix of a job's second identification (another excitation amplitude)
SECOND_FRF_SUFFIX = "-frf2"


@dataclass
class LogContents:
    """Everything :func:`read_log` recovered from one job log, in write order per channel.

    ``complete`` is True when the file ends with a footer (``close()`` ran); ``n_lost_bytes`` is
    the size of the torn record at the end of an unfinished file (0 for a complete one).
    """

    job_id: str | None = None
    log_format_version: int | None = None
    spec: dict[str, Any] | None = None
    frfs: list[LoggedFrf] = field(default_factory=list)
    experiments: list[LoggedExperiment] = field(default_factory=list)
    feasibility: list[FeasibilityRecord] = field(default_factory=list)
    iterations: list[IterationRecord] = field(default_factory=list)
    result: dict[str, Any] | None = None
    events: list[EventRecord] = field(default_factory=list)
    complete: bool = False
    n_lost_bytes: int = 0
    n_messages: int = 0

    @property
    def frf(self) -> LoggedFrf | None:
        """The job's plant FRF (the latest identification at the job's amplitude), or None."""
        main = [x for x in self.frfs if not x.result.experiment_id.endswith(SECOND_FRF_SUFFIX)]
        return main[-1] if main else None

    @property
    def second_frf(self) -> LoggedFrf | None:
        """The same axis identified at the second amplitude (the certificate's plant set), or
        None."""
        second = [x for x in self.frfs if x.result.experiment_id.endswith(SECOND_FRF_SUFFIX)]
        return second[-1] if second else None


# ---------------------------------------------------------------------------- raw record scan


@dataclass
class _Scan:
    records: list[Any]
    complete: bool
    n_lost_bytes: int


def _intact_prefix(data: bytes) -> tuple[int, bool]:
    """Length of the leading run of whole records and whether the file ends with a footer."""
    pos = len(MCAP_MAGIC)
    while pos + _RECORD_PREFIX <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + _RECORD_PREFIX + length
        if end > len(data):
            break
        pos = end
        if opcode == Opcode.FOOTER:
            if data[pos : pos + len(MCAP_MAGIC)] == MCAP_MAGIC:
                return pos + len(MCAP_MAGIC), True
            break
    return pos, False


def _scan(path: str | os.PathLike[str]) -> _Scan:
    """All readable records of an MCAP file, finished or torn off mid-write."""
    data = Path(path).read_bytes()
    if not data.startswith(MCAP_MAGIC):
        if MCAP_MAGIC.startswith(data):
            # Killed before even the magic made it out: an empty log.
            return _Scan([], False, len(data))
        raise ValueError(f"path: {os.fspath(path)!r} is not an MCAP file (bad magic)")
    good, complete = _intact_prefix(data)
    reader = StreamReader(io.BytesIO(data[:good]), validate_crcs=True)
    records: list[Any] = []
    try:
        for record in reader.records:
            records.append(record)
    except EndOfFile:
        pass  # an unfinished file has no footer: the stream just stops after the last chunk
    return _Scan(records, complete, len(data) - good)


# ---------------------------------------------------------------------------- writer core


class _Sink:
    """An mcap ``Writer`` with channels looked up by topic and records copied across files."""

    def __init__(self, stream: io.BufferedWriter, chunk_size: int) -> None:
        if chunk_size < 1:
            raise ValueError("chunk_size: must be >= 1 byte")
        self.stream = stream
        self.writer = Writer(stream, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.writer.start(profile="settle", library="settle services.mcap_log")
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self.channels: dict[str, int] = {}
        self._sequence: dict[int, int] = {}
        self.last_time_ns = 0

    def schema(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding, data)
        if key not in self._schemas:
            self._schemas[key] = self.writer.register_schema(name, encoding, data)
        return self._schemas[key]

    def channel(self, topic: str, encoding: str, schema_id: int, meta: dict[str, str]) -> int:
        if topic not in self.channels:
            cid = self.writer.register_channel(topic, encoding, schema_id, meta)
            self.channels[topic] = cid
            self._sequence[cid] = 0
        return self.channels[topic]

    def settle_channels(self) -> None:
        """Register the Settle channels not present yet; all exist from the start, for Foxglove."""
        for topic in ls.CHANNEL_SCHEMAS:
            sid = self.schema(ls.schema_name(topic), ls.SCHEMA_ENCODING, ls.schema_bytes(topic))
            self.channel(topic, ls.MESSAGE_ENCODING, sid, {})

    def add(self, topic: str, payload: bytes, log_time_ns: int) -> None:
        cid = self.channels[topic]
        self.last_time_ns = max(self.last_time_ns, log_time_ns)
        self.writer.add_message(
            cid, self.last_time_ns, payload, self.last_time_ns, self._sequence[cid]
        )
        self._sequence[cid] += 1

    def copy(self, records: Iterable[Any]) -> int:
        """Copy schemas, channels, messages, metadata and attachments; returns messages copied."""
        schema_map: dict[int, int] = {0: 0}
        schemas: dict[int, Schema] = {}
        channel_map: dict[int, int] = {}
        n = 0
        for rec in records:
            if isinstance(rec, Schema) and rec.id not in schemas:
                schemas[rec.id] = rec
                schema_map[rec.id] = self.schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channel_map:
                sid = schema_map.get(rec.schema_id)
                if sid is None:
                    raise ValueError(f"channel {rec.topic!r}: refers to unknown schema id")
                channel_map[rec.id] = self.channel(
                    rec.topic, rec.message_encoding, sid, dict(rec.metadata)
                )
            elif isinstance(rec, Message):
                cid = channel_map.get(rec.channel_id)
                if cid is None:
                    raise ValueError(f"message: refers to unknown channel id {rec.channel_id}")
                self.writer.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                self._sequence[cid] = max(self._sequence[cid], rec.sequence + 1)
                self.last_time_ns = max(self.last_time_ns, rec.log_time)
                n += 1
            elif isinstance(rec, Metadata):
                self.writer.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                self.writer.add_attachment(
                    rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data
                )
        return n


def _open_exclusive(path: str | os.PathLike[str]) -> io.BufferedWriter:
    try:
        # Exclusive create: a second JobLog on the same path must not truncate a job's log.
        return open(path, "xb")
    except FileExistsError:
        raise FileExistsError(
            f"path: {os.fspath(path)!r} exists; continue it with JobLog.resume(path)"
        ) from None


# ---------------------------------------------------------------------------- JobLog


def _timed(method: Callable[..., R]) -> Callable[..., R]:
    """Adds the wall time of a JobLog write call (encoding, compression, I/O) to ``write_s``."""

    @functools.wraps(method)
    def timed(self: JobLog, *args: Any, **kwargs: Any) -> R:
        t0 = time.perf_counter()
        try:
            return method(self, *args, **kwargs)
        finally:
            dt = time.perf_counter() - t0
            with self._timer_lock:
                self.write_s += dt

    return timed


class JobLog:
    """Writes the MCAP log of one job; use as a context manager (``close()`` on exit).

    ``chunk_size`` (bytes) caps a chunk between flushes; ``fsync=True`` also syncs the file to the
    disk at every flush (survives a power cut, not only a killed process). ``clock`` returns the
    message log time in ns (unix epoch); times never go backwards within a log. ``write_s`` is
    the wall time (s) spent so far in this object's write, flush and close calls (the cost of
    logging, for ``settle bench``).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        job_id: str,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        fsync: bool = False,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        if not isinstance(job_id, str) or not job_id:
            raise ValueError("job_id: must be a non-empty string")
        self._init_state(path, job_id, fsync, clock)
        stream = _open_exclusive(path)
        self._sink = _Sink(stream, chunk_size)
        self._sink.writer.add_metadata(
            METADATA_NAME, {"job_id": job_id, "log_format_version": str(ls.LOG_FORMAT_VERSION)}
        )
        self._sink.settle_channels()
        self.previous = LogContents(job_id=job_id, complete=False)

    def _init_state(
        self, path: str | os.PathLike[str], job_id: str, fsync: bool, clock: Callable[[], int]
    ) -> None:
        self.path = Path(path)
        self.job_id = job_id
        self._fsync = fsync
        self._clock = clock
        self._lock = threading.Lock()
        self._closed = False
        self._spec_written = False
        self._result_written = False
        self._experiment_ids: dict[str, int] = {}
        self.write_s = 0.0
        self._timer_lock = threading.Lock()

    @classmethod
    def resume(
        cls,
        path: str | os.PathLike[str],
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        fsync: bool = False,
        clock: Callable[[], int] = time.time_ns,
    ) -> JobLog:
        """Continue the log at ``path`` (finished or torn off by a crash).

        MCAP cannot be appended to: every readable record is copied into ``<path>.resume.tmp``,
        which then atomically replaces ``path``; writing continues in that file. A crash during the
        copy leaves the old file untouched. What was recovered is in ``.previous`` (its
        ``n_lost_bytes`` are gone after the rewrite). New experiments must not reuse an id.
        """
        scan = _scan(path)
        previous = _contents(scan)
        if previous.job_id is None:
            raise ValueError(f"path: {os.fspath(path)!r} has no {METADATA_NAME} metadata or spec")
        if previous.log_format_version not in ls.CONTINUED_VERSIONS:
            raise ValueError(
                f"path: log format version {previous.log_format_version}, this writer continues "
                f"only versions {', '.join(map(str, ls.CONTINUED_VERSIONS))}"
            )
        tmp = Path(f"{os.fspath(path)}.resume.tmp")
        tmp.unlink(missing_ok=True)
        log = cls.__new__(cls)
        log._init_state(path, previous.job_id, fsync, clock)
        log._sink = _Sink(_open_exclusive(tmp), chunk_size)
        log._sink.copy(scan.records)
        if previous.log_format_version != ls.LOG_FORMAT_VERSION:
            # an earlier version this one continues: the file is now of this version (the
            # reader takes the last metadata record)
            log._sink.writer.add_metadata(METADATA_NAME, {
                "job_id": previous.job_id, "log_format_version": str(ls.LOG_FORMAT_VERSION),
                "continued_from_version": str(previous.log_format_version),
            })  # fmt: skip
        log._sink.settle_channels()
        log._spec_written = previous.spec is not None
        log._result_written = previous.result is not None
        log._experiment_ids = {x.request.experiment_id: x.index for x in previous.experiments}
        log.previous = previous
        log.flush()
        os.replace(tmp, path)
        return log

    # ------------------------------------------------------------------ lifecycle

    def __enter__(self) -> JobLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None and not self._closed:
            # A job that died of an exception still gets a finished, seekable log saying why.
            self.write_event("error", f"{exc_type.__name__ if exc_type else ''}: {exc}")
        self.close()

    @_timed
    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (and the disk with ``fsync``)."""
        with self._lock:
            self._check_open()
            self._flush_locked()

    @_timed
    def close(self) -> None:
        """Finish the file (summary, indexes, footer); idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._sink.writer.finish()
            self._sink.stream.flush()
            if self._fsync:
                os.fsync(self._sink.stream.fileno())
            self._sink.stream.close()

    @property
    def n_experiments(self) -> int:
        """Experiments in the log, including those recovered by :meth:`resume`."""
        return len(self._experiment_ids)

    # ------------------------------------------------------------------ channels

    @_timed
    def write_spec(self, spec: Mapping[str, Any] | BaseModel) -> None:
        """The job spec, once per log; flushed."""
        if self._spec_written:
            raise ValueError("spec: already written to this log")
        payload = {
            "job_id": self.job_id,
            "log_format_version": ls.LOG_FORMAT_VERSION,
            "spec": _jsonable(spec, "spec"),
        }
        self._write({ls.TOPIC_SPEC: payload}, flush=True)
        self._spec_written = True

    @_timed
    def write_frf(
        self,
        frf: FrfResult | Mapping[str, Any],
        measurement: FrfRequest | Mapping[str, Any] | None = None,
    ) -> None:
        """A measured FRF (response split into ``re``/``im``) and the request that measured it."""
        res = _as_model(frf, FrfResult, "frf")
        body = _jsonable(res.model_dump(mode="python", exclude={"response"}), "frf")
        body["re"] = _float_list(res.response.real)
        body["im"] = _float_list(res.response.imag)
        if measurement is not None:
            body["measurement"] = _jsonable(
                _as_model(measurement, FrfRequest, "measurement"), "measurement"
            )
        else:
            body["measurement"] = None
        self._write({ls.TOPIC_FRF: body}, flush=True)

    @_timed
    def write_experiment(
        self,
        request: ExperimentRequest | Mapping[str, Any],
        result: ExperimentResult | Mapping[str, Any],
        *,
        theta: Sequence[float] | np.ndarray | None = None,
        theta_names: Sequence[str] | None = None,
        metrics: Mapping[str, float] | None = None,
    ) -> int:
        """Log one finished experiment and flush; returns its 0-based index in the job.

        Call it before counting the experiment anywhere else: once it returns, the experiment
        survives a killed process. ``metrics`` are floats, e.g. ``worst_settling_time_s``.
        """
        req = _as_model(request, ExperimentRequest, "request")
        res = _as_model(result, ExperimentResult, "result")
        if res.experiment_id != req.experiment_id:
            raise ValueError(
                f"result.experiment_id: {res.experiment_id!r} differs from the request's "
                f"{req.experiment_id!r}"
            )
        theta_obj = _theta_json(theta, theta_names, "theta")
        metric_obj = {
            str(k): _jsonable(float(v), f"metrics.{k}") for k, v in (metrics or {}).items()
        }
        req_json = _jsonable(req, "request")
        with self._lock:
            # Checked and counted under the lock: two threads must not log one id twice.
            self._check_open()
            eid = req.experiment_id
            if eid in self._experiment_ids:
                raise ValueError(
                    f"request.experiment_id: {eid!r} is already logged as experiment "
                    f"{self._experiment_ids[eid]}"
                )
            index = len(self._experiment_ids)
            req_body = {"index": index, **req_json}
            res_body = _result_body(res, index, theta_obj, metric_obj)
            self._write_locked({ls.TOPIC_REQUEST: req_body, ls.TOPIC_RESULT: res_body}, True)
            self._experiment_ids[eid] = index
        return index

    @_timed
    def write_feasibility(
        self,
        theta: Sequence[float] | np.ndarray,
        accepted: bool,
        reasons: Sequence[str] = (),
        *,
        theta_names: Sequence[str] | None = None,
        details: Mapping[str, Any] | None = None,
    ) -> None:
        """The feasibility verdict on a candidate; buffered until the next flush."""
        body = _feasibility_body(theta, accepted, reasons, theta_names, details)
        self._write({ls.TOPIC_FEASIBILITY: body}, flush=False)

    @_timed
    def write_feasibilities(
        self,
        thetas: Sequence[Sequence[float]] | np.ndarray,
        accepted: Sequence[bool] | np.ndarray,
        reasons: Sequence[Sequence[str]],
        *,
        theta_names: Sequence[str] | None = None,
        details: Sequence[Mapping[str, Any] | None] | None = None,
    ) -> None:
        """:meth:`write_feasibility` of each candidate of a batch, as one ``/feasibility/batch``
        message (read back as the same records, in order): the tuner screens ~100 candidates
        per experiment, and a message each cost ~16 us of Python (the record's body and the
        MCAP writer), ~2 ms per experiment."""
        n = len(accepted)
        if len(thetas) != n or len(reasons) != n or (details is not None and len(details) != n):
            raise ValueError(f"thetas, accepted, reasons, details: expected {n} of each")
        if n == 0:
            return
        values = np.asarray(thetas, dtype=np.float64).reshape(n, -1)
        names = [str(x) for x in theta_names] if theta_names is not None else []
        if theta_names is not None and len(names) != values.shape[1]:
            raise ValueError(f"theta_names: {len(names)} names for {values.shape[1]} values")
        body = {
            "theta_names": names,
            "theta": _float_list(values),
            "accepted": [bool(a) for a in accepted],
            "reasons": [[str(r) for r in rs] for rs in reasons],
            "details": None if details is None
            else [_jsonable(dict(d or {}), f"details[{i}]") for i, d in enumerate(details)],
        }  # fmt: skip
        self._write({ls.TOPIC_FEASIBILITY_BATCH: body}, flush=False)

    @_timed
    def write_iteration(
        self,
        iteration: int,
        tau_lo_s: float,
        tau_hi_s: float,
        best_j_m: float | None,
        counts: Mapping[str, int],
        *,
        best_theta: Sequence[float] | np.ndarray | None = None,
        theta_names: Sequence[str] | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> None:
        """Tuner progress: tau interval (s), best J so far (m, None = none yet), counters."""
        body = {
            "iteration": int(iteration),
            "tau_lo_s": _jsonable(float(tau_lo_s), "tau_lo_s"),
            "tau_hi_s": _jsonable(float(tau_hi_s), "tau_hi_s"),
            "best_j_m": None if best_j_m is None else _jsonable(float(best_j_m), "best_j_m"),
            "best_theta": _theta_json(best_theta, theta_names, "best_theta"),
            "counts": {str(k): int(v) for k, v in counts.items()},
            "extra": _jsonable(dict(extra or {}), "extra"),
        }
        self._write({ls.TOPIC_ITERATION: body}, flush=True)

    @_timed
    def write_result(self, result: Mapping[str, Any] | BaseModel) -> None:
        """The final result of the job, once; flushed."""
        if self._result_written:
            raise ValueError("result: already written to this log")
        self._write({ls.TOPIC_JOB_RESULT: {"result": _jsonable(result, "result")}}, flush=True)
        self._result_written = True

    @_timed
    def write_event(
        self, kind: str, message: str = "", data: Mapping[str, Any] | None = None
    ) -> None:
        """A free-form progress event; buffered until the next flush."""
        if not isinstance(kind, str) or not kind:
            raise ValueError("kind: must be a non-empty string")
        body = {"kind": kind, "message": str(message), "data": _jsonable(dict(data or {}), "data")}
        self._write({ls.TOPIC_EVENT: body}, flush=False)

    # ------------------------------------------------------------------ internals

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"log {os.fspath(self.path)!r} is closed")

    def _flush_locked(self) -> None:
        self._sink.writer.flush()
        if self._fsync:
            os.fsync(self._sink.stream.fileno())

    def _write(self, messages: Mapping[str, Mapping[str, Any]], flush: bool) -> None:
        with self._lock:
            self._check_open()
            self._write_locked(messages, flush)

    def _write_locked(self, messages: Mapping[str, Mapping[str, Any]], flush: bool) -> None:
        encoded = [(topic, _dumps(body)) for topic, body in messages.items()]
        now = self._clock()
        for topic, payload in encoded:
            self._sink.add(topic, payload, now)
        if flush:
            self._flush_locked()


def _feasibility_rows(body: Mapping[str, Any], log_time: int) -> list[FeasibilityRecord]:
    """The records of one ``/feasibility/batch`` message, in order."""
    names = list(body.get("theta_names") or [])
    details = body.get("details") or [None] * len(body["accepted"])
    return [
        FeasibilityRecord(_nan_array(theta), list(names), bool(ok), list(why or []),
                          dict(det or {}), log_time)
        for theta, ok, why, det in zip(body["theta"], body["accepted"], body["reasons"], details,
                                       strict=True)
    ]  # fmt: skip


def _feasibility_body(
    theta: Sequence[float] | np.ndarray,
    accepted: bool,
    reasons: Sequence[str],
    theta_names: Sequence[str] | None,
    details: Mapping[str, Any] | None,
) -> dict[str, Any]:
    """One ``/feasibility`` record: a candidate's verdict and why."""
    return {
        "theta": _theta_json(theta, theta_names, "theta"),
        "accepted": bool(accepted),
        "reasons": [str(r) for r in reasons],
        "details": _jsonable(dict(details or {}), "details"),
    }


def _result_body(
    res: ExperimentResult,
    index: int,
    theta: dict[str, Any] | None,
    metrics: dict[str, Any],
) -> dict[str, Any]:
    body = _jsonable(res.model_dump(mode="python"), "result")
    n = max((np.asarray(getattr(res, f)).size for f in _TRACE_FIELDS), default=0)
    if n and not res.fs_hz > 0:
        raise ValueError("result.fs_hz: must be > 0 when traces are present")
    # Rounded to ns so the time axis stays short in JSON; it is derived, not measured.
    t = np.round(np.arange(n) / res.fs_hz, 9) if n else np.zeros(0)
    scalars = {k: v for k, v in body.items() if k not in _TRACE_FIELDS and k != "segments"}
    arrays = {k: body[k] for k in _TRACE_FIELDS}
    return {
        "index": index,
        **scalars,
        "theta": theta,
        "metrics": metrics,
        "segments": body["segments"],
        "t": _float_list(t),
        **arrays,
    }


# ---------------------------------------------------------------------------- reading


def _decode(rec: Message, topic: str) -> dict[str, Any]:
    try:
        body = json.loads(rec.data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{topic}[{rec.sequence}]: not valid JSON: {exc}") from None
    if not isinstance(body, dict):
        raise ValueError(f"{topic}[{rec.sequence}]: expected a JSON object")
    return body


def _experiment(
    req_body: dict[str, Any], res_body: dict[str, Any], log_time_ns: int
) -> LoggedExperiment:
    index = int(res_body.pop("index"))
    req_body.pop("index", None)
    t = _nan_array(res_body.pop("t", None))
    theta, names = _theta_back(res_body.pop("theta", None))
    metrics = {
        k: (math.nan if v is None else float(v))
        for k, v in (res_body.pop("metrics", None) or {}).items()
    }
    for name in _TRACE_FIELDS:
        res_body[name] = _nan_array(res_body.get(name))
    res_body["segments"] = np.array(res_body.get("segments") or [], dtype=np.int64).reshape(-1, 3)
    return LoggedExperiment(
        index=index,
        request=_as_model(req_body, ExperimentRequest, "/experiment/request"),
        result=_as_model(res_body, ExperimentResult, "/experiment/result"),
        theta=theta,
        theta_names=names,
        metrics=metrics,
        t=t,
        log_time_ns=log_time_ns,
    )


def _frf(body: dict[str, Any], log_time_ns: int) -> LoggedFrf:
    measurement = body.pop("measurement", None)
    re, im = _nan_array(body.pop("re")), _nan_array(body.pop("im"))
    body["response"] = re + 1j * im
    for name in ("frequencies_hz", "variance", "coherence"):
        body[name] = _nan_array(body.get(name))
    return LoggedFrf(
        result=_as_model(body, FrfResult, "/frf"),
        measurement=None if measurement is None else _as_model(measurement, FrfRequest, "/frf"),
        log_time_ns=log_time_ns,
    )


def _nan_float(value: Any) -> float:
    return math.nan if value is None else float(value)


def _contents(scan: _Scan) -> LogContents:
    out = LogContents(complete=scan.complete, n_lost_bytes=scan.n_lost_bytes)
    topics: dict[int, str] = {}
    requests: dict[str, dict[str, Any]] = {}
    for rec in scan.records:
        if isinstance(rec, Channel):
            topics[rec.id] = rec.topic
        elif isinstance(rec, Metadata) and rec.name == METADATA_NAME:
            out.job_id = rec.metadata.get("job_id", out.job_id)
            version = rec.metadata.get("log_format_version")
            out.log_format_version = int(version) if version else None
        elif isinstance(rec, Message) and rec.channel_id in topics:
            topic = topics[rec.channel_id]
            if topic not in ls.CHANNEL_SCHEMAS:
                continue
            out.n_messages += 1
            body = _decode(rec, topic)
            _dispatch(out, topic, body, rec.log_time, requests)
    return out


def _dispatch(
    out: LogContents,
    topic: str,
    body: dict[str, Any],
    log_time: int,
    requests: dict[str, dict[str, Any]],
) -> None:
    if topic == ls.TOPIC_SPEC:
        out.spec = body.get("spec")
        out.job_id = out.job_id or body.get("job_id")
    elif topic == ls.TOPIC_FRF:
        out.frfs.append(_frf(body, log_time))
    elif topic == ls.TOPIC_REQUEST:
        requests[str(body.get("experiment_id"))] = body
    elif topic == ls.TOPIC_RESULT:
        eid = str(body.get("experiment_id"))
        if eid not in requests:
            raise ValueError(f"{topic}: result {eid!r} has no request in the log")
        out.experiments.append(_experiment(requests.pop(eid), body, log_time))
    elif topic == ls.TOPIC_FEASIBILITY:
        theta, names = _theta_back(body.get("theta"))
        out.feasibility.append(
            FeasibilityRecord(
                theta, names, bool(body["accepted"]), list(body.get("reasons", [])),
                dict(body.get("details") or {}), log_time,
            )
        )  # fmt: skip
    elif topic == ls.TOPIC_FEASIBILITY_BATCH:
        out.feasibility.extend(_feasibility_rows(body, log_time))
    elif topic == ls.TOPIC_ITERATION:
        theta, names = _theta_back(body.get("best_theta"))
        out.iterations.append(
            IterationRecord(
                int(body["iteration"]), _nan_float(body.get("tau_lo_s")),
                _nan_float(body.get("tau_hi_s")), _nan_float(body.get("best_j_m")),
                dict(body.get("counts") or {}), theta, names, dict(body.get("extra") or {}),
                log_time,
            )
        )  # fmt: skip
    elif topic == ls.TOPIC_JOB_RESULT:
        out.result = body.get("result")
    elif topic == ls.TOPIC_EVENT:
        out.events.append(
            EventRecord(
                str(body.get("kind", "")), str(body.get("message", "")),
                dict(body.get("data") or {}), log_time,
            )
        )  # fmt: skip


def read_log(path: str | os.PathLike[str]) -> LogContents:
    """Read a job log, finished or not (a crashed writer's file is read up to its last chunk).

    Non-finite floats (written as null) come back as NaN. The file is read into memory whole
    (a job log is tens of MB at most). Raises ValueError for a file that is not MCAP or holds a
    message that is not the JSON its channel declares.
    """
    return _contents(_scan(path))


@dataclass(frozen=True)
class RepairReport:
    n_messages: int
    n_lost_bytes: int
    was_complete: bool


def repair_log(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> RepairReport:
    """Rewrite the readable records of ``src`` into a finished, indexed MCAP file at ``dst``.

    Written to ``<dst>.tmp`` first and moved into place, so ``dst`` may equal ``src``.
    """
    scan = _scan(src)
    tmp = Path(f"{os.fspath(dst)}.tmp")
    with open(tmp, "wb") as stream:
        sink = _Sink(stream, DEFAULT_CHUNK_SIZE)
        n = sink.copy(scan.records)
        sink.writer.finish()
    os.replace(tmp, dst)
    return RepairReport(n_messages=n, n_lost_bytes=scan.n_lost_bytes, was_complete=scan.complete)
