"""The FRF-only baselines as tuning methods (an experiment budget of 0): FBA and textbook loop
shaping, the comparisons of seeds 000 and 001."""

from __future__ import annotations

from optimizer.baselines.fba import fba_tune
from optimizer.baselines.loop_shaping import loop_shaping_tune
from optimizer.families.base import ControllerFamily
from optimizer.families.pid import PidFamily
from optimizer.feasibility.checkers import Checker
from optimizer.tuning.method import Design, Lab, TuningContext, TuningMethod

__all__ = ["FbaMethod", "LoopShapingMethod"]


class FbaMethod(TuningMethod):
    """The frequency-based auto-tuner (:func:`~optimizer.baselines.fba.fba_tune`) on
    ``family``: the widest bandwidth meeting the job's robustness spec on the FRF. ``gate``:
    the certificate the design must pass before it reaches the axis when ``family``'s
    frequency response is an approximation (a describing function), else None."""

    def __init__(
        self, family: ControllerFamily, name: str, key: str, gate: Checker | None = None
    ) -> None:
        self.family, self.name, self.key, self.gate = family, name, key, gate

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        theta = fba_tune(self.family, ctx.plant, ctx.spec, seed=ctx.seed, plants=ctx.plants).theta
        return Design(self.name, self.family, theta, gate=self.gate)


class LoopShapingMethod(TuningMethod):
    """Textbook manual loop shaping (:func:`~optimizer.baselines.loop_shaping.loop_shaping_tune`)
    of a PID + low-pass: it places a crossover on the wide PID box, not on a searched one."""

    name = "LS"
    key = "ls"

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        wide = PidFamily.wide(ctx.fs)
        ls = loop_shaping_tune(wide, ctx.plant, ctx.spec, plants=ctx.plants)
        return Design(self.name, wide, ls.theta, report={"crossover_hz": ls.crossover_hz})
