"""Frequency-based auto-tuner (FBA) baseline: FRF only, no experiments (seed 000 §4).

"The largest amount of low-frequency error suppression given an upper bound on the sensitivity
function": over the family's box, maximise the controller gain ``|C(j 2 pi f_low)|`` (N/m) at the
lowest measured frequency ``f_low`` (Hz) — for a PID on a mass line this is ``~ki / w_low``, so
the low-frequency sensitivity ``|S| ~ 1/|P C|`` is smallest — subject to the same FRF feasibility
check the tuner uses (Nyquist stability, modulus margin, open-loop limits of ``spec``).

Search: ``n_random`` quasi-random (scrambled Sobol, seeded) candidates in the log box, then
``rounds`` of shrinking boxes around the incumbent; every step is one vectorised feasibility
check. Deterministic for a given seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import qmc

from optimizer.feasibility.checkers import check_family
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.feasibility.uncertainty import PlantSet, plant_set
from optimizer.frf_data import Frd

__all__ = ["FbaResult", "fba_search", "fba_tune"]


@dataclass(frozen=True)
class FbaResult:
    """theta: the FBA controller; low_freq_gain: ``|C(j 2 pi f_low)|`` (N/m); checks: candidates
    checked on the FRF."""

    theta: np.ndarray
    low_freq_gain: float
    f_low_hz: float
    checks: int


def _score(
    family: Any,
    plant: Frd,
    spec: FeasibilitySpec,
    theta: np.ndarray,
    batch: int = 1024,
    plants: PlantSet | None = None,
) -> np.ndarray:
    """``|C(j 2 pi f_low)|`` (N/m) of each feasible candidate, ``-inf`` if infeasible."""
    # In batches: one check of all 8192 random candidates held ~330 MB of
    # (candidates x frequencies) complex arrays at once.
    f = plant.frequencies_hz
    out = np.empty(theta.shape[0])
    for i in range(0, theta.shape[0], batch):
        th = theta[i : i + batch]
        rep = check_family(plant, family, th, spec, plants)  # the tuner's certificate
        c0 = family.frequency_response(th, f[:1])[:, 0]
        out[i : i + batch] = np.where(rep.feasible, np.abs(c0), -np.inf)
    return out


def fba_tune(
    family: Any,
    plant: Frd,
    spec: FeasibilitySpec | None = None,
    n_random: int = 8192,
    rounds: int = 6,
    n_local: int = 1024,
    seed: int = 0,
    plants: PlantSet | None = None,
) -> FbaResult:
    """The FBA controller of ``family`` on the measured ``plant`` (m/N); see the module doc.

    plants: the plant set the certificate covers (default: from ``plant`` alone).
    Raises ``ValueError`` if no candidate in the box is feasible.
    """
    spec = spec or FeasibilitySpec()
    plants = plants if plants is not None else plant_set(plant)
    theta, best_s, checks = fba_search(
        family,
        lambda th: _score(family, plant, spec, th, plants=plants),
        "family: no feasible controller in the box for the FBA baseline",
        n_random, rounds, n_local, seed,
    )  # fmt: skip
    return FbaResult(
        theta=theta,
        low_freq_gain=best_s,
        f_low_hz=float(plant.frequencies_hz[0]),
        checks=checks,
    )


def fba_search(
    family: Any,
    score: Callable[[np.ndarray], np.ndarray],
    none_message: str,
    n_random: int,
    rounds: int,
    n_local: int,
    seed: int,
) -> tuple[np.ndarray, float, int]:
    """FBA's search (module doc) of ``family``'s box for the largest ``score(theta)`` (``-inf``
    for a candidate its certificate refuses): ``(theta, best score, candidates scored)``.
    Raises ``ValueError(none_message)`` if no random candidate scores finite."""
    d = family.dim
    u = qmc.Sobol(d, scramble=True, seed=seed).random(n_random)
    s = score(family.from_unit(u))
    checks = n_random
    if not np.isfinite(s.max()):
        raise ValueError(none_message)
    best_i = int(np.argmax(s))
    best_u, best_s = u[best_i], float(s[best_i])
    half = 0.1
    for r in range(rounds):
        local = qmc.Sobol(d, scramble=True, seed=seed + 1 + r).random(n_local)
        cand = np.clip(best_u + (2.0 * local - 1.0) * half, 0.0, 1.0)
        sc = score(family.from_unit(cand))
        checks += n_local
        i = int(np.argmax(sc))
        if sc[i] > best_s:
            best_u, best_s = cand[i], float(sc[i])
        half *= 0.5
    return family.from_unit(best_u[None])[0], best_s, checks
