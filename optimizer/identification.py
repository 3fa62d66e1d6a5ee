"""The plant identification a tuning job starts from: the FRF request and the rigid-body mass.

A real drive and the simulated stage answer the same :class:`~hal.messages.FrfRequest`: a multisine
at the plant input with a low-bandwidth identification PID closing the loop.
"""

from __future__ import annotations

import numpy as np

from hal.messages import FrfRequest, SafetyLimits
from optimizer.families.pid import PidFamily, textbook_theta
from optimizer.frf_data import Frd

__all__ = ["identification_request", "estimate_mass"]


def identification_request(
    experiment_id: str,
    fs: float,
    f_min_hz: float,
    f_max_hz: float,
    n_lines: int,
    rms_n: float,
    seed: int,
    id_mass_guess_kg: float = 1.5,
    id_crossover_hz: float = 100.0,
    grid: str = "log",
    period_samples: int | None = None,
    periods: int = 6,
    transient_periods: int = 2,
    max_abs_e_m: float = 5e-3,
) -> FrfRequest:
    """The FRF measurement of a tuning job: a multisine of ``rms_n`` N RMS at the plant input,
    1 s periods by default (6, the first 2 dropped), with a textbook PID at ``id_crossover_hz``
    (Hz) for a guessed mass (kg) closing the loop. The amplitude is well above the Coulomb
    friction: at 5 N RMS friction bends the FRF below ~30 Hz by up to 50 % (measured on wb-ref).
    Raises ``ValueError`` naming ``id_crossover_hz``/``id_mass_guess_kg`` when that PID leaves
    the identification box (:data:`~optimizer.families.pid.WIDE_LOWER`..``WIDE_UPPER``)."""
    theta_id = textbook_theta(id_mass_guess_kg, id_crossover_hz)
    try:
        ctrl = PidFamily.wide(fs).to_description(theta_id)
    except ValueError as exc:
        raise ValueError(
            f"id_crossover_hz: {id_crossover_hz:g} Hz for {id_mass_guess_kg:g} kg gives an "
            f"identification PID outside its box ({exc})"
        ) from None
    return FrfRequest(
        experiment_id=experiment_id, controller=ctrl, f_min_hz=f_min_hz, f_max_hz=f_max_hz,
        n_lines=n_lines, grid=grid,
        period_samples=int(round(fs)) if period_samples is None else period_samples,
        periods=periods, transient_periods=transient_periods, rms_n=rms_n, seed=seed,
        limits=SafetyLimits(max_abs_e_m=max_abs_e_m),
    )  # fmt: skip


def estimate_mass(plant: Frd, band_hz: tuple[float, float]) -> float:
    """Rigid-body mass (kg): median of ``1 / (|P| (2 pi f)^2)`` over ``band_hz`` (Hz)."""
    f = plant.frequencies_hz
    sel = (f >= band_hz[0]) & (f <= band_hz[1])
    if not np.any(sel):
        raise ValueError(f"band_hz: {band_hz} misses the FRF grid")
    return float(np.median(1.0 / (np.abs(plant.response[sel]) * (2 * np.pi * f[sel]) ** 2)))
