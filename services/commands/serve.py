"""``settle serve``: the REST tuning service (FastAPI under one uvicorn worker).

Bound to 127.0.0.1 unless ``--host`` says otherwise; set ``SETTLE_API_TOKEN`` to require
``Authorization: Bearer <token>``. Without ``--endpoint`` a simulated ``wb-ref`` axis node is
started as a subprocess on loopback (``--embedded-axis`` picks the machine, repeatable).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from hal.zenoh_config import add_tls_arguments, check_endpoint, tls_from_args
from services.cli import UserError
from services.signals import stop_signals


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the REST tuning service and dashboard",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
    )
    p.add_argument("--host", default="127.0.0.1", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    p.add_argument(
        "--endpoint", action="append", default=[], metavar="ENDPOINT",
        help="Zenoh endpoint of a HAL node or router, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--embedded-axis", action="append", default=[], metavar="MACHINE",
        help="start a simulated axis node for MACHINE (e.g. wb-ref) as a subprocess (repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--runs-dir",
        type=Path,
        default=Path("runs"),
        help="the data directory: job logs and store; specs' file paths must lie in it",
    )
    p.add_argument(
        "--allowed-host",
        action="append",
        default=[],
        metavar="NAME",
        help="a Host name (besides loopback) that may change state without SETTLE_API_TOKEN",
    )
    p.add_argument("--max-live-jobs", type=int, default=16, help="cap on jobs alive at once")
    p.add_argument(
        "--router", action="append", default=[], metavar="ENDPOINT",
        help="connect as a Zenoh client to this router (settle router, zenohd; repeatable)",
    )  # fmt: skip
    p.add_argument(
        "--store", default=None, metavar="URL",
        help="job store: postgresql://... shared by several instances (default: SQLite in "
        "--runs-dir)",
    )  # fmt: skip
    p.add_argument(
        "--router-wait", type=float, default=None, metavar="S",
        help="with --router: wait this long (s) at start-up for a router to answer (default: "
        "as long as it takes; 0: fail at once)",
    )  # fmt: skip
    p.add_argument("--instance", default=None, help="this instance's id in a shared store")
    p.add_argument(
        "--stale-s", type=float, default=6.0, metavar="S",
        help="an instance silent in the shared store this long (s) is taken for dead and its "
        "jobs resumed here (default 6; it beats every second, so at least 2)",
    )  # fmt: skip
    p.add_argument("--log-level", default="info", choices=["critical", "error", "warning", "info"])
    add_tls_arguments(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import uvicorn

    from services.api.app import create_app
    from services.api.settings import ApiSettings
    from services.embedded import EmbeddedAxis, EmbeddedAxisError, free_port

    if not 0 < args.port < 65536:
        raise UserError(f"--port: expected 1..65535, got {args.port}")
    if not args.stale_s >= 2.0:  # also refuses nan
        raise UserError(
            f"--stale-s: expected at least 2 s (heartbeats come every 1 s), got {args.stale_s:g}"
        )
    if args.router_wait is not None and not args.router_wait >= 0:
        raise UserError(f"--router-wait: expected >= 0 s, got {args.router_wait:g}")
    if args.router and args.endpoint:
        raise UserError("--router: give routers or --endpoint peers, not both")
    try:
        for ep in args.endpoint + args.router:
            check_endpoint("--router" if ep in args.router else "--endpoint", ep)
        tls = tls_from_args(args)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    machines = args.embedded_axis or ([] if args.endpoint or args.router else ["wb-ref"])
    if args.router and machines:
        raise UserError("--embedded-axis: not with --router (start nodes against the router)")
    try:
        args.runs_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--runs-dir: {exc.strerror or exc}") from None
    if args.router:
        from hal.client import HalClient

        where = ", ".join(args.router)
        wait = "" if args.router_wait is None else f" (up to {args.router_wait:g} s)"
        print(f"settle serve: waiting for a router at {where}{wait}", file=sys.stderr, flush=True)
        try:  # a client session opens once a router answers: a timeout is one line here
            HalClient(args.router, mode="client", router_wait_s=args.router_wait,
                      tls=tls).close()  # fmt: skip
        except Exception:
            raise UserError(f"--router: no router answers at {where}{wait}") from None
    if args.store is not None:
        from services.jobs.store import open_store

        try:
            open_store(args.store).close()  # reachable now: a wrong URL is one line, not a trace
        except (ValueError, OSError) as exc:
            raise UserError(f"--store: {exc}") from None
    with stop_signals(), contextlib.ExitStack() as stack:
        endpoints = list(args.endpoint or args.router)
        for machine in machines:
            # uvicorn binds --port only after the nodes are up: a node must not take it first
            emb = EmbeddedAxis(machine, port=free_port(exclude={args.port}))
            try:
                stack.enter_context(emb)
            except EmbeddedAxisError as exc:
                raise UserError(str(exc)) from None
            # the app opens its own session; this one only served the start-up wait
            emb.client.close()
            emb.client = None
            endpoints.append(emb.endpoint)
            print(f"settle serve: embedded axis {machine}/x on {emb.endpoint}", file=sys.stderr)
        settings = ApiSettings(
            connect=tuple(endpoints), runs_dir=args.runs_dir,
            allowed_hosts=tuple(args.allowed_host), max_live_jobs=args.max_live_jobs, tls=tls,
            store=args.store, zenoh_mode="client" if args.router else "peer",
            instance=args.instance, stale_s=args.stale_s, router_wait_s=args.router_wait,
        )  # fmt: skip
        if args.host not in ("127.0.0.1", "localhost", "::1") and settings.token is None:
            print(
                f"settle serve: WARNING bound to {args.host} without SETTLE_API_TOKEN",
                file=sys.stderr,
            )
        # one worker: each worker would get its own Zenoh session and job registry
        try:
            uvicorn.run(
                create_app(settings), host=args.host, port=args.port, workers=1,
                log_level=args.log_level, timeout_graceful_shutdown=5,
            )  # fmt: skip
        except KeyboardInterrupt:
            # uvicorn re-raises the SIGINT/SIGTERM it shut down for: a requested, clean stop
            # (the lifespan interrupted the jobs); the embedded nodes stop on the way out
            pass
    return 0
