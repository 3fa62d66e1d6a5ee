"""A tuning job's problem, in process: what the tuner comparison and the headline start from.

The same steps as :class:`services.jobs.runner.JobRun` for the ``pid`` family with the job
spec's defaults, on an in-process simulated axis (:class:`hal.backends.sim.SimAxis` behind
:class:`~optimizer.experiment_client.AxisClient`, the interlocks of the Zenoh node), so a study
needs no Zenoh and no job log:

1. two identifications (``rms_n`` and ``second_ratio x rms_n``, seeds ``seed`` and ``seed + 1``);
2. the mass from the first FRF's mass line and acceleration feedforward ``a3 = m``;
3. :class:`~optimizer.tuning.pid.PidTuning`'s setup: the searched family and box, the robust
   certificate (every plant of the set of both FRFs) and the ESC tuner;
4. the tuner's :class:`~optimizer.settling_tuner.TunerConfig` as a job's ``Lab`` builds it;
5. the FRF-only baselines' designs (FBA, LS: :meth:`TuningProblem.baseline_designs`), which
   a job hands to its tuner as starting points.

:func:`validate` is the job's validation experiment (200 ms window, its own noise seed; or on
the task's own dwell, as a job's ``task_settling_ms``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hal.messages import ExperimentRequest, ExperimentResult, SafetyLimits, TrajectoryMsg
from optimizer import metrics
from optimizer.experiment_client import AxisClient, ExperimentClient, to_controller_msg
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.identification import estimate_mass, identification_request
from optimizer.settling_tuner import TunerCallbacks, TunerConfig
from optimizer.task import VALIDATION_SEED_OFFSET, forward_back_moves
from optimizer.tuning.method import Design, Lab, TuningContext, TuningSetup
from optimizer.tuning.pid import PidSpec, PidTuning

__all__ = [
    "JobDefaults", "TuningProblem", "build_problem", "sim_client", "task_experiment", "validate",
]  # fmt: skip


@dataclass(frozen=True)
class JobDefaults:
    """A job spec's defaults (``services.jobs.spec``; ``tests/test_tuner_comparison.py`` keeps
    them equal): task (m, s), identification (Hz, N, kg), trip limits (m, N, s), seed."""

    distance_m: float = 2e-3
    move_time_s: float = 0.010
    dwell_s: float = 0.1
    validation_dwell_s: float = 0.2
    repetitions: int = 1
    e_b_m: float = 1e-6
    f_min_hz: float = 10.0
    f_max_hz: float = 4000.0
    lines: int = 300
    rms_n: float = 40.0
    id_crossover_hz: float = 100.0
    id_mass_guess_kg: float = 1.5
    mass_band_hz: tuple[float, float] = (40.0, 200.0)
    second_amplitude_ratio: float = 0.5
    modulus_margin_db: float = 6.02
    max_abs_e_m: float = 1e-3
    max_abs_u_n: float = 300.0
    max_duration_s: float = 60.0


@dataclass
class TuningProblem:
    """One machine's tuning problem: the axis ``client``, the job's context (FRFs, mass,
    feedforward, certificate) and setup (family, certificate, ESC), the tuning ``trajectory``,
    the tuner ``config`` a job would use and the validation settings ``defaults``."""

    machine: str
    seed: int
    client: ExperimentClient
    ctx: TuningContext
    setup: TuningSetup
    trajectory: TrajectoryMsg
    config: TunerConfig
    defaults: JobDefaults
    _designs: tuple[Design, ...] | None = dataclasses.field(default=None, init=False, repr=False)

    def baseline_designs(self) -> tuple[Design, ...]:
        """The designs of the FRF-only baselines a job runs before its tuner (a job spec's
        default baselines, in the setup's order), computed once."""
        if self._designs is None:
            self._designs = tuple(
                m.design(self.ctx, None)
                for ms in self.setup.baselines.values()
                for m in ms
                if not m.asks_experiments
            )
        return self._designs

    def lab(
        self, config: TunerConfig, callbacks: TunerCallbacks | None = None, priors: bool = True
    ) -> Lab:
        """The axis for an experiment-driven method, with ``config`` (budgets, ids) and, as a
        job hands them over, the baselines' designs (``priors=False``: none)."""
        designs = self.baseline_designs() if priors else ()
        return Lab(self.client, self.trajectory, config, callbacks or TunerCallbacks(),
                   priors=designs)  # fmt: skip


def sim_client(machine: str) -> AxisClient:
    """An active in-process simulated axis ``machine`` (``wb-ref``, ``wb-001``...)."""
    from hal.backends.sim import SimAxis

    axis = SimAxis(machine, "x")
    axis.configure()
    axis.activate()
    return AxisClient(axis)


def _frf(client: ExperimentClient, d: JobDefaults, eid: str, rms_n: float, seed: int) -> Frd:
    req = identification_request(
        eid, client.info().fs_hz, d.f_min_hz, d.f_max_hz, d.lines, rms_n, seed,
        d.id_mass_guess_kg, d.id_crossover_hz,
    )  # fmt: skip
    res = client.measure_frf(req)
    if res.status != "ok":
        raise RuntimeError(f"frf {eid}: {res.status}: {res.field} {res.reason}")
    return Frd(res.frequencies_hz, res.response, res.variance if res.variance.size else None)


def build_problem(
    machine: str,
    seed: int = 0,
    client: ExperimentClient | None = None,
    defaults: JobDefaults | None = None,
    max_experiments: int = 800,
    max_experiments_per_tau: int = 200,
) -> TuningProblem:
    """The ``pid`` job on ``machine`` with ``seed`` (FRF noise, box sampling, experiment
    noise), set up as a job does; ``client`` defaults to :func:`sim_client`."""
    d = defaults or JobDefaults()
    client = client or sim_client(machine)
    fs = float(client.info().fs_hz)
    job = f"study-{machine}-s{seed}"
    plant = _frf(client, d, f"{job}-frf", d.rms_n, seed)
    second = _frf(client, d, f"{job}-frf2", d.rms_n * d.second_amplitude_ratio, seed + 1)
    mass = estimate_mass(plant, d.mass_band_hz)
    spec = FeasibilitySpec(modulus_margin_db=d.modulus_margin_db)
    ctx = TuningContext(fs, plant, mass, np.array([0.0, 0.0, mass, 0.0, 0.0]), spec, seed, second)
    setup = PidTuning(PidSpec()).setup(ctx)
    limits = SafetyLimits(
        max_abs_e_m=d.max_abs_e_m, max_abs_u_n=d.max_abs_u_n, max_duration_s=d.max_duration_s
    )
    config = TunerConfig(
        e_b_m=d.e_b_m, max_experiments=max_experiments,
        max_experiments_per_tau=max_experiments_per_tau, ff_gains=tuple(float(x) for x in ctx.ff),
        repetitions=d.repetitions, seed=seed, job_id=f"{job}-esc", limits=limits,
    )  # fmt: skip
    traj = forward_back_moves(d.distance_m, d.move_time_s, d.dwell_s)
    return TuningProblem(machine, seed, client, ctx, setup, traj, config, d)


def with_budget(config: TunerConfig, max_experiments: int, job_id: str) -> TunerConfig:
    """``config`` with another total budget and experiment-id prefix."""
    return dataclasses.replace(config, max_experiments=max_experiments, job_id=job_id)


def task_experiment(
    problem: TuningProblem, theta: np.ndarray, eid: str, dwell_s: float, seed: int,
    family: Any = None,
) -> ExperimentResult:  # fmt: skip
    """One forward-and-back experiment of ``theta`` (in ``family``'s coordinates, default the
    searched family) on the job's task with ``dwell_s`` (s) of rest after each move and the
    noise seed ``seed``."""
    d = problem.defaults
    fam = problem.setup.search if family is None else family
    req = ExperimentRequest(
        experiment_id=eid,
        controller=to_controller_msg(fam.to_description(np.asarray(theta, float)), problem.ctx.ff),
        trajectory=forward_back_moves(d.distance_m, d.move_time_s, dwell_s),
        repetitions=d.repetitions, channels=["r", "e", "u"], seed=seed,
        limits=problem.config.limits,
    )  # fmt: skip
    return problem.client.run_experiment(req)


def validate(
    problem: TuningProblem, theta: np.ndarray | None, eid: str, family: Any = None,
    dwell_s: float | None = None,
) -> float:  # fmt: skip
    """The job's validation experiment of ``theta`` (in ``family``'s coordinates, default the
    searched family): worst-case settling time (s) in the ``validation_dwell_s`` window, or
    with ``dwell_s`` (s) of rest after each move (the task's ``dwell_s``: a job's
    ``task_settling_ms``); the validation's noise seed either way. ``inf`` when none, when the
    axis refuses or trips, or when a move has not settled by the end of its dwell."""
    if theta is None:
        return math.inf
    d = problem.defaults
    dwell = d.validation_dwell_s if dwell_s is None else dwell_s
    res = task_experiment(problem, theta, eid, dwell, problem.seed + VALIDATION_SEED_OFFSET, family)
    if res.status != "ok":
        return math.inf
    ts, censored = metrics.censored_worst_settling_time(res.e, res.fs_hz, res.segments, d.e_b_m)
    return math.inf if censored else ts


def job_headline_row(machine: str, seed: int = 0, budget: int = 300, per_tau: int = 200) -> dict:
    """The headline comparison as a job runs it (two identifications, the robust certificate,
    the ``pid`` plan's ESC with ``budget`` experiments, FBA and LS): one table row, settling
    times (ms) validated in the 200 ms window (``<name>_ms``) and on the task's own dwell
    (``<name>_task_ms``, as a job's ``task_settling_ms``)."""
    import time

    t0 = time.perf_counter()
    problem = build_problem(machine, seed, max_experiments=budget, max_experiments_per_tau=per_tau)
    ctx, setup, job = problem.ctx, problem.setup, problem.config.job_id
    row: dict[str, Any] = {"machine": machine, "seed": seed, "budget": budget}

    def validated(key: str, theta: np.ndarray | None, family: Any = None) -> None:
        for suffix, kind, dwell in (("", "val", None), ("_task", "task", problem.defaults.dwell_s)):
            v = validate(problem, theta, f"{job}-{kind}-{key}", family, dwell)
            row[f"{key}{suffix}_ms"] = round(1e3 * v, 3) if math.isfinite(v) else None

    designs = {d.name.lower(): d for d in problem.baseline_designs()}
    for key in ("fba", "ls"):
        validated(key, designs[key].theta, designs[key].family)
    t1 = time.perf_counter()
    esc = setup.tuner.design(ctx, problem.lab(problem.config))
    validated("esc", esc.theta)
    s = esc.summary or {}
    for key in ("fba", "ls"):
        for suffix in ("", "_task"):
            b, e = row[f"{key}{suffix}_ms"], row[f"esc{suffix}_ms"]
            row[f"esc_vs_{key}{suffix}_pct"] = round(100 * (1 - e / b), 1) if b and e else None
    row.update(
        experiments=esc.experiments, experiments_to_within_2pct=s.get("experiments_to_within_2pct"),
        stop=s.get("stop_reason"), feasibility_checks=s.get("feasibility_checks"),
        feasibility_rejections=s.get("infeasible"), trips=s.get("trips"),
        tune_wall_s=round(time.perf_counter() - t1, 1), wall_s=round(time.perf_counter() - t0, 1),
    )  # fmt: skip
    return row
