"""What the plant does below the lowest measured FRF line, from the lowest lines themselves.

Below ``f_1`` nothing is measured, so a certificate needs a model there. The one used here is the
rigid body with a spring and a damper to the frame, the physics of a motion stage's low end,

    ``P(j w) = (1 + eps) / (k + j c w - m w^2)``,  ``m > 0``, ``c >= 0``, ``k >= 0``,
    ``|eps| <= w tau_max + model_floor``  (delay / unmodelled dynamics),

with ``(m, c, k)`` not assumed but bounded by the data: every parameter set whose response lies in
every measured line's uncertainty disk (centre ``P_i``, radius ``r_i``, see
:mod:`optimizer.feasibility.uncertainty`) over the fit band ``[f_1, fit_ratio f_1]`` is kept.
``1/P`` is affine in ``(m, c, k)``: ``Re 1/P = k - m w^2``, ``Im 1/P = c w``, so with each disk
mapped to ``1/P`` (inversion of a disk: radius ``r / (|P| (|P| - r))``) and replaced by its
enclosing square, the consistent set is a polytope; its bounding box ``[m], [c], [k]`` comes from
a closed form (``c``) and four small linear programmes (``m``, ``k``).

The integrator count is a result, not an input: the least-squares estimate on the fit band says
spring (no integrator), damper (one integrator and a pole at ``c / m``) or free mass (two), and
is reported. The data bounds ``c`` and ``k`` from above only (friction at the lowest lines
looks like extra damping, so a lower bound from the data can exclude the true damper); the
certificate (:func:`low_end_sensitivity`) covers every plant of the box ``[m_lo, m_hi] x
[0, c_hi] x [0, k_hi]``, so it does not rely on the count; the nominal Nyquist curve below
``f_1`` (:func:`nominal_response`) uses the estimate clipped into the box, and its type.

Robust test below ``f_1``: for fixed ``w`` the set of ``1/P`` is (inside) the rectangle
``R(w) = [k_lo - m_hi w^2, k_hi - m_lo w^2] x [c_lo w, c_hi w]``, grown by ``eps |1/P|``. The
closed loop has a pole at ``j w`` for some plant of the box iff ``1/P = -C(j w)`` lies in ``R``,
and ``|S| = |1/P| / |1/P + C|``, so the worst ``|S|`` over the box is the maximum of that ratio
over ``R``: on its boundary (a ratio of two quadratics along each edge, whose stationary points
solve a quadratic) unless ``-C`` is inside (``inf``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.optimize import linprog

from optimizer.feasibility.compiled_check import low_end_worst
from optimizer.frf_data import Frd, FrdError
from optimizer.kernel_arrays import kernel_array


@dataclass(frozen=True)
class LowFrequencyOptions:
    """fit_ratio: the fit band is ``[f_1, fit_ratio f_1]`` (the lowest 0.6 decade: further up
    the ``w tau_max`` allowance grows and the frame mode at ~25 Hz is not in the model);
    tau_max_s: largest loop delay (s) the model allows (ZOH + computation delay 150 us and the
    current loop 53 us at 10 kHz: 250 us);
    model_floor: relative error of the model class itself below ``f_1`` (frame, stack);
    decades / per_decade: the grid below ``f_1`` on which the robust test and the nominal
    Nyquist curve are evaluated (5 decades, 50 points per decade: steps of 4.7 %)."""

    fit_ratio: float = 4.0
    tau_max_s: float = 2.5e-4
    model_floor: float = 0.02
    model_growth: float = 2.0
    decades: float = 5.0
    per_decade: int = 50

    def __post_init__(self) -> None:
        if not (np.isfinite(self.fit_ratio) and self.fit_ratio > 1.0):
            raise FrdError("fit_ratio", f"must be finite and > 1, got {self.fit_ratio}")
        for name in ("tau_max_s", "model_floor"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise FrdError(name, f"must be finite and >= 0, got {v}")
        if not (np.isfinite(self.decades) and self.decades > 0):
            raise FrdError("decades", f"must be finite and > 0, got {self.decades}")
        if self.per_decade < 2:
            raise FrdError("per_decade", f"must be >= 2, got {self.per_decade}")


@dataclass(frozen=True)
class LowFrequencyModel:
    """Bounds on the rigid-body model below ``f1_hz`` consistent with the lowest lines.

    mass_kg, damping_n_s_per_m, stiffness_n_per_m: ``(lo, hi)`` intervals; estimate: the least
    squares ``(m, c, k)`` on the fit band (``c w_1`` or ``k`` below ``model_floor m w_1^2``
    counted as 0), reported; fit_band_hz: the
    lines used; consistent: some ``(m, c, k) >= 0`` fits every disk (else nothing below ``f_1``
    is certified, ``reason`` says why); options: what the bounds were built with.
    """

    f1_hz: float
    mass_kg: tuple[float, float]
    damping_n_s_per_m: tuple[float, float]
    stiffness_n_per_m: tuple[float, float]
    estimate: tuple[float, float, float]
    fit_band_hz: tuple[float, float]
    consistent: bool
    reason: str
    options: LowFrequencyOptions

    # cached: the certificate reads both for every candidate it checks
    @cached_property
    def integrators(self) -> int:
        """Pure integrators of the nominal plant: 0 spring, 1 damper, 2 free mass."""
        _, c, k = self.nominal
        return 0 if k > 0 else (1 if c > 0 else 2)

    @cached_property
    def nominal(self) -> tuple[float, float, float]:
        """``(m, c, k)`` of the nominal plant: the estimate clipped into the box (a member)."""
        bounds = (self.mass_kg, self.damping_n_s_per_m, self.stiffness_n_per_m)
        return tuple(
            float(np.clip(e, lo, hi)) for e, (lo, hi) in zip(self.estimate, bounds, strict=True)
        )

    def plant_type(self) -> str:
        """What the data says about the low end (for reports): the estimate's type, and the
        largest damper and spring the certified box allows."""
        if not self.consistent:
            return f"undetermined: {self.reason}"
        m, c, k = self.estimate
        c_hi, k_hi = self.damping_n_s_per_m[1], self.stiffness_n_per_m[1]
        box = f"box: damper <= {c_hi:.3g} N s/m, spring <= {k_hi:.3g} N/m"
        if k > 0:
            return f"no integrator: spring {k:.3g} N/m ({box})"
        if c > 0:
            return f"1 integrator + pole at {c / m / (2 * np.pi):.3g} Hz ({box})"
        return f"2 integrators ({box})"

    def summary(self) -> dict:
        m, c, k = self.estimate
        return {
            "plant_type": self.plant_type(),
            "integrators_nominal": self.integrators,
            "mass_kg": list(self.mass_kg),
            "damping_n_s_per_m": list(self.damping_n_s_per_m),
            "stiffness_n_per_m": list(self.stiffness_n_per_m),
            "estimate": {"mass_kg": m, "damping_n_s_per_m": c, "stiffness_n_per_m": k,
                         "pole_hz": c / m / (2 * np.pi)},
            "fit_band_hz": list(self.fit_band_hz),
        }  # fmt: skip


def low_grid(f1_hz: float, options: LowFrequencyOptions | None = None) -> np.ndarray:
    """Log grid (Hz) strictly below ``f1_hz``: ``decades`` decades, ``per_decade`` points."""
    opt = options or LowFrequencyOptions()
    n = int(round(opt.decades * opt.per_decade))
    return f1_hz * np.logspace(-opt.decades, 0.0, n + 1)[:-1]


def fit_low_frequency(
    plant: Frd,
    radius: np.ndarray,
    options: LowFrequencyOptions | None = None,
    estimate_from: np.ndarray | None = None,
) -> LowFrequencyModel:
    """Bound ``(m, c, k)`` from the lines in the fit band (see the module docstring).

    plant: measured ``P`` (m/N), ``(n_freq,)``; radius: its uncertainty radius per line (m/N),
    ``(n_freq,)``; estimate_from: the response (m/N, on the plant's grid) the reported
    least-squares estimate is fitted to (default ``plant``; e.g. the FRF extrapolated to
    infinite amplitude, whose friction bias is smaller).
    """
    opt = options or LowFrequencyOptions()
    f = plant.frequencies_hz
    p = np.asarray(plant.response)
    if p.ndim != 1:
        raise FrdError("plant.response", f"expected one FRF (n_freq,), got {p.shape}")
    r = np.broadcast_to(np.asarray(radius, float), p.shape)
    f1 = float(f[0])
    sel = f <= opt.fit_ratio * f1 * (1 + 1e-12)
    w = 2 * np.pi * f[sel]
    mag = np.abs(p[sel])
    band = (f1, float(f[sel][-1]))
    fail = dict(f1_hz=f1, fit_band_hz=band, options=opt, estimate=(np.nan,) * 3)
    rs = r[sel]
    if np.any(rs >= mag):
        return LowFrequencyModel(
            mass_kg=(np.nan, np.nan), damping_n_s_per_m=(np.nan, np.nan),
            stiffness_n_per_m=(np.nan, np.nan), consistent=False,
            reason="an uncertainty disk of the lowest lines contains 0", **fail,
        )  # fmt: skip
    x = 1.0 / p[sel]
    eps = w * opt.tau_max_s + opt.model_floor * (w / w[0]) ** opt.model_growth
    # inversion of the disk, plus the model error, as a half-width of an enclosing square
    rho = rs / (mag * (mag - rs)) + eps * np.abs(x) / np.maximum(1.0 - eps, 1e-9)
    # lower bounds on c and k are not taken from the data: friction at the lowest lines looks
    # like extra damping (on wb-102 the data's lower bound on c exceeded the true 4.4 N s/m),
    # and dropping them only enlarges the box
    c_lo = 0.0
    c_hi = float(np.min((x.imag + rho) / w))
    # Re x in [k - m w^2 - rho, k - m w^2 + rho]: A [m, k] <= b
    a_ub = np.concatenate([np.stack([-(w**2), np.ones_like(w)], 1),
                           np.stack([w**2, -np.ones_like(w)], 1)])  # fmt: skip
    b_ub = np.concatenate([x.real + rho, -(x.real - rho)])
    bounds = [(1e-9, None), (0.0, None)]
    ext = []
    for obj in ([1, 0], [-1, 0], [0, 1], [0, -1]):
        res = linprog(obj, A_ub=a_ub, b_ub=b_ub, bounds=bounds, method="highs")
        ext.append(res.fun * np.sign(sum(obj)) if res.status == 0 else np.nan)
    m_lo, m_hi, _, k_hi = ext
    k_lo = 0.0
    ok = c_lo <= c_hi and np.all(np.isfinite(ext))
    # least squares estimate (reported): Re x = k - m w^2, Im x = c w
    if estimate_from is not None:
        x = 1.0 / np.asarray(estimate_from)[sel]
    a_ls = np.stack([-(w**2), np.ones_like(w)], 1) / np.abs(x)[:, None]
    mk, *_ = np.linalg.lstsq(a_ls, x.real / np.abs(x), rcond=None)
    c_ls = float(np.sum(x.imag * w / np.abs(x) ** 2) / np.sum(w**2 / np.abs(x) ** 2))
    # a term below the model floor at f_1 is invisible in the data: counted as absent
    line = opt.model_floor * abs(float(mk[0])) * w[0] ** 2
    k_est = float(mk[1]) if mk[1] > line else 0.0
    c_est = c_ls if c_ls * w[0] > line else 0.0
    est = (float(mk[0]), c_est, k_est)
    return LowFrequencyModel(
        f1_hz=f1,
        mass_kg=(float(m_lo), float(m_hi)),
        damping_n_s_per_m=(c_lo, c_hi),
        stiffness_n_per_m=(float(k_lo), float(k_hi)),
        estimate=est,
        fit_band_hz=band,
        consistent=bool(ok),
        reason="" if ok else "no m > 0, c >= 0, k >= 0 fits every disk of the fit band",
        options=opt,
    )


def nominal_response(model: LowFrequencyModel, f_hz: np.ndarray) -> np.ndarray:
    """Response (m/N) of the nominal plant (box centre) at ``f_hz`` (Hz)."""
    m, c, k = model.nominal
    w = 2 * np.pi * np.asarray(f_hz, float)
    return 1.0 / (k + 1j * c * w - m * w**2)


def _edges(re_lo: np.ndarray, re_hi: np.ndarray, im_lo: np.ndarray, im_hi: np.ndarray):
    """The rectangle's four edges at each frequency as ``start + t * direction``, ``t in [0,
    1]``: ``(start, direction)``, each ``(4, 1, n_f)`` (to broadcast over candidates)."""
    corners = np.stack([re_lo + 1j * im_lo, re_hi + 1j * im_lo, re_hi + 1j * im_hi,
                        re_lo + 1j * im_hi])  # fmt: skip
    return corners[:, None, :], (np.roll(corners, -1, axis=0) - corners)[:, None, :]


def _edge_max_ratio(a: np.ndarray, d: np.ndarray, cc: np.ndarray) -> np.ndarray:
    """``max_{t in [0, 1]} |a + t d| / |a + t d + cc|`` elementwise (``inf`` on a zero of the
    denominator)."""
    alpha = np.abs(d) ** 2
    beta = 2 * np.real(a * np.conj(d))
    gamma = np.abs(a) ** 2
    b2 = 2 * np.real((a + cc) * np.conj(d))
    g2 = np.abs(a + cc) ** 2
    qa, qb, qc = alpha * (b2 - beta), 2 * alpha * (g2 - gamma), beta * g2 - b2 * gamma
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = np.sqrt(np.maximum(qb**2 - 4 * qa * qc, 0.0))
        lin = np.where(qb != 0, -qc / np.where(qb != 0, qb, 1.0), 0.0)
        t1 = np.where(np.abs(qa) > 1e-300, (-qb + disc) / (2 * np.where(qa != 0, qa, 1.0)), lin)
        t2 = np.where(np.abs(qa) > 1e-300, (-qb - disc) / (2 * np.where(qa != 0, qa, 1.0)), lin)
    best = np.zeros(np.broadcast_shapes(a.shape, cc.shape))
    for t in (np.zeros_like(alpha), np.ones_like(alpha), t1, t2):
        t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
        x = a + t * d
        den = np.abs(x + cc)
        with np.errstate(divide="ignore", invalid="ignore"):
            best = np.maximum(best, np.where(den > 0, np.abs(x) / den, np.inf))
    return best


def low_end_sensitivity(
    model: LowFrequencyModel, f_hz: np.ndarray, controller: np.ndarray, compiled: bool = True
):
    """Worst ``|S|`` over every plant of the box at each ``f_hz`` below ``f_1``.

    controller: ``C`` (N/m) at ``f_hz``, ``(n, n_low)``. Returns ``(n, n_low)`` (linear, ``inf``
    where some plant of the box puts a closed-loop pole on the axis, and everywhere when the
    model is not consistent with the data). compiled: one compiled pass
    (:func:`~optimizer.feasibility.compiled_check.low_end_worst`); False: the array
    operations, the reference the tests hold it to.
    """
    cc = np.atleast_2d(np.asarray(controller, complex))
    if not model.consistent:
        return np.full(cc.shape, np.inf)
    re_lo, re_hi, im_lo, im_hi = _box(model, 2 * np.pi * np.asarray(f_hz, float))
    if compiled:
        shape = np.broadcast_shapes(cc.shape, np.shape(re_lo))  # as the array operations'
        box = (kernel_array(x, float, shape[1:]) for x in (re_lo, re_hi, im_lo, im_hi))
        return low_end_worst(kernel_array(cc, complex, shape), *box)
    a, d = _edges(re_lo, re_hi, im_lo, im_hi)
    # the four edges at once (one set of array operations, not four: the tuner checks one
    # candidate at a time, where numpy's per-call cost is most of the work)
    worst = np.max(_edge_max_ratio(a, d, cc[None]), axis=0)
    inside = (-cc.real >= re_lo) & (-cc.real <= re_hi) & (-cc.imag >= im_lo) & (-cc.imag <= im_hi)
    return np.where(inside, np.inf, worst)


def _edge_min_real(a: np.ndarray, b: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``min_{t in [0, 1]} Re(a / (b + t d))`` elementwise (``-inf`` on a zero of the
    denominator). ``Re(a conj(b + t d)) / |b + t d|^2`` is a ratio of a linear and a quadratic
    in ``t``; its stationary points solve ``beta eps t^2 + 2 alpha eps t - (beta gamma - 2
    alpha delta) = 0``."""
    alpha, beta = np.real(a * np.conj(b)), np.real(a * np.conj(d))
    gamma, delta, eps = np.abs(b) ** 2, np.real(b * np.conj(d)), np.abs(d) ** 2
    qa, qb, qc = beta * eps, 2 * alpha * eps, -(beta * gamma - 2 * alpha * delta)
    with np.errstate(invalid="ignore", divide="ignore"):
        disc = np.sqrt(np.maximum(qb**2 - 4 * qa * qc, 0.0))
        lin = np.where(qb != 0, -qc / np.where(qb != 0, qb, 1.0), 0.0)
        safe = np.where(qa != 0, qa, 1.0)
        t1 = np.where(np.abs(qa) > 1e-300, (-qb + disc) / (2 * safe), lin)
        t2 = np.where(np.abs(qa) > 1e-300, (-qb - disc) / (2 * safe), lin)
    best = np.full(np.broadcast_shapes(a.shape, b.shape, d.shape), np.inf)
    for t in (np.zeros_like(best), np.ones_like(best), t1, t2):
        t = np.clip(np.nan_to_num(t, nan=0.0), 0.0, 1.0)
        z = b + t * d
        with np.errstate(divide="ignore", invalid="ignore"):
            best = np.minimum(best, np.where(z != 0, np.real(a / z), -np.inf))
    return best


def low_end_min_real(
    model: LowFrequencyModel,
    f_hz: np.ndarray,
    controller: np.ndarray,
    numerator: np.ndarray,
    gain_error: float = 0.0,
) -> np.ndarray:
    """``min Re(numerator / (1/P + C))`` over every plant of the box at each ``f_hz`` below
    ``f_1`` (e.g. ``numerator = R C`` gives the least ``Re(R T)``, ``T = P C / (1 + P C)``).

    controller, numerator: ``(n, n_low)``. ``Re(a / (x + C))`` is harmonic in ``x = 1/P``, so
    its minimum over the rectangle of ``1/P`` lies on the boundary (exact edge minima); ``-inf``
    where ``-C`` lies in the rectangle, and everywhere when the model is not consistent.
    gain_error: every plant ``P (1 + delta)`` of the box with real ``|delta| <= gain_error``
    too (the rectangle scaled by ``1 / (1 +- gain_error)``, bounded by a rectangle).
    """
    cc = np.atleast_2d(np.asarray(controller, complex))
    a = np.broadcast_to(np.asarray(numerator, complex), cc.shape)
    if not model.consistent:
        return np.full(cc.shape, -np.inf)
    bounds = _box(model, 2 * np.pi * np.asarray(f_hz, float))
    scales = (1.0 / (1.0 + gain_error), 1.0 / (1.0 - gain_error))
    lows = [np.minimum(b * scales[0], b * scales[1]) for b in bounds[::2]]
    highs = [np.maximum(b * scales[0], b * scales[1]) for b in bounds[1::2]]
    re_lo, re_hi, im_lo, im_hi = lows[0], highs[0], lows[1], highs[1]
    x0, d = _edges(re_lo, re_hi, im_lo, im_hi)
    worst = np.min(_edge_min_real(a[None], x0 + cc[None], d), axis=0)
    inside = (-cc.real >= re_lo) & (-cc.real <= re_hi) & (-cc.imag >= im_lo) & (-cc.imag <= im_hi)
    return np.where(inside, -np.inf, worst)


def _box(model: LowFrequencyModel, w: np.ndarray) -> tuple[np.ndarray, ...]:
    """The rectangle of ``1/P`` at ``w`` (rad/s), grown by the model error:
    ``(re_lo, re_hi, im_lo, im_hi)``."""
    (m_lo, m_hi), (c_lo, c_hi), (k_lo, k_hi) = (
        model.mass_kg, model.damping_n_s_per_m, model.stiffness_n_per_m
    )  # fmt: skip
    re_lo, re_hi = k_lo - m_hi * w**2, k_hi - m_lo * w**2
    im_lo, im_hi = c_lo * w, c_hi * w
    # |eps| <= w tau + floor: the floor stands for unmodelled dynamics above f_1 (frame,
    # stack), whose phase falls like w below them while their gain error stays, and a real
    # plant's response is real at DC; so the imaginary part of the floor falls like w / w_1
    # (without that, a 'plant' with a DC phase error of ~1 deg breaks every integrator's
    # low-end bound, e.g. the HIGS circle test's R ~ 1/(j w))
    opt = model.options
    size = np.hypot(np.maximum(np.abs(re_lo), np.abs(re_hi)), im_hi)
    w1 = 2 * np.pi * model.f1_hz
    grow_re = (w * opt.tau_max_s + opt.model_floor) * size
    grow_im = (w * opt.tau_max_s + opt.model_floor * np.minimum(w / w1, 1.0)) * size
    return re_lo - grow_re, re_hi + grow_re, im_lo - grow_im, im_hi + grow_im


def segment_meets_box(
    model: LowFrequencyModel, f_hz: np.ndarray, start: np.ndarray, end: np.ndarray
) -> np.ndarray:
    """Does the straight segment ``start -> end`` in the ``1/P`` plane (``(n, n_low)`` each)
    meet the rectangle of the box at ``f_hz``? Liang-Barsky clipping; ``True`` everywhere when
    the model is not consistent."""
    a = np.atleast_2d(np.asarray(start, complex))
    b = np.atleast_2d(np.asarray(end, complex))
    if not model.consistent:
        return np.ones(np.broadcast_shapes(a.shape, b.shape), bool)
    re_lo, re_hi, im_lo, im_hi = _box(model, 2 * np.pi * np.asarray(f_hz, float))
    d = b - a
    t0 = np.zeros(np.broadcast_shapes(a.shape, b.shape))
    t1 = np.ones_like(t0)
    meets = np.ones_like(t0, bool)
    for p, q in ((-d.real, a.real - re_lo), (d.real, re_hi - a.real),
                 (-d.imag, a.imag - im_lo), (d.imag, im_hi - a.imag)):  # fmt: skip
        # inside where p t <= q; parallel (p == 0) and outside (q < 0): never
        meets &= ~((p == 0) & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(p != 0, q / np.where(p != 0, p, 1.0), 0.0)
        t0 = np.where(p < 0, np.maximum(t0, r), t0)
        t1 = np.where(p > 0, np.minimum(t1, r), t1)
    return meets & (t0 <= t1)
