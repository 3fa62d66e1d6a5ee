"""Pluggable feasibility checks: LTI default, HIGS certificate, and the tuner using them."""

from __future__ import annotations

import numpy as np
import pytest

from hal.backends.sim import SimAxis
from optimizer.experiment_client import AxisClient
from optimizer.families.higs import HigsFamily
from optimizer.families.pid import PidFamily
from optimizer.feasibility.checkers import (
    FLOOR_MARK,
    SEGMENT_MARK,
    Verdicts,
    higs_checker,
    lti_checker,
)
from optimizer.feasibility.circle import CERTIFIED, certify_family
from optimizer.feasibility.low_frequency import low_grid
from optimizer.feasibility.robustness import FeasibilitySpec, check_lti
from optimizer.feasibility.uncertainty import plant_set
from optimizer.frf_data import Frd
from optimizer.settling_tuner import SettlingTuner, TunerCallbacks, TunerConfig
from optimizer.studies.headline import HeadlineConfig, forward_back

FS = 10_000.0
GRID = np.geomspace(2.0, 4000.0, 400)


@pytest.fixture(scope="module")
def axis_plant():
    axis = SimAxis("wb-ref")
    axis.configure()
    axis.activate()
    return axis, Frd(GRID, axis.stage.true_frf(GRID))


def test_lti_checker_is_check_lti(axis_plant) -> None:
    _, plant = axis_plant
    fam = PidFamily(FS)
    theta = fam.from_unit(np.random.default_rng(1).random((300, fam.dim)))
    v = lti_checker()(plant, fam, theta)
    fl = low_grid(float(GRID[0]))
    rep = check_lti(
        plant, Frd(GRID, fam.frequency_response(theta, GRID)), FeasibilitySpec(),
        plants=plant_set(plant), controller_low=Frd(fl, fam.frequency_response(theta, fl)),
    )  # fmt: skip
    np.testing.assert_array_equal(v.feasible, rep.feasible)
    # the candidates the |S| floor at the lines or the segments nearest -1 reject skip the full
    # check and carry that reason alone; the full check fails them on the modulus margin too;
    # the rest carry its own
    floor = np.array([any(FLOOR_MARK in r for r in rs) for rs in v.reasons])
    segments = np.array([any(SEGMENT_MARK in r for r in rs) for rs in v.reasons])
    assert 0 < floor.sum() < (~v.feasible).sum() and 0 < segments.sum()
    for rs, full, screened in zip(v.reasons, rep.reasons, floor | segments, strict=True):
        if screened:
            assert len(rs) == 1 and any(r.startswith("modulus margin") for r in full)
        else:
            assert rs == full
    assert 0 < v.feasible.sum() < theta.shape[0]  # the sample is informative
    assert v.status is None
    assert all(bool(r) != bool(ok) for r, ok in zip(v.reasons, v.feasible, strict=True))


def test_higs_checker_is_certificate_and_df_robustness(axis_plant) -> None:
    _, plant = axis_plant
    fam = HigsFamily(FS)
    theta = fam.from_unit(np.random.default_rng(2).random((600, fam.dim)))
    cert = certify_family(fam, theta, plant)
    plain = higs_checker(None)(plant, fam, theta)
    np.testing.assert_array_equal(plain.feasible, cert.status == CERTIFIED)
    np.testing.assert_array_equal(plain.status, cert.status)
    for s, r in zip(plain.status, plain.reasons, strict=True):
        assert (s == CERTIFIED) == (not r)
        assert all(x.startswith(f"{s}: ") for x in r)
    spec = FeasibilitySpec()
    robust = higs_checker(spec)(plant, fam, theta)
    df = check_lti(plant, Frd(GRID, fam.describing_response(theta, GRID)), spec, 1)
    np.testing.assert_array_equal(robust.feasible, plain.feasible & df.feasible)
    # the robustness spec removes certified candidates, with a reason saying so
    dropped = np.flatnonzero(plain.feasible & ~robust.feasible)
    assert dropped.size > 0
    assert all(robust.reasons[i][0].startswith("describing function: ") for i in dropped)


def test_tuner_asks_the_axis_only_for_accepted_candidates(axis_plant) -> None:
    axis, plant = axis_plant
    fam = HigsFamily(FS)
    asked: list[np.ndarray] = []
    seen: list[dict] = []

    def only_small_gain(p: Frd, family, thetas: np.ndarray) -> Verdicts:
        base = higs_checker(None)(p, family, thetas)
        ok = base.feasible & (thetas[:, 0] < 3e5)
        reasons = [
            r if o else [*r, "test: k >= 3e5"] for r, o in zip(base.reasons, ok, strict=True)
        ]
        return Verdicts(ok, reasons, base.status)

    cb = TunerCallbacks(
        on_feasibility=seen.append,
        on_experiment=lambda d: asked.append(d["measurement"].theta),
    )
    cfg = TunerConfig(max_experiments=15, job_id="chk", ff_gains=(0, 0, 1.44, 0, 0))
    traj = forward_back(HeadlineConfig(dwell_s=0.03))
    tuner = SettlingTuner(AxisClient(axis), fam, plant, traj, config=cfg, callbacks=cb,
                          checker=only_small_gain)  # fmt: skip
    res = tuner.run()
    assert res.experiments == len(asked) > 0
    verdict = {
        SettlingTuner.key(t): bool(ok)
        for d in seen
        for t, ok in zip(d["theta"], d["feasible"], strict=True)
    }
    assert all(verdict[SettlingTuner.key(t)] for t in asked)
    assert all(t[0] < 3e5 for t in asked)
    assert sum(res.status_counts.values()) == res.feasibility_checks
    assert res.infeasible == sum(int((~d["feasible"]).sum()) for d in seen)
    assert all(d["status"] is not None for d in seen)


def test_a_job_builds_its_plant_set_once(axis_plant, monkeypatch) -> None:
    """TuningContext.plants is what the LTI and HIGS certificates use: the checkers build no
    second set for the job's FRF, and judge as a checker that builds its own."""
    import optimizer.feasibility.checkers as checkers
    from optimizer.tuning.method import TuningContext

    _, plant = axis_plant
    second = Frd(GRID, plant.response * (1 + 0.05 * GRID[0] / GRID))
    ctx = TuningContext(FS, plant, 1.5, np.zeros(5), FeasibilitySpec(), 0, second)
    fam = PidFamily(FS)
    theta = fam.from_unit(np.random.default_rng(2).random((200, fam.dim)))
    own = lti_checker(FeasibilitySpec(), second=second)(plant, fam, theta)
    hfam = HigsFamily(FS)
    htheta = hfam.from_unit(np.random.default_rng(2).random((100, hfam.dim)))
    hown = higs_checker(second=second)(plant, hfam, htheta)

    def built(*args, **kwargs):
        raise AssertionError("plant set built again")

    monkeypatch.setattr(checkers, "plant_set", built)
    v = ctx.lti_certificate()(plant, fam, theta)
    np.testing.assert_array_equal(v.feasible, own.feasible)
    assert 0 < v.feasible.sum() < theta.shape[0]
    h = higs_checker(second=second, plants=ctx.plants)(plant, hfam, htheta)
    np.testing.assert_array_equal(h.feasible, hown.feasible)


def test_the_tuner_finds_the_same_first_feasible_through_the_screen(axis_plant) -> None:
    """With a screened checker the tuner screens a chunk and fully checks only what the screen
    leaves, in order, until one passes: the row it finds is the one the full verdicts give,
    for candidates ordered so that the first feasible lies deep in the list, and the full
    check sees a few of them, not all."""
    from optimizer.feasibility.checkers import ScreenedChecker, check_family
    from optimizer.settling_tuner import _CERTIFY_FIRST, _CERTIFY_MAX

    axis, plant = axis_plant
    fam = PidFamily(FS)
    rng = np.random.default_rng(4)
    theta = fam.from_unit(rng.random((600, fam.dim)))
    truth = check_family(plant, fam, theta, FeasibilitySpec(), plant_set(plant)).feasible
    # the infeasible first (as a search at the certified set's edge proposes them), then a mix
    head = np.flatnonzero(~truth)[:150]
    order = np.r_[head, rng.permutation(np.setdiff1d(np.arange(600), head))]
    cand = theta[order]
    expected = int(np.flatnonzero(truth[order])[0])
    assert expected >= 150
    checker = lti_checker()
    assert isinstance(checker, ScreenedChecker)
    fully: list[int] = []
    full = checker._full
    checker._full = lambda *a: (fully.append(len(a[2])), full(*a))[1]
    seen: list[int] = []
    scr = checker._screen
    checker._screen = lambda *a: (seen.append(len(a[2])), scr(*a))[1]
    traj = forward_back(HeadlineConfig(dwell_s=0.03))
    cfg = TunerConfig(max_experiments=5, job_id="first")
    screened = SettlingTuner(AxisClient(axis), fam, plant, traj, config=cfg, checker=checker)
    assert screened._first_feasible(cand, skip_measured=False) == expected
    assert 0 < sum(fully) < expected / 3  # the rows the screen cannot decide (unstable ones)
    # each row screened once, in the growing chunks up to the one holding the answer (the full
    # check of an undecided row does not screen it again)
    ends = np.cumsum([min(_CERTIFY_FIRST * 2**i, _CERTIFY_MAX) for i in range(20)])
    assert sum(seen) == int(ends[np.searchsorted(ends, expected + 1)])
    # a checker without a screen: every chunk checked in full, the same row
    plain = SettlingTuner(AxisClient(axis), fam, plant, traj, config=cfg,
                          checker=lambda p, f, t: lti_checker()(p, f, t))  # fmt: skip
    assert plain._first_feasible(cand, skip_measured=False) == expected
    # every screened rejection is a verdict of the checker, cached and counted
    assert screened.feasibility_checks == len(screened._feasible_cache) > expected
    assert all(not ok for k, ok in screened._feasible_cache.items()
               if k != SettlingTuner.key(cand[expected]))  # fmt: skip
