"""The uncertainty disk of a measured FRF: which plants the measurement could have come from.

Per line ``i`` the true linear plant is taken to lie in the disk ``|P - P_i| <= r_i`` with

    ``r_i = variance_sigmas sqrt(var_i) + amplitude_factor |P_i - P2_i| + relative_floor |P_i|``

* noise: the FRF's own variance per line (scatter over the periods), ``variance_sigmas``
  standard deviations;
* amplitude dependence: ``P2`` is a second identification of the same axis at another
  excitation amplitude. Friction (and any other amplitude-dependent nonlinearity) is periodic
  with the excitation, so it never shows in the variance, but it biases the FRF by an amount
  that falls with the amplitude. If the bias falls like ``A^-alpha``, the job's FRF at ``A1`` is
  off by ``|P1 - P2| / ((A1/A2)^alpha - 1)``; ``amplitude_factor = 2`` covers ``alpha >= 0.58``
  at half the amplitude (measured on the population: ``alpha ~ 0.7..1``);
* ``relative_floor``: what neither shows (position dependence of the stack mode, drift): a
  relative error on every line. Without a second FRF the floor is the only allowance for
  friction, so it defaults to 10 % then (the former Nyquist allowance) and 2 % with one
  (with ``amplitude_factor`` 2, the largest relative error left uncovered on wb-111..125 was
  1.0 %, at the stack mode).


The radius is what :func:`~optimizer.feasibility.robustness.check_lti` subtracts from every
distance to ``-1`` (scaled by ``|C|``) and :mod:`optimizer.feasibility.low_frequency` fits to.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optimizer.feasibility.low_frequency import (
    LowFrequencyModel,
    LowFrequencyOptions,
    fit_low_frequency,
)
from optimizer.frf_data import Frd, FrdError


@dataclass(frozen=True)
class UncertaintyOptions:
    """Weights of the three terms of the radius (module docstring); ``relative_floor=None``:
    10 % without a second FRF, 2 % with one."""

    variance_sigmas: float = 3.0
    amplitude_factor: float = 2.0
    relative_floor: float | None = None

    def __post_init__(self) -> None:
        for name in ("variance_sigmas", "amplitude_factor"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise FrdError(name, f"must be finite and >= 0, got {v}")
        f = self.relative_floor
        if f is not None and not (np.isfinite(f) and 0 <= f < 1):
            raise FrdError("relative_floor", f"must be in [0, 1), got {f}")


def plant_radius(
    plant: Frd, second: Frd | None = None, options: UncertaintyOptions | None = None
) -> np.ndarray:
    """Uncertainty radius ``r`` (m/N) per line of ``plant`` (``(n_freq,)``).

    second: the same axis identified at another amplitude, on the same grid (or ``None``).
    """
    opt = options or UncertaintyOptions()
    p = np.asarray(plant.response)
    if p.ndim != 1:
        raise FrdError("plant.response", f"expected one FRF (n_freq,), got {p.shape}")
    floor = opt.relative_floor
    if floor is None:
        floor = 0.10 if second is None else 0.02
    r = floor * np.abs(p)
    if plant.variance is not None:
        r = r + opt.variance_sigmas * np.sqrt(np.broadcast_to(plant.variance, p.shape))
    if second is not None:
        if not np.array_equal(second.frequencies_hz, plant.frequencies_hz):
            raise FrdError("second.frequencies_hz", "must be the plant's grid")
        r = r + opt.amplitude_factor * np.abs(p - np.asarray(second.response))
        if second.variance is not None:
            r = r + opt.variance_sigmas * np.sqrt(np.broadcast_to(second.variance, p.shape))
    return r


@dataclass(frozen=True, eq=False)
class PlantSet:
    """Every plant the measurement could have come from: the measured ``plant`` with its disk
    radius per line (m/N) and the low-frequency box below its lowest line."""

    plant: Frd
    radius: np.ndarray
    low: LowFrequencyModel

    def summary(self) -> dict:
        """For reports and logs: the plant type and the radius relative to ``|P|``."""
        rel = self.radius / np.abs(self.plant.response)
        return {
            **self.low.summary(),
            "relative_radius_max": float(np.max(rel)),
            "relative_radius_at_f1": float(rel[0]),
        }


def plant_set(
    plant: Frd,
    second: Frd | None = None,
    options: UncertaintyOptions | None = None,
    low_options: LowFrequencyOptions | None = None,
) -> PlantSet:
    """:class:`PlantSet` of a measured FRF (``second``: the FRF at half the amplitude, optional;
    the reported low-frequency estimate is then fitted to ``2 P - P2``)."""
    r = plant_radius(plant, second, options)
    # a bias falling like 1/A, with the second FRF at half the amplitude, is gone in 2 P - P2
    est = None if second is None else 2.0 * plant.response - np.asarray(second.response)
    return PlantSet(plant, r, fit_low_frequency(plant, r, low_options, est))
