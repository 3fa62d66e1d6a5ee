"""``S_fb`` of a CgLp loop (:class:`~optimizer.families.cglp.CglpFamily`) on the plant FRF.

Two predictions, vectorised over candidates and every FRF line:

* SIDF (as seed 004): ``S_1 = 1 / (1 + P (C_post H_1 + C_par))``;
* pseudo-sensitivity (seed 002 §2-2-2): the harmonics ``n >= 3`` of the reset element pass the
  base linear loop, and ``S_inf(f) = max_t |e(t)|`` per unit reference amplitude
  (:func:`optimizer.describing.pseudo_sensitivity.loop_sensitivities`), so it sees the
  harmonics the SIDF drops.

With feedforward the loop is driven by ``(1 - P C_ff) r`` instead of ``r``, so
``|S_fb&ff| = |S_fb| |1 - P C_ff|`` with either prediction. A family without reset gives the
exact LTI ``S = 1/(1 + P C)`` from both. Frequencies in Hz on the plant's grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from optimizer.describing.gfbi_loop import N_PHASE
from optimizer.describing.pseudo_sensitivity import (
    harmonic_grid,
    loop_sensitivities,
    pseudo_sensitivity,
)
from optimizer.families.cglp import CglpFamily
from optimizer.frf_data import Frd

__all__ = ["CglpLoop"]


def plant_on_harmonics(plant: Frd, f_hz: np.ndarray, n_max: int, fs: float) -> np.ndarray:
    """``P(j n w)`` ``(n_max, n_f)``, linear interpolation in the FRF; 0 outside the measured
    range and at or above ``fs/2`` (a harmonic the drive cannot sample adds no error). The
    harmonics of FRF lines coincide where lines are integer multiples of one base frequency
    (a multisine grid), so each distinct frequency is interpolated once."""
    grid = harmonic_grid(2 * np.pi * np.asarray(f_hz, float), n_max) / (2 * np.pi)
    f = plant.frequencies_hz
    inside = (grid >= f[0]) & (grid <= f[-1]) & (grid < fs / 2.0)
    out = np.zeros(grid.shape, dtype=complex)
    uniq, inv = np.unique(grid[inside], return_inverse=True)
    out[inside] = plant.interpolate(uniq).response[inv]
    return out


@dataclass
class CglpLoop:
    """The plant FRF on its own lines and their harmonics, for batches of candidates;
    ``n_max`` harmonics (15: as the GFBI loop)."""

    family: CglpFamily
    plant: Frd
    n_max: int = 15
    plant_h: np.ndarray = field(init=False, repr=False)
    grid_hz: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        f = self.plant.frequencies_hz
        self.f_hz = f[f < self.family.fs / 2]
        self.p = self.plant.response[: self.f_hz.size]
        self.plant_h = plant_on_harmonics(self.plant, self.f_hz, self.n_max, self.family.fs)
        self.grid_hz = harmonic_grid(2 * np.pi * self.f_hz, self.n_max) / (2 * np.pi)

    def s_sidf(self, theta: np.ndarray) -> np.ndarray:
        """``S_1`` (complex, ``(n, n_f)``)."""
        c = self.family.describing_response(theta, self.f_hz)
        return 1.0 / (1.0 + self.p * c)

    def s_pseudo(self, theta: np.ndarray) -> np.ndarray:
        """``S_inf`` (magnitude, ``(n, n_f)``); the exact ``|S|`` without reset."""
        if not self.family.reset:
            return np.abs(self.s_sidf(theta))
        parts = self.family.parts_response(theta, self.grid_hz)
        h = self.family.hosidf(theta, 2 * np.pi * self.f_hz, self.n_max)
        s_n = loop_sensitivities(h, parts["r_bl"], self.plant_h, parts["post"], 1.0, parts["par"])
        return pseudo_sensitivity(s_n, N_PHASE)

    def s_fb(self, theta: np.ndarray, model: str) -> np.ndarray:
        """``|S_fb|`` ``(n, n_f)`` from ``model`` = ``"sidf"`` or ``"hosidf"``."""
        if model == "sidf":
            return np.abs(self.s_sidf(theta))
        if model == "hosidf":
            return self.s_pseudo(theta)
        raise ValueError(f"sensitivity: 'sidf' or 'hosidf', got {model!r}")

    def base_loop(self, theta: np.ndarray) -> Frd:
        """``P C_bl`` on the grid (the base linear loop the Nyquist test checks)."""
        return Frd(self.f_hz, self.p[None, :] * self.family.frequency_response(theta, self.f_hz))
