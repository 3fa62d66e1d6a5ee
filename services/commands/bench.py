"""``settle bench [--json] [--only sim,hal,ads,optimizer,service,clients,reset]``: the speed
figures of the README (``ads``: an experiment over the ADS driver vs the sim backend;
``clients``: 16 pollers + 4 SSE readers against a flat-out job, :mod:`services.bench.clients`;
``reset``: HOSIDF throughput and one GFA run; ``fleet``: 1/4/8/16 paced axes through a router,
experiments/s and service CPU per experiment, a router outage, :mod:`services.bench.fleet`;
``fleet-instances``: 16 paced nodes, two instances on PostgreSQL, one SIGKILLed mid-fleet, a
router restart, :mod:`services.bench.fleet_instances`)."""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

SECTIONS = (
    "sim",
    "hal",
    "ads",
    "optimizer",
    "service",
    "clients",
    "reset",
    "fleet",
    "fleet-instances",
)
# sections a bare `settle bench` runs: fleet-instances needs PostgreSQL and ~10 min
DEFAULT_SECTIONS = tuple(s for s in SECTIONS if s != "fleet-instances")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="measure simulator, HAL, optimiser and service speed")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--only", default=",".join(DEFAULT_SECTIONS), help="comma-separated sections")
    p.set_defaults(func=_run)


def _section(name: str) -> dict:
    if name == "sim":
        from services.bench.sim import measure

        return measure()
    if name == "hal":
        from services.bench.hal_roundtrip import measure

        return measure()
    if name == "ads":
        from services.bench.ads import measure

        return measure()
    if name == "service":
        from services.bench.service import measure

        return measure()
    if name == "clients":
        from services.bench.clients import measure

        return measure()
    if name == "fleet-instances":
        from services.bench.fleet_instances import measure

        return measure()
    if name == "fleet":
        from services.bench.fleet import measure

        return measure()
    if name == "reset":
        from services.bench.reset import measure

        return measure()
    from services.bench.optimizer import measure

    return measure()


def _run(args: argparse.Namespace) -> int:
    from services.cli import UserError

    wanted = [s.strip() for s in args.only.split(",") if s.strip()]
    unknown = sorted(set(wanted) - set(SECTIONS))
    if unknown:
        raise UserError(f"--only: unknown section(s) {', '.join(unknown)}; choose from {SECTIONS}")
    out: dict = {"machine": {"cores": os.cpu_count(), "python": platform.python_version()}}
    for name in wanted:
        t0 = time.perf_counter()
        out[name] = _section(name)
        if not args.json:
            print(f"{name}: {out[name]}  ({time.perf_counter() - t0:.1f} s)", flush=True)
    if args.json:
        print(json.dumps(out))
    return 0
