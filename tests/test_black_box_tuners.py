"""CMA-ES and the modified DIRECT as a job's tuner (``[controller] tuner = "cmaes"`` /
``"direct"``, issue 18) on the in-process simulated wb-ref axis and in a real job against a HAL
node process: only certified candidates reach the axis, the search spends the budget less the
confirmation's reserve, the result is its best controller measured twice more and reported
with the worst of those measurements (nothing to confirm when nothing settled), a resumed run
(its log replayed) asks the same experiments, and a bad value names the field."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer.cmaes_search import run_cmaes
from optimizer.direct_search import run_direct
from optimizer.experiment_client import ReplayingClient
from optimizer.feasibility.checkers import check_family
from optimizer.settling_objective import SettlingObjective
from optimizer.tuning.black_box import CmaesMethod, DirectMethod
from optimizer.tuning.esc import EscMethod
from optimizer.tuning.method import Lab, TuningContext
from optimizer.tuning.pid import PidSpec, PidTuning
from services.jobs.spec import SpecError, parse_spec
from tests.embedded_job import run_job
from tests.job_specs import fast_job
from tests.recording_client import Recorder
from tests.test_settling_tuner import _fresh_client, _theta_key, _tuner, setup  # noqa: F401


def _objective(setup, client, budget):  # noqa: F811
    return SettlingObjective(_tuner(setup, client, budget=budget), free_per_experiment=50)


SEARCHES = pytest.mark.parametrize("search", [run_cmaes, run_direct], ids=["cmaes", "direct"])
METHODS = pytest.mark.parametrize(
    "method, key", [(CmaesMethod, "cmaes"), (DirectMethod, "direct")], ids=["cmaes", "direct"]
)


@SEARCHES
def test_only_certified_candidates_run_and_the_budget_is_spent(setup, search):  # noqa: F811
    rec = Recorder(_fresh_client())
    obj = _objective(setup, rec, 24)
    assert search(obj, seed=0) == "max_experiments"
    assert rec.inner.executions == len(rec.requests) == len(obj.trace) == 24
    thetas = np.array([t for _, t in obj.trace])
    assert check_family(setup["plant"], setup["family"], thetas, setup["cfg"].spec).feasible.all()
    # the search asked for points the certificate rejected: they cost checks, no experiment
    assert obj.tuner.feasibility_checks > 24 and obj.tuner.infeasible > 0
    ts, theta = obj.best()
    assert ts == min(t for t, _ in obj.trace) and np.isfinite(ts)
    assert obj.tuner.key(theta) in obj.tuner.measured


@SEARCHES
def test_resume_replays_the_logged_experiments(setup, search):  # noqa: F811
    first = Recorder(_fresh_client())
    search(_objective(setup, first, 12), seed=3)
    full = Recorder(_fresh_client())
    ref = _objective(setup, full, 20)
    search(ref, seed=3)
    live = _fresh_client()
    rec = Recorder(ReplayingClient(first.results, live))
    resumed = _objective(setup, rec, 20)
    search(resumed, seed=3)
    assert live.executions == 8
    assert [_theta_key(r) for r in rec.requests] == [_theta_key(r) for r in full.requests]
    assert resumed.best()[0] == ref.best()[0]


def test_another_seed_is_another_cmaes_sequence(setup):  # noqa: F811
    full = Recorder(_fresh_client())
    run_cmaes(_objective(setup, full, 4), seed=3)
    # another seed is another sequence (the seed reaches cma)
    other = Recorder(_fresh_client())
    run_cmaes(_objective(setup, other, 4), seed=4)
    assert [_theta_key(r) for r in other.requests] != [_theta_key(r) for r in full.requests[:4]]


@METHODS
def test_the_method_reports_its_best_experiment(setup, method, key):  # noqa: F811
    from optimizer.settling_tuner import TunerCallbacks

    plant, family = setup["plant"], setup["family"]
    ctx = TuningContext(float(family.fs), plant, setup["ff"][2], np.array(setup["ff"]),
                        setup["cfg"].spec, 0)  # fmt: skip
    cert = ctx.lti_certificate()
    iterations: list[dict] = []
    cfg = _tuner(setup, None, budget=16).config
    lab = Lab(_fresh_client(), setup["traj"], cfg, TunerCallbacks(on_iteration=iterations.append))
    d = method(family, cert).design(ctx, lab)
    s = d.summary
    # from the box's centre nothing settles in the window within 16: there is nothing to
    # confirm, so the confirmation's reserve (3, a fifth of 16) is the search's too
    assert (d.name, d.experiments, s["experiments"], s["method"]) == (method.NAME, 16, 16, key)
    assert s["confirmations"] == [] and s["settling_time_s"] is None
    assert s["stop_reason"] == "max_experiments" and s["history"] == []
    assert 1 <= s["experiments_to_within_2pct"] <= 16
    assert cert(plant, family, d.theta[None, :]).feasible.all()
    # progress after every generation / batch; its J is the best experiment's at its tau
    assert iterations and iterations[-1]["experiments"] == d.experiments
    # nothing settled in the window: no tau and no J to report
    assert s["tau_samples"] is None and iterations[-1]["j_best"] is None
    assert s["feasibility_checks"] >= 16  # every experiment's controller was checked first


def test_spec_selects_the_tuner_and_names_a_bad_value():
    assert PidSpec().tuner == "esc"
    with pytest.raises(SpecError, match=r"controller\.tuner"):
        parse_spec({"controller": {"family": "pid", "tuner": "tpe"}})


@METHODS
def test_a_job_tunes_with_the_selected_tuner_and_logs_every_experiment(tmp_path, method, key):
    n = 12
    spec = fast_job("wb-003", n, baselines=["fba"])
    spec["task"] = {"dwell_s": 0.05, "validation_dwell_s": 0.05}
    spec["controller"] = {**spec["controller"], "tuner": key}
    job_id, result, log = run_job(tmp_path, "wb-003", spec)
    tuning = [x for x in log.experiments if x.request.experiment_id.startswith(f"{job_id}-esc-")]
    s = result["tuner"]
    # the search stops 2 short of 12 (the confirmation's reserve, a fifth) and its soonest
    # settling controller (the FBA design, measured first, settles in the 50 ms window) is
    # measured twice more, which spends the reserve
    (c,) = s["confirmations"]
    assert len(tuning) == n == s["experiments"] and len(c["settling_ms"]) == 3
    assert s["method"] == key and result["tuned"] == method.NAME
    assert method.NAME in result["controllers"]
    # every tuning experiment's controller passed the certificate first (its record says so)
    ok = {tuple(np.round(f.theta, 12)) for f in log.feasibility if f.accepted}
    assert all(tuple(np.round(x.theta, 12)) in ok for x in tuning)
    # the tuned controller is the search experiment that settled soonest, reported with the
    # worst of its three logged measurements
    best = min(tuning[: n - 2], key=lambda x: x.metrics["worst_settling_time_s"])
    assert result["controllers"][method.NAME]["theta"] == pytest.approx(list(best.theta))
    assert c["theta"] == pytest.approx(list(best.theta))
    logged = [
        x.metrics["worst_settling_time_s"] for x in tuning if np.array_equal(x.theta, best.theta)
    ]
    assert len(logged) == 3 and s["settling_time_s"] == pytest.approx(max(logged))


def test_setup_builds_the_selected_method(setup):  # noqa: F811
    plant, family = setup["plant"], setup["family"]
    ctx = TuningContext(float(family.fs), plant, setup["ff"][2], np.array(setup["ff"]),
                        setup["cfg"].spec, 0)  # fmt: skip
    box = {"lower": list(family.lower), "upper": list(family.upper), "search": "pid"}
    assert isinstance(PidTuning(PidSpec(**box)).setup(ctx).tuner, EscMethod)
    assert isinstance(PidTuning(PidSpec(**box, tuner="cmaes")).setup(ctx).tuner, CmaesMethod)
    assert isinstance(PidTuning(PidSpec(**box, tuner="direct")).setup(ctx).tuner, DirectMethod)


@METHODS
def test_the_job_s_baseline_designs_are_measured_first(setup, method, key):  # noqa: F811
    """Like the cascade, the tuner measures the job's prior designs in its box that pass the
    certificate first (one outside the box is skipped; CMA-ES starts from the best of them):
    its result is no worse than that design's experiment."""
    from optimizer.settling_tuner import TunerCallbacks
    from optimizer.tuning.method import Design

    plant, family = setup["plant"], setup["family"]
    ctx = TuningContext(float(family.fs), plant, setup["ff"][2], np.array(setup["ff"]),
                        setup["cfg"].spec, 0)  # fmt: skip
    cert = ctx.lti_certificate()
    # a prior that settles in the window: DIRECT's result after 24 experiments (81.8 ms)
    first = DirectMethod(family, cert).design(
        ctx, Lab(_fresh_client(), setup["traj"], _tuner(setup, None, budget=24).config,
                 TunerCallbacks()),
    )  # fmt: skip
    prior = first.theta
    outside = np.asarray(family.upper, float) * 2.0
    seen: list = []
    calls = TunerCallbacks(on_experiment=lambda d: seen.append(d["measurement"]))
    priors = (Design("FBA", family, outside), Design("FBA", family, prior))
    d = method(family, cert).design(
        ctx, Lab(_fresh_client(), setup["traj"], _tuner(setup, None, budget=10).config, calls,
                 priors=priors),
    )  # fmt: skip
    np.testing.assert_array_equal(seen[0].theta, prior)  # the design itself, not a round trip
    s = d.summary
    # the search stops 2 short of 10 (the confirmation's reserve, a fifth), then its best
    # controllers are measured again as the cascade's are, while one could still win
    repeats = [len(c["settling_ms"]) - 1 for c in s["confirmations"]]
    assert repeats and repeats[0] == 2 and sum(repeats) <= 2
    assert s["priors_measured"] == 1 and d.experiments == 8 + sum(repeats) == len(seen)
    assert s["experiments_to_within_2pct"] <= 8
    # the result is the confirmed controller whose worst measurement is the smallest: the
    # soonest-settling search experiment, measured again, none later than the prior's
    assert seen[0].settled(d.summary["e_b_m"])
    search = {m.theta.tobytes(): m.settling_time_s for m in seen[:8]}
    c = min(s["confirmations"], key=lambda c: max(c["settling_ms"]))
    np.testing.assert_array_equal(d.theta, c["theta"])
    assert search[d.theta.tobytes()] == min(search.values()) <= seen[0].settling_time_s
    worst = max(m.settling_time_s for m in seen if np.array_equal(m.theta, d.theta))
    assert s["settling_time_s"] == worst == pytest.approx(1e-3 * max(c["settling_ms"]))
