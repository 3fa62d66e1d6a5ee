"""Replay of a job log: `settle replay` summary, --repair, --plot, and the `settle hal replay` node.

The log comes from a real tiny tuning job (job runner, in-process simulated wb-ref axis); the
crashed log from a writer process that SIGKILLs itself after a few experiments.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from hal.backends.replay import NOT_IN_LOG, ReplayAxis, experiment_table
from hal.backends.sim import SimAxis
from hal.client import ExperimentRejected, HalClient
from optimizer import metrics
from optimizer.experiment_client import AxisClient
from services import cli
from services.bench.hal_roundtrip import free_port
from services.jobs.connectors import HalConnector, LocalConnector
from services.jobs.manager import JobManager
from services.mcap_log import JobLog, read_log
from services.replay_axis import replay_axis, replay_info

REPO = Path(__file__).resolve().parents[1]
MAIN = "import sys; from services.cli import main; sys.exit(main())"
SPEC = {
    "name": "replay-test",
    "seed": 1,
    "axis": {"machine": "wb-ref", "axis": "x"},
    "budget": {"max_experiments": 6, "max_experiments_per_tau": 3},
}


def _settle(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run(
        [sys.executable, "-c", MAIN, *args], cwd=REPO, env=env, capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip


@pytest.fixture(scope="module")
def sim() -> SimAxis:
    axis = SimAxis("wb-ref", "x")
    axis.configure()
    axis.activate()
    return axis


@pytest.fixture(scope="module")
def job_log(tmp_path_factory, sim) -> Path:
    runs = tmp_path_factory.mktemp("runs")
    mgr = JobManager(runs, LocalConnector({("wb-ref", "x"): AxisClient(sim)}))
    try:
        job_id = mgr.create(SPEC)
        assert mgr.wait(job_id, 60) == "done", mgr.get(job_id)["error"]
        return mgr.log_path(job_id)
    finally:
        mgr.close()


def _json(capsys, *args: str) -> dict:
    capsys.readouterr()
    assert cli.main(["replay", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_settling_table_is_recomputed_from_traces_and_matches_a_fresh_run(
    job_log, sim, capsys, tmp_path
):
    log = read_log(job_log)
    e_b = log.spec["task"]["e_b_m"]
    out = _json(capsys, str(job_log), "--experiment", "2", "--plot", str(tmp_path / "png"))
    assert out["complete"] and out["progress"]["finished"]
    assert out["progress"]["experiments"] == len(log.experiments)
    names = [r["name"] for r in out["table"]]
    assert names == ["ESC", "FBA", "LS", "#2"]
    by_index = {x.index: x for x in log.experiments}
    for row in out["table"]:
        x = by_index[row["experiment_index"]]
        want = metrics.settling_times(x.result.e, x.result.fs_hz, x.result.segments, e_b)
        np.testing.assert_array_equal(row["settling_s"], want)
        assert row["worst_s"] == metrics.worst_settling_time(
            x.result.e, x.result.fs_hz, x.result.segments, e_b
        )
        assert len(row["moves"]) == len(want) == 2
    # the best controller is the job's ESC, and a fresh run of it settles identically
    esc = log.result["controllers"]["ESC"]
    assert out["best"]["theta"] == esc["theta"]
    assert out["best"]["theta_names"] == log.result["theta_names"]
    row = out["table"][0]
    fresh = sim.run_experiment(by_index[row["experiment_index"]].request)
    np.testing.assert_array_equal(
        row["settling_s"], metrics.settling_times(fresh.e, fresh.fs_hz, fresh.segments, e_b)
    )
    assert out["disagreements"] == [] and out["n_checked"] == len(log.experiments)
    pngs = sorted(p.name for p in (tmp_path / "png").iterdir())
    assert pngs == ["error_2.png", "error_ESC.png", "error_FBA.png", "error_LS.png"]
    assert all((tmp_path / "png" / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_a_logged_metric_that_differs_from_the_trace_is_reported(job_log, tmp_path, capsys):
    log = read_log(job_log)
    tampered = tmp_path / "tampered.mcap"
    with JobLog(tampered, "tampered") as out:
        out.write_spec(log.spec)
        for x in log.experiments:
            m = dict(x.metrics)
            if x.index == 1:
                m["worst_settling_time_s"] += 1e-4  # one sample at 10 kHz
            out.write_experiment(x.request, x.result, theta=x.theta, metrics=m)
    out = _json(capsys, str(tampered))
    assert [d["experiment_index"] for d in out["disagreements"]] == [1]
    d = out["disagreements"][0]
    assert d["logged_s"] == pytest.approx(d["recomputed_s"] + 1e-4, abs=1e-12)


_CRASH_WRITER = """
import os, signal, sys
from services.mcap_log import JobLog, read_log
src = read_log(sys.argv[1])
log = JobLog(sys.argv[2], "crashed")
log.write_spec(src.spec)
log.write_frf(src.frf.result, src.frf.measurement)
for x in src.experiments[: int(sys.argv[3])]:
    log.write_experiment(x.request, x.result, theta=x.theta, theta_names=x.theta_names,
                         metrics=x.metrics)
log.write_event("phase", "esc")  # buffered, never flushed: lost with the process
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_crashed_log_is_summarised_unfinished_and_repair_finishes_it(job_log, tmp_path, capsys):
    crashed, repaired = tmp_path / "crashed.mcap", tmp_path / "repaired.mcap"
    n = 6  # FBA and LS validations (their window and the task's dwell), two tuning experiments
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(_CRASH_WRITER), str(job_log), str(crashed), str(n)],
        cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), timeout=60,
    )  # fmt: skip
    assert proc.returncode == -signal.SIGKILL
    out = _json(capsys, str(crashed))
    assert out["complete"] is False and out["progress"]["finished"] is False
    assert out["progress"]["experiments"] == n and out["progress"]["tuning_experiments"] == 2
    assert out["progress"]["last_phase"] is None  # the unflushed event died with the writer
    names = [r["name"] for r in out["table"]]
    assert names == ["ESC*", "FBA", "LS"]
    # ESC* is the tuning experiment with the shortest re-computed worst settling time
    log = read_log(crashed)
    e_b = log.spec["task"]["e_b_m"]
    tuning = [x for x in log.experiments if "-val-" not in x.request.experiment_id]
    worst = [metrics.worst_settling_time(x.result.e, x.result.fs_hz, x.result.segments, e_b)
             for x in tuning]  # fmt: skip
    assert out["table"][0]["experiment_index"] == tuning[int(np.argmin(worst))].index
    assert out["best"]["theta"] == out["table"][0]["theta"]

    fixed = _json(capsys, str(crashed), "--repair", str(repaired))
    assert fixed["repair"]["was_complete"] is False
    assert fixed["complete"] is True and fixed["progress"]["experiments"] == n
    assert fixed["table"] == out["table"]
    assert read_log(repaired).complete and not read_log(crashed).complete


def test_replay_axis_keys_ignore_the_id_and_answer_only_logged_channels(job_log):
    log = read_log(job_log)
    axis = replay_axis(log)
    axis.configure()
    axis.activate()
    x = log.experiments[0]
    assert x.request.channels == ["r", "e", "u"]
    again = axis.run_experiment(x.request.model_copy(update={"experiment_id": "other-id"}))
    assert again.status == "ok" and again.experiment_id == "other-id"
    np.testing.assert_array_equal(again.e, x.result.e)
    only_e = axis.run_experiment(x.request.model_copy(update={"channels": ["e"]}))
    assert only_e.r.size == 0 and only_e.u.size == 0
    np.testing.assert_array_equal(only_e.e, x.result.e)
    no_y = axis.run_experiment(x.request.model_copy(update={"channels": ["e", "y"]}))
    assert no_y.status == "rejected" and no_y.field == "channels"
    ctrl = x.request.controller
    nudged = ctrl.model_copy(update={"ff_gains": ctrl.ff_gains + np.r_[0, 0, 1e-12, 0, 0]})
    miss = axis.run_experiment(x.request.model_copy(update={"controller": nudged}))
    assert miss.status == "rejected" and miss.reason == NOT_IN_LOG
    # limits enter the key as the node clips them: on an axis whose hard |e| limit is the one
    # the request ran with, asking for more is the same request, asking for less is not
    info = replay_info(log)
    e_ran = x.request.limits.max_abs_e_m
    tight = info.hard_limits.model_copy(update={"max_abs_e_m": e_ran})
    info = info.model_copy(update={"hard_limits": tight})
    tight_axis = ReplayAxis(info, experiment_table([(x.request, x.result)], tight))
    tight_axis.configure()
    tight_axis.activate()
    for factor, status in ((10.0, "ok"), (0.5, "rejected")):
        limits = x.request.limits.model_copy(update={"max_abs_e_m": factor * e_ran})
        res = tight_axis.run_experiment(x.request.model_copy(update={"limits": limits}))
        assert res.status == status, factor


@pytest.fixture(scope="module")
def replay_node(job_log):
    """A `settle hal replay` node subprocess serving the job log; yields its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(
        [sys.executable, "-c", MAIN, "hal", "replay", "--log", str(job_log), "--listen", endpoint],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        yield endpoint
    finally:
        proc.terminate()
        assert proc.wait(timeout=15) == 0  # SIGTERM stops the node cleanly


def test_replay_node_answers_a_logged_request_identically_and_rejects_others(job_log, replay_node):
    log = read_log(job_log)
    with HalClient(replay_node) as client:
        assert client.wait_for_axis("wb-ref", "x", timeout=30.0)
        assert client.info("wb-ref", "x").backend == "replay"
        x = next(x for x in log.experiments if "-esc-" in x.request.experiment_id)
        req = x.request.model_copy(update={"experiment_id": "rerun-1"})
        got = client.run_experiment("wb-ref", "x", req, timeout=10.0)
        assert got.status == x.result.status == "ok" and got.experiment_id == "rerun-1"
        for c in ("r", "y", "e", "u", "u_ff"):
            np.testing.assert_array_equal(getattr(got, c), getattr(x.result, c))
        np.testing.assert_array_equal(got.segments, x.result.segments)
        unknown = x.request.model_copy(update={"experiment_id": "rerun-2", "seed": 12345})
        with pytest.raises(ExperimentRejected) as exc:
            client.run_experiment("wb-ref", "x", unknown, timeout=10.0)
        assert exc.value.reason == NOT_IN_LOG and exc.value.field == "request"


def test_the_job_re_run_against_the_replay_node_ends_with_the_same_result(
    job_log, replay_node, tmp_path
):
    original = read_log(job_log)
    mgr = JobManager(tmp_path, HalConnector(endpoint=replay_node))
    try:
        job_id = mgr.create(SPEC)
        assert mgr.wait(job_id, 60) == "done", mgr.get(job_id)["error"]
        rerun = read_log(mgr.log_path(job_id))
    finally:
        mgr.close()
    assert job_id != original.job_id
    assert rerun.result["controllers"].keys() == original.result["controllers"].keys()
    for name, c in original.result["controllers"].items():
        again = rerun.result["controllers"][name]
        assert again["theta"] == c["theta"]
        assert again["worst_settling_ms"] == c["worst_settling_ms"]
    assert rerun.result["tuner"]["rejections"] == 0
    assert len(rerun.experiments) == len(original.experiments)
    for a, b in zip(rerun.experiments, original.experiments, strict=True):
        np.testing.assert_array_equal(a.result.e, b.result.e)


@pytest.mark.parametrize("case", ["missing", "not_mcap", "hal_missing"])
def test_cli_errors_are_one_line_without_traceback(case, tmp_path):
    bogus = tmp_path / "job.toml"
    bogus.write_text("name = 'x'\n")
    args = {
        "missing": ["replay", str(tmp_path / "nope.mcap")],
        "not_mcap": ["replay", str(bogus)],
        "hal_missing": [
            "hal",
            "replay",
            "--log",
            str(tmp_path / "nope.mcap"),
            "--listen",
            f"tcp/127.0.0.1:{free_port()}",
        ],  # fmt: skip
    }[case]
    proc = _settle(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    assert ("not an MCAP file" if case == "not_mcap" else "does not exist") in lines[0]
