"""Fleets end to end with real processes: a router, simulated nodes connected only to it, two
``settle serve`` instances sharing a real PostgreSQL store. The first instance is killed with
SIGKILL while it runs the fleet's jobs; the second picks them up from the store and the logs and,
through a restart of the database, finishes the fleet (its common design and report); no
experiment is repeated or lost: every execution the nodes counted is in exactly one log, and
every logged experiment ran once. The nodes run at a quarter of real time (pace 0.25) and an
instance silent for 2.5 s is taken for dead, to keep the test short (the bench
``fleet-instances`` runs the same at pace 1, 6 s)."""

from __future__ import annotations

import httpx

from hal.client import HalClient
from services.bench.postgres_server import postgres_process
from services.fleet.embedded import EmbeddedFleet
from services.mcap_log import read_log
from tests.api_server import ServeProcess
from tests.fleet_checks import check_common_times
from tests.process_helpers import until

MACHINES = ["wb-001", "wb-002"]
FLEET = {
    "name": "two instances", "machines": MACHINES, "max_concurrent": 2,
    # a given box and no baseline (the FBA design costs ~10 s of CPU per job; test_fleet_cli
    # checks the FBA column): the experiments, the kill and the resume are what is tested here.
    # 120 experiments (~0.1 s each here, after ~9 s of FRF and set-up): both of A's jobs must
    # be caught mid-run, and each starts in a worker process of its own, the second up to ~4 s
    # after the first on a loaded machine (it waits for the pool's next spare); with 20 the
    # first was done before the second had run 3; with 60 the wait for both running timed out
    # at load ~10 (twice, with the tuner's CPU per experiment both before and after session 7's
    # cuts, which shorten a job)
    "job": {"budget": {"max_experiments": 120, "max_experiments_per_tau": 10}, "baselines": [],
            "controller": {"lower": [50, 0.01, 0.1, 1], "upper": [300, 1, 1.7, 16]}},
    "common": {"subset": 2, "max_experiments": 4, "max_experiments_per_tau": 4},
}  # fmt: skip


def _serve(runs, router: str, store: str, name: str, ready: bool = True) -> ServeProcess:
    args = ["--router", router, "--store", store, "--instance", name, "--max-live-jobs", "4",
            "--stale-s", "2.5"]  # fmt: skip
    srv = ServeProcess(runs, axis_args=args)
    if ready:
        srv.wait_ready(120)
    return srv


def test_a_killed_instance_s_jobs_resume_on_the_other(tmp_path) -> None:
    fleet = EmbeddedFleet(MACHINES, pace=0.25)
    with postgres_process() as pg:
        store = pg.url
        runs = tmp_path / "runs"
        # A starts before the router is up: it waits for it (settle serve --router-wait)
        a = _serve(runs, fleet.router.endpoint, store, "A", ready=False)
        b = None
        try:
            until(lambda: "waiting for a router" in a.output(), 60, "A to wait for its router")
            assert a.proc.poll() is None
            fleet.start()
            a.wait_ready(120)
            with httpx.Client(base_url=a.url, timeout=30) as http:
                # bad input: 422 naming the field
                bad = http.post("/fleets", json={**FLEET, "job": {"task": {"e_b_m": -1}}})
                assert bad.status_code == 422
                assert bad.json()["detail"][0]["loc"] == ["body", "job", "task", "e_b_m"]
                none = http.post("/fleets", json={"select": "wb-9*"})
                assert none.status_code == 422 and none.json()["detail"][0]["loc"] == [
                    "body", "select"]  # fmt: skip
                fleet_id = http.post("/fleets", json=FLEET).json()["id"]

                def a_running(experiments: int) -> list[dict]:
                    jobs = http.get(f"/fleets/{fleet_id}").json()["jobs"]
                    mine = [j for j in jobs if j["owner"] == "A" and j["state"] == "running"]
                    done = len(mine) == 2 and min(j["experiments"] for j in mine) >= experiments
                    return mine if done else []

                # A holds the fleet's bound (2 live jobs): B, started now, finds nothing to take
                until(lambda: a_running(0), 60, "two jobs taken by instance A")
                b = _serve(runs, fleet.router.endpoint, store, "B")
                on_a = until(lambda: a_running(3), 180, "A's jobs to run experiments")
            a.kill9()
            with httpx.Client(base_url=b.url, timeout=30) as http:

                def finished() -> dict | None:
                    rec = http.get(f"/fleets/{fleet_id}").json()
                    return rec if rec["state"] in ("done", "failed") else None

                def b_runs_all() -> bool:
                    jobs = http.get(f"/fleets/{fleet_id}").json()["jobs"]
                    return all(
                        j["owner"] == "B" and j["state"] in ("running", "done") for j in jobs
                    )

                # B has taken A's jobs over; now the database restarts under it (its sessions
                # terminated, down 1 s): B's store reconnects and the fleet goes on
                until(b_runs_all, 60, "instance B to take A's jobs over", poll_s=0.2)
                pg.restart(down_s=1.0)
                rec = until(finished, 240, "the fleet to finish on instance B", poll_s=0.5)
                assert rec["state"] == "done", rec["error"]
                assert {j["id"]: j["owner"] for j in rec["jobs"]} == {
                    j["id"]: "B" for j in rec["jobs"]}  # fmt: skip
                assert [f["id"] for f in http.get("/fleets").json()] == [fleet_id]
                png = http.get(f"/fleets/{fleet_id}/plot")
                assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
                report = rec["report"]
                for m in MACHINES:
                    times = report["machines"][m]["worst_settling_ms"]
                    assert set(times) == {"ESC", "common", "common-frf", "FBA"}
                    assert times["FBA"] is None  # no baseline asked for
                    job = http.get(f"/jobs/{fleet_id}-{m}").json()
                    esc = job["result"]["controllers"]["ESC"]
                    assert times["ESC"] == (None if esc["censored"] else esc["worst_settling_ms"])
                check_common_times(report["machines"], runs / fleet_id / "common.mcap")
                # A's jobs were resumed from their logs: the experiments A logged were replayed
                for j in on_a:
                    job = http.get(f"/jobs/{j['id']}").json()
                    assert job["state"] == "done"
                    assert job["progress"]["replayed"] >= 3
            # nothing repeated or lost: the nodes' execution counters equal the logged runs
            logged = 0
            for m in MACHINES:
                log = read_log(runs / f"{fleet_id}-{m}" / "job.mcap")
                assert log.complete and log.result is not None
                ids = [x.request.experiment_id for x in log.experiments]
                assert len(ids) == len(set(ids))
                logged += len(ids) + len(log.frfs)
            common = read_log(runs / fleet_id / "common.mcap")
            logged += len(common.experiments)
            with HalClient([fleet.router.endpoint], mode="client") as hal:
                executed = sum(hal.info(m, "x").executions for m in MACHINES)
            assert executed == logged
        finally:
            if a.proc.poll() is None:
                a.kill9()
            if b is not None:
                assert b.stop() == 0, b.output()
            fleet.stop()
