"""General-purpose tuners as a job's tuner (``[controller] tuner = "cmaes"`` or ``"direct"``;
issue 18): CMA-ES, whose validated figures led the cascade's at 400–800 experiments on two
machines of the tuner comparison study in the 200 ms window (in the tuning window and on the
task's dwell it did not), and the project's modified DIRECT without the cascade, ahead of the
cascade by 0.7–1.3 % at 400–800 experiments on wb-003 and wb-002 on the task's dwell (README).

Either minimises the tuning-window worst-case settling time of one experiment over the family's
box (:class:`~optimizer.settling_objective.SettlingObjective`), every candidate through the
family's certificate first (a rejected one costs no experiment), after the job's baseline
designs as the cascade does (those in its box that pass the certificate are measured first; the
best is CMA-ES's first mean; DIRECT starts from the box's centre), with the experiments the
cascade would send (:meth:`SettlingTuner.measure`: logged before they are counted, replayed on
resume). It searches until ``max_experiments`` less the confirmation's reserve (the whole
budget while no controller has settled: there is nothing to confirm; ``max_wall_s`` still
ends it; DIRECT also ends when its rectangles cannot be divided further), then confirms its
three best controllers as the cascade does (:data:`~optimizer.tuning.esc.CONFIRM`: two more
experiments each while one could still win) and returns the one whose worst measurement is the
smallest; the job then validates it like any other.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from optimizer.cmaes_search import run_cmaes
from optimizer.direct_search import run_direct
from optimizer.families.base import ControllerFamily
from optimizer.feasibility.checkers import Checker
from optimizer.settling_objective import ObjectiveSpent, SettlingObjective
from optimizer.settling_tuner import TunerResult
from optimizer.tuning.esc import CONFIRM, AxisSearch, tuner_summary
from optimizer.tuning.method import Design, Lab, TuningContext

__all__ = ["BlackBoxMethod", "CmaesMethod", "DirectMethod"]

#: a search on the objective: ``(objective, seed, on_iteration, x0) -> stop reason``
Search = Callable[..., str]


class BlackBoxMethod(AxisSearch):
    """The subclass's ``search`` on ``family`` with ``certificate``; result ``name`` (default
    ``NAME``: the job's tuned controller), its summary's ``method`` ``KEY``; ``confirm`` the
    tuner settings of the confirmation (default :data:`CONFIRM`; ``{"confirm_top": 0}``: none,
    the best search experiment is the result)."""

    NAME = ""
    KEY = ""
    search: Search

    def __init__(
        self,
        family: ControllerFamily,
        certificate: Checker,
        bound_ratio: float = 1.0,
        name: str = "",
        key: str = "",
        free_per_experiment: int = 50,
        confirm: dict[str, int] | None = None,
    ) -> None:
        super().__init__(family, certificate, bound_ratio, name or self.NAME, key or self.KEY)
        self.free_per_experiment = int(free_per_experiment)
        self.confirm = dict(CONFIRM if confirm is None else confirm)

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        priors = None if lab is None else self.prior_thetas(lab.priors)
        tuner = self.tuner(ctx, lab, priors, **self.confirm)
        assert lab is not None  # self.tuner raised otherwise
        cfg = tuner.config
        obj = SettlingObjective(tuner, self.free_per_experiment)
        t0 = time.perf_counter()

        def settled_tau(theta: np.ndarray) -> int | None:
            # the smallest tau (samples) at which the experiment of theta is inside the bound
            inside = np.flatnonzero(tuner.measured[tuner.key(theta)].j_profile <= cfg.e_b_m)
            return int(inside[0]) if inside.size else None

        reported = [0, -1]  # the last progress record's (iteration, experiments)

        def progress(generation: int, o: SettlingObjective) -> None:
            # the cascade's progress record, at the tau the best experiment so far settled at
            reported[:] = [generation, tuner.experiments]
            best = o.best()
            tau = None if best is None else settled_tau(best[1])
            lab.callbacks.on_iteration({
                "iteration": generation, "tau": tuner.tau_hi if tau is None else tau,
                "j_best": None if tau is None else tuner.measured[tuner.key(best[1])].j(tau),
                "evals": tuner.feasibility_checks, "experiments": tuner.experiments,
                "feasible_in_batch": 0, "batch": 0,
            })  # fmt: skip

        try:
            stop = self.search(obj, cfg.seed, progress, obj.start())
        except ObjectiveSpent as spent:  # the priors spent a budget
            stop = spent.reason
        tuner.confirm()
        if reported[1] != tuner.experiments:  # the budget ran out inside a generation / batch
            progress(reported[0] + 1, obj)
        best = obj.best()
        if tuner.confirmations:
            theta, worst = tuner.best_measured()
            best = (worst, theta)
        tau = None if best is None else settled_tau(best[1])
        res = TunerResult(
            theta=None if best is None else np.array(best[1], float),
            settling_time_s=math.inf if tau is None else best[0],
            tau_samples=tau, tau_interval=(int(cfg.tau_lo), int(tuner.tau_hi)),
            experiments=tuner.experiments, feasibility_checks=tuner.feasibility_checks,
            infeasible=tuner.infeasible, rejections=tuner.rejections, trips=tuner.trips,
            cache_hits=tuner.cache_hits, wall_s=time.perf_counter() - t0, stop_reason=stop,
            history=[], status_counts=dict(tuner.status_counts),
            priors_measured=tuner.priors_measured, settling_times_s=[t for t, _ in obj.trace],
            confirmations=tuner.confirmed(),
        )  # fmt: skip
        summary = {"method": self.KEY, **tuner_summary(res, cfg.e_b_m)}
        return Design(self.name, self.family, res.theta, experiments=res.experiments,
                      summary=summary)  # fmt: skip


class CmaesMethod(BlackBoxMethod):
    """CMA-ES (Hansen's ``cma``), from the best prior design or the box's centre."""

    NAME, KEY = "CMA-ES", "cmaes"
    search = staticmethod(run_cmaes)


class DirectMethod(BlackBoxMethod):
    """The modified DIRECT on the settling time, without the cascade."""

    NAME, KEY = "DIRECT", "direct"
    search = staticmethod(run_direct)
