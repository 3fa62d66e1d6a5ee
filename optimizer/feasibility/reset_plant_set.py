"""The reset-loop certificate for every plant the FRF could have come from (issue 15's plant set).

:func:`~optimizer.feasibility.reset_angle.certify_gfbi` tests Beker's H_beta condition on the
measured FRF alone. Here the same condition must hold for every plant of a
:class:`~optimizer.feasibility.uncertainty.PlantSet`: at each measured line every ``P`` in the
disk ``|P - P_i| <= r_i``, below the lowest line every ``P = (1 + eps) / (k + j c w - m w^2)`` of
the low-frequency box (:mod:`optimizer.feasibility.low_frequency`).

**Why a disk test is exact per line.** With ``q = 1/P``, ``A = C_post R_bl C_pre + C_par`` (the
base controller), ``E = R_bl - d``, ``B = C_post c``, ``D = C_par + C_post C_pre d``, the
condition of :mod:`~optimizer.feasibility.reset_angle` for one normal ``(beta, rho)`` is

    Re F > 0,   F = E (beta B P + rho (1 + D P)) / (1 + A P)
                  = rho E + E (beta B + rho (D - A)) w,    w = 1 / (q + A),

a Möbius map of ``q``. A disk of ``P`` not containing 0 is a disk of ``q`` (centre
``conj(P_i) / (|P_i|^2 - r_i^2)``, radius ``r_i / (|P_i|^2 - r_i^2)``); a disk of ``q`` that
does not contain ``-A`` (no plant of the set puts a closed-loop pole on the axis there) maps to
a disk of ``w`` (centre ``conj(z0) / (|z0|^2 - s^2)``, radius ``s / (|z0|^2 - s^2)``,
``z0 = q0 + A``), so ``min Re F = Re(rho E + K w0) - |K| s_w`` with ``K = E (beta B + rho (D -
A))`` in closed form. Below ``f_1`` the rectangle of ``q`` of the box, grown by the model error
``|eps| <= w tau_max + model_floor``, is enclosed in a disk (conservative).

``min Re F`` is concave in ``(beta, rho)``, so the admissible normals form one arc; it is
searched on a grid of ``grid_deg`` steps over ``(0, 180)`` degrees and ``margin_deg`` is the
width the grid shows (passing points minus one, times the step): a lower bound, and a normal that
passes is a certificate for every plant of the set (on the grid of lines). The base linear loop
must be stable for every plant of the set too (the LTI certificate with stability only,
:func:`~optimizer.feasibility.checkers.check_family`).

The certificate first runs the measured-FRF test (a necessary condition: the measured plant is
in the set) and only then the set's, so the labels stay those of
:mod:`~optimizer.feasibility.reset_angle`: ``rejected`` (base loop unstable on the measured FRF),
``uncertified`` (any test fails for some plant of the set), ``certified``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from optimizer.families.gfbi import GfbiFamily, gfore_discrete
from optimizer.feasibility.checkers import Checker, check_family, labelled_checker
from optimizer.feasibility.low_frequency import low_grid
from optimizer.feasibility.reset_angle import (
    CERTIFIED,
    UNCERTIFIED,
    ResetAngleOptions,
    ResetCertificate,
    certify_gfbi,
)
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.feasibility.uncertainty import PlantSet
from optimizer.frf_data import Frd

__all__ = [
    "inverse_plant_disks",
    "normal_terms",
    "robust_angle_margin",
    "certify_gfbi_set",
    "reset_set_checker",
]

#: normals tested per degree of (0, 180): 1-degree steps
GRID_DEG = 1.0


@dataclass(frozen=True)
class InverseDisks:
    """Disks of ``q = 1/P`` (1/(m/N) = N/m) enclosing the plant set: ``f_hz (n_f,)``, centres and
    radii ``(n_f,)``; ``finite`` False where the set's ``P`` is unbounded (no disk of ``q``
    excludes 0: then nothing is certified)."""

    f_hz: np.ndarray
    centre: np.ndarray
    radius: np.ndarray
    finite: bool


def inverse_plant_disks(plants: PlantSet) -> InverseDisks:
    """Disks of ``1/P`` for every plant of ``plants``: below ``f_1`` on the low-frequency grid
    (the box's rectangle grown by the model error, enclosed), then at every measured line."""
    p = np.asarray(plants.plant.response)
    r = np.asarray(plants.radius, float)
    f = plants.plant.frequencies_hz
    low = plants.low
    fl = low_grid(float(f[0]), low.options)
    den = np.abs(p) ** 2 - r**2
    ok = bool(np.all(den > 0)) and low.consistent
    qc = np.conj(p) / np.where(den > 0, den, 1.0)
    qr = r / np.where(den > 0, den, 1.0)
    if not low.consistent:
        return InverseDisks(np.r_[fl, f], np.r_[np.zeros(fl.size), qc],
                            np.r_[np.full(fl.size, np.inf), qr], False)  # fmt: skip
    w = 2 * np.pi * fl
    (m_lo, m_hi), (c_lo, c_hi), (k_lo, k_hi) = (
        low.mass_kg, low.damping_n_s_per_m, low.stiffness_n_per_m
    )  # fmt: skip
    re_lo, re_hi = k_lo - m_hi * w**2, k_hi - m_lo * w**2
    im_lo, im_hi = c_lo * w, c_hi * w
    centre = 0.5 * (re_lo + re_hi) + 0.5j * (im_lo + im_hi)
    half = 0.5 * np.hypot(re_hi - re_lo, im_hi - im_lo)
    # P = (1 + eps) / q  <=>  1/P = q / (1 + eps): |q/(1+eps) - q| <= |q| e / (1 - e)
    e = w * low.options.tau_max_s + low.options.model_floor
    grow = (np.abs(centre) + half) * e / np.maximum(1.0 - e, 1e-9)
    return InverseDisks(np.r_[fl, f], np.r_[centre, qc], np.r_[half + grow, qr], ok)


@dataclass(frozen=True)
class NormalTerms:
    """``min Re F`` over the disks for a normal ``(beta, rho)`` is
    ``beta x + rho y - s_w sqrt(beta^2 uu + 2 beta rho uv + rho^2 vv)``: the terms ``(n, n_f)``
    (``blocked (n,)``: some plant of the set puts ``-A`` in a disk, a closed-loop pole on the
    axis)."""

    x: np.ndarray
    y: np.ndarray
    s_w: np.ndarray
    uu: np.ndarray
    uv: np.ndarray
    vv: np.ndarray
    blocked: np.ndarray

    def worst(self, beta: float, rho: float) -> np.ndarray:
        """``min Re F`` ``(n, n_f)`` over the disks for the normal ``(beta, rho)``."""
        q = beta * beta * self.uu + 2 * beta * rho * self.uv + rho * rho * self.vv
        return beta * self.x + rho * self.y - self.s_w * np.sqrt(np.maximum(q, 0.0))


def normal_terms(
    q0: np.ndarray,
    q_r: np.ndarray,
    post: np.ndarray,
    par: np.ndarray,
    r_bl: np.ndarray,
    d_r: np.ndarray,
    c_r: np.ndarray,
) -> NormalTerms:
    """The terms of ``min Re F`` (module docstring): q0, q_r ``(n_f,)`` disks of ``1/P``;
    post, par, r_bl ``(n, n_f)`` FRFs (``C_pre = 1``); d_r, c_r ``(n,)`` the reset element's
    feedthrough and output coefficient."""
    d = np.asarray(d_r, float)[:, None]
    c = np.asarray(c_r, float)[:, None]
    a = post * r_bl + par
    e = r_bl - d
    b = post * c
    dd = par + post * d
    z0 = q0[None, :] + a
    gap = np.abs(z0) ** 2 - q_r[None, :] ** 2
    blocked = np.any(~(gap > 0) | ~np.isfinite(q_r)[None, :], axis=1)
    safe = np.where(gap > 0, gap, 1.0)
    w0 = np.conj(z0) / safe
    s_w = np.broadcast_to(np.where(np.isfinite(q_r), q_r, 0.0)[None, :], safe.shape) / safe
    # F = beta (U w) + rho (E + V w), w in the disk (w0, s_w)
    u = e * b
    v = e * (dd - a)
    return NormalTerms(np.real(u * w0), np.real(e + v * w0), s_w, np.abs(u) ** 2,
                       np.real(u * np.conj(v)), np.abs(v) ** 2, blocked)  # fmt: skip


def robust_angle_margin(
    q0: np.ndarray,
    q_r: np.ndarray,
    post: np.ndarray,
    par: np.ndarray,
    r_bl: np.ndarray,
    d_r: np.ndarray,
    c_r: np.ndarray,
    grid_deg: float = GRID_DEG,
) -> np.ndarray:
    """Width (deg, grid lower bound; -1 = none) of the normals ``(beta, rho)`` for which
    ``min Re F > 0`` at every frequency for every ``q`` in the disks (arguments as
    :func:`normal_terms`). Returns ``(n,)``."""
    terms = normal_terms(q0, q_r, post, par, r_bl, d_r, c_r)
    phi = np.radians(np.arange(grid_deg, 180.0, grid_deg))
    n_pass = np.zeros(post.shape[0], int)
    for beta, rho in zip(np.cos(phi), np.sin(phi), strict=True):
        n_pass += np.all(terms.worst(beta, rho) > 0, axis=1)
    out = np.where(n_pass > 0, (n_pass - 1) * grid_deg, -1.0)
    return np.where(terms.blocked, -1.0, out)


def certify_gfbi_set(
    family: GfbiFamily,
    theta: np.ndarray,
    plants: PlantSet,
    options: ResetAngleOptions | None = None,
) -> ResetCertificate:
    """The reset certificate of ``theta (n, d)`` for every plant of ``plants`` (module
    docstring). ``margin_deg`` is the set's arc width for candidates the measured-FRF test
    certifies, that test's margin for the others; ``theta_n_deg`` is the measured FRF's."""
    opt = options or ResetAngleOptions()
    nominal = certify_gfbi(family, theta, plants.plant, opt, plants.low)
    status = nominal.status.astype(object).copy()
    margin = nominal.margin_deg.copy()
    reasons = [list(r) for r in nominal.reasons]
    idx = np.flatnonzero(nominal.status == CERTIFIED)
    if idx.size:
        t = family.validate_theta(theta)[idx]
        base = check_family(plants.plant, family, t, FeasibilitySpec(modulus_margin_db=None),
                            plants)  # fmt: skip
        disks = inverse_plant_disks(plants)
        p = family.parts_response(t, disks.f_hz)
        wr = p["omega_r"]
        if opt.reset_model == "discrete":
            _, _, c_r, d_r = gfore_discrete(wr, family.fs)
            r_bl = p["r_bl"]
        else:
            c_r, d_r = np.ones(idx.size), np.zeros(idx.size)
            r_bl = wr[:, None] / (2j * np.pi * disks.f_hz[None, :] + wr[:, None])
        if disks.finite:
            m = robust_angle_margin(disks.centre, disks.radius, p["post"], p["par"], r_bl, d_r,
                                    c_r)  # fmt: skip
        else:
            m = np.full(idx.size, -1.0)
        for j, i in enumerate(idx):
            margin[i] = m[j]
            if not base.feasible[j]:
                status[i] = UNCERTIFIED
                reasons[i].append(
                    "base linear loop, plant set: " + "; ".join(base.reasons[j] or ["unstable"])
                )
            if m[j] < opt.min_margin_deg:
                status[i] = UNCERTIFIED
                why = "" if disks.finite else " (the plant set is unbounded below f_1)"
                reasons[i].append(
                    f"stability angle, plant set: margin {m[j]:.1f} deg < "
                    f"{opt.min_margin_deg:g}{why}"
                )
    return ResetCertificate(status.astype(str), margin, reasons, nominal.theta_n_deg)


def reset_set_checker(
    plants: PlantSet, df_spec: FeasibilitySpec | None = None,
    options: ResetAngleOptions | None = None,
) -> Checker:  # fmt: skip
    """:func:`certify_gfbi_set` on ``plants`` as a :data:`~optimizer.feasibility.checkers.Checker`
    (the job's certificate: the checker's ``plant`` argument must be the set's measured FRF)."""

    def certify(plant: Frd, family: Any, thetas: np.ndarray) -> Any:
        if plant is not plants.plant and not np.array_equal(plant.response, plants.plant.response):
            raise ValueError("plant: the reset certificate's plant set is of another FRF")
        return certify_gfbi_set(family, thetas, plants, options)

    return labelled_checker(certify, df_spec)
