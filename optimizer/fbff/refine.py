"""Machine-in-the-loop refinement of the feedforward (issue 12, step 6).

The FRF design leaves the feedforward where the FRF says; the axis has friction, the cable,
ripple and a position-dependent stack mode the FRF does not show. With the feedback fixed, the
feedforward's parameters (rigid body ``a2, a3, tau`` and the filter's ``fz, zeta_z, fp,
zeta_p``) are refined by modified DIRECT (:class:`optimizer.direct.ModifiedDirect`) on the mean
RMS error of the 12 moves, one experiment per candidate.

Safety: the feedforward acts outside the loop, so a change of it cannot destabilise the
certified feedback; what it can do is ask for more force, which the axis's trip limits catch
(such a candidate counts as infeasible and DIRECT gives it a surrogate value).

The box is centred on the FRF design in DIRECT's unit cube (DIRECT samples the centre first,
so the first experiment is the FRF design itself): ``a2 +- a2_span``, ``tau +- max(tau_rel x
tau, 1 sample)``, ``a3`` and the filter frequencies within ``/ x (1 + rel_span)``, the dampings
within ``/ x zeta_factor``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.messages import ExperimentResult
from optimizer.direct import ModifiedDirect
from optimizer.fbff.design import FbffProblem
from optimizer.fbff.moves import rms_per_move

__all__ = ["RefineBox", "RefineResult", "refine_feedforward"]


@dataclass(frozen=True)
class RefineBox:
    """Spans of the refinement box around the FRF design (see the module docstring)."""

    a2_span: float = 10.0
    tau_rel: float = 0.8
    rel_span: float = 0.05
    zeta_factor: float = 2.0

    def around(self, x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(lower, upper, log_scale)`` with ``x`` at the centre of the unit cube."""
        x = np.asarray(x, float)
        dt = max(self.tau_rel * abs(x[2]), 1.0 / fs)
        lo = [x[0] - self.a2_span, x[1] / (1 + self.rel_span), x[2] - dt]
        hi = [x[0] + self.a2_span, x[1] * (1 + self.rel_span), x[2] + dt]
        log = [False, True, False]
        if x.size == 7:
            for k, factor in ((3, 1 + self.rel_span), (4, self.zeta_factor),
                              (5, 1 + self.rel_span), (6, self.zeta_factor)):  # fmt: skip
                lo.append(x[k] / factor)
                hi.append(x[k] * factor)
                log.append(True)
        return np.array(lo), np.array(hi), np.array(log)


@dataclass(frozen=True)
class RefineResult:
    """``x_ff`` the best feedforward parameters (the problem's space), ``rms_m`` its RMS per
    move, ``start_rms_m`` the FRF design's (the first experiment), the experiments run and
    the best mean RMS after each."""

    x_ff: np.ndarray
    rms_m: np.ndarray
    start_rms_m: np.ndarray
    experiments: int
    best_history_m: list[float]


def refine_feedforward(
    problem: FbffProblem,
    theta: np.ndarray,
    x_ff: np.ndarray,
    run: Callable[[np.ndarray, int], ExperimentResult],
    budget: int,
    box: RefineBox | None = None,
) -> RefineResult:
    """Refine ``x_ff`` of the design ``(theta, x_ff)`` with at most ``budget`` experiments;
    ``run(x_ff_candidate, k)`` runs the 12 moves with the ``k``-th candidate's feedforward."""
    if budget < 1:
        raise ValueError(f"refine_experiments: must be >= 1, got {budget}")
    lo, hi, log = (box or RefineBox()).around(x_ff, problem.family.fs)
    opt = ModifiedDirect(lo, hi, max_evals=budget, log_scale=log)
    k = 0
    rms: dict[int, np.ndarray] = {}
    points: list[np.ndarray] = []
    history: list[float] = []
    best = np.inf
    while not opt.done and k < budget:
        asked = opt.ask()
        pts = asked[: budget - k]  # the last batch may be cut by the budget
        vals, feas = np.zeros(len(asked)), np.zeros(len(asked), bool)
        for i, p in enumerate(pts):
            res = run(p, k)
            if res.status == "ok":
                r = rms_per_move(res.e, res.segments)
                rms[k], feas[i], vals[i] = r, True, float(np.mean(r))
                best = min(best, vals[i])
            points.append(np.asarray(p, float))
            history.append(best)
            k += 1
        if len(pts) < len(asked):
            break
        opt.tell(vals, feas)
    ok = list(rms)
    if not ok:
        raise RuntimeError("refine: no refinement experiment ended ok")
    i_best = min(ok, key=lambda i: float(np.mean(rms[i])))
    return RefineResult(points[i_best], rms[i_best], rms.get(0, rms[i_best]), k, history)
