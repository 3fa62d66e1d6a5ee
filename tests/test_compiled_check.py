"""The certificate's compiled full check (``optimizer.feasibility.compiled_check``) against the
array operations it replaces on the certificate's path: the Nyquist test with plant disks, the
``|S|`` bound with bias segments and the low-end box; values to 1e-12, verdicts and reasons one
for one, on candidates on both sides of every test."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer.feasibility import low_frequency as lf
from optimizer.feasibility import robustness as rb
from optimizer.feasibility.checkers import check_family
from optimizer.feasibility.nyquist import NyquistOptions, Reason, nyquist_test
from optimizer.feasibility.robustness import FeasibilitySpec, sensitivity_peak
from optimizer.feasibility.uncertainty import plant_set
from optimizer.frf_data import Frd
from tests.test_robustness import FAM, PLANT, _two_frfs_and_candidates


def _reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make :func:`check_lti` run the array operations (``compiled=False``) everywhere."""
    for mod, name in ((rb, "nyquist_test"), (rb, "low_end_sensitivity"), (rb, "_arc_peak")):
        real = getattr(mod, name)

        def plain(*a, _real=real, **k):
            k["compiled"] = False
            return _real(*a, **k)

        monkeypatch.setattr(mod, name, plain)


def _loops(seed: int, n: int, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PID loops on PLANT over the whole box (stable, unstable and undecidable ones) and the
    disks' radius of a 10 % plant uncertainty."""
    rng = np.random.default_rng(seed)
    c = FAM.frequency_response(FAM.from_unit(rng.random((n, 4))), f)
    loop = PLANT.frf(f)[None, :] * c
    return loop, 0.1 * np.abs(loop) * rng.uniform(0.2, 1.5, (n, 1))


@pytest.mark.parametrize("near_dc", [False, True])
def test_the_compiled_nyquist_test_gives_the_array_operations_codes(near_dc: bool) -> None:
    f = np.geomspace(1.0, 4990.0, 300)
    loop, radius = _loops(3, 1500, f)
    seen: set[int] = set()
    for n0, unstable in ((2, 0), (1, 0), (0, 1), (3, 2)):
        for opt in (NyquistOptions(), NyquistOptions(arc_between_lines=False, near_unity=0.7)):
            frd = Frd(f, loop)
            ours = nyquist_test(frd, n0, unstable, opt, radius=radius, near_dc=near_dc)
            ref = nyquist_test(frd, n0, unstable, opt, radius=radius, near_dc=near_dc,
                               compiled=False)  # fmt: skip
            np.testing.assert_array_equal(ours.reason, ref.reason)
            np.testing.assert_array_equal(ours.stable, ref.stable)
            np.testing.assert_array_equal(ours.decided, ref.decided)
            np.testing.assert_array_equal(ours.encirclements, ref.encirclements)
            np.testing.assert_array_equal(ours.closed_loop_unstable, ref.closed_loop_unstable)
            seen |= {int(r) for r in ref.reason}
    # stable, unstable and the undecidable kinds the box produces all occurred
    assert {Reason.STABLE, Reason.UNSTABLE, Reason.COARSE_PHASE_STEP} <= seen
    assert len(seen) >= 4


@pytest.mark.parametrize("uf", [0.0, 0.7])
def test_the_compiled_bias_bound_equals_the_array_operations(uf: float) -> None:
    rng = np.random.default_rng(8)
    f = np.geomspace(10.0, 2000.0, 150)
    loop, radius = _loops(5, 800, f)
    half = rng.uniform(0.05, 0.6, (loop.shape[0], 1)) * loop * np.exp(1j * rng.uniform(-1, 1))
    rho = 0.02 * np.abs(loop)
    kinds: set[bool] = set()
    for band in ((0.0, np.inf), (30.0, 500.0), (100.0, 101.0), (5000.0, 6000.0)):
        args = (Frd(f, loop), band[0], band[1], uf, radius + np.abs(half), "arc",
                (loop, half), rho)  # fmt: skip
        ours = sensitivity_peak(*args)
        ref = sensitivity_peak(*args, compiled=False)
        np.testing.assert_array_equal(np.isinf(ours), np.isinf(ref))
        np.testing.assert_array_equal(np.isnan(ours), np.isnan(ref))
        finite = np.isfinite(ref)
        np.testing.assert_allclose(ours[finite], ref[finite], rtol=1e-12)
        kinds |= {bool(x) for x in finite}
    assert kinds == {True, False}  # finite peaks and sets that reach -1 both occurred


def test_the_compiled_bias_bound_keeps_numpys_nan_rules() -> None:
    f = np.geomspace(10.0, 2000.0, 60)
    loop, radius = _loops(6, 4, f)
    half, rho = 0.2 * loop, 0.02 * np.abs(loop)
    radius[0, 10] = np.nan  # a NaN disk bound in the band: NaN
    half[1, 30] = np.nan  # a NaN hull bound where it is evaluated (or not: numpy's rule)
    args = (Frd(f, loop), 0.0, np.inf, 0.5, radius, "arc", (loop, half), rho)
    ours, ref = sensitivity_peak(*args), sensitivity_peak(*args, compiled=False)
    np.testing.assert_array_equal(np.isnan(ours), np.isnan(ref))
    np.testing.assert_array_equal(np.isinf(ours), np.isinf(ref))
    assert np.isinf(ours[0])  # NaN distance: |S| taken as unbounded, never as small


def test_the_compiled_low_end_box_equals_the_array_operations() -> None:
    f, first, _, pset, theta = _two_frfs_and_candidates(9, 400)
    fl = lf.low_grid(float(f[0]), pset.low.options)
    c = FAM.frequency_response(theta, fl)
    # -C inside the box at some lines: inf there
    re_lo, re_hi, im_lo, im_hi = lf._box(pset.low, 2 * np.pi * fl)
    inside = -(0.5 * (re_lo + re_hi) + 0.5j * (im_lo + im_hi))
    c = np.concatenate([c, np.where(np.arange(fl.size) % 3 == 0, inside, c[:50])])
    ours = lf.low_end_sensitivity(pset.low, fl, c)
    ref = lf.low_end_sensitivity(pset.low, fl, c, compiled=False)
    np.testing.assert_array_equal(np.isinf(ours), np.isinf(ref))
    finite = np.isfinite(ref)
    np.testing.assert_allclose(ours[finite], ref[finite], rtol=1e-12)
    assert 0 < np.count_nonzero(~finite)


def test_the_checks_verdicts_and_reasons_equal_the_array_operations(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    f, first, _, pset, theta = _two_frfs_and_candidates(12, 700)
    spec = FeasibilitySpec(sensitivity_bounds=((20.0, 200.0, 5.0),))
    ours = check_family(first, FAM, theta, spec, pset)
    one = [check_family(first, FAM, theta[i : i + 1], spec, pset) for i in range(40)]
    _reference(monkeypatch)
    ref = check_family(first, FAM, theta, spec, pset)
    np.testing.assert_array_equal(ours.feasible, ref.feasible)
    assert ours.reasons == ref.reasons
    np.testing.assert_allclose(ours.s_peak_db, ref.s_peak_db, rtol=1e-12, atol=1e-12)
    # one candidate at a time (the tuner's call) gives the batch's verdicts
    assert [bool(r.feasible[0]) for r in one] == [bool(x) for x in ours.feasible[:40]]
    assert 50 < np.count_nonzero(ref.feasible) < 650
    # every part of the check rejected some: the margin, the band bound, Nyquist's verdicts
    kinds = {r.split(" ")[0].rstrip(":") for rs in ref.reasons for r in rs}
    assert {"modulus", "|S|", "undecidable", "unstable"} <= kinds


def test_without_a_second_frf_the_check_is_unchanged(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(1)
    f = np.geomspace(10.0, 4000.0, 250)
    first = Frd(f, PLANT.frf(f))
    pset = plant_set(first)
    theta = FAM.from_unit(rng.random((300, 4)))
    ours = check_family(first, FAM, theta, FeasibilitySpec(), pset)
    _reference(monkeypatch)
    ref = check_family(first, FAM, theta, FeasibilitySpec(), pset)
    np.testing.assert_array_equal(ours.feasible, ref.feasible)
    assert ours.reasons == ref.reasons
    assert 0 < np.count_nonzero(ref.feasible) < 300


def test_the_kernels_reason_codes_are_nyquists() -> None:
    from optimizer.feasibility import compiled_check as cc

    codes = {"STABLE": cc._STABLE, "UNSTABLE": cc._UNSTABLE, "NON_FINITE": cc._NON_FINITE,
             "HIGH_END_GAIN": cc._HIGH_END_GAIN, "LOW_END_NOT_ASYMPTOTIC": cc._LOW_END,
             "COARSE_PHASE_STEP": cc._COARSE_PHASE, "NEAR_CRITICAL_POINT": cc._NEAR_CRITICAL,
             "COARSE_SPACING": cc._COARSE_SPACING}  # fmt: skip
    assert codes == {r.name: int(r) for r in Reason}


def test_two_line_curves_and_broadcast_controllers_give_the_array_results() -> None:
    """A two-line curve (too short for the kernel's arcs) and a controller constant over the
    low grid ``(n, 1)`` give what the array operations give."""
    f = np.array([1.0, 1.5])
    for resp in ([[-1.2 + 0.3j, -0.9 + 0.1j]], [[-0.9 + 0.4j, -0.9 - 0.4j]]):
        for n0, opt in ((1, NyquistOptions()), (0, NyquistOptions(arc_between_lines=False))):
            args = (Frd(f, np.array(resp)), n0, 0, opt)
            ours = nyquist_test(*args, radius=0.0)
            ref = nyquist_test(*args, radius=0.0, compiled=False)
            np.testing.assert_array_equal(ours.reason, ref.reason)
    _, _, _, pset, _ = _two_frfs_and_candidates(9, 2)
    fl = lf.low_grid(float(pset.plant.frequencies_hz[0]), pset.low.options)
    c = np.array([[2e3 + 1e3j], [5e4 - 2e4j]])
    ours = lf.low_end_sensitivity(pset.low, fl, c)
    ref = lf.low_end_sensitivity(pset.low, fl, c, compiled=False)
    assert ours.shape == ref.shape == (2, fl.size)
    np.testing.assert_allclose(ours, ref, rtol=1e-12)
