"""``settle fleet``: the embedded run end to end (a router and one simulated node per machine as
child processes, torn down after), its JSON line checked against the store and the logs it
wrote, and its user errors as one line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from optimizer import metrics
from services.embedded import PACKAGE_ROOT
from services.jobs.store import JobStore
from services.mcap_log import read_log
from tests.process_helpers import alive, descendants

ENV = dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT))


def _settle(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, env=ENV, timeout=timeout)  # fmt: skip


def test_embedded_fleet_json_line_matches_store_and_logs(tmp_path) -> None:
    runs = tmp_path / "runs"
    job = tmp_path / "job.toml"
    # a given box and one baseline: the box estimate and LS cost ~20 s of CPU per job here
    job.write_text('baselines = ["fba"]\n[controller]\nlower = [50, 0.01, 0.1, 1]\n'
                   "upper = [300, 1, 1.7, 16]\n")  # fmt: skip
    cmd = [sys.executable, "-m", "services.cli", "fleet", "--embedded", "wb-001", "wb-002",
           "--max-experiments", "8", "--job", str(job), "--common-subset", "1", "--json",
           "--runs-dir", str(runs)]  # fmt: skip
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV)
    children: set[int] = set()
    while p.poll() is None:
        children |= descendants(p.pid)
        time.sleep(0.2)
    out, err = p.communicate()
    assert p.returncode == 0, err[-2000:]
    lines = out.strip().splitlines()
    assert len(lines) == 1
    line = json.loads(lines[0])
    assert set(line) >= {"fleet_id", "machines", "summary", "wall_s"}
    assert sorted(line["machines"]) == ["wb-001", "wb-002"]
    assert len(children) >= 3  # the router and the two nodes ran ...
    assert not [c for c in children if alive(c)]  # ... and none is left
    store = JobStore(runs / "jobs.sqlite")
    for row in line["machines"].values():
        times = row["worst_settling_ms"]
        assert set(times) == {"ESC", "common", "common-frf", "FBA"}
        rec = store.get(row["job_id"])
        assert rec.state == "done" and rec.fleet == line["fleet_id"]
        c = rec.result["controllers"]
        for name in ("ESC", "FBA"):
            expect = None if c[name]["censored"] else c[name]["worst_settling_ms"]
            assert times[name] == expect
        log = read_log(rec.log_path)
        assert len([x for x in log.experiments if "-esc-" in x.request.experiment_id]) == 8
    # the common designs' numbers are the settling times of their logged validation traces
    common = read_log(runs / line["fleet_id"] / "common.mcap")
    for x in common.experiments:
        eid = x.request.experiment_id
        for design, tag in (("common", "-val-esc-"), ("common-frf", "-val-frf-")):
            if tag in eid:
                m = eid.rsplit(tag, 1)[1]
                r = x.result
                ts = metrics.worst_settling_time(r.e, r.fs_hz, r.segments, 1e-6)
                unsettled = metrics.unsettled_moves(r.e, r.segments, 1e-6).size
                want = None if unsettled else round(1e3 * ts, 3)
                got = line["machines"][m]["worst_settling_ms"][design]
                assert got == want or np.isclose(got, want)
    tuned = [x for x in common.experiments if "-esc-e" in x.request.experiment_id]
    assert len(tuned) == len(line["common_design"]["subset"]) * 8  # each candidate on the subset
    assert (runs / line["fleet_id"] / "fleet.png").read_bytes()[:4] == b"\x89PNG"
    store.close()


def test_fleet_user_errors_are_one_line(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'machines = ["wb-001"]\nrouters = ["tcp/127.0.0.1:7447"]\n[job.task]\ne_b_m = 0\n'
    )
    r = _settle("fleet", str(bad))
    assert r.returncode == 2
    assert r.stderr.strip() == (
        f"settle fleet: {bad}: job.task.e_b_m: Input should be greater than 0"
    )
    r = _settle("fleet")
    assert r.returncode == 2 and r.stderr.strip().startswith("settle fleet: give a fleet file")
    norouter = tmp_path / "n.toml"
    norouter.write_text('select = "wb-0*"\n')
    r = _settle("fleet", str(norouter), "--json")
    assert r.returncode == 2 and json.loads(r.stdout)["error"].endswith(
        "routers: give the routers the nodes connect to"
    )
    from services.embedded import free_port

    dead = tmp_path / "dead.toml"
    dead.write_text(f'machines = ["wb-001"]\nrouters = ["tcp/127.0.0.1:{free_port()}"]\n')
    r = _settle("fleet", str(dead), "--runs-dir", str(tmp_path / "runs"))
    assert r.returncode == 2
    assert r.stderr.startswith("settle fleet: routers: no router answers at tcp/127.0.0.1:")
    r = _settle("fleet", "--resume", "fleet-x", "--runs-dir", str(tmp_path / "runs"))
    assert (r.returncode, r.stderr.strip()) == (
        2, "settle fleet: --resume: no fleet 'fleet-x' in this store")  # fmt: skip
