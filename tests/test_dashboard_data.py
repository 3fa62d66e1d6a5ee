"""The dashboard's server-side data: the incremental log tail against ``read_log`` and the
trace metrics, and the loop data against the controller families' own frequency responses."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hal.messages import ControllerMsg, ExperimentRequest, ExperimentResult
from optimizer import metrics
from optimizer.drive_response import controller_response
from optimizer.families.base import parameter_unit
from optimizer.families.higs import HigsFamily
from optimizer.families.pid import WIDE_LOWER, WIDE_UPPER, PidFamily
from services.api.log_tail import LogTail
from services.api.loop_data import loop_data
from services.mcap_log import JobLog, read_log
from tests.test_mcap_log import _frf, make_pair

JOB = "job-7"
E_B = 1e-6
FS = 10_000.0
PID = np.array([3e5, 1e7, 800.0, 1500.0])


def _esc(i: int, e_tail: float) -> tuple[ExperimentRequest, ExperimentResult]:
    """An ESC experiment whose error after each end of motion decays to ``e_tail`` (m)."""
    req, res = make_pair(i)
    e = np.zeros(res.e.size)
    for _, t_m, end in res.segments:
        k = np.arange(end - t_m)
        e[t_m:end] = 5e-6 * np.exp(-k / 20.0) + e_tail
    eid = f"{JOB}-esc-e{i:05d}"
    return (
        req.model_copy(update={"experiment_id": eid}),
        res.model_copy(update={"experiment_id": eid, "e": e}),
    )


def _write(log: JobLog, i: int, e_tail: float, theta: list[float] | None = None) -> None:
    req, res = _esc(i, e_tail)
    log.write_experiment(req, res, theta=[1.0 + i, 2.0] if theta is None else theta,
                         theta_names=["fc", "ri"],
                         metrics={"worst_settling_time_s": 0.01})  # fmt: skip


def test_a_tuning_experiment_of_a_controller_measured_before_is_marked_a_repeat(tmp_path):
    """The tuner's confirmation sends its best controllers again: those rows name the first
    measurement's row; another controller, or a validation of the same one, is no repeat."""
    path = tmp_path / "job.mcap"
    log = JobLog(path, JOB)
    log.write_spec({"task": {"e_b_m": E_B}})
    best = [1.0, 2.0]
    _write(log, 0, 0.0, best)
    _write(log, 1, 0.0, [1.0, 2.0 + 1e-12])  # a neighbour, not the same controller
    _write(log, 2, 0.0, best)
    req, res = _esc(3, 0.0)
    vid = f"{JOB}-val-e00003"
    log.write_experiment(req.model_copy(update={"experiment_id": vid}),
                         res.model_copy(update={"experiment_id": vid}), theta=best,
                         theta_names=["fc", "ri"])  # fmt: skip
    _write(log, 4, 0.0, best)
    log.close()
    rows = LogTail(path, JOB).update().rows_since(0)[1]
    assert [r["kind"] for r in rows] == ["esc", "esc", "esc", "validation", "esc"]
    assert [r["repeat_of"] for r in rows] == [None, None, 0, None, 0]


def test_tail_reads_only_what_was_appended_and_matches_read_log(tmp_path: Path):
    path = tmp_path / "job.mcap"
    log = JobLog(path, JOB)
    log.write_spec({"task": {"e_b_m": E_B}})
    log.write_frf(*_frf())
    tail = LogTail(path, JOB).update()
    assert tail.rows == [] and tail.contents.frf is not None and tail.e_b_m == E_B

    _write(log, 0, 0.0)  # settles
    _write(log, 1, 2e-6)  # never inside 1 um: not settled, whatever the logged time says
    tail.update()
    version, rows = tail.rows_since(0)
    assert [r["settled"] for r in rows] == [True, False]
    assert rows[1]["settling_s"] is None and rows[0]["settling_s"] == 0.01
    assert rows[0]["window_s"] == 150 / FS
    assert [r["j_m"] for r in rows] == [None, None]  # no iteration logged yet
    log.write_iteration(0, 0.0, 0.015, 1e-6, {"experiments": 2}, extra={"tau": 30})
    log.write_feasibility([1.0, 2.0], True, theta_names=["fc", "ri"])
    log.write_feasibility([9.0, 2.0], False, ["|S| > bound"], theta_names=["fc", "ri"],
                          details={"certificate": "rejected"})  # fmt: skip
    # a batch (one /feasibility/batch message) counts as its records
    log.write_feasibilities([[3.0, 1.0], [4.0, 1.0], [5.0, 1.0]], [True, False, False],
                            [[], ["a"], ["b"]], theta_names=["fc", "ri"],
                            details=[{"certificate": "certified"}, {"certificate": "rejected"},
                                     {"certificate": "rejected"}])  # fmt: skip
    _write(log, 2, 0.0)
    tail.update()
    # the new row, and the two the caller has whose J arrived since
    version, rows = tail.rows_since(2, version)
    assert [r["index"] for r in rows] == [0, 1, 2]
    assert rows[0]["j_m"] is not None and rows[2]["j_m"] is None
    pos = tail._pos
    assert tail.rows_since(3, version) == (version, [])
    assert tail.update()._pos == pos  # nothing new: nothing read

    ref = read_log(path)
    for x, row in zip(ref.experiments, tail.rows, strict=True):
        assert row.experiment_id == x.request.experiment_id
        assert row.theta == x.theta.tolist()
    j0 = metrics.peak_after(ref.experiments[1].result.e, ref.experiments[1].result.segments, [30])
    assert tail.rows[1].j_m == float(j0[0]) and tail.rows[1].tau_samples == 30
    assert (tail.counts.accepted, tail.counts.rejected) == (2, 3)
    assert tail.counts.by_status == {"rejected": 3, "certified": 1}
    assert tail.contents.feasibility == [] and len(ref.feasibility) == 5
    log.close()

    # JobLog.resume rewrites the file (a new inode): the tail starts over and agrees
    resumed = JobLog.resume(path)
    _write(resumed, 3, 0.0)
    resumed.close()
    tail.update()
    assert [r.experiment_id for r in tail.rows] == [
        x.request.experiment_id for x in read_log(path).experiments
    ]
    assert len(tail.rows) == 4


def test_linear_controller_response_is_the_familys():
    fam = PidFamily(FS, WIDE_LOWER, WIDE_UPPER)
    f = np.geomspace(10, 4000, 200)
    c, kind = controller_response(fam.to_description(PID), f)
    assert kind == "exact"
    np.testing.assert_allclose(c, fam.frequency_response(PID[None, :], f)[0], rtol=1e-12)


def test_higs_controller_response_is_the_describing_function():
    fam = HigsFamily(FS)
    theta = 0.5 * (fam.lower + fam.upper)
    f = np.geomspace(10, 4000, 200)
    c, kind = controller_response(fam.to_description(theta), f)
    assert kind == "describing function"
    np.testing.assert_allclose(c, fam.describing_response(theta[None, :], f)[0], rtol=1e-9)


def test_loop_data_of_a_logged_controller(tmp_path: Path):
    path = tmp_path / "job.mcap"
    fam = PidFamily(FS, WIDE_LOWER, WIDE_UPPER)
    frf, frf_req = _frf()
    with JobLog(path, JOB) as log:
        log.write_spec({"task": {"e_b_m": E_B}})
        log.write_frf(frf, frf_req)
        req, res = _esc(0, 0.0)
        vid = f"{JOB}-val-esc"
        ctrl = fam.to_description(PID)
        log.write_experiment(
            req.model_copy(update={"experiment_id": vid, "controller": ctrl}),
            res.model_copy(update={"experiment_id": vid}),
            theta=PID, theta_names=list(fam.names), metrics={"worst_settling_time_s": 0.01},
        )  # fmt: skip
    tail = LogTail(path, JOB).update()
    esc = {"validation_id": vid, "pid": PID.tolist(), "worst_settling_ms": 10.0,
           "censored": False, "task_settling_ms": 17.5, "task_censored": False}  # fmt: skip
    result = {"controllers": {"ESC": esc}}
    out = loop_data(tail, result, 6.02)
    c = out["controllers"]["ESC"]
    # both validations reach the page's best-controller facts
    assert [c[k] for k in ("worst_settling_ms", "task_settling_ms", "task_censored")] == [
        10.0, 17.5, False,
    ]  # fmt: skip
    f = frf.frequencies_hz
    loop = frf.response * fam.frequency_response(PID[None, :], f)[0]
    s_db = 20 * np.log10(np.abs(1 / (1 + loop)))
    np.testing.assert_allclose(c["s_db"], s_db, rtol=1e-9)
    np.testing.assert_allclose(np.array(c["l_re"]) + 1j * np.array(c["l_im"]), loop, rtol=1e-12)
    assert c["peak_s_db"] == float(s_db.max()) and c["meets_bound"] == (s_db.max() <= 6.02)
    assert abs(out["circle_radius"] - 10 ** (-6.02 / 20)) < 1e-12
    # the crossover lies between the FRF lines where |L| falls through 1
    k = int(np.flatnonzero(np.abs(loop) < 1)[0])
    assert f[k - 1] <= c["crossover_hz"] <= f[k]
    assert [m["f_hz"] for m in c["marks"]] == [f[np.argmin(abs(np.log(f / m)))] for m in
                                               (20, 50, 100, 200, 500, 1000, 2000)]  # fmt: skip
    assert c["theta_units"] == ["N/m", "N/(m s)", "N s/m", "Hz"]
    # the drive's own sections, as JSON, rebuild the same controller
    assert ControllerMsg(**c["drive"]).c_pre.tolist() == ctrl.c_pre.tolist()


def test_parameter_units_follow_the_families_convention():
    assert [parameter_unit(n) for n in ["fc", "ri", "k", "f_lead", "r_p", "x"]] == [
        "Hz", "1", "N/m", "Hz", "1", "",
    ]  # fmt: skip


def test_live_iterations_keep_the_last_point_of_each_run():
    from services.api.routes_dashboard import last_of_runs

    its = [[0, None, 999], [1, 5e-6, 999], [1, 4e-6, 999], [1, 3e-6, 440], [2, 3e-6, 440],
           [2, 2e-6, 440], [2, 2e-6, 440], [3, 1e-6, 440]]  # fmt: skip
    assert last_of_runs(its) == [[0, None, 999], [1, 4e-6, 999], [1, 3e-6, 440], [2, 2e-6, 440],
                                 [3, 1e-6, 440]]  # fmt: skip
    # answered in pieces (the page polls), a run split between two answers merges back: the
    # page's rule, replace its last point when the next has the same experiments and tau
    for cut in range(len(its) + 1):
        merged = last_of_runs(its[:cut])
        for p in last_of_runs(its[cut:]):
            if merged and merged[-1][0] == p[0] and merged[-1][2] == p[2]:
                merged[-1] = p
            else:
                merged.append(p)
        assert merged == last_of_runs(its), cut


def test_loop_data_names_the_tuned_controller_whatever_the_tuner(tmp_path: Path):
    """The page's best-controller panel shows the controller ``loop_data`` names as tuned: the
    best tuning experiment while the tuner runs, its validation once logged (baselines are
    validated before the tuner's first experiment), the result's ``tuned`` at the end."""
    path = tmp_path / "job.mcap"
    frf, frf_req = _frf()

    def validation(log: JobLog, i: int, name: str) -> None:
        req, res = _esc(i, 0.0)
        vid = f"{JOB}-val-{name}"
        log.write_experiment(req.model_copy(update={"experiment_id": vid}),
                             res.model_copy(update={"experiment_id": vid}), theta=[1.0, 2.0],
                             theta_names=["fc", "ri"], metrics={})  # fmt: skip

    with JobLog(path, JOB) as log:
        log.write_spec({"task": {"e_b_m": E_B}})
        log.write_frf(frf, frf_req)
        validation(log, 0, "fba")
        tail = LogTail(path, JOB).update()
        assert loop_data(tail, None, 6.02)["tuned"] is None  # no tuning experiment yet
        _write(log, 1, 0.0)
        _write(log, 2, 0.0)
        out = loop_data(tail.update(), None, 6.02)
        assert out["tuned"] == "best tuning experiment so far"
        assert set(out["controllers"]) == {"FBA", out["tuned"]}
        assert out["controllers"][out["tuned"]]["experiment_id"] == f"{JOB}-esc-e00001"
        validation(log, 3, "cma-es")
    out = loop_data(tail.update(), None, 6.02)
    assert out["tuned"] == "CMA-ES" and set(out["controllers"]) == {"FBA", "CMA-ES"}
    ids = {"FBA": f"{JOB}-val-fba", "CMA-ES": f"{JOB}-val-cma-es"}
    done = {"controllers": {n: {"validation_id": v} for n, v in ids.items()}, "tuned": "CMA-ES"}
    assert loop_data(tail, done, 6.02)["tuned"] == "CMA-ES"
    # a result from before the field existed: the runner lists the tuned controller first
    done = {"controllers": {n: {"validation_id": ids[n]} for n in ("CMA-ES", "FBA")}}
    assert loop_data(tail, done, 6.02)["tuned"] == "CMA-ES"
