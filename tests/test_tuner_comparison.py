"""The tuner comparison study (issue 18) and the model-based ESC levels, on the real simulated
stage in process: the study's problem is the job's, the peers only ever run certified candidates
(rejections cost no experiment), and the model-based cascade replays identically (resume)."""

from __future__ import annotations

import dataclasses
import importlib.util

import numpy as np
import pytest

from optimizer.experiment_client import ReplayingClient
from optimizer.studies import tuner_comparison as tc
from optimizer.studies.tuning_problem import JobDefaults, build_problem, with_budget
from optimizer.tuning.esc import MODEL_SEARCH, experiments_to_within
from services.jobs.spec import JobSpec


def test_study_defaults_are_a_jobs_defaults():
    spec, d = JobSpec(), JobDefaults()
    t, f, lim = spec.task, spec.frf, spec.limits
    assert (d.distance_m, d.move_time_s, d.dwell_s, d.validation_dwell_s, d.repetitions,
            d.e_b_m) == (t.distance_m, t.move_time_s, t.dwell_s, t.validation_dwell_s,
                         t.repetitions, t.e_b_m)  # fmt: skip
    assert (d.f_min_hz, d.f_max_hz, d.lines, d.rms_n, d.id_crossover_hz, d.id_mass_guess_kg,
            d.mass_band_hz, d.second_amplitude_ratio) == (
        f.f_min_hz, f.f_max_hz, f.lines, f.rms_n, f.id_crossover_hz, f.id_mass_guess_kg,
        tuple(f.mass_band_hz), f.second_amplitude_ratio)  # fmt: skip
    assert d.modulus_margin_db == spec.feasibility.modulus_margin_db
    assert (d.max_abs_e_m, d.max_abs_u_n, d.max_duration_s) == (
        lim.max_abs_e_m, lim.max_abs_u_n, lim.max_duration_s)  # fmt: skip


def test_missing_study_extra_is_named(monkeypatch):
    real = importlib.util.find_spec

    def find_spec(name, *a):
        return None if name in ("optuna", "torch") else real(name, *a)

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    assert tc.missing_study_packages(("esc", "direct")) == []
    assert tc.missing_study_packages(("esc", "gp", "tpe")) == ["optuna", "torch"]
    with pytest.raises(SystemExit, match=r"missing optuna, torch .*study extra"):
        tc.compare(["wb-ref"], [0], ("esc", "gp"))


def test_a_budget_some_seeds_did_not_reach_shows_the_median_s_bounds():
    """Three seeds, one capped at 200: at 400 the median over the three lies between the two
    measured values whatever the third would be; with two of three missing it has no bound."""

    def row(seed, cap, task):
        return {"machine": "m", "seed": seed, "method": "gp", "budgets": [200, 400],
                "cap": cap, "task_ms": task}  # fmt: skip

    rows = [row(0, 200, [30.0, None]), row(1, 400, [25.0, 12.0]), row(2, 400, [40.0, 31.0])]
    m = tc.summarise(rows, "task_ms")["m"]["methods"]["gp"]
    assert m["median_bounds_ms"] == [None, (12.0, 31.0, 2)]
    assert "| gp | 30.00 | 12.00-31.00 (2/3) |" in tc.format_table(tc.summarise(rows, "task_ms"))
    # an unsettled run counts as infinitely slow: no upper bound
    rows[2]["task_ms"] = [40.0, None]
    assert "| gp | 30.00 | >= 12.00 (2/3) |" in tc.format_table(tc.summarise(rows, "task_ms"))
    rows[1]["cap"] = 200
    assert "| gp | 30.00 | n/r |" in tc.format_table(tc.summarise(rows, "task_ms"))


def test_experiments_to_within_known_answer():
    inf = float("inf")
    assert experiments_to_within([inf, 0.05, 0.03, 0.0204, 0.03, 0.02], 0.02) == 4
    assert experiments_to_within([0.01, 0.02], 0.02) == 1
    assert experiments_to_within([inf, inf], 0.02) is None


@pytest.fixture(scope="module")
def problem():
    return build_problem("wb-ref", 0, max_experiments=40)


def test_peers_run_only_certified_candidates_and_rejections_are_free(problem):
    before = problem.client.executions
    trace, _ = tc.run_method(problem, "direct", 12, seed=0)
    assert len(trace) == 12
    assert problem.client.executions - before == 12  # one axis run per counted experiment
    thetas = np.array([t for _, t in trace])
    cert = problem.setup.certificate(problem.ctx.plant, problem.setup.search, thetas)
    assert np.all(cert.feasible)
    # DIRECT asked for more points than it ran: the rejected ones cost nothing
    best = tc._best_by_budget(trace, (5, 12))
    assert best[1][0] <= best[0][0]
    assert best[0][0] == min(t for t, _ in trace[:5])


def test_model_levels_are_certified_and_replay_identically(problem):
    """The model-based cascade (GP fits, trust region, Sobol pool, confirmation) asks the same
    experiments again when its log is replayed: a resumed job continues instead of failing.
    Its first experiment is the FBA design, handed over as a job does (LS is on another box)."""
    results, requests = [], []

    class Recording:
        def __init__(self, inner):
            self.inner = inner

        def info(self):
            return self.inner.info()

        def run_experiment(self, req):
            requests.append(req)
            res = self.inner.run_experiment(req)
            results.append(res)
            return res

        def measure_frf(self, req):
            return self.inner.measure_frf(req)

    cfg = dataclasses.replace(with_budget(problem.config, 20, "replay"), **MODEL_SEARCH)
    lab = problem.lab(cfg)
    first = problem.setup.tuner.design(
        problem.ctx, dataclasses.replace(lab, client=Recording(problem.client))
    )
    # the search stops 4 experiments short of the budget (a fifth of 20), which its best
    # controllers' confirmation experiments may use
    assert first.summary["stop_reason"] == "max_experiments" and first.summary["confirmations"]
    assert 16 < first.experiments == len(results) <= 20
    fba, ls = problem.baseline_designs()
    assert (fba.name, ls.name) == ("FBA", "LS") and first.summary["priors_measured"] == 1
    fam = problem.setup.search
    np.testing.assert_array_equal(
        requests[0].controller.c_pre, fam.to_description(np.asarray(fba.theta)).c_pre
    )
    assert problem.setup.tuner.prior_thetas((ls,)).shape == (0, 4)
    stops = {h["inner_stop"] for h in first.summary["history"]}
    assert stops <= {"target", "converged", "cache", "max_experiments_per_tau"}
    # replay without a live axis: any other request raises ReplayMismatch
    again = problem.setup.tuner.design(
        problem.ctx, dataclasses.replace(lab, client=ReplayingClient(results))
    )
    np.testing.assert_array_equal(again.theta, first.theta)
    assert again.summary["history"] == first.summary["history"]


def test_the_job_s_cmaes_starts_at_fba_and_the_peer_at_the_centre(problem):
    """``cmaes-job`` runs a job's ``tuner = "cmaes"`` (from the baselines' designs: its first
    experiment is FBA's design), the ``cmaes`` peer the same loop from the box's centre."""
    fba = problem.baseline_designs()[0]
    job, _ = tc.run_method(problem, "cmaes-job", 3, seed=0)
    peer, _ = tc.run_method(problem, "cmaes", 3, seed=0)
    assert len(job) == len(peer) == 3
    np.testing.assert_array_equal(job[0][1], fba.theta)
    assert not any(np.array_equal(t, fba.theta) for _, t in peer)


def test_the_cpu_account_times_the_parts_of_the_same_run(problem):
    """optimizer.studies.tuner_cpu: the parts it times are within the run's CPU, the timers are
    removed afterwards, and its digest is that of the same ESC run's experiments."""
    from optimizer.feasibility.checkers import ScreenedChecker
    from optimizer.studies import tuner_cpu

    screen = ScreenedChecker.screen
    out = tuner_cpu.measure(problem, 12)
    assert ScreenedChecker.screen is screen
    assert out["experiments"] == 12 and out["machine"] == "wb-ref"
    names = ("screen", "full_check", "gp_fit", "gp_posterior", "gp_predict", "experiment")
    parts = [out[f"{k}_ms"] for k in names]
    assert all(v > 0 for v in parts)
    assert sum(parts) <= out["cpu_ms_per_experiment"] * 1.01
    trace, _ = tc.run_method(problem, "esc", 12, 0)
    assert out["digest"] == tuner_cpu.digest(trace)


def test_rows_are_validated_in_the_window_and_on_the_task_dwell(tmp_path):
    """Each budget's best controller is validated twice: in the 200 ms window and on the task's
    100 ms dwell (what a job reports as ``task_settling_ms``); both agree with each move's
    settling time measured again on a fresh axis, and each measure gets its own summary."""
    from optimizer.studies.dwell_carryover import settling_per_move
    from optimizer.task import VALIDATION_SEED_OFFSET

    rows = tc.compare(["wb-ref"], [0], ("direct",), (4, 8), tmp_path, progress=lambda _: None)
    (row,) = rows
    assert len(row["validated_ms"]) == len(row["task_ms"]) == 2
    fresh = build_problem("wb-ref", 0, max_experiments=10)
    per = settling_per_move(fresh, np.array(row["theta"]), (0.1, 0.2), "check",
                            seed=VALIDATION_SEED_OFFSET)  # fmt: skip
    for dwell, got in ((0.1, row["task_ms"][-1]), (0.2, row["validated_ms"][-1])):
        worst = max(per[dwell])
        if got is None:  # unsettled at the end of the dwell: the per-move figure is its length
            assert worst >= 1e3 * dwell - 1.0
        else:
            assert got == pytest.approx(worst, abs=1e-3)
    assert [r["task_ms"] for r in tc.compare(["wb-ref"], [0], ("direct",), (4, 8), tmp_path)] == [
        row["task_ms"]
    ]  # a rerun reads the rows back, it does not measure again
    for measure in ("validated_ms", "task_ms"):
        s = tc.summarise(rows, measure)["wb-ref"]
        assert s["measure"] == measure
        finite = [v for v in row[measure] if v is not None]
        assert s["best_known_ms"] == (min(finite) if finite else float("inf"))
    old = {k: v for k, v in row.items() if k != "task_ms"}  # a row of an older study
    assert tc.summarise([old], "task_ms") == {}
