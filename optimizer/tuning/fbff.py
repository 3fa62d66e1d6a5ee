"""The ``fbff`` family's tuning plan (seed 004): feedback and feedforward designed together.

Both controllers are designed on the measured FRF by the f1 method
(:mod:`optimizer.fbff.design`) and run the 12-move task on the axis
(:class:`~optimizer.fbff.pipeline.FbffPipeline`; each experiment goes through the job's
logged axis link):

* baseline ``"linear"`` — ``linear+rigid``: linear feedback + rigid-body feedforward;
* tuner — ``reset+filtered``: CgLp reset feedback with a shaping filter in each of the two
  strongest bands of the linear design's measured error spectrum, and rigid-body + 2nd-order
  filter feedforward.

Each design carries its own feedforward (``Design.ff``), is certified on the measured FRF
(reset certificate / Nyquist, :func:`~optimizer.feasibility.cglp_certificate.certify_cglp`)
inside the design and gated again by the runner before its validation. The result's
``controllers.linear+rigid`` and ``tuner`` hold ``f1_hz`` (and the sequential design's
``f1_sequential_hz``), ``rms_nm`` per move and ``worst_settling_ms`` over the 12 moves.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from hal.messages import ControllerMsg, ExperimentResult
from optimizer.families.base import ControllerError, ControllerFamily
from optimizer.families.cglp import CglpFamily
from optimizer.fbff.bound import DEFAULT_BOUND_POINTS, Bound
from optimizer.fbff.design import FbffProblem, FfSpace
from optimizer.fbff.moves import DEFAULT_DISTANCES_M
from optimizer.fbff.pipeline import LINEAR, RESET, FbffConfig, FbffPipeline, fit_both
from optimizer.feasibility.cglp_certificate import cglp_checker
from optimizer.feasibility.checkers import Checker, Verdicts
from optimizer.frf_data import Frd
from optimizer.tuning.method import (
    ControllerSpecBase,
    Design,
    FamilyTuning,
    Lab,
    TuningContext,
    TuningMethod,
    TuningSetup,
)

__all__ = ["FbffSpec", "FbffTuning", "FbffDesignFamily"]


class FbffSpec(ControllerSpecBase):
    """``family = "fbff"``. ``bound_points``: the shape of ``W_fb&ff`` as ``[f/f1, dB]``
    pairs (shifted with ``f1``); ``f1_fixed_hz``: the engineer's ``f1`` (None: maximised);
    ``sensitivity``: ``|S_fb|`` of the reset loop from the pseudo-sensitivity with HOSIDFs
    (``"hosidf"``) or the SIDF (``"sidf"``, the seed), bounded by ``s_fb_max_db``; the move set
    ``distances_m`` (each forward and back), ``max_accel_m_s2``, ``dwell_s``; the design
    budget ``maxiter`` x ``popsize`` (differential evolution, per design);
    ``refine_experiments`` > 0: the reset design's feedforward is then refined on the axis
    with that many 12-move experiments (:mod:`optimizer.fbff.refine`) and the refined one is
    the tuned controller. The box is the method's, so ``lower``/``upper`` are refused."""

    family: Literal["fbff"] = "fbff"
    bound_points: list[tuple[float, float]] = Field(
        default_factory=lambda: [tuple(p) for p in DEFAULT_BOUND_POINTS], min_length=2
    )
    f1_fixed_hz: float | None = Field(default=None, gt=0.0, le=5000.0, allow_inf_nan=False)
    sensitivity: Literal["hosidf", "sidf"] = "hosidf"
    s_fb_max_db: float = Field(default=6.0, gt=0.0, le=20.0, allow_inf_nan=False)
    distances_m: list[float] = Field(
        default_factory=lambda: list(DEFAULT_DISTANCES_M), min_length=1, max_length=20
    )
    max_accel_m_s2: float = Field(default=120.0, gt=0.0, le=1000.0, allow_inf_nan=False)
    dwell_s: float = Field(default=0.06, gt=0.0, le=2.0, allow_inf_nan=False)
    maxiter: int = Field(default=30, ge=1, le=500)
    popsize: int = Field(default=6, ge=4, le=50)
    refine_experiments: int = Field(default=0, ge=0, le=2000)

    @property
    def n_parameters(self) -> int:
        return 0

    @field_validator("bound_points")
    @classmethod
    def _bound(cls, v: list[tuple[float, float]]) -> list[tuple[float, float]]:
        Bound(tuple(tuple(p) for p in v))  # raises "bound_points: ..." on a bad shape
        return v

    @field_validator("distances_m")
    @classmethod
    def _distances(cls, v: list[float]) -> list[float]:
        for d in v:
            if not (np.isfinite(d) and 0.0 < d <= 0.04):
                raise ValueError(f"every distance must be in (0, 0.04] m, got {d!r}")
        return v

    @model_validator(mode="before")
    @classmethod
    def _no_box(cls, data: Any) -> Any:
        if isinstance(data, dict) and (data.get("lower") is not None
                                       or data.get("upper") is not None):  # fmt: skip
            raise ValueError("lower/upper: the fbff design sets its own box around the FRF fits")
        return data

    def config(self, seed: int, e_b_m: float, limits: Any) -> FbffConfig:
        return FbffConfig(
            bound_points=tuple(tuple(p) for p in self.bound_points),
            f1_fixed_hz=self.f1_fixed_hz, sensitivity=self.sensitivity,
            s_max_db=self.s_fb_max_db, maxiter=self.maxiter, popsize=self.popsize, seed=seed,
            distances_m=tuple(self.distances_m), max_accel_m_s2=self.max_accel_m_s2,
            dwell_s=self.dwell_s, e_b_m=e_b_m, limits=limits,
            refine_experiments=self.refine_experiments,
        )  # fmt: skip


class FbffDesignFamily(ControllerFamily):
    """A design's parameters ``[feedback theta..., feedforward x...]`` as a family: the
    description carries the feedforward gains and filter (as
    :func:`optimizer.fbff.pipeline.controller_msg`)."""

    def __init__(self, problem: FbffProblem) -> None:
        super().__init__(problem.family.fs)
        self.problem = problem
        self.feedback: CglpFamily = problem.family
        self.names = tuple(problem.names)
        self.lower, self.upper, self.log_scale = problem.lower, problem.upper, problem.log_scale
        self.integrators = problem.family.integrators

    def sections(self, theta: np.ndarray) -> np.ndarray:
        raise ControllerError("sections", "an fbff design is not one LTI cascade")

    def frequency_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        fb, _ = self.problem.split(theta)
        return self.feedback.frequency_response(fb, f_hz)

    def describing_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        fb, _ = self.problem.split(theta)
        return self.feedback.describing_response(fb, f_hz)

    def to_description(self, theta: np.ndarray, fs: float | None = None) -> ControllerMsg:
        t = self.one_theta(theta, fs)
        fb, ffx = self.problem.split(t)
        gains = self.problem.ff.gains(ffx)[0]
        msg = self.feedback.to_description(fb[0])
        sos = self.problem.ff.sos(ffx)
        update: dict[str, Any] = {"ff_gains": gains}
        if sos is not None:
            update["c_ff"] = sos[0]
        return msg.model_copy(update=update)


def fbff_gate(second: Frd | None = None) -> Checker:
    """The reset certificate on a design's feedback part, on the plant and (when given) on
    the axis's second identification."""
    inner = cglp_checker()

    def check(plant: Frd, family: FbffDesignFamily, thetas: np.ndarray) -> Verdicts:
        fb, _ = family.problem.split(thetas)
        v = inner(plant, family.feedback, fb)
        if second is None:
            return v
        w = inner(second, family.feedback, fb)
        reasons = [a + [f"second FRF: {r}" for r in b]
                   for a, b in zip(v.reasons, w.reasons, strict=True)]  # fmt: skip
        status = None if v.status is None else np.where(w.feasible, v.status, w.status)
        return Verdicts(v.feasible & w.feasible, reasons, status)

    return check


class _Stage(TuningMethod):
    """One of the two designs of a shared :class:`FbffPipeline` (built on the first call)."""

    asks_experiments = True

    def __init__(self, plan: FbffTuning, which: str) -> None:
        self.plan = plan
        self.which = which
        # result / experiment-id names: ids allow no "+" (the demo line uses the seed's names)
        self.name = which.replace("+", "-")
        self.key = "linear" if which == LINEAR else "reset"

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        if lab is None:
            raise ValueError(f"lab: {self.name} runs the 12 moves on the axis")
        pipe = self.plan.pipeline(ctx, lab)
        if self.which == LINEAR:
            stage, problem, report = pipe.linear(), pipe.pa, pipe.linear_report()
            summary = None
        else:
            stage, report = pipe.reset(), pipe.reset_report()
            problem = pipe.pb
            summary = {
                **report, "rms_reduction_per_move": pipe.reduction(),
                LINEAR: pipe.linear_report(), "fits": pipe.report()["fits"],
            }  # fmt: skip
        assert problem is not None
        d = stage["sim"]
        experiments = 1
        refined = pipe.refine() if self.which == RESET else None
        if refined is not None and summary is not None and pipe.r is not None:
            d = pipe.r["design"]
            experiments += int(refined["experiments"])
            summary["refined"] = refined
        theta = np.r_[d.theta, d.x_ff]
        return Design(self.name, FbffDesignFamily(problem), theta, experiments=experiments,
                      gate=fbff_gate(ctx.second), report={"moves12": report}, summary=summary,
                      ff=np.asarray(d.gains, float))  # fmt: skip


class FbffTuning(FamilyTuning):
    """``linear+rigid`` (baseline ``linear``) and ``reset+filtered`` (the tuned one)."""

    family = "fbff"
    spec_model = FbffSpec
    baseline_names = ("linear",)
    default_baselines = ("linear",)
    demo_controllers: ClassVar[tuple[str, str]] = (LINEAR, RESET)

    def __init__(self, spec: ControllerSpecBase) -> None:
        super().__init__(spec)
        self._pipe: FbffPipeline | None = None

    def pipeline(self, ctx: TuningContext, lab: Lab) -> FbffPipeline:
        if self._pipe is None:
            spec = self.spec
            assert isinstance(spec, FbffSpec)
            cfg = spec.config(ctx.seed, lab.config.e_b_m, lab.config.limits)
            job = lab.config.job_id.removesuffix("-esc")
            self._pipe = FbffPipeline(lab.client, ctx.plant, ctx.fs, ctx.mass_kg, cfg, job,
                                      second=ctx.second)  # fmt: skip
        return self._pipe

    def setup(self, ctx: TuningContext) -> TuningSetup:
        spec = self.spec
        assert isinstance(spec, FbffSpec)
        # the search family reported with the result is the linear design's (the reset one
        # depends on the bands of the linear design's measured error)
        fits = fit_both(ctx.plant, ctx.fs, ctx.mass_kg)
        search = FbffDesignFamily(
            FbffProblem(CglpFamily(ctx.fs, fits.rigid.a3, reset=False),
                        FfSpace(fits.rigid, False, ctx.fs), ctx.plant,
                        Bound(tuple(tuple(p) for p in spec.bound_points)), spec.sensitivity,
                        spec.s_fb_max_db, spec.f1_fixed_hz)
        )  # fmt: skip
        return TuningSetup(
            search=search,
            certificate=fbff_gate(ctx.second),
            tuner=_Stage(self, RESET),
            baselines={"linear": (_Stage(self, LINEAR),)},
        )

    @classmethod
    def write_plots(
        cls, result: dict[str, Any], plant: Frd, experiments: Mapping[str, ExperimentResult],
        out_dir: Path,
    ) -> list[Path]:  # fmt: skip
        """Seed Figs. 3-7 of a finished fbff job, rebuilt from the logged FRF and 12-move
        traces and the designs' parameters in the result."""
        from optimizer.fbff.design import design_at
        from optimizer.fbff.figures import write_figures

        tuner = result.get("tuner") or {}
        lin = tuner.get(LINEAR)
        job = result.get("job_id", "")
        res_a = experiments.get(f"{job}-moves12-linear")
        res_b = experiments.get(f"{job}-moves12-reset")
        if not lin or res_a is None or res_b is None:
            return []
        fs, mass = float(result["fs_hz"]), float(result["mass_kg"])
        fits = fit_both(plant, fs, mass)
        bound = Bound(tuple(tuple(p) for p in tuner["bound_points"]))
        model = tuner.get("sensitivity", "hosidf")
        pa = FbffProblem(CglpFamily(fs, fits.rigid.a3, reset=False),
                         FfSpace(fits.rigid, False, fs), plant, bound, model)  # fmt: skip
        bands = tuple(tuple(b) for b in tuner.get("bands_hz", []))
        pb = FbffProblem(CglpFamily(fs, fits.rigid.a3, reset=True, shape_boxes_hz=bands),
                         FfSpace(fits.filtered, True, fs), plant, bound, model)  # fmt: skip

        def at(problem: FbffProblem, rep: dict[str, Any], name: str) -> Any:
            x = [*rep["theta"].values(), *rep["feedforward"].values()]
            return design_at(problem, name, np.array(x, float))

        da, db = at(pa, lin, LINEAR), at(pb, tuner, RESET)
        objects = {"fits": fits, "problems": (pa, pb), "designs": (da, da, db, db),
                   "results": (res_a, res_b)}  # fmt: skip
        return write_figures(out_dir, plant, fs, objects)

    @classmethod
    def demo_line(cls, result: dict[str, Any]) -> dict[str, Any] | None:
        """``{"controllers": {"linear+rigid": {f1_hz, rms_nm, worst_settling_ms},
        "reset+filtered": {...}}, "rms_reduction_per_move": [...]}`` from a job's result."""
        tuner = result.get("tuner") or {}
        lin = tuner.get(LINEAR) or {}

        def entry(c: dict[str, Any]) -> dict[str, Any]:
            return {k: c.get(k) for k in ("f1_hz", "rms_nm", "worst_settling_ms")}

        return {
            "controllers": {LINEAR: entry(lin), RESET: entry(tuner)},
            "rms_reduction_per_move": tuner.get("rms_reduction_per_move"),
        }
