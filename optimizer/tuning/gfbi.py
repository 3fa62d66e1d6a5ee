"""The ``gfbi`` family's tuning plan (seed 002): GFA designs from the FRF, then ESC on the axis.

* Baselines (``"gfa"``, FRF only): the GFA (:mod:`optimizer.gfa`) on the parallel and the serial
  GFBI (``GFBI-parallel``, ``GFBI-serial``, gated by the reset certificate) and, with the same
  cost, optimiser and budget, on the linear reference controller (``linear``).
* Baseline ``"esc_linear"`` (asks experiments): the same ESC in the same box around the
  GFA-linear design (``ESC-linear``: ``kp, fi, fd, ft``), every candidate stable for every plant
  of the set (stability only, as the reset certificate: no margin), so ESC-GFBI is compared with
  an equally well machine-tuned linear controller.
* Tuner: ESC (the cascaded settling-time tuner) in a box around the GFA design of the spec's
  ``sequence`` (``ESC-GFBI``): ``kp, fi, fd, ft, fc`` within ``/ esc_box_factor .. x
  esc_box_factor`` of the design, ``gamma`` within ``+-0.2``, notches fixed; every candidate
  passes the reset certificate for every plant the FRF could come from
  (:func:`~optimizer.feasibility.reset_plant_set.reset_set_checker` on ``ctx.plants``); the
  GFA searches under the same certificate, so its designs pass the gate. Both ESC runs confirm
  their three best controllers (:data:`~optimizer.tuning.esc.CONFIRM`) as the ``pid`` cascade.

``use_case`` picks the default target bands of the GFA (seed 002 §5): ``"vibration"`` (use case
1: the 25 Hz base-frame mode, 15-40 Hz; judged by ``rmse_nm``, the RMS error in the settling and
bonding stages) or ``"settling"`` (use case 2: the mid-frequency band of the error's decay,
judged by the worst settling time); ``target_bands_hz`` overrides them.

The reference linear controller that weights the GFA target is the rule-of-thumb design on the
measured mass (:func:`optimizer.gfa.reference_linear`, ``reference_bandwidth_hz``).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from hal.messages import ControllerMsg
from optimizer.families.base import ControllerError, ControllerFamily
from optimizer.families.gfbi import GfbiFamily
from optimizer.families.industrial import IndustrialFamily
from optimizer.feasibility.checkers import Checker, lti_checker
from optimizer.feasibility.nyquist import COARSE_GRID, grid_spacing
from optimizer.feasibility.reset_plant_set import reset_set_checker
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.gfa import GfaProblem, GfaResult, GfaSpec, reference_linear, run_gfa
from optimizer.tuning.esc import CONFIRM, EscMethod
from optimizer.tuning.method import (
    ControllerSpecBase,
    Design,
    FamilyTuning,
    Lab,
    TuningContext,
    TuningMethod,
    TuningSetup,
)

__all__ = ["GfbiSpec", "GfbiTuning", "GfbiBoxFamily", "LinearBoxFamily", "GfaMethod",
           "USE_CASE_BANDS_HZ"]  # fmt: skip

BandHz = tuple[float, float]

#: the GFA's default target bands (Hz) per use case (see the module docstring)
USE_CASE_BANDS_HZ: dict[str, tuple[BandHz, ...]] = {
    "vibration": ((15.0, 40.0),),
    "settling": ((18.0, 32.0),),
}


class GfbiSpec(ControllerSpecBase):
    """``family = "gfbi"``; every field carries its unit. ``use_case`` ``"vibration"`` (seed
    use case 1) or ``"settling"`` (use case 2) sets the default ``target_bands_hz``
    (:data:`USE_CASE_BANDS_HZ`), where the GFA minimises the pseudo-sensitivity relative to the
    reference; ``open_loop_limits_hz_db``
    ``[f_from, f_to, max_dB]`` on the SIDF loop; ``pseudo_sensitivity_max_db``; ``s_skip_db``
    (seed eq. 4-6); ``tracking_band_hz`` (``None``: seed eq. 4-21, ``f_skip`` to the reference's
    first 0 dB crossing of ``|S_lin|``); ``reference_bandwidth_hz`` of the reference linear
    controller; GFA budget ``gfa_maxiter`` x ``gfa_popsize`` (+ ``gfa_local_evals``
    Nelder–Mead evaluations); ``esc_box_factor``. The ESC box
    is set around the GFA design, so ``lower``/``upper`` are refused."""

    family: Literal["gfbi"] = "gfbi"
    sequence: Literal["serial", "parallel"] = "parallel"
    use_case: Literal["vibration", "settling"] = "vibration"
    target_bands_hz: list[BandHz] | None = Field(default=None, min_length=1)
    open_loop_limits_hz_db: list[tuple[float, float, float]] = Field(
        default_factory=lambda: [(800.0, 3000.0, -12.0), (3000.0, 4900.0, -25.0)]
    )
    pseudo_sensitivity_max_db: float = 6.0
    s_skip_db: float = -26.0
    tracking_band_hz: BandHz | None = None
    reference_bandwidth_hz: float = Field(default=150.0, gt=0.0)
    # 20 x 12 (was 10 x 8, where the DE had not converged: the job's seed, which seeds it,
    # picked the design); the use-case-1 target is nearly flat along the integrator/reset
    # trade, so near-equal designs are still picked by the seed at this budget (README,
    # issue 11). Every family's generation has popsize * 5 members (optimizer.gfa.population)
    gfa_maxiter: int = Field(default=20, ge=1, le=200)
    gfa_popsize: int = Field(default=12, ge=4, le=50)
    gfa_local_evals: int = Field(default=60, ge=0, le=2000)
    esc_box_factor: float = Field(default=1.5, gt=1.0, le=10.0)

    @property
    def n_parameters(self) -> int:
        return 6

    @model_validator(mode="after")
    def _bands(self) -> GfbiSpec:
        if self.lower is not None:
            raise ValueError("lower/upper: the gfbi ESC box is set around the GFA design")
        track = [] if self.tracking_band_hz is None else [self.tracking_band_hz]
        for name, bands in (("target_bands_hz", self.bands_hz()), ("tracking_band_hz", track)):
            for lo, hi in bands:
                if not (0 < lo < hi):
                    raise ValueError(f"{name}: every band needs 0 < f_from < f_to Hz")
        return self

    def bands_hz(self) -> tuple[BandHz, ...]:
        """The GFA's target bands (Hz): the spec's, else the use case's default."""
        if self.target_bands_hz is not None:
            return tuple((float(lo), float(hi)) for lo, hi in self.target_bands_hz)
        return USE_CASE_BANDS_HZ[self.use_case]

    def gfa_spec(self) -> GfaSpec:
        track = self.tracking_band_hz
        return GfaSpec(
            target_bands_hz=self.bands_hz(),
            pseudo_sensitivity_max_db=self.pseudo_sensitivity_max_db,
            open_loop_limits_db=tuple(tuple(b) for b in self.open_loop_limits_hz_db),
            s_skip_db=self.s_skip_db,
            tracking_band_hz=None if track is None else (float(track[0]), float(track[1])),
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


class LinearBoxFamily(ControllerFamily):
    """ESC's coordinates ``[kp (N/m), fi, fd, ft (Hz)]`` of the reference linear controller
    whose notches are those of ``design`` (full :class:`IndustrialFamily` parameters); the box
    is ``/ factor .. x factor`` of the design, as :class:`GfbiBoxFamily`'s."""

    integrators = 1
    names = ("kp", "fi", "fd", "ft")

    def __init__(self, base: IndustrialFamily, design: np.ndarray, factor: float) -> None:
        super().__init__(base.fs)
        self.base = base
        self.design = base.validate_theta(design)[0]
        x = self.design[:4]
        self.lower = np.maximum(x / factor, base.lower[:4])
        self.upper = np.minimum(x * factor, base.upper[:4])
        self.log_scale = np.ones(4, bool)

    def raw(self, theta: np.ndarray) -> np.ndarray:
        t = self.validate_theta(theta)
        out = np.repeat(self.design[None, :], t.shape[0], axis=0)
        out[:, :4] = t
        return out

    def sections(self, theta: np.ndarray) -> np.ndarray:
        return self.base.sections(self.raw(theta))


def stability_checker(ctx: TuningContext) -> Checker:
    """Nyquist stability for every plant of the set, no margin: what the reset certificate
    asks of a GFBI's base loop, asked of the linear designs (GFA-linear, ESC-linear)."""
    return lti_checker(FeasibilitySpec(modulus_margin_db=None), second=ctx.second)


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
        self.problem: GfaProblem | None = None
        self._passes: bool | None = None  # the gate's verdict on the result, once

    def run(self, ctx: TuningContext) -> GfaResult:
        if self.result is None:
            ref = reference_linear(ctx.mass_kg, self.spec.reference_bandwidth_hz, 0.1)
            self.problem = GfaProblem(self.family, ctx.plant, ref, self.spec.gfa_spec(),
                                      plants=ctx.plants)  # fmt: skip
            s = self.spec
            self.result = run_gfa(self.problem, s.gfa_maxiter, s.gfa_popsize, s.gfa_local_evals,
                                  seed=ctx.seed)  # fmt: skip
        return self.result

    def passes_gate(self, ctx: TuningContext) -> bool:
        """Whether the GFA's best design passes :attr:`gate` (the certificate for the plant
        set): what an ESC box may be centred on, whether or not it met every GFA constraint."""
        if self._passes is None:
            res = self.run(ctx)
            self._passes = bool(self.gate(ctx.plant, self.family, res.theta[None, :]).feasible[0])
        return self._passes

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        res = self.run(ctx)
        report = {
            "gfa_cost": res.cost,
            "gfa_feasible": res.feasible,
            "gfa_wall_s": round(sum(res.wall_s.values()), 2),
            "gfa_prediction": _prediction(res),
            "gfa_evaluations": res.evaluations,
            "theta": [float(x) for x in res.theta],
        }
        if self.problem is not None:  # the seed's figures of the design (plots, dB)
            report["describing"] = self.problem.curves(res.theta)
        # the best design even where it misses a performance constraint (``gfa_feasible``
        # false; under the seed's tracking constraint the linear twin cannot meet them all on
        # some machines): the gate, not the GFA cost, decides whether it reaches the axis
        return Design(self.name, self.family, res.theta, gate=self.gate, report=report)


class GfbiTuning(FamilyTuning):
    """GFA-linear, GFA-GFBI serial and parallel (baseline ``gfa``), ESC-linear around the
    GFA-linear design (baseline ``esc_linear``) and ESC-GFBI around the spec's sequence's GFA
    design. Both by default, so a job (and the demo) reports linear-FRF, GFA, ESC-linear and
    ESC-GFBI on the same task (issue 11)."""

    family = "gfbi"
    spec_model = GfbiSpec
    baseline_names = ("gfa", "esc_linear")
    default_baselines = ("gfa", "esc_linear")

    def setup(self, ctx: TuningContext) -> TuningSetup:
        spec = self.spec
        assert isinstance(spec, GfbiSpec)
        cert = reset_set_checker(ctx.plants)
        stable = stability_checker(ctx)
        methods = {
            seq: GfaMethod(GfbiFamily(ctx.fs, seq), spec, f"GFBI-{seq}", f"gfa_{seq}", cert)
            for seq in ("parallel", "serial")
        }
        linear = GfaMethod(IndustrialFamily(ctx.fs, 2), spec, "linear", "linear", stable)
        chosen = methods[spec.sequence]
        res = chosen.run(ctx)
        if not chosen.passes_gate(ctx):
            raise no_design_error(chosen, ctx)
        box = GfbiBoxFamily(chosen.family, res.theta, spec.esc_box_factor)
        esc = _GatedEsc(box, cert, spec.tuner_bound_ratio, "ESC-GFBI", "esc_gfbi", search=CONFIRM)
        return TuningSetup(
            search=box,
            certificate=cert,
            tuner=esc,
            baselines={
                "gfa": (linear, methods["serial"], methods["parallel"]),
                "esc_linear": (_EscAround(linear, spec, stable),),
            },
        )


def no_design_error(method: GfaMethod, ctx: TuningContext) -> ValueError:
    """The error when the GFA of ``method`` found no certified design: named ``frf.lines`` when
    the certificate could not decide for the FRF's grid (every candidate is then undecidable,
    whatever the search), else ``sequence`` with the best design's first failed check."""
    res = method.run(ctx)
    verdict = method.gate(ctx.plant, method.family, res.theta[None, :])
    reasons = verdict.reasons[0] or ["no failed check recorded"]
    if any(COARSE_GRID in r for r in reasons):
        return ValueError(f"frf.lines: {grid_spacing(ctx.plant)}")
    return ValueError(
        f"sequence: the GFA found no certified {method.family.sequence} GFBI design (its best: "
        f"{reasons[0]})"
    )


class _GatedEsc(EscMethod):
    """ESC whose tuned design passes the certificate once more at the runner's gate: every
    candidate passed it already, so this only logs the verdict with the result."""

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        return dataclasses.replace(super().design(ctx, lab), gate=self.certificate)


class _EscAround(_GatedEsc):
    """ESC in a box around a GFA method's design (the GFA runs when the box is needed, and
    only once: the method keeps its result)."""

    def __init__(self, gfa: GfaMethod, spec: GfbiSpec, certificate: Checker) -> None:
        super().__init__(gfa.family, certificate, spec.tuner_bound_ratio, "ESC-linear",
                         "esc_linear", search=CONFIRM)  # fmt: skip
        self.gfa = gfa
        self.factor = spec.esc_box_factor

    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        res = self.gfa.run(ctx)
        if not self.gfa.passes_gate(ctx):
            return Design(self.name, self.gfa.family, None)
        fam = self.gfa.family
        assert isinstance(fam, IndustrialFamily)
        self.family = LinearBoxFamily(fam, res.theta, self.factor)
        if lab is not None:
            # its own experiment ids: the tuner's are <job>-esc-<n>
            cfg = dataclasses.replace(lab.config, job_id=f"{lab.config.job_id}lin")
            lab = dataclasses.replace(lab, config=cfg)
        d = super().design(ctx, lab)
        # a baseline's run summary is not the result's "tuner" section: its own convergence
        # figure goes with its entry
        own = {} if d.summary is None else {
            "experiments_to_within_2pct": d.summary.get("experiments_to_within_2pct"),
            "stop_reason": d.summary.get("stop_reason"),
        }  # fmt: skip
        return dataclasses.replace(d, report={**d.report, **own})


def _prediction(res: GfaResult) -> dict[str, Any]:
    """The GFA's frequency-domain prediction of its design for the log and result: the target
    (1 = the reference linear controller) and every constraint's excess (0 = met)."""
    ev = res.evaluation
    out: dict[str, Any] = {"target": float(ev["target"])}
    for k, v in ev.items():
        if k.startswith("excess_"):
            out[k] = float(v)
    return out
