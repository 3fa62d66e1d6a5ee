"""``settle bench --only fleet``: fleet scaling over a Zenoh router, paced nodes as on machines.

One router and ``max(scales)`` simulated nodes at ``pace`` (1.0: real time), each connected only
to the router; one service instance in this process (JobManager + FleetManager over one Zenoh
client session, SQLite store). For each scale ``n`` a fleet of ``n`` machines runs ESC jobs with a
given box and no baselines (so they reach the experiment phase at once) and no common design;
measured over the window in which all ``n`` jobs are in their ESC phase (from the last to enter
it to the first to leave it):

* ``aggregate_per_s``: experiments per second over all axes, ``per_axis_per_s`` per axis;
* ``cpu_ms_per_experiment``: this process's CPU time (user + system, every thread: jobs,
  tuner, feasibility checks, logging, Zenoh) per experiment; ``router_cpu_ms_per_experiment``
  the router process's, ``nodes_cpu_ms_per_experiment`` all the nodes' together.

``workers=True`` (the default) runs each job in a worker process of its own, as ``settle
serve`` does (:mod:`services.jobs.worker`; ``False``: in threads of one process, where the jobs'
Python work shares one GIL): ``cpu_ms_per_experiment`` then adds the workers' CPU
(``workers_cpu_ms_per_experiment``). 200 experiments a job by default: the workers start, and
so reach their ESC phase, over several seconds, and with fewer the 16-axis window is too short
to measure (60: 0.15 s).

``ratio_per_axis_vs_1`` is the issue's goal (within 10 %: >= 0.9 at 16 axes) and
``axes_per_core`` = 1 / (CPU per experiment x experiments per second of one axis): how many paced
axes one core of a service instance carries. Then the router outage: the largest fleet again,
the router SIGKILLed after ``outage_after`` of the experiments and restarted ``outage_s`` later
on its port; the jobs wait (``waiting_for_axis``) and continue; the nodes' execution counters
are compared with the logged experiments (none repeated, none lost).
"""

from __future__ import annotations

import os
import resource
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

__all__ = ["measure"]

BOX = {"lower": [50, 0.01, 0.1, 1], "upper": [300, 1, 1.7, 16]}


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _proc_cpu_s(pid: int) -> float:
    """CPU time (s) of process ``pid``; NaN once it is gone (the router of the outage run)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children_cpu_s(exclude: set[int]) -> dict[int, float]:
    """CPU time (s) of each child process of this one not in ``exclude``: the nodes, and the
    job workers when jobs run in processes."""
    me, out = os.getpid(), {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        pid = int(stat.parent.name)
        if int(fields[1]) == me and pid not in exclude:
            out[pid] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


class _Window:
    """Experiment events and the all-in-ESC window, from the job manager's listener."""

    def __init__(self, n: int, router_pid: int, nodes: set[int], workers: bool) -> None:
        self.n, self.router_pid = n, router_pid
        # the nodes' pids (children of this process before the jobs); workers: jobs run in
        # worker processes (the other children)
        self.nodes, self.workers = nodes, workers
        self.lock = threading.Lock()
        self.in_esc: set[str] = set()
        self.start: tuple[float, float, float] | None = None
        self.end: tuple[float, float, float] | None = None
        self.times: list[float] = []
        self.waited: set[str] = set()  # jobs that went waiting_for_axis (the router outage)

    def mark(self) -> tuple[float, float, float, dict[int, float], float]:
        children = _children_cpu_s({self.router_pid})
        workers = {p: c for p, c in children.items() if p not in self.nodes and self.workers}
        nodes = sum(c for p, c in children.items() if p in self.nodes)
        return time.perf_counter(), _cpu_s(), _proc_cpu_s(self.router_pid), workers, nodes

    def __call__(self, event: dict) -> None:
        kind, data = event["kind"], event["data"]
        with self.lock:
            if kind == "experiment" and not data.get("replayed"):
                self.times.append(time.perf_counter())
            elif kind == "phase" and data.get("phase") == "esc":
                self.in_esc.add(event["job_id"])
                if len(self.in_esc) == self.n and self.start is None:
                    self.start = self.mark()
            elif kind == "phase" and data.get("phase") == "validation" and self.end is None:
                if self.start is not None:
                    self.end = self.mark()
            elif kind == "state" and data.get("state") == "waiting_for_axis":
                self.waited.add(event["job_id"])

    def figures(self) -> dict[str, Any]:
        if self.start is None or self.end is None:
            return {"error": "no window with every job in its ESC phase"}
        (t0, c0, r0, w0, n0), (t1, c1, r1, w1, n1) = self.start, self.end
        k = sum(1 for t in self.times if t0 < t <= t1)
        dt = t1 - t0
        # a worker that started within the window counts whole, one that ended is not seen
        workers = sum(c - w0.get(pid, 0.0) for pid, c in w1.items())
        out = {
            "axes": self.n, "experiments": k, "window_s": round(dt, 2),
            "aggregate_per_s": round(k / dt, 2), "per_axis_per_s": round(k / dt / self.n, 3),
            "cpu_ms_per_experiment": round(1e3 * (c1 - c0 + workers) / max(k, 1), 2),
            "router_cpu_ms_per_experiment": round(1e3 * (r1 - r0) / max(k, 1), 3),
            "nodes_cpu_ms_per_experiment": round(1e3 * (n1 - n0) / max(k, 1), 2),
        }  # fmt: skip
        if self.workers:
            out["workers_cpu_ms_per_experiment"] = round(1e3 * workers / max(k, 1), 2)
            out["workers"] = len(w1)
        return out


def _run_fleet(
    hal: Any, router: Any, machines: list[str], experiments: int, runs: Path,
    during: Any = None, workers: bool = False,
) -> tuple[_Window, dict[str, Any]]:  # fmt: skip
    from services.api.connector import SharedHalConnector
    from services.fleet.manager import FleetManager
    from services.jobs.manager import JobManager
    from services.jobs.store import JobStore
    from services.jobs.worker import WorkerSession

    n = len(machines)
    # the children started before the jobs (the router, the nodes) are no job workers
    win = _Window(n, router.proc.pid, set(_children_cpu_s({router.proc.pid})), workers)
    session = (
        WorkerSession(connect=(router.endpoint,), mode="client", endpoint=router.endpoint)
        if workers else None
    )  # fmt: skip
    mgr = JobManager(runs, SharedHalConnector(hal, endpoint=router.endpoint),
                     store=JobStore(runs / "jobs.sqlite"), max_live_jobs=n,
                     worker_session=session)  # fmt: skip
    mgr.add_listener(win)
    fm = FleetManager(mgr, endpoint=router.endpoint, capacity=n)
    try:
        fid = fm.create({
            "machines": machines, "max_concurrent": n, "common": {"enabled": False},
            "job": {"baselines": [], "controller": BOX,
                    "budget": {"max_experiments": experiments,
                               "max_experiments_per_tau": experiments}},
        })  # fmt: skip
        if during is not None:
            during(win)
        state = fm.wait(fid, 1800)
        rec = fm.get(fid)
    finally:
        fm.close()
        mgr.close()
    return win, {"fleet_state": state, "jobs": {j["machine"]: j["state"] for j in rec["jobs"]},
                 "errors": sorted({j["error"] for j in rec["jobs"] if j["error"]}),
                 "fleet_id": fid}  # fmt: skip


def measure(
    scales: tuple[int, ...] = (1, 4, 8, 16), pace: float = 1.0, experiments: int = 200,
    outage_after: float = 0.3, outage_s: float = 3.0, workers: bool = True,
) -> dict[str, Any]:  # fmt: skip
    from hal.client import HalClient
    from services.fleet.embedded import EmbeddedFleet
    from services.mcap_log import read_log

    machines = [f"wb-{i:03d}" for i in range(1, max(scales) + 1)]
    out: dict[str, Any] = {"pace": pace, "experiments_per_job": experiments, "scales": {},
                           "jobs_in": "processes" if workers else "threads"}  # fmt: skip
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="settle-bench-fleet-") as tmp, EmbeddedFleet(
        machines, pace=pace, start_timeout_s=600
    ) as fleet:  # fmt: skip
        out["start_s"] = round(time.perf_counter() - t0, 1)
        with HalClient([fleet.router.endpoint], mode="client") as hal:
            for n in scales:
                win, _ = _run_fleet(hal, fleet.router, machines[:n], experiments,
                                    Path(tmp) / f"n{n}", workers=workers)  # fmt: skip
                out["scales"][str(n)] = win.figures()
            one = out["scales"].get("1", {})
            for fig in out["scales"].values():
                if "per_axis_per_s" in fig and "per_axis_per_s" in one:
                    fig["ratio_per_axis_vs_1"] = round(
                        fig["per_axis_per_s"] / one["per_axis_per_s"], 3
                    )
            if "cpu_ms_per_experiment" in one:
                cpu = max(f.get("cpu_ms_per_experiment", 0) for f in out["scales"].values())
                out["axes_per_core"] = round(1e3 / (cpu * one["per_axis_per_s"]), 1)
            before = {m: hal.info(m, "x").executions for m in machines}

            def outage(win: _Window) -> None:
                total = experiments * len(machines)
                while True:
                    with win.lock:
                        if len(win.times) >= outage_after * total:
                            break
                    time.sleep(0.1)
                fleet.router.kill()
                time.sleep(outage_s)
                fleet.router.start()

            runs = Path(tmp) / "outage"
            win, res = _run_fleet(hal, fleet.router, machines, experiments, runs, outage,
                                  workers=workers)  # fmt: skip
            executed = sum(hal.info(m, "x").executions - before[m] for m in machines)
            logged = 0
            for m in machines:
                log = read_log(runs / f"{res['fleet_id']}-{m}" / "job.mcap")
                logged += len(log.experiments) + len(log.frfs)
            out["router_outage"] = {
                "outage_s": outage_s, "fleet": res["fleet_state"],
                "jobs_done": sum(1 for s in res["jobs"].values() if s == "done"),
                "jobs": len(machines), "executed": executed, "logged": logged,
                "errors": res["errors"], "jobs_that_waited": len(win.waited),
            }  # fmt: skip
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out
