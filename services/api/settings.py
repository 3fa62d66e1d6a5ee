"""What one service process is configured with: Zenoh endpoints, the runs directory, the token."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from hal.zenoh_config import DEFAULT_LEASE_MS, TlsFiles

TOKEN_ENV = "SETTLE_API_TOKEN"
WORKERS_ENV = "SETTLE_JOB_WORKERS"


def workers_from_env() -> str:
    """Where jobs run: ``process`` (default: a worker process per job, see
    :mod:`services.jobs.worker`) or ``thread`` (in the service's process: no ~1.3 s of CPU to
    start a worker, but every HTTP request then takes GIL time from the job), from
    ``SETTLE_JOB_WORKERS``."""
    value = os.environ.get(WORKERS_ENV, "process") or "process"
    if value not in ("process", "thread"):
        raise ValueError(f"{WORKERS_ENV}: expected 'process' or 'thread', got {value!r}")
    return value


def token_from_env() -> str | None:
    """The bearer token from ``SETTLE_API_TOKEN``; None (no auth) when unset or empty."""
    return os.environ.get(TOKEN_ENV) or None


@dataclass(frozen=True)
class ApiSettings:
    """``connect``: HAL node / router endpoints (``tcp/127.0.0.1:7447``); ``runs_dir``: where
    job logs and the job store live — the data directory, the only place a spec's file paths
    may point into; ``token``: bearer token, None = no auth; ``tls``: certificate files for
    ``tls/`` Zenoh endpoints."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    runs_dir: Path = Path("runs")
    token: str | None = field(default_factory=token_from_env)
    lease_ms: int = DEFAULT_LEASE_MS
    sse_poll_s: float = 0.5
    hal_timeout_s: float = 30.0
    # request bodies above this are refused with 413 from the Content-Length alone (or once
    # that many bytes have streamed in), before parsing or authentication
    max_body_bytes: int = 1_000_000
    # state-changing requests without a token must name one of these hosts (plus loopback) in
    # Host: a page from elsewhere cannot reach us through a rebound DNS name
    allowed_hosts: tuple[str, ...] = ()
    max_live_jobs: int = 16
    tls: TlsFiles | None = None
    # several instances (issue 16): the job store (None: <runs_dir>/jobs.sqlite, or a
    # postgresql:// URL shared by the instances), the Zenoh session's mode ("client" when
    # ``connect`` lists routers) and this instance's id in the store (None: host-pid-random)
    store: str | None = None
    zenoh_mode: str = "peer"
    instance: str | None = None
    # an instance silent in the store for longer than this (s) is taken for dead: its jobs
    # are resumed by another (it beats every second)
    stale_s: float = 6.0
    # a client session's wait for its router at start-up (s; None: as long as it takes)
    router_wait_s: float | None = None
    # "process": each job in a worker process (needs ``connect`` endpoints, and no ``listen``:
    # the worker's own session reaches the nodes through them); "thread": in this process
    job_workers: str = field(default_factory=workers_from_env)
