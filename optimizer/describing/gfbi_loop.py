"""Frequency-domain prediction of GFBI loops from the plant FRF, vectorised over candidates.

For a batch of :class:`~optimizer.families.gfbi.GfbiFamily` candidates on a measured plant FRF:
the GFORE HOSIDFs in closed form, the harmonic sensitivities and pseudo-sensitivity of the
generalised loop (:func:`optimizer.describing.pseudo_sensitivity.loop_sensitivities`), the
resets per period of the predicted error (seed 002 §4-1-2) and the seed's bisection of the
phase-shift frequency ``fc`` with bound expansion (§4-1-3).

Harmonic grid: the input frequencies ``f`` (Hz) are chosen by the caller; the plant is
interpolated linearly on its own grid at ``n f`` and set to 0 where ``n f`` leaves the measured
range or passes the Nyquist frequency — such a harmonic cannot be sampled by the drive, so it
adds nothing to the error (seed §4-1-3: as many harmonics as fit below ``f_N``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from optimizer.describing.hosidf import gfore_hosidf
from optimizer.describing.pseudo_sensitivity import (
    count_zero_crossings,
    error_waveform,
    harmonic_grid,
    loop_sensitivities,
    pseudo_sensitivity,
)
from optimizer.families.gfbi import GfbiFamily
from optimizer.frf_data import Frd

#: phases per period for the zero-crossing count and the peak search (Newton-refined): 8x the
#: highest harmonic kept (n_max = 15); the peak is within 0.13 % of 4096 phases on random wb-ref
#: candidates at 1/20 of the time (measured)
N_PHASE = 256


def plant_at_harmonics(plant: Frd, f_hz: np.ndarray, n_max: int, fs: float) -> np.ndarray:
    """``P(j n w)`` ``(n_max, n_w)`` by linear interpolation in the FRF grid; 0 outside the
    measured range and at or above ``fs / 2`` (see the module docstring)."""
    grid = harmonic_grid(2 * np.pi * np.asarray(f_hz, float), n_max) / (2 * np.pi)
    f = plant.frequencies_hz
    inside = (grid >= f[0]) & (grid <= f[-1]) & (grid < fs / 2.0)
    out = np.zeros(grid.shape, dtype=complex)
    out[inside] = plant.interpolate(np.sort(grid[inside])).response[
        np.argsort(np.argsort(grid[inside]))
    ]
    return out


@dataclass
class GfbiLoop:
    """The plant FRF on the harmonic grid of ``f_hz`` (Hz), ready for batches of candidates.

    ``n_max``: harmonics kept (odd ones matter; 15 is within 0.1 dB of 31 on wb-ref).
    """

    family: GfbiFamily
    plant: Frd
    f_hz: np.ndarray
    n_max: int = 15
    plant_h: np.ndarray = field(init=False, repr=False)
    grid_hz: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.f_hz = np.asarray(self.f_hz, float)
        if self.f_hz.ndim != 1 or np.any(self.f_hz <= 0) or np.any(np.diff(self.f_hz) <= 0):
            raise ValueError("f_hz: expected increasing input frequencies > 0 Hz")
        if self.f_hz[-1] >= self.family.fs / 2:
            raise ValueError(f"f_hz: must stay below fs/2 = {self.family.fs / 2} Hz")
        self.plant_h = plant_at_harmonics(self.plant, self.f_hz, self.n_max, self.family.fs)
        self.grid_hz = harmonic_grid(2 * np.pi * self.f_hz, self.n_max) / (2 * np.pi)

    def sensitivities(self, theta: np.ndarray) -> np.ndarray:
        """``S_n`` ``(n, n_max, n_w)`` of candidates ``theta (n, d)``."""
        p = self.family.parts_response(theta, self.grid_hz)
        h = gfore_hosidf(p["omega_r"], p["gamma"], 2 * np.pi * self.f_hz, self.n_max)
        return loop_sensitivities(h, p["r_bl"], self.plant_h, p["post"], 1.0, p["par"])

    def sidf_loop(self, theta: np.ndarray) -> np.ndarray:
        """Open loop with the SIDF, ``P (C_post H_1 + C_par)`` ``(n, n_w)`` at ``f_hz``."""
        p = self.family.parts_response(theta, self.f_hz)
        h1 = gfore_hosidf(p["omega_r"], p["gamma"], 2 * np.pi * self.f_hz, 1)[:, 0]
        return self.plant_h[0] * (p["post"] * h1 + p["par"])

    def pseudo_sensitivity(self, theta: np.ndarray) -> np.ndarray:
        """``S_inf`` ``(n, n_w)`` (error amplitude per unit reference amplitude)."""
        return pseudo_sensitivity(self.sensitivities(theta), N_PHASE)

    def resets(self, theta: np.ndarray) -> np.ndarray:
        """``N_r(f)`` ``(n, n_w)``: zero crossings per period of the predicted error."""
        return resets_of(self.sensitivities(theta))


def resets_of(s_n: np.ndarray) -> np.ndarray:
    """Zero crossings per period of the error predicted by ``s_n (..., n_max, n_w)``."""
    return count_zero_crossings(error_waveform(s_n, N_PHASE))


def max_resets(loop: GfbiLoop, theta: np.ndarray, f_skip_hz: float) -> np.ndarray:
    """``M_r* = max N_r(f)`` over ``f_skip_hz <= f`` of the loop's grid (seed eq. 4-7), ``(n,)``."""
    keep = loop.f_hz >= f_skip_hz
    if not np.any(keep):
        raise ValueError(f"f_skip_hz: {f_skip_hz} Hz is above the loop's grid")
    return np.max(loop.resets(theta)[:, keep], axis=1)


@dataclass(frozen=True)
class FcSearch:
    """Settings of the ``fc`` bisection (seed §4-1-3): start bounds (Hz), expansion factor
    ``f_exp`` and count ``n_exp`` (eqs. 4-9, 4-10), relative tolerance of the result. The
    midpoint is geometric (the seed's is arithmetic): ``fc`` spans decades."""

    fc_lb_hz: float = 20.0
    fc_ub_hz: float = 200.0
    f_exp: float = 2.0
    n_exp: int = 5
    rel_tol: float = 0.02


def tune_fc(
    loop: GfbiLoop, theta: np.ndarray, f_skip_hz: float, search: FcSearch | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The smallest ``fc`` with ``M_r*(fc) = 2`` per candidate, by bisection with bound
    expansion, all candidates at once. Returns ``(theta with fc set, assumption_2_holds)``:
    the flag is False where no upper bound with two resets was found after ``n_exp``
    expansions (the seed then continues with the highest bound; so do we).
    """
    s = search or FcSearch()
    fam = loop.family
    t = fam.validate_theta(theta)
    n = t.shape[0]
    lo_box, hi_box = fam.lower[fam.i_fc], fam.upper[fam.i_fc]
    lb = np.full(n, np.clip(s.fc_lb_hz, lo_box, hi_box))
    ub = np.full(n, np.clip(s.fc_ub_hz, lo_box, hi_box))

    def two(fc: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return max_resets(loop, fam.with_fc(t[rows], fc), f_skip_hz) == 2

    every = np.arange(n)
    lb_ok = ~two(lb, every)  # want M_r*(lb) != 2
    ub_ok = two(ub, every)  # want M_r*(ub) == 2
    for _ in range(s.n_exp):
        bad_lb = np.flatnonzero(~lb_ok & (lb > lo_box))
        bad_ub = np.flatnonzero(~ub_ok & lb_ok & (ub < hi_box))
        if bad_lb.size == 0 and bad_ub.size == 0:
            break
        # eq. 4-10: the violating bound is a valid other bound
        ub[bad_lb], ub_ok[bad_lb] = lb[bad_lb], True
        lb[bad_lb] = np.maximum(lb[bad_lb] / s.f_exp, lo_box)
        lb[bad_ub], lb_ok[bad_ub] = ub[bad_ub], True
        ub[bad_ub] = np.minimum(ub[bad_ub] * s.f_exp, hi_box)
        if bad_lb.size:
            lb_ok[bad_lb] = ~two(lb[bad_lb], bad_lb)
        if bad_ub.size:
            ub_ok[bad_ub] = two(ub[bad_ub], bad_ub)
    # no lower bound with != 2 resets: assumption 2 holds all the way down, take the lowest
    fc = np.where(lb_ok, ub, lb)
    active = np.flatnonzero(lb_ok & ub_ok)
    while active.size:
        mid = np.sqrt(lb[active] * ub[active])
        ok = two(mid, active)
        ub[active[ok]] = mid[ok]
        lb[active[~ok]] = mid[~ok]
        active = active[ub[active] / lb[active] > 1.0 + s.rel_tol]
    fc = np.where(lb_ok & ub_ok, ub, fc)
    # no upper bound found: continue with the highest (assumption 2 does not hold)
    fc = np.where(ub_ok, fc, ub)
    return fam.with_fc(t, fc), ub_ok
