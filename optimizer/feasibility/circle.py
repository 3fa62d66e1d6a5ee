"""FRF-based stability certificate for a HIGS in the loop (circle criterion, DESIGN.md §5.2).

Loop (controller message layout, ``e = r - y``, negative feedback, ``r = 0``)::

    v = C_pre e,   w = HIGS(v) in the sector [0, k_h v],   u = C_post w + C_par e,   e = -P u

Eliminating ``e = -P C_post w / (1 + P C_par)`` gives ``v = -G w`` with

    ``G = C_pre P C_post / (1 + P C_par)``,

i.e. ``G`` is the loop the HIGS sees written in the negative-feedback convention (the literal
transfer from the HIGS output to its input is ``-G``). For a sector ``[0, k_h]`` element the
circle criterion reads ``1/k_h + Re G(j w) > 0`` for all ``w``, with ``G`` stable.

``G`` here has one pole at ``z = 1``: the integrator ``omega_i / s`` of ``C_post`` (the plant's
integrators are inside the closed loop ``P / (1 + P C_par)``). It is the critical case of the
criterion; it is covered by the sector ``[eps, k_h]`` for every small ``eps > 0`` when
``G -> K / (j w)`` with ``K > 0`` at low frequencies (the indentation around ``z = 1`` maps to an
arc at infinity through the right half plane, so it never encircles the forbidden half plane
``Re <= -1/k_h``). The certificate checks, per candidate:

1. linear parts stable: ``C_pre``, ``C_post`` have no pole outside the unit circle (only the
   ``post_integrators`` poles at ``z = 1``; from the sections), and the loop ``P C_par`` passes
   the Nyquist test of :mod:`optimizer.feasibility.nyquist` (without the sections: with
   ``plant_integrators``, default 2; with them: continued below ``f_1`` as below);
2. low end: the phase of ``G(f_1)`` within ``asymptote_tol_deg`` of -90 deg (``K > 0``);
3. high end: ``|G(f_N)| < 1/k_h`` (the unmeasured band up to ``fs/2`` assumed to stay smaller);
4. ``1/k_h + Re G - u > margin`` at every grid point, ``u`` the interpolation uncertainty
   (second differences, as for Nyquist) plus ``variance_sigmas`` standard deviations of ``G``
   propagated from the plant FRF variance; and no grid segment too wide where ``|G|`` matters.

With the sections given, the low end uses the plant set
(:func:`~optimizer.feasibility.uncertainty.plant_set`, default from ``plant`` alone) below
``f_1``, as the LTI certificate does: the three Nyquist tests (``P C_par`` and the two mode
loops) continue their curves through the set's nominal low-frequency plant with the integrator
count and low pole estimated from the data (issue 15; a stage with one integrator and a cable
pole is not a double integrator), and the low end (2.) is an extrapolation (:func:`_low_end`):
``G = R T_par`` with ``R = C_pre C_post / C_par`` known exactly, so ``1/k_h + Re G >= 1/k_h +
Re R - |R| |S_par|`` with ``|S_par|`` the worst over every plant of the low-frequency box.
Why: a linear lag in ``C_par`` (``HigsFamily(parallel_lag=True)``) makes ``G ~ omega_i / (j w +
omega_p)`` at 10 Hz, far from the -90 deg the phase rule wants, although ``Re G > 0`` there; on
the seed-001 family both rules give the same verdicts (tested).

Robust variant (``CircleOptions.plant_uncertainty = rho > 0``): certify every plant
``P~ = P (1 + Delta)`` with ``Delta`` stable, ``|Delta(j w)| <= rho``, not only the measured one.
``G~ / G = (1 + Delta) / (1 + T_par Delta)``, so ``|G~ - G| <= rho |S_par| |G| / (1 - rho
|T_par|)``; the circle test subtracts that, the high-end test adds it, and the linear part must
satisfy ``rho |T_par| < 1`` (small gain: ``P~ C_par`` stable for all such ``Delta``). At DC
``T_par -> 1`` and ``G~ -> G``, so the critical-case argument is unchanged. Why this and not a
margin on the describing-function loop: it is a guarantee (for the plants in the disk), the DF
is an approximation; and ``rho = 1/3`` is exactly what every LTI loop meeting the 6 dB modulus
margin tolerates (``|S| <= 2`` gives ``|T| <= 3``), the robustness the linear competitors have.

Saturation (issue 15): the amplifier clips the force at ``u_max``; ``sat(u) / u`` lies in the
sector ``[eps, 1]`` while ``|u| <= u_max / eps``, and the describing function of the saturation,
``-1/N(A)``, runs along the real axis from ``-1`` (no clipping) to ``-1/eps``. A loop whose
Nyquist curve crosses that interval has a predicted limit cycle there: the low-frequency phase
crossover of a conditionally stable loop (a soft loop behind a large lag boost) is where wind-up
starts. The loops ``P C_par`` (HIGS output 0) and ``P (C_par + C_pre D C_post)`` with the
HIGS's describing function ``D`` must stay off ``[-1/eps, -1]`` on every measured segment
(beyond its interpolation uncertainty and ``rho``) and, below ``f_1``, for every plant of the
low-frequency box
(:func:`~optimizer.feasibility.low_frequency.segment_meets_box`). This is a describing-function
screen, not a proof: the off-axis circle criterion for the sector (the disk with that
diameter) would be one for the LTI loops, but it rejected ~95 % of the certified candidates of
the jobs' box on wb-001 at ``eps = 0.2``, and with the HIGS frozen in its gain or integrator
mode instead of its describing function the screen rejected stiff, tuned loops that cross
the interval near their crossover in those modes only.

Necessary conditions (their failure means the controller is known to be unstable, 'rejected'):
the LTI loops with the HIGS replaced by ``k_h`` (gain mode) and by the runtime's integrator
``omega_h Ts / (1 - z^-1)`` (integrator mode) must both pass the Nyquist test. A candidate that
passes them but not the circle test is 'uncertified': maybe stable, not provably so.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from optimizer.families.higs import HigsParts, HigsSections, higs_df_stack
from optimizer.feasibility.low_frequency import (
    LowFrequencyModel,
    low_end_min_real,
    low_grid,
    nominal_response,
    segment_meets_box,
)
from optimizer.feasibility.nyquist import (
    NyquistOptions,
    NyquistResult,
    Reason,
    interpolation_uncertainty,
    nyquist_test,
    segment_distance,
)
from optimizer.feasibility.uncertainty import PlantSet, plant_set
from optimizer.frf_data import Frd, FrdError, sos_frequency_response

CERTIFIED, UNCERTIFIED, REJECTED = "certified", "uncertified", "rejected"


@dataclass(frozen=True)
class CircleOptions:
    """margin: required ``1/k_h + Re G`` (dimensionless, same unit as ``G``) beyond the
    uncertainty; uncertainty_factor / variance_sigmas / spacing: as :class:`NyquistOptions`;
    asymptote_tol_deg: allowed deviation of ``arg G(f_1)`` from -90 deg (the low-end rule when
    the sections are not given); plant_uncertainty: ``rho``, certify every plant
    ``P (1 + Delta)`` with ``|Delta(j w)| <= rho`` (module docstring, "robust variant"; 0 = the
    measured plant only); nyquist: options of the Nyquist tests of the linear loops;
    saturation_sector: ``eps`` of the actuator saturation as a sector ``[eps, 1]``
    nonlinearity (module docstring, "saturation"; 0 = not checked): no loop may cross the
    saturation's describing function for demands up to ``1/eps`` times the force limit."""

    margin: float = 0.0
    uncertainty_factor: float = 2.0
    variance_sigmas: float = 3.0
    asymptote_tol_deg: float = 45.0
    max_relative_step: float = 0.05
    max_step_hz: float = 2.0
    resolution_level: float = 0.01
    plant_uncertainty: float = 0.0
    nyquist: NyquistOptions = field(default_factory=NyquistOptions)
    saturation_sector: float = 0.2

    def __post_init__(self) -> None:
        for name in ("margin", "uncertainty_factor", "variance_sigmas"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name}: must be finite and >= 0, got {v}")
        if not (0 <= self.plant_uncertainty < 1):
            raise ValueError(f"plant_uncertainty: must be in [0, 1), got {self.plant_uncertainty}")
        if not (0 <= self.saturation_sector < 1):
            raise ValueError(f"saturation_sector: must be in [0, 1), got {self.saturation_sector}")
        if not (0 < self.asymptote_tol_deg < 90):
            raise ValueError(f"asymptote_tol_deg: must be in (0, 90), got {self.asymptote_tol_deg}")


@dataclass(frozen=True)
class HigsCertificate:
    """Per-candidate result, arrays of shape ``(n,)``.

    status: 'certified' | 'uncertified' | 'rejected'; certified: status == 'certified';
    rejected: a necessary condition is violated (a decided-unstable LTI loop);
    circle_min: ``min_f (1/k_h + Re G - uncertainty)``; f_worst_hz: where it occurs;
    reasons: per candidate the failed checks, empty when certified.
    """

    status: np.ndarray
    circle_min: np.ndarray
    f_worst_hz: np.ndarray
    reasons: tuple[tuple[str, ...], ...]
    gain_loop: NyquistResult
    integrator_loop: NyquistResult
    parallel_loop: NyquistResult

    @property
    def certified(self) -> np.ndarray:
        return self.status == CERTIFIED

    @property
    def rejected(self) -> np.ndarray:
        return self.status == REJECTED

    def __len__(self) -> int:
        return int(self.status.size)


def runtime_integrator(f_hz: np.ndarray, omega_h: np.ndarray, fs: float) -> np.ndarray:
    """Integrator mode of the runtime's HIGS, ``omega_h Ts / (1 - z^-1)``, ``(n, n_freq)``.

    omega_h (n,) in rad/s, f_hz in Hz, fs in Hz.
    """
    q = np.exp(-2j * np.pi * np.asarray(f_hz, float) / fs)
    return (np.asarray(omega_h, float)[:, None] / fs) / (1.0 - q)[None, :]


def sections_unstable_poles(sos: np.ndarray, integrators: int = 0, tol: float = 1e-9) -> np.ndarray:
    """Per candidate: does ``sos (n, n_sections, 6)`` have a pole outside the unit circle, or more
    than ``integrators`` poles on it? Returns bool ``(n,)``."""
    a = np.asarray(sos, float)[..., 3:6]
    roots = np.empty((*a.shape[:-1], 2), dtype=complex)
    # biquad denominators a0 z^2 + a1 z + a2: closed form, vectorised
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    disc = np.sqrt(a1.astype(complex) ** 2 - 4 * a0 * a2)
    roots[..., 0] = (-a1 + disc) / (2 * a0)
    roots[..., 1] = (-a1 - disc) / (2 * a0)
    r = np.abs(roots).reshape(a.shape[0], -1)
    outside = np.any(r > 1.0 + tol, axis=1)
    on = np.sum(np.abs(r - 1.0) <= tol, axis=1)
    return outside | (on > integrators)


def higs_loops(plant: Frd, parts: HigsParts, fs: float) -> dict[str, np.ndarray]:
    """The loop responses ``(n, n_freq)`` of the certificate: ``G`` (HIGS output to input,
    negative-feedback convention), ``dG_dP`` (sensitivity of ``G`` to the plant FRF), ``L_par =
    P C_par``, ``L_gain`` (HIGS -> k_h), ``L_int`` (HIGS -> integrator mode)."""
    p = np.asarray(plant.response)
    if p.ndim != 1:
        raise FrdError("plant.response", f"expected one plant FRF (n_freq,), got {p.shape}")
    one_plus = 1.0 + p * parts.par
    g = parts.pre * p * parts.post / one_plus
    integ = runtime_integrator(plant.frequencies_hz, parts.omega_h, fs)
    return {
        "G": g,
        "dG_dP": parts.pre * parts.post / one_plus**2,
        "L_par": p * parts.par,
        "L_gain": p * (parts.par + parts.pre * parts.k_h * parts.post),
        "L_int": p * (parts.par + parts.pre * integ * parts.post),
    }


def higs_certificate(
    plant: Frd,
    parts: HigsParts,
    fs: float,
    sections: HigsSections | None = None,
    plant_integrators: int = 2,
    post_integrators: int = 1,
    n_unstable_poles: int = 0,
    options: CircleOptions | None = None,
    plants: PlantSet | None = None,
) -> HigsCertificate:
    """Certify a stack of HIGS controllers on the plant FRF (see the module docstring).

    plant: measured ``P`` (m/N) on a grid in Hz with ``f_1 > 0``, optional variance.
    parts: :meth:`optimizer.families.higs.HigsFamily.linear_parts` on the same grid.
    fs: axis sample rate (Hz). sections: the discrete sections, to check the poles of
    ``C_pre`` / ``C_post`` (when omitted they are assumed stable, as every family box ensures).
    plant_integrators: pure integrators of ``P``; post_integrators: poles of ``C_post`` at
    ``z = 1``; n_unstable_poles: open-loop unstable plant poles. plants: the plant set whose
    low-frequency box the saturation check uses below ``f_1`` (default: from ``plant`` alone;
    only with ``sections``).
    """
    opt = options or CircleOptions()
    f = plant.frequencies_hz
    if f[0] <= 0:
        raise FrdError("plant.frequencies_hz", "the lowest frequency must be > 0 Hz")
    for name in ("pre", "post", "par"):
        arr = getattr(parts, name)
        if arr.ndim != 2 or arr.shape[1] != f.size:
            raise FrdError(f"parts.{name}", f"expected (n, {f.size}), got {arr.shape}")
    loops = higs_loops(plant, parts, fs)
    n = loops["G"].shape[0]
    nyq = opt.nyquist
    var = plant.variance
    modes = (("L_par", 0), ("L_gain", post_integrators), ("L_int", post_integrators + 1))
    low = None
    if sections is not None:
        low = _low_loops(plants if plants is not None else plant_set(plant), sections, parts, fs)
    if low is None or not low.model.consistent:
        # nothing is known below f_1 (no sections, or no plant of the model class fits the
        # lowest lines; the low-end bound then certifies nothing): the count is the caller's
        par, gain, integ = (
            nyquist_test(Frd(f, loops[key], var), plant_integrators + k, n_unstable_poles, nyq)
            for key, k in modes
        )
    else:
        # as the LTI certificate: the curve continues below f_1 through the plant set's
        # nominal low end, with the integrator count estimated from the data
        c_low = {
            "L_par": low.par,
            "L_gain": low.par + low.pre * _column(parts.k_h) * low.post,
            "L_int": low.par + low.pre * low.integ * low.post,
        }
        fe = np.concatenate([low.f_hz, f])
        ve = (
            None
            if var is None
            else np.concatenate([np.zeros(low.f_hz.size), np.broadcast_to(var, f.shape)])
        )
        par, gain, integ = (
            nyquist_test(
                Frd(fe, np.concatenate([c_low[key] * low.plant[None, :], loops[key]], axis=1), ve),
                low.model.integrators + k, n_unstable_poles, nyq, near_dc=True,
            )
            for key, k in modes
        )  # fmt: skip

    g = loops["G"]
    k_inv = 1.0 / parts.k_h
    unc = opt.uncertainty_factor * interpolation_uncertainty(g)  # per segment
    unc_v = np.concatenate([unc[:, :1], np.maximum(unc[:, 1:], unc[:, :-1]), unc[:, -1:]], axis=1)
    if var is not None:
        sig = np.abs(loops["dG_dP"]) * np.sqrt(np.broadcast_to(var, g.shape))
        unc_v = unc_v + opt.variance_sigmas * sig
    rho = opt.plant_uncertainty
    s_par = 1.0 / (1.0 + loops["L_par"])
    t_abs = np.abs(1.0 - s_par)
    # robust variant: |G~ - G| <= rho |S_par| |G| / (1 - rho |T_par|) for every |Delta| <= rho
    par_robust = rho * np.max(t_abs, axis=1) < 1.0
    with np.errstate(divide="ignore"):
        spread = np.where(rho * t_abs < 1.0, rho * np.abs(s_par) / (1.0 - rho * t_abs), np.inf)
    value = k_inv + np.real(g) - unc_v - spread * np.abs(g)
    worst = np.argmin(value, axis=1)
    circle_min = value[np.arange(n), worst]
    low_phase = np.degrees(np.angle(g[:, 0]))
    low_min = None
    if low is not None:
        low_min = _low_end(low, k_inv, rho)
    wide = np.diff(f) > np.maximum(opt.max_relative_step * f[:-1], opt.max_step_hz)
    mag = np.abs(g)
    audible = np.maximum(mag[:, 1:], mag[:, :-1]) >= opt.resolution_level * k_inv
    coarse = np.any(wide & audible, axis=1)
    bad_sections = np.zeros(n, dtype=bool)
    if sections is not None:
        bad_sections = sections_unstable_poles(sections.pre) | sections_unstable_poles(
            sections.post, post_integrators
        )

    sat_min = np.full(n, np.inf)
    sat_f = np.zeros(n)
    if opt.saturation_sector > 0:
        eps = opt.saturation_sector
        df = higs_df_stack(2 * np.pi * f, parts.omega_h, parts.k_h)
        l_df = np.asarray(plant.response) * (parts.par + parts.pre * df * parts.post)
        for lp in (loops["L_par"], l_df):
            lm = np.abs(lp)
            margin = (
                distance_to_interval(lp, -1.0 / eps, -1.0)
                - opt.uncertainty_factor * interpolation_uncertainty(lp)
                - rho * np.maximum(lm[:, 1:], lm[:, :-1])
            )
            k = np.argmin(margin, axis=1)
            worse = margin[np.arange(n), k] < sat_min
            sat_min = np.where(worse, margin[np.arange(n), k], sat_min)
            sat_f = np.where(worse, f[k], sat_f)
        if low is not None:
            fl = low.f_hz
            df_low = higs_df_stack(2 * np.pi * fl, parts.omega_h, parts.k_h)
            for cx in (low.par, low.par + low.pre * df_low * low.post):
                # L = C P real in [-1/eps, -1]  <=>  1/P = C / L on the segment -eps C .. -C
                hit = segment_meets_box(low.model, fl, -eps * cx, -cx)
                bad = np.any(hit, axis=1)
                k = np.argmax(hit, axis=1)
                sat_f = np.where(bad & (sat_min > 0), fl[k], sat_f)
                sat_min = np.where(bad, np.minimum(sat_min, 0.0), sat_min)

    status = np.full(n, CERTIFIED, dtype=object)
    reasons: list[tuple[str, ...]] = []
    for i in range(n):
        r: list[str] = []
        nec = False
        for label, res in (("k_h", gain), ("omega_h/s", integ)):
            if not res.stable[i]:
                r.append(f"necessary: loop with {label} {res.describe(i)}")
                nec = nec or res.reason[i] == Reason.UNSTABLE
        if bad_sections[i]:
            r.append("linear part: C_pre or C_post has a pole outside the unit circle")
        if not par.stable[i]:
            r.append(f"linear part: loop P*C_par {par.describe(i)}")
        if not par_robust[i]:
            r.append(
                f"robust: rho |T_par| = {rho * np.max(t_abs[i]):.3g} >= 1 (loop P*C_par not "
                f"stable for every plant within rho = {rho:g})"
            )
        if low_min is None and abs(low_phase[i] + 90.0) > opt.asymptote_tol_deg:
            r.append(
                f"circle: G at {f[0]:g} Hz has phase {low_phase[i]:.0f} deg, "
                "not on the K/(jw), K > 0 asymptote"
            )
        if low is not None and not low.model.consistent:
            r.append(f"circle: below {f[0]:g} Hz: {low.model.reason}")
        elif low_min is not None and not low_min[i] > opt.margin:
            r.append(
                f"circle: below {f[0]:g} Hz (extrapolated) 1/k_h + Re G >= {low_min[i]:.3g} only"
            )
        if mag[i, -1] * (1.0 + spread[i, -1]) >= k_inv:
            r.append(
                f"circle: |G| = {mag[i, -1]:.3g} >= 1/k_h at the top of the grid ({f[-1]:g} Hz)"
                + (f" (with rho = {rho:g})" if rho > 0 else "")
            )
        if coarse[i]:
            r.append("circle: grid spacing too coarse where |G| matters")
        if not circle_min[i] > opt.margin:
            r.append(
                f"circle: 1/k_h + Re G = {circle_min[i]:.3g} at {f[worst[i]]:.4g} Hz"
                + (f" (margin {opt.margin:g})" if opt.margin > 0 else "")
            )
        if not sat_min[i] > 0:
            r.append(
                f"saturation: a loop crosses [-{1 / opt.saturation_sector:g}, -1] near "
                f"{sat_f[i]:.3g} Hz (limit cycle under the force limit predicted by the "
                f"saturation's describing function for demands up to "
                f"{1 / opt.saturation_sector:g} x the limit)"
            )
        reasons.append(tuple(r))
        if nec:
            status[i] = REJECTED
        elif r:
            status[i] = UNCERTIFIED
    return HigsCertificate(
        status=status.astype(str),
        circle_min=circle_min,
        f_worst_hz=f[worst],
        reasons=tuple(reasons),
        gain_loop=gain,
        integrator_loop=integ,
        parallel_loop=par,
    )


def _column(x: np.ndarray | float) -> np.ndarray:
    """A per-candidate value ``(n,)``, ``(n, 1)`` or scalar as a column against ``(n, n_f)``."""
    a = np.asarray(x, float)
    return a.reshape(-1, 1) if a.ndim else a


@dataclass(frozen=True)
class _LowLoops:
    """The controller's sections and the plant set's nominal plant below ``f_1``: ``f_hz`` the
    low grid (Hz); ``pre``, ``post``, ``par``, ``integ`` (the runtime's integrator mode)
    ``(n, n_low)``; ``plant`` the nominal response ``(n_low,)`` (m/N); ``model`` the box."""

    f_hz: np.ndarray
    pre: np.ndarray
    post: np.ndarray
    par: np.ndarray
    integ: np.ndarray
    plant: np.ndarray
    model: LowFrequencyModel


#: points per decade of the HIGS certificate's grid below ``f_1`` (the LTI certificate's 50
#: cost 2.3x the certificate's time; 20 keeps every step below 12 %, the resolution the Nyquist
#: tests need there, as the former double-integrator extrapolation had)
LOW_PER_DECADE = 20


def _low_loops(pset: PlantSet, sections: HigsSections, parts: HigsParts, fs: float) -> _LowLoops:
    opts = replace(pset.low.options, per_decade=LOW_PER_DECADE)
    fl = low_grid(float(pset.plant.frequencies_hz[0]), opts)
    return _LowLoops(
        f_hz=fl,
        pre=sos_frequency_response(sections.pre, fl, fs),
        post=sos_frequency_response(sections.post, fl, fs),
        par=sos_frequency_response(sections.par, fl, fs),
        integ=runtime_integrator(fl, parts.omega_h, fs),
        plant=nominal_response(pset.low, fl),
        model=pset.low,
    )


def _low_end(low: _LowLoops, k_inv: np.ndarray, rho: float) -> np.ndarray:
    """Lower bound ``(n,)`` of ``1/k_h + Re G`` below the lowest measured frequency ``f_1``,
    for every plant of the set's low-frequency box, each also with a real gain error up to
    ``rho``.

    Exact split ``G = R T_par`` with ``R = C_pre C_post / C_par`` (known controller sections),
    ``T_par = C_par / (1/P + C_par)``: the least ``Re G`` over the box is
    :func:`~optimizer.feasibility.low_frequency.low_end_min_real` of ``R C_par`` (exact; it
    keeps the phase of ``R S_par``, which with a one-integrator plant tends to a real constant
    at DC instead of 0). Why the gain error is real below ``f_1``: a real plant's response is
    real at DC, and against ``R ~ 1/(j w)`` (the integrator of ``C_post``) a complex ``|Delta|
    = rho`` of a plant with a spring shifts ``Re G`` by ``~ rho k / (w C_par)``, unbounded at
    DC, for a plant no physical axis has; the box already holds the model error of the low end.
    """
    val = low_end_min_real(low.model, low.f_hz, low.par, low.pre * low.post, gain_error=rho)
    val = _column(k_inv) + val
    return np.min(np.where(np.isfinite(val), val, -np.inf), axis=1)


def distance_to_interval(points: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Distance from each straight segment ``points[..., k] -> points[..., k+1]`` to the real
    interval ``[lo, hi]``, ``(..., m - 1)``; 0 where the segment crosses it."""
    a, b = points[..., :-1], points[..., 1:]

    def to_interval(z: np.ndarray) -> np.ndarray:
        return np.hypot(np.maximum(np.maximum(lo - z.real, 0.0), z.real - hi), z.imag)

    d = np.minimum(to_interval(a), to_interval(b))
    d = np.minimum(d, np.minimum(segment_distance(points, lo), segment_distance(points, hi)))
    dy = b.imag - a.imag
    with np.errstate(divide="ignore", invalid="ignore"):
        x = a.real - a.imag * (b.real - a.real) / np.where(dy != 0, dy, 1.0)
    cross = (a.imag * b.imag <= 0) & (dy != 0) & (x >= lo) & (x <= hi)
    return np.where(cross, 0.0, d)


def certify_family(
    family,
    theta: np.ndarray,
    plant: Frd,
    options: CircleOptions | None = None,
    plants: PlantSet | None = None,
) -> HigsCertificate:
    """:func:`higs_certificate` for ``theta (n, d)`` of a :class:`HigsFamily` on ``plant``
    (``plants``: the plant set for the saturation check below ``f_1``)."""
    f = plant.frequencies_hz
    secs = family.higs_sections(theta)
    parts = HigsParts(
        pre=sos_frequency_response(secs.pre, f, family.fs),
        post=sos_frequency_response(secs.post, f, family.fs),
        par=sos_frequency_response(secs.par, f, family.fs),
        omega_h=secs.omega_h,
        k_h=secs.k_h,
    )
    return higs_certificate(plant, parts, family.fs, sections=secs, options=options, plants=plants)
