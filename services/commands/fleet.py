"""``settle fleet fleet.toml`` | ``settle fleet --embedded wb-001 wb-002 ... [--json]``: tune a
fleet — one ordinary job per axis, at most ``max_concurrent`` at once — then one common design for
every machine, and report individual ESC vs common vs FBA per machine (the fleet's worst and
median settling time for each) with ``<runs>/<fleet>/fleet.png``.

With a fleet file it connects as a Zenoh client to the file's ``routers`` and runs against the
nodes they reach; ``--embedded`` starts a router and one simulated node per machine for the run
and stops them after. ``--store postgresql://...`` shares the job store with other instances
(``settle serve --store``): each takes pending jobs and picks up those of a dead instance.
``--json``: stdout carries one JSON line ``{"fleet_id", "machines": {<machine>:
{"worst_settling_ms": {"ESC", "common", "common-frf", "FBA"}, "task_settling_ms": {...}}},
"summary", "task_summary", "wall_s", ...}`` (``task_*``: validated on the task's own dwell).
Exit codes as ``settle run``: 0 done, 1 failed, 2 a user error, 130 interrupted: ``settle fleet
--resume FLEET_ID`` (with ``--embedded`` and the same machines for an embedded fleet) continues
it, each job from its log (any instance on the same store picks the jobs up as well).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from services.cli import UserError

__all__ = ["register", "format_report"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fleet", help="tune many axes: individual jobs, a common design, a report",
                       description=__doc__.split("\n\n")[0].replace("\n", " "))  # fmt: skip
    p.add_argument("spec", nargs="?", help="fleet file (.toml or .json)")
    p.add_argument(
        "--embedded",
        nargs="+",
        metavar="MACHINE",
        help="start a router and a simulated node per MACHINE for this run",
    )
    p.add_argument(
        "--pace",
        type=float,
        default=0.0,
        help="embedded nodes' sim time scale (1.0 real time; default 0: flat out)",
    )
    p.add_argument(
        "--max-experiments",
        type=int,
        default=None,
        help="ESC budget of every job and of the common design (overrides the file)",
    )
    p.add_argument("--max-concurrent", type=int, default=None, help="jobs at once (fleet-wide)")
    p.add_argument(
        "--job",
        metavar="FILE",
        default=None,
        help="the job every axis gets: a job file (.toml/.json) without [axis]",
    )
    p.add_argument(
        "--common-subset",
        type=int,
        default=None,
        help="machines the common design is tuned on in the loop (default 3)",
    )
    p.add_argument("--capacity", type=int, default=16, help="jobs this instance runs at once")
    p.add_argument(
        "--router-wait", type=float, default=0.0, metavar="S",
        help="wait this long (s) for the file's routers to answer (default 0: fail at once)",
    )  # fmt: skip
    p.add_argument(
        "--store",
        default=None,
        help="job store: a SQLite path (default <runs>/jobs.sqlite) or postgresql://",
    )
    p.add_argument("--runs-dir", default="runs", help="where logs (and the SQLite store) live")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    from hal.zenoh_config import add_tls_arguments

    add_tls_arguments(p)
    p.add_argument("--resume", metavar="FLEET_ID", default=None,
                   help="continue an interrupted fleet of this store (with --embedded: on new "
                        "simulated nodes for its machines)")  # fmt: skip
    p.set_defaults(func=_main)


def format_report(report: dict[str, Any]) -> str:
    """Per machine the worst-case settling time (ms) of each design; then worst and median; in
    the validation window, then on the task's own dwell."""
    designs = list(report["summary"])

    def cell(v: float | None) -> str:
        return f"{'not settled' if v is None else f'{v:.3f}':>12}"

    rows: list[str] = []
    for title, field, summary, red in (
        ("validation window", "worst_settling_ms", "summary",
         "median_reduction_individual_vs_common"),
        ("task's dwell", "task_settling_ms", "task_summary",
         "median_reduction_individual_vs_common_task"),
    ):  # fmt: skip
        if summary not in report:
            continue
        rows.append(f"{'machine':<10}" + "".join(f"{d:>12}" for d in designs) + f"  ({title})")
        for m, row in report["machines"].items():
            rows.append(f"{m:<10}" + "".join(cell(row[field].get(d)) for d in designs))
        for stat in ("worst_ms", "median_ms"):
            rows.append(
                f"{stat[:-3]:<10}" + "".join(cell(report[summary][d][stat]) for d in designs)
            )
        r = report.get(red)
        if r is not None:
            rows.append(f"individual ESC vs common: {r:+.1f} % median settling time reduction")
    return "\n".join(rows)


def _spec(args: argparse.Namespace, router: str | None) -> Any:
    from services.fleet.spec import load_fleet_spec, parse_fleet_spec
    from services.jobs.spec import SpecError

    if args.resume is not None:
        return _stored_spec(args, router)
    try:
        if args.embedded:
            data: dict[str, Any] = {"name": "embedded", "machines": args.embedded,
                                    "routers": [router]}  # fmt: skip
        else:
            data = load_fleet_spec(args.spec).model_dump(mode="json")
            data = {k: v for k, v in data.items() if v is not None}
        if args.job is not None:
            data["job"] = _job_file(args.job)
        if args.common_subset is not None:
            data["common"] = {**(data.get("common") or {}), "subset": args.common_subset}
        if args.max_experiments is not None:
            n = args.max_experiments
            job = dict(data.get("job") or {})
            per_tau = min(n, int((job.get("budget") or {}).get("max_experiments_per_tau", 200)))
            job["budget"] = {**(job.get("budget") or {}), "max_experiments": n,
                             "max_experiments_per_tau": per_tau}  # fmt: skip
            data["job"] = job
            data["common"] = {**(data.get("common") or {}), "max_experiments": n,
                              "max_experiments_per_tau": min(n, 100)}  # fmt: skip
        if args.max_concurrent is not None:
            data["max_concurrent"] = args.max_concurrent
        return parse_fleet_spec(data, args.spec or "--embedded")
    except SpecError as exc:
        raise UserError(str(exc)) from None


def _stored_spec(args: argparse.Namespace, router: str | None) -> Any:
    """The spec of the stored fleet ``args.resume`` (its machines as resolved when it was
    created), on ``router`` when given (new embedded nodes)."""
    from services.fleet.spec import parse_fleet_spec
    from services.jobs.store import open_store

    try:
        store = open_store(args.store or Path(args.runs_dir) / "jobs.sqlite")
    except ValueError as exc:
        raise UserError(f"--store: {exc}") from None
    try:
        rec = store.get_fleet(args.resume)
    finally:
        store.close()
    if rec is None:
        raise UserError(f"--resume: no fleet {args.resume!r} in this store")
    data = {k: v for k, v in rec.spec.items() if k != "selected_by"}
    if router is not None:
        data["routers"] = [router]
    if args.embedded and sorted(args.embedded) != sorted(data.get("machines") or []):
        raise UserError(f"--embedded: fleet {args.resume} has the machines {data['machines']}")
    return parse_fleet_spec(data, f"fleet {args.resume}")


def _job_file(path: str) -> dict[str, Any]:
    import tomllib

    p = Path(path)
    try:
        text = p.read_text()
        data = json.loads(text) if p.suffix.lower() == ".json" else tomllib.loads(text)
    except OSError as exc:
        raise UserError(f"--job: {path}: {exc.strerror or exc}") from None
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise UserError(f"--job: {path}: invalid file: {exc}") from None
    return data


def _main(args: argparse.Namespace) -> int:
    from services.fleet.embedded import EmbeddedFleet
    from services.signals import stop_signals

    if args.resume is not None and args.spec:
        raise UserError("--resume: give the fleet id alone (or with --embedded), not a file")
    from hal.zenoh_config import tls_from_args

    if not args.router_wait >= 0:
        raise UserError(f"--router-wait: expected >= 0 s, got {args.router_wait:g}")
    try:
        args.tls = tls_from_args(args)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if args.resume is None and bool(args.spec) == bool(args.embedded):
        raise UserError("give a fleet file or --embedded MACHINE... (one of them)")
    t0 = time.perf_counter()
    emb = None
    with stop_signals():
        try:
            if args.embedded:
                emb = EmbeddedFleet(list(args.embedded), pace=args.pace, tls=args.tls)
                spec = _spec(args, "tcp/127.0.0.1:1")  # checked before anything starts
                print(f"settle fleet: starting a router and {len(args.embedded)} simulated "
                      "nodes", file=sys.stderr, flush=True)  # fmt: skip
                try:
                    emb.start()
                except Exception as exc:
                    raise UserError(str(exc)) from None
                spec = _spec(args, emb.router.endpoint)
            else:
                spec = _spec(args, None)
                if not spec.routers:
                    raise UserError(f"{args.spec}: routers: give the routers the nodes connect to")
            report = _run(args, spec)
        except KeyboardInterrupt:
            fid = getattr(args, "fleet_id", None)
            how = "" if fid is None else f"; continue with settle fleet --resume {fid}"
            raise UserError(f"interrupted{how}", code=130) from None
        finally:
            if emb is not None:
                emb.stop()
    out = sys.stderr if args.json else sys.stdout
    print(format_report(report), file=out)
    print(f"plot: {report['plot']}", file=out)
    if args.json:
        line = {
            "fleet_id": report["fleet_id"],
            "machines": {m: {"worst_settling_ms": r["worst_settling_ms"],
                             "task_settling_ms": r["task_settling_ms"], "job_id": r["job_id"],
                             "state": r["state"]} for m, r in report["machines"].items()},
            "summary": report["summary"], "task_summary": report["task_summary"],
            "median_reduction_individual_vs_common": report[
                "median_reduction_individual_vs_common"],
            "median_reduction_individual_vs_common_task": report[
                "median_reduction_individual_vs_common_task"],
            "common_design": report["common_design"], "plot": report["plot"],
            "wall_s": round(time.perf_counter() - t0, 2),
        }  # fmt: skip
        print(json.dumps(line))
    return 0


def _run(args: argparse.Namespace, spec: Any) -> dict[str, Any]:
    from hal.client import HalClient
    from services.api.connector import SharedHalConnector
    from services.fleet.manager import FleetManager
    from services.jobs.manager import JobManager
    from services.jobs.store import open_store
    from services.progress import Progress

    runs = Path(args.runs_dir)
    try:
        store = open_store(args.store or runs / "jobs.sqlite")
    except ValueError as exc:
        raise UserError(f"--store: {exc}") from None
    try:
        hal = HalClient(spec.routers, mode="client", router_wait_s=args.router_wait,
                        tls=args.tls)  # fmt: skip
    except ValueError as exc:  # a tls/ router without the files it needs
        store.close()
        raise UserError(str(exc)) from None
    except Exception as exc:  # zenoh.ZError: no router answered within --router-wait
        store.close()
        where = ", ".join(spec.routers)
        raise UserError(
            f"routers: no router answers at {where}: {str(exc).split('!')[0]}"
        ) from None
    mgr = JobManager(runs, SharedHalConnector(hal, endpoint=", ".join(spec.routers)), store=store,
                     max_live_jobs=max(args.capacity, 1))  # fmt: skip
    fm = FleetManager(mgr, live_machines=lambda: [m for m, _ in hal.axes()],
                      endpoint=spec.routers[0], capacity=args.capacity)  # fmt: skip
    try:
        if spec.select is not None:
            time.sleep(1.0)  # liveliness tokens arrive within the first second
        try:
            fleet_id = args.resume or fm.create(spec)
        except ValueError as exc:
            raise UserError(str(exc)) from None
        args.fleet_id = fleet_id  # named by the interrupt message
        print(f"fleet {fleet_id}: {len(fm.get(fleet_id)['jobs'])} jobs, logs in {runs}",
              file=sys.stderr, flush=True)  # fmt: skip
        rec = fm.get(fleet_id)
        with Progress(max(rec["progress"].get("max_experiments", 1), 1), "fleet") as bar:
            while fm.wait(fleet_id, 0.5) not in ("done", "failed"):
                p = fm.get(fleet_id)["progress"]
                bar.update(
                    p.get("experiments", 0),
                    f"{p.get('phase', '')} {p.get('done', 0)}/{p.get('jobs', 0)} jobs",
                )
        rec = fm.get(fleet_id)
    finally:
        fm.close()
        mgr.close()
        hal.close()
    if rec["state"] != "done":
        raise UserError(f"fleet {fleet_id} {rec['state']}: {rec['error']}", code=1)
    return rec["report"]
