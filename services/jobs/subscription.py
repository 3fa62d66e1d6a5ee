"""One reader's view of a job's events: bounded, coalescing, never slowing the job.

A job emits an ``experiment`` event per experiment (~60-90 a second flat out) and an
``iteration`` / ``tau_step`` per optimiser step. A reader that is behind does not need each of
them, only the latest: so a progress event replaces a pending one of its kind (its
``data["coalesced"]`` says how many it stands for) as long as no other event (a ``phase``,
``state``, ``baseline``, ``result``) came in between, which keeps those in order. Past
``maxlen`` pending events the oldest are dropped and the reader gets one ``dropped`` event
(``data["events"]``: how many) first. :meth:`put` is O(1)-ish and never blocks: the job thread
calls it.
"""

from __future__ import annotations

import collections
import queue
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["Subscription", "COALESCED_KINDS"]

COALESCED_KINDS = frozenset({"experiment", "iteration", "tau_step"})


class Subscription:
    """``put(event)`` from the job; ``get`` / ``drain`` from the reader (thread-safe).

    ``on_ready``: called (outside the lock, on the putting thread) when an event arrives at an
    empty subscription — an asyncio reader passes ``loop.call_soon_threadsafe(flag.set)``."""

    def __init__(self, maxlen: int = 256, on_ready: Callable[[], None] | None = None) -> None:
        self.maxlen = int(maxlen)
        self.on_ready = on_ready
        self._pending: collections.deque[dict[str, Any]] = collections.deque()
        self._dropped = 0
        self._cond = threading.Condition()

    def put(self, event: dict[str, Any]) -> None:
        with self._cond:
            was_empty = not self._pending and not self._dropped
            if event["kind"] in COALESCED_KINDS:
                event = self._coalesce(event)
            self._pending.append(event)
            while len(self._pending) > self.maxlen:
                self._pending.popleft()
                self._dropped += 1
            self._cond.notify()
        if was_empty and self.on_ready is not None:
            self.on_ready()

    def _coalesce(self, event: dict[str, Any]) -> dict[str, Any]:
        """``event``, standing also for a pending one of its kind that it may replace."""
        for i in range(len(self._pending) - 1, -1, -1):
            old = self._pending[i]
            if old["kind"] not in COALESCED_KINDS:
                break
            if old["kind"] == event["kind"]:
                del self._pending[i]
                n = old["data"].get("coalesced", 1) + 1
                return {**event, "data": {**event["data"], "coalesced": n}}
        return event

    def drain(self) -> list[dict[str, Any]]:
        """Every pending event, oldest first (a ``dropped`` summary first if any were)."""
        with self._cond:
            out = list(self._pending)
            self._pending.clear()
            if self._dropped:
                out.insert(0, {"kind": "dropped", "data": {"events": self._dropped}})
                self._dropped = 0
            return out

    def get(self, block: bool = True, timeout: float | None = None) -> dict[str, Any]:
        """The oldest pending event; :class:`queue.Empty` when none came within ``timeout``."""
        with self._cond:
            if block and not self._cond.wait_for(lambda: self._pending or self._dropped, timeout):
                raise queue.Empty
            if self._dropped:
                n, self._dropped = self._dropped, 0
                return {"kind": "dropped", "data": {"events": n}}
            if not self._pending:
                raise queue.Empty
            return self._pending.popleft()

    def empty(self) -> bool:
        with self._cond:
            return not self._pending and not self._dropped
