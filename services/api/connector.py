"""Axis links for the job runner over the service's one Zenoh session.

The runner's own :class:`services.jobs.connectors.HalConnector` opens a session per endpoint; the
service already holds one (opened and closed by the app's lifespan), so its jobs share it. A
spec's ``axis.endpoint`` is therefore not used here: the service talks to the axes its session
reaches (``settle serve --endpoint ...``).
"""

from __future__ import annotations

from hal.client import HalClient
from optimizer.experiment_client import HalAxisClient
from services.jobs.connectors import AxisLink
from services.jobs.spec import AxisSpec


class SharedHalConnector:
    """``link(axis)`` over ``hal``; ``close()`` leaves the session to its owner."""

    def __init__(self, hal: HalClient, timeout_s: float = 30.0) -> None:
        self.hal = hal
        self.timeout_s = float(timeout_s)

    def link(self, axis: AxisSpec) -> AxisLink:
        hal, m, a = self.hal, axis.machine, axis.axis
        return AxisLink(
            client=HalAxisClient(hal, m, a, timeout_s=self.timeout_s),
            abort=lambda eid: hal.abort(m, a, eid),
            wait_for=lambda t: hal.wait_for_axis(m, a, t),
        )

    def close(self) -> None:
        return None
