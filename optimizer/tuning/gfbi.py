"""The ``gfbi`` family's tuning plan (seed 002): GFA designs from the FRF, then ESC on the axis.

* Baselines (``"gfa"``, FRF only): the GFA (:mod:`optimizer.gfa`) on the parallel and the serial
  GFBI (``GFBI-parallel``, ``GFBI-serial``, gated by the reset certificate) and, with the same
  cost, optimiser and budget, on the linear reference controller (``linear``).
* Tuner: ESC (the cascaded settling-time tuner) in a box around the GFA design of the spec's
  ``sequence`` (``ESC-GFBI``): ``kp, fi, fd, ft, fc`` within ``/ esc_box_factor .. x
  esc_box_factor`` of the design, ``gamma`` within ``+-0.2``, notches fixed; every candidate
  passes the reset certificate (:func:`~optimizer.feasibility.reset_angle.reset_checker`).

The reference linear controller that weights the GFA target is the rule-of-thumb design on the
measured mass (:func:`optimizer.gfa.reference_linear`, ``reference_bandwidth_hz``).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from hal.messages import ControllerMsg
from optimizer.families.base import ControllerError, ControllerFamily
from optimizer.families.gfbi import GfbiFamily
from optimizer.families.industrial import IndustrialFamily
from optimizer.feasibility.reset_angle import reset_checker
from optimizer.gfa import GfaProblem, GfaResult, GfaSpec, reference_linear, run_gfa
from optimizer.tuning.esc import EscMethod
from optimizer.tuning.method import (
    ControllerSpecBase,
    Design,
    FamilyTuning,
    Lab,
    TuningContext,
    TuningMethod,
    TuningSetup,
)

__all__ = ["GfbiSpec", "GfbiTuning", "GfbiBoxFamily", "GfaMethod"]

BandHz = tuple[float, float]


class GfbiSpec(ControllerSpecBase):
    """``family = "gfbi"``; every field carries its unit. ``target_bands_hz`` where the GFA
    minimises the pseudo-sensitivity relative to the reference; ``open_loop_limits_hz_db``
    ``[f_from, f_to, max_dB]`` on the SIDF loop; ``pseudo_sensitivity_max_db``; ``s_skip_db``
    (seed eq. 4-6); ``tracking_band_hz``; ``reference_bandwidth_hz`` of the reference linear
    controller; GFA budget ``gfa_maxiter`` x ``gfa_popsize`` (+ ``gfa_local_evals``
    Nelder–Mead evaluations); ``esc_box_factor``. The ESC box
    is set around the GFA design, so ``lower``/``upper`` are refused."""

    family: Literal["gfbi"] = "gfbi"
    sequence: Literal["serial", "parallel"] = "parallel"
    target_bands_hz: list[BandHz] = Field(default_factory=lambda: [(15.0, 40.0)], min_length=1)
    open_loop_limits_hz_db: list[tuple[float, float, float]] = Field(
        default_factory=lambda: [(800.0, 3000.0, -12.0), (3000.0, 4900.0, -25.0)]
    )
    pseudo_sensitivity_max_db: float = 6.0
    s_skip_db: float = -26.0
    tracking_band_hz: BandHz = (2.0, 10.0)
    reference_bandwidth_hz: float = Field(default=150.0, gt=0.0)
    gfa_maxiter: int = Field(default=10, ge=1, le=200)
    gfa_popsize: int = Field(default=8, ge=4, le=50)
    gfa_local_evals: int = Field(default=60, ge=0, le=2000)
    esc_box_factor: float = Field(default=1.5, gt=1.0, le=10.0)

    @property
    def n_parameters(self) -> int:
        return 6

    @model_validator(mode="after")
    def _bands(self) -> GfbiSpec:
        if self.lower is not None:
            raise ValueError("lower/upper: the gfbi ESC box is set around the GFA design")
        for name, bands in (("target_bands_hz", self.target_bands_hz),
                            ("tracking_band_hz", [self.tracking_band_hz])):  # fmt: skip
            for lo, hi in bands:
                if not (0 < lo < hi):
                    raise ValueError(f"{name}: every band needs 0 < f_from < f_to Hz")
        return self

    def gfa_spec(self) -> GfaSpec:
        return GfaSpec(
            target_bands_hz=tuple(tuple(b) for b in self.target_bands_hz),
            pseudo_sensitivity_max_db=self.pseudo_sensitivity_max_db,
            open_loop_limits_db=tuple(tuple(b) for b in self.open_loop_limits_hz_db),
            s_skip_db=self.s_skip_db,
            tracking_band_hz=tuple(self.tracking_band_hz),
        )


class GfbiBoxFamily(ControllerFamily):
    """ESC's coordinates ``[kp (N/m), fi, fd, ft (Hz), gamma, fc (Hz)]`` of a GFBI whose
    notches are those of ``design`` (full :class:`GfbiFamily` parameters)."""

    integrators = 1
    names = ("kp", "fi", "fd", "ft", "gamma", "fc")

    def __init__(self, base: GfbiFamily, design: np.ndarray, factor: float) -> None:
        super().__init__(base.fs)
        self.base = base
        self.design = base.validate_theta(design)[0]
        d = self.design
        x = np.r_[d[:4], d[base.i_gamma], d[base.i_fc]]
        lo = np.r_[x[:4] / factor, x[4] - 0.2, x[5] / factor]
        hi = np.r_[x[:4] * factor, x[4] + 0.2, x[5] * factor]
        idx = [0, 1, 2, 3, base.i_gamma, base.i_fc]
        self.lower = np.maximum(lo, base.lower[idx])
        self.upper = np.minimum(hi, base.upper[idx])
        self.log_scale = np.array([True, True, True, True, False, True])
        self._idx = idx

    def raw(self, theta: np.ndarray) -> np.ndarray:
        t = self.validate_theta(theta)
        out = np.repeat(self.design[None, :], t.shape[0], axis=0)
        out[:, self._idx] = t
        return out

    def sections(self, theta: np.ndarray) -> np.ndarray:
        raise ControllerError("sections", "a GFBI controller is not one LTI cascade")

    def frequency_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        return self.base.frequency_response(self.raw(theta), f_hz)

    def parts_response(self, theta: np.ndarray, f_hz: np.ndarray) -> dict[str, np.ndarray]:
        return self.base.parts_response(self.raw(theta), f_hz)

    def describing_response(self, theta: np.ndarray, f_hz: np.ndarray) -> np.ndarray:
        return self.base.describing_response(self.raw(theta), f_hz)

    def to_description(self, theta: np.ndarray, fs: float | None = None) -> ControllerMsg:
        return self.base.to_description(self.raw(np.asarray(theta, float))[0], fs)


class GfaMethod(TuningMethod):
    """The GFA on one family, FRF only (budget 0); the run is kept (``result``), so a plan can
    build the ESC box on it and report it without running it twice."""

    def __init__(self, family: GfbiFamily | IndustrialFamily, spec: GfbiSpec, name: str, key: str,
                 gate: Any = None) -> None:  # fmt: skip
        self.family = family
        self.spec = spec
        self.name = name
        self.key = key
        self.gate = gate
        self.result: GfaResult | None = None

    def run(self, ctx: TuningContext) -> GfaResult:
        if self.result is None:
            ref = reference_linear(ctx.mass_kg, self.spec.reference_bandwidth_hz, 0.1)
            problem = GfaProblem(self.family, ctx.plant, ref, self.spec.gfa_spec())
            s = self.spec
            self.result = run_gfa(problem, s.gfa_maxiter, s.gfa_popsize, s.gfa_local_evals,
                                  seed=ctx.seed)  # fmt: skip
        return self.result

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        res = self.run(ctx)
        report = {
            "gfa_cost": res.cost,
            "gfa_feasible": res.feasible,
            "gfa_wall_s": sum(res.wall_s.values()),
            "gfa_evaluations": res.evaluations,
            "theta": [float(x) for x in res.theta],
        }
        return Design(self.name, self.family, res.theta if res.feasible else None,
                      gate=self.gate, report=report)  # fmt: skip


class GfbiTuning(FamilyTuning):
    """GFA-linear, GFA-GFBI serial and parallel (baseline ``gfa``) and ESC-GFBI around the
    spec's sequence's GFA design."""

    family = "gfbi"
    spec_model = GfbiSpec
    baseline_names = ("gfa",)
    default_baselines = ("gfa",)

    def setup(self, ctx: TuningContext) -> TuningSetup:
        spec = self.spec
        assert isinstance(spec, GfbiSpec)
        cert = reset_checker()
        methods = {
            seq: GfaMethod(GfbiFamily(ctx.fs, seq), spec, f"GFBI-{seq}", f"gfa_{seq}", cert)
            for seq in ("parallel", "serial")
        }
        linear = GfaMethod(IndustrialFamily(ctx.fs, 2), spec, "linear", "gfa_linear")
        chosen = methods[spec.sequence]
        res = chosen.run(ctx)
        if not res.feasible:
            raise ValueError(f"sequence: the GFA found no certified {spec.sequence} GFBI design")
        box = GfbiBoxFamily(chosen.family, res.theta, spec.esc_box_factor)
        esc = EscMethod(box, cert, spec.tuner_bound_ratio, "ESC-GFBI", "esc_gfbi")
        return TuningSetup(
            search=box,
            certificate=cert,
            tuner=esc,
            baselines={"gfa": (linear, methods["serial"], methods["parallel"])},
        )
