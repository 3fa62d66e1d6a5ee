"""Pluggable FRF feasibility checks for the settling tuner: one verdict per candidate.

A checker is ``checker(plant, family, thetas) -> Verdicts``: ``plant`` the measured FRF
``u -> y`` (m/N), ``thetas (n, d)`` candidates of ``family``. An infeasible candidate never
reaches the axis.

* :func:`lti_checker` — Nyquist stability plus the robustness spec of ``L = P C``
  (:func:`~optimizer.feasibility.robustness.check_lti`); the tuner's default.
* :func:`higs_checker` — the FRF circle certificate of a HIGS controller
  (:func:`~optimizer.feasibility.circle.certify_family`): only 'certified' is feasible
  ('uncertified' = maybe stable, not provably; 'rejected' = a necessary condition fails). On top
  of stability, the linear robustness spec is applied to the describing-function loop
  ``P C_df`` (``df_spec``; ``None`` = stability only, as in seed 001). The describing function
  is an approximation, so this is a robustness requirement in the sense the FBA-HIGS and
  FBA-linear controllers meet it — the same ``|S| <= 6 dB`` — not a guarantee.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np

from optimizer.feasibility.circle import CERTIFIED, CircleOptions, certify_family
from optimizer.feasibility.low_frequency import LowFrequencyOptions, low_grid
from optimizer.feasibility.robustness import (
    FeasibilityReport,
    FeasibilitySpec,
    check_lti,
    sensitivity_floor,
)
from optimizer.feasibility.uncertainty import PlantSet, UncertaintyOptions, plant_set
from optimizer.frf_data import Frd

__all__ = [
    "Verdicts",
    "Checker",
    "lti_checker",
    "check_family",
    "higs_checker",
    "labelled_checker",
    "plant_sets",
    "FLOOR_MARK",
]

#: the words of :func:`lti_checker`'s reason for a candidate its ``|S|`` floor rejected
FLOOR_MARK = "at the lines"


class Verdicts(NamedTuple):
    """feasible: bool ``(n,)``; reasons: per candidate the failed checks (empty = feasible);
    status: per candidate a label (e.g. the certificate's 'certified' / 'uncertified' /
    'rejected'), ``None`` when the check has only feasible / infeasible."""

    feasible: np.ndarray
    reasons: list[list[str]]
    status: np.ndarray | None = None


Checker = Callable[[Frd, Any, np.ndarray], Verdicts]


def plant_sets(
    second: Frd | None,
    uncertainty: UncertaintyOptions | None = None,
    low: LowFrequencyOptions | None = None,
    plants: PlantSet | None = None,
) -> Callable[[Frd], PlantSet]:
    """``plant -> plant_set(plant, second, ...)``, built once per plant object (a checker is
    called many times on the job's one FRF); ``plants``: a set already built (the job's
    :attr:`~optimizer.tuning.method.TuningContext.plants`), used for its own plant object."""
    last: list[PlantSet] = [] if plants is None else [plants]

    def of(plant: Frd) -> PlantSet:
        if not last or last[0].plant is not plant:
            last[:] = [plant_set(plant, second, uncertainty, low)]
        return last[0]

    return of


def lti_checker(
    spec: FeasibilitySpec | None = None,
    second: Frd | None = None,
    uncertainty: UncertaintyOptions | None = None,
    low: LowFrequencyOptions | None = None,
    plants: PlantSet | None = None,
) -> Checker:
    """Nyquist + robustness of ``P C`` with ``C = family.frequency_response``, certified for
    every plant of :func:`~optimizer.feasibility.uncertainty.plant_set` (``second``: the axis
    identified at another amplitude, on the plant's grid; ``None``: the variance and a 10 %
    floor only), the controller evaluated below the lowest line too. ``plants``: the set of the
    job's FRF, already built (then it is not built again for ``plants.plant``)."""
    spec = spec or FeasibilitySpec()
    plants_of = plant_sets(second, uncertainty, low, plants)

    def check(plant: Frd, family: Any, thetas: np.ndarray) -> Verdicts:
        pset = plants_of(plant)
        thetas = np.asarray(thetas, float)
        feasible = np.zeros(thetas.shape[0], dtype=bool)
        reasons: list[list[str]] = [[] for _ in range(thetas.shape[0])]
        todo = np.arange(thetas.shape[0])
        response = None
        if spec.modulus_margin_db is not None and thetas.shape[0]:
            # most candidates a search proposes near the certified set's edge break the margin
            # already at the lines (~half of the rejected ones): they skip the full check,
            # whose verdict the floor decides (sensitivity_floor)
            response = family.frequency_response(thetas, plant.frequencies_hz)
            floor_db = 20.0 * np.log10(sensitivity_floor(pset, response))
            out = floor_db >= spec.modulus_margin_db
            for i in np.flatnonzero(out):
                reasons[i].append(
                    f"modulus margin: |S| >= {floor_db[i]:.1f} dB {FLOOR_MARK} > "
                    f"{spec.modulus_margin_db:.1f} dB"
                )
            todo = np.flatnonzero(~out)
        if todo.size:
            rest = None if response is None else response[todo]
            rep = check_family(plant, family, thetas[todo], spec, pset, rest)
            feasible[todo] = rep.feasible
            for j, i in enumerate(todo):
                reasons[i] = list(rep.reasons[j])
        return Verdicts(feasible, reasons)

    return check


def check_family(
    plant: Frd,
    family: Any,
    thetas: np.ndarray,
    spec: FeasibilitySpec,
    plants: PlantSet | None = None,
    response: np.ndarray | None = None,
) -> FeasibilityReport:
    """:func:`check_lti` of ``family(thetas)`` with the controller also on the low grid (the
    certificate; see :func:`check_lti`); ``response``: ``family.frequency_response(thetas)`` on
    the plant's grid when the caller has it already (N/m, ``(n, n_freq)``)."""
    pset = plants if plants is not None else plant_set(plant)
    f = plant.frequencies_hz
    fl = low_grid(float(f[0]), pset.low.options)
    ctrl = Frd(f, family.frequency_response(thetas, f) if response is None else response)
    ctrl_low = Frd(fl, family.frequency_response(thetas, fl))
    return check_lti(plant, ctrl, spec, family.integrators, plants=pset, controller_low=ctrl_low)


def higs_checker(
    df_spec: FeasibilitySpec | None = None,
    options: CircleOptions | None = None,
    second: Frd | None = None,
    plants: PlantSet | None = None,
) -> Checker:
    """Circle certificate (+ ``df_spec`` on the describing-function loop when given) of a
    :class:`~optimizer.families.higs.HigsFamily`; see the module docstring. second: the axis
    identified at another amplitude (the plant set below ``f_1``: plant type, low-end bound
    and saturation screen); plants: that set already built for the job's FRF.

    Reasons are prefixed by the certificate status (``"uncertified: circle: ..."``,
    ``"rejected: necessary: ..."``) or by ``"describing function: "`` for the robustness spec.
    """
    plants_of = plant_sets(second, plants=plants)

    def certify(plant: Frd, family: Any, thetas: np.ndarray) -> Any:
        return certify_family(family, thetas, plant, options, plants=plants_of(plant))

    return labelled_checker(certify, df_spec)


def labelled_checker(
    certify: Callable[[Frd, Any, np.ndarray], Any], df_spec: FeasibilitySpec | None = None
) -> Checker:
    """A nonlinear family's certificate as a :data:`Checker`: ``certify(plant, family,
    thetas)`` returns per candidate ``certified``, a ``status`` label and ``reasons``; only
    'certified' is feasible. With ``df_spec`` the describing-function loop
    (``family.describing_response``) must also meet that LTI robustness spec (a requirement on
    an approximation, not a guarantee). Reasons are prefixed by the status (``"uncertified:
    ..."``) or by ``"describing function: "``."""

    def check(plant: Frd, family: Any, thetas: np.ndarray) -> Verdicts:
        cert = certify(plant, family, thetas)
        ok = np.array(cert.certified, dtype=bool)
        reasons = [
            [] if s == CERTIFIED else [f"{s}: {r}" for r in rs]
            for s, rs in zip(cert.status, cert.reasons, strict=True)
        ]
        if df_spec is not None:
            f = plant.frequencies_hz
            rep = check_lti(plant, Frd(f, family.describing_response(thetas, f)), df_spec, 1)
            for i in np.flatnonzero(~rep.feasible):
                reasons[i].extend(f"describing function: {r}" for r in rep.reasons[i])
            ok &= rep.feasible
        return Verdicts(ok, reasons, np.array(cert.status).copy())

    return check
