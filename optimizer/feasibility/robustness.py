"""FRF-based robustness constraints and the combined LTI feasibility check (DESIGN.md §5.2).

All constraints are evaluated on the linearly interpolated loop ``L`` between grid points (the
seed's convention), not only at the points:

* ``|S| = 1 / |1 + L|`` peaks on a segment where the segment is closest to ``-1``, so
  ``max |S|`` over a band is ``1 / min distance`` of the band's segments to ``-1``;
* ``|L|`` on a straight segment peaks at an end point, so the open-loop limit is checked at the
  grid points inside the band and at the band edges (interpolated).

``|W_p S| < 1`` with a constant ``W_p`` is the modulus margin (seed 000 eq. 3: ``W_p = 1/2``,
``|S| < 2`` = 6 dB, hence gain margin >= 2 and phase margin >= 29 deg).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from optimizer.feasibility.compiled_check import curve_distance
from optimizer.feasibility.low_frequency import low_end_sensitivity, nominal_response
from optimizer.feasibility.nyquist import (
    NyquistOptions,
    NyquistResult,
    arc_distance,
    interpolation_uncertainty,
    nyquist_test,
    segment_distance,
)
from optimizer.feasibility.segment_screen import segment_distance_bound
from optimizer.feasibility.uncertainty import PlantSet, plant_set
from optimizer.frf_data import Frd, FrdError
from optimizer.kernel_arrays import kernel_array

SIX_DB = 20.0 * np.log10(2.0)

Band = tuple[float, float, float]  # (f_from_hz, f_to_hz, max_db)


def _check_bands(name: str, bands: tuple[Band, ...]) -> None:
    for i, band in enumerate(bands):
        if len(band) != 3:
            raise FrdError(f"{name}[{i}]", "expected (f_from_hz, f_to_hz, max_db)")
        lo, hi, db = (float(x) for x in band)
        if not (np.isfinite(lo) and lo >= 0.0 and hi > lo):
            raise FrdError(f"{name}[{i}]", f"need 0 <= f_from_hz < f_to_hz, got ({lo}, {hi})")
        if not np.isfinite(db):
            raise FrdError(f"{name}[{i}]", "max_db must be finite")


def band_curve(loop: Frd, f_from_hz: float, f_to_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """The interpolated loop restricted to ``[f_from_hz, f_to_hz]``.

    Returns ``(f_hz (m,), points (n, m))``: grid points inside the band plus the linearly
    interpolated values at the band edges (clipped to the grid); ``m = 0`` when the band misses
    the grid.
    """
    f = loop.frequencies_hz
    r = np.atleast_2d(loop.response)
    lo, hi = max(f_from_hz, f[0]), min(f_to_hz, f[-1])
    if lo > hi:
        return np.zeros(0), np.zeros((r.shape[0], 0), complex)
    inner = (f > lo) & (f < hi)
    edges = np.array([lo, hi]) if hi > lo else np.array([lo])
    k = np.clip(np.searchsorted(f, edges, side="right") - 1, 0, f.size - 2)
    w = np.clip((edges - f[k]) / (f[k + 1] - f[k]), 0.0, 1.0)
    at_edges = r[:, k] * (1.0 - w) + r[:, k + 1] * w
    pts = [at_edges[:, :1], r[:, inner]]
    fr = [edges[:1], f[inner]]
    if edges.size == 2:
        pts.append(at_edges[:, 1:])
        fr.append(edges[1:])
    return np.concatenate(fr), np.concatenate(pts, axis=1)


def _triangle_contains(a: np.ndarray, b: np.ndarray, c: np.ndarray, t: complex) -> np.ndarray:
    def cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (np.conj(u) * v).imag

    s1, s2, s3 = cross(b - a, t - a), cross(c - b, t - b), cross(a - c, t - c)
    return ((s1 >= 0) & (s2 >= 0) & (s3 >= 0)) | ((s1 <= 0) & (s2 <= 0) & (s3 <= 0))


def hull_distance(points: list[np.ndarray], target: complex = -1.0) -> np.ndarray:
    """Distance from ``target`` to the convex hull of four points (elementwise arrays of the
    same shape; 0 inside): the least distance to the six segments joining them, unless
    ``target`` lies in one of the four triangles they span."""
    p = np.stack(points, axis=-1)
    # the six segments and the four triangles each in one set of array operations (the
    # certificate calls this on a few segments per candidate, where numpy's per-call cost
    # is most of the work)
    ends = np.stack([p[..., [0, 0, 0, 1, 1, 2]], p[..., [1, 2, 3, 2, 3, 3]]], axis=-1)
    d = np.min(segment_distance(ends, target)[..., 0], axis=-1)
    corners = [p[..., [0, 0, 0, 1]], p[..., [1, 1, 2, 2]], p[..., [2, 3, 3, 3]]]
    inside = np.any(_triangle_contains(*corners, target), axis=-1)
    return np.where(inside, 0.0, d)


def sensitivity_peak(
    loop: Frd,
    f_from_hz: float = 0.0,
    f_to_hz: float = np.inf,
    uncertainty_factor: float = 0.0,
    radius: np.ndarray | None = None,
    interpolation: str = "chord",
    bias: tuple[np.ndarray, np.ndarray] | None = None,
    bias_radius: np.ndarray | None = None,
    compiled: bool = True,
) -> np.ndarray:
    """``max |1/(1+L)|`` over the interpolated loop in a band, per candidate ``(n,)`` (linear).

    interpolation: ``"chord"`` (straight segments, the seed's) or ``"arc"`` (circle arcs
    through neighbouring lines, :func:`~optimizer.feasibility.nyquist.arc_distance`, on every
    grid segment that overlaps the band).

    uncertainty_factor: each segment's distance to ``-1`` is reduced by this multiple of its
    interpolation uncertainty (see :func:`interpolation_uncertainty`), so a peak between grid
    points is not missed; 0 = the seed's plain interpolation. radius: absolute uncertainty
    radius of ``L`` per grid point (``|C| r``), subtracted too: the peak over every loop in the
    disks. ``inf`` when the reduced distance is <= 0, ``nan`` when the band misses the grid.

    bias = ``(midpoint, half)``, bias_radius (arc only, with ``radius``): the plants as segments
    with a margin, the amplitude bias's direction kept
    (:func:`~optimizer.feasibility.uncertainty.bias_segment` times ``C``): the loop lies within
    ``bias_radius`` of the segment ``midpoint ± half``. Per grid segment the curve then clears
    ``-1`` by the distance from ``-1`` to the convex hull of the two lines' segments, less the
    arc's approach to ``-1`` beyond the chord's (on the nominal ``loop``) and the larger
    ``bias_radius``; the larger of that and the disk bound counts (the truth is in both sets).
    compiled: the bias case in one compiled pass per candidate
    (:func:`~optimizer.feasibility.compiled_check.curve_distance`, the certificate's path);
    False: the array operations, the reference the tests hold it to.
    """
    f = loop.frequencies_hz
    if max(f_from_hz, f[0]) > min(f_to_hz, f[-1]):  # the band misses the grid
        return np.full(np.atleast_2d(loop.response).shape[0], np.nan)
    if interpolation == "arc" and f.size >= 3:
        return _arc_peak(loop, f_from_hz, f_to_hz, uncertainty_factor, radius, bias, bias_radius,
                         compiled=compiled)  # fmt: skip
    fb, pts = band_curve(loop, f_from_hz, f_to_hz)
    if pts.shape[1] == 1:
        d = np.abs(pts[:, :1] + 1.0)
        seg_f = fb
    else:
        d = segment_distance(pts, -1.0)
        seg_f = 0.5 * (fb[1:] + fb[:-1])
    k = np.clip(np.searchsorted(f, seg_f, side="right") - 1, 0, f.size - 2)
    if uncertainty_factor > 0.0:
        unc = interpolation_uncertainty(np.atleast_2d(loop.response))
        d = d - uncertainty_factor * unc[:, k]
    if radius is not None:
        rad = np.atleast_2d(np.broadcast_to(radius, np.atleast_2d(loop.response).shape))
        d = d - np.maximum(rad[:, 1:], rad[:, :-1])[:, k]
    dmin = np.min(d, axis=1)
    with np.errstate(divide="ignore"):
        return np.where(dmin > 0.0, 1.0 / np.maximum(dmin, 1e-300), np.inf)


def sensitivity_floor(plants: PlantSet, controller: np.ndarray) -> np.ndarray:
    """A lower bound of :func:`check_lti`'s ``max |S|`` over the set, from the lines alone
    (linear, per candidate ``(n,)``), ~4 % of the check's cost (1.6 vs 46 ms for 128 PID
    candidates on wb-ref's plant set, the controller's response included).

    controller: ``C`` on the set's grid ``(n, n_freq)`` (N/m). At every line the check's
    distance of the set's loops to ``-1`` is at most ``max(|1 + L_k|, |1 + M_k|)``: the disk
    bound's arc and chord pass through the nominal ``L_k = C_k P_k`` (and the radii and
    interpolation allowances only shorten it), the bias bound's hull holds the segment's
    midpoint ``M_k = C_k m_k``. So ``max_k 1 / max(|1 + L_k|, |1 + M_k|) <= max |S|`` whatever
    the interpolation, and a candidate whose floor breaks the modulus margin fails the check
    (``tests/test_robustness.py`` compares both on random candidates)."""
    c = np.atleast_2d(controller)
    near = np.maximum(
        np.abs(1.0 + c * plants.nominal.response[None, :]),
        np.abs(1.0 + c * plants.bias_centre[None, :]),
    )
    with np.errstate(divide="ignore"):
        return np.max(1.0 / near, axis=1)


def _arc_peak(
    loop: Frd,
    f_from_hz: float,
    f_to_hz: float,
    uncertainty_factor: float,
    radius: np.ndarray | None,
    bias: tuple[np.ndarray, np.ndarray] | None = None,
    bias_radius: np.ndarray | None = None,
    compiled: bool = True,
) -> np.ndarray:
    """:func:`sensitivity_peak` with ``interpolation="arc"``."""
    resp = np.atleast_2d(loop.response)
    f = loop.frequencies_hz
    overlap = (f[1:] >= f_from_hz) & (f[:-1] <= f_to_hz)
    if radius is not None and bias is not None and bias_radius is not None and compiled:
        shape = resp.shape
        dmin = curve_distance(
            kernel_array(resp, complex), kernel_array(radius, float, shape),
            *(kernel_array(x, complex, shape) for x in bias),
            kernel_array(bias_radius, float, shape), float(uncertainty_factor),
            kernel_array(overlap, bool),
        )  # fmt: skip
    else:
        dmin = _arc_distance_min(resp, overlap, uncertainty_factor, radius, bias, bias_radius)
    with np.errstate(divide="ignore"):
        return np.where(dmin > 0.0, 1.0 / np.maximum(dmin, 1e-300), np.inf)


def _arc_distance_min(
    resp: np.ndarray,
    overlap: np.ndarray,
    uncertainty_factor: float,
    radius: np.ndarray | None,
    bias: tuple[np.ndarray, np.ndarray] | None,
    bias_radius: np.ndarray | None,
) -> np.ndarray:
    """The least distance of :func:`_arc_peak` over the band's segments ``overlap``, by array
    operations (per candidate ``(n,)``)."""
    arc = arc_distance(resp, -1.0)
    d = arc
    unc = interpolation_uncertainty(resp) if uncertainty_factor > 0.0 else None
    if unc is not None:
        d = d - uncertainty_factor * unc
    if radius is None:
        return np.min(d[:, overlap], axis=1)
    rad = np.atleast_2d(np.broadcast_to(radius, resp.shape))
    d = np.where(overlap, d - np.maximum(rad[:, 1:], rad[:, :-1]), np.inf)
    if bias is not None and bias_radius is not None:
        return _min_with_bias_hull(resp, arc, d, unc, uncertainty_factor, bias, bias_radius)
    return np.min(d, axis=1)


def _min_with_bias_hull(
    resp: np.ndarray,
    arc: np.ndarray,
    d: np.ndarray,
    unc: np.ndarray | None,
    uncertainty_factor: float,
    bias: tuple[np.ndarray, np.ndarray],
    bias_radius: np.ndarray,
) -> np.ndarray:
    """Per candidate ``min_k max(d_k, seg_k)``: ``d`` the disk bound's distance per segment
    (``inf`` outside the band), ``seg_k`` the bias segments' hull bound of :func:`_arc_peak`.

    ``seg_k`` costs ~30 times the rest, and only segments with ``d_k`` below the result can
    lower it: with ``tau = max(d, seg)`` at each candidate's least ``d`` (an upper bound of the
    minimum), ``seg`` is evaluated only where ``d_k < tau``, the few segments near the peak;
    the minimum is exact.
    """
    m = np.broadcast_to(bias[0], resp.shape)
    b = np.broadcast_to(bias[1], resp.shape)
    rho = np.broadcast_to(bias_radius, resp.shape)

    def seg_at(rows: np.ndarray, k: np.ndarray) -> np.ndarray:
        u = None if unc is None else uncertainty_factor * unc[rows, k]
        return _hull_bound(resp, arc[rows, k], u, m, b, rho, rows, k)

    rows = np.arange(d.shape[0])
    k0 = np.argmin(d, axis=1)
    tau = np.maximum(d[rows, k0], seg_at(rows, k0))
    r, k = np.nonzero(d < tau[:, None])
    out = tau.copy()
    np.minimum.at(out, r, np.maximum(d[r, k], seg_at(r, k)))
    return out


def _hull_bound(
    resp: np.ndarray,
    arc: np.ndarray,
    allowance: np.ndarray | None,
    m: np.ndarray,
    b: np.ndarray,
    rho: np.ndarray,
    rows: np.ndarray,
    k: np.ndarray,
) -> np.ndarray:
    """The bias segments' hull bound of :func:`_arc_peak` on segments ``k`` of candidates
    ``rows`` (index arrays of one shape): ``arc`` the nominal arc's distance there,
    ``allowance`` the interpolation allowance (``None``: 0); ``m``, ``b``, ``rho`` the loops'
    segment midpoints, halves and radii ``(n, n_freq)``."""
    lo, hi = m[rows, k], m[rows, k + 1]
    blo, bhi = b[rows, k], b[rows, k + 1]
    hull = hull_distance([lo - blo, lo + blo, hi - bhi, hi + bhi])
    chord = segment_distance(np.stack([resp[rows, k], resp[rows, k + 1]], axis=-1))[..., 0]
    sag = np.maximum(chord - arc, 0.0)
    seg = hull - sag - np.maximum(rho[rows, k], rho[rows, k + 1])
    return seg if allowance is None else seg - allowance


def sensitivity_screen(
    plants: PlantSet,
    controller: np.ndarray,
    uncertainty_factor: float = 0.0,
    at_least: float = 0.0,
    minima: int = 4,
) -> np.ndarray:
    """A lower bound of :func:`check_lti`'s ``max |S|`` over the set's lines with arcs
    (``s_interpolation="arc"``, the certificate: ``plants`` and the controller below the
    lines given), from a few segments per candidate (linear, ``(n,)``): exact on those
    segments where it is ``>= at_least``, 0 (not worked out) where it is below.

    controller: ``C`` on the set's grid ``(n, n_freq)`` (N/m), ``n_freq >= 3``. The check
    takes the least over every segment of ``max(disk bound, hull bound)`` as the set's
    distance to ``-1``; the least over some segments is no smaller, so its inverse is no
    larger than the check's peak. The segments: the two on either side of each of the
    ``minima`` lines where the floor's distance (:func:`sensitivity_floor`) has its least
    local minima, where the loops pass ``-1`` closest (on wb-ref's ESC run they decided
    99.9 % of the candidates the check rejects for the margin after the floor, with 16 of
    259 segments). The hull bound, the costly part, is needed only where the disk bound is
    within ``1 / at_least``. The values are the check's own formulas on those segments,
    compiled (:mod:`~optimizer.feasibility.segment_screen`: one pass per candidate instead of
    ~40 array calls per batch); rounding may differ in the last bits, so a caller compares
    with a small tolerance.
    """
    limit = np.inf if at_least <= 0.0 else 1.0 / at_least
    dmin = segment_distance_bound(
        kernel_array(np.atleast_2d(controller), complex),
        kernel_array(plants.nominal.response, complex),
        kernel_array(plants.nominal_radius, float), kernel_array(plants.bias_centre, complex),
        kernel_array(plants.bias, complex), kernel_array(plants.bias_radius, float),
        float(uncertainty_factor), float(limit), int(minima),
    )  # fmt: skip
    with np.errstate(divide="ignore"):
        bound = np.where(dmin > 0.0, 1.0 / np.maximum(dmin, 1e-300), np.inf)
    return np.where(dmin <= limit, bound, 0.0)


def loop_gain_peak(loop: Frd, f_from_hz: float, f_to_hz: float) -> np.ndarray:
    """``max |L|`` over the interpolated loop in a band, per candidate ``(n,)``.

    ``nan`` when the band misses the grid.
    """
    _, pts = band_curve(loop, f_from_hz, f_to_hz)
    if pts.shape[1] == 0:
        return np.full(pts.shape[0], np.nan)
    return np.max(np.abs(pts), axis=1)


def weighted_sensitivity_peak(
    loop: Frd, weight: Frd, radius: np.ndarray | None = None
) -> np.ndarray:
    """``max |W_p S|`` per candidate (conservative).

    Per segment: ``max(|W_k|, |W_k+1|) / (distance(segment, -1) - radius)``, radius the
    absolute uncertainty of ``L`` per point (``inf`` where that is <= 0).
    """
    if not np.array_equal(weight.frequencies_hz, loop.frequencies_hz):
        raise FrdError("weight.frequencies_hz", "must be the loop's grid")
    wabs = np.abs(np.atleast_2d(weight.response))
    wseg = np.maximum(wabs[:, 1:], wabs[:, :-1])
    d = segment_distance(np.atleast_2d(loop.response), -1.0)
    if radius is not None:
        rad = np.atleast_2d(np.broadcast_to(radius, np.atleast_2d(loop.response).shape))
        d = d - np.maximum(rad[:, 1:], rad[:, :-1])
    with np.errstate(divide="ignore"):
        return np.max(np.where(d > 0, wseg / np.maximum(d, 1e-300), np.inf), axis=1)


@dataclass(frozen=True)
class FeasibilitySpec:
    """What an LTI loop must satisfy before it may run on the axis.

    modulus_margin_db: ``max |S|`` over the whole grid, dB (6.02 dB = ``|S| < 2``); ``None`` = off.
    open_loop_limits: ``(f_from_hz, f_to_hz, max_db)`` bounds on ``|L|`` (seed 002: -12 dB after
        the resonance, -25 dB near Nyquist).
    sensitivity_bounds: ``(f_from_hz, f_to_hz, max_db)`` bounds on ``|S|``.
    weight: optional ``W_p`` on the loop's grid: ``|W_p S| < 1`` everywhere.
    plant_integrators: pure integrators of the plant, used only when :func:`check_lti` is not
        given the controller below the lowest line (then the low end is closed by the ray rule
        of :func:`~optimizer.feasibility.nyquist.nyquist_test`, which needs ``|L(f_1)|`` beyond
        its radius by ``fallback_low_gain``); with it, the count comes from the data
        (:mod:`optimizer.feasibility.low_frequency`) and this field is ignored.
    fallback_low_gain: see ``plant_integrators``; the unstable loops the ray rule alone
        accepted had ``|L(f_1)|`` = 1.06..1.66 (issue 15).
    low_end_max_db: robust ``|S|`` below the lowest line above which 'stable' is not claimed
        (the box test is gridded: a grazing contact between grid points is not resolved).
    plant_unstable_poles: open-loop plant poles outside the unit circle.
    s_interpolation: how ``|S|`` constraints interpolate between the lines: ``"arc"`` (circle
        arcs through neighbouring lines, :func:`~optimizer.feasibility.nyquist.arc_distance`)
        or ``"chord"`` (straight segments, seed 000). The chord misses the ``|S|`` peak that a
        coarsely sampled mode puts between two lines (on wb-114 a loop judged 5.97 dB had a
        true 6.83 dB at the 1 kHz mode); the arc follows it (issue 15, README).
    s_uncertainty_factor: the distance to ``-1`` is further reduced by this multiple of each
        segment's chord sag estimate
        (:func:`~optimizer.feasibility.nyquist.interpolation_uncertainty`); 0 with the arc.
        With the chord, 0.5 was needed on the analytic test stage (400 log points: 0 accepted
        loops above the bound, 0.4 dB above it without).
    nyquist: thresholds of the 'undecidable' checks.
    """

    modulus_margin_db: float | None = SIX_DB
    open_loop_limits: tuple[Band, ...] = ()
    sensitivity_bounds: tuple[Band, ...] = ()
    weight: Frd | None = None
    plant_integrators: int = 2
    plant_unstable_poles: int = 0
    s_uncertainty_factor: float = 0.0
    s_interpolation: str = "arc"
    nyquist: NyquistOptions = field(default_factory=NyquistOptions)
    fallback_low_gain: float = 10.0
    low_end_max_db: float = 40.0

    def __post_init__(self) -> None:
        if self.modulus_margin_db is not None and not np.isfinite(self.modulus_margin_db):
            raise FrdError("modulus_margin_db", "must be finite or None")
        _check_bands("open_loop_limits", self.open_loop_limits)
        _check_bands("sensitivity_bounds", self.sensitivity_bounds)
        if self.plant_integrators < 0:
            raise FrdError("plant_integrators", "must be >= 0")
        if self.plant_unstable_poles < 0:
            raise FrdError("plant_unstable_poles", "must be >= 0")
        if not (np.isfinite(self.s_uncertainty_factor) and self.s_uncertainty_factor >= 0):
            raise FrdError("s_uncertainty_factor", "must be finite and >= 0")
        if self.s_interpolation not in ("arc", "chord"):
            got = self.s_interpolation
            raise FrdError("s_interpolation", f"must be 'arc' or 'chord', got {got!r}")


@dataclass(frozen=True)
class FeasibilityReport:
    """Per-candidate result of :func:`check_lti`; arrays have shape ``(n,)``.

    s_peak_db: ``max |S|`` in dB over every plant of the set (measured lines and, when
    checked, the band below them); reasons: short strings, empty when feasible;
    plants: the plant set the verdict holds for (``None``: the measured FRF only).
    """

    feasible: np.ndarray
    reasons: list[list[str]]
    s_peak_db: np.ndarray
    nyquist: NyquistResult
    plants: PlantSet | None = None

    def __len__(self) -> int:
        return int(self.feasible.size)


def _db(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return 20.0 * np.log10(x)


def check_lti(
    plant: Frd,
    controller: Frd,
    spec: FeasibilitySpec,
    controller_integrators: int = 1,
    plants: PlantSet | None = None,
    controller_low: Frd | None = None,
) -> FeasibilityReport:
    """Nyquist stability plus robustness of ``L = plant · controller`` for a stack of controllers,
    for every plant of the set the measurement could have come from.

    plant: measured FRF ``u -> y`` (m/N), ``(n_freq,)``. controller: ``(n, n_freq)`` or
    ``(n_freq,)`` on the same grid (N/m), e.g. ``family.frequency_response``.
    controller_integrators: the family's ``integrators``.
    plants: the plant set (:func:`~optimizer.feasibility.uncertainty.plant_set`, e.g. with a
        second FRF at another amplitude); default: from ``plant`` alone (variance + 10 %) when
        ``controller_low`` is given, else the measured FRF with the Nyquist test's allowances
        (the call signature from before issue 15, kept for the baselines).
    controller_low: the controller on :func:`~optimizer.feasibility.low_frequency.low_grid`
        below the lowest line. With it the verdict is a certificate (module docstrings of
        :mod:`~optimizer.feasibility.low_frequency`, :mod:`~optimizer.feasibility.uncertainty`):
        the nominal Nyquist curve runs on down through the box centre's response, the count of
        plant integrators is the data's, and every plant of the low-frequency box must keep
        ``|S|`` finite (and within the bounds). Without it the low end is closed by the ray rule
        with ``spec.plant_integrators`` and ``|L(f_1)|`` must exceed ``spec.fallback_low_gain``
        beyond its radius (a heuristic, not a proof).
    """
    if plant.response.ndim != 1:
        raise FrdError("plant.response", f"expected one FRF (n_freq,), got {plant.response.shape}")
    legacy = plants is None and controller_low is None
    pset = plants if plants is not None else plant_set(plant)
    if not np.array_equal(pset.plant.frequencies_hz, plant.frequencies_hz):
        raise FrdError("plants.plant.frequencies_hz", "must be the plant's grid")
    # the certificate's nominal is the centre of the set's disks (the FRF corrected for the
    # amplitude-dependent bias); the baselines' legacy call keeps the measured FRF
    loop = (plant if legacy else pset.nominal) * controller
    if loop.response.ndim == 1:
        loop = Frd(loop.frequencies_hz, loop.response[None, :], loop.variance)
    c_resp = controller.response if isinstance(controller, Frd) else np.asarray(controller)
    c_abs = np.abs(np.atleast_2d(np.broadcast_to(c_resp, loop.response.shape)))
    # neither given (the baselines' call): the measured FRF with the Nyquist test's own
    # allowances, as before issue 15, plus the low-end gain guard
    rad = None if legacy else c_abs * pset.nominal_radius[None, :]
    c_full = np.atleast_2d(np.broadcast_to(c_resp, loop.response.shape))
    bias = None if legacy else (c_full * pset.bias_centre, c_full * pset.bias)
    bias_rad = None if legacy else c_abs * pset.bias_radius[None, :]
    n = loop.response.shape[0]
    f1 = plant.frequencies_hz[0]
    low_s = None
    if controller_low is not None and not pset.low.consistent:
        # no plant of the model class fits the lowest lines: nothing below f1 is certified
        low_s = np.full((n, controller_low.frequencies_hz.size), np.inf)
        n0 = spec.plant_integrators + int(controller_integrators)
        ny = nyquist_test(loop, n0, spec.plant_unstable_poles, spec.nyquist, radius=rad)
    elif controller_low is not None:
        fl = controller_low.frequencies_hz
        if fl[-1] >= f1:
            raise FrdError("controller_low.frequencies_hz", f"must lie below {f1:g} Hz")
        cl = np.atleast_2d(np.broadcast_to(controller_low.response, (n, fl.size)))
        low_s = low_end_sensitivity(pset.low, fl, cl)
        ext = Frd(
            np.concatenate([fl, plant.frequencies_hz]),
            np.concatenate([cl * nominal_response(pset.low, fl)[None, :], loop.response], 1),
        )
        radius = np.concatenate([np.zeros((n, fl.size)), rad], axis=1)
        n0 = pset.low.integrators + int(controller_integrators)
        ny = nyquist_test(
            ext, n0, spec.plant_unstable_poles, spec.nyquist, radius=radius, near_dc=True
        )
    else:
        n0 = spec.plant_integrators + int(controller_integrators)
        ny = nyquist_test(loop, n0, spec.plant_unstable_poles, spec.nyquist, radius=rad)
    reasons: list[list[str]] = [[] for _ in range(n)]
    ok = ny.stable.copy()
    for i in np.flatnonzero(~ny.stable):
        reasons[i].append(ny.describe(int(i)))
    if low_s is None:
        r0 = 0.0 if rad is None else rad[:, 0]
        weak = np.abs(loop.response[:, 0]) - r0 < spec.fallback_low_gain
        for i in np.flatnonzero(weak & ok):
            reasons[i].append(
                f"low end: |L({f1:g} Hz)| within its radius of < {spec.fallback_low_gain:g} "
                "(no controller response below the lowest line to certify it)"
            )
        ok &= ~weak
    else:
        low_peak_db = _db(np.max(low_s, axis=1))
        bad = ~(low_peak_db < spec.low_end_max_db)
        for i in np.flatnonzero(bad & ok):
            if not pset.low.consistent:
                reasons[i].append(f"below {f1:g} Hz: {pset.low.reason}")
            else:
                j = int(np.argmax(low_s[i]))
                reasons[i].append(
                    f"below {f1:g} Hz: a plant consistent with the lowest lines "
                    f"({pset.low.plant_type()}) gives |S| {low_peak_db[i]:.1f} dB at "
                    f"{controller_low.frequencies_hz[j]:.3g} Hz"
                )
        ok &= ~bad

    s_meas = sensitivity_peak(loop, uncertainty_factor=spec.s_uncertainty_factor, radius=rad,
                              interpolation=spec.s_interpolation, bias=bias,
                              bias_radius=bias_rad)  # fmt: skip
    s_peak_db = _db(s_meas if low_s is None else np.maximum(s_meas, np.max(low_s, axis=1)))
    if spec.modulus_margin_db is not None:
        bad = ~(s_peak_db < spec.modulus_margin_db)
        for i in np.flatnonzero(bad):
            reasons[i].append(
                f"modulus margin: |S| peak {s_peak_db[i]:.1f} dB > {spec.modulus_margin_db:.1f} dB"
            )
        ok &= ~bad
    for lo, hi, max_db in spec.open_loop_limits:
        peak = _db(loop_gain_peak(loop, lo, hi))
        bad = peak >= max_db  # nan (band off the grid) imposes nothing
        for i in np.flatnonzero(bad):
            reasons[i].append(f"|L| {peak[i]:.1f} dB > {max_db:.1f} dB in [{lo:g}, {hi:g}] Hz")
        ok &= ~bad
    for lo, hi, max_db in spec.sensitivity_bounds:
        lin = sensitivity_peak(
            loop, lo, hi, spec.s_uncertainty_factor, rad, spec.s_interpolation, bias, bias_rad
        )
        if low_s is not None:
            sel = (controller_low.frequencies_hz >= lo) & (controller_low.frequencies_hz <= hi)
            if np.any(sel):
                lin = np.fmax(lin, np.max(low_s[:, sel], axis=1))
        peak = _db(lin)
        bad = peak >= max_db
        for i in np.flatnonzero(bad):
            reasons[i].append(f"|S| {peak[i]:.1f} dB > {max_db:.1f} dB in [{lo:g}, {hi:g}] Hz")
        ok &= ~bad
    if spec.weight is not None:
        wpeak = weighted_sensitivity_peak(loop, spec.weight, rad)
        bad = ~(wpeak < 1.0)
        for i in np.flatnonzero(bad):
            reasons[i].append(f"|W_p S| peak {wpeak[i]:.3g} >= 1")
        ok &= ~bad
    return FeasibilityReport(
        feasible=ok,
        reasons=reasons,
        s_peak_db=s_peak_db,
        nyquist=ny,
        plants=None if legacy else pset,
    )
