"""``settle run job.toml [--endpoint tcp/...] [--resume DIR] [--json]``: one headless tuning job.

Connects to the spec's (or ``--endpoint``'s) Zenoh endpoint, or starts an embedded simulated axis
node when the endpoint is ``embedded``; shows a progress bar on a terminal, prints the comparison
table, and with ``--json`` ends with the result as one JSON line. The log is
``<runs-dir>/<job_id>/job.mcap``; ``--resume <runs-dir>/<job_id>`` continues a killed job from its
log without repeating any experiment. ``--json``: stdout carries exactly one JSON document (the
result, or ``{"error": ...}``); the table goes to stderr. Exit code 0 = done, 1 = the job failed,
2 = a user error (bad spec, no node at the endpoint), 3 = the axis is busy (another job holds
its lease), 130 = interrupted by SIGINT / SIGTERM (the job is resumable).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from hal.zenoh_config import add_tls_arguments, check_endpoint, tls_from_args
from services.jobs.result import tuned_name

__all__ = ["register", "run_job", "format_table"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="run one tuning job headless",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("spec", nargs="?", help="job file (.toml or .json)")
    p.add_argument("--endpoint", help="Zenoh endpoint of the axis node, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--resume", metavar="DIR", help="resume the job logged in DIR (runs/<job>)")
    p.add_argument("--runs-dir", default="runs", help="where logs and jobs.sqlite live")
    p.add_argument("--json", action="store_true", help="print the result as one JSON document")
    add_tls_arguments(p)
    p.set_defaults(func=_main)


def format_table(result: dict[str, Any]) -> str:
    """The controllers' worst-case settling times (ms: the validation window's, and the
    task's own dwell's) and tuning experiments, one per row."""
    rows = [
        f"{'controller':<10} {'worst settling (ms)':>20} {'task dwell (ms)':>16} "
        f"{'experiments':>12}  PID on the drive"
    ]
    names = ("kp", "ki", "kd", "f")

    def ms(v: Any) -> str:
        return "-" if v is None else f"{v:.3f}"

    for name, c in result.get("controllers", {}).items():
        pid = c.get("pid")
        th = " ".join(f"{n}={v:.4g}" for n, v in zip(names, pid, strict=False)) if pid else "-"
        rows.append(
            f"{name:<10} {ms(c.get('worst_settling_ms')):>20} {ms(c.get('task_settling_ms')):>16} "
            f"{c.get('experiments', 0):>12}  {th}"
        )
    controllers = list(result.get("controllers", {}))
    tuned = tuned_name(result) or "ESC"
    for key, red in result.items():
        if key.startswith("reduction_vs_") and red is not None:
            base = key.removeprefix("reduction_vs_")  # the baseline's name, lower, '-' -> '_'
            name = next((n for n in controllers if n.lower().replace("-", "_") == base), base)
            line = f"{tuned} vs {name}: {red:+.1f} % settling time reduction"
            task_key = f"reduction_task_vs_{base}"
            if task_key in result:
                # None: a figure censored (not settled before the next move) or missing
                task = result[task_key]
                line += f" (on the task's dwell: {'-' if task is None else f'{task:+.1f} %'})"
            rows.append(line)
    return "\n".join(rows)


def run_job(
    mgr: Any, spec: Any = None, resume: str | None = None, label: str = "job"
) -> tuple[str, dict[str, Any]]:
    """Create (or resume) a job on ``mgr``, show progress until it is final; (job_id, record).

    A busy axis is a :class:`UserError` with exit code 3; SIGINT / SIGTERM interrupt the job
    (:meth:`JobManager.close`: resumable, log closed, embedded node stopped) and raise
    :class:`UserError` with exit code 130 naming the resume command."""
    from services.cli import UserError
    from services.embedded import EmbeddedAxisError
    from services.jobs.errors import (
        AxisBusy,
        AxisUnavailable,
        JobConflict,
        JobNotFound,
        QueueFull,
    )
    from services.jobs.manager import FINAL_STATES
    from services.jobs.spec import SpecError
    from services.progress import Progress
    from services.signals import stop_signals

    job_id = None
    with stop_signals():
        try:
            try:
                job_id = mgr.resume_from_log(resume) if resume else mgr.create(spec)
            except AxisBusy as exc:
                raise UserError(str(exc), code=3) from None
            except (JobConflict, JobNotFound, SpecError, AxisUnavailable, QueueFull,
                    EmbeddedAxisError) as exc:  # fmt: skip
                raise UserError(str(exc)) from None
            print(f"{label} {job_id}: log {mgr.log_path(job_id)}", file=sys.stderr, flush=True)
            total = mgr.get(job_id)["progress"].get("max_experiments", 1)
            with Progress(total, "ESC") as bar:
                while mgr.wait(job_id, 0.2) not in FINAL_STATES:
                    rec = mgr.get(job_id)
                    p = rec["progress"]
                    best = p.get("best_settling_ms")
                    note = f"{rec['state']} {p.get('phase', '')}" + (
                        f" best {best:.2f} ms" if best is not None else ""
                    )
                    bar.update(p.get("experiments", 0), note)
        except KeyboardInterrupt:
            where = (
                "" if job_id is None else f"; resume with --resume {mgr.log_path(job_id).parent}"
            )
            mgr.close()  # the job ends interrupted, its log closed, an embedded node stopped
            raise UserError(f"interrupted{where}", code=130) from None
    return job_id, mgr.get(job_id)


def _main(args: argparse.Namespace) -> int:
    from services.cli import UserError
    from services.jobs.connectors import HalConnector
    from services.jobs.manager import JobManager
    from services.jobs.spec import SpecError, load_spec

    if bool(args.spec) == bool(args.resume):
        raise UserError("give a job file or --resume DIR (one of them)")
    try:
        if args.endpoint is not None:
            check_endpoint("--endpoint", args.endpoint)
        tls = tls_from_args(args)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    spec = None
    runs_dir = Path(args.runs_dir)
    if args.spec:
        try:
            spec = load_spec(args.spec)
        except SpecError as exc:
            raise UserError(str(exc)) from None
    else:
        runs_dir = Path(args.resume).resolve().parent
        if not Path(args.resume).exists():
            raise UserError(f"--resume: {args.resume} does not exist")
    mgr = JobManager(runs_dir, HalConnector(endpoint=args.endpoint, tls=tls))
    try:
        job_id, rec = run_job(mgr, spec, args.resume)
    finally:
        mgr.close()
    # with --json, stdout carries exactly one JSON document: the table goes to stderr
    table_to = sys.stderr if args.json else sys.stdout
    if rec["state"] != "done":
        message = f"job {job_id} {rec['state']}: {rec['error']}"
        print(f"settle run: {message}", file=sys.stderr)
        if args.json:
            print(json.dumps({"error": message, "job_id": job_id, "state": rec["state"]}))
        return 1
    print(format_table(rec["result"]), file=table_to)
    if args.json:
        print(json.dumps({"job_id": job_id, "state": rec["state"], **rec["result"]}))
    return 0
