"""Cascaded settling-time tuner on the in-process simulated wb-ref axis."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hal.backends.sim import SimAxis
from hal.messages import ExperimentRequest
from optimizer import metrics
from optimizer.baselines.loop_shaping import loop_shaping_tune
from optimizer.experiment_client import (
    AxisClient,
    ExperimentClient,
    ReplayingClient,
    ReplayMismatch,
)
from optimizer.families.pid import WIDE_LOWER, WIDE_UPPER, PidFamily
from optimizer.feasibility.checkers import check_family
from optimizer.identification import estimate_mass
from optimizer.settling_tuner import SettlingTuner, TunerCallbacks, TunerConfig, estimate_search_box
from optimizer.studies.headline import (
    HeadlineConfig,
    forward_back,
    measure_plant,
)
from tests.recording_client import Recorder


def _fresh_client() -> AxisClient:
    axis = SimAxis("wb-ref")
    axis.configure()
    axis.activate()
    return AxisClient(axis)


@pytest.fixture(scope="module")
def setup():
    client = _fresh_client()
    cfg = HeadlineConfig()
    plant = measure_plant(client, cfg, "t")
    mass = estimate_mass(plant, cfg.mass_band_hz)
    fs = client.info().fs_hz
    lo, hi = estimate_search_box(
        lambda a, b: PidFamily(fs, lower=a, upper=b), WIDE_LOWER, WIDE_UPPER, plant, cfg.spec
    )
    family = PidFamily(fs, lower=lo, upper=hi)
    ff = (0.0, 0.0, mass, 0.0, 0.0)
    return {"plant": plant, "family": family, "ff": ff, "traj": forward_back(cfg), "cfg": cfg}


def _tuner(setup, client, budget, per_tau=None, callbacks=None, **kw) -> SettlingTuner:
    cfg = TunerConfig(
        max_experiments=budget, max_experiments_per_tau=per_tau or budget, ff_gains=setup["ff"],
        job_id="test", **kw,
    )  # fmt: skip
    return SettlingTuner(
        client, setup["family"], setup["plant"], setup["traj"], setup["cfg"].spec, cfg, callbacks
    )


def _theta_key(req: ExperimentRequest) -> bytes:
    return req.controller.c_pre.tobytes()


def test_client_adapters_satisfy_the_protocol():
    assert isinstance(_fresh_client(), ExperimentClient)
    assert isinstance(ReplayingClient([]), ExperimentClient)


def test_beats_loop_shaping_within_a_small_budget(setup):
    family, plant = setup["family"], setup["plant"]
    ls = loop_shaping_tune(family, plant, setup["cfg"].spec)
    client = _fresh_client()
    tuner = _tuner(setup, client, budget=130, per_tau=100)
    res = tuner.run()
    assert res.theta is not None and res.experiments <= 130
    # the LS controller on the same axis and task, same noise seed as the tuner's first run
    ls_tuner = _tuner(setup, _fresh_client(), budget=1)
    t_ls = ls_tuner.measure(ls.theta).settling_time_s
    assert np.isfinite(t_ls)
    assert res.settling_time_s < t_ls
    # the reported settling time is the smallest worst case over everything measured
    best = tuner.measured[tuner.key(res.theta)]
    assert best.settling_time_s == res.settling_time_s
    assert res.settling_time_s == min(m.settling_time_s for m in tuner.measured.values())
    assert res.history and res.history[0]["tau"] == tuner.tau_hi


def test_never_measures_a_theta_twice_and_reuses_stored_traces(setup):
    rec = Recorder(_fresh_client())
    tuner = _tuner(setup, rec, budget=140, per_tau=100)
    res = tuner.run()
    keys = [_theta_key(r) for r in rec.requests]
    assert len(keys) == len(set(keys)) == res.experiments == rec.inner.executions
    assert len({r.experiment_id for r in rec.requests}) == len(keys)
    # the first DIRECT run reached tau_hi; the second re-asks its centre: answered from the cache
    assert res.history[0]["reached"] and res.experiments == 140
    assert res.cache_hits >= 1


def test_infeasible_candidates_never_reach_the_axis(setup):
    verdicts: dict[bytes, bool] = {}

    def on_feas(ev):
        for t, ok in zip(ev["theta"], ev["feasible"], strict=True):
            verdicts[SettlingTuner.key(t)] = bool(ok)

    measured: list[np.ndarray] = []
    cbs = TunerCallbacks(
        on_feasibility=on_feas, on_experiment=lambda ev: measured.append(ev["measurement"].theta)
    )
    rec = Recorder(_fresh_client())
    res = _tuner(setup, rec, budget=80, per_tau=40, callbacks=cbs).run()
    assert res.infeasible > 0 and sum(not v for v in verdicts.values()) == res.infeasible
    assert len(measured) == len(rec.requests) == res.experiments
    assert all(verdicts[SettlingTuner.key(t)] for t in measured)
    # independent re-check of what reached the axis
    fam = setup["family"]
    rep = check_family(setup["plant"], fam, np.array(measured), setup["cfg"].spec)
    assert rep.feasible.all()
    # and asking for an infeasible point directly is refused before it reaches the axis
    bad = next(k for k, ok in verdicts.items() if not ok)
    before = rec.inner.executions
    with pytest.raises(ValueError, match="^theta: rejected by the FRF feasibility check"):
        _tuner(setup, rec, budget=1).measure(np.frombuffer(bad, dtype=float))
    assert rec.inner.executions == before


def test_deterministic_and_resumable_by_replay(setup):
    a = Recorder(_fresh_client())
    _tuner(setup, a, budget=40, per_tau=100).run()
    b = Recorder(_fresh_client())
    _tuner(setup, b, budget=40, per_tau=100).run()
    assert [r.experiment_id for r in a.requests] == [r.experiment_id for r in b.requests]
    assert [_theta_key(r) for r in a.requests] == [_theta_key(r) for r in b.requests]
    for x, y in zip(a.results, b.results, strict=True):
        np.testing.assert_array_equal(x.e, y.e)

    # resume: replay the 40 logged results, continue live to 70
    full = Recorder(_fresh_client())
    ref = _tuner(setup, full, budget=70, per_tau=100).run()
    live = _fresh_client()
    rec = Recorder(ReplayingClient(a.results, live))
    resumed = _tuner(setup, rec, budget=70, per_tau=100).run()
    assert live.executions == 30
    assert [_theta_key(r) for r in rec.requests] == [_theta_key(r) for r in full.requests]
    assert resumed.settling_time_s == ref.settling_time_s
    assert resumed.history == ref.history

    # a log from another job is refused, not silently diverged from
    other = Recorder(_fresh_client())
    _tuner(setup, other, budget=5, seed=3).run()
    with pytest.raises(ReplayMismatch, match="experiment_id"):
        bad = [r.model_copy(update={"experiment_id": "x-1"}) for r in other.results]
        _tuner(setup, ReplayingClient(bad, _fresh_client()), budget=5).run()


def test_measurement_profile_matches_metrics(setup):
    tuner = _tuner(setup, _fresh_client(), budget=2)
    theta = np.sqrt(setup["family"].lower * setup["family"].upper)
    m = tuner.measure(theta)
    assert m.status in ("ok", "tripped")
    req_tuner = _tuner(setup, Recorder(_fresh_client()), budget=2)
    req_tuner.measure(theta)
    res = req_tuner.client.results[0]
    assert res.status == "ok", res.reason  # the box centre is a feasible, stable PID
    taus = np.array([0, 37, tuner.window - 1])
    np.testing.assert_array_equal(m.j_profile[taus], metrics.peak_after(res.e, res.segments, taus))
    assert m.settling_time_s == metrics.worst_settling_time(res.e, res.fs_hz, res.segments, 1e-6)


def test_bad_config_names_the_field():
    with pytest.raises(ValueError, match="^e_b_m"):
        TunerConfig(e_b_m=0.0)
    with pytest.raises(ValueError, match="^tau_hi"):
        TunerConfig(tau_lo=10, tau_hi=5)
    with pytest.raises(ValueError, match="^ff_gains"):
        TunerConfig(ff_gains=(1.0,))


def test_probing_starts_at_tau_hi_and_uses_the_cache(setup):
    """tau_hi drops to what a measured trace proves; a probe never leaves (tau_lo, tau_hi)."""
    tuner = _tuner(setup, _fresh_client(), budget=60, per_tau=30)
    res = tuner.run()
    e_b = tuner.config.e_b_m
    lowered = [s for s in res.history if s["reached"] and s["tau_hi"] < s["tau"]]
    assert lowered, "no step lowered tau_hi below its probe: the check below would be empty"
    for step in lowered:
        # the lowered tau_hi is certified by a stored trace, not assumed
        assert tuner._from_cache(step["tau_hi"])[0] <= e_b
    for prev, step in zip(res.history, res.history[1:], strict=False):
        assert prev["tau_lo"] <= step["tau"] <= prev["tau_hi"]


def test_controller_message_gets_the_job_feedforward(setup):
    from optimizer.experiment_client import to_controller_msg

    msg = setup["family"].to_description(np.sqrt(setup["family"].lower * setup["family"].upper))
    out = to_controller_msg(msg, np.array(setup["ff"]))
    np.testing.assert_array_equal(out.ff_gains, setup["ff"])
    np.testing.assert_array_equal(out.c_pre, msg.c_pre)
    assert not np.any(msg.ff_gains)  # the family's message is left as it was
    with pytest.raises(ValueError, match="^ff_gains"):
        to_controller_msg(msg, np.array([1.0, np.nan, 0, 0, 0]))
    with pytest.raises(ValueError, match="^desc"):
        to_controller_msg(object())


# ------------------------------------------------------------------ restarts of the model levels
_FS = 1000.0
_WRONG, _RIGHT = np.array([0.3, 0.6]), np.array([0.8, 0.2])


def _decay_samples(u: np.ndarray, wrong: np.ndarray = _WRONG, right: np.ndarray = _RIGHT) -> float:
    """Time constant (samples) of the error after a move at the unit point ``u``: a broad basin
    around ``wrong`` (at best 20 samples) and a narrower, faster one around ``right`` (10)."""
    return min(20.0 + 100.0 * np.sum((u - wrong) ** 2), 10.0 + 600.0 * np.sum((u - right) ** 2))


class _TwoBasinFamily:
    """Two parameters in [1, 2]^2 (the unit cube shifted by 1), carried to the axis in c_pre."""

    fs = _FS
    lower, upper, log_scale = np.ones(2), np.full(2, 2.0), np.zeros(2, bool)

    def to_description(self, theta: np.ndarray):
        from hal.messages import ControllerMsg

        return ControllerMsg(fs_hz=_FS, c_pre=np.array([[*theta, 0.0, 1.0, 0.0, 0.0]]))


class _TwoBasinAxis:
    """A stand-in for a physical axis with a known answer: after each of the two moves the
    error is ``1e-4 exp(-k / T(theta))`` m, so ``J(tau) = 1e-4 exp(-tau / T)``."""

    def __init__(self, wrong: np.ndarray = _WRONG, right: np.ndarray = _RIGHT) -> None:
        self.wrong, self.right = wrong, right

    def run_experiment(self, req: ExperimentRequest):
        from hal.messages import ExperimentResult

        n = 200
        u = req.controller.c_pre[0, :2] - 1.0
        e = 1e-4 * np.exp(-np.arange(n) / _decay_samples(u, self.wrong, self.right))
        return ExperimentResult(
            experiment_id=req.experiment_id, status="ok", fs_hz=_FS, e=np.r_[e, -e],
            segments=np.array([[0, 0, n], [n, n, 2 * n]]),
        )  # fmt: skip


def _all_certified(plant, family, thetas):
    from optimizer.feasibility.checkers import Verdicts

    return Verdicts(np.ones(len(thetas), bool), [[] for _ in thetas])


@pytest.mark.parametrize("restarts", [0, 1])
def test_a_model_level_restarts_away_from_a_wrong_basin(restarts):
    """At tau = 70 samples only the narrow basin reaches e_b (T <= 70 / ln 100 = 15.2 samples);
    the level's first trust region collapses in the broad one (T = 20 at best). Without a
    restart the level ends there; with one it starts again away from it and reaches e_b."""
    from optimizer.task import forward_back_moves

    cfg = TunerConfig(inner="model", max_experiments=300, max_experiments_per_tau=200,
                      model_restarts=restarts, noise=False)  # fmt: skip
    tuner = SettlingTuner(_TwoBasinAxis(), _TwoBasinFamily(), None,
                          forward_back_moves(1e-3, 0.01, 0.2), config=cfg,
                          checker=_all_certified)  # fmt: skip
    j, theta, stop = tuner.search_model(70)
    (centre, tau), *_ = tuner.converged_regions
    assert tau == 70 and np.max(np.abs(centre - _WRONG)) < 0.01  # the first region: wrong basin
    assert tuner.restarts == restarts
    assert j == pytest.approx(1e-4 * np.exp(-70 / _decay_samples(theta - 1.0)), rel=1e-12)
    if restarts == 0:
        assert stop == "converged" and j > 1e-6
    else:
        assert stop == "target" and j <= 1e-6
        assert _decay_samples(theta - 1.0) <= 70 / np.log(100.0)
        assert np.max(np.abs(theta - 1.0 - _RIGHT)) < 0.1


@pytest.mark.parametrize("reach", [0.0, 0.4])
def test_a_model_level_reaches_a_basin_on_the_box_face(reach):
    """The fast basin lies on the box's upper face of the second parameter (as wb-ref's fast
    loops have the low-pass ratio at its bound), 0.35 beyond a prior design in the broad one;
    the level's trust region (side 0.2) around the prior does not reach it, without restarts
    the level collapses there. Copies of the region's candidates on the face within
    ``model_face_reach`` of its centre find the fast basin and its bound."""
    from optimizer.task import forward_back_moves

    wrong, right = np.array([0.5, 0.65]), np.array([0.5, 1.0])
    cfg = TunerConfig(inner="model", max_experiments=300, max_experiments_per_tau=200,
                      model_restarts=0, model_face_reach=reach, noise=False)  # fmt: skip
    tuner = SettlingTuner(_TwoBasinAxis(wrong, right), _TwoBasinFamily(), None,
                          forward_back_moves(1e-3, 0.01, 0.2), config=cfg,
                          checker=_all_certified, priors=(1.0 + wrong)[None])  # fmt: skip
    tuner.measure_priors()
    j, theta, stop = tuner.search_model(70)
    assert j == pytest.approx(1e-4 * np.exp(-70 / _decay_samples(theta - 1.0, wrong, right)))
    if reach == 0.0:
        assert stop == "converged" and j > 1e-6
        assert np.max(np.abs(theta - 1.0 - wrong)) < 0.05
    else:
        assert stop == "target" and j <= 1e-6 and theta[1] == 2.0  # on the face
        assert _decay_samples(theta - 1.0, wrong, right) <= 70 / np.log(100.0)


def test_face_copies_lie_on_the_face_nearer_to_the_centre_within_reach():
    cfg = TunerConfig(inner="model", model_face_reach=0.3, noise=False)
    from optimizer.task import forward_back_moves

    tuner = SettlingTuner(_TwoBasinAxis(), _TwoBasinFamily(), None,
                          forward_back_moves(1e-3, 0.01, 0.2), config=cfg,
                          checker=_all_certified)  # fmt: skip
    rng = np.random.default_rng(0)
    points = rng.random((400, 2))
    # coordinate 0 is 0.2 from its lower face, coordinate 1 0.4 from its upper one (beyond reach)
    out = tuner._face_copies(np.array([0.2, 0.6]), points, rng)
    assert 100 < out.shape[0] < 300 and np.all(out[:, 0] == 0.0)
    kept = {tuple(r) for r in out[:, 1:]}
    assert kept <= {tuple(r) for r in points[:, 1:]}  # only the snapped coordinate changed
    assert tuner._face_copies(np.array([0.45, 0.5]), points, rng).shape == (0, 2)


def test_bad_model_restart_config_names_the_field():
    with pytest.raises(ValueError, match="^model_restarts"):
        TunerConfig(model_restarts=-1)
    with pytest.raises(ValueError, match="^model_restarts_per_level"):
        TunerConfig(model_restarts_per_level=-1)
    with pytest.raises(ValueError, match="^model_face_reach"):
        TunerConfig(model_face_reach=0.6)


def test_a_converged_interval_reruns_its_failed_level_with_a_restart_left():
    """The cascade on the two-basin axis: the interval converges onto (92, 93) in the broad
    basin (T = 20 samples settles at 20 ln 100 = 92.1); with restarts left, the failed level
    at 92 runs once more, starting with a restart, before the job ends."""
    from optimizer.task import forward_back_moves

    def cascade(restarts: int) -> tuple[SettlingTuner, object]:
        cfg = TunerConfig(inner="model", max_experiments=300, max_experiments_per_tau=200,
                          model_restarts=restarts, tau_probe_ratio=1.1, tau_probe_step=0.05,
                          tau_rel_tol=0.01, noise=False)  # fmt: skip
        tuner = SettlingTuner(_TwoBasinAxis(), _TwoBasinFamily(), None,
                              forward_back_moves(1e-3, 0.01, 0.2), config=cfg,
                              checker=_all_certified)  # fmt: skip
        return tuner, tuner.run()

    one, r1 = cascade(1)
    three, r3 = cascade(3)
    assert [h["tau"] for h in r1.history][-1:] == [92] and one.restarts == 1
    # the second run at 92 is the rerun; it used one more restart and more experiments
    assert [h["tau"] for h in r3.history][-2:] == [92, 92] and three.restarts == 2
    assert r3.experiments > r1.experiments and r3.history[:-1] == r1.history
    for r in (r1, r3):
        assert r.tau_interval == (92, 93) and r.stop_reason == "tau_tol"
        assert r.settling_time_s == pytest.approx(0.0921, abs=2e-4)


def test_prior_designs_are_measured_first_and_start_the_cascade():
    """Priors (e.g. a baseline's design) are the first experiments, in order, skipping one
    outside the box and one the certificate rejects; a prior in the narrow basin's optimum
    (T = 10 samples: settles at 10 ln 100 = 46.1) proves tau_hi from the cache and sets the
    interval's top, so without any restart the cascade ends there instead of in the broad basin
    (92.1 samples, the test above)."""
    from optimizer.feasibility.checkers import Verdicts
    from optimizer.task import forward_back_moves

    rejected = np.array([1.5, 1.5])

    def certificate(plant, family, thetas):
        ok = ~np.all(np.isclose(thetas, rejected), axis=1)
        return Verdicts(ok, [[] if f else ["rejected"] for f in ok])

    right, wrong = 1.0 + _RIGHT, 1.0 + _WRONG
    priors = np.array([rejected, [2.5, 1.5], right, wrong, right])
    seen: list[np.ndarray] = []
    cfg = TunerConfig(inner="model", max_experiments=300, max_experiments_per_tau=200,
                      model_restarts=0, tau_probe_ratio=1.1, tau_probe_step=0.05,
                      tau_rel_tol=0.01, noise=False)  # fmt: skip
    tuner = SettlingTuner(
        _TwoBasinAxis(), _TwoBasinFamily(), None, forward_back_moves(1e-3, 0.01, 0.2), config=cfg,
        callbacks=TunerCallbacks(on_experiment=lambda d: seen.append(d["measurement"].theta)),
        checker=certificate, priors=priors,
    )  # fmt: skip
    res = tuner.run()
    np.testing.assert_array_equal(np.array(seen[:2]), [right, wrong])
    assert res.priors_measured == 2 and not any(np.allclose(t, rejected) for t in seen)
    first = res.history[0]
    assert first["tau"] == 199 and first["source"] == "cache" and first["tau_hi"] == 47
    assert res.settling_time_s == pytest.approx(10 * np.log(100.0) / _FS, abs=1.5e-3)
    assert res.tau_interval[1] <= 47
    with pytest.raises(ValueError, match="^priors"):
        SettlingTuner(_TwoBasinAxis(), _TwoBasinFamily(), None,
                      forward_back_moves(1e-3, 0.01, 0.2), config=cfg,
                      checker=certificate, priors=np.ones((1, 3)))  # fmt: skip


# ------------------------------------------------------------------ confirmation experiments
class _CliffAxis:
    """A known answer with a cliff: after each move the error is ``1e-4 exp(-k / T)`` m with
    ``T`` 10 samples for ``theta[0] > 1.5`` ("fast", settles at 10 ln 100 = 46.1 samples) and 12
    otherwise ("steady", 55.3); the fast loop's tail carries a 2 um bump at sample 150 in every
    experiment with an odd noise seed (it settles at 151 then), as a loop whose tail ripple
    lies just under the bound settles a ripple later in another noise realisation; for
    ``theta[1] > 1.9`` the error ends on a 2 um offset ("never": outside the bound at the
    window's end)."""

    def __init__(self) -> None:
        self.requests: list[ExperimentRequest] = []

    def run_experiment(self, req: ExperimentRequest):
        from hal.messages import ExperimentResult

        self.requests.append(req)
        n, fast = 200, req.controller.c_pre[0, 0] > 1.5
        e = 1e-4 * np.exp(-np.arange(n) / (10.0 if fast else 12.0))
        if fast and req.seed % 2 == 1:
            e[150] = 2e-6
        if req.controller.c_pre[0, 1] > 1.9:
            e = e + 2e-6
        return ExperimentResult(
            experiment_id=req.experiment_id, status="ok", fs_hz=_FS, e=np.r_[e, -e],
            segments=np.array([[0, 0, n], [n, n, 2 * n]]),
        )  # fmt: skip


def _cliff_tuner(axis, **kw) -> SettlingTuner:
    from optimizer.task import forward_back_moves

    cfg = TunerConfig(inner="model", noise=False, **kw)
    return SettlingTuner(axis, _TwoBasinFamily(), None, forward_back_moves(1e-3, 0.01, 0.2),
                         config=cfg, checker=_all_certified)  # fmt: skip


def test_confirmation_keeps_the_controller_whose_worst_measurement_is_best():
    """Measured once each (seeds 0, 1, 2), the fast loop looks best (46 ms), then the steady
    one (55 ms), then a slow one; confirmed with two more experiments each, the fast loop
    settles at 151 ms in the odd-seeded one, so the steady loop is the result with its worst
    measurement. The slow loop is not measured again: its first measurement is already worse
    than the steady loop's worst."""
    axis = _CliffAxis()
    tuner = _cliff_tuner(axis, confirm_top=3, confirm_repeats=2, max_experiments=50)
    fast, steady, slow = np.array([1.8, 1.5]), np.array([1.2, 1.5]), np.array([1.0, 1.0])
    for theta in (fast, steady):
        tuner.measure(theta)
    tuner.measured[tuner.key(slow)] = dataclasses.replace(
        tuner.measure(slow), settling_time_s=0.120
    )  # as if it settled at 120 ms (its trace is the steady one's)
    assert tuner.best_measured()[0] is not None and np.array_equal(tuner.best_measured()[0], fast)
    tuner.confirm()
    theta, ts = tuner.best_measured()
    np.testing.assert_array_equal(theta, steady)
    assert ts == pytest.approx(0.0553, abs=1e-3)
    (f, s) = tuner.confirmations
    np.testing.assert_array_equal(f["theta"], fast)
    assert f["settling_times_s"][0] == pytest.approx(0.0461, abs=1e-3)
    assert max(f["settling_times_s"]) == pytest.approx(0.151, abs=1e-3)
    assert len(s["settling_times_s"]) == 3 and tuner.experiments == 3 + 4
    assert [r.seed for r in axis.requests] == list(range(7))  # every repeat its own noise
    # a repeat is not a search experiment: the cache keeps the first measurement
    assert tuner.measured[tuner.key(fast)].settling_time_s == f["settling_times_s"][0]


def test_a_controller_that_never_settled_is_not_confirmed():
    """A move still outside the bound at the window's end counts as the window's length: the
    figure is a bound, not a settling time to confirm. With only such experiments the
    confirmation runs none and the result is the best search experiment."""
    axis = _CliffAxis()
    tuner = _cliff_tuner(axis, confirm_top=3, confirm_repeats=2, max_experiments=50)
    for theta in (np.array([1.2, 1.95]), np.array([1.8, 1.95])):
        assert not tuner.measure(theta).settled(tuner.config.e_b_m)
    tuner.confirm()
    assert tuner.confirmations == [] and tuner.experiments == 2
    theta, ts = tuner.best_measured()
    assert ts == pytest.approx(tuner.window / _FS)
    # once one settles, it alone is confirmed
    steady = np.array([1.2, 1.5])
    tuner.measure(steady)
    tuner.confirm()
    (c,) = tuner.confirmations
    np.testing.assert_array_equal(c["theta"], steady)
    assert tuner.experiments == 3 + 2


def test_the_search_leaves_the_confirmation_its_experiments_and_replays():
    """Through :meth:`SettlingTuner.run` with a budget: the search stops at the budget less
    the confirmation's experiments, the confirmation spends them as needed, the result is a
    confirmed controller with its worst measurement, and a replay of the log gives it again."""
    axis = _TwoBasinAxis()
    results = []

    def run(client):
        from optimizer.task import forward_back_moves

        cfg = TunerConfig(inner="model", max_experiments=30, max_experiments_per_tau=30,
                          confirm_top=2, confirm_repeats=2, noise=False)  # fmt: skip
        cb = TunerCallbacks(on_experiment=lambda d: results.append(d["result"]))
        tuner = SettlingTuner(client, _TwoBasinFamily(), None,
                              forward_back_moves(1e-3, 0.01, 0.2), config=cfg, callbacks=cb,
                              checker=_all_certified)  # fmt: skip
        return tuner.run()

    res = run(axis)
    # the search's own experiments, then two repeats per confirmed controller (noise-free: the
    # second settles no sooner than the first's worst, so it is not measured again)
    assert res.stop_reason == "max_experiments" and len(res.settling_times_s) == 26
    assert res.experiments == 26 + 2 * len(res.confirmations) == len(results) <= 30
    assert res.confirmations and all(len(c["settling_times_s"]) == 3 for c in res.confirmations)
    chosen = min(res.confirmations, key=lambda c: max(c["settling_times_s"]))
    np.testing.assert_array_equal(res.theta, chosen["theta"])
    assert res.settling_time_s == max(chosen["settling_times_s"])
    logged = list(results)
    again = run(ReplayingClient(logged))
    np.testing.assert_array_equal(again.theta, res.theta)
    assert again.confirmations == res.confirmations


class _NeverSettlingAxis(_TwoBasinAxis):
    """The two-basin axis with a 2 um offset on every error: no controller settles."""

    def run_experiment(self, req: ExperimentRequest):
        res = super().run_experiment(req)
        return res.model_copy(update={"e": res.e + 2e-6})


@pytest.mark.parametrize("settles", [True, False])
def test_the_reserve_is_the_search_s_until_a_controller_settles(settles):
    """The confirmation's 3 experiments of 15 (a fifth) are kept from the search once a
    controller has settled; on an axis where none does there is nothing to confirm, and the
    search (still in its first level: 10 space-filling experiments, then the model) spends
    the whole budget."""
    from optimizer.task import forward_back_moves

    cfg = TunerConfig(inner="model", max_experiments=15, max_experiments_per_tau=100,
                      confirm_top=2, confirm_repeats=2, noise=False)  # fmt: skip
    axis = _TwoBasinAxis() if settles else _NeverSettlingAxis()
    tuner = SettlingTuner(axis, _TwoBasinFamily(), None, forward_back_moves(1e-3, 0.01, 0.2),
                          config=cfg, checker=_all_certified)  # fmt: skip
    res = tuner.run()
    assert res.stop_reason == "max_experiments" and res.experiments <= 15
    assert len(res.settling_times_s) == (12 if settles else 15)
    assert bool(res.confirmations) == settles
    if not settles:
        assert res.settling_time_s == pytest.approx(tuner.window / _FS)


def test_bad_confirmation_config_names_the_field():
    with pytest.raises(ValueError, match="^confirm_top"):
        TunerConfig(confirm_top=-1)
    with pytest.raises(ValueError, match="^confirm_repeats"):
        TunerConfig(confirm_repeats=0)
