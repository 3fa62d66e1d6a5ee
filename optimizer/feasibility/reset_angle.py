"""FRF stability certificate of reset control loops with one reset state (DESIGN.md §5.2).

Loop (generalised form, seed 002 Fig. 3-5): ``u = C_post R(C_pre e) + C_par e``, ``e = -P u``,
``R`` a first-order reset element with base system ``(a, b, c, d)`` (discrete, at the axis rate)
and reset ``x <- gamma x``, ``|gamma| <= 1``, when its input crosses zero.

**Argument (Beker's H_beta condition on FRFs).** Inject ``q`` into the reset state's update. With
``g = 1/(z - a)`` and ``K = 1 + P C_par + P C_post C_pre d``, eliminating the loop gives the
transfer to the reset state ``T_x = g K / M1`` and to the error ``T_e = -P C_post c g / M1``,
``M1 = 1 + P (C_post R_bl C_pre + C_par)`` (the base linear loop's return difference). The
H_beta condition asks for ``rho > 0`` and a real ``beta`` with ``H_beta = rho T_x + beta T_e``
strictly positive real and the base linear loop stable; then ``V = x' P x`` with the reset
state entering only through ``rho x_r^2`` on the reset surface ``e = 0`` (the cross term is
``beta e x_r``) decreases along flows and does not grow at a reset because ``gamma^2 <= 1``.
Multiplying by ``b c |M1|^2 > 0`` and using ``g b c = R_bl - d``::

    Re H_beta > 0  <=>  rho Y(w) + beta X(w) > 0,
    X = Re(conj(M1) M2),  M2 = P C_post c (R_bl - d)
    Y = Re(conj(M1) M3),  M3 = K (R_bl - d)

so the vectors ``(X, Y)`` at every frequency must lie in one open half-plane whose normal
``(beta, rho)`` points up: with ``theta_N = atan2(Y, X)`` wrapped to ``[-90, 270)`` degrees, the
arcs ``(theta_N - 90, theta_N + 90)`` of all frequencies and ``(0, 180)`` must intersect.
(DESIGN.md §5.2 words this as "all ``theta_N`` in (-90, 180) or all in (0, 270)"; that union is
not sufficient — angles at -80 and 170 degrees fit it but no half-plane — so the intersection
is what is tested; ``margin_deg`` is its width.)

The continuous-time theorem is applied to the FRFs the drive executes (discrete linear parts,
measured plant) with the continuous GFORE ``(a, b, c, d) = (-w_r, w_r, 1, 0)`` as the reset
element, as seed 002 does for its HOSIDFs (``reset_model="continuous"``, the default). With the
Tustin GFORE itself (``"discrete"``) the test cannot pass: near Nyquist ``g = 1/(z - a)`` is
real and negative, so ``Y < 0`` there for every loop (measured on wb-ref: no random candidate
certified) — a strictly proper discrete ``H_beta`` cannot be positive real at all frequencies.
Below the lowest measured frequency ``f_1`` the plant is continued through the nominal
low-frequency model of issue 15 (:mod:`optimizer.feasibility.low_frequency`: the integrator
count and low pole estimated from the lowest lines — the wb stages have one integrator and a
pole at ~0.5 Hz from the viscous guide friction, not a double integrator), on its grid of
``decades`` below ``f_1``, and the base loop's Nyquist curve continues through it with that
integrator count, as the LTI and HIGS certificates do. Only where no rigid-body model fits the
lowest lines (the low end undetermined) is the plant continued as ``plant_integrators`` pure
integrators (``P(f) = P(f_1) (f_1/f)^n``) over ``low_decades``, the former assumption. For every
plant of the set (the job's certificate) see :mod:`~optimizer.feasibility.reset_plant_set`,
which covers the whole low-frequency box. The certificate is validated in simulation
(:mod:`optimizer.studies.reset_validation`).

Labels: ``certified`` (base loop stable by the Nyquist test and the angle test passes),
``uncertified`` (base loop stable, angle test fails, or the Nyquist test undecidable),
``rejected`` (the base linear loop is unstable by the Nyquist test).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from optimizer.families.gfbi import GfbiFamily, gfore_discrete
from optimizer.feasibility.checkers import Checker, labelled_checker, plant_sets
from optimizer.feasibility.low_frequency import LowFrequencyModel, low_grid, nominal_response
from optimizer.feasibility.nyquist import NyquistOptions, nyquist_test
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.feasibility.uncertainty import plant_set
from optimizer.frf_data import Frd

CERTIFIED, UNCERTIFIED, REJECTED = "certified", "uncertified", "rejected"


@dataclass(frozen=True)
class ResetAngleOptions:
    """plant_integrators, low_decades: poles of ``P`` at ``z = 1`` and the decades of the
    continuation below ``f_1`` used only when the low end is undetermined (module docstring);
    low_per_decade: points per decade of the grid below ``f_1``;
    min_margin_deg: the angle test must leave at least this width of admissible normals;
    reset_model: ``"continuous"`` or ``"discrete"`` GFORE base system (module docstring)."""

    def __post_init__(self) -> None:
        if self.reset_model not in ("continuous", "discrete"):
            raise ValueError(f"reset_model: 'continuous' or 'discrete', got {self.reset_model!r}")

    plant_integrators: int = 2
    low_decades: float = 3.0
    low_per_decade: int = 20
    min_margin_deg: float = 1.0
    reset_model: str = "continuous"
    nyquist: NyquistOptions = field(default_factory=NyquistOptions)


@dataclass(frozen=True)
class ResetCertificate:
    """Per candidate ``(n,)``: ``status`` label, ``margin_deg`` (width of admissible normals,
    negative = none), the failed checks in ``reasons``; ``theta_n_deg (n, n_f)`` on the grid."""

    status: np.ndarray
    margin_deg: np.ndarray
    reasons: list[list[str]]
    theta_n_deg: np.ndarray

    @property
    def certified(self) -> np.ndarray:
        return self.status == CERTIFIED


def stability_angles(
    plant: np.ndarray,
    post: np.ndarray,
    par: np.ndarray,
    r_bl: np.ndarray,
    d_r: np.ndarray,
    c_r: np.ndarray,
    pre: np.ndarray | complex = 1.0,
) -> np.ndarray:
    """``theta_N`` (degrees, in ``[-90, 270)``) from FRFs broadcast to ``(n, n_f)``; ``d_r``,
    ``c_r`` ``(n,)`` are the reset element's feedthrough and output coefficient."""
    d = np.asarray(d_r, float)[:, None]
    c = np.asarray(c_r, float)[:, None]
    m1 = 1.0 + plant * (post * r_bl * pre + par)
    k = 1.0 + plant * par + plant * post * pre * d
    m2 = plant * post * c * (r_bl - d)
    m3 = k * (r_bl - d)
    x = np.real(np.conj(m1) * m2)
    y = np.real(np.conj(m1) * m3)
    ang = np.degrees(np.arctan2(y, x))
    return np.where(ang < -90.0, ang + 360.0, ang)


def angle_margin(theta_n_deg: np.ndarray) -> np.ndarray:
    """Width (deg) of the normals ``(beta, rho)``, ``rho > 0``, that separate every
    ``theta_N`` of a row: ``min(min theta + 90, 180) - max(max theta - 90, 0)``."""
    hi = np.minimum(np.min(theta_n_deg, axis=-1) + 90.0, 180.0)
    lo = np.maximum(np.max(theta_n_deg, axis=-1) - 90.0, 0.0)
    return hi - lo


def low_end(plant: Frd) -> LowFrequencyModel:
    """The low-frequency model of ``plant`` (its plant set's with the default 10 % floor), for
    callers without a plant set; ~50 ms, so build it once per FRF."""
    return plant_set(plant).low


def certify_gfbi(
    family: GfbiFamily,
    theta: np.ndarray,
    plant: Frd,
    options: ResetAngleOptions | None = None,
    low: LowFrequencyModel | None = None,
) -> ResetCertificate:
    """The certificate for ``theta (n, d)`` of a :class:`~optimizer.families.gfbi.GfbiFamily`
    on the measured ``plant`` (m/N); ``low``: the plant's low-frequency model (the plant set's
    ``low``; ``None``: estimated here from ``plant``, :func:`low_end`)."""
    opt = options or ResetAngleOptions()
    t = family.validate_theta(theta)
    f = plant.frequencies_hz
    if f[0] <= 0:
        raise ValueError("plant.frequencies_hz: the lowest frequency must be > 0 Hz")
    n = t.shape[0]
    low = low_end(plant) if low is None else low
    if low.consistent:
        f_low = low_grid(float(f[0]), replace(low.options, per_decade=opt.low_per_decade))
        p_low = nominal_response(low, f_low)
        # the base loop's curve continues below f_1 through the estimated low end
        f_ext = np.concatenate([f_low, f])
        var = (
            None if plant.variance is None
            else np.concatenate([np.zeros(f_low.size), np.broadcast_to(plant.variance, f.shape)])
        )  # fmt: skip
        p_ext = np.concatenate([p_low, plant.response])
        base = Frd(f_ext, p_ext[None, :] * family.frequency_response(t, f_ext), var)
        nyq = nyquist_test(base, low.integrators + family.integrators, 0, opt.nyquist,
                           near_dc=True)  # fmt: skip
    else:
        base = Frd(f, plant.response[None, :] * family.frequency_response(t, f), plant.variance)
        nyq = nyquist_test(base, opt.plant_integrators + family.integrators, 0, opt.nyquist)
        f_low = f[0] * np.logspace(-opt.low_decades, 0.0, int(20 * opt.low_decades) + 1)[:-1]
        p_low = plant.response[0] * (f[0] / f_low) ** opt.plant_integrators
    f_all = np.concatenate([f_low, f])
    p_all = np.concatenate([p_low, plant.response])
    p = family.parts_response(t, f_all)
    wr = p["omega_r"]
    if opt.reset_model == "discrete":
        _, _, c_r, d_r = gfore_discrete(wr, family.fs)
        r_bl = p["r_bl"]
    else:
        c_r, d_r = np.ones(n), np.zeros(n)
        r_bl = wr[:, None] / (2j * np.pi * f_all[None, :] + wr[:, None])
    ang = stability_angles(p_all[None, :], p["post"], p["par"], r_bl, d_r, c_r)
    margin = angle_margin(ang)
    status, reasons = angle_verdicts(nyq, margin, ang, opt.min_margin_deg)
    return ResetCertificate(status, margin, reasons, ang[:, f_low.size :])


def angle_verdicts(
    nyq: Any, margin: np.ndarray, ang: np.ndarray, min_margin_deg: float
) -> tuple[np.ndarray, list[list[str]]]:
    """Status per candidate and its reasons from the base loop's Nyquist verdict ``nyq`` and
    the stability-angle ``margin`` (deg) over ``ang`` ``(n, n_f)`` (deg): rejected when the base
    loop is proven unstable, uncertified when it is undecided or the margin is short."""
    n = margin.size
    status = np.full(n, CERTIFIED, dtype=object)
    reasons: list[list[str]] = [[] for _ in range(n)]
    for i in range(n):
        if not nyq.stable[i]:
            status[i] = UNCERTIFIED if not nyq.decided[i] else REJECTED
            reasons[i].append(f"base linear loop: {nyq.describe(i)}")
        if margin[i] < min_margin_deg:
            if status[i] == CERTIFIED:
                status[i] = UNCERTIFIED
            reasons[i].append(
                f"stability angle: theta_N spans [{np.min(ang[i]):.1f}, {np.max(ang[i]):.1f}] deg,"
                f" margin {margin[i]:.1f} deg < {min_margin_deg:g}"
            )
    return status.astype(str), reasons


def reset_checker(
    df_spec: FeasibilitySpec | None = None, options: ResetAngleOptions | None = None
) -> Checker:
    """The certificate as a :data:`~optimizer.feasibility.checkers.Checker`: only 'certified'
    is feasible; with ``df_spec`` the loop with the SIDF, ``P (C_post H_1 + C_par)``, must also
    meet that LTI robustness spec (a requirement on the prediction, not a guarantee).

    Reasons are prefixed by the status (``"uncertified: stability angle: ..."``) or by
    ``"describing function: "``.
    """

    plants_of = plant_sets(None)  # the low end estimated once per FRF object

    def certify(plant: Frd, family: GfbiFamily, thetas: np.ndarray) -> Any:
        return certify_gfbi(family, thetas, plant, options, plants_of(plant).low)

    return labelled_checker(certify, df_spec)
