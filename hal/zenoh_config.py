"""Zenoh session configuration shared by the HAL node and client (DESIGN.md §8).

Peer mode on explicit endpoints, multicast and gossip scouting off: who talks to whom is decided by
the ``listen`` / ``connect`` lists, never by the network. ``lease_ms`` is the link lease this side
announces: a peer that hears nothing from us for that long drops the link and our liveliness tokens,
so the node's lease bounds how fast a frozen node is seen (2000 ms -> ~2.0 s measured here;
the default 1500 ms keeps that within ~2 s).

Shared memory is off by default. HAL messages are small (the reference experiment's result is
~25 KB, an FRF a few KB), where shared memory saves a fraction of a millisecond (DESIGN.md §8:
~0.5 ms on 100 KB) against a 2 ms budget; in exchange its segments under /dev/shm outlive a
SIGKILLed node (which the watchdog and the tests do on purpose) and compete for Docker's 64 MB
/dev/shm. ``shm=True`` turns it on for deployments that move large traces.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence

import zenoh

DEFAULT_LEASE_MS = 1500


# locator = protocol/address[:port], as zenoh writes them (tcp/127.0.0.1:7447, udp/[::1]:7447)
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/[^\s/].*$")


def check_endpoint(name: str, endpoint: str) -> str:
    """``endpoint`` if zenoh can parse it as a locator, else ``ValueError`` naming ``name``."""
    if not _ENDPOINT.match(endpoint):
        raise ValueError(f"{name}: expected an endpoint like tcp/127.0.0.1:7447, got {endpoint!r}")
    return endpoint


def session_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    lease_ms: int = DEFAULT_LEASE_MS,
    shm: bool = False,
    mode: str = "peer",
) -> zenoh.Config:
    """A peer-mode config on exactly these endpoints (``tcp/127.0.0.1:7447`` style).

    ``mode="client"``: a session that only connects to routers (``settle router``, zenohd),
    which broker between their clients and the peers connected to them; it cannot listen.

    Raises ``ValueError`` naming ``listen``/``connect`` for an endpoint zenoh cannot parse, so
    callers report one line instead of zenoh's JSON5 error."""
    for name, endpoints in (("listen", listen), ("connect", connect)):
        for ep in endpoints:
            check_endpoint(name, ep)
    if mode not in ("peer", "client"):
        raise ValueError(f"mode: expected 'peer' or 'client', got {mode!r}")
    if mode == "client" and listen:
        raise ValueError("listen: a client session connects to routers only, it cannot listen")
    if lease_ms < 100:
        raise ValueError(f"lease_ms: {lease_ms} is too short (>= 100 ms)")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shm)))
    # A restarted node should be found again quickly: retry the connect endpoints often.
    conf.insert_json5(
        "connect/retry",
        json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}),
    )
    return conf
