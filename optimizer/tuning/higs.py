"""The ``higs`` family's tuning plan (seed 001): ESC-HIGS against FBA-linear and FBA-HIGS.

The lead-lag with a HIGS-based integrator and the frequency-lifting filter, by default with a
linear lag in parallel for the base-frame mode (:class:`~optimizer.families.higs.HigsFamily`),
searched in loop-shape coordinates (:class:`~optimizer.families.higs.HigsShapeFamily`, every
corner a ratio to the crossover on the mass line) or in seed 001's Table 1 coordinates.
Certificate: the FRF circle criterion made robust — it must hold for every plant
``P (1 + Delta)``, ``|Delta| <= plant_uncertainty`` (1/3: what the 6 dB modulus margin of the
linear loops tolerates; 0 certifies the measured plant only) — and, with ``df_robustness``, the
robustness spec on the describing-function loop. FBA-HIGS is tuned on the describing function,
an approximation: it reaches the axis only if the same certificate accepts it. ESC-HIGS confirms
its three best controllers (:data:`~optimizer.tuning.esc.CONFIRM`) as the ``pid`` cascade.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from optimizer.families.higs import (
    HIGS_LOWER,
    PAR_LOWER,
    PAR_UPPER,
    SHAPE_HIGS_LOWER,
    SHAPE_HIGS_UPPER,
    HigsFamily,
    HigsShapeFamily,
    LeadLagPiFamily,
)
from optimizer.feasibility.checkers import Checker, higs_checker
from optimizer.feasibility.circle import CircleOptions
from optimizer.frf_data import Frd
from optimizer.settling_tuner import estimate_search_box
from optimizer.tuning.baselines import FbaMethod
from optimizer.tuning.esc import CONFIRM, EscMethod
from optimizer.tuning.method import ControllerSpecBase, FamilyTuning, TuningContext, TuningSetup

__all__ = [
    "HigsSpec",
    "HigsTuning",
    "higs_family",
    "higs_search_family",
    "fba_methods",
    "HIGS_TUNING_BOUND_RATIO",
    "PLANT_UNCERTAINTY",
    "ESC_HIGS_UPPER",
]

#: ESC-HIGS tunes for 0.9 e_b and is validated at e_b. Tuned for e_b itself, its loops end on
#: the bound's edge (the lag's slow tail grazes it) and one validation in four jumped (7.83 ms
#: in the tuning window, 10.6 ms validated, wb-ref seed 2); for 0.9 e_b three seeds validated
#: at 7.91-8.01 ms (README, HIGS section).
HIGS_TUNING_BOUND_RATIO = 0.9

#: ``rho`` of the robust certificate: an LTI loop with ``|S| <= 2`` (the 6 dB modulus margin of
#: ESC-linear) has ``|T| <= 1 + |S| <= 3``, so it stays stable for every ``|Delta| < 1/3``
PLANT_UNCERTAINTY = 1.0 / 3.0

#: wide box ``[k, f_lead, f_lag, f_h, f_i, f_lift]`` (N/m, Hz) of :func:`higs_search_family` in
#: raw coordinates: the family default with ``k``, ``f_h`` and ``f_i`` raised ~3x, as the
#: certified set on wb-ref reaches past it.
ESC_HIGS_UPPER = np.array([1e7, 300.0, 3000.0, 400.0, 400.0, 3000.0])


class HigsSpec(ControllerSpecBase):
    """``family = "higs"``. ``search = "shape"`` (default) searches ``[crossover Hz, r_lead,
    r_lag, r_h, r_i, r_lift(, r_p)]``, every corner a ratio to the crossover on the mass line;
    ``"raw"`` the seed's Table 1 coordinates ``[k (N/m), f_lead, f_lag, f_h, f_i, f_lift(,
    f_p)]`` (Hz). ``parallel_lag`` adds the linear lag in parallel. A candidate runs only when
    the FRF circle certificate proves it stable for every plant ``P (1 + Delta)``, ``|Delta| <=
    plant_uncertainty``, and (``df_robustness``) its describing-function loop meets the modulus
    margin. ``parallel_lag = false``, ``search = "raw"``, ``plant_uncertainty = 0`` is seed
    001's controller and certificate as published. The tuner aims for 0.9 e_b by default."""

    family: Literal["higs"] = "higs"
    search: Literal["shape", "raw"] = "shape"
    parallel_lag: bool = True
    plant_uncertainty: float = Field(default=PLANT_UNCERTAINTY, ge=0.0, lt=1.0)
    df_robustness: bool = False

    default_tuning_bound_ratio = HIGS_TUNING_BOUND_RATIO

    @property
    def n_parameters(self) -> int:
        return 7 if self.parallel_lag else 6

    def box_label(self) -> str:
        return f"{self.search} coordinates" + (", parallel lag" if self.parallel_lag else "")


def higs_family(
    fs: float,
    mass_kg: float,
    search: str = "shape",
    parallel_lag: bool = True,
    lower: np.ndarray | None = None,
    upper: np.ndarray | None = None,
) -> HigsFamily | HigsShapeFamily:
    """ESC-HIGS's family in ``search`` coordinates: ``"shape"`` (:class:`HigsShapeFamily`, the
    crossover on the mass line at ``mass_kg``) or ``"raw"`` (:class:`HigsFamily`, seed 001
    Table 1); ``lower``/``upper`` its box (default: the family's); fs in Hz."""
    if search == "shape":
        return HigsShapeFamily(fs, mass_kg, lower=lower, upper=upper, parallel_lag=parallel_lag)
    if search == "raw":
        return HigsFamily(fs, lower=lower, upper=upper, parallel_lag=parallel_lag)
    raise ValueError(f"search: expected 'shape' or 'raw', got {search!r}")


def _wide_box(search: str, parallel_lag: bool) -> tuple[np.ndarray, np.ndarray]:
    if search == "shape":
        n = 7 if parallel_lag else 6
        return SHAPE_HIGS_LOWER[:n], SHAPE_HIGS_UPPER[:n]
    if parallel_lag:
        return np.append(HIGS_LOWER, PAR_LOWER), np.append(ESC_HIGS_UPPER, PAR_UPPER)
    return HIGS_LOWER, ESC_HIGS_UPPER


def higs_search_family(
    plant: Frd,
    fs: float,
    mass_kg: float,
    checker: Checker,
    seed: int = 0,
    search: str = "shape",
    parallel_lag: bool = True,
    wide_lower: np.ndarray | None = None,
    wide_upper: np.ndarray | None = None,
) -> HigsFamily | HigsShapeFamily:
    """:func:`higs_family` with the box from random samples of the wide box (default: the
    family's, ``k``, ``f_h``, ``f_i`` raised for raw coordinates) that ``checker`` (e.g.
    :func:`~optimizer.feasibility.checkers.higs_checker`) accepts (:func:`estimate_search_box`);
    fs in Hz, mass in kg."""
    lo_w, hi_w = _wide_box(search, parallel_lag)
    lo_w = lo_w if wide_lower is None else np.asarray(wide_lower, float)[: lo_w.size]
    hi_w = hi_w if wide_upper is None else np.asarray(wide_upper, float)[: hi_w.size]

    def factory(a: np.ndarray, b: np.ndarray) -> HigsFamily | HigsShapeFamily:
        return higs_family(fs, mass_kg, search, parallel_lag, a, b)

    lo, hi = estimate_search_box(factory, lo_w, hi_w, plant, seed=seed, checker=checker)
    return factory(lo, hi)


def fba_methods(fs: float, certificate: Checker) -> tuple[FbaMethod, FbaMethod]:
    """Seed 001's two FRF-only comparison controllers: FBA on :class:`LeadLagPiFamily`
    (FBA-linear, exact FRF check) and on ``HigsFamily(lifting=False)`` tuned on its describing
    function (FBA-HIGS, gated by ``certificate`` before it reaches an axis); fs in Hz."""
    return (
        FbaMethod(LeadLagPiFamily(fs), "FBA-linear", "fba_linear"),
        FbaMethod(HigsFamily(fs, False), "FBA-HIGS", "fba_higs", gate=certificate),
    )


class HigsTuning(FamilyTuning):
    """ESC-HIGS with the robust circle certificate; baseline ``fba`` = FBA-linear + FBA-HIGS
    (LS places a PID crossover and is not offered)."""

    family = "higs"
    spec_model = HigsSpec
    baseline_names = ("fba",)
    default_baselines = ("fba",)

    def setup(self, ctx: TuningContext) -> TuningSetup:
        spec = self.spec
        assert isinstance(spec, HigsSpec)
        cert = higs_checker(
            ctx.spec if spec.df_robustness else None,
            CircleOptions(plant_uncertainty=spec.plant_uncertainty),
            second=ctx.second,
            plants=ctx.plants,
        )
        box = spec.box()
        if box is None:
            family = higs_search_family(ctx.plant, ctx.fs, ctx.mass_kg, cert, ctx.seed,
                                        spec.search, spec.parallel_lag)  # fmt: skip
        else:
            family = higs_family(ctx.fs, ctx.mass_kg, spec.search, spec.parallel_lag, *box)
        return TuningSetup(
            search=family,
            certificate=cert,
            tuner=EscMethod(
                family, cert, spec.tuner_bound_ratio, "ESC-HIGS", "esc_higs", search=CONFIRM
            ),
            baselines={"fba": fba_methods(ctx.fs, cert)},
        )
