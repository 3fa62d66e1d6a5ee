"""CMA-ES on a :class:`~optimizer.settling_objective.SettlingObjective`: the loop a job's
``cmaes`` tuner and the tuner comparison study's ``cmaes`` peer both run.

Hansen's CMA-ES (the ``cma`` package) in the unit cube, started at its centre with step 0.25
(a quarter of every side); a point the certificate rejects is resampled by ``cma`` (it returns
NaN to it), at no experiment. When the strategy stops on its own (converged), it restarts from
its best point with the initial step, so the run spends its budget: CMA-ES has no notion of
"good enough", unlike the cascade, which ends once its tau interval is closed. Deterministic for
a given seed and the same measured values, so a resumed job (its log replayed) asks the same
experiments again.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from optimizer.settling_objective import ObjectiveSpent, SettlingObjective

__all__ = ["run_cmaes", "SIGMA0"]

#: initial step, as a fraction of the unit cube's side
SIGMA0 = 0.25


def run_cmaes(
    obj: SettlingObjective,
    seed: int,
    on_generation: Callable[[int, SettlingObjective], None] = lambda g, o: None,
    x0: np.ndarray | None = None,
) -> str:
    """Minimise ``obj`` until one of its budgets is spent; returns the reason
    (:class:`ObjectiveSpent`'s). ``on_generation(g, obj)`` after each told generation. ``x0``:
    the first mean (unit cube; None: the box's centre)."""
    import cma

    def options(k: int) -> dict:
        return {"bounds": [0.0, 1.0], "seed": seed + k, "verbose": -9}

    mean = np.full(obj.dim, 0.5) if x0 is None else np.clip(np.asarray(x0, float), 0.0, 1.0)
    es = cma.CMAEvolutionStrategy(mean, SIGMA0, options(1))

    def f(x: np.ndarray) -> float:
        v = obj.value(np.asarray(x, float))
        return math.nan if v is None else v  # NaN: cma resamples the point (free)

    generation = 0
    try:
        while True:
            xs, fs = es.ask_and_eval(f)
            es.tell(xs, fs)
            generation += 1
            on_generation(generation, obj)
            if es.stop():
                es = cma.CMAEvolutionStrategy(es.result.xbest, SIGMA0, options(2))
    except ObjectiveSpent as spent:
        return spent.reason
