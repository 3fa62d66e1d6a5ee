"""Nyquist stability test on measured open-loop FRF data (seed 000 §3.2, DESIGN.md §5.2).

The loop ``L = P_frf · C`` is known only on a grid ``0 < f_1 < ... < f_N`` (Hz) of the discrete-time
response ``L(e^{j 2 pi f / fs})``; between grid points it is taken as the straight line (linear
interpolation, as the seed does). The closed Nyquist contour is assembled explicitly:

* low end (``f -> 0``): ``L`` has ``n0`` integrators (plant's pure integrators + controller's), so
  ``L -> K / (j w)^n0`` with real ``K`` of sign ``dc_gain_sign``. Below ``f_1`` the contour
  follows a ray of constant phase from ``L(f_1)`` out to infinity, turns at infinity by the
  shortest way from ``arg L(f_1)`` to the asymptote's phase (the phase offset ``delta`` that a
  controller zero below ``f_1`` leaves, e.g. a PID integrator zero at 0.01 Hz) and closes
  through the arc at infinity that the indentation around ``z = 1`` maps to (``n0`` half turns
  clockwise). Assumption: below ``f_1`` the plant is on its integrator asymptote and the loop
  phase moves by less than 180 deg. ``|delta| <= asymptote_tol_deg`` and ``|L(f_1)| > 1`` are
  required, else 'undecidable' (the grid does not reach the asymptotic region). Since only
  ``2 arg L(f_1)`` and the turn direction enter the count, an ``n0`` off by one that keeps
  ``|delta|`` inside the tolerance gives the same verdict.
* high end: ``|L(f_N)| < 1`` is required; the unmeasured part up to Nyquist (``fs/2``) is assumed
  to stay inside the unit disc, which cannot reach ``-1``.
* negative frequencies: the mirror image (``L(-jw) = conj L(jw)``).

The net number of counter-clockwise encirclements of ``-1`` is the winding number of ``L + 1``
along that closed curve; for a piecewise-linear curve this equals the seed's count of downward
minus upward crossings of the negative real axis left of ``-1`` (each crossing of the measured
half counts twice because of the mirror half), but needs no special cases for vertices that lie
on the axis. With ``P`` open-loop poles strictly outside the unit circle (integrators at
``z = 1`` excluded), the closed loop has ``Z = P - W`` unstable poles; stable iff ``Z = 0``.

A grid too coarse to decide is infeasible, never stable: a segment wider than the resolution
limit of :class:`NyquistOptions` where ``|L|`` is not negligible, a segment along which the phase of
``L`` jumps by more than ``max_phase_step_deg`` while ``|L|`` is near 1 (one end
``>= near_unity``, the other ``<= 1/near_unity``: a resonance or a fast phase roll not resolved
where it matters) or by more than 120 deg while far outside the unit circle, a segment whose
angle seen from ``-1`` exceeds
``max_angle_step_deg``, or a segment passing ``-1`` closer than its interpolation uncertainty
(estimated from the second differences of the data, plus ``3 sigma`` of the FRF variance when
given) gives the verdict 'undecidable'.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from optimizer.feasibility.compiled_check import nyquist_codes
from optimizer.frf_data import Frd, FrdError
from optimizer.kernel_arrays import kernel_array


class Reason(IntEnum):
    """Why a loop was judged the way it was (one code per candidate, first failing check)."""

    STABLE = 0
    UNSTABLE = 1
    NON_FINITE = 2
    HIGH_END_GAIN = 3
    LOW_END_NOT_ASYMPTOTIC = 4
    COARSE_PHASE_STEP = 5
    NEAR_CRITICAL_POINT = 6
    COARSE_SPACING = 7


@dataclass(frozen=True)
class NyquistOptions:
    """Thresholds of the 'undecidable' checks (degrees, dimensionless magnitudes, Hz).

    Spacing: where ``|L| >= resolution_level`` a segment may span at most
    ``max(max_relative_step * f, max_step_hz)``. A mode of damping ``zeta`` at ``f_r`` has a
    half-power bandwidth ``2 zeta f_r``; a grid much coarser than that can hide the whole
    resonance between two points (no phase step, no magnitude peak visible), which no test on
    the data can detect. The defaults resolve ``zeta >= 0.025`` or bandwidths ``>= 2 Hz``
    (a 1 Hz linear multisine grid passes everywhere, a 400-point log grid 1 Hz..5 kHz has 2.1 %).

    relative_uncertainty: multiplicative error assumed on top of the variance. On the simulated
    population a measured FRF (friction on) judged one loop with ``|T|`` = 30 dB stable that the
    true model makes unstable; 0.1 (``|T| < 20 dB`` for a verdict) removed it
    (``python -m optimizer.studies.feasibility_study``).
    """

    max_phase_step_deg: float = 60.0
    near_unity: float = 0.5
    max_angle_step_deg: float = 60.0
    asymptote_tol_deg: float = 120.0
    uncertainty_factor: float = 2.0
    min_distance: float = 1e-6
    variance_sigmas: float = 3.0
    relative_uncertainty: float = 0.1
    max_relative_step: float = 0.05
    max_step_hz: float = 2.0
    resolution_level: float = 0.01
    arc_between_lines: bool = True


#: the words of a verdict whose FRF grid, not the candidate, left it open (``COARSE_SPACING``)
COARSE_GRID = "grid spacing too coarse"


def grid_spacing(plant: Frd, options: NyquistOptions | None = None) -> str:
    """Why ``plant``'s grid is too coarse for the Nyquist test (its widest step against the
    allowed ``max(max_relative_step f, max_step_hz)``), for an error message."""
    opt = options or NyquistOptions()
    f = plant.frequencies_hz
    d = np.diff(f)
    allowed = np.maximum(opt.max_relative_step * f[:-1], opt.max_step_hz)
    i = int(np.argmax(d / allowed))
    return (
        f"{f.size} lines over {f[0]:g}-{f[-1]:g} Hz are too coarse for the stability "
        f"certificate: the step {f[i]:.4g} -> {f[i + 1]:.4g} Hz is {100 * d[i] / f[i]:.1f} % of f, "
        f"the Nyquist test allows max({100 * opt.max_relative_step:g} % of f, "
        f"{opt.max_step_hz:g} Hz) where |L| >= {opt.resolution_level:g} (a mode of damping "
        f"0.025 could lie between two lines); measure more lines (the default 300 pass)"
    )


@dataclass(frozen=True)
class NyquistResult:
    """Per-candidate verdicts; every array has the candidate shape ``(n,)``.

    stable: decided and ``Z == 0``. decided: no 'undecidable' / end-condition failure.
    encirclements: net clockwise encirclements ``N`` of ``-1`` (valid where decided).
    closed_loop_unstable: ``Z = N + P`` (valid where decided). reason: :class:`Reason` codes.
    """

    stable: np.ndarray
    decided: np.ndarray
    encirclements: np.ndarray
    closed_loop_unstable: np.ndarray
    reason: np.ndarray

    def describe(self, i: int) -> str:
        """Short human-readable verdict of candidate ``i``."""
        code = Reason(int(self.reason[i]))
        if code is Reason.UNSTABLE:
            n = int(self.encirclements[i])
            z = int(self.closed_loop_unstable[i])
            return f"unstable: {n} encirclements, {z} closed-loop unstable poles"
        return {
            Reason.STABLE: "stable",
            Reason.NON_FINITE: "undecidable: non-finite loop response",
            Reason.HIGH_END_GAIN: "undecidable: |L| >= 1 at the top of the grid",
            Reason.LOW_END_NOT_ASYMPTOTIC: (
                "undecidable: lowest frequency not on the integrator asymptote"
            ),
            Reason.COARSE_PHASE_STEP: "undecidable: grid too coarse (phase step where |L| ~ 1)",
            Reason.NEAR_CRITICAL_POINT: "undecidable: curve within its uncertainty of -1",
            Reason.COARSE_SPACING: "undecidable: grid spacing too coarse where |L| matters",
        }[code]


def segment_distance(points: np.ndarray, target: complex = -1.0) -> np.ndarray:
    """Distance from ``target`` to each straight segment ``points[..., k] -> points[..., k+1]``.

    points: complex ``(..., m)``; returns real ``(..., m - 1)``.
    """
    a = points[..., :-1] - target
    d = points[..., 1:] - points[..., :-1]
    dd = np.abs(d) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(dd > 0, -np.real(a * np.conj(d)) / dd, 0.0)
    t = np.clip(t, 0.0, 1.0)
    return np.abs(a + t * d)


def interpolation_uncertainty(L: np.ndarray) -> np.ndarray:
    """Per-segment estimate of how far the true curve may leave the chord, ``(..., m - 1)``.

    A smooth curve sampled at equal parameter steps deviates from its chord by about
    ``|second difference| / 8``; the worse of the two adjacent second differences is used.
    """
    if L.shape[-1] < 3:
        return np.zeros((*L.shape[:-1], max(L.shape[-1] - 1, 0)))
    d2 = np.abs(L[..., 2:] - 2.0 * L[..., 1:-1] + L[..., :-2]) / 8.0
    pad = np.concatenate([d2[..., :1], d2, d2[..., -1:]], axis=-1)  # per vertex
    return np.maximum(pad[..., :-1], pad[..., 1:])


def _arc_geometry(
    a: np.ndarray, b: np.ndarray, q: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The arc from ``a`` to ``b`` of the circle through ``a``, ``b``, ``q`` that does not pass
    ``q``: ``(centre, radius, start angle, span (rad, counter-clockwise from start), flat)``;
    ``flat`` where the three are nearly collinear (then the arc is the chord)."""
    u, v = b - a, q - a
    den = 2.0 * (u.real * v.imag - u.imag * v.real)
    with np.errstate(divide="ignore", invalid="ignore"):
        cx = (v.imag * np.abs(u) ** 2 - u.imag * np.abs(v) ** 2) / den
        cy = (u.real * np.abs(v) ** 2 - v.real * np.abs(u) ** 2) / den
        c = a + cx + 1j * cy
        r = np.abs(a - c)
        flat = ~np.isfinite(r) | (r > 1e3 * np.abs(u))
    c = np.where(flat, 0.0, c)
    r = np.where(flat, 0.0, r)
    two_pi = 2.0 * np.pi
    th_a, th_b, th_q = np.angle(a - c), np.angle(b - c), np.angle(q - c)
    s_ab = (th_b - th_a) % two_pi
    q_on_ab = (th_q - th_a) % two_pi < s_ab
    start = np.where(q_on_ab, th_b, th_a)
    span = np.where(q_on_ab, two_pi - s_ab, s_ab)
    return c, r, start, span, flat


def _arc_distance(a: np.ndarray, b: np.ndarray, q: np.ndarray, target: complex) -> np.ndarray:
    """Distance from ``target`` to the arc from ``a`` to ``b`` of the circle through ``a``,
    ``b``, ``q`` that does not pass ``q`` (the chord where the three are nearly collinear)."""
    chord = segment_distance(np.stack([a, b], axis=-1), target)[..., 0]
    c, r, start, span, flat = _arc_geometry(a, b, q)
    on_arc = (np.angle(target - c) - start) % (2.0 * np.pi) <= span
    ends = np.minimum(np.abs(a - target), np.abs(b - target))
    arc = np.where(on_arc, np.abs(np.abs(target - c) - r), ends)
    return np.where(flat, chord, arc)


def _in_lens(a: np.ndarray, b: np.ndarray, q: np.ndarray, target: complex) -> np.ndarray:
    """Whether ``target`` lies in the region between the chord ``a -> b`` and the arc of
    :func:`_arc_geometry` (the disc on the arc's side of the chord): there the arc and the chord
    wind around ``target`` differently. ``(span, midpoint)`` of the arc are returned too."""
    c, r, start, span, flat = _arc_geometry(a, b, q)
    mid = np.where(flat, 0.5 * (a + b), c + r * np.exp(1j * (start + 0.5 * span)))
    d = b - a
    side_t = (np.conj(d) * (target - a)).imag
    side_m = (np.conj(d) * (mid - a)).imag
    inside = ~flat & (np.abs(target - c) <= r) & (side_t * side_m >= 0.0)
    return inside, np.where(flat, 0.0, span), mid


def arc_distance(L: np.ndarray, target: complex = -1.0) -> np.ndarray:
    """Distance from ``target`` to the curve between grid points, modelled by circle arcs.

    Near a lightly damped mode the response runs along its modal circle, and a smooth curve is
    locally a circle anyway, so between ``L[k]`` and ``L[k+1]`` the curve is taken as the arc of
    the circle through them and a neighbour, once with ``L[k-1]`` and once with ``L[k+2]``; the
    nearer of the two arcs to ``target`` counts (the chord instead where the three points are
    nearly collinear; at the ends of the grid the one available neighbour). A chord misses the
    peak of ``|S|`` that lies between two lines of a coarsely sampled mode; the arc follows it.

    L: complex ``(..., m)``. Returns ``(..., m - 1)``.
    """
    if L.shape[-1] < 3:
        return segment_distance(L, target)
    a, b = L[..., :-1], L[..., 1:]
    prev = np.concatenate([L[..., 2:3], L[..., :-2]], axis=-1)  # L[k-1]; for k = 0: L[2]
    nxt = np.concatenate([L[..., 2:], L[..., -3:-2]], axis=-1)  # L[k+2]; for the last: L[m-3]
    # the two arcs in one set of array operations (numpy's per-call cost is most of the work
    # on one candidate's curve, as the full check sees it)
    return np.min(_arc_distance(a[None], b[None], np.stack([prev, nxt]), target), axis=0)


def arc_resolves(
    L: np.ndarray, margin: np.ndarray, target: complex = -1.0, where: np.ndarray | None = None
) -> np.ndarray:
    """Per segment ``(..., m - 1)``: the circle-arc model between the lines
    (:func:`arc_distance`) decides how the curve passes ``target``, however far the phase steps.

    Near a lightly damped mode ``L`` runs on its modal circle, which the arcs through three
    neighbouring lines follow (on wb-204's 1 kHz mode, 135 deg of the circle between two lines,
    the true curve stays within 1 % of the circle's radius, inside the plant disks). A segment
    is resolved when, for both arcs (through ``L[k-1]`` and through ``L[k+2]``): the arc spans at
    most 180 deg, ``target`` is not between the arc and the chord (so the chord's winding is
    the arc's), and the arc clears ``target`` by ``margin`` plus the distance between the two
    arcs' midpoints (their disagreement, a bound on how far the curve may leave either).
    margin: ``(..., m - 1)``, e.g. the plant disks' radius in ``L`` per segment.
    where: ``(..., m - 1)`` bool, the segments to decide (the rest are False): the arc geometry
    costs more than the rest of the Nyquist test, and only the few segments the chord refuses
    need it.
    """
    out = np.zeros((*L.shape[:-1], max(L.shape[-1] - 1, 0)), dtype=bool)
    if L.shape[-1] < 3:
        return out
    a, b = L[..., :-1], L[..., 1:]
    prev = np.concatenate([L[..., 2:3], L[..., :-2]], axis=-1)
    nxt = np.concatenate([L[..., 2:], L[..., -3:-2]], axis=-1)
    margin = np.broadcast_to(margin, a.shape)
    if where is None:
        out[...] = _arcs_resolve(a, b, prev, nxt, margin, target)
    else:
        idx = np.nonzero(where)
        out[idx] = _arcs_resolve(a[idx], b[idx], prev[idx], nxt[idx], margin[idx], target)
    return out


def _arcs_resolve(
    a: np.ndarray, b: np.ndarray, prev: np.ndarray, nxt: np.ndarray, margin: np.ndarray,
    target: complex,
) -> np.ndarray:  # fmt: skip
    """:func:`arc_resolves` on segments ``a -> b`` with their neighbours ``prev`` / ``nxt``."""
    in1, span1, mid1 = _in_lens(a, b, prev, target)
    in2, span2, mid2 = _in_lens(a, b, nxt, target)
    need = margin + np.abs(mid1 - mid2)
    d = np.minimum(_arc_distance(a, b, prev, target), _arc_distance(a, b, nxt, target))
    return ~in1 & ~in2 & (np.maximum(span1, span2) <= np.pi) & (d > need) & np.isfinite(d)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def nyquist_test(
    loop: Frd,
    n_integrators: int,
    n_unstable_poles: int = 0,
    options: NyquistOptions | None = None,
    dc_gain_sign: int = 1,
    radius: np.ndarray | None = None,
    near_dc: bool = False,
    compiled: bool = True,
) -> NyquistResult:
    """Nyquist verdicts for a stack of loops.

    loop: ``L = P · C`` with response ``(n, n_freq)`` or ``(n_freq,)``, grid in Hz with
        ``f_1 > 0``; discrete-time responses are assumed to stop below ``fs / 2``.
    n_integrators: ``n0`` pure integrators of ``L`` (poles at ``z = 1`` / ``s = 0``).
    n_unstable_poles: ``P``, open-loop poles strictly outside the unit circle.
    dc_gain_sign: sign of ``K`` in the low-frequency asymptote ``K / (j w)^n0`` (+1 for a
        motion plant with positive mass and a controller with positive gains).
    radius: absolute uncertainty radius of ``L`` per point (``|C| r`` for a plant disk of
        radius ``r``), broadcastable to the response; when given it replaces the relative
        allowance and the variance term, and the curve must clear ``-1`` by it on every segment
        (robust zero exclusion) except where both ends stay outside the unit circle by more
        than their radius.
    near_dc: the lowest point is (close to) DC, e.g. the curve continued decades below the
        lowest line through a low-frequency model. With ``n0 = 0`` the curve then ends near the
        real value ``L(0)`` and its short closing segment to the mirror point is safe wherever
        it stays clear of ``-1`` (``Re L > -1`` and ``|Im L| < |L + 1| / 2``), not only inside
        the unit disc.
    compiled: with ``radius`` (and three lines or more), one compiled pass per loop
        (:func:`~optimizer.feasibility.compiled_check.nyquist_codes`, the certificate's path:
        ~75 us a loop, against ~1.4 ms of numpy calls on one candidate); False: these array
        operations, the reference the tests hold it to.
    """
    opt = options or NyquistOptions()
    if int(n_integrators) != n_integrators or n_integrators < 0:
        raise FrdError("n_integrators", f"must be an integer >= 0, got {n_integrators}")
    if int(n_unstable_poles) != n_unstable_poles or n_unstable_poles < 0:
        raise FrdError("n_unstable_poles", f"must be an integer >= 0, got {n_unstable_poles}")
    if dc_gain_sign not in (-1, 1):
        raise FrdError("dc_gain_sign", f"must be -1 or +1, got {dc_gain_sign}")
    if loop.frequencies_hz[0] <= 0.0:
        raise FrdError("frequencies_hz", "the lowest frequency must be > 0 Hz for the test")
    n0 = int(n_integrators)
    L = np.atleast_2d(loop.response)
    n = L.shape[0]
    if L.ndim != 2:
        raise FrdError("response", f"expected (n_candidates, n_freq), got {loop.response.shape}")
    # the kernel's arcs and curvature need three lines (a two-line curve takes the array path)
    if radius is not None and compiled and L.shape[1] >= 3:
        return _compiled_test(L, radius, loop.frequencies_hz, n0, int(n_unstable_poles),
                              dc_gain_sign, near_dc, opt)  # fmt: skip
    reason = np.full(n, Reason.STABLE, dtype=np.int8)

    def flag(mask: np.ndarray, code: Reason) -> None:
        reason[(reason == Reason.STABLE) & mask] = code

    # (a) ends of the grid
    flag(np.abs(L[:, -1]) >= 1.0, Reason.HIGH_END_GAIN)
    l_min = L[:, 0]
    if n0 == 0:
        # no asymptote to follow: close [0, f_1] by the straight line to the mirror point,
        # which is only safe when that line stays inside the unit disc (or, near DC, clear of
        # -1 and crossing the real axis right of it)
        if near_dc:
            unsafe = (l_min.real <= -1.0) | (np.abs(l_min.imag) >= 0.5 * np.abs(l_min + 1.0))
        else:
            unsafe = np.abs(l_min) >= 1.0
        flag(unsafe, Reason.LOW_END_NOT_ASYMPTOTIC)
        delta = np.zeros(n)
    else:
        phi_min = np.angle(l_min)
        base = -n0 * np.pi / 2.0 + (0.0 if dc_gain_sign > 0 else np.pi)
        delta = _wrap(phi_min - base)
        tol = np.radians(opt.asymptote_tol_deg)
        flag((np.abs(delta) > tol) | (np.abs(l_min) <= 1.0), Reason.LOW_END_NOT_ASYMPTOTIC)

    # (b) grid resolution where it matters
    mag = np.abs(L)
    f = loop.frequencies_hz
    wide = np.diff(f) > np.maximum(opt.max_relative_step * f[:-1], opt.max_step_hz)
    audible = np.maximum(mag[:, 1:], mag[:, :-1]) >= opt.resolution_level
    flag(np.any(wide & audible, axis=1), Reason.COARSE_SPACING)
    step = np.abs(_wrap(np.angle(L[:, 1:]) - np.angle(L[:, :-1])))
    lo_mag = np.minimum(mag[:, 1:], mag[:, :-1])
    near = (np.maximum(mag[:, 1:], mag[:, :-1]) >= opt.near_unity) & (lo_mag <= 1 / opt.near_unity)
    # far outside the unit circle (both ends |L| > 1/near_unity) a segment can neither reach -1
    # (log-linear model) nor misplace a crossing while it spans < 120 deg (chord stays >= 1
    # from the origin), so only a larger step is suspicious there
    far = lo_mag > 1 / opt.near_unity
    coarse = (near & (step > np.radians(opt.max_phase_step_deg))) | (
        far & (step > np.radians(120.0))
    )
    w = L + 1.0
    seg_angle = np.angle(w[:, 1:] / np.where(w[:, :-1] == 0, 1.0, w[:, :-1]))
    coarse |= np.abs(seg_angle) > np.radians(opt.max_angle_step_deg)
    resolved = np.zeros_like(coarse)
    if radius is not None and opt.arc_between_lines:
        # the certificate: where the chord cannot decide, the modal-circle arcs may
        rad = np.atleast_2d(np.broadcast_to(radius, L.shape))
        rad_seg = np.maximum(rad[:, 1:], rad[:, :-1])
        resolved = arc_resolves(L, rad_seg + opt.min_distance, where=coarse)
    flag(np.any(coarse & ~resolved, axis=1), Reason.COARSE_PHASE_STEP)
    dist = segment_distance(L, -1.0)
    unc = opt.uncertainty_factor * interpolation_uncertainty(L) + opt.min_distance
    if radius is None:
        # systematic errors of a measured FRF (friction, position dependence) are not in its
        # variance: treat them as a multiplicative uncertainty, so 'stable' needs |T| < 1 / rel
        unc = unc + opt.relative_uncertainty * np.maximum(mag[:, 1:], mag[:, :-1])
        if loop.variance is not None:
            var = np.atleast_2d(np.broadcast_to(loop.variance, loop.response.shape))
            sig = np.sqrt(np.maximum(var[:, 1:], var[:, :-1]))
            unc = unc + opt.variance_sigmas * sig
        flag(np.any((dist <= unc) & ~far, axis=1), Reason.NEAR_CRITICAL_POINT)
    else:
        rad = np.atleast_2d(np.broadcast_to(radius, L.shape))
        rad_seg = np.maximum(rad[:, 1:], rad[:, :-1])
        clear = np.minimum(mag[:, 1:] - rad[:, 1:], mag[:, :-1] - rad[:, :-1]) > 1 / opt.near_unity
        near_chord = ((dist <= unc) & ~far) | ((dist <= unc + rad_seg) & ~clear)
        flag(np.any(near_chord & ~resolved, axis=1), Reason.NEAR_CRITICAL_POINT)

    # (c) winding number of L + 1 around the closed contour
    finite = np.all(np.isfinite(L), axis=1)
    flag(~finite, Reason.NON_FINITE)
    with np.errstate(invalid="ignore"):
        measured = np.sum(seg_angle, axis=1)
        if n0 > 0:
            # ray from infinity (angle phi_min seen from -1) to L(f_1)
            ray = _wrap(np.angle(w[:, 0]) - np.angle(l_min))
            arc = -n0 * np.pi + 2.0 * delta
        else:
            ray = np.zeros(n)
            arc = 2.0 * np.angle(w[:, 0])  # mirror point conj(L_1) back to L_1 inside the disc
        top = -2.0 * np.angle(w[:, -1])  # L(f_N) to its mirror inside the unit disc
        total = 2.0 * (ray + measured) + top + arc
        winding = np.round(total / (2.0 * np.pi))
    winding = np.where(np.isfinite(winding), winding, 0).astype(int)
    encircle_cw = -winding
    z = encircle_cw + int(n_unstable_poles)
    decided = reason == Reason.STABLE
    unstable = decided & (z != 0)
    reason[unstable] = Reason.UNSTABLE
    return NyquistResult(
        stable=decided & (z == 0),
        decided=decided,
        encirclements=encircle_cw,
        closed_loop_unstable=z,
        reason=reason,
    )


def _compiled_test(
    L: np.ndarray, radius: np.ndarray, f_hz: np.ndarray, n0: int, n_unstable: int,
    dc_gain_sign: int, near_dc: bool, opt: NyquistOptions,
) -> NyquistResult:  # fmt: skip
    """:func:`nyquist_test` with ``radius`` by the compiled kernel."""
    options = np.array([
        opt.asymptote_tol_deg, opt.max_relative_step, opt.max_step_hz, opt.resolution_level,
        opt.near_unity, opt.max_phase_step_deg, opt.max_angle_step_deg, opt.uncertainty_factor,
        opt.min_distance,
    ], dtype=float)  # fmt: skip
    reason, encircle_cw = nyquist_codes(
        kernel_array(L, complex), kernel_array(radius, float, L.shape),
        kernel_array(f_hz, float), n0, n_unstable, int(dc_gain_sign), bool(near_dc), options,
        bool(opt.arc_between_lines),
    )  # fmt: skip
    decided = (reason == Reason.STABLE) | (reason == Reason.UNSTABLE)
    return NyquistResult(
        stable=reason == Reason.STABLE,
        decided=decided,
        encirclements=encircle_cw,
        closed_loop_unstable=encircle_cw + n_unstable,
        reason=reason,
    )
