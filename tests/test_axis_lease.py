"""One owner per axis, held at the node: the lease table's rules, the lease over Zenoh, and two
``settle run`` processes on one axis (the second exits 3 naming the holder; a SIGKILLed holder
frees the axis after the lease's time to live)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hal.client import HalError
from hal.lease import LeaseRequest, LeaseTable
from services.embedded import EmbeddedAxis
from services.jobs.connectors import LocalConnector
from services.jobs.errors import AxisBusy, QueueFull
from services.jobs.manager import JobManager
from services.mcap_log import read_log
from tests.job_specs import fast_job
from tests.process_helpers import until

REPO = Path(__file__).resolve().parents[1]
MACHINE = "wb-004"


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_lease_table_one_owner_renewal_expiry_release():
    clock = Clock()
    table = LeaseTable(clock)
    a = table.handle(LeaseRequest(op="acquire", owner="job-a", ttl_s=2.0))
    assert a.granted and a.owner == "job-a" and a.expires_in_s == 2.0
    b = table.handle(LeaseRequest(op="acquire", owner="job-b", ttl_s=2.0))
    assert not b.granted and b.owner == "job-a" and b.since == a.since
    clock.t = 1.5  # renewed by its holder inside the ttl: still a's, the same "since"
    again = table.handle(LeaseRequest(op="acquire", owner="job-a", ttl_s=2.0))
    assert again.granted and again.since == a.since and again.expires_in_s == 2.0
    assert not table.handle(LeaseRequest(op="release", owner="job-b")).granted
    clock.t = 3.4  # a's renewal runs until 3.5
    assert not table.handle(LeaseRequest(op="acquire", owner="job-b", ttl_s=2.0)).granted
    clock.t = 3.6  # a stopped renewing (crashed): it lapsed
    b = table.handle(LeaseRequest(op="acquire", owner="job-b", ttl_s=2.0))
    assert b.granted and b.owner == "job-b"
    assert table.handle(LeaseRequest(op="release", owner="job-b")).granted
    assert table.handle(LeaseRequest(op="acquire", owner="job-a", ttl_s=1.0)).granted


def test_manager_caps_live_jobs_and_refuses_a_second_owner(tmp_path):
    from hal.backends.sim import SimAxis
    from optimizer.experiment_client import AxisClient

    clients = {}
    for m in ("wb-001", "wb-002"):
        axis = SimAxis(m, "x")
        axis.configure()
        axis.activate()
        clients[(m, "x")] = AxisClient(axis)
    mgr = JobManager(tmp_path, LocalConnector(clients), max_live_jobs=1)
    try:
        spec = fast_job("wb-001", 100_000)
        j1 = mgr.create(spec)
        with pytest.raises(AxisBusy, match=f"axis wb-001/x is busy: job {j1} since "):
            mgr.create({**spec, "budget": {"max_experiments": 1}})
        with pytest.raises(QueueFull, match="limit is 1"):
            mgr.create({**spec, "axis": {"machine": "wb-002"}})
        mgr.cancel(j1)
        assert mgr.wait(j1, 30) == "cancelled"
    finally:
        mgr.close()


def _run(args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.Popen(
        [sys.executable, "-m", "services.cli", "run", *args], cwd=REPO, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip


def test_two_settle_runs_on_one_axis_and_a_crashed_owner(tmp_path):
    spec = fast_job(MACHINE, 2000, "embedded")
    job = tmp_path / "job.json"
    job.write_text(json.dumps(spec))
    with EmbeddedAxis(MACHINE, pace=1.0) as node:
        first = _run([str(job), "--endpoint", node.endpoint, "--runs-dir", str(tmp_path / "a")])
        try:
            logs = until(lambda: list((tmp_path / "a").glob("*/job.mcap")), 60, "first job")
            until(lambda: len(read_log(logs[0]).experiments) >= 2, 60, "first experiments")
            holder = logs[0].parent.name
            second = _run([str(job), "--endpoint", node.endpoint, "--runs-dir",
                           str(tmp_path / "b"), "--json"])  # fmt: skip
            out, err = second.communicate(timeout=60)
            assert second.returncode == 3, err
            msg = f"axis {MACHINE}/x is busy: job {holder} since 20"
            assert msg in json.loads(out)["error"] and msg in err
            assert "Traceback" not in err
            # the node itself refuses a request that does not name the holder
            with pytest.raises(HalError, match=f"is busy: job {holder} since"):
                node.client._query(MACHINE, "x", "experiment", b"not even a frame", 5.0)
            first.send_signal(signal.SIGKILL)  # the holder dies without releasing
            first.wait(10)
            other = LeaseRequest(op="acquire", owner="probe", ttl_s=1.0)
            assert not node.client.lease(MACHINE, "x", other).granted
            reply = until(
                lambda: (r := node.client.lease(MACHINE, "x", other)).granted and r, 10,
                "the lapsed lease", 0.2,
            )  # fmt: skip
            assert reply.owner == "probe"
        finally:
            if first.poll() is None:
                os.killpg(first.pid, signal.SIGKILL)
                first.wait(10)
