"""A gfbi job end to end over real Zenoh (a node subprocess on tcp/127.0.0.1): interrupted in the
middle of its ESC, resumed from its MCAP log, every certificate verdict in the log recomputed on
the plant set of the two logged identifications, the result's RMS recomputed from the logged
trace, and the replay agreeing with the result."""

from __future__ import annotations

import numpy as np
import pytest

from optimizer import metrics
from optimizer.families.gfbi import GfbiFamily
from optimizer.feasibility.reset_plant_set import reset_set_checker
from optimizer.feasibility.uncertainty import plant_set
from optimizer.frf_data import Frd
from optimizer.tuning.gfbi import GfbiBoxFamily
from services.commands.demo import _json_line
from services.describing_plots import write_describing_plots
from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.manager import JobManager
from services.mcap_log import read_log
from services.replay import summarise_contents
from tests.confirmations import repeats as confirmation_repeats
from tests.process_helpers import executions, until

MACHINE = "wb-ref"
N = 12


def _spec() -> dict:
    return {
        "axis": {"machine": MACHINE, "endpoint": "embedded"},
        # the smallest GFA that finds certified designs on wb-ref (speed, not quality)
        "controller": {
            "family": "gfbi",
            "gfa_maxiter": 1,
            "gfa_popsize": 4,
            "gfa_local_evals": 0,
        },  # fmt: skip
        "baselines": ["gfa", "esc_linear"],
        "task": {"dwell_s": 0.1, "validation_dwell_s": 0.1},
        "budget": {"max_experiments": N, "max_experiments_per_tau": N},
    }


def _frd(logged) -> Frd:
    r = logged.result
    return Frd(r.frequencies_hz, r.response, r.variance if r.variance.size else None)


def test_gfbi_job_interrupted_resumed_from_its_log_and_replayed(tmp_path) -> None:
    with EmbeddedAxis(MACHINE) as node:
        start = executions(node)
        mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
        try:
            job_id = mgr.create(_spec())
            log_path = mgr.log_path(job_id)
            until(lambda: mgr.get(job_id)["progress"]["experiments"] >= 2, 120,
                  "2 ESC-GFBI experiments", poll_s=0.005)  # fmt: skip
        finally:
            mgr.close()  # interrupts the job: resumable
        before = read_log(log_path)
        assert before.result is None
        logged = [x.request.experiment_id for x in before.experiments]
        n_esc = sum(i.startswith(f"{job_id}-esc-") for i in logged)
        assert 2 <= n_esc < N, "the interruption must land in the middle of ESC-GFBI"
        assert sum(i.startswith(f"{job_id}-esclin-") for i in logged) == N  # ESC-linear ran

        mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
        try:
            mgr.resume(job_id)
            assert mgr.wait(job_id, 180) == "done", mgr.get(job_id)["error"]
            rec = mgr.get(job_id)
        finally:
            mgr.close()
        log = read_log(log_path)
        ids = [x.request.experiment_id for x in log.experiments]
        # the logged experiments were replayed, not run again: over both runs the axis ran each
        # logged experiment and the two identifications once, plus at most the one in flight
        # when the job was interrupted (aborted at the axis, not logged, run again on resume)
        assert ids[: len(logged)] == logged and len(ids) == len(set(ids))
        assert len(ids) + 2 <= executions(node) - start <= len(ids) + 3
    assert log.complete and any(e.kind == "resumed" for e in log.events)

    result = rec["result"]
    ctrl = result["controllers"]
    assert set(ctrl) == {"ESC-GFBI", "linear", "GFBI-serial", "GFBI-parallel", "ESC-linear"}
    assert ctrl["ESC-GFBI"]["experiments"] == ctrl["ESC-linear"]["experiments"] == N
    # both ESC runs keep a fifth of N for confirming their best (issue 18): the result is a
    # controller measured at least twice, its figure the worst of them
    conf = result["tuner"]["confirmations"]
    assert conf and all(len(c["settling_ms"]) >= 2 for c in conf)
    worst = min(max(c["settling_ms"]) for c in conf)
    assert 1e3 * result["tuner"]["settling_time_s"] == pytest.approx(worst, abs=1e-9)
    for name, c in ctrl.items():
        assert c["certified"] is True, name
        assert c["rmse_nm"] > 0 and c["worst_settling_ms"] is not None, name
    assert ctrl["linear"]["gfa_wall_s"] > 0 and ctrl["GFBI-parallel"]["gfa_prediction"]["target"]

    # RMS at rest of the tuned controller, recomputed from its logged validation trace
    val = next(x for x in log.experiments if x.request.experiment_id.endswith("-val-esc-gfbi"))
    rms = metrics.rms_at_rest(val.result.e, val.result.segments)
    assert 1e9 * rms == pytest.approx(ctrl["ESC-GFBI"]["rmse_nm"], abs=1e-3)
    assert result["reduction_rmse_vs_linear"] == pytest.approx(
        100 * (1 - ctrl["ESC-GFBI"]["rmse_nm"] / ctrl["linear"]["rmse_nm"]), abs=0.05
    )

    # every ESC-GFBI verdict in the log is the certificate on the plant set of both FRFs
    plants = plant_set(_frd(log.frf), _frd(log.second_frf))
    design = np.array(ctrl["GFBI-parallel"]["theta"])
    box = GfbiBoxFamily(GfbiFamily(result["fs_hz"], "parallel"), design, 1.5)
    tuning = [r for r in log.feasibility
              if "baseline" not in (r.details or {}) and r.theta.size == box.dim]  # fmt: skip
    # every search experiment its own candidate; the confirmation's repeats are not
    assert len(tuning) >= N - confirmation_repeats(conf)
    theta = np.array([r.theta for r in tuning])
    again = reset_set_checker(plants)(plants.plant, box, theta)
    np.testing.assert_array_equal(again.feasible, [r.accepted for r in tuning])
    np.testing.assert_array_equal(again.status, [r.details["certificate"] for r in tuning])
    # only accepted candidates ran; the gate verdicts of the GFA designs are logged too
    ok = {r.theta.tobytes() for r in tuning if r.accepted}
    esc = [x for x in log.experiments if x.request.experiment_id.startswith(f"{job_id}-esc-")]
    assert len(esc) == N and all(np.asarray(x.theta, float).tobytes() in ok for x in esc)
    assert all(x.request.controller.nonlinear.kind == "reset" for x in esc)
    gates = {(r.details or {}).get("baseline") for r in log.feasibility} - {None}
    assert {"GFBI-serial", "GFBI-parallel", "linear", "ESC-GFBI", "ESC-linear"} <= gates

    summary = summarise_contents(log)
    assert summary.best is not None and summary.best["from_result"]
    assert not summary.disagreements

    # the seed's figures: the curves are the GFA's prediction (its target recomputed from them)
    for name in ("linear", "GFBI-serial", "GFBI-parallel"):
        c = ctrl[name]["describing"]
        f = np.asarray(c["f_hz"])
        band = (f >= 15.0) & (f <= 40.0)
        ratio = 10 ** ((np.asarray(c["sensitivity_db"]) - c["reference_sensitivity_db"]) / 20)
        target = ctrl[name]["gfa_prediction"]["target"]
        assert np.mean(ratio[band]) == pytest.approx(target, rel=2e-3), name
        assert (len(c["open_loop_db"]) > 1) == name.startswith("GFBI")
    # the demo's line for this result: the fields
    line = _json_line(result, 1.0, log_path)
    for name, c in line["controllers"].items():
        # the tuned controller also says when it came within 2 % of its best (issue 18)
        tuned = {"experiments_to_within_2pct"} if c["experiments"] else set()
        keys = {"worst_settling_ms", "task_settling_ms", "rmse_nm", "certified", "experiments"}
        assert set(c) == keys | tuned, name
        assert c["rmse_nm"] == ctrl[name]["rmse_nm"] and c["certified"] is True
    # each experiment-driven controller with its own run's figure, not the tuner's for both
    lin = line["controllers"]["ESC-linear"]["experiments_to_within_2pct"]
    assert lin == ctrl["ESC-linear"]["experiments_to_within_2pct"] and 1 <= lin <= N
    got = line["controllers"]["ESC-GFBI"]["experiments_to_within_2pct"]
    assert got == result["tuner"]["experiments_to_within_2pct"]
    assert line["reduction_rmse_vs_linear"] == result["reduction_rmse_vs_linear"]
    assert line["reduction_settling_vs_linear"] == result["reduction_vs_linear"]
    walls = [ctrl[n]["gfa_wall_s"] for n in ("linear", "GFBI-serial", "GFBI-parallel")]
    assert line["gfa_wall_s"] == pytest.approx(sum(walls), abs=0.01)
    paths = write_describing_plots(log_path, result)
    assert [p.name for p in paths] == ["hosidf.png", "pseudo_sensitivity.png", "stages.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)
