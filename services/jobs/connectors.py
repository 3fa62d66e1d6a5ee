"""How a job reaches its axis: over Zenoh (:class:`HalConnector`, optionally starting an embedded
simulated node) or in process (:class:`LocalConnector`, tests and benchmarks)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hal.lease import LeaseReply, LeaseRequest, LeaseTable
from optimizer.experiment_client import ExperimentClient
from services.jobs.errors import AxisUnavailable, JobFailed
from services.jobs.spec import AxisSpec

__all__ = ["AxisLink", "HalConnector", "LocalConnector", "hal_link"]


@dataclass
class AxisLink:
    """One axis as the runner needs it: the experiment client, how to abort the running
    experiment (``abort(experiment_id) -> bool``), how to wait until a lost axis is back
    (``wait_for(timeout_s) -> bool``; None: an in-process axis is never lost), the axis lease
    (``lease(LeaseRequest) -> LeaseReply``) and where the axis is (``endpoint``, for messages)."""

    client: ExperimentClient
    lease: Callable[[LeaseRequest], LeaseReply]
    abort: Callable[[str | None], bool] | None = None
    wait_for: Callable[[float], bool] | None = None
    endpoint: str = "in process"


def hal_link(hal: Any, axis: AxisSpec, timeout_s: float, endpoint: str) -> AxisLink:
    """The link to ``axis`` over the :class:`hal.client.HalClient` ``hal``."""
    from optimizer.experiment_client import HalAxisClient

    m, a = axis.machine, axis.axis
    return AxisLink(
        client=HalAxisClient(hal, m, a, timeout_s=timeout_s),
        lease=lambda req: hal.lease(m, a, req),
        abort=lambda eid: hal.abort(m, a, eid),
        wait_for=lambda t: hal.wait_for_axis(m, a, t),
        endpoint=endpoint,
    )


class HalConnector:
    """Links to axes over Zenoh: one :class:`hal.client.HalClient` per endpoint, shared by jobs.

    ``endpoint`` overrides every spec's ``axis.endpoint``. ``"embedded"`` starts a simulated node
    subprocess per ``(machine, axis)`` (:class:`services.embedded.EmbeddedAxis`) on first use,
    stopped by :meth:`close`. ``timeout_s``: per experiment call (s). ``tls``: certificate files
    for ``tls/`` endpoints (:class:`hal.zenoh_config.TlsFiles`).
    """

    def __init__(
        self,
        endpoint: str | None = None,
        timeout_s: float = 30.0,
        find_timeout_s: float = 10.0,
        tls: Any = None,
    ) -> None:
        self.endpoint = endpoint
        self.tls = tls
        self.timeout_s = float(timeout_s)
        self.find_timeout_s = float(find_timeout_s)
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
        """The link once the axis's node is seen; :class:`AxisUnavailable` naming the endpoint
        when it is not within ``find_timeout_s`` (an embedded node that exits at start-up
        raises :class:`services.embedded.EmbeddedAxisError` with its message at once)."""
        from hal.client import HalClient

        endpoint = self.resolve(axis)
        with self._lock:
            hal = self._clients.get(endpoint)
            if hal is None:
                hal = self._clients[endpoint] = HalClient(endpoint, tls=self.tls)
        if not hal.wait_for_axis(axis.machine, axis.axis, self.find_timeout_s):
            raise AxisUnavailable(
                f"axis {axis.machine}/{axis.axis}: no node answers at {endpoint} (no liveliness "
                f"token within {self.find_timeout_s:g} s)"
            )
        return hal_link(hal, axis, self.timeout_s, endpoint)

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
        self._leases: dict[tuple[str, str], LeaseTable] = {}

    def link(self, axis: AxisSpec) -> AxisLink:
        try:
            client = self.clients[(axis.machine, axis.axis)]
        except KeyError:
            raise JobFailed(f"axis: no local axis {axis.machine}/{axis.axis}") from None

        def abort(_eid: str | None) -> bool:
            client.axis.abort()
            return True

        table = self._leases.setdefault((axis.machine, axis.axis), LeaseTable())
        return AxisLink(client=client, lease=table.handle, abort=abort)

    def close(self) -> None:
        return None
