"""The certificate's full check compiled: the Nyquist test with plant disks, the ``|S|`` bound
with bias segments over a band and the low-end box, each one pass per candidate.

The tuner fully checks about one candidate per experiment (the screen rejects the rest), and
on one candidate numpy's per-call cost was the check: ~1700 Python calls, ~3-4 ms, most of a
fleet worker's certificate CPU. These kernels do the same arithmetic as
:func:`~optimizer.feasibility.nyquist.nyquist_test` (with ``radius``),
:func:`~optimizer.feasibility.robustness.sensitivity_peak` (``"arc"`` with the bias segments,
the whole band) and :func:`~optimizer.feasibility.low_frequency.low_end_sensitivity`, on
scalars; :func:`~optimizer.feasibility.robustness.check_lti` calls them on the certificate's
path and keeps the numpy functions for the others. Rounding may differ in the last bits
(``atan2``, complex division, sums in another order), so ``tests/test_compiled_check.py``
compares values to 1e-12 relative and codes, verdicts and reasons one for one.

``cache=True``: compiled once per machine, loaded by each process at import.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from optimizer.feasibility.segment_screen import (
    _arc_circle,
    _arc_distance,
    _nanmax,
    _segment_distance,
    _vertex_curvature,
    segment_disk,
    segment_hull,
)

__all__ = ["curve_distance", "low_end_worst", "nyquist_codes"]


_PI = math.pi
_TWO_PI = 2.0 * math.pi
# nyquist.Reason as plain ints (nyquist imports this module; the tests compare the two)
_STABLE, _UNSTABLE, _NON_FINITE, _HIGH_END_GAIN = 0, 1, 2, 3
_LOW_END, _COARSE_PHASE, _NEAR_CRITICAL, _COARSE_SPACING = 4, 5, 6, 7


@njit(inline="always")
def _nanmin(a: float, b: float) -> float:
    """``np.minimum``: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a <= b else b


@njit(inline="always")
def _hull_at(
    mid: np.ndarray, half: np.ndarray, rho: np.ndarray, i: int, k: int, chord: np.ndarray,
    arc: np.ndarray, allowance: np.ndarray,
) -> float:  # fmt: skip
    return segment_hull(mid[i, k], mid[i, k + 1], half[i, k], half[i, k + 1],
                        _nanmax(rho[i, k], rho[i, k + 1]), chord[k], arc[k],
                        allowance[k])  # fmt: skip


@njit(
    "float64[::1](complex128[:, ::1], float64[:, ::1], complex128[:, ::1], complex128[:, ::1], "
    "float64[:, ::1], float64, boolean[::1])",
    cache=True,
)
def curve_distance(
    loop: np.ndarray,
    radius: np.ndarray,
    mid: np.ndarray,
    half: np.ndarray,
    rho: np.ndarray,
    uncertainty_factor: float,
    overlap: np.ndarray,
) -> np.ndarray:
    """Per loop the distance of its set to ``-1`` over the segments of a band, ``min_k
    max(disk bound, hull bound)`` (:func:`~optimizer.feasibility.robustness.sensitivity_peak`
    with ``interpolation="arc"`` and bias segments, before the inverse), with numpy's NaN
    rules: a NaN disk bound in the band, or a NaN among the values it evaluates, gives NaN.

    loop, radius: ``L`` and its disks' radius ``(n, m)``, ``m >= 3``; mid, half, rho: the
    loops' bias segments ``mid +- half`` and their margin ``(n, m)``; overlap: ``(m - 1,)``
    the segments that overlap the band (the rest count as ``inf``).
    """
    n, m = loop.shape
    out = np.empty(n)
    disk = np.empty(m - 1)
    chord = np.empty(m - 1)
    arc = np.empty(m - 1)
    allowance = np.empty(m - 1)
    for i in range(n):
        row = loop[i]
        k0 = 0
        for k in range(m - 1):
            r = _nanmax(radius[i, k], radius[i, k + 1])
            disk[k], chord[k], arc[k], allowance[k], _ = segment_disk(
                row, r, uncertainty_factor, k, math.inf
            )
            if not overlap[k]:
                disk[k] = math.inf
            # np.argmin: the first NaN, else the first least
            if disk[k0] == disk[k0] and (disk[k] != disk[k] or disk[k] < disk[k0]):
                k0 = k
        # the hull bound (the costly part) only where the disk bound is below the value at
        # the disk bound's least: elsewhere it cannot lower the minimum
        tau = _nanmax(disk[k0], _hull_at(mid, half, rho, i, k0, chord, arc, allowance))
        best = tau
        for k in range(m - 1):
            if disk[k] < tau:
                seg = _hull_at(mid, half, rho, i, k, chord, arc, allowance)
                best = _nanmin(best, _nanmax(disk[k], seg))
        out[i] = best
    return out


@njit(inline="always")
def _angle(z: complex) -> float:
    return math.atan2(z.imag, z.real)


@njit(inline="always")
def _wrap(angle: float) -> float:
    return (angle + _PI) % _TWO_PI - _PI


@njit(inline="always")
def _lens(a: complex, b: complex, q: complex, target: complex) -> tuple[bool, float, complex]:
    """``nyquist._in_lens``: whether ``target`` lies between the chord ``a -> b`` and the arc
    through ``q``, the arc's span (0 when flat) and midpoint."""
    c, r, flat = _arc_circle(a, b, q)
    if flat:
        return False, 0.0, 0.5 * (a + b)
    th_a, th_b, th_q = _angle(a - c), _angle(b - c), _angle(q - c)
    s_ab = (th_b - th_a) % _TWO_PI
    if (th_q - th_a) % _TWO_PI < s_ab:
        start, span = th_b, _TWO_PI - s_ab
    else:
        start, span = th_a, s_ab
    ang = start + 0.5 * span
    mid = c + r * complex(math.cos(ang), math.sin(ang))
    d = b - a
    side_t = (d.conjugate() * (target - a)).imag
    side_m = (d.conjugate() * (mid - a)).imag
    return abs(target - c) <= r and side_t * side_m >= 0.0, span, mid


@njit(inline="always")
def _arc_resolves(loop: np.ndarray, k: int, margin: float) -> bool:
    """``nyquist._arcs_resolve`` on segment ``k`` of one curve."""
    m = loop.shape[0]
    target = complex(-1.0, 0.0)
    a, b = loop[k], loop[k + 1]
    prev = loop[k - 1] if k > 0 else loop[2]
    nxt = loop[k + 2] if k + 2 < m else loop[m - 3]
    in1, span1, mid1 = _lens(a, b, prev, target)
    in2, span2, mid2 = _lens(a, b, nxt, target)
    need = margin + abs(mid1 - mid2)
    chord = _segment_distance(a, b, target)
    c1, r1, flat1 = _arc_circle(a, b, prev)
    c2, r2, flat2 = _arc_circle(a, b, nxt)
    d = _nanmin(_arc_distance(a, b, prev, c1, r1, flat1, chord, target),
                _arc_distance(a, b, nxt, c2, r2, flat2, chord, target))  # fmt: skip
    return not in1 and not in2 and max(span1, span2) <= _PI and d > need and math.isfinite(d)


@njit(
    "Tuple((int8[::1], int64[::1]))(complex128[:, ::1], float64[:, ::1], float64[::1], int64, "
    "int64, int64, boolean, float64[::1], boolean)",
    cache=True,
)
def nyquist_codes(
    loop: np.ndarray,
    radius: np.ndarray,
    f_hz: np.ndarray,
    n0: int,
    n_unstable: int,
    dc_gain_sign: int,
    near_dc: bool,
    options: np.ndarray,
    arc_between_lines: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`~optimizer.feasibility.nyquist.nyquist_test` with ``radius`` given, per
    candidate: ``(reason codes (n,), clockwise encirclements (n,))``.

    loop: ``L`` ``(n, m)``, ``m >= 3`` (the arcs need a neighbour line); radius: its disks'
    radius ``(n, m)``; f_hz: the grid ``(m,)``;
    options: ``NyquistOptions`` as ``[asymptote_tol_deg, max_relative_step, max_step_hz,
    resolution_level, near_unity, max_phase_step_deg, max_angle_step_deg, uncertainty_factor,
    min_distance]``.
    """
    n, m = loop.shape
    tol_asym, rel_step, step_hz, level, near_unity, max_phase, max_angle, unc_f, min_d = (
        options[0], options[1], options[2], options[3], options[4], options[5], options[6],
        options[7], options[8],
    )  # fmt: skip
    tol = math.radians(tol_asym)
    phase_lim, angle_lim, far_lim = (
        math.radians(max_phase),
        math.radians(max_angle),
        math.radians(120.0),
    )
    inv_near = 1 / near_unity
    reason = np.zeros(n, np.int8)
    encircle = np.zeros(n, np.int64)
    for i in range(n):
        L = loop[i]
        rad = radius[i]
        code = _STABLE
        if abs(L[m - 1]) >= 1.0:
            code = _HIGH_END_GAIN
        l_min = L[0]
        delta = 0.0
        if n0 == 0:
            if near_dc:
                unsafe = l_min.real <= -1.0 or abs(l_min.imag) >= 0.5 * abs(l_min + 1.0)
            else:
                unsafe = abs(l_min) >= 1.0
            if unsafe and code == _STABLE:
                code = _LOW_END
        else:
            base = -n0 * _PI / 2.0 + (0.0 if dc_gain_sign > 0 else _PI)
            delta = _wrap(_angle(l_min) - base)
            if (abs(delta) > tol or abs(l_min) <= 1.0) and code == _STABLE:
                code = _LOW_END
        spacing = coarse_any = near_any = False
        finite = True
        measured = 0.0
        for k in range(m - 1):
            a, b = L[k], L[k + 1]
            finite = finite and math.isfinite(a.real) and math.isfinite(a.imag)
            ma, mb = abs(a), abs(b)
            hi_mag = _nanmax(mb, ma)
            lo_mag = _nanmin(mb, ma)
            if f_hz[k + 1] - f_hz[k] > max(rel_step * f_hz[k], step_hz) and hi_mag >= level:
                spacing = True
            step = abs(_wrap(_angle(b) - _angle(a)))
            near = hi_mag >= near_unity and lo_mag <= inv_near
            far = lo_mag > inv_near
            wa, wb = a + 1.0, b + 1.0
            seg_angle = _angle(wb / (wa if wa != 0 else complex(1.0, 0.0)))
            measured += seg_angle
            coarse = (near and step > phase_lim) or (far and step > far_lim)
            coarse = coarse or abs(seg_angle) > angle_lim
            rad_seg = _nanmax(rad[k + 1], rad[k])
            resolved = False
            if coarse and arc_between_lines:
                resolved = _arc_resolves(L, k, rad_seg + min_d)
            if coarse and not resolved:
                coarse_any = True
            dist = _segment_distance(a, b, complex(-1.0, 0.0))
            unc = unc_f * _nanmax(_vertex_curvature(L, k), _vertex_curvature(L, k + 1)) + min_d
            clear = _nanmin(mb - rad[k + 1], ma - rad[k]) > inv_near
            near_chord = (dist <= unc and not far) or (dist <= unc + rad_seg and not clear)
            if near_chord and not resolved:
                near_any = True
        last = L[m - 1]
        finite = finite and math.isfinite(last.real) and math.isfinite(last.imag)
        if spacing and code == _STABLE:
            code = _COARSE_SPACING
        if coarse_any and code == _STABLE:
            code = _COARSE_PHASE
        if near_any and code == _STABLE:
            code = _NEAR_CRITICAL
        if not finite and code == _STABLE:
            code = _NON_FINITE
        w0 = L[0] + 1.0
        if n0 > 0:
            ray = _wrap(_angle(w0) - _angle(l_min))
            arc = -n0 * _PI + 2.0 * delta
        else:
            ray = 0.0
            arc = 2.0 * _angle(w0)
        top = -2.0 * _angle(last + 1.0)
        total = 2.0 * (ray + measured) + top + arc
        winding = 0
        if math.isfinite(total):
            winding = int(np.round(total / _TWO_PI))
        encircle[i] = -winding
        if code == _STABLE and -winding + n_unstable != 0:
            code = _UNSTABLE
        reason[i] = code
    return reason, encircle


@njit(inline="always")
def _edge_max_ratio(a: complex, d: complex, cc: complex) -> float:
    """``low_frequency._edge_max_ratio`` on one edge: ``max_{t in [0, 1]} |a + t d| / |a + t d +
    cc|`` (``inf`` on a zero of the denominator)."""
    alpha = abs(d) ** 2
    beta = 2 * (a * d.conjugate()).real
    gamma = abs(a) ** 2
    b2 = 2 * ((a + cc) * d.conjugate()).real
    g2 = abs(a + cc) ** 2
    qa, qb, qc = alpha * (b2 - beta), 2 * alpha * (g2 - gamma), beta * g2 - b2 * gamma
    disc = math.sqrt(_nanmax(qb**2 - 4 * qa * qc, 0.0))
    lin = -qc / qb if qb != 0 else 0.0
    if abs(qa) > 1e-300:
        t1 = (-qb + disc) / (2 * qa)
        t2 = (-qb - disc) / (2 * qa)
    else:
        t1 = t2 = lin
    best = 0.0
    for t in (0.0, 1.0, t1, t2):
        if t != t:
            t = 0.0
        t = min(max(t, 0.0), 1.0)
        x = a + t * d
        den = abs(x + cc)
        best = _nanmax(best, abs(x) / den if den > 0 else math.inf)
    return best


@njit(
    "float64[:, ::1](complex128[:, ::1], float64[::1], float64[::1], float64[::1], float64[::1])",
    cache=True,
)
def low_end_worst(
    controller: np.ndarray, re_lo: np.ndarray, re_hi: np.ndarray, im_lo: np.ndarray,
    im_hi: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """:func:`~optimizer.feasibility.low_frequency.low_end_sensitivity` of a consistent model:
    the worst ``|S|`` over the rectangle of ``1/P`` (``re_lo .. im_hi``, ``(n_low,)``, from
    ``low_frequency._box``) at each line, ``inf`` where ``-C`` lies inside; ``(n, n_low)``."""
    n, nl = controller.shape
    out = np.empty((n, nl))
    for i in range(n):
        for j in range(nl):
            cc = controller[i, j]
            c0 = complex(re_lo[j], im_lo[j])
            c1 = complex(re_hi[j], im_lo[j])
            c2 = complex(re_hi[j], im_hi[j])
            c3 = complex(re_lo[j], im_hi[j])
            worst = _edge_max_ratio(c0, c1 - c0, cc)
            worst = _nanmax(worst, _edge_max_ratio(c1, c2 - c1, cc))
            worst = _nanmax(worst, _edge_max_ratio(c2, c3 - c2, cc))
            worst = _nanmax(worst, _edge_max_ratio(c3, c0 - c3, cc))
            x, y = -cc.real, -cc.imag
            inside = x >= re_lo[j] and x <= re_hi[j] and y >= im_lo[j] and y <= im_hi[j]
            out[i, j] = math.inf if inside else worst
    return out
