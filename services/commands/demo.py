"""``settle demo [--json] [--machine wb-ref] [--budget N]``: the embedded default.

A simulated axis node as a separate process on loopback Zenoh, then one job: FRF, FBA, LS and ESC
for PID + low-pass; prints the comparison table, writes ``runs/<job>/job.mcap`` and PNG plots
(:mod:`services.plots`). ``--json`` prints exactly one JSON document on stdout (the table and
the file names go to stderr), the line
``{"controllers": {"ESC": {"worst_settling_ms", "task_settling_ms", "experiments",
"experiments_to_within_2pct"}, "FBA": .., "LS": ..},
"reduction_vs_fba", "reduction_vs_ls", "wall_s", "log"}``: settling times in ms
(``worst_settling_ms`` in the validation window, ``task_settling_ms`` on the task's own dwell,
where a slow tail of the first move carries into the second), reductions in
percent of the baseline's settling time, ``experiments`` = tuning experiments (FBA and LS tune on
the FRF only: 0), ``experiments_to_within_2pct`` (the tuned controller only) the experiments
after which its best tuning-window settling time was within 2 % of the run's final best,
``wall_s`` the whole demo including the node start.

``--controller higs`` tunes the HIGS-based controller of seed 001 instead (candidates certified
on the FRF by the circle criterion): the same line with the controllers ``ESC-HIGS``,
``FBA-linear`` and ``FBA-HIGS`` and the reductions ``reduction_vs_fba_linear``,
``reduction_vs_fba_higs`` (of ESC-HIGS, in percent).

``--controller gfbi`` (seed 002): ``linear``, ``GFBI-serial``, ``GFBI-parallel`` (GFA designs
from the FRF), ``ESC-linear`` (the same ESC and budget around the GFA-linear design) and
``ESC-GFBI``; every controller also has ``rmse_nm`` (RMS error at rest, the
settling + bonding stages, nm) and ``certified``, the line ``gfa_wall_s`` (the GFA runs, s) and
``reduction_rmse_vs_<key>`` / ``reduction_settling_vs_<key>`` beside ``reduction_vs_<key>``;
plus ``hosidf.png``, ``pseudo_sensitivity.png`` and ``stages.png``
(:mod:`services.describing_plots`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from services.jobs.spec import JobSpec

__all__ = ["register", "OTHER_BUDGET", "DEFAULT_PER_TAU", "demo_spec"]

# A family's demo budget is its plan's ``demo_budget`` (the pid plan's model-based cascade ends
# on its own: README, issue 18); a family whose plan names none gets OTHER_BUDGET (its DIRECT
# levels spend the whole budget).
OTHER_BUDGET = 800
DEFAULT_PER_TAU = 200


def demo_spec(
    machine: str = "wb-ref", controller: str = "pid", budget: int | None = None,
    per_tau: int = DEFAULT_PER_TAU,
) -> JobSpec:  # fmt: skip
    """The demo's job (the default task, ``budget`` ESC experiments, default the family plan's
    ``demo_budget`` or :data:`OTHER_BUDGET`, at most ``per_tau`` per tau) on an embedded
    ``machine``; the dashboard offers the same. Raises ValidationError."""
    from optimizer.tuning import registry
    from services.jobs.spec import AxisSpec, BudgetSpec, JobSpec

    if budget is None:
        try:
            budget = registry.tuning_class(controller).demo_budget or OTHER_BUDGET
        except ValueError:
            budget = OTHER_BUDGET  # the spec's validation names the unknown family

    return JobSpec(
        name="demo",
        axis=AxisSpec(machine=machine, endpoint="embedded"),
        controller={"family": controller},
        budget=BudgetSpec(
            max_experiments=budget, max_experiments_per_tau=max(1, min(per_tau, budget))
        ),
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="FRF, FBA, LS and ESC on an embedded simulated axis",
                       description=__doc__.splitlines()[0])  # fmt: skip
    p.add_argument("--json", action="store_true", help="end with the summary as one JSON line")
    p.add_argument("--machine", default="wb-ref", help="simulated machine id (wb-ref, wb-001..)")
    p.add_argument("--budget", type=int, default=None,
                   help="max ESC experiments (default: the family plan's demo budget, else "
                        f"{OTHER_BUDGET})")  # fmt: skip
    p.add_argument("--controller", default="pid", metavar="FAMILY",
                   help="controller family to tune: pid (PID + low-pass, default), higs (the "
                        "HIGS-based lead-lag), or any other registered family")  # fmt: skip
    p.add_argument("--per-tau", type=int, default=DEFAULT_PER_TAU, help="max experiments per tau")
    p.add_argument("--runs-dir", default="runs", help="where logs and jobs.sqlite live")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    from pydantic import ValidationError

    from optimizer.tuning import registry
    from services.cli import UserError
    from services.commands.run import format_table, run_job
    from services.jobs.connectors import HalConnector
    from services.jobs.manager import JobManager
    from services.jobs.spec import format_errors

    t0 = time.perf_counter()
    try:
        spec = demo_spec(args.machine, args.controller, args.budget, args.per_tau)
    except ValidationError as exc:
        path, why = format_errors(exc)[0]
        raise UserError(f"{path}: {why}") from None
    mgr = JobManager(Path(args.runs_dir), HalConnector())
    try:
        job_id, rec = run_job(mgr, spec, label="demo")
        log = mgr.log_path(job_id)
    finally:
        mgr.close()  # also stops the embedded node
    if rec["state"] != "done":
        raise UserError(f"job {job_id} {rec['state']}: {rec['error']}", code=1)
    result = rec["result"]
    # with --json, stdout carries exactly one JSON document: the rest goes to stderr
    out = sys.stderr if args.json else sys.stdout
    print(format_table(result), file=out)
    print(f"log: {log}", file=out)
    if not args.no_plots:
        from services.describing_plots import write_describing_plots
        from services.plots import write_plots

        for p in write_plots(log, result, modulus_margin_db=spec.feasibility.modulus_margin_db):
            print(f"plot: {p}", file=out)
        for p in write_describing_plots(log, result):  # seed 002's figures, when designs have them
            print(f"plot: {p}", file=out)
        for p in _family_plots(spec.controller.family, log, result):
            print(f"plot: {p}", file=out)
    if args.json:
        own = registry.tuning_class(spec.controller.family).demo_line(result)
        line = (
            _json_line(result, time.perf_counter() - t0, log)
            if own is None
            else {**own, "log": str(log)}
        )
        print(json.dumps(line))
    return 0


def _json_line(result: dict, wall_s: float, log: Path) -> dict:
    """The demo's one JSON line. A job whose designs passed a certificate gate (the nonlinear
    families: their results say ``certified``) also gets each controller's ``rmse_nm`` and
    ``certified``, the RMS reductions and the settling-time ones by their explicit name, and
    the FRF-only design time (``gfa_wall_s``); the pid line keeps its former fields."""
    ctrl = result["controllers"]
    gated = any("certified" in c for c in ctrl.values())
    tuner = result.get("tuner") or {}
    line: dict = {
        "controllers": {
            name: {
                "worst_settling_ms": c.get("worst_settling_ms"),
                # the same controller on the task's own dwell (a slow tail carries over)
                "task_settling_ms": c.get("task_settling_ms"),
                **({"rmse_nm": c.get("rmse_nm"), "certified": c.get("certified")} if gated else {}),
                "experiments": c.get("experiments", 0),
                # an experiment-driven controller: experiments until its best was within 2 % of
                # its run's final best (tuning window); a baseline that ran experiments (the
                # gfbi family's ESC-linear) carries its own, the tuned controller the tuner's
                **(
                    {
                        "experiments_to_within_2pct": c.get(
                            "experiments_to_within_2pct", tuner.get("experiments_to_within_2pct")
                        )
                    }
                    if c.get("experiments") and tuner
                    else {}
                ),
            }
            for name, c in ctrl.items()
        },  # fmt: skip
        **{k: v for k, v in result.items() if k.startswith("reduction_vs_")},
    }
    if gated:
        for k, v in result.items():
            if k.startswith("reduction_vs_"):
                line[k.replace("reduction_vs_", "reduction_settling_vs_")] = v
            elif k.startswith("reduction_rmse_vs_"):
                line[k] = v
        line.update(_frf_design_time(result))
    return {**line, "wall_s": round(wall_s, 2), "log": str(log)}


def _frf_design_time(result: dict) -> dict:
    """``{"gfa_wall_s": ..}``: the wall time (s) of the FRF-only designs that report one (the
    GFA runs of seed 002), summed; nothing when none does."""
    times = [c["gfa_wall_s"] for c in result["controllers"].values() if "gfa_wall_s" in c]
    return {"gfa_wall_s": round(sum(times), 2)} if times else {}


def _family_plots(family: str, log: Path, result: dict) -> list[Path]:
    """The family's own figures (:meth:`FamilyTuning.write_plots`) from the job's log."""
    from optimizer.frf_data import Frd
    from optimizer.tuning import registry
    from services.mcap_log import read_log

    contents = read_log(log)
    if contents.frf is None:
        return []
    frf = contents.frf.result
    plant = Frd(frf.frequencies_hz, frf.response)
    experiments = {x.request.experiment_id: x.result for x in contents.experiments}
    return registry.tuning_class(family).write_plots(result, plant, experiments, log.parent)
