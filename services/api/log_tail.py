"""Follows a job's growing MCAP log and keeps the dashboard's view of it: :class:`LogTail`.

The job manager decodes a whole log per file version (seconds for a long job), which a page
polling a running job would repeat every second while the log grows by one chunk per
experiment. A tail keeps its read offset and decodes only the records appended since: the log is
flushed after every experiment, so the new bytes are whole chunks (a torn tail record is left for
the next call). A log rewritten in place (``JobLog.resume`` copies it into a new file) has a
new inode or a smaller size and is read again from the start.

Per experiment it keeps a row: status, settling time (s) or *not settled* (still outside ``e_b``
at the end of its window: the logged time is then only the window length, a lower bound), the
peak ``J(tau)`` (m) at the ``tau`` (samples) of the DIRECT batch that asked for it, theta, and
for a tuning experiment that measures a controller again (the tuner's confirmation) the row of
its first measurement.
"""

from __future__ import annotations

import io
import math
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader

from optimizer import metrics
from services import log_schemas as ls
from services.mcap_log import (
    MCAP_MAGIC,
    LogContents,
    LoggedExperiment,
    _decode,
    _dispatch,
    _intact_prefix,
)

__all__ = ["LogTail", "ExperimentRow", "TailRegistry"]


@dataclass
class ExperimentRow:
    """One experiment as the dashboard's table shows it (SI units; None = not applicable)."""

    index: int
    experiment_id: str
    kind: str  # "esc" (a tuning experiment), "validation", or "other"
    status: str
    reason: str
    settled: bool
    settling_s: float | None  # None when not settled (or not ok)
    window_s: float  # the dwell after each move: the longest settling time it can measure
    max_abs_e_m: float | None
    j_m: float | None  # J(tau) at the batch's tau; None until its iteration is logged
    tau_samples: int | None
    theta: list[float] | None
    theta_names: list[str]
    esc_count: int  # ESC experiments up to and including this one (0 for the others)
    # the index of the first tuning experiment of the same controller when this one measures
    # it again (the tuner's confirmation of its best controllers), else None
    repeat_of: int | None = None
    version: int = 0  # the tail's version when this row last changed

    def to_json(self) -> dict[str, Any]:
        return {k: _finite(v) for k, v in self.__dict__.items()}


def _finite(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list):
        return [_finite(x) for x in v]
    return v


@dataclass
class _Counts:
    accepted: int = 0
    rejected: int = 0
    by_status: dict[str, int] = field(default_factory=dict)


class LogTail:
    """The incrementally read contents of one log; :meth:`update` reads what was appended.

    Thread-safe: routes call it from the threadpool. ``contents`` keeps the experiments (with
    their traces, for the trace and loop routes), the FRF, iterations, events and the result;
    feasibility verdicts are only counted (a HIGS job logs tens of thousands).
    """

    def __init__(self, path: str | os.PathLike[str], job_id: str) -> None:
        self.path = Path(path)
        self.job_id = job_id
        self._lock = threading.Lock()
        self._reset(None)

    def _reset(self, ident: tuple[int, int] | None) -> None:
        self._ident = ident
        self._pos = 0
        self._topics: dict[int, str] = {}
        self._requests: dict[str, dict[str, Any]] = {}
        self.contents = LogContents()
        self.rows: list[ExperimentRow] = []
        self.counts = _Counts()
        self._esc = 0
        self._first_of: dict[bytes, int] = {}  # a tuning controller's theta: its first row
        self._pending: list[int] = []  # ESC rows still waiting for their batch's tau
        self._n_iterations = 0
        self.version = 0  # bumped by every row added or changed

    # ------------------------------------------------------------------ reading
    def update(self) -> LogTail:
        """Read the records appended since the last call (all of them the first time)."""
        with self._lock:
            try:
                st = self.path.stat()
            except FileNotFoundError:
                self._reset(None)
                return self
            ident = (st.st_dev, st.st_ino)
            if ident != self._ident or st.st_size < self._pos:
                self._reset(ident)
            if st.st_size > self._pos:
                self._read_from(self._pos)
            return self

    def _read_from(self, pos: int) -> None:
        with open(self.path, "rb") as f:
            f.seek(pos)
            data = f.read()
        if pos == 0:
            if not data.startswith(MCAP_MAGIC):
                return  # still being created (or not MCAP: the job routes say so)
            data = data[len(MCAP_MAGIC) :]
            pos = len(MCAP_MAGIC)
        good, _ = _intact_prefix(MCAP_MAGIC + data)
        good -= len(MCAP_MAGIC)
        if good <= 0:
            return
        reader = StreamReader(io.BytesIO(data[:good]), skip_magic=True)
        try:
            for rec in reader.records:
                self._record(rec)
        except EndOfFile:
            pass
        self._pos = pos + good

    def _record(self, rec: Any) -> None:
        if isinstance(rec, Channel):
            self._topics[rec.id] = rec.topic
            return
        if not isinstance(rec, Message) or rec.channel_id not in self._topics:
            return
        topic = self._topics[rec.channel_id]
        if topic not in ls.CHANNEL_SCHEMAS:
            return
        out = self.contents
        seen = len(out.feasibility)
        _dispatch(out, topic, _decode(rec, topic), rec.log_time, self._requests)
        if topic == ls.TOPIC_RESULT:
            self._add_row(out.experiments[-1])
        elif topic in (ls.TOPIC_FEASIBILITY, ls.TOPIC_FEASIBILITY_BATCH):
            # counted, not kept: a long job checks hundreds of thousands of candidates
            for v in out.feasibility[seen:]:
                self.counts.accepted += v.accepted
                self.counts.rejected += not v.accepted
                status = v.details.get("certificate")
                if status is not None:
                    by = self.counts.by_status
                    by[str(status)] = by.get(str(status), 0) + 1
            del out.feasibility[seen:]
        elif topic == ls.TOPIC_ITERATION:
            self._assign_tau(out.iterations[-1])

    # ------------------------------------------------------------------ rows
    @property
    def e_b_m(self) -> float | None:
        task = (self.contents.spec or {}).get("task") or {}
        e_b = task.get("e_b_m")
        return None if e_b is None else float(e_b)

    def _kind(self, eid: str) -> str:
        if eid.startswith(f"{self.job_id}-esc-"):
            return "esc"
        if eid.startswith(f"{self.job_id}-val-"):
            return "validation"
        return "other"

    def _add_row(self, x: LoggedExperiment) -> None:
        res = x.result
        eid = res.experiment_id
        kind = self._kind(eid)
        if kind == "esc":
            self._esc += 1
        e_b = self.e_b_m
        seg = np.asarray(res.segments, dtype=np.int64).reshape(-1, 3)
        ok = res.status == "ok" and res.e.size > 0 and seg.size > 0
        settled = bool(ok and e_b is not None and not metrics.unsettled_moves(res.e, seg, e_b).size)
        ts = x.metrics.get("worst_settling_time_s", math.nan)
        window = float(np.min(seg[:, 2] - seg[:, 1]) / res.fs_hz) if seg.size else math.nan
        row = ExperimentRow(
            index=x.index, experiment_id=eid, kind=kind, status=res.status, reason=res.reason,
            settled=settled, settling_s=float(ts) if settled and math.isfinite(ts) else None,
            window_s=window,
            max_abs_e_m=x.metrics.get("max_abs_e_m", float(np.max(np.abs(res.e))) if ok else None),
            j_m=None, tau_samples=None,
            theta=None if x.theta is None else [float(v) for v in x.theta],
            theta_names=list(x.theta_names), esc_count=self._esc if kind == "esc" else 0,
        )  # fmt: skip
        if kind == "esc" and x.theta is not None:
            # a repeat sends the very same parameters: compare them bit for bit
            first = self._first_of.setdefault(np.asarray(x.theta, float).tobytes(), x.index)
            row.repeat_of = None if first == x.index else first
        self.version += 1
        row.version = self.version
        self.rows.append(row)
        if kind == "esc":
            self._pending.append(len(self.rows) - 1)

    def _assign_tau(self, it: Any) -> None:
        """Every pending ESC row counted by this iteration's batch gets J at its tau."""
        self._n_iterations += 1
        tau = it.extra.get("tau")
        n = int(it.counts.get("experiments", 0))
        if tau is None:
            return
        keep = []
        for i in self._pending:
            row = self.rows[i]
            if row.esc_count > n:
                keep.append(i)
                continue
            row.tau_samples = int(tau)
            self.version += 1
            row.version = self.version
            x = self.contents.experiments[i]
            if row.status == "ok" and x.result.e.size:
                row.j_m = float(metrics.peak_after(x.result.e, x.result.segments, [tau])[0])
        self._pending = keep

    def rows_since(self, since: int, version: int = 0) -> tuple[int, list[dict[str, Any]]]:
        """Rows from index ``since`` on, and any earlier row changed after ``version`` (its J
        arrived with its batch's iteration); the tail's version to pass next time."""
        with self._lock:
            rows = [r.to_json() for r in self.rows if r.index >= since or r.version > version]
            return self.version, rows

    def experiment(self, experiment_id: str) -> LoggedExperiment | None:
        with self._lock:
            for x in reversed(self.contents.experiments):
                if x.request.experiment_id == experiment_id:
                    return x
        return None


class TailRegistry:
    """One :class:`LogTail` per job, the ``capacity`` most recently used kept (each holds its
    job's traces: ~0.1 MB per experiment)."""

    def __init__(self, capacity: int = 4) -> None:
        self.capacity = capacity
        self._tails: dict[str, LogTail] = {}
        self._lock = threading.Lock()

    def get(self, job_id: str, path: str | os.PathLike[str]) -> LogTail:
        with self._lock:
            tail = self._tails.pop(job_id, None)
            if tail is None or tail.path != Path(path):
                tail = LogTail(path, job_id)
            self._tails[job_id] = tail
            while len(self._tails) > self.capacity:
                self._tails.pop(next(iter(self._tails)))
        return tail.update()
