"""Jobs of ``settle serve`` in worker processes (:mod:`services.jobs.worker`), with real processes:
a sim node, ``settle serve --endpoint``, HTTP and SSE clients.

- The job runs in a worker (it holds the job's log open, the service does not), and its events
  reach an SSE reader: every logged experiment is accounted for by the streamed ones (each
  stands for ``coalesced`` of them), the state goes running → done.
- Same spec, same result and same logged experiments as the job run in a thread of a
  :class:`JobManager` (``settle run``'s way).
- A worker killed mid-job leaves the job ``failed`` naming the signal; resumed over REST it
  completes without repeating a logged experiment.
- SIGKILL of the service: the worker ends too (it reads EOF on its pipe).
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import httpx
import pytest

from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.manager import JobManager
from services.mcap_log import read_log
from tests.api_server import ServeProcess
from tests.job_results import comparable
from tests.job_specs import fast_job
from tests.process_helpers import alive, descendants, until

MACHINE = "wb-ref"


def _spec(n: int) -> dict:
    return fast_job(MACHINE, n)


def _workers(serve_pid: int) -> set[int]:
    """The service's job worker processes (a spare among them)."""
    out = set()
    for pid in descendants(serve_pid):
        try:
            if b"services.jobs.worker" in Path(f"/proc/{pid}/cmdline").read_bytes():
                out.add(pid)
        except OSError:
            pass
    return out


def _holds(pid: int, path: Path) -> bool:
    """Whether process ``pid`` has ``path`` open."""
    try:
        return any(
            os.readlink(fd) == str(path.resolve()) for fd in Path(f"/proc/{pid}/fd").iterdir()
        )
    except OSError:
        return False


def _final(http: httpx.Client, job_id: str, timeout_s: float = 120.0) -> dict:
    return until(
        lambda: (j := http.get(f"/jobs/{job_id}").json())["state"]
        in ("done", "failed", "cancelled", "interrupted")
        and j,
        timeout_s, f"job {job_id} final", 0.1,
    )  # fmt: skip


@pytest.fixture(scope="module")
def node():
    with EmbeddedAxis(MACHINE) as n:
        yield n


def test_worker_runs_the_job_streams_its_events_and_matches_a_thread(node, tmp_path):
    runs = tmp_path / "runs"
    svc = ServeProcess(runs, endpoint=node.endpoint)
    http = httpx.Client(base_url=svc.url, timeout=30)
    try:
        svc.wait_ready()
        r = http.post("/jobs", json=_spec(25))
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        log_path = runs / job_id / "job.mcap"
        events, holders, snapshot = [], set(), None
        with http.stream("GET", f"/jobs/{job_id}/events", timeout=120) as resp:
            for line in resp.iter_lines():
                if not holders and log_path.exists():
                    holders = {p for p in _workers(svc.proc.pid) if _holds(p, log_path)}
                if line.startswith("data:") and "kind" in (ev := json.loads(line[5:])):
                    events.append(ev)
                    if ev["kind"] == "state" and ev["data"]["state"] == "done":
                        break
                elif line.startswith("data:") and snapshot is None:
                    snapshot = ev  # the first, a snapshot of the job (no kind)
        assert len(holders) == 1 and not _holds(svc.proc.pid, log_path)  # the worker writes
        job = http.get(f"/jobs/{job_id}").json()
        assert job["state"] == "done", job["error"]
        log = read_log(log_path)
        ids = [x.request.experiment_id for x in log.experiments]
        streamed = [e["data"] for e in events if e["kind"] == "experiment"]
        assert "dropped" not in {e["kind"] for e in events}
        assert all(ids[d["index"]] == d["experiment_id"] for d in streamed)  # the log's order
        assert streamed[-1]["index"] == len(ids) - 1
        # each stands for the ones since the one before: none lost on the way from the worker
        for a, b in zip(streamed, streamed[1:], strict=False):
            assert b["index"] - a["index"] == b.get("coalesced", 1)
        assert [e["seq"] for e in events] == sorted(e["seq"] for e in events)
        # the snapshot's state first: a job the worker took before the stream opened is
        # already running there (the stream subscribes, then snapshots: nothing in between)
        assert snapshot is not None
        states = [snapshot["state"]] + [e["data"]["state"] for e in events if e["kind"] == "state"]
        assert states[-2:] == ["running", "done"]
        assert job["progress"]["executed"] == len(ids)
    finally:
        http.close()
        svc.stop()
    # the same spec in a thread of a manager, on the same node
    mgr = JobManager(tmp_path / "thread", HalConnector(endpoint=node.endpoint))
    try:
        ref_id = mgr.create(_spec(25))
        assert mgr.wait(ref_id, 120) == "done", mgr.get(ref_id)["error"]
        ref = mgr.get(ref_id)["result"]
        ref_log = read_log(mgr.log_path(ref_id))
    finally:
        mgr.close()
    assert comparable(job["result"]) == comparable(ref)
    strip = len(job_id)
    assert [
        (x.request.experiment_id[strip:], x.result.status, x.metrics) for x in log.experiments
    ] == [
        (x.request.experiment_id[len(ref_id) :], x.result.status, x.metrics)
        for x in ref_log.experiments
    ]


def test_a_killed_worker_fails_the_job_resumably_and_one_dies_with_the_service(node, tmp_path):
    runs = tmp_path / "runs"
    svc = ServeProcess(runs, endpoint=node.endpoint)
    http = httpx.Client(base_url=svc.url, timeout=30)
    try:
        svc.wait_ready()
        job_id = http.post("/jobs", json=_spec(60)).json()["id"]
        log_path = runs / job_id / "job.mcap"
        until(lambda: http.get(f"/jobs/{job_id}").json()["progress"]["executed"] >= 5, 60,
              "5 experiments", 0.02)  # fmt: skip
        (worker,) = until(
            lambda: {p for p in _workers(svc.proc.pid) if _holds(p, log_path)}, 10, "worker"
        )
        os.kill(worker, signal.SIGKILL)
        job = _final(http, job_id)
        assert job["state"] == "failed"
        assert f"worker process (pid {worker}) died (signal 9)" in job["error"]
        logged = [x.request.experiment_id for x in read_log(log_path).experiments]
        assert 5 <= len(logged) < 60
        r = http.post(f"/jobs/{job_id}/resume")
        assert r.status_code == 200, r.text
        job = _final(http, job_id)
        assert job["state"] == "done", job["error"]
        log = read_log(log_path)
        ids = [x.request.experiment_id for x in log.experiments]
        assert ids[: len(logged)] == logged and len(ids) == len(set(ids))
        assert sum(f"{job_id}-esc-" in i for i in ids) == job["result"]["tuner"]["experiments"]
        assert any(e.kind == "resumed" for e in log.events) and log.complete

        # SIGKILL of the service mid-job: its worker goes too
        job_id = http.post("/jobs", json=_spec(400)).json()["id"]
        log_path = runs / job_id / "job.mcap"
        until(lambda: http.get(f"/jobs/{job_id}").json()["progress"]["executed"] >= 3, 60,
              "3 experiments", 0.05)  # fmt: skip
        workers = _workers(svc.proc.pid)
        assert any(_holds(p, log_path) for p in workers)
        os.kill(svc.proc.pid, signal.SIGKILL)
        svc.proc.wait(10)
        until(lambda: not any(alive(p) for p in workers), 10, "the workers end with the service")
    finally:
        http.close()
        svc.stop()
