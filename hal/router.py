"""A Zenoh router in a Python process: ``python -m hal.router --listen tcp/127.0.0.1:7447``.

For places without the ``zenohd`` binary (docker compose keeps the official ``eclipse/zenoh``
image). eclipse-zenoh opens a session in ``mode: "router"``; HAL nodes and services connect to it
(``--connect tcp/<router>:7447``) and reach each other through it, the HAL key space unchanged.
The service side connects in ``mode: "client"`` (``HalClient(..., mode="client")``): measured
here, the router brokers between its clients and the peer-mode nodes, but not between two
peers that cannot reach each other directly.
Like the peers' config (:mod:`hal.zenoh_config`) scouting is off: who talks to whom is decided by
the endpoint lists. Several routers are joined by ``--connect`` to each other.

Prints ``hal.router ready <endpoints>`` once the session is open (what launchers wait for);
runs until SIGINT / SIGTERM (or EOF on ``--parent-fd``), then closes the session and exits 0. A
bad endpoint or a port in use is exit code 1 with one line on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

import zenoh

from hal.stop_signal import stop_requested
from hal.zenoh_config import (
    DEFAULT_LEASE_MS,
    TlsFiles,
    add_tls_arguments,
    session_config,
    tls_from_args,
)

__all__ = ["router_config", "serve_router", "build_parser", "main"]


def router_config(
    listen: Sequence[str], connect: Sequence[str] = (), lease_ms: int = DEFAULT_LEASE_MS,
    config_file: str | None = None, tls: TlsFiles | None = None,
) -> zenoh.Config:  # fmt: skip
    """The peers' config (:func:`hal.zenoh_config.session_config`: endpoints checked, scouting
    off, link lease ``lease_ms`` ms) in ``mode: "router"``. ``config_file``: a zenoh JSON5 file
    whose settings come first — zenoh's own protection for a LAN address: TLS
    (``transport.link.tls``), user/password (``transport.auth.usrpwd``), an access-control list
    (``access_control``) — then the endpoints, mode and scouting above are set on it.
    ``tls``: the ``--tls-*`` files for ``tls/`` endpoints (a ``tls/`` listener needs
    ``cert``/``key``; with ``mtls`` it admits only peers with a certificate from ``ca``)."""
    conf = session_config(listen, connect, lease_ms, tls=tls)
    if config_file is not None:
        try:
            conf = zenoh.Config.from_file(config_file)
        except (zenoh.ZError, OSError, ValueError) as exc:
            raise ValueError(f"--config: {config_file}: {exc}") from None
        base = session_config(listen, connect, lease_ms, tls=tls)  # endpoint checks, settings
        for key in ("listen/endpoints", "connect/endpoints", "scouting/multicast/enabled",
                    "scouting/gossip/enabled", "transport/link/tx/lease"):  # fmt: skip
            conf.insert_json5(key, base.get_json(key))
        if tls is not None:
            conf.insert_json5("transport/link/tls", base.get_json("transport/link/tls"))
    conf.insert_json5("mode", json.dumps("router"))
    return conf


def serve_router(
    listen: Sequence[str],
    connect: Sequence[str] = (),
    lease_ms: int = DEFAULT_LEASE_MS,
    parent_fd: int | None = None,
    config_file: str | None = None,
    tls: TlsFiles | None = None,
) -> int:
    """Route until SIGINT / SIGTERM (or EOF on ``parent_fd``); the process exit code."""
    with stop_requested(parent_fd) as stop:
        try:
            conf = router_config(listen, connect, lease_ms, config_file, tls)
            with zenoh.open(conf) as session:
                print(f"hal.router ready {' '.join(listen) or '-'} zid {session.zid()}", flush=True)
                while not stop.wait(0.5):
                    pass
        except (ValueError, RuntimeError, zenoh.ZError) as exc:
            print(f"hal.router: {exc}", file=sys.stderr)
            return 1
    return 0


def build_parser(prog: str = "python -m hal.router") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="A Zenoh router (mode: router)")
    p.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to accept nodes and services on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT",
        help="another router to join (repeatable)",
    )  # fmt: skip
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS, help="link lease (ms)")
    p.add_argument(
        "--config", default=None, metavar="FILE",
        help="zenoh JSON5 config with TLS, authentication or access control (README)",
    )  # fmt: skip
    add_tls_arguments(p)
    p.add_argument(
        "--parent-fd", type=int, default=None, metavar="FD",
        help="stop when this pipe (held open by the parent) reaches EOF",
    )  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not args.listen:
        print("hal.router: give at least one --listen endpoint", file=sys.stderr)
        return 2
    try:
        tls = tls_from_args(args)
    except ValueError as exc:
        print(f"hal.router: {exc}", file=sys.stderr)
        return 2
    return serve_router(args.listen, args.connect, args.lease_ms, args.parent_fd, args.config, tls)


if __name__ == "__main__":
    sys.exit(main())
