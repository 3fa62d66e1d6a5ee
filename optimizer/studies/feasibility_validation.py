"""Validation of the FRF-based verdict against ground truth (closed-loop eigenvalues).

Used by tests and benches: the caller supplies the truth as a callable on the controller
description (e.g. a simulated stage's ``is_closed_loop_stable``), so this module needs no
simulator import.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.messages import ControllerMsg
from optimizer.families.base import ControllerFamily
from optimizer.feasibility.checkers import check_family
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.feasibility.uncertainty import PlantSet
from optimizer.frf_data import Frd


@dataclass(frozen=True)
class ConfusionMatrix:
    """Counts of (FRF verdict 'stable') x (truth 'stable').

    false_accept: judged stable, truly unstable (must be 0). false_reject: judged not stable,
    truly stable (the price of conservatism).
    """

    true_accept: int
    false_accept: int
    false_reject: int
    true_reject: int

    @property
    def n(self) -> int:
        return self.true_accept + self.false_accept + self.false_reject + self.true_reject

    @property
    def false_reject_rate(self) -> float:
        """Fraction of truly stable loops that were rejected (nan without any)."""
        stable = self.true_accept + self.false_reject
        return self.false_reject / stable if stable else float("nan")

    def __add__(self, other: ConfusionMatrix) -> ConfusionMatrix:
        return ConfusionMatrix(
            self.true_accept + other.true_accept,
            self.false_accept + other.false_accept,
            self.false_reject + other.false_reject,
            self.true_reject + other.true_reject,
        )


def confusion_matrix(judged_stable: np.ndarray, truly_stable: np.ndarray) -> ConfusionMatrix:
    """Confusion matrix of two boolean arrays of equal shape."""
    j = np.asarray(judged_stable, bool)
    t = np.asarray(truly_stable, bool)
    if j.shape != t.shape:
        raise ValueError(f"judged_stable: shape {j.shape} differs from truly_stable {t.shape}")
    return ConfusionMatrix(
        int(np.sum(j & t)), int(np.sum(j & ~t)), int(np.sum(~j & t)), int(np.sum(~j & ~t))
    )


def validate_family(
    plant: Frd,
    family: ControllerFamily,
    theta: np.ndarray,
    truth: Callable[[ControllerMsg], bool],
    spec: FeasibilitySpec | None = None,
    plants: PlantSet | None = None,
) -> tuple[ConfusionMatrix, np.ndarray, np.ndarray]:
    """Certificate verdict (:func:`~optimizer.feasibility.checkers.check_family`) of
    ``plant · family(theta)`` vs ``truth(description)`` per candidate.

    spec: default checks stability only (no robustness constraints), which is what the
    eigenvalues can confirm. plants: the plant set (default: from ``plant`` alone).
    Returns ``(matrix, judged_stable (n,), truly_stable (n,))``.
    """
    spec = spec or FeasibilitySpec(modulus_margin_db=None)
    t = family.validate_theta(theta)
    report = check_family(plant, family, t, spec, plants)
    judged = report.feasible  # starts from the Nyquist verdict (check_lti)
    truly = np.array([bool(truth(family.to_description(row))) for row in t])
    return confusion_matrix(judged, truly), judged, truly
