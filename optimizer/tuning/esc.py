"""ESC as a tuning method: the cascaded settling-time tuner on the axis (seed 000 / 001).

:class:`EscMethod` runs :class:`~optimizer.settling_tuner.SettlingTuner` through the lab's
experiments on a family's search box, every candidate gated by the family's certificate, aiming
for ``bound_ratio x e_b`` (the validation is at ``e_b``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from optimizer.families.base import ControllerFamily
from optimizer.feasibility.checkers import Checker
from optimizer.settling_tuner import SettlingTuner, TunerResult
from optimizer.tuning.method import Design, Lab, TuningContext, TuningMethod

__all__ = ["EscMethod", "tuner_summary"]


class EscMethod(TuningMethod):
    """The cascaded settling-time tuner on ``family`` with ``certificate``, result ``name``."""

    asks_experiments = True

    def __init__(
        self,
        family: ControllerFamily,
        certificate: Checker,
        bound_ratio: float = 1.0,
        name: str = "ESC",
        key: str = "esc",
    ) -> None:
        self.family = family
        self.certificate = certificate
        self.bound_ratio = float(bound_ratio)
        self.name = name
        self.key = key

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        if lab is None:
            raise ValueError(f"lab: {self.name} tunes on the axis and needs experiments")
        cfg = dataclasses.replace(lab.config, e_b_m=lab.config.e_b_m * self.bound_ratio)
        family = lab.observe(self.family)
        tuner = SettlingTuner(
            lab.client, family, ctx.plant, lab.trajectory, ctx.spec, cfg, lab.callbacks,
            self.certificate,
        )  # fmt: skip
        res = tuner.run()
        return Design(
            self.name, self.family, res.theta, experiments=res.experiments,
            summary=tuner_summary(res, cfg.e_b_m),
        )  # fmt: skip


def tuner_summary(res: TunerResult, e_b_m: float) -> dict[str, Any]:
    """The result's account of one tuner run; ``e_b_m`` what it aimed for (m). Certificate
    labels (certified / uncertified / rejected) when the family's check has them."""
    out: dict[str, Any] = {
        "e_b_m": e_b_m,
        "experiments": res.experiments, "stop_reason": res.stop_reason,
        "tau_samples": res.tau_samples, "tau_interval": list(res.tau_interval),
        "feasibility_checks": res.feasibility_checks, "infeasible": res.infeasible,
        "rejections": res.rejections, "trips": res.trips,
        "cache_hits": res.cache_hits, "history": res.history,
    }  # fmt: skip
    if res.status_counts:
        out["certificate"] = res.status_counts
    return out
