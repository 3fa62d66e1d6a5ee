"""The ``pid`` family's tuning plan: seed 000's PID + low-pass, ESC against FBA and LS.

Searched in loop-shape coordinates (``search = "shape"``, :class:`LoopShapePidFamily`: crossover
on the mass line, integrator-, derivative- and low-pass ratios) or in ``[kp, ki, kd, f]``
(``search = "pid"``, :class:`PidFamily`); the drive gets the same PID + low-pass sections either
way. Certificate: Nyquist plus the job's robustness spec on ``L = P C``
(:func:`~optimizer.feasibility.checkers.lti_checker`).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import model_validator

from optimizer.baselines.loop_shaping import SHAPE_LOWER, SHAPE_UPPER, LoopShapePidFamily
from optimizer.families.base import ControllerFamily
from optimizer.families.pid import WIDE_LOWER, WIDE_UPPER, PidFamily
from optimizer.feasibility.checkers import Checker
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.settling_tuner import estimate_search_box
from optimizer.tuning.baselines import FbaMethod, LoopShapingMethod
from optimizer.tuning.black_box import CmaesMethod, DirectMethod
from optimizer.tuning.esc import MODEL_SEARCH, EscMethod
from optimizer.tuning.method import (
    ControllerSpecBase,
    FamilyTuning,
    TuningContext,
    TuningMethod,
    TuningSetup,
)

__all__ = ["PidSpec", "PidTuning", "pid_search_family"]

#: keys that job files of the first release carried in every ``[controller]`` section; a pid
#: section still accepts them at these (inert) values, so old logs replay and resume
_LEGACY_HIGS_KEYS = {"parallel_lag": True, "plant_uncertainty": 1.0 / 3.0, "df_robustness": False}


class PidSpec(ControllerSpecBase):
    """``family = "pid"``: PID + low-pass. ``search = "shape"`` (default) searches ``[crossover
    Hz, integrator-zero ratio, derivative-zero ratio, low-pass ratio]`` anchored on the mass
    line, ``"pid"`` searches ``[kp, ki, kd, f]`` in N/m, N/(m s), N s/m, Hz. ``lower``/``upper``
    in the searched coordinates; the tuner aims for ``e_b`` itself by default (for 0.9 e_b it
    must wait out the base-frame mode: 12.6 ms instead of 8.2 on wb-ref, README). ``tuner``:
    ``"esc"`` (default) the cascaded settling-time tuner, which ends on its own; ``"cmaes"``
    CMA-ES or ``"direct"`` the modified DIRECT on the settling time, which spend the whole
    experiment budget (README, issue 18: where each is ahead)."""

    family: Literal["pid"] = "pid"
    search: Literal["shape", "pid"] = "shape"
    tuner: Literal["esc", "cmaes", "direct"] = "esc"

    @model_validator(mode="before")
    @classmethod
    def _legacy_keys(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        out = dict(data)
        for key, inert in _LEGACY_HIGS_KEYS.items():
            if key in out and out[key] == inert:
                del out[key]
        return out

    @property
    def n_parameters(self) -> int:
        return 4

    def box_label(self) -> str:
        return f"{self.search} coordinates"


def pid_search_family(
    plant: Frd, fs: float, mass_kg: float, kind: str, spec: FeasibilitySpec, seed: int = 0,
    checker: Checker | None = None,
) -> LoopShapePidFamily | PidFamily:  # fmt: skip
    """The family and box the ESC tuner (and FBA) search: ``kind`` = ``"shape"``
    (:class:`LoopShapePidFamily`, mass-line anchored) or ``"pid"`` (:class:`PidFamily` in
    ``[kp, ki, kd, f]``), with the box from random feasibility checks
    (:func:`estimate_search_box`, with ``checker``, default the LTI check of ``spec``); fs in
    Hz, mass in kg."""
    if kind == "shape":

        def factory(a: Any, b: Any) -> Any:
            return LoopShapePidFamily(fs, mass_kg, lower=a, upper=b)

        wide = (SHAPE_LOWER, SHAPE_UPPER)
    elif kind == "pid":

        def factory(a: Any, b: Any) -> Any:
            return PidFamily(fs, lower=a, upper=b)

        wide = (WIDE_LOWER, WIDE_UPPER)
    else:
        raise ValueError(f"family: expected 'shape' or 'pid', got {kind!r}")
    lo, hi = estimate_search_box(factory, wide[0], wide[1], plant, spec, seed=seed, checker=checker)
    return factory(lo, hi)


class PidTuning(FamilyTuning):
    """ESC on the PID + low-pass family; baselines ``fba`` (FBA on the searched box) and ``ls``
    (textbook loop shaping)."""

    family = "pid"
    spec_model = PidSpec
    baseline_names = ("fba", "ls")
    default_baselines = ("fba", "ls")
    # the smallest study budget at which the model-based cascade (started from the FBA design,
    # region candidates on the box faces, its best controllers confirmed) is within 2 % of the
    # best known on wb-ref and on the median of the four other machines (12.19 vs 12.16 ms and
    # +1.2 % at 200, on the task's dwell; README, issue 18); without a budget it ends on its
    # own after 153-423 experiments
    demo_budget = 200

    def setup(self, ctx: TuningContext) -> TuningSetup:
        spec = self.spec
        assert isinstance(spec, PidSpec)
        cert = ctx.lti_certificate()
        box = spec.box()
        family: ControllerFamily
        if box is None:
            family = pid_search_family(ctx.plant, ctx.fs, ctx.mass_kg, spec.search, ctx.spec,
                                       seed=ctx.seed, checker=cert)  # fmt: skip
        elif spec.search == "shape":
            family = LoopShapePidFamily(ctx.fs, ctx.mass_kg, lower=box[0], upper=box[1])
        else:
            family = PidFamily(ctx.fs, lower=box[0], upper=box[1])
        tuner: TuningMethod
        if spec.tuner == "cmaes":
            tuner = CmaesMethod(family, cert, spec.tuner_bound_ratio)
        elif spec.tuner == "direct":
            tuner = DirectMethod(family, cert, spec.tuner_bound_ratio)
        else:
            tuner = EscMethod(family, cert, spec.tuner_bound_ratio, search=MODEL_SEARCH)
        return TuningSetup(
            search=family,
            certificate=cert,
            tuner=tuner,
            baselines={"fba": (FbaMethod(family, "FBA", "fba"),), "ls": (LoopShapingMethod(),)},
        )
