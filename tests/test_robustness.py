"""Robustness constraints on interpolated FRF data vs scipy-computed closed loops."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from optimizer.families.pid import PidFamily, textbook_theta
from optimizer.feasibility.robustness import (
    SIX_DB,
    FeasibilitySpec,
    check_lti,
    loop_gain_peak,
    sensitivity_peak,
)
from optimizer.frf_data import Frd, FrdError
from tests.nyquist_models import FS, MASS, closed_loop_unstable_count, make_plant

GRID = np.geomspace(1.0, 4990.0, 400)
PLANT = make_plant()
FAM = PidFamily(FS)


def test_sensitivity_peak_matches_scipy_on_dense_grid() -> None:
    theta = np.stack([textbook_theta(MASS, fc) for fc in (80.0, 120.0, 160.0)])
    dense = np.geomspace(1.0, 4990.0, 30000)
    # plant by a state-space solve: scipy's tf/zpk routes lose ~1e-5 on this 10th-order plant
    p = PLANT.frf(dense)
    for i, t in enumerate(theta):
        _, c = signal.sosfreqz(FAM.to_description(t).c_pre, worN=dense, fs=FS)
        s_ref = np.max(np.abs(1.0 / (1.0 + p * c)))
        ours = sensitivity_peak(Frd(dense, p) * FAM.frequency_response(t, dense))[0]
        assert s_ref * (1 - 1e-12) <= ours <= s_ref * 1.001, (i, s_ref, ours)


def test_uncertainty_margin_keeps_undersampled_peaks_out() -> None:
    """On the 400-point grid no loop that passes the |S| < 2 check has a true peak >= 2."""
    theta = FAM.from_unit(np.random.default_rng(11).random((300, 4)))
    loop = Frd(GRID, PLANT.frf(GRID)) * FAM.frequency_response(theta, GRID)
    rep = check_lti(
        Frd(GRID, PLANT.frf(GRID)),
        FAM.frequency_response(theta, GRID),
        FeasibilitySpec(),
        FAM.integrators,
    )
    dense = np.geomspace(1.0, 4990.0, 20000)
    s_true = np.abs(1 / (1 + PLANT.frf(dense) * FAM.frequency_response(theta, dense))).max(axis=1)
    z = np.array([closed_loop_unstable_count(PLANT, FAM.to_description(t).c_pre) for t in theta])
    assert rep.feasible.sum() > 20
    assert np.all(z[rep.feasible] == 0)
    assert np.all(s_true[rep.feasible] < 2.0)
    plain = sensitivity_peak(loop)
    print(
        f"plain interpolation: max true/estimated |S| ratio on feasible "
        f"{np.max(s_true[rep.feasible] / plain[rep.feasible]):.3f}"
    )


def test_check_lti_vectorised_equals_per_candidate() -> None:
    theta = FAM.from_unit(np.random.default_rng(5).random((40, 4)))
    spec = FeasibilitySpec(
        open_loop_limits=((1500.0, 3000.0, -12.0), (4000.0, 5000.0, -25.0)),
        sensitivity_bounds=((1.0, 20.0, -20.0),),
    )
    p = Frd(GRID, PLANT.frf(GRID))
    c = FAM.frequency_response(theta, GRID)
    rep = check_lti(p, c, spec)
    assert len(rep) == 40
    assert rep.feasible.any() and not rep.feasible.all()
    for i in range(40):
        one = check_lti(p, c[i], spec)
        assert one.feasible[0] == rep.feasible[i]
        assert one.reasons[0] == rep.reasons[i]
        assert one.s_peak_db[0] == pytest.approx(rep.s_peak_db[i])
        assert (not rep.feasible[i]) == bool(rep.reasons[i])


def test_reasons_name_the_failed_constraint() -> None:
    p = Frd(GRID, PLANT.frf(GRID))
    good = textbook_theta(MASS, 80.0)
    c = FAM.frequency_response(good, GRID)
    assert check_lti(p, c, FeasibilitySpec()).feasible[0]
    tight = FeasibilitySpec(modulus_margin_db=1.0)
    r = check_lti(p, c, tight).reasons[0]
    assert len(r) == 1 and r[0].startswith("modulus margin")
    lim = FeasibilitySpec(open_loop_limits=((50.0, 100.0, 0.0),))  # |L| > 1 below crossover
    r = check_lti(p, c, lim).reasons[0]
    assert len(r) == 1 and "in [50, 100] Hz" in r[0]


def test_band_edges_are_interpolated() -> None:
    f = np.array([1.0, 2.0, 3.0, 4.0])
    L = Frd(f, np.array([0.1, 0.2, 1.0, 0.3]) + 0j)
    # band [2.5, 2.75] lies inside one segment: |L| peaks at its right edge 0.2 + 0.75*0.8
    assert loop_gain_peak(L, 2.5, 2.75)[0] == pytest.approx(0.8)
    assert loop_gain_peak(L, 0.0, 10.0)[0] == pytest.approx(1.0)
    assert np.isnan(loop_gain_peak(L, 10.0, 20.0)[0])
    # |S| over a segment from -0.5 to -0.5+1j is 1/0.5 at its start
    seg = Frd(np.array([1.0, 2.0]), np.array([-0.5, -0.5 + 1j]))
    assert sensitivity_peak(seg)[0] == pytest.approx(2.0)
    # segment passing at distance 0.1 from -1 between grid points
    cross = Frd(np.array([1.0, 2.0]), np.array([-1.5 + 0.1j, -0.5 + 0.1j]))
    assert sensitivity_peak(cross)[0] == pytest.approx(10.0)


def test_weight_equals_modulus_margin_for_constant_weight() -> None:
    theta = FAM.from_unit(np.random.default_rng(9).random((60, 4)))
    p = Frd(GRID, PLANT.frf(GRID))
    c = FAM.frequency_response(theta, GRID)
    w = Frd(GRID, np.full(GRID.size, 0.5 + 0j))
    a = check_lti(p, c, FeasibilitySpec(modulus_margin_db=SIX_DB, s_interpolation="chord"))
    b = check_lti(p, c, FeasibilitySpec(modulus_margin_db=None, weight=w))
    np.testing.assert_array_equal(a.feasible, b.feasible)


def test_spec_rejects_bad_input() -> None:
    with pytest.raises(FrdError, match=r"open_loop_limits\[0\]"):
        FeasibilitySpec(open_loop_limits=((100.0, 50.0, -12.0),))
    with pytest.raises(FrdError, match=r"sensitivity_bounds\[0\]"):
        FeasibilitySpec(sensitivity_bounds=((1.0, 2.0),))  # type: ignore[arg-type]
    with pytest.raises(FrdError, match="modulus_margin_db"):
        FeasibilitySpec(modulus_margin_db=float("nan"))
    with pytest.raises(FrdError, match="plant.response"):
        p2 = Frd(GRID, np.ones((2, GRID.size)))
        check_lti(p2, np.ones(GRID.size), FeasibilitySpec())


def test_arc_follows_a_resonance_circle_between_lines() -> None:
    """Points of a circle (centre 1, radius 1) 1 rad apart, either side of its point nearest
    -1 (0, at distance 1): the chord between them passes 1.12 from -1, the arc exactly 1."""
    from optimizer.feasibility.nyquist import arc_distance, segment_distance

    th = np.pi + np.array([-1.5, -0.5, 0.5, 1.5])
    pts = (1.0 + np.exp(1j * th))[None, :]
    np.testing.assert_allclose(arc_distance(pts, -1.0)[0, 1], 1.0, rtol=1e-12)
    np.testing.assert_allclose(segment_distance(pts, -1.0)[0, 1], 2 - np.cos(0.5), rtol=1e-12)
    # collinear points: the chord itself
    line = np.array([[0.0 + 1j, 1.0 + 1j, 2.0 + 1j]])
    np.testing.assert_allclose(arc_distance(line, -1.0)[0], segment_distance(line, -1.0)[0])


def test_arc_resolves_a_step_only_where_chord_and_arc_wind_alike() -> None:
    """A segment spanning 60 deg of a circle: with -1 well outside the circle the arc model
    decides it; with -1 between the chord and the arc (the chord passes right of -1, the
    circle left of it, so the two wind differently) it must not; nor when the arc comes
    within the margin."""
    from optimizer.feasibility.nyquist import arc_resolves

    th = np.radians([90.0, 150.0, 210.0, 270.0])
    far = (0.3 + 0.5 * np.exp(1j * th))[None, :]
    assert arc_resolves(far, np.zeros((1, 3)))[0, 1]
    assert not arc_resolves(far, np.full((1, 3), 0.9))[0, 1]  # arc passes 0.8 + ... < margin
    lens = (-0.5 + 0.55 * np.exp(1j * th))[None, :]  # chord at x = -0.976, arc at -1.05
    assert segment_distance_left(lens) and not arc_resolves(lens, np.zeros((1, 3)))[0, 1]


def segment_distance_left(pts: np.ndarray) -> bool:
    """The chord of the middle segment passes right of -1 (so only the arc crosses it)."""
    a, b = pts[0, 1], pts[0, 2]
    return bool(a.real > -1.0 and b.real > -1.0)


def test_hull_distance_known_answers_and_dense_sample() -> None:
    from optimizer.feasibility.robustness import hull_distance

    sq = [np.array([3 + 1j]), np.array([3 - 1j]), np.array([5 + 1j]), np.array([5 - 1j])]
    np.testing.assert_allclose(hull_distance(sq, 0.0), 3.0)
    np.testing.assert_allclose(hull_distance(sq, 4.0), 0.0)
    rng = np.random.default_rng(5)
    pts = [rng.normal(size=200) + 1j * rng.normal(size=200) for _ in range(4)]
    w = rng.dirichlet(np.ones(4), size=(4000, 200))  # convex combinations
    sample = np.einsum("kni,in->kn", w, np.stack(pts))
    ours = hull_distance(pts, -1.0)
    assert np.all(ours <= np.min(np.abs(sample + 1.0), axis=0) + 1e-12)
    corners = np.min(np.abs(np.stack(pts) + 1.0), axis=0)
    assert np.all(ours <= corners + 1e-12)


def test_bias_segment_bound_holds_for_sampled_plants_of_the_set() -> None:
    """The |S| bound with the bias segments is the worst case over every plant of the set: for
    plants drawn on each line's segment, grown by its radius, the straight-line |S| between the
    lines never exceeds it, and it is no looser than the disk bound."""
    rng = np.random.default_rng(3)
    f = np.geomspace(20.0, 400.0, 60)
    c = PLANT.frf(f)
    bias = 0.08 * c * np.exp(1j * rng.uniform(-1, 1, f.size))
    seg_r = 0.01 * np.abs(c)
    theta = textbook_theta(MASS, 120.0)
    ctrl = FAM.frequency_response(theta[None, :], f)[0]
    loop = Frd(f, (c * ctrl)[None, :])
    disk = np.abs(ctrl) * (np.abs(bias) + seg_r)
    seg = ((c * ctrl)[None, :], (ctrl * bias)[None, :])
    rho = (np.abs(ctrl) * seg_r)[None, :]
    both = sensitivity_peak(
        loop, radius=disk[None, :], interpolation="arc", bias=seg, bias_radius=rho
    )[0]
    only_disk = sensitivity_peak(loop, radius=disk[None, :], interpolation="arc")[0]
    assert both <= only_disk
    t = rng.uniform(-1, 1, (500, f.size))
    e = (
        seg_r
        * np.sqrt(rng.uniform(0, 1, (500, f.size)))
        * np.exp(2j * np.pi * rng.random((500, f.size)))
    )
    plants = c + t * bias + e
    s = sensitivity_peak(Frd(f, plants * ctrl))
    assert np.max(s) <= both
    assert np.max(s) > 0.9 * both  # and the bound is not far from the sampled worst case


def test_bias_hull_bound_evaluated_near_the_peak_only_equals_the_dense_bound() -> None:
    """The hull bound is evaluated only on segments that can lower the minimum distance; the
    |S| peak must be exactly the one of the dense evaluation (every segment, as written in
    the docstring of ``sensitivity_peak``), for many loops, bands and uncertainty factors."""
    from optimizer.feasibility.nyquist import arc_distance, interpolation_uncertainty
    from optimizer.feasibility.nyquist import segment_distance as seg_dist
    from optimizer.feasibility.robustness import hull_distance

    rng = np.random.default_rng(11)
    f = np.geomspace(10.0, 2000.0, 120)
    c = PLANT.frf(f)
    theta = np.array([textbook_theta(MASS, fc) for fc in rng.uniform(60.0, 260.0, 300)])
    ctrl = FAM.frequency_response(theta, f)
    resp = c * ctrl
    mid = resp
    scale = rng.uniform(0.05, 0.6, (theta.shape[0], 1))  # some loops' sets reach -1
    half = scale * resp * np.exp(1j * rng.uniform(-1, 1, resp.shape))
    rho = 0.02 * np.abs(resp)
    disk = np.abs(half) + rho
    kinds: set[bool] = set()
    for uf, band in ((0.0, (0.0, np.inf)), (1.0, (30.0, 500.0)), (0.5, (100.0, 101.0))):
        # the array operations (the compiled pass is held to them in test_compiled_check.py)
        ours = sensitivity_peak(Frd(f, resp), band[0], band[1], uf, disk, "arc", (mid, half),
                                rho, compiled=False)  # fmt: skip
        arc = arc_distance(resp, -1.0)
        unc = uf * interpolation_uncertainty(resp)
        d = arc - unc - np.maximum(disk[:, 1:], disk[:, :-1])
        lo, hi, blo, bhi = mid[:, :-1], mid[:, 1:], half[:, :-1], half[:, 1:]
        hull = hull_distance([lo - blo, lo + blo, hi - bhi, hi + bhi])
        sag = np.maximum(seg_dist(resp, -1.0) - arc, 0.0)
        seg = hull - sag - np.maximum(rho[:, 1:], rho[:, :-1]) - unc
        overlap = (f[1:] >= band[0]) & (f[:-1] <= band[1])
        dmin = np.min(np.maximum(d, seg)[:, overlap], axis=1)
        dense = np.where(dmin > 0.0, 1.0 / np.maximum(dmin, 1e-300), np.inf)
        np.testing.assert_array_equal(ours, dense)
        kinds |= {bool(x) for x in np.isfinite(ours)}
    assert kinds == {True, False}  # finite peaks and sets that reach -1 both occurred


def _two_frfs_and_candidates(seed: int, n: int):
    """A measured FRF of PLANT, a second one 6 % off in phase-random directions, their plant
    set, and ``n`` PID candidates scattered around textbook designs (both sides of the
    margin)."""
    from optimizer.feasibility.uncertainty import plant_set

    rng = np.random.default_rng(seed)
    f = np.geomspace(10.0, 4000.0, 300)
    first = Frd(f, PLANT.frf(f))
    second = Frd(f, first.response * (1.0 + 0.06 * np.exp(1j * rng.uniform(-1, 1, f.size))))
    pset = plant_set(first, second)
    base = np.array([textbook_theta(MASS, fc) for fc in rng.uniform(40.0, 400.0, n)])
    theta = np.clip(base * np.exp(rng.uniform(-1.0, 1.0, base.shape)), FAM.lower, FAM.upper)
    return f, first, second, pset, theta


def test_the_lti_checkers_sensitivity_floor_screen_keeps_every_verdict() -> None:
    """The checker rejects candidates whose |S| floor at the lines breaks the modulus margin
    without the full check (``sensitivity_floor``): on a plant set with bias segments (a second
    FRF at another amplitude) its verdicts equal the full check's for candidates on both
    sides of the margin, and the floor never exceeds the full check's |S| peak."""
    from optimizer.feasibility.checkers import FLOOR_MARK, check_family, lti_checker
    from optimizer.feasibility.robustness import sensitivity_floor

    f, first, second, pset, theta = _two_frfs_and_candidates(5, 600)
    spec = FeasibilitySpec()
    screened = lti_checker(spec, second)(first, FAM, theta)
    full = check_family(first, FAM, theta, spec, pset)
    np.testing.assert_array_equal(screened.feasible, full.feasible)
    floor = sensitivity_floor(pset, FAM.frequency_response(theta, f))
    assert np.all(floor <= 10.0 ** (full.s_peak_db / 20.0) * (1 + 1e-12))
    by_floor = np.array([FLOOR_MARK in " ".join(r) for r in screened.reasons])
    # both kinds occurred: accepted ones, and rejections the screen decided alone
    assert 0 < np.count_nonzero(full.feasible) and 0 < np.count_nonzero(by_floor)
    assert not np.any(by_floor & full.feasible)


def _screen_reference(
    pset, c: np.ndarray, unc: float, at_least: float, every_segment: bool = False
) -> np.ndarray:
    """The segment screen from the full check's numpy pieces on the whole curve (the arcs,
    chord allowances and radii of every segment, then the hull bound), read at the segments
    next to the four least local minima of the floor's distance (or at every segment)."""
    from optimizer.feasibility.nyquist import arc_distance, interpolation_uncertainty
    from optimizer.feasibility.robustness import _hull_bound

    n, nf = c.shape
    loop = c * pset.nominal.response[None, :]
    m = c * pset.bias_centre[None, :]
    near = np.maximum(np.abs(1.0 + loop), np.abs(1.0 + m))
    local = np.ones(near.shape, dtype=bool)
    local[:, 1:] &= near[:, 1:] <= near[:, :-1]
    local[:, :-1] &= near[:, :-1] <= near[:, 1:]
    lines = np.argpartition(np.where(local, near, np.inf), 3, axis=1)[:, :4]
    k = np.clip(lines[:, :, None] + np.arange(-2, 2), 0, nf - 2).reshape(n, -1)
    if every_segment:
        k = np.broadcast_to(np.arange(nf - 1), (n, nf - 1))
    rows = np.broadcast_to(np.arange(n)[:, None], k.shape)
    arc = arc_distance(loop)[rows, k]
    allowance = unc * interpolation_uncertainty(loop)[rows, k]
    rad = np.abs(c) * pset.nominal_radius[None, :]
    d = arc - allowance - np.maximum(rad[rows, k], rad[rows, k + 1])
    limit = np.inf if at_least <= 0.0 else 1.0 / at_least
    seg = _hull_bound(loop, arc, allowance, m, c * pset.bias[None, :],
                      np.abs(c) * pset.bias_radius[None, :], rows, k)  # fmt: skip
    dist = np.where(d <= limit, np.maximum(d, seg), d)
    dmin = np.min(np.where(np.isnan(dist), np.inf, dist), axis=1)
    with np.errstate(divide="ignore"):
        bound = np.where(dmin > 0.0, 1.0 / np.maximum(dmin, 1e-300), np.inf)
    return np.where(dmin <= limit, bound, 0.0)


@pytest.mark.parametrize("unc", [0.0, 0.5])
def test_the_compiled_segment_screen_equals_the_checks_numpy_formulas(unc: float) -> None:
    """The compiled screen (``segment_screen.segment_distance_bound`` behind
    ``sensitivity_screen``) gives the numpy formulas' values to 1e-12 on candidates on both
    sides of the margin, with and without the chord allowance and the ``at_least`` cut."""
    from optimizer.feasibility.robustness import sensitivity_screen

    f, _, _, pset, theta = _two_frfs_and_candidates(11, 600)
    c = FAM.frequency_response(theta, f)
    for at_least in (0.0, 2.0):
        ref = _screen_reference(pset, c, unc, at_least)
        got = sensitivity_screen(pset, c, unc, at_least)
        np.testing.assert_array_equal(got == 0.0, ref == 0.0)
        np.testing.assert_allclose(got, ref, rtol=1e-12)
        # both sides of the margin among the worked-out ones
        assert 50 < np.count_nonzero(ref >= 2.0) < 550


def test_the_compiled_segment_screen_on_every_segment_equals_the_whole_curve() -> None:
    """With as many minima as lines the compiled screen covers every segment, the two at the
    grid's ends included (their arcs use the one neighbour there is), and gives the whole
    curve's least distance of the numpy formulas."""
    from optimizer.feasibility.robustness import sensitivity_screen
    from optimizer.feasibility.uncertainty import plant_set

    rng = np.random.default_rng(2)
    f = np.geomspace(10.0, 4000.0, 40)
    first = Frd(f, PLANT.frf(f))
    second = Frd(f, first.response * (1.0 + 0.06 * np.exp(1j * rng.uniform(-1, 1, f.size))))
    pset = plant_set(first, second)
    c = FAM.frequency_response(FAM.from_unit(rng.random((30, 4))), f)
    got = sensitivity_screen(pset, c, 0.5, minima=f.size)
    ref = _screen_reference(pset, c, 0.5, 0.0, every_segment=True)
    np.testing.assert_allclose(got, ref, rtol=1e-12)


@pytest.mark.parametrize("unc", [0.0, 0.5])
def test_the_lti_checkers_segment_screen_keeps_every_verdict(unc: float) -> None:
    """After the floor the checker rejects, without the full check, candidates whose |S| bound
    on the segments nearest -1 breaks the margin (``sensitivity_screen``): its verdicts equal
    the full check's on candidates on both sides of the margin (with and without the chord
    allowance), the bound never exceeds the full check's peak, and it is exact on the segments
    it evaluates (all of them: the full check's own peak)."""
    from optimizer.feasibility.checkers import SEGMENT_MARK, check_family, lti_checker
    from optimizer.feasibility.robustness import sensitivity_floor, sensitivity_screen

    f, first, second, pset, theta = _two_frfs_and_candidates(7, 800)
    spec = FeasibilitySpec(s_uncertainty_factor=unc)
    checker = lti_checker(spec, second)
    screened = checker(first, FAM, theta)
    full = check_family(first, FAM, theta, spec, pset)
    np.testing.assert_array_equal(screened.feasible, full.feasible)
    c = FAM.frequency_response(theta, f)
    bound = sensitivity_screen(pset, c, unc)
    peak = 10.0 ** (full.s_peak_db / 20.0)
    # compared as distances to -1 (1 / |S|), whose rounding is absolute (~1e-16)
    assert np.all(1.0 / bound >= 1.0 / peak - 1e-12)
    assert np.all(1.0 / bound <= 1.0 / sensitivity_floor(pset, c) + 1e-12)  # the floor's too
    # with at_least, the bound is the same where it reaches it and 0 below
    cut = sensitivity_screen(pset, c, unc, at_least=2.0)
    np.testing.assert_array_equal(cut, np.where(bound >= 2.0, bound, 0.0))
    by_segments = np.array([SEGMENT_MARK in " ".join(r) for r in screened.reasons])
    # both kinds occurred: accepted ones, and rejections the segments decided after the floor
    assert 0 < np.count_nonzero(full.feasible) and 20 < np.count_nonzero(by_segments)
    assert not np.any(by_segments & full.feasible)
    # the screen alone: every candidate it leaves undecided is checked in full, none is lost
    undecided = checker.screen(first, FAM, theta).feasible
    assert np.all(undecided[full.feasible])
    assert np.count_nonzero(undecided & ~full.feasible) < 0.2 * np.count_nonzero(~full.feasible)
