"""Axis leases: one owner (a job, or one REST measurement) holds an axis at a time, across
processes and hosts.

The node keeps the table and serves it on ``settle/v1/axis/<machine>/<axis>/lease``
(:mod:`hal.node`); an owner *acquires* with a time to live and acquires again well inside it to
renew; a crashed or frozen owner stops renewing and its lease lapses after ``ttl_s``. A second
owner is refused with who holds the axis and since when. A restarted node starts with an empty
table, and the holder's next renewal takes the axis again.

The node also enforces it: while a lease is held, an experiment or FRF request is refused
(``busy``) unless it names the holder in its selector (``...?lease=<owner>``), which
:class:`hal.client.HalClient` adds for an axis whose lease it acquired.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from hal.messages import SCHEMA_VERSION

__all__ = ["LeaseRequest", "LeaseReply", "LeaseTable", "busy_message", "DEFAULT_TTL_S"]

# a crashed owner frees the axis within this (s); renewals every third of it
DEFAULT_TTL_S = 5.0


class LeaseRequest(BaseModel):
    """``acquire`` (or renew, by the holder) for ``ttl_s`` s, or ``release``."""

    model_config = ConfigDict(extra="forbid")
    schema_version: Literal[1] = SCHEMA_VERSION
    op: Literal["acquire", "release"]
    owner: str = Field(min_length=1, max_length=200)
    ttl_s: float = Field(default=DEFAULT_TTL_S, gt=0, le=3600, allow_inf_nan=False)


class LeaseReply(BaseModel):
    """``granted``: the requester holds the axis now (acquire) or no longer (release);
    ``owner`` / ``since`` (unix s): who holds it after the request; ``expires_in_s``."""

    model_config = ConfigDict(extra="forbid")
    schema_version: int = SCHEMA_VERSION
    granted: bool
    owner: str | None = None
    since: float | None = None
    expires_in_s: float = 0.0


class LeaseTable:
    """The lease of one axis; thread-safe. ``clock`` is monotonic (s), for tests."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._owner: str | None = None
        self._since = 0.0
        self._expires = 0.0

    def holder(self) -> LeaseReply | None:
        """Who holds the axis now (``granted`` False: for whoever asks), or None."""
        now = self._clock()
        with self._lock:
            if self._owner is None or now >= self._expires:
                return None
            return LeaseReply(granted=False, owner=self._owner, since=self._since,
                              expires_in_s=self._expires - now)  # fmt: skip

    def handle(self, req: LeaseRequest) -> LeaseReply:
        now = self._clock()
        with self._lock:
            if self._owner is not None and now >= self._expires:
                self._owner = None  # lapsed: its owner stopped renewing
            if req.op == "acquire":
                if self._owner in (None, req.owner):
                    if self._owner is None:
                        self._since = time.time()
                    self._owner, self._expires = req.owner, now + req.ttl_s
                granted = self._owner == req.owner
            else:
                granted = self._owner in (None, req.owner)
                if self._owner == req.owner:
                    self._owner = None
            if self._owner is None:
                return LeaseReply(granted=granted)
            return LeaseReply(
                granted=granted, owner=self._owner, since=self._since,
                expires_in_s=max(self._expires - now, 0.0),
            )  # fmt: skip


def busy_message(machine: str, axis: str, reply: LeaseReply) -> str:
    """``axis wb-001/x is busy: job <owner> since <UTC time>``."""
    since = (
        "?"
        if reply.since is None
        else datetime.fromtimestamp(reply.since, UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
    )
    return f"axis {machine}/{axis} is busy: job {reply.owner} since {since}"
