"""One run of a job's pipeline (fresh or resumed) on one axis link: :class:`JobRun`.

The same steps for every controller family (the family's plan comes from
:mod:`optimizer.tuning.registry` by ``controller.family``; nothing here knows a family):
info → FRF (measured, or read from a file) → moving mass and rigid-body feedforward →
:meth:`FamilyTuning.setup` (search box, certificate, tuner, baselines) → every baseline the spec
lists, designed on the FRF and validated on the axis (after its gate, when it was designed on an
approximation) → the tuner on the axis (experiments through :class:`JobAxis`, logged before they
are counted) → one validation experiment of the tuned controller → result.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from hal.messages import (
    AxisInfo,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    SafetyLimits,
    TrajectoryMsg,
)
from optimizer import metrics
from optimizer.experiment_client import to_controller_msg
from optimizer.families.base import ControllerFamily
from optimizer.families.pid import pid_of
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.identification import estimate_mass, identification_request
from optimizer.settling_tuner import TunerCallbacks, TunerConfig
from optimizer.task import VALIDATION_SEED_OFFSET, forward_back_moves
from optimizer.tuning import registry
from optimizer.tuning.method import Design, Lab, TuningContext
from services.jobs.errors import JobFailed
from services.jobs.frf_file import frf_from_file
from services.jobs.job_axis import JobAxis
from services.jobs.store import json_safe
from services.mcap_log import SECOND_FRF_SUFFIX

__all__ = ["JobRun"]


class _ThetaRecorder:
    """The family, remembering the last ``theta`` turned into a controller: the tuner builds
    the request right after ``to_description``, so the runner can log theta with it."""

    def __init__(self, family: ControllerFamily) -> None:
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
    """What the tuner sees: every experiment goes through :meth:`JobAxis.experiment`, with
    the theta the tuner's family last described."""

    def __init__(self, run: JobRun) -> None:
        self.run = run

    def info(self) -> AxisInfo:
        return self.run.info()

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        fam = self.run.family
        return self.run.experiment(req, fam.take(), list(fam.names))

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        return self.run.frf(req)


class JobRun(JobAxis):
    """One run of a job's pipeline; :meth:`run` returns the job's result."""

    family: _ThetaRecorder  # the family the tuner drives (set when it starts)

    # ------------------------------------------------------------------ pipeline
    def trajectory(self, dwell_s: float | None = None) -> TrajectoryMsg:
        """The task's moves; ``dwell_s`` (s) overrides the dwell (the validation window)."""
        t = self.spec.task
        return forward_back_moves(
            t.distance_m, t.move_time_s, t.dwell_s if dwell_s is None else dwell_s
        )

    def limits(self) -> SafetyLimits:
        """The job's trip limits for every tuning and validation experiment."""
        return SafetyLimits(**self.spec.limits.model_dump())

    def feasibility_spec(self) -> FeasibilitySpec:
        fs = self.spec.feasibility
        bands = tuple((g.f_from_hz, g.f_to_hz, g.max_db) for g in fs.gain_limits)
        return FeasibilitySpec(modulus_margin_db=fs.modulus_margin_db, open_loop_limits=bands)

    def plant(self, fs_hz: float) -> tuple[Frd, Frd | None]:
        """The plant FRF (m/N) and, with ``frf.second_amplitude_ratio``, the same axis
        identified at that fraction of the amplitude (None from a file)."""
        f = self.spec.frf
        eid = f"{self.job.id}-frf"
        if f.file is not None:
            res = self.cache.pop(eid, None)
            if not isinstance(res, FrfResult):
                res = frf_from_file(f.file, eid)
                self.log.write_frf(res, None)
            return _frd(res), None
        plant = _frd(self.frf(self._identification(eid, fs_hz, f.rms_n, self.spec.seed)))
        if f.second_amplitude_ratio is None:
            return plant, None
        rms2 = f.rms_n * f.second_amplitude_ratio
        req = self._identification(eid + SECOND_FRF_SUFFIX, fs_hz, rms2, self.spec.seed + 1)
        return plant, _frd(self.frf(req))

    def _identification(self, eid: str, fs_hz: float, rms_n: float, seed: int) -> FrfRequest:
        f = self.spec.frf
        return identification_request(
            eid, fs_hz, f.f_min_hz, f.f_max_hz, f.lines, rms_n, seed, f.id_mass_guess_kg,
            f.id_crossover_hz,
        )  # fmt: skip

    def _validate(self, design: Design, ff: np.ndarray) -> dict[str, Any]:
        """One validation experiment of ``design`` in the ``validation_dwell_s`` window: its
        worst-case settling time (ms). And one on the task itself (``task_settling_ms``, when
        that window is longer than the task's dwell): after the task's shorter rest a loop's
        slow tail below the bound (the base-frame mode) is still there when the next move
        starts, and the next move settles later than the longer window shows (README, the
        dwell carry-over)."""
        theta = np.asarray(design.theta, dtype=float)
        t = self.spec.task
        res, eid = self._validation_run(design, theta, ff, "val", t.validation_dwell_s)
        ts, censored = task_ts, task_censored = self._settling_in_window(res)
        if t.validation_dwell_s != t.dwell_s:
            task_res, _ = self._validation_run(design, theta, ff, "task", t.dwell_s)
            task_ts, task_censored = self._settling_in_window(task_res)
        return {
            "theta": [float(x) for x in theta],
            "censored": censored,
            "pid": pid_of(design.family, theta),
            "worst_settling_ms": round(1e3 * ts, 3) if math.isfinite(ts) else None,
            # the RMS error at rest (settling + bonding stages), nm
            "rmse_nm": round(1e9 * metrics.rms_at_rest(res.e, res.segments), 3)
            if res.status == "ok"
            else None,
            "status": res.status,
            "validation_id": eid,
            "task_settling_ms": round(1e3 * task_ts, 3) if math.isfinite(task_ts) else None,
            "task_censored": task_censored,
        }

    def _validation_run(
        self, design: Design, theta: np.ndarray, ff: np.ndarray, kind: str, dwell_s: float
    ) -> tuple[ExperimentResult, str]:
        """``design``'s experiment ``<job>-<kind>-<name>`` on the task's moves with ``dwell_s``
        (s) of rest after each, the validation's noise seed; (result, experiment id)."""
        req = ExperimentRequest(
            experiment_id=f"{self.job.id}-{kind}-{design.name.lower()}",
            controller=to_controller_msg(design.family.to_description(theta), ff),
            trajectory=self.trajectory(dwell_s),
            repetitions=self.spec.task.repetitions, channels=["r", "e", "u"],
            seed=self.spec.seed + VALIDATION_SEED_OFFSET, limits=self.limits(),
        )  # fmt: skip
        return self.experiment(req, theta, list(design.family.names)), req.experiment_id

    def _settling_in_window(self, res: ExperimentResult) -> tuple[float, bool]:
        """Worst-case settling time (s) of ``res`` and whether it is censored: still outside
        the bound at the end of a move's window (the time is then a lower bound) or not run."""
        if res.status != "ok" or res.e.size == 0:
            return math.inf, True
        return metrics.censored_worst_settling_time(
            res.e, res.fs_hz, res.segments, self.spec.task.e_b_m
        )

    def _validate_gated(self, design: Design, ctx: TuningContext) -> dict[str, Any]:
        """:meth:`_validate` after the design's gate: a controller designed on an approximation
        (FBA-HIGS on its describing function) reaches the axis only with the job's certificate
        on the measured FRF (the one every tuner candidate passes); without it the design is
        reported as not run, and why."""
        if design.theta is None:
            return {
                "theta": None, "pid": None, "censored": True, "worst_settling_ms": None,
                "status": "none", "validation_id": None, "task_settling_ms": None,
                "task_censored": True,
            }  # fmt: skip
        if design.gate is None:
            return self._validate(design, ctx.ff if design.ff is None else design.ff)
        theta = np.asarray(design.theta, float)
        verdict = design.gate(ctx.plant, design.family, theta[None, :])
        status = None if verdict.status is None else str(verdict.status[0])
        self.log.write_feasibility(
            theta, bool(verdict.feasible[0]), verdict.reasons[0],
            theta_names=list(design.family.names),
            details={"certificate": status, "baseline": design.name},
        )  # fmt: skip
        if verdict.feasible[0]:
            return {
                **self._validate(design, ctx.ff if design.ff is None else design.ff),
                "certified": True,
            }
        return {
            "theta": [float(x) for x in theta], "pid": None, "censored": True, "certified": False,
            "worst_settling_ms": None, "status": "not run", "validation_id": None,
            "task_settling_ms": None, "task_censored": True,
            "reason": "; ".join(verdict.reasons[0]) or "not certified",
        }  # fmt: skip

    def _observe(self, family: ControllerFamily) -> _ThetaRecorder:
        """The tuner's family, wrapped so that each experiment is logged with its theta."""
        self.family = _ThetaRecorder(family)
        return self.family

    def _lab(self, ctx: TuningContext, priors: tuple[Design, ...] = ()) -> Lab:
        """The axis for an experiment-driven method: the task, budgets and trip limits, and
        the designs the job already has (``priors``)."""
        spec = self.spec
        b, t = spec.budget, spec.tau
        cfg = TunerConfig(
            e_b_m=spec.task.e_b_m, tau_lo=t.lo, tau_hi=t.hi, tau_tol=t.tol,
            max_experiments=b.max_experiments, max_experiments_per_tau=b.max_experiments_per_tau,
            max_wall_s=math.inf if b.max_wall_s is None else b.max_wall_s,
            ff_gains=tuple(float(x) for x in ctx.ff), repetitions=spec.task.repetitions,
            seed=spec.seed, job_id=f"{self.job.id}-esc", limits=self.limits(),
        )  # fmt: skip
        return Lab(_TunerClient(self), self.trajectory(), cfg, self._callbacks(), self._observe,
                   priors)  # fmt: skip

    def _callbacks(self) -> TunerCallbacks:
        def on_feasibility(d: dict) -> None:
            if self.replaying:
                return
            status = d.get("status")
            reasons = [[r for r in ([why] if isinstance(why, str) else why or []) if r]
                       for why in d["reasons"]]  # fmt: skip
            # the batch as it came (the log converts it once, as columns)
            self.log.write_feasibilities(
                d["theta"],
                d["feasible"],
                reasons,
                theta_names=list(self.family.names),
                details=None if status is None else [{"certificate": str(x)} for x in status],
            )

        def on_iteration(d: dict) -> None:
            with self.job.cond:
                self.job.progress["j_best_m"] = d.get("j_best")
            if self.replaying:
                return
            fs = float(self.family.fs)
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
        fs = float(self.info().fs_hz)
        self._phase("frf")
        plant, second = self.plant(fs)
        mass = estimate_mass(plant, spec.frf.mass_band_hz)
        ctx = TuningContext(fs, plant, mass, np.array([0.0, 0.0, mass, 0.0, 0.0]),
                            self.feasibility_spec(), spec.seed, second)  # fmt: skip
        self._phase("box")
        setup = registry.tuning_for(spec.controller).setup(ctx)
        self._observe(setup.search)
        controllers: dict[str, dict[str, Any]] = {}
        designs: list[Design] = []
        self._phase("baselines", baselines=list(spec.baselines))
        # in the setup's order, whatever the spec's (a job's experiment sequence is fixed)
        for name in (n for n in setup.baselines if n in spec.baselines):
            for method in setup.baselines[name]:
                d = method.design(ctx, self._lab(ctx) if method.asks_experiments else None)
                designs.append(d)
                controllers[d.name] = {**self._validate_gated(d, ctx),
                                       "experiments": d.experiments, **d.report}  # fmt: skip
                self.mgr.emit(job, "baseline", {"name": d.name, **controllers[d.name]})
        self._phase("esc")
        # the baselines' designs are the tuner's starting points (ESC measures those in its box)
        lab = self._lab(ctx, tuple(designs)) if setup.tuner.asks_experiments else None
        tuned = setup.tuner.design(ctx, lab)
        self._phase("validation")
        controllers = {
            tuned.name: {**self._validate_gated(tuned, ctx), "experiments": tuned.experiments},
            **controllers,
        }
        reductions = {
            f"reduction_vs_{m.key}": _reduction(controllers, m.name, tuned.name)
            for m in setup.baseline_methods()
        }
        reductions.update({
            f"reduction_rmse_vs_{m.key}": _reduction(controllers, m.name, tuned.name, "rmse_nm")
            for m in setup.baseline_methods()
        })  # fmt: skip
        reductions.update({
            f"reduction_task_vs_{m.key}": _task_reduction(controllers, m.name, tuned.name)
            for m in setup.baseline_methods()
        })  # fmt: skip
        self._phase("done")
        self._store_progress(force=True)
        return json_safe(
            {
                "job_id": job.id, "machine": spec.axis.machine, "axis": spec.axis.axis,
                "e_b_m": spec.task.e_b_m, "mass_kg": mass, "fs_hz": fs,
                "plant": ctx.plants.summary(),  # plant type and disk radii the certificate used
                "theta_names": list(setup.search.names),
                "box": {"lower": setup.search.lower.tolist(), "upper": setup.search.upper.tolist()},
                "controllers": controllers,
                "tuned": tuned.name,  # which of the controllers the tuner designed
                **reductions,
                "tuner": tuned.summary,
                "wall_s": round(time.perf_counter() - self._t0, 3),
            }
        )  # fmt: skip


def _frd(res: FrfResult) -> Frd:
    """The FRF of a measurement (m/N); a failed one fails the job naming why."""
    if res.status != "ok":
        raise JobFailed(f"frf: measurement {res.status}: {res.field} {res.reason}".strip())
    return Frd(res.frequencies_hz, res.response, res.variance if res.variance.size else None)


def _task_reduction(controllers: dict[str, dict[str, Any]], base: str, tuned: str) -> float | None:
    """:func:`_reduction` of the settling times on the task's own dwell; None when either is
    censored (not settled before the next move: only a bound)."""
    if any(controllers.get(n, {}).get("task_censored", True) for n in (base, tuned)):
        return None
    return _reduction(controllers, base, tuned, "task_settling_ms")


def _reduction(
    controllers: dict[str, dict[str, Any]], base: str, tuned: str,
    metric: str = "worst_settling_ms",
) -> float | None:  # fmt: skip
    """Reduction of ``tuned``'s ``metric`` (default the settling time; ``"rmse_nm"`` the RMS
    error at rest) vs ``base`` in percent (None if either is missing)."""
    esc = controllers.get(tuned, {}).get(metric)
    ref = controllers.get(base, {}).get(metric)
    if esc is None or ref is None or ref <= 0:
        return None
    return round(100.0 * (1.0 - esc / ref), 1)
