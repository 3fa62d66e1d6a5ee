"""``settle fleet``: the embedded run end to end (a router and a simulated node as child
processes, torn down after), its JSON line checked against the store and the logs it wrote, and
its user errors as one line. One machine with the FBA baseline (its design is ~5 s of CPU per
machine); the common design over several machines is checked by test_fleet_instances."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from services.embedded import PACKAGE_ROOT
from services.jobs.store import JobStore
from services.mcap_log import read_log
from tests.fleet_checks import check_common_times
from tests.process_helpers import alive, descendants

ENV = dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT))


def _settle(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True,
                          text=True, env=ENV, timeout=timeout)  # fmt: skip


def test_embedded_fleet_json_line_matches_store_and_logs(tmp_path) -> None:
    runs = tmp_path / "runs"
    job = tmp_path / "job.toml"
    # a given box (the box estimate costs ~20 s of CPU per job here) and the FBA baseline
    job.write_text('baselines = ["fba"]\n[controller]\nlower = [50, 0.01, 0.1, 1]\n'
                   "upper = [300, 1, 1.7, 16]\n")  # fmt: skip
    cmd = [sys.executable, "-m", "services.cli", "fleet", "--embedded", "wb-002",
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
    assert sorted(line["machines"]) == ["wb-002"]
    assert len(children) >= 2  # the router and the node ran ...
    assert not [c for c in children if alive(c)]  # ... and none is left
    store = JobStore(runs / "jobs.sqlite")
    for row in line["machines"].values():
        times = row["worst_settling_ms"]
        assert set(times) == {"ESC", "common", "common-frf", "FBA"}
        rec = store.get(row["job_id"])
        assert rec.state == "done" and rec.fleet == line["fleet_id"]
        c = rec.result["controllers"]
        assert set(row["task_settling_ms"]) == set(times)
        for name in ("ESC", "FBA"):
            expect = None if c[name]["censored"] else c[name]["worst_settling_ms"]
            assert times[name] == expect
            task = None if c[name]["task_censored"] else c[name]["task_settling_ms"]
            assert row["task_settling_ms"][name] == task
        log = read_log(rec.log_path)
        assert len([x for x in log.experiments if "-esc-" in x.request.experiment_id]) == 8
    # the common designs' numbers are the settling times of their logged validation traces
    check_common_times(line["machines"], runs / line["fleet_id"] / "common.mcap")
    common = read_log(runs / line["fleet_id"] / "common.mcap")
    tuned = [x for x in common.experiments if "-esc-e" in x.request.experiment_id]
    assert len(tuned) == len(line["common_design"]["subset"]) * 8  # each candidate on the subset
    assert (runs / line["fleet_id"] / "fleet.png").read_bytes()[:4] == b"\x89PNG"
    store.close()


def _settle_here(capsys, *args: str) -> tuple[int, str, str]:
    """``settle ARGS`` in this process (no interpreter start-up): exit code, stdout, stderr."""
    from services.cli import main

    code = main(list(args))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_fleet_user_errors_are_one_line(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'machines = ["wb-001"]\nrouters = ["tcp/127.0.0.1:7447"]\n[job.task]\ne_b_m = 0\n'
    )
    r = _settle("fleet", str(bad))  # one as a real process: its exit code, no traceback
    assert r.returncode == 2
    assert r.stderr.strip() == (
        f"settle fleet: {bad}: job.task.e_b_m: Input should be greater than 0"
    )
    code, _, err = _settle_here(capsys, "fleet")
    assert code == 2 and err.strip().startswith("settle fleet: give a fleet file")
    norouter = tmp_path / "n.toml"
    norouter.write_text('select = "wb-0*"\n')
    code, out, _ = _settle_here(capsys, "fleet", str(norouter), "--json")
    assert code == 2 and json.loads(out)["error"].endswith(
        "routers: give the routers the nodes connect to"
    )
    from services.embedded import free_port

    dead = tmp_path / "dead.toml"
    dead.write_text(f'machines = ["wb-001"]\nrouters = ["tcp/127.0.0.1:{free_port()}"]\n')
    code, _, err = _settle_here(capsys, "fleet", str(dead), "--runs-dir", str(tmp_path / "runs"))
    assert code == 2
    assert err.startswith("settle fleet: routers: no router answers at tcp/127.0.0.1:")
    code, _, err = _settle_here(
        capsys, "fleet", "--resume", "fleet-x", "--runs-dir", str(tmp_path / "runs")
    )
    assert (code, err.strip()) == (2, "settle fleet: --resume: no fleet 'fleet-x' in this store")
    # an instance's staleness below its heartbeat period would take live instances for dead
    code, _, err = _settle_here(capsys, "serve", "--stale-s", "1", "--runs-dir", str(tmp_path))
    assert code == 2
    assert err.strip() == (
        "settle serve: --stale-s: expected at least 2 s (heartbeats come every 1 s), got 1"
    )
