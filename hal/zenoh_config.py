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

TLS (:class:`TlsFiles`, the ``--tls-*`` options of every Settle process): ``tls/host:port``
endpoints with PEM files. A listener presents ``cert``/``key``; a connecting side checks the
listener's certificate against ``ca`` (and its name: the endpoint's host must be in the
certificate's subjectAltName). With ``mtls`` both sides present a certificate signed by ``ca``
and a listener refuses a peer without one: then only holders of a certificate from that CA can
reach an axis.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

DEFAULT_LEASE_MS = 1500


# locator = protocol/address[:port], as zenoh writes them (tcp/127.0.0.1:7447, udp/[::1]:7447)
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/[^\s/].*$")


def check_endpoint(name: str, endpoint: str) -> str:
    """``endpoint`` if zenoh can parse it as a locator, else ``ValueError`` naming ``name``."""
    if not _ENDPOINT.match(endpoint):
        raise ValueError(f"{name}: expected an endpoint like tcp/127.0.0.1:7447, got {endpoint!r}")
    return endpoint


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of a TLS link: ``ca`` the root certificate the peers' certificates are
    checked against; ``cert`` / ``key`` this process's certificate and private key (a
    listener needs them; a connecting side with ``mtls``); ``mtls``: mutual TLS."""

    ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None
    mtls: bool = False

    def check(self) -> TlsFiles:
        """Self, or ``ValueError`` naming the option: a file that cannot be read, a
        certificate without its key (or the reverse), mutual TLS without all three."""
        for opt, path in (("--tls-ca", self.ca), ("--tls-cert", self.cert),
                          ("--tls-key", self.key)):  # fmt: skip
            if path is not None and not os.access(path, os.R_OK):
                raise ValueError(f"{opt}: cannot read {str(path)!r}")
        if (self.cert is None) != (self.key is None):
            raise ValueError("--tls-cert / --tls-key: give both (a certificate and its key)")
        if self.mtls and None in (self.ca, self.cert, self.key):
            raise ValueError("--tls-mtls: needs --tls-ca, --tls-cert and --tls-key")
        return self

    @staticmethod
    def arguments_of(tls: TlsFiles | None) -> list[str]:
        """The ``--tls-*`` options (:func:`add_tls_arguments`) that give a Settle process
        ``tls`` (none for None): how a parent passes its TLS files to a child it starts."""
        if tls is None:
            return []
        out: list[str] = []
        for opt, path in (("--tls-ca", tls.ca), ("--tls-cert", tls.cert), ("--tls-key", tls.key)):
            if path is not None:
                out += [opt, str(path)]
        return out + (["--tls-mtls"] if tls.mtls else [])

    def insert(self, conf: zenoh.Config, listen: Sequence[str], connect: Sequence[str]) -> None:
        """This TLS setup into ``conf`` (zenoh's ``transport/link/tls``); ``ValueError``
        naming the endpoint a ``tls/`` listener or connection cannot work without."""
        if self.cert is None and any(ep.startswith("tls/") for ep in listen):
            raise ValueError("listen: a tls/ endpoint needs --tls-cert and --tls-key")
        if self.ca is None and any(ep.startswith("tls/") for ep in connect):
            raise ValueError("connect: a tls/ endpoint needs --tls-ca (the CA of its certificate)")
        keys: dict[str, object] = {"enable_mtls": self.mtls}
        if self.ca is not None:
            keys["root_ca_certificate"] = str(self.ca)
        if self.cert is not None:
            for side in ("listen", "connect"):
                keys[f"{side}_certificate"] = str(self.cert)
                keys[f"{side}_private_key"] = str(self.key)
        for k, v in keys.items():
            conf.insert_json5(f"transport/link/tls/{k}", json.dumps(v))


def add_tls_arguments(p: argparse.ArgumentParser) -> None:
    """The ``--tls-*`` options (read back with :func:`tls_from_args`)."""
    g = p.add_argument_group("TLS (tls/host:port endpoints)")
    g.add_argument("--tls-ca", type=Path, metavar="PEM", help="root CA the peers' certificates "
                   "are checked against (needed to connect to a tls/ endpoint)")  # fmt: skip
    g.add_argument("--tls-cert", type=Path, metavar="PEM", help="this process's certificate "
                   "(needed to listen on tls/; with --tls-mtls also to connect)")  # fmt: skip
    g.add_argument("--tls-key", type=Path, metavar="PEM", help="private key of --tls-cert")
    g.add_argument("--tls-mtls", action="store_true",
                   help="mutual TLS: present --tls-cert and accept only peers with a "
                   "certificate from --tls-ca")  # fmt: skip


def tls_from_args(args: argparse.Namespace) -> TlsFiles | None:
    """The checked :class:`TlsFiles` of :func:`add_tls_arguments`'s options; None if none
    was given. ``ValueError`` naming the option."""
    tls = TlsFiles(args.tls_ca, args.tls_cert, args.tls_key, bool(args.tls_mtls))
    return None if tls == TlsFiles() else tls.check()


def session_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    lease_ms: int = DEFAULT_LEASE_MS,
    shm: bool = False,
    tls: TlsFiles | None = None,
    mode: str = "peer",
    router_wait_s: float | None = 0.0,
) -> zenoh.Config:
    """A peer-mode config on exactly these endpoints (``tcp/127.0.0.1:7447`` style), with
    ``tls`` for ``tls/`` endpoints.

    ``mode="client"``: a session that only connects to routers (``settle router``, zenohd),
    which broker between their clients and the peers connected to them; it cannot listen.
    Opening it waits up to ``router_wait_s`` (s; None: as long as it takes) for one of them to
    answer, retrying as below, then fails (zenoh.ZError); 0 is one try.

    Raises ``ValueError`` naming ``listen``/``connect`` for an endpoint zenoh cannot parse (or
    a ``tls/`` one without the files it needs), so callers report one line instead of zenoh's
    JSON5 error."""
    for name, endpoints in (("listen", listen), ("connect", connect)):
        for ep in endpoints:
            check_endpoint(name, ep)
    if mode not in ("peer", "client"):
        raise ValueError(f"mode: expected 'peer' or 'client', got {mode!r}")
    if mode == "client" and listen:
        raise ValueError("listen: a client session connects to routers only, it cannot listen")
    if router_wait_s is not None and not router_wait_s >= 0:
        raise ValueError(f"router_wait_s: expected >= 0 s or None, got {router_wait_s}")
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
    if mode == "client":
        wait_ms = -1 if router_wait_s is None else int(round(1000 * router_wait_s))
        conf.insert_json5("connect/timeout_ms", json.dumps({"client": wait_ms}))
    (tls or TlsFiles()).insert(conf, listen, connect)
    return conf
