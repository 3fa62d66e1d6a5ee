"""The end of a fleet: the common design (one controller for every machine) and the report.

Once every job of the fleet is final, the coordinator (:mod:`services.fleet.manager`):

1. reads each done job's two FRFs and result from its log and store record, and builds each
   machine's tuning context and family plan (:mod:`optimizer.tuning.registry`, by the job's
   ``controller.family``; the box the union of the jobs' boxes). The common family is the
   first machine's (its theta -> controller map, so one theta is one controller everywhere);
2. FRF only: the worst case over the fleet's FRFs — FBA under every machine's certificate at
   once (:func:`optimizer.fleet_design.fba_common`), validated on every machine (``common-frf``)
   in the validation window and, as a job does, on the task's own dwell;
3. machine in the loop: the cascaded tuner with that joint certificate, each candidate run on
   the ``common.subset`` machines whose ``common-frf`` validation settled slowest, its cost the
   worst over them (:class:`optimizer.fleet_design.WorstOfClient`); validated on every machine
   (``common``);
4. the report: per machine individual ESC, ``common``, ``common-frf`` and the job's FBA, the
   fleet's worst and median of each, a PNG (:mod:`services.fleet.report`).

Every experiment of steps 2-3 is logged to ``<runs>/<fleet>/common.mcap`` before it is used;
a coordinator that dies here is replaced and the new one answers the logged experiments from
that log (the ids are deterministic), so none is repeated. The axes are held with leases
(owner ``<fleet>-common``) while this runs.
"""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from hal.lease import LeaseRequest, busy_message
from hal.messages import ExperimentRequest, ExperimentResult, SafetyLimits
from optimizer import metrics
from optimizer.experiment_client import to_controller_msg
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.fleet_design import WorstOfClient, all_feasible, fba_common
from optimizer.frf_data import Frd
from optimizer.identification import estimate_mass
from optimizer.settling_tuner import SettlingTuner, TunerConfig
from optimizer.task import VALIDATION_SEED_OFFSET, forward_back_moves
from optimizer.tuning import registry
from optimizer.tuning.method import TuningContext
from services.fleet.report import fleet_report
from services.jobs.errors import AxisBusy, JobFailed
from services.jobs.spec import JobSpec, parse_logged_spec
from services.mcap_log import JobLog, read_log

__all__ = ["finish_fleet"]

LEASE_TTL_S = 5.0


class _Machine:
    """One done job of the fleet: its spec, FRFs, context, plan and axis link."""

    def __init__(self, job_id: str, log_path: str, result: dict[str, Any]) -> None:
        contents = read_log(log_path)
        if contents.frf is None or contents.spec is None:
            raise JobFailed(f"log: {log_path} has no FRF or spec")
        self.job_id = job_id
        self.spec: JobSpec = parse_logged_spec(contents.spec)
        self.machine = self.spec.axis.machine
        self.result = result
        self.plant = _frd(contents.frf.result)
        self.second = None if contents.second_frf is None else _frd(contents.second_frf.result)
        self.link: Any = None


def _frd(res: Any) -> Frd:
    return Frd(res.frequencies_hz, res.response, res.variance if res.variance.size else None)


def _feasibility(spec: JobSpec) -> FeasibilitySpec:
    fs = spec.feasibility
    bands = tuple((g.f_from_hz, g.f_to_hz, g.max_db) for g in fs.gain_limits)
    return FeasibilitySpec(modulus_margin_db=fs.modulus_margin_db, open_loop_limits=bands)


def _union_box(machines: list[_Machine]) -> tuple[list[float], list[float]]:
    lo = np.min([m.result["box"]["lower"] for m in machines], axis=0)
    hi = np.max([m.result["box"]["upper"] for m in machines], axis=0)
    return lo.tolist(), hi.tolist()


class _Common:
    """The common design's run: contexts, certificate, the log and the axes."""

    def __init__(self, fm: Any, fleet_id: str, machines: list[_Machine], run_dir: Path) -> None:
        self.fm, self.fleet_id, self.machines = fm, fleet_id, machines
        ref = machines[0]
        lo, hi = _union_box(machines)
        fs = float(ref.result["fs_hz"])
        certs = []
        for i, m in enumerate(machines):
            mass = estimate_mass(m.plant, m.spec.frf.mass_band_hz)
            ctx = TuningContext(fs, m.plant, mass, np.array([0.0, 0.0, mass, 0.0, 0.0]),
                                _feasibility(m.spec), m.spec.seed, m.second)  # fmt: skip
            controller = m.spec.controller.model_copy(update={"lower": lo, "upper": hi})
            setup = registry.tuning_for(controller).setup(ctx)
            certs.append((m.plant, setup.certificate))
            if i == 0:
                self.ctx, self.family = ctx, setup.search
                self.bound_ratio = controller.tuner_bound_ratio
        self.certificate = all_feasible(certs)
        self.spec = ref.spec
        self.owner = f"{fleet_id}-common"
        log_path = run_dir / "common.mcap"
        run_dir.mkdir(parents=True, exist_ok=True)
        if log_path.exists():
            self.log = JobLog.resume(log_path)
            self.cache = {x.request.experiment_id: x.result for x in self.log.previous.experiments}
        else:
            self.log = JobLog(log_path, self.owner)
            self.log.write_spec({"fleet": fleet_id, "machines": [m.machine for m in machines]})
            self.cache = {}
        self.executed = 0
        self._done = threading.Event()

    # ------------------------------------------------------------------ axes
    def take_axes(self) -> None:
        req = LeaseRequest(op="acquire", owner=self.owner, ttl_s=LEASE_TTL_S)
        for m in self.machines:
            m.link = self.fm.jobs.connector.link(m.spec.axis)
            reply = m.link.lease(req)
            if not reply.granted:
                raise AxisBusy(busy_message(m.machine, m.spec.axis.axis, reply))
        threading.Thread(target=self._renew, args=(req,), daemon=True).start()

    def _renew(self, req: LeaseRequest) -> None:
        while not self._done.wait(LEASE_TTL_S / 3):
            for m in self.machines:
                try:
                    m.link.lease(req)
                except Exception:  # away: the experiment waits for it, renew when back
                    pass

    def release(self) -> None:
        self._done.set()
        for m in self.machines:
            if m.link is not None:
                try:
                    m.link.lease(LeaseRequest(op="release", owner=self.owner))
                except Exception:
                    pass
        self.log.close()

    def run_on(self, m: _Machine, req: ExperimentRequest) -> ExperimentResult:
        """``req`` on machine ``m``: from the log if it ran already, else on the axis and then
        logged (before it is used)."""
        hit = self.cache.get(req.experiment_id)
        if hit is not None:
            return hit
        res = m.link.client.run_experiment(req)
        self.log.write_experiment(req, res)
        self.executed += 1
        return res

    # ------------------------------------------------------------------ designs
    def validate(self, name: str, theta: np.ndarray, task: bool = False) -> dict[str, float | None]:
        """One validation experiment of ``theta`` on every machine (concurrently): worst
        settling time (ms) per machine, None if not settled in the window; in the
        ``validation_dwell_s`` window (``<owner>-val-<name>-<machine>``) or, ``task``, on the
        task's own dwell (``<owner>-task-<name>-<machine>``)."""
        t = self.spec.task
        kind, dwell = ("task", t.dwell_s) if task else ("val", t.validation_dwell_s)
        base = ExperimentRequest(
            experiment_id=f"{self.owner}-{kind}-{name}",
            controller=to_controller_msg(self.family.to_description(theta), self.ctx.ff),
            trajectory=forward_back_moves(t.distance_m, t.move_time_s, dwell),
            repetitions=t.repetitions, channels=["r", "e", "u"],
            seed=self.spec.seed + VALIDATION_SEED_OFFSET,
            limits=SafetyLimits(**self.spec.limits.model_dump()),
        )  # fmt: skip
        out: dict[str, float | None] = {}
        with ThreadPoolExecutor(max_workers=len(self.machines)) as pool:
            futures = [
                pool.submit(
                    self.run_on,
                    m,
                    base.model_copy(update={"experiment_id": f"{base.experiment_id}-{m.machine}"}),
                )  # fmt: skip
                for m in self.machines
            ]
            for m, f in zip(self.machines, futures, strict=True):
                out[m.machine] = _settling_ms(f.result(), t.e_b_m)
        return out

    def validate_task(
        self, name: str, theta: np.ndarray, window: dict[str, float | None]
    ) -> dict[str, float | None]:
        """:meth:`validate` on the task's dwell; the ``window`` figures when that is the
        validation window (no second experiment)."""
        t = self.spec.task
        return window if t.dwell_s == t.validation_dwell_s else self.validate(name, theta, True)

    def tune(self, subset: list[_Machine], max_experiments: int, per_tau: int) -> np.ndarray:
        s = self.spec
        cfg = TunerConfig(
            e_b_m=s.task.e_b_m * self.bound_ratio, tau_lo=s.tau.lo, tau_hi=s.tau.hi,
            tau_tol=s.tau.tol, max_experiments=max_experiments,
            max_experiments_per_tau=min(per_tau, max_experiments),
            ff_gains=tuple(float(x) for x in self.ctx.ff), repetitions=s.task.repetitions,
            seed=s.seed, job_id=f"{self.owner}-esc",
            limits=SafetyLimits(**s.limits.model_dump()),
        )  # fmt: skip
        client = WorstOfClient(
            subset[0].link.client.info, lambda k, r: self.run_on(subset[k], r), len(subset)
        )
        t = s.task
        try:
            tuner = SettlingTuner(
                client, self.family, self.ctx.plant,
                forward_back_moves(t.distance_m, t.move_time_s, t.dwell_s), self.ctx.spec, cfg,
                checker=self.certificate,
            )  # fmt: skip
            res = tuner.run()
        finally:
            client.close()
        if res.theta is None:
            raise JobFailed("common: the tuner found no controller settling on the subset")
        return np.asarray(res.theta, float)


def _settling_ms(res: ExperimentResult, e_b_m: float) -> float | None:
    if res.status != "ok":
        return None
    ts, censored = metrics.censored_worst_settling_time(res.e, res.fs_hz, res.segments, e_b_m)
    return None if censored or not math.isfinite(ts) else round(1e3 * ts, 3)


def _slowest(values: dict[str, float | None], k: int) -> list[str]:
    """The ``k`` machines with the largest settling time (not settled first)."""
    return sorted(values, key=lambda m: -(values[m] if values[m] is not None else math.inf))[:k]


def finish_fleet(fm: Any, fleet_id: str) -> dict[str, Any]:
    """The fleet's common design (if enabled) and report (module docstring)."""
    rec = fm.store.get_fleet(fleet_id)
    jobs = fm.store.fleet_jobs(fleet_id)
    done = [j for j in jobs if j.state == "done" and j.result]
    run_dir = fm.jobs.runs_dir / fleet_id
    common: dict[str, dict[str, float | None]] = {}
    common_task: dict[str, dict[str, float | None]] = {}
    info: dict[str, Any] = {}
    opts = rec.spec.get("common") or {}
    if opts.get("enabled", True) and done:
        machines = [_Machine(j.id, j.log_path, j.result) for j in done]
        run = _Common(fm, fleet_id, machines, run_dir)
        try:
            fm.store.update_fleet(fleet_id, progress={**rec.progress, "phase": "common-frf"})
            run.take_axes()
            theta_frf = fba_common(run.family, run.ctx.plant, run.certificate, seed=run.spec.seed)
            common["common-frf"] = run.validate("frf", theta_frf)
            common_task["common-frf"] = run.validate_task("frf", theta_frf, common["common-frf"])
            subset_ids = _slowest(common["common-frf"], int(opts.get("subset", 3)))
            subset = [m for m in machines if m.machine in subset_ids]
            fm.store.update_fleet(fleet_id, progress={**rec.progress, "phase": "common-esc",
                                                      "subset": subset_ids})  # fmt: skip
            theta = run.tune(subset, int(opts.get("max_experiments", 300)),
                             int(opts.get("max_experiments_per_tau", 100)))  # fmt: skip
            common["common"] = run.validate("esc", theta)
            common_task["common"] = run.validate_task("esc", theta, common["common"])
            info = {
                "theta_names": list(run.family.names), "theta_common": theta.tolist(),
                "theta_common_frf": theta_frf.tolist(), "subset": subset_ids,
                "log": str(run_dir / "common.mcap"), "experiments_executed": run.executed,
                "experiments_replayed": len(run.cache),
            }  # fmt: skip
        finally:
            run.release()
    return fleet_report(fleet_id, jobs, common, info, run_dir, common_task)
