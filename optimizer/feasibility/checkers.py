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
    sensitivity_screen,
)
from optimizer.feasibility.uncertainty import PlantSet, UncertaintyOptions, plant_set
from optimizer.frf_data import Frd

__all__ = [
    "Verdicts",
    "Checker",
    "lti_checker",
    "ScreenedChecker",
    "check_family",
    "higs_checker",
    "labelled_checker",
    "plant_sets",
    "FLOOR_MARK",
    "SEGMENT_MARK",
]

#: the words of :func:`lti_checker`'s reason for a candidate its ``|S|`` floor rejected
FLOOR_MARK = "at the lines"
#: ... and for one its segment screen rejected (:func:`~.robustness.sensitivity_screen`)
SEGMENT_MARK = "on the segments nearest -1"
# the segment screen rejects only this far (dB) beyond the margin: its values are the check's
# own, rounded in another array layout (a few ulps; 1e-6 dB is ~1e-7 relative)
_SCREEN_TOL_DB = 1e-6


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


class ScreenedChecker:
    """A :data:`Checker` with a sound screen in front of its full check.

    :meth:`screen` rejects, at a fraction of the full check's cost, candidates the full check
    rejects too (the same verdict; the reason says what the screen found) and leaves the rest
    undecided; calling the checker gives every verdict (the full check on what the screen
    leaves). A caller that needs only the first feasible of ordered candidates (the settling
    tuner) screens a batch and checks the undecided ones in order until one passes.

    screen: ``(plant, family, thetas) -> (Verdicts, response)``, ``feasible`` = not rejected,
    ``response`` the controller on the plant's grid when the screen computed it (else None);
    full: ``(plant, family, thetas, response) -> Verdicts`` for undecided candidates.
    """

    def __init__(
        self,
        screen: Callable[[Frd, Any, np.ndarray], tuple[Verdicts, np.ndarray | None]],
        full: Callable[[Frd, Any, np.ndarray, np.ndarray | None], Verdicts],
    ) -> None:
        self._screen, self._full = screen, full

    def screen(self, plant: Frd, family: Any, thetas: np.ndarray) -> Verdicts:
        """Per candidate: ``feasible`` False = rejected (with its reasons), True = undecided."""
        return self._screen(plant, family, np.asarray(thetas, float))[0]

    def screened(self, plant: Frd, family: Any, thetas: np.ndarray) -> Verdicts:
        """The verdicts of candidates :meth:`screen` left undecided: the full check alone (the
        screen is not run again; on such candidates its verdict is the checker's)."""
        v = self._full(plant, family, np.asarray(thetas, float), None)
        return Verdicts(np.asarray(v.feasible, dtype=bool), [list(r) for r in v.reasons])

    def __call__(self, plant: Frd, family: Any, thetas: np.ndarray) -> Verdicts:
        thetas = np.asarray(thetas, float)
        seen, response = self._screen(plant, family, thetas)
        feasible = np.zeros(thetas.shape[0], dtype=bool)
        reasons = [list(r) for r in seen.reasons]
        todo = np.flatnonzero(seen.feasible)
        if todo.size:
            rest = None if response is None else response[todo]
            v = self._full(plant, family, thetas[todo], rest)
            feasible[todo] = v.feasible
            for j, i in enumerate(todo):
                reasons[i] = list(v.reasons[j])
        return Verdicts(feasible, reasons)


def lti_checker(
    spec: FeasibilitySpec | None = None,
    second: Frd | None = None,
    uncertainty: UncertaintyOptions | None = None,
    low: LowFrequencyOptions | None = None,
    plants: PlantSet | None = None,
) -> ScreenedChecker:
    """Nyquist + robustness of ``P C`` with ``C = family.frequency_response``, certified for
    every plant of :func:`~optimizer.feasibility.uncertainty.plant_set` (``second``: the axis
    identified at another amplitude, on the plant's grid; ``None``: the variance and a 10 %
    floor only), the controller evaluated below the lowest line too. ``plants``: the set of the
    job's FRF, already built (then it is not built again for ``plants.plant``).

    Its screen (:class:`ScreenedChecker`): the modulus margin's ``|S|`` floor at the lines
    (:func:`~optimizer.feasibility.robustness.sensitivity_floor`), then, on what that leaves,
    the check's own ``|S|`` bound on the few segments nearest ``-1``
    (:func:`~optimizer.feasibility.robustness.sensitivity_screen`); both are lower bounds of
    the check's ``|S|`` peak, so a candidate they put beyond the margin fails the check."""
    spec = spec or FeasibilitySpec()
    plants_of = plant_sets(second, uncertainty, low, plants)

    def screen(plant: Frd, family: Any, thetas: np.ndarray) -> tuple[Verdicts, np.ndarray | None]:
        pset = plants_of(plant)
        n = thetas.shape[0]
        reasons: list[list[str]] = [[] for _ in range(n)]
        if spec.modulus_margin_db is None or n == 0:
            return Verdicts(np.ones(n, dtype=bool), reasons), None
        margin = spec.modulus_margin_db
        # most candidates a search proposes near the certified set's edge break the margin
        # already at the lines (~half of the rejected ones)
        response = family.frequency_response(thetas, plant.frequencies_hz)
        floor_db = 20.0 * np.log10(sensitivity_floor(pset, response))
        out = floor_db >= margin
        for i in np.flatnonzero(out):
            reasons[i].append(f"modulus margin: |S| >= {floor_db[i]:.1f} dB {FLOOR_MARK} > "
                              f"{margin:.1f} dB")  # fmt: skip
        todo = np.flatnonzero(~out)
        if todo.size and spec.s_interpolation == "arc" and response.shape[1] >= 3:
            # nearly all the others the check rejects break it on a few segments near -1;
            # the tolerance covers the last bits of rounding
            with np.errstate(divide="ignore"):
                seg_db = 20.0 * np.log10(sensitivity_screen(
                    pset, response[todo], spec.s_uncertainty_factor, 10.0 ** (margin / 20.0)
                ))  # fmt: skip
            cut = seg_db >= margin + _SCREEN_TOL_DB
            for i, db in zip(todo[cut], seg_db[cut], strict=True):
                reasons[i].append(f"modulus margin: |S| >= {db:.1f} dB {SEGMENT_MARK} > "
                                  f"{margin:.1f} dB")  # fmt: skip
            out[todo[cut]] = True
        return Verdicts(~out, reasons), response

    def full(plant: Frd, family: Any, thetas: np.ndarray, response: np.ndarray | None) -> Verdicts:
        rep = check_family(plant, family, thetas, spec, plants_of(plant), response)
        return Verdicts(rep.feasible, [list(r) for r in rep.reasons])

    return ScreenedChecker(screen, full)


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
