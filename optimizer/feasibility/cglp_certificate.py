"""The reset stability certificate (:mod:`optimizer.feasibility.reset_angle`) for CgLp loops.

Same argument and labels as for the GFBI: the base linear loop stable by the Nyquist test, and
the H_beta stability angles ``theta_N`` of :func:`~optimizer.feasibility.reset_angle.
stability_angles` in one open half-plane, evaluated with the continuous reset lag-lead
``(a, b, c, d) = (-w_r, w_r, 1 - w_r/wl_r, w_r/wl_r)`` (its feed-through ``D_R`` enters ``M2``,
``M3`` and ``K``) and the discrete linear parts on the measured plant, continued below the
lowest line as the double integrator. A family without reset is certified by the Nyquist test
alone (an LTI loop).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from optimizer.families.cglp import CglpFamily
from optimizer.feasibility.checkers import Checker, labelled_checker
from optimizer.feasibility.nyquist import nyquist_test
from optimizer.feasibility.reset_angle import (
    ResetAngleOptions,
    ResetCertificate,
    angle_margin,
    angle_verdicts,
    stability_angles,
)
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd

__all__ = ["certify_cglp", "cglp_checker"]


def certify_cglp(
    family: CglpFamily, theta: np.ndarray, plant: Frd, options: ResetAngleOptions | None = None
) -> ResetCertificate:
    """The certificate for ``theta (n, d)`` on the measured ``plant`` (m/N)."""
    opt = options or ResetAngleOptions()
    t = family.validate_theta(theta)
    f = plant.frequencies_hz
    if f[0] <= 0:
        raise ValueError("plant.frequencies_hz: the lowest frequency must be > 0 Hz")
    n = t.shape[0]
    base = Frd(f, plant.response[None, :] * family.frequency_response(t, f))
    nyq = nyquist_test(base, opt.plant_integrators + family.integrators, 0, opt.nyquist)
    if family.reset:
        f_low = f[0] * np.logspace(-opt.low_decades, 0.0, int(20 * opt.low_decades) + 1)[:-1]
        f_all = np.concatenate([f_low, f])
        p_all = np.concatenate([plant.response[0] * (f[0] / f_low) ** 2, plant.response])
        p = family.parts_response(t, f_all)
        wr, c_r, d_r = p["omega_r"][:, None], p["c_r"], p["d_r"]
        r_bl = c_r[:, None] * wr / (2j * np.pi * f_all[None, :] + wr) + d_r[:, None]
        ang = stability_angles(p_all[None, :], p["post"], p["par"], r_bl, d_r, c_r)
        margin = angle_margin(ang)
        ang = ang[:, f_low.size :]
    else:
        ang = np.zeros((n, f.size))
        margin = np.full(n, 180.0)
    status, reasons = angle_verdicts(nyq, margin, ang, opt.min_margin_deg)
    return ResetCertificate(status, margin, reasons, ang)


def cglp_checker(
    df_spec: FeasibilitySpec | None = None, options: ResetAngleOptions | None = None
) -> Checker:
    """:func:`certify_cglp` as a checker (only 'certified' is feasible; ``df_spec`` on the
    SIDF loop as :func:`~optimizer.feasibility.checkers.labelled_checker`)."""

    def certify(plant: Frd, family: CglpFamily, thetas: np.ndarray) -> Any:
        return certify_cglp(family, thetas, plant, options)

    return labelled_checker(certify, df_spec)
