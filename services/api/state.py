"""The objects one service process shares between requests, and the dependencies that hand them
to routes. Created and closed by the app's lifespan (:mod:`services.api.app`)."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, Request

from hal.client import HalClient
from services.api.settings import ApiSettings


@dataclass
class ServiceState:
    """``jobs`` is the :class:`services.jobs.manager.JobManager` of this process."""

    settings: ApiSettings
    hal: HalClient
    jobs: Any
    _frf_axes: set[tuple[str, str]] = field(default_factory=set)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def claim_axis(self, machine: str, axis: str) -> bool:
        """Reserve an axis for one REST measurement; False if one is already running on it."""
        with self._lock:
            if (machine, axis) in self._frf_axes:
                return False
            self._frf_axes.add((machine, axis))
            return True

    def release_axis(self, machine: str, axis: str) -> None:
        with self._lock:
            self._frf_axes.discard((machine, axis))

    def measuring(self, machine: str, axis: str) -> bool:
        with self._lock:
            return (machine, axis) in self._frf_axes

    def job_on_axis(self, machine: str, axis: str) -> str | None:
        """The id of the job that holds the axis now, or None."""
        live = ("running", "paused", "waiting_for_axis")
        for rec in self.jobs.list():
            spec_axis = (rec.get("spec") or {}).get("axis") or {}
            if rec["state"] in live and (spec_axis.get("machine"), spec_axis.get("axis")) == (
                machine,
                axis,
            ):
                return rec["id"]
        return None


async def get_state(request: Request) -> ServiceState:
    """``async``: a plain attribute read, not worth a thread-pool round trip per request."""
    return request.app.state.service


State = Annotated[ServiceState, Depends(get_state)]
