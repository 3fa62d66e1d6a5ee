"""The certificate's segment screen compiled: :func:`segment_distance_bound`.

:func:`~optimizer.feasibility.robustness.sensitivity_screen` looks at 16 segments per
candidate, and the tuner screens ~100-250 candidates per experiment in calls of 32 to 128.
Written with numpy, a call paid ~40 array operations whatever its size (~1.1 ms for 8
candidates, 3.3 ms for 128 on wb-ref): the largest share of a fleet worker's CPU per
experiment. Here one compiled pass per candidate does the same arithmetic on scalars: the
formulas of :func:`~optimizer.feasibility.nyquist.arc_distance`,
:func:`~optimizer.feasibility.nyquist.interpolation_uncertainty` and
:func:`~optimizer.feasibility.robustness._hull_bound` on the few segments
(``tests/test_robustness.py`` compares the two to 1e-12 on random candidates).

Any set of segments gives a lower bound of the check's ``max |S|``, so the screen stays sound
whichever segments it picks; it picks the ones the numpy version picked (the two on either
side of the ``minima`` least local minima of the floor's distance).

``cache=True``: compiled once per machine (~5 s), loaded by each process (~0.4 s of CPU at
import, plus numba's own import, ~0.5 s).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["segment_distance_bound"]

_TWO_PI = 2.0 * math.pi


@njit(inline="always")
def _nanmax(a: float, b: float) -> float:
    """``np.maximum``: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@njit(inline="always")
def _segment_distance(a: complex, b: complex, target: complex) -> float:
    """Distance from ``target`` to the segment ``a -> b`` (as ``nyquist.segment_distance``)."""
    a0 = a - target
    d = b - a
    dd = abs(d) ** 2
    t = 0.0
    if dd > 0.0:
        t = -(a0 * d.conjugate()).real / dd
    if t == t:  # np.clip keeps a NaN
        t = min(max(t, 0.0), 1.0)
    return abs(a0 + t * d)


@njit(inline="always")
def _arc_circle(a: complex, b: complex, q: complex) -> tuple[complex, float, bool]:
    """The circle through ``a``, ``b``, ``q`` (``nyquist._arc_geometry``): ``(centre, radius,
    flat)``, ``flat`` where the three are nearly collinear (then the arc is the chord)."""
    u = b - a
    v = q - a
    den = 2.0 * (u.real * v.imag - u.imag * v.real)
    au2, av2 = abs(u) ** 2, abs(v) ** 2
    if den != 0.0:
        cx = (v.imag * au2 - u.imag * av2) / den
        cy = (u.real * av2 - v.real * au2) / den
    else:
        # numpy's x / 0: +-inf, or nan for 0 / 0; either makes the arc flat
        cx = math.nan
        cy = math.nan
    c = a + complex(cx, cy)
    r = abs(a - c)
    return c, r, not math.isfinite(r) or r > 1e3 * abs(u)


@njit(inline="always")
def _arc_distance(
    a: complex, b: complex, q: complex, c: complex, r: float, flat: bool, chord: float,
    target: complex,
) -> float:  # fmt: skip
    """``nyquist._arc_distance``: distance from ``target`` to the arc ``a -> b`` of the circle
    ``(c, r)`` through ``a``, ``b``, ``q`` that does not pass ``q`` (``chord`` when flat)."""
    if flat:
        return chord
    # numba's float % is Python's, as np.mod: fmod moved to the sign of the divisor
    th_a = math.atan2((a - c).imag, (a - c).real)
    th_b = math.atan2((b - c).imag, (b - c).real)
    th_q = math.atan2((q - c).imag, (q - c).real)
    s_ab = (th_b - th_a) % _TWO_PI
    if (th_q - th_a) % _TWO_PI < s_ab:
        start, span = th_b, _TWO_PI - s_ab
    else:
        start, span = th_a, s_ab
    w = target - c
    if (math.atan2(w.imag, w.real) - start) % _TWO_PI <= span:
        return abs(abs(w) - r)
    ea, eb = abs(a - target), abs(b - target)
    if ea != ea or eb != eb:
        return math.nan
    return min(ea, eb)


@njit(inline="always")
def _circle_distance(c: complex, r: float, flat: bool, chord: float, target: complex) -> float:
    """A lower bound of :func:`_arc_distance` without its angles: the distance to the whole
    circle (the arc and its ends lie on it), the chord's own when flat."""
    return chord if flat else abs(abs(target - c) - r)


@njit(inline="always")
def _abs2(z: complex) -> float:
    return z.real * z.real + z.imag * z.imag


@njit(inline="always")
def _cross(u: complex, v: complex) -> float:
    return (u.conjugate() * v).imag


@njit(inline="always")
def _triangle_contains(a: complex, b: complex, c: complex, t: complex) -> bool:
    s1, s2, s3 = _cross(b - a, t - a), _cross(c - b, t - b), _cross(a - c, t - c)
    return (s1 >= 0 and s2 >= 0 and s3 >= 0) or (s1 <= 0 and s2 <= 0 and s3 <= 0)


@njit(inline="always")
def _hull_distance(p0: complex, p1: complex, p2: complex, p3: complex, target: complex) -> float:
    """``robustness.hull_distance`` of four points (0 inside)."""
    pts = (p0, p1, p2, p3)
    d = math.inf
    for i in range(4):
        for j in range(i + 1, 4):
            s = _segment_distance(pts[i], pts[j], target)
            if s != s:
                d = math.nan
            elif d == d and s < d:
                d = s
    for i, j, k in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)):
        if _triangle_contains(pts[i], pts[j], pts[k], target):
            return 0.0
    return d


@njit(inline="always")
def _vertex_curvature(loop: np.ndarray, j: int) -> float:
    """``|L[j+1] - 2 L[j] + L[j-1]| / 8`` at the vertex ``j`` (clamped to ``1..m-2``, the
    padding of ``nyquist.interpolation_uncertainty``)."""
    m = loop.shape[0]
    j = min(max(j, 1), m - 2)
    return abs(loop[j + 1] - 2.0 * loop[j] + loop[j - 1]) / 8.0


@njit(inline="always")
def segment_disk(
    loop: np.ndarray, radius: float, uncertainty_factor: float, k: int, limit: float
) -> tuple[float, float, float, float, bool]:
    """The disk bound of segment ``k`` of ``loop`` (``robustness._arc_peak``: ``(arc -
    allowance) - radius``, ``radius`` the larger of its two lines' disk radii):
    ``(d, chord, arc, allowance, beyond)``; ``beyond`` (``d`` inf, ``arc`` unset) when even
    the whole circles lie further than ``limit``, so the segment cannot bring a least within
    it."""
    m = loop.shape[0]
    target = complex(-1.0, 0.0)
    a, b = loop[k], loop[k + 1]
    prev = loop[k - 1] if k > 0 else loop[2]
    nxt = loop[k + 2] if k + 2 < m else loop[m - 3]
    chord = _segment_distance(a, b, target)
    c1, r1, flat1 = _arc_circle(a, b, prev)
    c2, r2, flat2 = _arc_circle(a, b, nxt)
    allowance = 0.0
    if uncertainty_factor > 0.0:
        allowance = uncertainty_factor * _nanmax(
            _vertex_curvature(loop, k), _vertex_curvature(loop, k + 1)
        )
    lb1 = _circle_distance(c1, r1, flat1, chord, target)
    lb2 = _circle_distance(c2, r2, flat2, chord, target)
    if min(lb1, lb2) - allowance - radius > limit:
        return math.inf, chord, math.nan, allowance, True
    d1 = _arc_distance(a, b, prev, c1, r1, flat1, chord, target)
    d2 = _arc_distance(a, b, nxt, c2, r2, flat2, chord, target)
    arc = math.nan if (d1 != d1 or d2 != d2) else min(d1, d2)
    # in the numpy formula's order: (arc - allowance) - radius
    return arc - allowance - radius, chord, arc, allowance, False


@njit(inline="always")
def segment_hull(
    lo: complex, hi: complex, blo: complex, bhi: complex, rho: float, chord: float, arc: float,
    allowance: float,
) -> float:  # fmt: skip
    """The bias segments' hull bound of a segment (``robustness._hull_bound``): the loops'
    bias segments ``lo +- blo`` and ``hi +- bhi`` at its two lines, ``rho`` the larger of
    their margins; ``chord`` and ``arc`` the nominal's distances there, ``allowance`` the
    interpolation allowance."""
    hull = _hull_distance(lo - blo, lo + blo, hi - bhi, hi + bhi, complex(-1.0, 0.0))
    sag = _nanmax(chord - arc, 0.0)
    return hull - sag - rho - allowance


# compiled (or loaded from the cache) at import, not at the first screen: a job worker imports
# the pipeline while it waits as the spare, so its first experiment does not wait ~0.4 s
@njit(
    "float64[::1](complex128[:, ::1], complex128[::1], float64[::1], complex128[::1], "
    "complex128[::1], float64[::1], float64, float64, int64)",
    cache=True,
)
def segment_distance_bound(
    controller: np.ndarray,
    nominal: np.ndarray,
    nominal_radius: np.ndarray,
    bias_centre: np.ndarray,
    bias: np.ndarray,
    bias_radius: np.ndarray,
    uncertainty_factor: float,
    limit: float,
    minima: int,
) -> np.ndarray:
    """Per candidate the least, over its screened segments, of the check's distance of the
    set's loops to ``-1`` (``max(disk bound, hull bound)``; the hull bound only where the disk
    bound is ``<= limit``); ``inf`` where every value is NaN.

    controller: ``C`` ``(n, m)`` (N/m, complex) on the set's grid, ``m >= 3``; nominal,
    nominal_radius, bias_centre, bias, bias_radius: the plant set's ``(m,)`` (m/N).
    """
    n, m = controller.shape
    out = np.empty(n)
    loop = np.empty(m, np.complex128)
    near = np.empty(m)
    j = min(minima, m)
    lines = np.empty(j, np.int64)
    least = np.empty(j)
    for i in range(n):
        for k in range(m):
            c = controller[i, k]
            loop[k] = c * nominal[k]
            # squared distances: the same order and local minima as the distances, no hypot
            near[k] = _nanmax(_abs2(1.0 + loop[k]), _abs2(1.0 + c * bias_centre[k]))
        # the j least local minima (the set np.argpartition picks; ties aside, which any
        # choice of segments keeps sound): a running insertion into j slots
        for q in range(j):
            lines[q] = q
            least[q] = math.inf
        filled = 0
        for k in range(m):
            if k > 0 and not (near[k] <= near[k - 1]):
                continue
            if k < m - 1 and not (near[k] <= near[k + 1]):
                continue
            v = near[k]
            if filled == j and not (v < least[j - 1]):
                continue
            q = min(filled, j - 1)
            while q > 0 and v < least[q - 1]:
                least[q], lines[q] = least[q - 1], lines[q - 1]
                q -= 1
            least[q], lines[q] = v, k
            filled = min(filled + 1, j)
        # fewer local minima than j: the rest on the first lines that are none (numpy puts
        # some non-minimum there too; any segment keeps the bound sound)
        if filled < j:
            q = filled
            for k in range(m):
                if q == j:
                    break
                taken = False
                for r in range(filled):
                    taken = taken or lines[r] == k
                if not taken:
                    lines[q] = k
                    q += 1
        dmin = math.inf
        crow = controller[i]
        for q in range(j):
            for off in range(-2, 2):
                k = min(max(lines[q] + off, 0), m - 2)
                ck, ck1 = crow[k], crow[k + 1]
                ca, cb = abs(ck), abs(ck1)
                radius = _nanmax(ca * nominal_radius[k], cb * nominal_radius[k + 1])
                d, chord, arc, allowance, beyond = segment_disk(
                    loop, radius, uncertainty_factor, k, limit
                )
                if beyond:
                    continue
                if d <= limit:
                    rho = _nanmax(ca * bias_radius[k], cb * bias_radius[k + 1])
                    seg = segment_hull(ck * bias_centre[k], ck1 * bias_centre[k + 1],
                                       ck * bias[k], ck1 * bias[k + 1], rho, chord, arc,
                                       allowance)  # fmt: skip
                    d = _nanmax(d, seg)
                if d == d and d < dmin:
                    dmin = d
        out[i] = dmin
    return out
