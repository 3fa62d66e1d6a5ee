"""Job and fleet records in a SQL database: SQLite (standard library, next to the logs:
``runs/jobs.sqlite``, the embedded default) or PostgreSQL (:mod:`services.jobs.postgres_store`,
the store several service instances share). Both behind the same interface, :class:`SqlJobStore`.

``jobs``: one row per job: id, spec (JSON), state, created / updated (unix s), progress summary
(JSON), result (JSON), log path, error, ``owner`` (the service instance running it, '' none) and
``fleet`` (the fleet it belongs to, '' none). The MCAP log is the record of *what happened*;
this table is the index a service needs after a restart. ``fleets``: one row per fleet job
(:mod:`services.fleet`). ``instances``: each service instance's heartbeat (unix s), so that the
jobs of a dead instance are seen and picked up by another (:meth:`SqlJobStore.orphans`,
:meth:`SqlJobStore.claim`).

SQLite (one instance): opening the store marks every job still live (``running``, ``paused``,
``waiting_for_axis``, ``queued``) as ``interrupted``: the process that ran it is gone, and the
job can be resumed from its log. A shared store (PostgreSQL) cannot do that — the other
instances' jobs are live — so there a job is an orphan when its owner's heartbeat is stale.

Thread-safe: one connection, every statement under one lock.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

__all__ = [
    "JobRecord",
    "FleetRecord",
    "SqlJobStore",
    "JobStore",
    "open_store",
    "LIVE_STATES",
    "json_safe",
]

# States that only exist while a process is working on the job.
LIVE_STATES = ("queued", "running", "paused", "waiting_for_axis")
# A fleet's job not yet taken by any instance (not live: no process works on it).
PENDING = "pending"

_JOB_COLUMNS = "id, spec, state, created, updated, progress, result, log_path, error, owner, fleet"
_FLEET_COLUMNS = "id, spec, state, created, updated, progress, report, error, owner"


def json_safe(obj: Any) -> Any:
    """Plain JSON: non-finite floats -> None, tuples -> lists, numpy scalars/arrays -> Python."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    if hasattr(obj, "tolist"):
        return json_safe(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return obj


def _dump(obj: Any) -> str:
    return json.dumps(json_safe(obj), allow_nan=False)


def _shallow_dict(record: Any) -> dict[str, Any]:
    """A record's fields by name, in declaration order (values not copied)."""
    return {f.name: getattr(record, f.name) for f in fields(record)}


@dataclass(frozen=True)
class JobRecord:
    """One row; ``spec``/``progress``/``result`` decoded from JSON; times in unix s."""

    id: str
    spec: dict[str, Any]
    state: str
    created: float
    updated: float
    progress: dict[str, Any]
    result: dict[str, Any] | None
    log_path: str
    error: str
    owner: str = ""
    fleet: str = ""

    def to_dict(self) -> dict[str, Any]:
        return _shallow_dict(self)


@dataclass(frozen=True)
class FleetRecord:
    """One fleet row (:mod:`services.fleet`); JSON fields decoded; times in unix s."""

    id: str
    spec: dict[str, Any]
    state: str
    created: float
    updated: float
    progress: dict[str, Any]
    report: dict[str, Any] | None
    error: str
    owner: str

    def to_dict(self) -> dict[str, Any]:
        return _shallow_dict(self)


class SqlJobStore:
    """The store's statements, written once with ``?`` placeholders; a subclass gives the
    connection (:meth:`_execute`, :meth:`_transaction`) and the schema. ``shared``: several
    instances use it (no marking at open; orphans by heartbeat)."""

    shared = False
    _lock: threading.Lock

    # -------------------------------------------------------------- dialect hooks
    def _execute(self, sql: str, args: tuple = ()) -> tuple[list[tuple], int]:
        """Run one statement (autocommit); its rows and rowcount."""
        raise NotImplementedError

    def _transaction(self, statements: Any) -> Any:
        """Run ``statements(execute)`` in one transaction that also locks the fleets table
        against other claimers; its return value."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    # -------------------------------------------------------------- jobs
    def _mark_interrupted(self) -> list[str]:
        marks = ",".join("?" * len(LIVE_STATES))
        rows, _ = self._execute(f"SELECT id FROM jobs WHERE state IN ({marks})", LIVE_STATES)
        self._execute(
            f"UPDATE jobs SET state='interrupted', updated=? WHERE state IN ({marks})",
            (time.time(), *LIVE_STATES),
        )
        return [r[0] for r in rows]

    def add(
        self, job_id: str, spec: dict[str, Any], log_path: str, state: str = "queued",
        owner: str = "", fleet: str = "",
    ) -> None:  # fmt: skip
        """A new job; raises ValueError if the id exists."""
        now = time.time()
        if self.get(job_id) is not None:
            raise ValueError(f"id: job {job_id!r} exists")
        self._execute(
            "INSERT INTO jobs (id, spec, state, created, updated, log_path, owner, fleet) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
            (job_id, _dump(spec), state, now, now, str(log_path), owner, fleet),
        )

    def update(
        self,
        job_id: str,
        *,
        state: str | None = None,
        progress: dict[str, Any] | None = None,
        result: dict[str, Any] | None = None,
        error: str | None = None,
        owner: str | None = None,
    ) -> None:
        """Change some fields of a job (and its ``updated`` time); KeyError if unknown."""
        sets, args = ["updated=?"], [time.time()]
        for col, val in (("state", state), ("error", error), ("owner", owner)):
            if val is not None:
                sets.append(f"{col}=?")
                args.append(val)
        for col, val in (("progress", progress), ("result", result)):
            if val is not None:
                sets.append(f"{col}=?")
                args.append(_dump(val))
        _, n = self._execute(f"UPDATE jobs SET {', '.join(sets)} WHERE id=?", (*args, job_id))
        if n == 0:
            raise KeyError(job_id)

    def get(self, job_id: str) -> JobRecord | None:
        rows, _ = self._execute(f"SELECT {_JOB_COLUMNS} FROM jobs WHERE id=?", (job_id,))
        return _record(rows[0]) if rows else None

    def list(self) -> list[JobRecord]:
        """All jobs, oldest first."""
        rows, _ = self._execute(f"SELECT {_JOB_COLUMNS} FROM jobs ORDER BY created, id")
        return [_record(r) for r in rows]

    def fleet_jobs(self, fleet_id: str) -> list[JobRecord]:
        """The jobs of one fleet, in the fleet's machine order (their ids sort so)."""
        rows, _ = self._execute(
            f"SELECT {_JOB_COLUMNS} FROM jobs WHERE fleet=? ORDER BY id", (fleet_id,)
        )
        return [_record(r) for r in rows]

    # -------------------------------------------------------------- instances
    def heartbeat(self, instance: str) -> None:
        """``instance`` is alive now."""
        now = time.time()
        _, n = self._execute("UPDATE instances SET heartbeat=? WHERE id=?", (now, instance))
        if n == 0:
            self._execute("INSERT INTO instances (id, heartbeat) VALUES (?, ?)", (instance, now))

    def instances(self, alive_within_s: float) -> list[str]:
        """Instances whose heartbeat is at most ``alive_within_s`` s old."""
        rows, _ = self._execute(
            "SELECT id FROM instances WHERE heartbeat>=? ORDER BY id",
            (time.time() - alive_within_s,),
        )
        return [r[0] for r in rows]

    def orphans(self, stale_s: float) -> list[JobRecord]:
        """Jobs nobody runs: live, or a fleet's job left ``interrupted`` (its instance stopped),
        with owner '' or an owner whose heartbeat is older than ``stale_s`` s (it died: kill -9,
        OOM, host lost; or it stopped)."""
        marks = ",".join("?" * len(LIVE_STATES))
        rows, _ = self._execute(
            f"SELECT {_JOB_COLUMNS} FROM jobs WHERE (state IN ({marks}) OR (fleet<>'' AND "
            "state='interrupted')) AND (owner='' OR owner NOT IN (SELECT id FROM instances "
            "WHERE heartbeat>=?)) ORDER BY id",
            (*LIVE_STATES, time.time() - stale_s),
        )
        return [_record(r) for r in rows]

    def claim(self, job_id: str, instance: str, expect_owner: str, expect_state: str) -> bool:
        """Compare and set: ``job_id`` becomes ``instance``'s (state ``queued``) if its owner
        and state are still the expected ones; whether this call took it."""
        _, n = self._execute(
            "UPDATE jobs SET owner=?, state='queued', updated=? WHERE id=? AND owner=? AND state=?",
            (instance, time.time(), job_id, expect_owner, expect_state),
        )
        return n == 1

    def claim_pending(self, fleet_id: str, instance: str, max_live: int) -> str | None:
        """Take one ``pending`` job of the fleet for ``instance`` if fewer than ``max_live`` of
        its jobs are live (over every instance); the job id or None. Serialised against the
        other instances' claims (the fleet's concurrency bound holds across instances)."""
        marks = ",".join("?" * len(LIVE_STATES))

        def statements(execute: Any) -> str | None:
            rows, _ = execute(
                f"SELECT COUNT(*) FROM jobs WHERE fleet=? AND state IN ({marks})",
                (fleet_id, *LIVE_STATES),
            )
            if rows[0][0] >= max_live:
                return None
            rows, _ = execute(
                "SELECT id FROM jobs WHERE fleet=? AND state=? ORDER BY id LIMIT 1",
                (fleet_id, PENDING),
            )
            if not rows:
                return None
            job_id = rows[0][0]
            execute(
                "UPDATE jobs SET owner=?, state='queued', updated=? WHERE id=?",
                (instance, time.time(), job_id),
            )
            return job_id

        return self._transaction(statements)

    # -------------------------------------------------------------- fleets
    def add_fleet(self, fleet_id: str, spec: dict[str, Any], owner: str = "") -> None:
        if self.get_fleet(fleet_id) is not None:
            raise ValueError(f"id: fleet {fleet_id!r} exists")
        now = time.time()
        self._execute(
            "INSERT INTO fleets (id, spec, state, created, updated, progress, owner) "
            "VALUES (?, ?, 'running', ?, ?, '{}', ?)",
            (fleet_id, _dump(spec), now, now, owner),
        )

    def update_fleet(
        self, fleet_id: str, *, state: str | None = None, progress: dict | None = None,
        report: dict | None = None, error: str | None = None, owner: str | None = None,
    ) -> None:  # fmt: skip
        sets, args = ["updated=?"], [time.time()]
        for col, val in (("state", state), ("error", error), ("owner", owner)):
            if val is not None:
                sets.append(f"{col}=?")
                args.append(val)
        for col, val in (("progress", progress), ("report", report)):
            if val is not None:
                sets.append(f"{col}=?")
                args.append(_dump(val))
        _, n = self._execute(f"UPDATE fleets SET {', '.join(sets)} WHERE id=?", (*args, fleet_id))
        if n == 0:
            raise KeyError(fleet_id)

    def claim_fleet(self, fleet_id: str, instance: str, expect_owner: str) -> bool:
        """Compare and set of the fleet's coordinator (the instance that writes its report)."""
        _, n = self._execute(
            "UPDATE fleets SET owner=?, updated=? WHERE id=? AND owner=?",
            (instance, time.time(), fleet_id, expect_owner),
        )
        return n == 1

    def get_fleet(self, fleet_id: str) -> FleetRecord | None:
        rows, _ = self._execute(f"SELECT {_FLEET_COLUMNS} FROM fleets WHERE id=?", (fleet_id,))
        return _fleet(rows[0]) if rows else None

    def list_fleets(self) -> list[FleetRecord]:
        rows, _ = self._execute(f"SELECT {_FLEET_COLUMNS} FROM fleets ORDER BY created, id")
        return [_fleet(r) for r in rows]


_SQLITE_SCHEMA = (
    """CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, spec TEXT NOT NULL, state TEXT NOT NULL, created REAL NOT NULL,
    updated REAL NOT NULL, progress TEXT NOT NULL DEFAULT '{}', result TEXT,
    log_path TEXT NOT NULL, error TEXT NOT NULL DEFAULT '', owner TEXT NOT NULL DEFAULT '',
    fleet TEXT NOT NULL DEFAULT '')""",
    """CREATE TABLE IF NOT EXISTS fleets (
    id TEXT PRIMARY KEY, spec TEXT NOT NULL, state TEXT NOT NULL, created REAL NOT NULL,
    updated REAL NOT NULL, progress TEXT NOT NULL DEFAULT '{}', report TEXT,
    error TEXT NOT NULL DEFAULT '', owner TEXT NOT NULL DEFAULT '')""",
    "CREATE TABLE IF NOT EXISTS instances (id TEXT PRIMARY KEY, heartbeat REAL NOT NULL)",
)


class JobStore(SqlJobStore):
    """SQLite: ``JobStore(path)``; ``path`` ``:memory:`` for tests. See the module docstring."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            for stmt in _SQLITE_SCHEMA:
                self._db.execute(stmt)
            # a store of an earlier release: the columns of several instances and fleets
            have = {r[1] for r in self._db.execute("PRAGMA table_info(jobs)")}
            for col in ("owner", "fleet"):
                if col not in have:
                    self._db.execute(f"ALTER TABLE jobs ADD COLUMN {col} TEXT NOT NULL DEFAULT ''")
        self.interrupted_at_open = self._mark_interrupted()

    def _execute(self, sql: str, args: tuple = ()) -> tuple[list[tuple], int]:
        with self._lock:
            cur = self._db.execute(sql, args)
            return cur.fetchall(), cur.rowcount

    def _transaction(self, statements: Any) -> Any:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:

                def execute(sql: str, args: tuple = ()) -> tuple[list[tuple], int]:
                    cur = self._db.execute(sql, args)
                    return cur.fetchall(), cur.rowcount

                out = statements(execute)
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")
            return out

    def close(self) -> None:
        with self._lock:
            self._db.close()


def open_store(url: str | Path) -> SqlJobStore:
    """``postgresql://...`` -> :class:`~services.jobs.postgres_store.PostgresJobStore`, any
    other value a SQLite file path."""
    s = str(url)
    if s.startswith(("postgresql://", "postgres://")):
        from services.jobs.postgres_store import PostgresJobStore

        return PostgresJobStore(s)
    return JobStore(s)


def _record(row: tuple) -> JobRecord:
    jid, spec, state, created, updated, progress, result, log_path, error, owner, fleet = row
    return JobRecord(
        id=jid, spec=json.loads(spec), state=state, created=created, updated=updated,
        progress=json.loads(progress or "{}"),
        result=None if result is None else json.loads(result),
        log_path=log_path, error=error, owner=owner or "", fleet=fleet or "",
    )  # fmt: skip


def _fleet(row: tuple) -> FleetRecord:
    fid, spec, state, created, updated, progress, report, error, owner = row
    return FleetRecord(
        id=fid, spec=json.loads(spec), state=state, created=created, updated=updated,
        progress=json.loads(progress or "{}"),
        report=None if report is None else json.loads(report), error=error, owner=owner or "",
    )  # fmt: skip
