"""The project's modified DIRECT (:mod:`optimizer.direct`) on the settling time itself, without
the cascade: a job's ``tuner = "direct"`` and the ``direct`` peer of the tuner comparison.

Each DIRECT batch is certified at once (rejected points are free: DIRECT replaces their value by
Gablonsky's surrogate), then the certified points are measured in order through the objective
(:class:`~optimizer.settling_objective.SettlingObjective`) until a budget is spent.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from optimizer.direct import ModifiedDirect
from optimizer.settling_objective import ObjectiveSpent, SettlingObjective

__all__ = ["run_direct", "STOP_DIRECT"]

#: DIRECT itself ended (every rectangle at float64's trisection limit) with budget left
STOP_DIRECT = "direct_done"


def run_direct(
    obj: SettlingObjective,
    seed: int = 0,
    on_iteration: Callable[[int, SettlingObjective], None] = lambda i, o: None,
    x0: np.ndarray | None = None,
) -> str:
    """Minimise ``obj`` over its unit cube until one of its budgets is spent (the reason, as
    :class:`ObjectiveSpent` gives it) or DIRECT ends (:data:`STOP_DIRECT`).
    ``on_iteration(i, obj)`` after each told batch. DIRECT is deterministic and divides the
    whole box from its centre, so ``seed`` and ``x0`` (the signature of
    :func:`~optimizer.cmaes_search.run_cmaes`) do not steer it: prior designs measured before
    it are in the objective's trace and so compete for the best."""
    del seed, x0
    opt = ModifiedDirect(np.zeros(obj.dim), np.ones(obj.dim), max_evals=10**7, max_iters=10**6)
    iteration = 0
    try:
        while not opt.done:
            pts = opt.ask()
            if pts.shape[0] == 0:
                break
            feas = obj.feasible(pts)
            vals = np.full(pts.shape[0], np.nan)
            for i in np.flatnonzero(feas):
                v = obj.value(pts[i])
                vals[i] = np.nan if v is None else v
            opt.tell(vals, feas & np.isfinite(vals))
            iteration += 1
            on_iteration(iteration, obj)
    except ObjectiveSpent as spent:
        return spent.reason
    return STOP_DIRECT
