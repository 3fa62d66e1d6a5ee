"""Axis links for the job runner over the service's one Zenoh session.

The runner's own :class:`services.jobs.connectors.HalConnector` opens a session per endpoint; the
service already holds one (opened and closed by the app's lifespan), so its jobs share it. A
spec's ``axis.endpoint`` is therefore not used here: the service talks to the axes its session
reaches (``settle serve --endpoint ...``).
"""

from __future__ import annotations

from hal.client import HalClient
from services.jobs.connectors import AxisLink, hal_link
from services.jobs.spec import AxisSpec


class SharedHalConnector:
    """``link(axis)`` over ``hal``; ``close()`` leaves the session to its owner."""

    def __init__(self, hal: HalClient, timeout_s: float = 30.0, endpoint: str = "") -> None:
        self.hal = hal
        self.timeout_s = float(timeout_s)
        self.endpoint = endpoint or "the service's Zenoh session"

    def link(self, axis: AxisSpec) -> AxisLink:
        return hal_link(self.hal, axis, self.timeout_s, self.endpoint)

    def close(self) -> None:
        return None
