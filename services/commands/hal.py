"""``settle hal sim|sim-driver|ads ...``: serve one axis over Zenoh (see :mod:`hal.node`), and
``settle hal replay --log LOG [--machine M --axis A] --listen tcp/...``: serve a job's log, and
``settle hal ping --machine M --axis A --connect tcp/...`` (a node) or ``--router tcp/...`` (a
router the node is connected to): exit 0 when the axis's liveliness token is seen within
``--timeout`` s, 1 otherwise (the container healthcheck of a node).

The replay node is an ordinary :class:`hal.node.AxisNode` whose backend is a
:class:`hal.backends.replay.ReplayAxis` built from the log (:mod:`services.replay_axis`): it
answers a logged request with the logged result and rejects any other with
``not in replay log``. Machine and axis default to the job spec's, so a job re-run against the
replay node needs no change but its endpoint.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "hal",
        help="serve one axis over Zenoh (sim, sim-driver, ads, or replay of a job log)",
        description=(
            "Serve one axis over Zenoh; `settle hal sim|sim-driver|ads ...` takes the arguments of "
            "`python -m hal.node --help`, `settle hal replay --help` those of the log replay."
        ),
        add_help=False,
    )
    # add_help=False passes `settle hal sim --help` on to hal.node; a bare `settle hal --help`
    # would otherwise be an unrecognised argument (REMAINDER does not take a leading option).
    p.add_argument("-h", "--help", action="store_true", dest="hal_help", help="show the forms")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if args.hal_help and not args.rest:
        from hal.node import build_parser

        print(build_parser().format_help().replace("python -m hal.node", "settle hal"))
        print(build_replay_parser().format_help())
        print(build_ping_parser().format_help())
        return 0
    if args.rest[:1] == ["replay"]:
        return replay_main(args.rest[1:])
    if args.rest[:1] == ["ping"]:
        return ping_main(args.rest[1:])
    from hal.node import main

    return main(args.rest)


def build_replay_parser() -> argparse.ArgumentParser:
    from hal.zenoh_config import DEFAULT_LEASE_MS, add_tls_arguments

    p = argparse.ArgumentParser(
        prog="settle hal replay", description="Serve the experiments of a job log over Zenoh"
    )
    p.add_argument("--log", required=True, help="a job.mcap (finished or crashed) or runs/<job>")
    p.add_argument("--machine", help="machine id to serve (default: the job spec's)")
    p.add_argument("--axis", help="axis name to serve (default: the job spec's)")
    p.add_argument(
        "--listen", action="append", default=[], help="endpoint, e.g. tcp/127.0.0.1:7447"
    )
    p.add_argument("--connect", action="append", default=[], help="endpoint of a peer or router")
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS, help="link lease (ms)")
    p.add_argument("--cache", type=int, default=64, help="results kept by experiment id")
    p.add_argument("--shm", action="store_true", help="enable zenoh shared memory")
    add_tls_arguments(p)
    return p


def replay_main(argv: list[str]) -> int:
    """Run a replay node until SIGINT/SIGTERM; user errors raise :class:`UserError`."""
    from hal.node import serve
    from hal.zenoh_config import tls_from_args
    from services.cli import UserError
    from services.replay import ReplayError, load
    from services.replay_axis import replay_axis

    args = build_replay_parser().parse_args(argv)
    if not args.listen and not args.connect:
        raise UserError("replay: give --listen and/or --connect endpoints")
    try:
        tls = tls_from_args(args)
        path, log = load(args.log)
        axis = replay_axis(log, args.machine, args.axis)
    except (ReplayError, ValueError) as exc:
        raise UserError(str(exc)) from None
    info = axis.info()
    banner = f" (replay of {path}, {info.meta['replay_experiments']} experiments)"
    return serve(
        axis, info.machine_id, info.axis, args.listen, args.connect, args.lease_ms, args.shm,
        args.cache, banner, tls=tls,
    )  # fmt: skip


def build_ping_parser() -> argparse.ArgumentParser:
    from hal.zenoh_config import add_tls_arguments

    p = argparse.ArgumentParser(
        prog="settle hal ping", description="Exit 0 if the axis's node is alive (liveliness)"
    )
    p.add_argument("--machine", required=True, help="machine id, e.g. wb-001")
    p.add_argument("--axis", default="x")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--connect", action="append", help="node endpoint (peer session)")
    # a router brokers between its clients and the nodes connected to it, not for a peer that
    # has only the router's endpoint (measured: the token is never seen that way)
    where.add_argument("--router", action="append", help="router endpoint (client session)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the token")
    add_tls_arguments(p)
    return p


def ping_main(argv: list[str]) -> int:
    from hal.client import HalClient
    from hal.zenoh_config import tls_from_args
    from services.cli import UserError

    args = build_ping_parser().parse_args(argv)
    try:
        endpoints, mode = (args.router, "client") if args.router else (args.connect, "peer")
        client = HalClient(endpoints, tls=tls_from_args(args), mode=mode)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    with client:
        if client.wait_for_axis(args.machine, args.axis, args.timeout):
            print(f"{args.machine}/{args.axis}: alive")
            return 0
    where = ", ".join(endpoints)
    print(f"{args.machine}/{args.axis}: no liveliness token at {where} within {args.timeout:g} s")
    return 1
