"""The job runner against real HAL node subprocesses over tcp/127.0.0.1.

End to end (log == counted), kill -9 of ``settle run`` + ``--resume`` (no experiment repeated at
the axis, same result), axis lost (fail after the timeout / continue when it is back), pause /
queue / cancel, and ``settle demo --json``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from optimizer import metrics
from optimizer.experiment_client import HalAxisClient
from optimizer.studies.headline import HeadlineConfig, measure_plant
from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.errors import AxisBusy, JobConflict
from services.jobs.manager import JobManager
from services.mcap_log import read_log
from tests.job_results import comparable
from tests.process_helpers import executions, until

REPO = Path(__file__).resolve().parents[1]
MACHINE = "wb-003"
# A box around the feasible PID set of the wb stages: skips the random box estimate (speed).
LOWER = [5.7e3, 1e3, 34.7, 100.0]
UPPER = [2.0e6, 3.3e8, 2866.0, 4500.0]
CLI = [sys.executable, "-c", "import sys; from services.cli import main; sys.exit(main())"]


def _spec(endpoint: str, n: int, frf_file: str | None = None, **axis) -> dict:
    spec = {
        "axis": {"machine": MACHINE, "endpoint": endpoint, **axis},
        "controller": {"search": "pid", "lower": LOWER, "upper": UPPER},
        # a short window keeps these process tests fast; the 100 ms default is for real jobs
        "task": {"dwell_s": 0.015, "validation_dwell_s": 0.03},
        "baselines": ["ls"],
        "budget": {"max_experiments": n, "max_experiments_per_tau": n},
    }
    if frf_file is not None:
        spec["frf"] = {"file": frf_file}
    return spec


@pytest.fixture(scope="module")
def fast_node():
    with EmbeddedAxis(MACHINE) as node:
        yield node


@pytest.fixture(scope="module")
def frf_npz(fast_node, tmp_path_factory) -> str:
    """The plant FRF measured once on the fast node, as a file for the paced jobs."""
    client = HalAxisClient(fast_node.client, MACHINE)
    plant = measure_plant(client, HeadlineConfig(), "fixture")
    path = tmp_path_factory.mktemp("frf") / "frf.npz"
    np.savez(path, frequencies_hz=plant.frequencies_hz, response=plant.response)
    return str(path)


def test_job_end_to_end_logs_exactly_the_counted_experiments(fast_node, tmp_path):
    events: list[dict] = []
    mgr = JobManager(tmp_path, HalConnector(endpoint=fast_node.endpoint))
    try:
        mgr.add_listener(events.append)
        before = executions(fast_node)
        spec = {**_spec("embedded", 20), "limits": {"max_abs_e_m": 2e-3, "max_abs_u_n": 290.0}}
        job_id = mgr.create(spec)  # the connector's endpoint wins
        assert mgr.wait(job_id, 120) == "done", mgr.get(job_id)["error"]
        rec = mgr.get(job_id)
        log = read_log(mgr.log_path(job_id))
        ids = [x.request.experiment_id for x in log.experiments]
        # the job's trip limits go with every tuning and validation experiment
        limits = {
            (x.request.limits.max_abs_e_m, x.request.limits.max_abs_u_n) for x in log.experiments
        }
        assert limits == {(2e-3, 290.0)}
        assert log.complete and log.result == rec["result"]
        assert rec["result"]["tuner"]["e_b_m"] == rec["result"]["e_b_m"]  # a PID tunes for e_b
        assert len(set(ids)) == len(ids) == rec["progress"]["executed"]
        # the search stops at 16 (a fifth of the 20 kept for the confirmation experiments,
        # which use what they need): every one counted is logged
        n_esc = sum(i.startswith(f"{job_id}-esc-") for i in ids)
        assert n_esc == rec["result"]["tuner"]["experiments"] and 16 < n_esc <= 20
        # every execution at the axis is in the log (+2: the two identifications, on their channel)
        assert len(log.frfs) == 2 and log.second_frf is not None
        assert (
            executions(fast_node) - before == len(ids) + 2 == len(log.experiments) + len(log.frfs)
        )
        streamed = [e["data"]["experiment_id"] for e in events if e["kind"] == "experiment"]
        assert streamed == ids
        assert [e["seq"] for e in events] == sorted(e["seq"] for e in events)
        states = [e["data"]["state"] for e in events if e["kind"] == "state"]
        assert states == ["running", "done"]  # created queued; no event for the initial state
        # the logged metrics are the settling times the result reports
        val = next(x for x in log.experiments if x.request.experiment_id.endswith("-val-ls"))
        ls_ms = rec["result"]["controllers"]["LS"]["worst_settling_ms"]
        assert val.metrics["worst_settling_time_s"] * 1e3 == pytest.approx(ls_ms, abs=1e-3)
        # censored: still outside the bound at the end of the validation window, from the trace
        unsettled = metrics.unsettled_moves(val.result.e, val.result.segments, 1e-6).size > 0
        assert rec["result"]["controllers"]["LS"]["censored"] == unsettled
        # and on the task's own dwell (15 ms here against the validation's 30 ms)
        task = next(x for x in log.experiments if x.request.experiment_id.endswith("-task-ls"))
        assert {m.dwell_s for m in task.request.trajectory.moves} == {0.015}
        assert {m.dwell_s for m in val.request.trajectory.moves} == {0.03}
        ls = rec["result"]["controllers"]["LS"]
        if ls["task_settling_ms"] is not None:
            got = task.metrics["worst_settling_time_s"] * 1e3
            assert got == pytest.approx(ls["task_settling_ms"], abs=1e-3)
        unsettled = metrics.unsettled_moves(task.result.e, task.result.segments, 1e-6).size > 0
        assert ls["task_censored"] == (unsettled or task.result.status != "ok")
        # the reduction on the task's dwell: from the two task figures, none against a bound
        esc = rec["result"]["controllers"]["ESC"]
        red = rec["result"]["reduction_task_vs_ls"]
        if esc["task_censored"] or ls["task_censored"]:
            assert red is None
        else:
            want = 100 * (1 - esc["task_settling_ms"] / ls["task_settling_ms"])
            assert red == pytest.approx(want, abs=0.06)
        summary = mgr.experiments(job_id)
        assert [s["experiment_id"] for s in summary] == ids
        tr = mgr.trace(job_id, ids[3])
        assert len(tr["e"]) == len(tr["t"]) > 100
        with pytest.raises(JobConflict):
            mgr.resume(job_id)
    finally:
        mgr.close()


def _settle_run(args: list[str], **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen([*CLI, "run", *args], cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)  # fmt: skip


def test_kill_9_mid_job_then_resume_repeats_no_experiment(fast_node, frf_npz, tmp_path):
    n = 30
    # the uninterrupted reference run
    mgr = JobManager(tmp_path / "ref", HalConnector(endpoint=fast_node.endpoint))
    before = executions(fast_node)
    ref_id = mgr.create(_spec("embedded", n, frf_npz))
    assert mgr.wait(ref_id, 120) == "done"
    ref = mgr.get(ref_id)["result"]
    ref_count = executions(fast_node) - before
    mgr.close()

    job = tmp_path / "job.json"
    job.write_text(json.dumps(_spec("embedded", n, frf_npz)))
    runs = tmp_path / "runs"
    with EmbeddedAxis(MACHINE, pace=1.0) as slow:  # real time: ~50 ms per experiment
        proc = _settle_run([str(job), "--endpoint", slow.endpoint, "--runs-dir", str(runs)])
        logs = until(lambda: list(runs.glob("*/job.mcap")), 60, "the job log")
        until(lambda: len(read_log(logs[0]).experiments) >= 8, 60, "8 logged experiments")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        killed_at = len(read_log(logs[0]).experiments)
        assert 8 <= killed_at < n, "the kill must land mid-job"
        resumed = _settle_run(["--resume", str(logs[0].parent), "--endpoint", slow.endpoint,
                               "--json"])  # fmt: skip
        out, err = resumed.communicate(timeout=120)
        assert resumed.returncode == 0, err
        count = executions(slow)
    line = json.loads(out.strip().splitlines()[-1])
    assert line["state"] == "done"
    assert count == ref_count  # no experiment executed twice at the axis
    assert comparable(line, ignore=("state",)) == comparable(ref, ignore=("state",))
    log = read_log(logs[0])
    ids = [x.request.experiment_id for x in log.experiments]
    assert len(ids) == len(set(ids)) == count and log.complete
    assert any(e.kind == "resumed" for e in log.events)


def test_axis_lost_fails_after_timeout_or_continues_when_back(frf_npz, tmp_path):
    node = EmbeddedAxis(MACHINE, pace=1.0).start()
    mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
    try:
        states: list[str] = []
        mgr.add_listener(lambda e: e["kind"] == "state" and states.append(e["data"]["state"]))
        # 1) the node dies and stays away: waiting_for_axis, then failed with the reason
        j1 = mgr.create(_spec("embedded", 500, frf_npz, lost_timeout_s=2.0))
        until(lambda: mgr.get(j1)["progress"]["executed"] >= 3, 60, "3 experiments")
        node.proc.kill()
        until(lambda: mgr.get(j1)["state"] == "waiting_for_axis", 10, "waiting_for_axis")
        t_lost = time.monotonic()
        assert mgr.wait(j1, 30) == "failed"
        assert 1.5 < time.monotonic() - t_lost < 10
        err = mgr.get(j1)["error"]
        assert "lost" in err and "2 s" in err
        assert states[-3:] == ["running", "waiting_for_axis", "failed"]
        # 2) the node comes back on the same endpoint: the job continues and completes
        node.stop()
        node = EmbeddedAxis(MACHINE, port=node.port, pace=1.0).start()
        j2 = mgr.create(_spec("embedded", 25, frf_npz, lost_timeout_s=60.0))
        until(lambda: mgr.get(j2)["progress"]["executed"] >= 3, 60, "3 experiments")
        node.proc.kill()
        until(lambda: mgr.get(j2)["state"] == "waiting_for_axis", 10, "waiting_for_axis")
        node.stop()
        node = EmbeddedAxis(MACHINE, port=node.port, pace=1.0).start()
        assert mgr.wait(j2, 60) == "done", mgr.get(j2)["error"]
        rec = mgr.get(j2)
        log = read_log(mgr.log_path(j2))
        ids = [x.request.experiment_id for x in log.experiments]
        assert len(ids) == len(set(ids)) == rec["progress"]["executed"]
        assert 20 < rec["result"]["tuner"]["experiments"] <= 25  # 5 kept for the confirmation
        assert any(e.kind == "axis_lost" for e in log.events)
    finally:
        mgr.close()
        node.stop()


def test_resume_refuses_a_log_whose_requests_the_pipeline_no_longer_makes(
    frf_npz, tmp_path, monkeypatch
):
    """A changed pipeline (here: other trip limits under the same experiment ids) must not
    pin logged results on controllers that never ran: the resume fails, runs nothing on the
    axis and leaves the log as it was."""
    from services.jobs import manager

    node = EmbeddedAxis(MACHINE, pace=1.0).start()
    mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
    try:
        job_id = mgr.create(_spec("embedded", 500, frf_npz, lost_timeout_s=1.0))
        until(lambda: mgr.get(job_id)["progress"]["executed"] >= 4, 60, "4 experiments")
        node.proc.kill()
        assert mgr.wait(job_id, 30) == "failed"
        logged = [x.request.experiment_id for x in read_log(mgr.log_path(job_id)).experiments]
        node.stop()
        node = EmbeddedAxis(MACHINE, port=node.port, pace=1.0).start()
        parse = manager.parse_logged_spec

        def changed(spec):
            s = parse(spec)
            return s.model_copy(
                update={"limits": s.limits.model_copy(update={"max_abs_u_n": 250.0})}
            )

        monkeypatch.setattr(manager, "parse_logged_spec", changed)
        before = executions(node)
        mgr.resume(job_id)
        assert mgr.wait(job_id, 60) == "failed"
        err = mgr.get(job_id)["error"]
        assert f"logged experiment {logged[0]} was a different request" in err
        assert executions(node) == before  # nothing ran at the axis
        again = [x.request.experiment_id for x in read_log(mgr.log_path(job_id)).experiments]
        assert again == logged
    finally:
        mgr.close()
        node.stop()


def test_pause_busy_axis_and_cancel(frf_npz, tmp_path):
    with EmbeddedAxis(MACHINE, pace=1.0) as node:
        mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
        j1 = mgr.create(_spec("embedded", 500, frf_npz))
        until(lambda: mgr.get(j1)["progress"]["executed"] >= 2, 60, "2 experiments")
        mgr.pause(j1)
        until(lambda: mgr.get(j1)["state"] == "paused", 5, "paused")
        held = executions(node)
        # same axis: j1 holds its lease (paused too), so a second job is refused at once
        with pytest.raises(AxisBusy, match=rf"axis {MACHINE}/x is busy: job {j1} since 20"):
            mgr.create(_spec("embedded", 3, frf_npz))
        assert executions(node) == held
        mgr.resume(j1)
        until(lambda: executions(node) > held + 1, 10, "experiments after resume")
        mgr.cancel(j1)
        assert mgr.wait(j1, 10) == "cancelled"
        j2 = mgr.create(_spec("embedded", 3, frf_npz))  # the lease was released
        assert mgr.wait(j2, 60) == "done"
        with pytest.raises(JobConflict):
            mgr.pause(j1)
        mgr.close()


def test_demo_json_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [*CLI, "demo", "--json", "--budget", "6", "--runs-dir", str(tmp_path)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(line) == {"controllers", "reduction_vs_fba", "reduction_vs_ls", "wall_s", "log"}
    assert set(line["controllers"]) == {"ESC", "FBA", "LS"}
    assert line["controllers"]["ESC"]["experiments"] in (5, 6)  # 1 kept for the confirmation
    assert set(line["controllers"]["ESC"]) == {
        "worst_settling_ms", "task_settling_ms", "experiments", "experiments_to_within_2pct"
    }  # fmt: skip
    assert 1 <= line["controllers"]["ESC"]["experiments_to_within_2pct"] <= 5
    for name in ("FBA", "LS"):
        assert set(line["controllers"][name]) == {
            "worst_settling_ms", "task_settling_ms", "experiments"
        }  # fmt: skip
    esc, fba = line["controllers"]["ESC"]["worst_settling_ms"], line["controllers"]["FBA"]
    assert line["reduction_vs_fba"] == pytest.approx(
        100 * (1 - esc / fba["worst_settling_ms"]), abs=0.06
    )
    log = Path(line["log"])
    # ESC + three validations, each in the 200 ms window and on the task's 100 ms dwell
    logged = read_log(log).experiments
    assert len(logged) == 6 + 3 + 3
    for name, c in line["controllers"].items():
        task = next(x for x in logged if x.request.experiment_id.endswith(f"-task-{name.lower()}"))
        assert {m.dwell_s for m in task.request.trajectory.moves} == {0.1}
        ms = c["task_settling_ms"]
        assert task.metrics["worst_settling_time_s"] * 1e3 == pytest.approx(ms, abs=1e-3)
    # every wb-ref controller settles within the task's 100 ms: the reductions on the task are
    # the two task figures', and the table prints them next to the window's
    result = read_log(log).result
    for base in ("fba", "ls"):
        ref = line["controllers"][base.upper()]["task_settling_ms"]
        want = 100 * (1 - line["controllers"]["ESC"]["task_settling_ms"] / ref)
        assert result[f"reduction_task_vs_{base}"] == pytest.approx(want, abs=0.06)
        red = result[f"reduction_task_vs_{base}"]
        assert f"(on the task's dwell: {red:+.1f} %)" in proc.stderr
    for png in ("errors.png", "tuning.png", "loop.png"):
        assert (log.parent / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_higs_json_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(
        [*CLI, "demo", "--controller", "higs", "--json", "--budget", "6", "--no-plots",
         "--runs-dir", str(tmp_path)],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    line = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(line["controllers"]) == {"ESC-HIGS", "FBA-linear", "FBA-HIGS"}
    assert line["controllers"]["ESC-HIGS"]["experiments"] == 6
    esc = line["controllers"]["ESC-HIGS"]["worst_settling_ms"]
    fba = line["controllers"]["FBA-linear"]["worst_settling_ms"]
    assert line["reduction_vs_fba_linear"] == pytest.approx(100 * (1 - esc / fba), abs=0.06)
    log = read_log(Path(line["log"]))
    higs = [x for x in log.experiments if "-esc-e" in x.request.experiment_id]  # tuning ids
    assert len(higs) == 6 and all(x.request.controller.nonlinear.kind == "higs" for x in higs)
