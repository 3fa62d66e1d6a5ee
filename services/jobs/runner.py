"""One run of a job's pipeline (fresh or resumed) on one axis link: :class:`JobRun`.

Every experiment goes through :meth:`JobRun.experiment`: answered from the resume cache or run on
the axis, and logged (flushed) before the tuner sees and counts it.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from hal.messages import (
    AxisInfo,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    MoveMsg,
    SafetyLimits,
    TrajectoryMsg,
    encode,
)
from optimizer import metrics
from optimizer.baselines.fba import fba_tune
from optimizer.baselines.loop_shaping import LoopShapePidFamily, loop_shaping_tune
from optimizer.experiment_client import to_controller_msg
from optimizer.families.pid import PidFamily
from optimizer.feasibility.checkers import Checker, higs_checker
from optimizer.feasibility.circle import CircleOptions
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.settling_tuner import (
    SettlingTuner,
    TunerCallbacks,
    TunerConfig,
)
from optimizer.studies.headline import (
    VALIDATION_SEED_OFFSET,
    WIDE_LOWER,
    WIDE_UPPER,
    build_search_family,
    estimate_mass,
    identification_request,
    pid_of,
)
from optimizer.studies.higs_comparison import fba_baselines, higs_family, higs_search_family
from services.jobs.errors import JobCancelled, JobFailed
from services.jobs.frf_file import frf_from_file
from services.jobs.store import json_safe
from services.mcap_log import JobLog

if TYPE_CHECKING:
    from services.jobs.connectors import AxisLink
    from services.jobs.manager import JobManager, _Job

__all__ = ["JobRun"]


class _ThetaRecorder:
    """The family, remembering the last ``theta`` turned into a controller: the tuner builds
    the request right after ``to_description``, so the runner can log theta with it."""

    def __init__(self, family: PidFamily) -> None:
        self._family = family
        self.last: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._family, name)

    def to_description(self, theta: np.ndarray) -> Any:
        self.last = np.array(theta, dtype=float)
        return self._family.to_description(theta)

    def take(self) -> np.ndarray | None:
        theta, self.last = self.last, None
        return theta


class _TunerClient:
    """What the tuner sees: every experiment goes through :meth:`JobRun.experiment`."""

    def __init__(self, ex: JobRun) -> None:
        self.ex = ex

    def info(self) -> AxisInfo:
        return self.ex.info()

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        return self.ex.experiment(req, self.ex.family.take())

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        return self.ex.frf(req)


class JobRun:
    """One run of a job's pipeline (fresh or resumed) on one axis link."""

    def __init__(
        self, mgr: JobManager, job: _Job, link: AxisLink, log: JobLog, cache: dict[str, Any]
    ) -> None:
        self.mgr = mgr
        self.job = job
        self.spec = job.spec
        self.link = link
        self.log = log
        self.cache = cache
        self.family: _ThetaRecorder  # set in run()
        self.certificate: Checker = higs_checker()  # run() sets the job's (HIGS jobs)
        self._last_progress = 0.0
        self._t0 = time.perf_counter()

    # ------------------------------------------------------------------ guarded axis calls
    def _checkpoint(self) -> None:
        """Between experiments: honour pause (block) and cancel (raise)."""
        job = self.job
        paused = False
        while True:
            with job.cond:
                if job.cancel_requested:
                    raise JobCancelled()
                if not job.pause_requested:
                    break
            if not paused:
                paused = True
                self.mgr.set_state(job, "paused")
            with job.cond:
                job.cond.wait(0.5)
        if paused:
            self.mgr.set_state(job, "running")

    def _with_axis(self, what: str, call: Callable[[], Any]) -> Any:
        """``call()``, retried while the axis is away, for at most ``lost_timeout_s``."""
        from hal.client import AxisLost, AxisNotFound, AxisTimeout, HalError

        axis = self.spec.axis
        deadline: float | None = None
        while True:
            try:
                out = call()
                if deadline is not None:
                    self.mgr.set_state(self.job, "running")
                return out
            except (AxisLost, AxisNotFound, AxisTimeout) as exc:
                now = time.monotonic()
                if deadline is None:
                    deadline = now + axis.lost_timeout_s
                    self.log.write_event("axis_lost", f"{what}: {exc}")
                    self.mgr.set_state(self.job, "waiting_for_axis", f"{what}: {exc}")
                if self.link.wait_for is None or now >= deadline:
                    raise JobFailed(
                        f"axis {axis.machine}/{axis.axis} lost during {what} and not back within "
                        f"{axis.lost_timeout_s:g} s: {exc}"
                    ) from None
                while time.monotonic() < deadline:
                    if self.job.cancel_requested:
                        raise JobCancelled() from None
                    if self.link.wait_for(min(0.5, max(deadline - time.monotonic(), 0.0))):
                        break
            except HalError as exc:
                if exc.result is not None:
                    return exc.result
                raise JobFailed(f"{what}: {exc}") from None

    def info(self) -> AxisInfo:
        return self._with_axis("info", self.link.client.info)

    def frf(self, req: FrfRequest) -> FrfResult:
        hit = self.cache.pop(req.experiment_id, None)
        if isinstance(hit, FrfResult):
            return hit
        self._checkpoint()
        res = self._run_on_axis(req, lambda: self.link.client.measure_frf(req))
        self.log.write_frf(res, req)
        return res

    def _run_on_axis(self, req: Any, call: Callable[[], Any]) -> Any:
        with self.job.cond:
            self.job.running_experiment = req.experiment_id
        try:
            return self._with_axis(req.experiment_id, call)
        finally:
            with self.job.cond:
                self.job.running_experiment = None

    def experiment(
        self, req: ExperimentRequest, theta: np.ndarray | None, names: list[str] | None = None
    ) -> ExperimentResult:
        """Replayed from the cache, or run on the axis and logged before anyone counts it;
        ``names`` of theta's entries (default the searched family's)."""
        hit = self.cache.pop(req.experiment_id, None)
        replayed = hit is not None
        if replayed:
            logged_req, result = hit
            if encode(logged_req) != encode(req):
                # the pipeline asked for something else under this id (code or spec changed):
                # a replayed result would be pinned on a controller that never ran
                raise JobFailed(
                    f"resume: logged experiment {req.experiment_id} was a different request; "
                    "the log does not match this job's pipeline"
                )
        else:
            # the first request the log cannot answer ends the replay: what is left in the cache
            # was never asked for again and must not keep the job in replay mode
            self.cache.clear()
            self._checkpoint()
            result = self._run_on_axis(req, lambda: self.link.client.run_experiment(req))
        settle = self._settling_s(result)
        if not replayed:
            names = None if theta is None else list(names or self.family.names)
            self.log.write_experiment(
                req, result, theta=theta, theta_names=names, metrics=self._metrics(result, settle)
            )
        with self.job.cond:
            p = self.job.progress
            p["replayed" if replayed else "executed"] += 1
            if req.experiment_id.startswith(f"{self.job.id}-esc-"):
                p["experiments"] += 1
            if math.isfinite(settle) and (
                p["best_settling_ms"] is None or 1e3 * settle < p["best_settling_ms"]
            ):
                p["best_settling_ms"] = round(1e3 * settle, 3)
            index = p["executed"] + p["replayed"] - 1
        self.mgr.emit(
            self.job, "experiment",
            {"index": index, "experiment_id": req.experiment_id, "status": result.status,
             "settling_ms": 1e3 * settle, "replayed": replayed},
        )  # fmt: skip
        self._store_progress()
        if self.job.cancel_requested:
            raise JobCancelled()
        return result

    def _settling_s(self, res: ExperimentResult) -> float:
        if res.status != "ok" or res.e.size == 0:
            return math.inf
        return float(
            metrics.worst_settling_time(res.e, res.fs_hz, res.segments, self.spec.task.e_b_m)
        )

    def _metrics(self, res: ExperimentResult, settle: float) -> dict[str, float]:
        """The logged metrics of ``res``; ``settle`` its :meth:`_settling_s` (s)."""
        out = {"worst_settling_time_s": settle}
        if res.e.size:
            out["max_abs_e_m"] = float(np.max(np.abs(res.e)))
        return out

    def _store_progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_progress >= self.mgr.progress_every_s:
            self._last_progress = now
            with self.job.cond:
                progress = dict(self.job.progress)
            self.mgr.store.update(self.job.id, progress=progress)

    def _phase(self, phase: str, **data: Any) -> None:
        with self.job.cond:
            self.job.progress["phase"] = phase
        self.log.write_event("phase", phase, data)
        self.mgr.emit(self.job, "phase", {"phase": phase, **data})
        self._store_progress(force=True)

    @property
    def replaying(self) -> bool:
        return bool(self.cache)

    # ------------------------------------------------------------------ pipeline
    def trajectory(self, dwell_s: float | None = None) -> TrajectoryMsg:
        """The task's moves; ``dwell_s`` (s) overrides the dwell (the validation window)."""
        t = self.spec.task
        mv = {"move_time_s": t.move_time_s, "dwell_s": t.dwell_s if dwell_s is None else dwell_s}
        return TrajectoryMsg(
            moves=[MoveMsg(distance_m=t.distance_m, **mv), MoveMsg(distance_m=-t.distance_m, **mv)]
        )

    def limits(self) -> SafetyLimits:
        """The job's trip limits for every tuning and validation experiment."""
        return SafetyLimits(**self.spec.limits.model_dump())

    def feasibility_spec(self) -> FeasibilitySpec:
        fs = self.spec.feasibility
        bands = tuple((g.f_from_hz, g.f_to_hz, g.max_db) for g in fs.gain_limits)
        return FeasibilitySpec(modulus_margin_db=fs.modulus_margin_db, open_loop_limits=bands)

    def plant(self, fs_hz: float) -> Frd:
        f = self.spec.frf
        eid = f"{self.job.id}-frf"
        if f.file is not None:
            res = self.cache.pop(eid, None)
            if not isinstance(res, FrfResult):
                res = frf_from_file(f.file, eid)
                self.log.write_frf(res, None)
        else:
            req = identification_request(
                eid, fs_hz, f.f_min_hz, f.f_max_hz, f.lines, f.rms_n, self.spec.seed,
                f.id_mass_guess_kg, f.id_crossover_hz,
            )  # fmt: skip
            res = self.frf(req)
        if res.status != "ok":
            raise JobFailed(f"frf: measurement {res.status}: {res.field} {res.reason}".strip())
        return Frd(res.frequencies_hz, res.response, res.variance if res.variance.size else None)

    def _validate(
        self, name: str, theta: np.ndarray, ff: np.ndarray, family: Any = None
    ) -> dict[str, Any]:
        """One validation experiment of a controller (of ``family``, default the searched one)
        in the ``validation_dwell_s`` window: its worst-case settling time (ms)."""
        desc = (family or self.family).to_description(theta)
        req = ExperimentRequest(
            experiment_id=f"{self.job.id}-val-{name.lower()}",
            controller=to_controller_msg(desc, ff),
            trajectory=self.trajectory(self.spec.task.validation_dwell_s),
            repetitions=self.spec.task.repetitions, channels=["r", "e", "u"],
            seed=self.spec.seed + VALIDATION_SEED_OFFSET, limits=self.limits(),
        )  # fmt: skip
        self.family.take()  # the recorder saw this description: theta is passed explicitly
        fam = family or self.family
        res = self.experiment(req, np.asarray(theta, dtype=float), list(fam.names))
        ts = self._settling_s(res)
        # still outside the bound at the end of the window: the settling time is a lower bound
        censored = res.status != "ok" or bool(
            metrics.unsettled_moves(res.e, res.segments, self.spec.task.e_b_m).size
        )
        return {
            "theta": [float(x) for x in theta],
            "censored": censored,
            "pid": pid_of(family or self.family, theta),
            "worst_settling_ms": round(1e3 * ts, 3) if math.isfinite(ts) else None,
            "status": res.status,
            "validation_id": req.experiment_id,
        }

    def _validate_certified(
        self, name: str, theta: np.ndarray, ff: np.ndarray, family: Any, plant: Frd
    ) -> dict[str, Any]:
        """:meth:`_validate` for a baseline tuned on an approximation (FBA-HIGS on its describing
        function): a nonlinear controller reaches the axis only with the job's circle
        certificate on the measured FRF (the one every ESC-HIGS candidate passes); without it
        the baseline is reported as not run, and why."""
        if not hasattr(family, "higs_sections"):  # a linear family: its FRF check was exact
            return self._validate(name, theta, ff, family)
        verdict = self.certificate(plant, family, np.asarray(theta, float)[None, :])
        status = None if verdict.status is None else str(verdict.status[0])
        self.log.write_feasibility(
            theta, bool(verdict.feasible[0]), verdict.reasons[0], theta_names=list(family.names),
            details={"certificate": status, "baseline": name},
        )  # fmt: skip
        if verdict.feasible[0]:
            return self._validate(name, theta, ff, family)
        return {
            "theta": [float(x) for x in theta], "pid": None, "censored": True,
            "worst_settling_ms": None, "status": "not run", "validation_id": None,
            "reason": "; ".join(verdict.reasons[0]) or "not certified",
        }  # fmt: skip

    def _callbacks(self) -> TunerCallbacks:
        names = list(self.family.names)
        fs = float(self.family.fs)

        def on_feasibility(d: dict) -> None:
            if self.replaying:
                return
            status = d.get("status")
            for i, (theta, ok, why) in enumerate(
                zip(d["theta"], d["feasible"], d["reasons"], strict=False)
            ):
                reasons = [why] if isinstance(why, str) else list(why or [])
                details = None if status is None else {"certificate": str(status[i])}
                self.log.write_feasibility(theta, bool(ok), [r for r in reasons if r],
                                           theta_names=names, details=details)  # fmt: skip

        def on_iteration(d: dict) -> None:
            with self.job.cond:
                self.job.progress["j_best_m"] = d.get("j_best")
            if self.replaying:
                return
            counts = {k: int(d[k]) for k in ("evals", "experiments", "feasible_in_batch", "batch")}
            lo, hi = self.job.progress["tau_lo"], self.job.progress["tau_hi"]
            self.log.write_iteration(
                int(d["iteration"]), (lo or 0) / fs, (hi if hi is not None else d["tau"]) / fs,
                d.get("j_best"), counts, extra={"tau": int(d["tau"])},
            )  # fmt: skip
            self.mgr.emit(self.job, "iteration", d)

        def on_tau_step(d: dict) -> None:
            with self.job.cond:
                self.job.progress["tau_lo"] = d["tau_lo"]
                self.job.progress["tau_hi"] = d["tau_hi"]
            if not self.replaying:
                self.log.write_event("tau_step", "", d)
            self.mgr.emit(self.job, "tau_step", d)

        return TunerCallbacks(
            on_feasibility=on_feasibility, on_iteration=on_iteration, on_tau_step=on_tau_step
        )

    def run(self) -> dict[str, Any]:
        spec, job = self.spec, self.job
        info = self.info()
        fs = float(info.fs_hz)
        self._phase("frf")
        plant = self.plant(fs)
        mass = estimate_mass(plant, spec.frf.mass_band_hz)
        ff = np.array([0.0, 0.0, mass, 0.0, 0.0])
        fspec = self.feasibility_spec()
        self._phase("box")
        ctrl = spec.controller
        higs = ctrl.family == "higs"
        checker: Checker | None = None
        if higs:
            checker = higs_checker(
                fspec if ctrl.df_robustness else None,
                CircleOptions(plant_uncertainty=ctrl.plant_uncertainty),
            )
            self.certificate = checker
        if higs and ctrl.lower is not None and ctrl.upper is not None:
            lo, hi = np.array(ctrl.lower), np.array(ctrl.upper)
            family = higs_family(fs, mass, ctrl.search, ctrl.parallel_lag, lo, hi)
        elif higs:
            family = higs_search_family(
                plant, fs, mass, checker, spec.seed, ctrl.search, ctrl.parallel_lag
            )
            lo, hi = family.lower, family.upper
        elif spec.controller.lower is not None and spec.controller.upper is not None:
            lo, hi = np.array(spec.controller.lower), np.array(spec.controller.upper)
            family = (
                LoopShapePidFamily(fs, mass, lower=lo, upper=hi)
                if spec.controller.search == "shape"
                else PidFamily(fs, lower=lo, upper=hi)
            )
        else:
            family = build_search_family(
                plant, fs, mass, spec.controller.search, fspec, seed=spec.seed
            )
            lo, hi = family.lower, family.upper
        self.family = _ThetaRecorder(family)
        controllers: dict[str, dict[str, Any]] = {}
        self._phase("baselines", baselines=list(spec.baselines))
        if "fba" in spec.baselines and higs:
            for name, (fam, theta) in fba_baselines(plant, fs, fspec, seed=spec.seed).items():
                # theta is not a PID: "pid" stays empty so tables and loop plots skip it
                c = {**self._validate_certified(name, theta, ff, fam, plant), "experiments": 0,
                     "pid": None}  # fmt: skip
                controllers[name] = c
                self.mgr.emit(job, "baseline", {"name": name, **c})
        elif "fba" in spec.baselines:
            fba = fba_tune(self.family, plant, fspec, seed=spec.seed)
            controllers["FBA"] = {**self._validate("FBA", fba.theta, ff), "experiments": 0}
            self.mgr.emit(job, "baseline", {"name": "FBA", **controllers["FBA"]})
        if "ls" in spec.baselines:
            # the textbook rule places a crossover on the wide PID box, not the searched one
            wide = PidFamily(fs, WIDE_LOWER, WIDE_UPPER)
            ls = loop_shaping_tune(wide, plant, fspec)
            controllers["LS"] = {
                **self._validate("LS", ls.theta, ff, wide), "experiments": 0,
                "crossover_hz": ls.crossover_hz,
            }  # fmt: skip
            self.mgr.emit(job, "baseline", {"name": "LS", **controllers["LS"]})
        self._phase("esc")
        b, t = spec.budget, spec.tau
        cfg = TunerConfig(
            e_b_m=spec.task.e_b_m * spec.controller.tuner_bound_ratio,
            tau_lo=t.lo, tau_hi=t.hi, tau_tol=t.tol,
            max_experiments=b.max_experiments, max_experiments_per_tau=b.max_experiments_per_tau,
            max_wall_s=math.inf if b.max_wall_s is None else b.max_wall_s,
            ff_gains=tuple(float(x) for x in ff), repetitions=spec.task.repetitions,
            seed=spec.seed, job_id=f"{job.id}-esc", limits=self.limits(),
        )  # fmt: skip
        tuner = SettlingTuner(
            _TunerClient(self), self.family, plant, self.trajectory(), fspec, cfg,
            self._callbacks(), checker,
        )  # fmt: skip
        tres = tuner.run()
        esc_name = "ESC-HIGS" if higs else "ESC"
        self._phase("validation")
        if tres.theta is not None:
            esc = self._validate(esc_name, tres.theta, ff)
            if higs:
                esc["pid"] = None
        else:
            esc = {
                "theta": None,
                "pid": None,
                "censored": True,
                "worst_settling_ms": None,
                "status": "none",
                "validation_id": None,
            }
        controllers = {esc_name: {**esc, "experiments": tres.experiments}, **controllers}
        bases = (("fba_linear", "FBA-linear"), ("fba_higs", "FBA-HIGS")) if higs else (
            ("fba", "FBA"), ("ls", "LS"))  # fmt: skip
        reductions = {f"reduction_vs_{k}": _reduction(controllers, b, esc_name) for k, b in bases}
        self._phase("done")
        self._store_progress(force=True)
        return json_safe(
            {
                "job_id": job.id, "machine": spec.axis.machine, "axis": spec.axis.axis,
                "e_b_m": spec.task.e_b_m, "mass_kg": mass, "fs_hz": fs,
                "theta_names": list(self.family.names),
                "box": {"lower": lo.tolist(), "upper": hi.tolist()},
                "controllers": controllers,
                **reductions,
                "tuner": {
                    "e_b_m": cfg.e_b_m,  # what the tuner aimed for (controller.tuning_bound_ratio)
                    "experiments": tres.experiments, "stop_reason": tres.stop_reason,
                    "tau_samples": tres.tau_samples, "tau_interval": list(tres.tau_interval),
                    "feasibility_checks": tres.feasibility_checks, "infeasible": tres.infeasible,
                    "rejections": tres.rejections, "trips": tres.trips,
                    "cache_hits": tres.cache_hits, "history": tres.history,
                    **({"certificate": tres.status_counts} if higs else {}),
                },
                "wall_s": round(time.perf_counter() - self._t0, 3),
            }
        )  # fmt: skip


def _reduction(
    controllers: dict[str, dict[str, Any]], base: str, esc_name: str = "ESC"
) -> float | None:
    """Settling-time reduction of ``esc_name`` vs ``base`` in percent (None if either is
    missing)."""
    esc = controllers.get(esc_name, {}).get("worst_settling_ms")
    ref = controllers.get(base, {}).get("worst_settling_ms")
    if esc is None or ref is None or ref <= 0:
        return None
    return round(100.0 * (1.0 - esc / ref), 1)
