"""The service end to end with real processes: a HAL node subprocess (``python -m hal.node sim``
on a loopback port), ``settle serve --endpoint`` under uvicorn, REST calls over HTTP.

(a) the node is killed mid-job → ``waiting_for_axis``; restarted on the same port → ``done``.
(b) the service is killed -9 mid-job → its log yields the flushed experiments; restarted on the
same runs dir → the job is ``interrupted``; resumed → the node executed exactly as many
experiments as for an uninterrupted run, and the result is that run's.
422/404 answers are covered by tests/test_api_http.py.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import httpx
import numpy as np
import pytest

from optimizer.experiment_client import HalAxisClient
from optimizer.studies.headline import HeadlineConfig, measure_plant
from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.manager import JobManager
from services.mcap_log import read_log
from tests.api_server import ServeProcess
from tests.job_results import comparable
from tests.process_helpers import executions, until

REPO = Path(__file__).resolve().parents[1]
MACHINE = "wb-ref"
# the paced node runs in real time: ~50 ms per tuning experiment in these short windows
PACE = 1.0


class Service(ServeProcess):
    """``settle serve --endpoint ENDPOINT --runs-dir DIR`` with an HTTP client on it."""

    def __init__(self, endpoint: str, runs_dir: Path) -> None:
        super().__init__(runs_dir, endpoint=endpoint)
        self.http = httpx.Client(base_url=self.url, timeout=30.0)

    def wait_ready(self, timeout_s: float = 60.0) -> Service:
        super().wait_ready(timeout_s)
        return self

    def job(self, job_id: str) -> dict:
        r = self.http.get(f"/jobs/{job_id}")
        assert r.status_code == 200, r.text
        return r.json()

    def stop(self) -> int | None:
        self.http.close()
        return super().stop()


def _spec(n: int, frf_file: str, **axis) -> dict:
    return {
        "name": "e2e",
        "axis": {"machine": MACHINE, **axis},
        # short windows keep the paced runs short; search and box are the defaults
        "task": {"dwell_s": 0.015, "validation_dwell_s": 0.03},
        "frf": {"file": frf_file},
        "baselines": ["ls"],
        "budget": {"max_experiments": n, "max_experiments_per_tau": n},
    }


@pytest.fixture(scope="module")
def frf_npz(tmp_path_factory) -> str:
    """The plant FRF measured once on an unpaced node: the paced jobs read it from a file."""
    with EmbeddedAxis(MACHINE) as node:
        plant = measure_plant(HalAxisClient(node.client, MACHINE), HeadlineConfig(), "fixture")
    path = tmp_path_factory.mktemp("frf") / "frf.npz"
    np.savez(path, frequencies_hz=plant.frequencies_hz, response=plant.response)
    return str(path)


def _in_data_dir(frf_npz: str, runs: Path) -> str:
    """The FRF file copied into the service's data directory (the only place a spec's paths
    may point into); its path relative to it."""
    runs.mkdir(parents=True, exist_ok=True)
    shutil.copy(frf_npz, runs / "frf.npz")
    return "frf.npz"


def test_node_killed_mid_job_then_back_on_the_same_port(frf_npz, tmp_path):
    n = 20
    node = EmbeddedAxis(MACHINE, pace=PACE).start()
    frf = _in_data_dir(frf_npz, tmp_path / "runs")
    svc = Service(node.endpoint, tmp_path / "runs").wait_ready()
    try:
        r = svc.http.post("/jobs", json=_spec(n, frf, lost_timeout_s=60.0))
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        until(lambda: svc.job(job_id)["progress"]["executed"] >= 3, 60, "3 experiments")
        node.proc.kill()
        job = until(
            lambda: (j := svc.job(job_id))["state"] == "waiting_for_axis" and j, 15,
            "waiting_for_axis",
        )  # fmt: skip
        assert job["state"] == "waiting_for_axis" and job["result"] is None
        assert node.endpoint in job["error"]  # the error names where the axis was
        node.stop()
        node = EmbeddedAxis(MACHINE, port=node.port, pace=PACE).start()
        job = until(lambda: (j := svc.job(job_id))["state"] == "done" and j, 60, "done", 0.2)
        # the search stops a fifth short, kept for the confirmation experiments
        assert n - n // 5 < job["result"]["tuner"]["experiments"] <= n, job
        assert job["error"] == ""  # recovered: the "went away" message is history (in the log)
        log = read_log(tmp_path / "runs" / job_id / "job.mcap")
        ids = [x.request.experiment_id for x in log.experiments]
        assert log.complete and len(ids) == len(set(ids)) == job["experiments"]
        assert any(e.kind == "axis_lost" for e in log.events)
    finally:
        svc.stop()
        node.stop()


def test_service_killed_mid_job_then_resumed_matches_an_uninterrupted_run(frf_npz, tmp_path):
    n = 30
    spec = _spec(n, frf_npz)
    # the uninterrupted reference: same spec, same runner, on an unpaced node
    with EmbeddedAxis(MACHINE) as fast:
        mgr = JobManager(tmp_path / "ref", HalConnector(endpoint=fast.endpoint))
        before = executions(fast)
        ref_id = mgr.create(spec)
        assert mgr.wait(ref_id, 120) == "done", mgr.get(ref_id)["error"]
        ref = mgr.get(ref_id)["result"]
        ref_count = executions(fast) - before
        mgr.close()

    runs = tmp_path / "runs"
    spec = _spec(n, _in_data_dir(frf_npz, runs))
    with EmbeddedAxis(MACHINE, pace=PACE) as node:
        svc = Service(node.endpoint, runs).wait_ready()
        try:
            job_id = svc.http.post("/jobs", json=spec).json()["id"]
            log_path = runs / job_id / "job.mcap"
            until(lambda: svc.job(job_id)["progress"]["executed"] >= 8, 60, "8 experiments")
        finally:
            svc.kill9()
            svc.stop()
        crashed = read_log(log_path)
        assert not crashed.complete and crashed.result is None
        assert 8 <= len(crashed.experiments) < n + 1, "the kill must land mid-job"
        assert [x.index for x in crashed.experiments] == list(range(len(crashed.experiments)))

        svc = Service(node.endpoint, runs).wait_ready()
        try:
            listed = {j["id"]: j["state"] for j in svc.http.get("/jobs").json()}
            assert listed[job_id] == "interrupted"
            r = svc.http.post(f"/jobs/{job_id}/resume")
            assert r.status_code == 200, r.text
            job = until(
                lambda: (j := svc.job(job_id))["state"] in ("done", "failed") and j, 90, "end",
                0.2,
            )  # fmt: skip
            assert job["state"] == "done", job["error"]
        finally:
            svc.stop()
        count = executions(node)
    assert count == ref_count  # not one experiment executed twice at the axis
    assert comparable(job["result"]) == comparable(ref)
    assert job["result"]["controllers"]["ESC"]["theta"] == ref["controllers"]["ESC"]["theta"]
    log = read_log(log_path)
    ids = [x.request.experiment_id for x in log.experiments]
    assert log.complete and len(ids) == len(set(ids)) == count
    assert any(e.kind == "resumed" for e in log.events)
