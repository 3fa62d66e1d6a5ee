"""The job store in PostgreSQL (psycopg 3): the store several service instances share.

Same interface and statements as the SQLite store (:class:`services.jobs.store.SqlJobStore`);
``shared``: opening it marks nothing ``interrupted`` (the other instances' jobs are live), a job
is picked up when its owner's heartbeat is stale. ``claim_pending`` locks the ``fleets`` table
(``LOCK TABLE ... IN SHARE ROW EXCLUSIVE MODE``) in its transaction, so a fleet's concurrency
bound holds across instances.
"""

from __future__ import annotations

import threading
from typing import Any

from services.jobs.store import SqlJobStore

__all__ = ["PostgresJobStore"]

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

    def __init__(self, url: str) -> None:
        import psycopg

        self.path = url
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

    def _execute(self, sql: str, args: tuple = ()) -> tuple[list[tuple], int]:
        with self._lock:
            cur = self._db.execute(_pg(sql), args)
            rows = cur.fetchall() if cur.description is not None else []
            return rows, cur.rowcount

    def _transaction(self, statements: Any) -> Any:
        with self._lock, self._db.transaction():
            self._db.execute("LOCK TABLE fleets IN SHARE ROW EXCLUSIVE MODE")

            def execute(sql: str, args: tuple = ()) -> tuple[list[tuple], int]:
                cur = self._db.execute(_pg(sql), args)
                rows = cur.fetchall() if cur.description is not None else []
                return rows, cur.rowcount

            return statements(execute)

    def close(self) -> None:
        with self._lock:
            self._db.close()
