"""ESC as a tuning method: the cascaded settling-time tuner on the axis (seed 000 / 001).

:class:`EscMethod` runs :class:`~optimizer.settling_tuner.SettlingTuner` through the lab's
experiments on a family's search box, every candidate gated by the family's certificate, aiming
for ``bound_ratio x e_b`` (the validation is at ``e_b``). ``search`` overrides the job's
tuner settings for the family (e.g. :data:`MODEL_SEARCH`: the model-based levels, issue 18).
The lab's ``priors`` (the job's baseline designs) that are in the search coordinates are the
tuner's first experiments (:meth:`AxisSearch.prior_thetas`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from optimizer.families.base import ControllerFamily
from optimizer.feasibility.checkers import Checker
from optimizer.settling_tuner import SettlingTuner, TunerResult
from optimizer.tuning.method import Design, Lab, TuningContext, TuningMethod

__all__ = [
    "AxisSearch", "EscMethod", "tuner_summary", "CONFIRM", "MODEL_SEARCH", "experiments_to_within",
]  # fmt: skip

#: confirmation experiments (issue 18): once the search ends its three best controllers are
#: measured twice more each and the result is the one whose worst measurement is the smallest
CONFIRM: dict[str, Any] = {"confirm_top": 3, "confirm_repeats": 2}

#: the cascade of issue 18: model-based tau levels (a Gaussian process of ``log J`` fitted to
#: every trace, in a trust region) whose collapsed regions restart elsewhere up to 3 times a
#: job (once a level), the probe moved to where a trace came within 10 % of the bound or else
#: 5 % below ``tau_hi``, the region's candidates include copies on the box faces within 0.4 of
#: its centre, the job ends once the tau interval is within 1 %, and its three best controllers
#: are measured twice more each, keeping the one whose worst measurement is the smallest
#: (README, issue-18 section)
MODEL_SEARCH: dict[str, Any] = {
    "inner": "model", "tau_probe_ratio": 1.1, "tau_probe_step": 0.05, "tau_rel_tol": 0.01,
    "model_restarts": 3, "model_restarts_per_level": 1, "model_face_reach": 0.4, **CONFIRM,
}  # fmt: skip


class AxisSearch(TuningMethod):
    """A method that searches ``family``'s box on the axis, every candidate through
    ``certificate`` and every experiment a :class:`SettlingTuner` request (logged before it is
    counted, replayed on resume), aiming for ``bound_ratio x e_b``; result ``name``."""

    asks_experiments = True

    def __init__(
        self, family: ControllerFamily, certificate: Checker, bound_ratio: float, name: str,
        key: str,
    ) -> None:  # fmt: skip
        self.family = family
        self.certificate = certificate
        self.bound_ratio = float(bound_ratio)
        self.name = name
        self.key = key

    def tuner(
        self, ctx: TuningContext, lab: Lab | None, priors: np.ndarray | None = None,
        **overrides: Any,
    ) -> SettlingTuner:  # fmt: skip
        """The tuner on ``lab``'s axis with the lab's config, the bound scaled and
        ``overrides`` applied; ``ValueError`` without a lab."""
        if lab is None:
            raise ValueError(f"lab: {self.name} tunes on the axis and needs experiments")
        cfg = dataclasses.replace(
            lab.config, e_b_m=lab.config.e_b_m * self.bound_ratio, **overrides
        )
        return SettlingTuner(
            lab.client, lab.observe(self.family), ctx.plant, lab.trajectory, ctx.spec, cfg,
            lab.callbacks, self.certificate, priors,
        )  # fmt: skip

    def prior_thetas(self, designs: tuple[Design, ...]) -> np.ndarray:
        """The parameter vectors of ``designs`` made in this method's search coordinates (the
        same family class and box, e.g. FBA on the searched box; LS places its crossover on the
        wide PID box and is left out), ``(k, d)``, in order; the method measures those in the
        box that pass the certificate before it searches."""
        fam = self.family
        rows = [
            np.asarray(d.theta, float)
            for d in designs
            if d.theta is not None
            and type(d.family) is type(fam)
            and np.array_equal(d.family.lower, fam.lower)
            and np.array_equal(d.family.upper, fam.upper)
        ]
        return np.array(rows) if rows else np.empty((0, len(fam.lower)))


class EscMethod(AxisSearch):
    """The cascaded settling-time tuner on ``family`` with ``certificate``, result ``name``."""

    def __init__(
        self,
        family: ControllerFamily,
        certificate: Checker,
        bound_ratio: float = 1.0,
        name: str = "ESC",
        key: str = "esc",
        search: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(family, certificate, bound_ratio, name, key)
        self.search = dict(search or {})

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        priors = None if lab is None else self.prior_thetas(lab.priors)
        tuner = self.tuner(ctx, lab, priors, **self.search)
        res = tuner.run()
        return Design(
            self.name, self.family, res.theta, experiments=res.experiments,
            summary=tuner_summary(res, tuner.config.e_b_m),
        )  # fmt: skip


def tuner_summary(res: TunerResult, e_b_m: float) -> dict[str, Any]:
    """The result's account of one tuner run; ``e_b_m`` what it aimed for (m). Certificate
    labels (certified / uncertified / rejected) when the family's check has them.
    ``experiments_to_within_2pct``: experiments until the best tuning-window settling time was
    within 2 % of the run's final best (the search's experiments). ``settling_time_s``: the
    result's tuning-window settling time (s; confirmed: its worst measurement; None: none
    settled); ``confirmations``: per confirmed controller ``theta`` and ``settling_ms``, its
    search experiment's and its repeats' (None: not settled in the window)."""
    out: dict[str, Any] = {
        "e_b_m": e_b_m, "settling_time_s": _finite(res.settling_time_s),
        "confirmations": [
            {"theta": c["theta"], "settling_ms": [_finite(1e3 * t) for t in c["settling_times_s"]]}
            for c in res.confirmations
        ],
        "experiments": res.experiments, "stop_reason": res.stop_reason,
        "priors_measured": res.priors_measured,
        "experiments_to_within_2pct": experiments_to_within(res.settling_times_s, 0.02),
        "tau_samples": res.tau_samples, "tau_interval": list(res.tau_interval),
        "feasibility_checks": res.feasibility_checks, "infeasible": res.infeasible,
        "rejections": res.rejections, "trips": res.trips,
        "cache_hits": res.cache_hits, "history": res.history,
    }  # fmt: skip
    if res.status_counts:
        out["certificate"] = res.status_counts
    return out


def _finite(x: float) -> float | None:
    """``x``, or None where it is not finite (JSON has no infinity)."""
    return float(x) if math.isfinite(x) else None


def experiments_to_within(settling_s: list[float], rel: float) -> int | None:
    """The number of experiments after which the best settling time so far (s, one per
    experiment in order, ``inf`` when not ok) is within ``rel`` of the final best (None: no
    experiment settled)."""
    t = np.asarray(settling_s, float)
    if t.size == 0 or not np.isfinite(t).any():
        return None
    best = np.minimum.accumulate(t)
    return int(np.flatnonzero(best <= best[-1] * (1.0 + rel))[0]) + 1
