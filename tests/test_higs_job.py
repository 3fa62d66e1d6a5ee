"""A HIGS job over the HAL (a node subprocess on tcp/127.0.0.1), certificate verdicts in the log."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer.families.higs import HigsFamily
from optimizer.feasibility.checkers import higs_checker
from optimizer.feasibility.circle import CERTIFIED, REJECTED, UNCERTIFIED, CircleOptions
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.tuning.higs import higs_family
from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.manager import JobManager
from services.jobs.spec import SpecError, parse_spec
from services.mcap_log import read_log
from services.replay import summarise_contents

MACHINE = "wb-ref"
# [k, f_lead, f_lag, f_h, f_i, f_lift] around the certified set on wb-ref (skips the box estimate)
LOWER = [1e4, 5.0, 100.0, 2.5, 2.0, 20.0]
UPPER = [4.4e6, 300.0, 3000.0, 400.0, 155.0, 3000.0]
#: seed 001 as published: Table 1 coordinates, no parallel lag, the plain circle criterion on
#: the measured FRF plus the describing-function modulus margin
SEED_001 = {"search": "raw", "parallel_lag": False, "plant_uncertainty": 0.0,
            "df_robustness": True, "tuning_bound_ratio": 1.0}  # fmt: skip
N = 8


def _spec(**controller) -> dict:
    return {
        "axis": {"machine": MACHINE, "endpoint": "embedded"},
        "controller": {"family": "higs", **controller},
        "task": {"dwell_s": 0.03, "validation_dwell_s": 0.05},
        "budget": {"max_experiments": N, "max_experiments_per_tau": N},
    }


def _run(tmp_path, spec: dict) -> tuple[dict, object]:
    with EmbeddedAxis(MACHINE) as node:
        mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
        try:
            job_id = mgr.create(spec)
            assert mgr.wait(job_id, 180) == "done", mgr.get(job_id)["error"]
            return mgr.get(job_id), mgr.log_path(job_id)
        finally:
            mgr.close()


def test_higs_spec_defaults_and_errors() -> None:
    spec = parse_spec({"controller": {"family": "higs"}})
    assert spec.baselines == ["fba"]  # LS tunes a PID: not a default of the higs family
    c = spec.controller
    assert (c.search, c.parallel_lag, c.df_robustness) == ("shape", True, False)
    assert c.plant_uncertainty == pytest.approx(1 / 3) and c.n_parameters == 7
    assert c.tuner_bound_ratio == 0.9 and parse_spec({}).controller.tuner_bound_ratio == 1.0
    with pytest.raises(SpecError, match="controller.tuning_bound_ratio"):
        parse_spec({"controller": {"tuning_bound_ratio": 1.5}})
    with pytest.raises(SpecError, match="controller.lower"):
        parse_spec({"controller": {"family": "higs", "lower": [1.0] * 4, "upper": [2.0] * 4}})
    with pytest.raises(SpecError, match="controller.lower.*has 7 parameters"):
        parse_spec({"controller": {"family": "higs", "lower": LOWER, "upper": UPPER}})
    with pytest.raises(SpecError, match="controller.search"):
        parse_spec({"controller": {"family": "higs", "search": "pid"}})
    with pytest.raises(SpecError, match="controller.plant_uncertainty"):
        parse_spec({"controller": {"family": "higs", "plant_uncertainty": 1.0}})
    with pytest.raises(SpecError, match="baselines"):
        parse_spec({"controller": {"family": "higs"}, "baselines": ["ls"]})


def test_default_higs_job_runs_only_robustly_certified_lag_candidates(tmp_path) -> None:
    """The default: loop-shape coordinates, parallel lag, the robust certificate (rho = 1/3),
    box estimated on the measured FRF; the logged verdicts are that certificate recomputed."""
    rec, log_path = _run(tmp_path, _spec())
    result = rec["result"]
    log = read_log(log_path)
    frf = log.frf.result
    plant = Frd(frf.frequencies_hz, frf.response, frf.variance if frf.variance.size else None)
    box = result["box"]
    fam = higs_family(result["fs_hz"], result["mass_kg"], "shape", True,
                      np.array(box["lower"]), np.array(box["upper"]))  # fmt: skip
    assert len(fam.names) == 7
    tuning = [r for r in log.feasibility if "baseline" not in (r.details or {})]
    theta = np.array([r.theta for r in tuning])
    again = higs_checker(None, CircleOptions(plant_uncertainty=1 / 3))(plant, fam, theta)
    accepted = np.array([r.accepted for r in tuning])
    np.testing.assert_array_equal(again.feasible, accepted)
    # robust is stricter than the plain certificate: every accepted one is also plainly certified
    plain = higs_checker()(plant, fam, theta[accepted])
    assert np.all(plain.feasible)
    esc = [x for x in log.experiments if x.request.experiment_id.startswith(f"{rec['id']}-esc-")]
    assert len(esc) == N and result["controllers"]["ESC-HIGS"]["experiments"] == N
    # ESC-HIGS tunes for 0.9 e_b (the validation at e_b): optimizer/tuning/higs.py
    assert result["tuner"]["e_b_m"] == pytest.approx(0.9 * result["e_b_m"])
    # its best is confirmed as the pid family's (issue 18): measured twice, the worst its figure
    (conf,) = result["tuner"]["confirmations"]
    assert len(conf["settling_ms"]) == 2
    assert 1e3 * result["tuner"]["settling_time_s"] == pytest.approx(max(conf["settling_ms"]))
    ok = {r.theta.tobytes() for r in tuning if r.accepted}
    assert all(np.asarray(x.theta, float).tobytes() in ok for x in esc)
    # FBA-HIGS reaches the axis only through the same certificate
    (base,) = [r for r in log.feasibility if (r.details or {}).get("baseline") == "FBA-HIGS"]
    assert (result["controllers"]["FBA-HIGS"]["status"] == "not run") == (not base.accepted)


def test_higs_job_over_the_hal_logs_every_certificate_verdict(tmp_path) -> None:
    rec, log_path = _run(tmp_path, _spec(lower=LOWER, upper=UPPER, **SEED_001))
    result = rec["result"]
    assert set(result["controllers"]) == {"ESC-HIGS", "FBA-linear", "FBA-HIGS"}
    assert result["controllers"]["ESC-HIGS"]["experiments"] == N
    log = read_log(log_path)
    tuner = result["tuner"]
    # FBA-HIGS was tuned on its describing function: it reaches the axis only if certified
    (base,) = [r for r in log.feasibility if (r.details or {}).get("baseline") == "FBA-HIGS"]
    fba_higs = result["controllers"]["FBA-HIGS"]
    assert (fba_higs["status"] == "not run") == (not base.accepted)
    assert fba_higs["validation_id"] is None or base.accepted
    log.feasibility = [r for r in log.feasibility if "baseline" not in (r.details or {})]
    assert len(log.feasibility) == tuner["feasibility_checks"]
    status = np.array([r.details["certificate"] for r in log.feasibility])
    assert set(status) <= {CERTIFIED, UNCERTIFIED, REJECTED}
    assert {CERTIFIED, REJECTED} <= set(status)  # the sample is informative
    counts = {s: int(np.sum(status == s)) for s in set(status)}
    assert tuner["certificate"] == counts
    accepted = np.array([r.accepted for r in log.feasibility])
    assert np.all(status[accepted] == CERTIFIED)  # only certified candidates run
    for r, s in zip(log.feasibility, status, strict=True):
        # why: the certificate's failed checks first, then the describing-function margin
        ok = (f"{s}: ", "describing function: ")
        assert all(x.startswith(ok) for x in r.reasons)
        if s != CERTIFIED:
            assert r.reasons[0].startswith(f"{s}: ")
        assert r.accepted == (not r.reasons)
    assert tuner["infeasible"] == int(np.sum(~accepted))
    # the logged verdicts are the certificate recomputed on the logged FRF
    frf = log.frf.result
    plant = Frd(frf.frequencies_hz, frf.response, frf.variance if frf.variance.size else None)
    fam = HigsFamily(result["fs_hz"], lower=np.array(LOWER), upper=np.array(UPPER))
    theta = np.array([r.theta for r in log.feasibility])
    again = higs_checker(FeasibilitySpec())(plant, fam, theta)
    np.testing.assert_array_equal(again.feasible, accepted)
    np.testing.assert_array_equal(again.status, status)
    # every tuning experiment ran a candidate the log shows accepted
    ok = {r.theta.tobytes() for r in log.feasibility if r.accepted}
    esc = [x for x in log.experiments if x.request.experiment_id.startswith(f"{rec['id']}-esc-")]
    assert len(esc) == N
    assert all(np.asarray(x.theta, float).tobytes() in ok for x in esc)
    assert all(x.request.controller.nonlinear.kind == "higs" for x in esc)
    # a replay of the log names the tuned HIGS controller and re-computes its settling time
    summary = summarise_contents(log)
    assert summary.best is not None and summary.best["name"] == "ESC-HIGS"
    assert summary.best["from_result"] and not summary.disagreements
