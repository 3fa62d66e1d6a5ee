"""``settle router --listen tcp/127.0.0.1:7447 [--connect tcp/other:7447]``: a Zenoh router.

For hosts without the ``zenohd`` binary (:mod:`hal.router`): HAL nodes (``settle hal sim
--connect tcp/<router>:7447``) and services (``settle serve --endpoint tcp/<router>:7447``)
connect to it and reach each other through it. Runs until SIGINT / SIGTERM; exit 0 on a clean
stop, 1 when the endpoint cannot be opened (port in use), 2 for a bad endpoint. On a LAN address
put zenoh's own protection in front (README, "Deployment": TLS, authentication, ACL):
``--listen tls/0.0.0.0:7447 --tls-cert router.pem --tls-key router.key`` (``--tls-ca ca.pem
--tls-mtls``: only holders of a certificate from that CA get in).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hal.zenoh_config import check_endpoint, tls_from_args
from services.cli import UserError


def register(sub: argparse._SubParsersAction) -> None:
    from hal.router import build_parser

    parent = build_parser("settle router")
    p = sub.add_parser(
        "router",
        help="run a Zenoh router that nodes and services connect to",
        description=__doc__.splitlines()[0],
        parents=[parent],
        add_help=False,
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from hal.router import serve_router

    if not args.listen:
        raise UserError("--listen: give at least one endpoint, e.g. tcp/127.0.0.1:7447")
    for name, eps in (("--listen", args.listen), ("--connect", args.connect)):
        for ep in eps:
            try:
                check_endpoint(name, ep)
            except ValueError as exc:
                raise UserError(str(exc)) from None
    if args.config is not None and not Path(args.config).is_file():
        raise UserError(f"--config: {args.config}: no such file")
    try:
        tls = tls_from_args(args)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if any(ep.startswith("tls/") for ep in args.listen) and (tls is None or tls.cert is None):
        raise UserError("--listen: a tls/ endpoint needs --tls-cert and --tls-key")
    return serve_router(args.listen, args.connect, args.lease_ms, args.parent_fd, args.config, tls)
