"""``settle target --machine wb-001 --port 48898``: the emulated TwinCAT ADS target
(:mod:`hal.backends.ads_target`) that ``settle hal ads --target 127.0.0.1:48898`` drives.

Prints ``ads target ready HOST:PORT machine M`` once it listens (``--port 0``: any free port,
the line says which); SIGINT/SIGTERM stop it. The fault flags set the target's ``stFault``
switches at start (tests set them over ADS as well).
"""

from __future__ import annotations

import argparse

TCP_PORT = 48898  # hal.backends.ads_contract.TCP_PORT; not imported: pyads loads on import


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "target",
        help="emulated TwinCAT ADS target running the simulated stage",
        description="Emulated TwinCAT ADS target (contract of hal.backends.ads_contract) "
        "running the simulated stage",
    )
    p.add_argument("--machine", default="wb-ref", help="stage machine id, e.g. wb-001")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=int, default=TCP_PORT, help="ADS TCP port (0 = any free)")
    p.add_argument("--pace", type=float, default=1.0, help="time scale: 1 real time, 0 flat out")
    p.add_argument("--no-noise", action="store_true", help="ideal encoder, no measurement noise")
    p.add_argument("--reject-controller", action="store_true", help="refuse every LOAD")
    p.add_argument("--trip-at-sample", type=int, default=-1, help="trip every run at sample N")
    p.add_argument("--stall-ms", type=int, default=0, help="after the next START stall (ms)")
    p.add_argument("--drop-after-start", action="store_true", help="drop connections on START")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from hal.backends.ads_target import serve

    return serve(args)
