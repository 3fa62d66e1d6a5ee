"""``settle bench --only fleet-instances``: the judged fleet scenario of issue 16.

A router, ``n`` simulated nodes at pace 1.0 (real time) connected only to it, a PostgreSQL
server (Debian's package, :mod:`services.bench.postgres_server`) and two ``settle serve``
instances (A, B) sharing it as their job store, each taking at most ``n / 2`` jobs. A fleet of
all ``n`` machines is posted to A; once ``kill_after`` of its ESC experiments are done, instance A
is SIGKILLed; later the router is SIGKILLed and restarted on its port ``outage_s`` s later. B
picks up A's jobs from the store and their logs and finishes the fleet (common design and
report). Measured: which jobs moved, the fleet's wall time, and whether every request the nodes
executed is in exactly one log (none repeated, none lost).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from services.bench.postgres_server import postgres_server
from services.embedded import PACKAGE_ROOT, free_port

__all__ = ["measure"]


def _serve(runs: Path, router: str, store: str, name: str, capacity: int) -> tuple[Any, str]:
    port = free_port()
    cmd = [sys.executable, "-m", "services.cli", "serve", "--port", str(port), "--router", router,
           "--store", store, "--instance", name, "--max-live-jobs", str(capacity),
           "--runs-dir", str(runs), "--log-level", "warning"]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(PACKAGE_ROOT))
    env.pop("SETTLE_API_TOKEN", None)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)  # fmt: skip
    return proc, f"http://127.0.0.1:{port}"


def _ready(http: Any, url: str, timeout_s: float = 180) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if http.get(f"{url}/health", timeout=2).status_code == 200:
                return
        except Exception:
            pass
        time.sleep(0.5)
    raise RuntimeError(f"{url}: not ready within {timeout_s} s")


def measure(
    n: int = 16, experiments: int = 100, kill_after: float = 0.3, outage_at: float = 0.6,
    outage_s: float = 3.0,
) -> dict[str, Any]:  # fmt: skip
    import httpx

    from hal.client import HalClient
    from services.fleet.embedded import EmbeddedFleet
    from services.mcap_log import read_log

    machines = [f"wb-{i:03d}" for i in range(1, n + 1)]
    spec = {
        "name": "bench", "machines": machines, "max_concurrent": n,
        "job": {"baselines": ["fba"],
                "budget": {"max_experiments": experiments,
                           "max_experiments_per_tau": min(experiments, 200)}},
        "common": {"subset": 3, "max_experiments": experiments},
    }  # fmt: skip
    t0 = time.perf_counter()
    out: dict[str, Any] = {"axes": n, "experiments_per_job": experiments}
    with (
        tempfile.TemporaryDirectory(prefix="settle-bench-instances-") as tmp,
        postgres_server() as store,
        EmbeddedFleet(machines, pace=1.0, start_timeout_s=600) as fleet,
        httpx.Client(timeout=30) as http,
    ):
        runs = Path(tmp)
        cap = max(1, (n + 1) // 2)
        a, url_a = _serve(runs, fleet.router.endpoint, store, "A", cap)
        b, url_b = _serve(runs, fleet.router.endpoint, store, "B", cap)
        try:
            _ready(http, url_a)
            _ready(http, url_b)
            fid = http.post(f"{url_a}/fleets", json=spec).json()["id"]
            t_fleet = time.perf_counter()
            total = n * experiments

            def fleet_state() -> dict[str, Any]:
                return http.get(f"{url_b}/fleets/{fid}").json()

            def esc_done(rec: dict[str, Any]) -> int:
                return sum(min(j["experiments"], experiments) for j in rec["jobs"])

            while esc_done(rec := fleet_state()) < kill_after * total:
                time.sleep(1)
            on_a = sorted(j["machine"] for j in rec["jobs"] if j["owner"] == "A")
            os.killpg(a.pid, signal.SIGKILL)
            a.wait(10)
            out["killed_instance_jobs"] = on_a
            out["killed_at_experiments"] = esc_done(rec)
            while esc_done(rec := fleet_state()) < outage_at * total:
                time.sleep(1)
            fleet.router.kill()
            time.sleep(outage_s)
            fleet.router.start()
            out["router_outage_at_experiments"] = esc_done(rec)
            while (rec := fleet_state())["state"] not in ("done", "failed"):
                time.sleep(2)
            out["fleet_state"] = rec["state"]
            out["fleet_error"] = rec["error"]
            out["fleet_wall_s"] = round(time.perf_counter() - t_fleet, 1)
            out["owners_at_end"] = {j["machine"]: j["owner"] for j in rec["jobs"]}
            out["jobs_done"] = sum(1 for j in rec["jobs"] if j["state"] == "done")
            report = rec.get("report") or {}
            out["summary"] = report.get("summary")
        finally:
            for p in (a, b):
                if p.poll() is None:
                    os.killpg(p.pid, signal.SIGINT)
                    try:
                        p.wait(30)
                    except subprocess.TimeoutExpired:
                        os.killpg(p.pid, signal.SIGKILL)
                        p.wait(10)
        logged = 0
        for m in machines:
            log = read_log(runs / f"{fid}-{m}" / "job.mcap")
            logged += len(log.experiments) + len(log.frfs)
        common = runs / fid / "common.mcap"
        if common.exists():
            logged += len(read_log(common).experiments)
        with HalClient([fleet.router.endpoint], mode="client") as hal:
            out["executed"] = sum(hal.info(m, "x").executions for m in machines)
        out["logged"] = logged
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out
