"""How a job reaches its axis: over Zenoh (:class:`HalConnector`, optionally starting an embedded
simulated node) or in process (:class:`LocalConnector`, tests and benchmarks)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from optimizer.experiment_client import ExperimentClient
from services.jobs.errors import JobFailed
from services.jobs.spec import AxisSpec

__all__ = ["AxisLink", "HalConnector", "LocalConnector"]


@dataclass
class AxisLink:
    """One axis as the runner needs it: the experiment client, how to abort the running
    experiment (``abort(experiment_id) -> bool``) and how to wait until a lost axis is back
    (``wait_for(timeout_s) -> bool``); either may be None (an in-process axis is never lost)."""

    client: ExperimentClient
    abort: Callable[[str | None], bool] | None = None
    wait_for: Callable[[float], bool] | None = None


class HalConnector:
    """Links to axes over Zenoh: one :class:`hal.client.HalClient` per endpoint, shared by jobs.

    ``endpoint`` overrides every spec's ``axis.endpoint``. ``"embedded"`` starts a simulated node
    subprocess per ``(machine, axis)`` (:class:`services.embedded.EmbeddedAxis`) on first use,
    stopped by :meth:`close`. ``timeout_s``: per experiment call (s).
    """

    def __init__(self, endpoint: str | None = None, timeout_s: float = 30.0) -> None:
        self.endpoint = endpoint
        self.timeout_s = float(timeout_s)
        self._clients: dict[str, Any] = {}
        self._embedded: dict[tuple[str, str], Any] = {}
        self._lock = threading.Lock()

    def resolve(self, axis: AxisSpec) -> str:
        """The endpoint a job on ``axis`` talks to (starting the embedded node if needed)."""
        endpoint = self.endpoint or axis.endpoint
        if endpoint != "embedded":
            return endpoint
        from services.embedded import EmbeddedAxis

        with self._lock:
            emb = self._embedded.get((axis.machine, axis.axis))
            if emb is None or not emb.alive():
                emb = EmbeddedAxis(axis.machine, axis.axis).start()
                self._embedded[(axis.machine, axis.axis)] = emb
            return emb.endpoint

    def link(self, axis: AxisSpec) -> AxisLink:
        from hal.client import HalClient
        from optimizer.experiment_client import HalAxisClient

        endpoint = self.resolve(axis)
        with self._lock:
            hal = self._clients.get(endpoint)
            if hal is None:
                hal = self._clients[endpoint] = HalClient(endpoint)
        m, a = axis.machine, axis.axis
        return AxisLink(
            client=HalAxisClient(hal, m, a, timeout_s=self.timeout_s),
            abort=lambda eid: hal.abort(m, a, eid),
            wait_for=lambda t: hal.wait_for_axis(m, a, t),
        )

    def close(self) -> None:
        with self._lock:
            clients, self._clients = list(self._clients.values()), {}
            embedded, self._embedded = list(self._embedded.values()), {}
        for c in clients:
            c.close()
        for e in embedded:
            e.stop()


class LocalConnector:
    """In-process axes (tests, benchmarks): ``{(machine, axis): AxisClient}``."""

    def __init__(self, clients: dict[tuple[str, str], Any]) -> None:
        self.clients = clients

    def link(self, axis: AxisSpec) -> AxisLink:
        try:
            client = self.clients[(axis.machine, axis.axis)]
        except KeyError:
            raise JobFailed(f"axis: no local axis {axis.machine}/{axis.axis}") from None

        def abort(_eid: str | None) -> bool:
            client.axis.abort()
            return True

        return AxisLink(client=client, abort=abort)

    def close(self) -> None:
        return None
