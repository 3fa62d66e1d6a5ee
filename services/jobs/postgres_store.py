"""The job store in PostgreSQL (psycopg 3): the store several service instances share.

Same interface and statements as the SQLite store (:class:`services.jobs.store.SqlJobStore`);
``shared``: opening it marks nothing ``interrupted`` (the other instances' jobs are live), a job
is picked up when its owner's heartbeat is stale. ``claim_pending`` locks the ``fleets`` table
(``LOCK TABLE ... IN SHARE ROW EXCLUSIVE MODE``) in its transaction, so a fleet's concurrency
bound holds across instances.

The database restarting (or the link dropping) is waited out: a statement that finds its
connection gone reconnects and is sent again, for up to ``reconnect_s`` (then the error goes to
the caller, whose next call tries again). Sent again only when the connection was lost before
its answer, which after a server restart means the server never ran it (its transaction died
with the old server process); a link cut mid-commit could in principle have run it once.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from services.jobs.store import SqlJobStore

__all__ = ["PostgresJobStore"]

_T = TypeVar("_T")

_SCHEMA = (
    """CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, spec TEXT NOT NULL, state TEXT NOT NULL,
    created DOUBLE PRECISION NOT NULL, updated DOUBLE PRECISION NOT NULL,
    progress TEXT NOT NULL DEFAULT '{}', result TEXT, log_path TEXT NOT NULL,
    error TEXT NOT NULL DEFAULT '', owner TEXT NOT NULL DEFAULT '',
    fleet TEXT NOT NULL DEFAULT '')""",
    """CREATE TABLE IF NOT EXISTS fleets (
    id TEXT PRIMARY KEY, spec TEXT NOT NULL, state TEXT NOT NULL,
    created DOUBLE PRECISION NOT NULL, updated DOUBLE PRECISION NOT NULL,
    progress TEXT NOT NULL DEFAULT '{}', report TEXT, error TEXT NOT NULL DEFAULT '',
    owner TEXT NOT NULL DEFAULT '')""",
    """CREATE TABLE IF NOT EXISTS instances (
    id TEXT PRIMARY KEY, heartbeat DOUBLE PRECISION NOT NULL)""",
)
# several instances creating the schema at once: serialise on one advisory lock
_SCHEMA_LOCK = 716_001


def _pg(sql: str) -> str:
    """Our ``?`` placeholders as psycopg's ``%s``."""
    return sql.replace("%", "%%").replace("?", "%s")


class PostgresJobStore(SqlJobStore):
    """``PostgresJobStore("postgresql://user@host:port/db")``; see the module docstring."""

    shared = True

    def __init__(self, url: str, reconnect_s: float = 30.0) -> None:
        import psycopg

        self.path = url
        self.reconnect_s = float(reconnect_s)
        self.reconnects = 0  # connections opened again after a loss (for tests and logs)
        self._lock = threading.Lock()
        try:
            self._db = psycopg.connect(url, autocommit=True)
        except psycopg.OperationalError as exc:
            raise ValueError(f"store: cannot connect to {url}: {str(exc).strip()}") from None
        with self._lock, self._db.transaction():
            self._db.execute("SELECT pg_advisory_xact_lock(%s)", (_SCHEMA_LOCK,))
            for stmt in _SCHEMA:
                self._db.execute(stmt)
        self.interrupted_at_open: list[str] = []

    def _retrying(self, work: Callable[[], _T]) -> _T:
        """``work()`` under the lock; on a lost connection reconnect and run it again, every
        0.2 s for up to ``reconnect_s`` (module docstring)."""
        import psycopg

        deadline = time.monotonic() + self.reconnect_s
        with self._lock:
            while True:
                try:
                    return work()
                except psycopg.OperationalError:
                    if not self._db.broken and not self._db.closed:
                        raise  # an error of the statement itself, not of the link
                    if time.monotonic() >= deadline:
                        raise
                self._reconnect(deadline)

    def _reconnect(self, deadline: float) -> None:
        import psycopg

        while True:
            try:
                self._db = psycopg.connect(self.path, autocommit=True, connect_timeout=2)
                self.reconnects += 1
                return
            except psycopg.OperationalError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.2)

    def _run(self, sql: str, args: tuple = ()) -> tuple[list[tuple], int]:
        """One statement on the current connection (the caller holds the lock)."""
        cur = self._db.execute(_pg(sql), args)
        rows = cur.fetchall() if cur.description is not None else []
        return rows, cur.rowcount

    def _execute(self, sql: str, args: tuple = ()) -> tuple[list[tuple], int]:
        return self._retrying(lambda: self._run(sql, args))

    def _transaction(self, statements: Any) -> Any:
        def work() -> Any:
            with self._db.transaction():
                self._db.execute("LOCK TABLE fleets IN SHARE ROW EXCLUSIVE MODE")
                return statements(self._run)

        return self._retrying(work)

    def close(self) -> None:
        with self._lock:
            self._db.close()
