"""The tuning-method extension point: a way to tune a controller, and a family's tuning plan.

Two abstractions, as Optuna separates its samplers from the study that drives them:

* :class:`TuningMethod` — one way to produce a controller from the measured FRF: the cascaded
  settling-time tuner (ESC, asks the axis for experiments), FBA, textbook loop shaping, a
  frequency-domain autotuner (FRF only: an experiment budget of 0). ``design(ctx, lab)``
  returns a :class:`Design`; FRF-only methods ignore ``lab``.
* :class:`FamilyTuning` — one controller family's plan, the entry of
  :mod:`optimizer.tuning.registry` keyed by ``controller.family``: its job-spec section (a
  pydantic model, :class:`ControllerSpecBase`), and from the context a :class:`TuningSetup` —
  the searched family (box, parameter names, ``theta -> ControllerMsg``), the certificate every
  candidate passes before it reaches the axis, the tuner and the baselines it is compared with.

Lifecycle, as the job runner (:mod:`services.jobs.runner`) drives them, the same for every family:

1. the FRF is measured (or read), the mass and rigid-body feedforward derived:
   :class:`TuningContext`;
2. ``registry.tuning_for(spec.controller).setup(ctx)`` -> :class:`TuningSetup`;
3. every baseline method the job asks for: ``design(ctx, None)``; the runner validates each
   design on the axis after its ``gate`` (the certificate, for designs tuned on an
   approximation) and reports it;
4. the tuner: ``design(ctx, lab)`` with the axis's experiments (:class:`Lab`); every candidate
   it sends passed ``setup.certificate``;
5. the runner validates the tuned design and reports: ``reduction_vs_<method.key>`` for every
   baseline method of the setup.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from hal.messages import ExperimentResult, TrajectoryMsg
from optimizer.experiment_client import ExperimentClient
from optimizer.families.base import ControllerFamily
from optimizer.feasibility.checkers import Checker, lti_checker
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.feasibility.uncertainty import PlantSet, plant_set
from optimizer.frf_data import Frd
from optimizer.settling_tuner import TunerCallbacks, TunerConfig

__all__ = [
    "TuningContext",
    "Lab",
    "Design",
    "TuningMethod",
    "TuningSetup",
    "ControllerSpecBase",
    "FamilyTuning",
]


@dataclass(frozen=True)
class TuningContext:
    """What every method starts from: the axis sample rate ``fs`` (Hz), the measured plant FRF
    ``u -> y`` (m/N), the moving mass (kg) read off it, the rigid-body feedforward gains
    ``a1..a5`` every controller gets (``[0, 0, m, 0, 0]``), the job's robustness spec and seed,
    and ``second``: the same axis identified at another excitation amplitude (None: not
    measured). ``plants`` is the set of plants the measurement could have come from
    (:func:`~optimizer.feasibility.uncertainty.plant_set`): what every certificate covers."""

    fs: float
    plant: Frd
    mass_kg: float
    ff: np.ndarray
    spec: FeasibilitySpec
    seed: int
    second: Frd | None = None
    plants: PlantSet = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "plants", plant_set(self.plant, self.second))

    def lti_certificate(self) -> Checker:
        """Nyquist + the job's robustness spec for every plant of :attr:`plants` (the
        certificate of a linear family)."""
        return lti_checker(self.spec, second=self.second, plants=self.plants)


@dataclass(frozen=True)
class Lab:
    """The axis as an experiment-driven method sees it: ``client`` runs experiments (the runner
    logs each before the method sees it), ``trajectory`` the tuning moves, ``config`` the task's
    bound, budgets, bisection interval, feedforward, repetitions, seed, ids and trip limits (a
    method may tighten the bound), ``callbacks`` the runner's hooks (log, progress).
    ``observe(family)``: the method passes the family whose descriptions it sends and drives
    what it returns, so the runner can log each experiment's parameters. ``priors``: the
    designs the job already has (its FRF-only baselines, in the setup's order), which a method
    may measure first as starting points."""

    client: ExperimentClient
    trajectory: TrajectoryMsg
    config: TunerConfig
    callbacks: TunerCallbacks
    observe: Callable[[ControllerFamily], ControllerFamily] = lambda family: family
    priors: tuple[Design, ...] = ()


@dataclass(frozen=True)
class Design:
    """A controller a method produced.

    ``family`` and ``theta`` (None: the method found none) give the description the drive
    runs; ``experiments`` the tuning experiments it cost; ``gate`` the certificate it must still
    pass before it reaches the axis (None: it was designed under the exact FRF check of its
    family, e.g. FBA and LS on an LTI loop); ``report`` extra entries of its result (e.g. the
    LS crossover, Hz); ``summary`` an experiment-driven run's account (the result's
    ``tuner`` section)."""

    name: str
    family: ControllerFamily
    theta: np.ndarray | None
    experiments: int = 0
    gate: Checker | None = None
    report: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    ff: np.ndarray | None = None


class TuningMethod(ABC):
    """One way to tune a controller. ``name``: the controller's name in results (``"ESC"``,
    ``"FBA-linear"``); ``key``: its result key (``reduction_vs_<key>``); ``asks_experiments``:
    whether :meth:`design` runs experiments through the lab (False: FRF only, budget 0)."""

    name: str
    key: str
    asks_experiments: bool = False

    @abstractmethod
    def design(self, ctx: TuningContext, lab: Lab | None) -> Design:
        """The method's controller on ``ctx``'s FRF; ``lab`` is given to methods that
        ``asks_experiments`` (the runner passes None to the others)."""


@dataclass(frozen=True)
class TuningSetup:
    """A family's tuning set up on one FRF: the ``search`` family (box, names, theta ->
    description), the ``certificate`` gating every tuner candidate, the ``tuner`` and the
    ``baselines`` by the job spec's baseline names (one name may stand for several methods,
    e.g. the higs family's ``"fba"``: FBA-linear and FBA-HIGS)."""

    search: ControllerFamily
    certificate: Checker
    tuner: TuningMethod
    baselines: dict[str, tuple[TuningMethod, ...]]

    def baseline_methods(self) -> tuple[TuningMethod, ...]:
        """Every baseline method of the setup, in spec-name order (the result's reductions)."""
        return tuple(m for ms in self.baselines.values() for m in ms)


class ControllerSpecBase(BaseModel):
    """A job spec's ``[controller]`` section; each family subclasses it with ``family`` as a
    ``Literal`` and its own fields. Common: ``lower``/``upper``, an optional box in the searched
    coordinates (without it the box is estimated on the FRF), and ``tuning_bound_ratio``, the
    fraction of ``e_b`` the tuner aims for (the validation is at ``e_b``; None = the family's
    default, :attr:`default_tuning_bound_ratio`)."""

    # A misspelt key must be an error, not a silently ignored default.
    model_config = ConfigDict(extra="forbid", frozen=True)

    family: str
    lower: list[float] | None = None
    upper: list[float] | None = None
    tuning_bound_ratio: float | None = Field(default=None, gt=0.0, le=1.0)

    default_tuning_bound_ratio: ClassVar[float] = 1.0

    @property
    def tuner_bound_ratio(self) -> float:
        """What the tuner aims for, as a fraction of ``e_b``."""
        if self.tuning_bound_ratio is not None:
            return self.tuning_bound_ratio
        return self.default_tuning_bound_ratio

    @property
    def n_parameters(self) -> int:
        """Length of theta in the searched coordinates."""
        raise NotImplementedError

    def box_label(self) -> str:
        """How the searched coordinates are named in errors (e.g. ``"shape coordinates"``)."""
        return "its coordinates"

    @model_validator(mode="after")
    def _box(self) -> ControllerSpecBase:
        if (self.lower is None) != (self.upper is None):
            raise ValueError("lower/upper: give both bounds or neither")
        if self.lower is not None and self.upper is not None:
            n = self.n_parameters
            for side, bounds in (("lower", self.lower), ("upper", self.upper)):
                if len(bounds) != n:
                    raise ValueError(
                        f"{side}: the {self.family} family ({self.box_label()}) "
                        f"has {n} parameters, got {len(bounds)}"
                    )
            for lo, hi in zip(self.lower, self.upper, strict=True):
                if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                    raise ValueError("lower/upper: every bound finite, > 0 and lower < upper")
        return self

    def box(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The given box as arrays, or None (estimate it on the FRF)."""
        if self.lower is None or self.upper is None:
            return None
        return np.array(self.lower, dtype=float), np.array(self.upper, dtype=float)


class FamilyTuning(ABC):
    """One controller family's tuning plan (a registry entry; see the module docstring).

    Class attributes: ``family`` (the spec's ``controller.family``), ``spec_model`` (its
    section of the job spec), ``baseline_names`` (what ``baselines`` may list),
    ``default_baselines`` (when the spec lists none)."""

    family: ClassVar[str]
    spec_model: ClassVar[type[ControllerSpecBase]]
    baseline_names: ClassVar[tuple[str, ...]]
    default_baselines: ClassVar[tuple[str, ...]]
    #: the tuner's experiment budget in ``settle demo`` (None: the demo's default for families
    #: whose tuner spends its whole budget)
    demo_budget: ClassVar[int | None] = None

    def __init__(self, spec: ControllerSpecBase) -> None:
        self.spec = spec

    @abstractmethod
    def setup(self, ctx: TuningContext) -> TuningSetup:
        """Build the search family, certificate, tuner and baselines on ``ctx``'s FRF."""

    @classmethod
    def demo_line(cls, result: dict[str, Any]) -> dict[str, Any] | None:
        """The family's own ``settle demo --json`` line from a job's result (``"log"`` is
        added by the demo); None: the demo's generic line (settling times, reductions)."""
        return None

    @classmethod
    def write_plots(
        cls, result: dict[str, Any], plant: Frd, experiments: Mapping[str, ExperimentResult],
        out_dir: Path,
    ) -> list[Path]:  # fmt: skip
        """The family's own PNG figures of a finished job (besides the generic ones of
        ``services.plots``) into ``out_dir``, from its result, the logged plant FRF and the
        logged experiment results by id; their paths (default: none)."""
        return []
