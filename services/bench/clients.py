"""Busy clients against a flat-out job, for ``settle bench --only clients``.

A ``settle serve --embedded-axis wb-ref`` process (the node flat out, pace 0) runs PID jobs back
to back — the tuner ends a job when it is done (issue 18's ends once the tau interval is within
1 %, ~150 experiments), so whatever it does the bench starts the next — while it switches
``pollers`` clients polling ``GET /jobs/{id}`` once a second (what a dashboard does) and ``sse``
clients reading ``/jobs/{id}/events`` on and off in alternating windows of ``window_s``. A window
counts only when one job was in its ESC phase at both its ends (a job starting or ending in it
is not flat out), and the bench runs until each kind has ``min_windows`` of them; it raises
if that takes longer than ``max_s``. Both conditions are measured in the same run, interleaved,
so a machine whose load drifts (other processes) moves both alike: the figures are ratios of
on-windows to off-windows. ``measure()`` returns

- ``experiments_per_s_alone`` / ``experiments_per_s_loaded``: ESC experiments per second in the
  off / on windows (log times, each window trimmed by ``settle_s`` at its start so readers
  connecting or leaving do not count); ``throughput_loss``: ``1 - loaded / alone`` (goal
  <= 0.10);
- ``service_cpu_ms_per_experiment_alone`` / ``_loaded``: CPU time (user + system, from /proc)
  of the service process per ESC experiment in those windows: what the clients cost the service;
  ``worker_cpu_ms_per_experiment_*``: the same for the job's worker process (the tuner, the
  certificates, the log; 0 with ``workers="thread"``, where that is in the service's figure);
  ``worker_cpu_s_per_s_*``: the worker's CPU seconds per second, the share of the machine the
  job got;
- ``sse_delay_p50_s`` / ``sse_delay_p99_s``: how long after the job emitted an event the SSE
  readers had it (same machine, same clock; goal p99 <= 1 s); ``sse_events`` received;
  ``poll_p50_s`` / ``poll_p99_s``: the pollers' response time;
- ``windows``: how many of each; ``jobs``: how many jobs ran.

The clients are threads of this process, so they share the machine's two cores with the service,
the job's worker and the node, as a dashboard on the line PC would. ``workers="thread"`` runs the
jobs in the service's process (``SETTLE_JOB_WORKERS=thread``), as before issue 13's worker
processes, for a paired comparison: ``python -m services.bench.clients thread``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["measure"]

PACKAGE_ROOT = Path(__file__).resolve().parents[2]
# a box around the feasible PID set of the wb stages: no random box estimate before the ESC
_LOWER = [5.7e3, 1e3, 34.7, 100.0]
_UPPER = [2.0e6, 3.3e8, 2866.0, 4500.0]
_FINAL = ("done", "failed", "cancelled")


# the bench's job's controller section per family: PID (ESC with issue 18's model-based levels:
# ~100 ms of tuner CPU per experiment) in a box around the feasible set, or HIGS at its defaults
# (the DIRECT levels: a few ms; the node's HIGS loop is the cost)
_CONTROLLERS: dict[str, dict[str, Any]] = {
    "pid": {"family": "pid", "search": "pid", "lower": _LOWER, "upper": _UPPER},
    "higs": {"family": "higs"},
}


def _spec(n: int, family: str = "pid") -> dict[str, Any]:
    """The bench's job: ``n`` experiments of the ``family`` controller (:data:`_CONTROLLERS`)."""
    if family not in _CONTROLLERS:
        raise ValueError(f"family: the clients bench has a job for {sorted(_CONTROLLERS)}")
    return {
        "name": "bench clients", "axis": {"machine": "wb-ref"}, "baselines": [],
        "controller": _CONTROLLERS[family],
        "task": {"dwell_s": 0.015, "validation_dwell_s": 0.03},
        "budget": {"max_experiments": n, "max_experiments_per_tau": n},
    }  # fmt: skip


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _poller(url: str, job_id: str, stop: threading.Event, out: list[float]) -> None:
    import httpx

    with httpx.Client(base_url=url, timeout=30) as http:
        while not stop.is_set():
            t0 = time.perf_counter()
            http.get(f"/jobs/{job_id}")
            out.append(time.perf_counter() - t0)
            stop.wait(max(1.0 - (time.perf_counter() - t0), 0.0))


def _reader(url: str, job_id: str, stop: threading.Event, out: list[float]) -> None:
    import httpx

    with httpx.Client(base_url=url, timeout=120) as http:
        with http.stream("GET", f"/jobs/{job_id}/events") as resp:
            for line in resp.iter_lines():
                if stop.is_set():
                    return
                if not line.startswith("data:"):
                    continue
                event = json.loads(line[5:])
                if "time" in event:
                    out.append(time.time() - event["time"])
                if event.get("kind") == "state" and event["data"].get("state") in _FINAL:
                    return


def _clients_on(url: str, job_id: str, pollers: int, sse: int, polls: list, delays: list):
    """Start the clients; returns their stop event and threads."""
    stop = threading.Event()
    threads = [threading.Thread(target=_poller, args=(url, job_id, stop, polls), daemon=True)
               for _ in range(pollers)]  # fmt: skip
    threads += [threading.Thread(target=_reader, args=(url, job_id, stop, delays), daemon=True)
                for _ in range(sse)]  # fmt: skip
    for t in threads:
        t.start()
    return stop, threads


class _Jobs:
    """Jobs back to back on the axis: a tuner that ends early (issue 18's PID ends once the tau
    interval is within 1 %, ~150 experiments) must not end the bench. ``now()``: the current
    job's id and whether it is in its ESC phase."""

    def __init__(self, url: str, n: int, family: str) -> None:
        import httpx

        self.http = httpx.Client(base_url=url, timeout=60)
        self.n = n
        self.family = family
        self.ids: list[str] = []
        self._lock = threading.Lock()

    def now(self) -> tuple[str, bool]:
        """The running job (starting the next one when the last ended) and whether its ESC
        phase runs."""
        with self._lock:
            if self.ids:
                j = self.http.get(f"/jobs/{self.ids[-1]}").json()
                if j["state"] not in _FINAL:
                    return self.ids[-1], j["progress"].get("phase") == "esc"
                if j["state"] != "done":
                    raise RuntimeError(f"bench job {self.ids[-1]} {j['state']}: {j['error']}")
            r = self.http.post("/jobs", json=_spec(self.n, self.family))
            r.raise_for_status()
            self.ids.append(r.json()["id"])
            return self.ids[-1], False

    def esc_times(self, job_id: str) -> np.ndarray:
        """Log times (s since the epoch) of the job's ESC experiments."""
        xs = self.http.get(f"/jobs/{job_id}/experiments").json()
        return np.array([x["log_time_ns"] for x in xs if "-esc-" in x["experiment_id"]]) * 1e-9


def _job(
    url: str, pid: int, n: int, pollers: int, sse: int, window_s: float, min_windows: int,
    max_s: float, family: str,
) -> dict[str, Any]:  # fmt: skip
    """Clients switched on and off in alternating windows, jobs back to back, until each kind
    has ``min_windows`` whole windows inside one job's ESC phase; per window (start, end, on,
    service CPU s, job workers' CPU s, job id). Raises when that takes more than ``max_s``."""
    polls: list[float] = []
    delays: list[float] = []
    windows: list[tuple[float, float, bool, float, float, str]] = []
    jobs = _Jobs(url, n, family)
    try:
        deadline, on = time.monotonic() + max_s, False
        while min(sum(w[2] == k for w in windows) for k in (False, True)) < min_windows:
            if time.monotonic() > deadline:
                _check_windows(windows, min_windows, f"within {max_s:g} s")
            job0, esc0 = jobs.now()
            stop, threads = (
                _clients_on(url, job0, pollers, sse, polls, delays) if on else (None, [])
            )
            t0, cpu0 = time.time(), _cpu_s(pid)
            wcpu0 = _workers_cpu_s(pid)
            time.sleep(window_s)
            t1, cpu1 = time.time(), _cpu_s(pid)
            wcpu1 = _workers_cpu_s(pid)
            if stop is not None:
                stop.set()
            job1, esc1 = jobs.now()
            for t in threads:
                t.join(0.0)  # readers leave at their next event; never waited for
            busy = {p for p, (_, job) in wcpu1.items() if job}
            spare_s = sum(c for p, (c, _) in wcpu1.items() if p not in busy) - sum(
                c for p, (c, _) in wcpu0.items() if p not in busy
            )
            # a job ended or began in it, or the next job's spare worker was starting (~1.3 s of
            # CPU for its imports): not a flat-out window
            if job0 == job1 and esc0 and esc1 and set(wcpu0) == set(wcpu1) and spare_s < 0.05:
                worker = sum(wcpu1[p][0] - wcpu0[p][0] for p in busy)
                windows.append((t0, t1, on, cpu1 - cpu0, worker, job0))
            on = not on
        times = {j: jobs.esc_times(j) for j in {w[5] for w in windows}}
    finally:
        jobs.http.close()
    return {"times": times, "windows": windows, "polls": polls, "delays": delays,
            "jobs": len(jobs.ids)}  # fmt: skip


def _check_windows(windows: list, min_windows: int, when: str) -> None:
    """Raise unless each kind (alone, loaded) has ``min_windows`` windows: a figure from fewer
    is no figure (a NaN or one window would pass for a result)."""
    k = {c: sum(w[2] == c for w in windows) for c in (False, True)}
    if min(k.values()) < min_windows:
        raise RuntimeError(
            f"clients bench: {k[False]} windows alone and {k[True]} loaded inside an ESC phase "
            f"{when}; {min_windows} of each are needed"
        )


def _workers_cpu_s(pid: int) -> dict[int, tuple[float, bool]]:
    """CPU seconds so far of each job worker process (:mod:`services.jobs.worker`) of ``pid``,
    and whether it runs a job (has a job log open; else it is the spare)."""
    out = {}
    for child in Path("/proc").glob("[0-9]*"):
        try:
            stat = (child / "stat").read_text()
            if int(stat.rsplit(")", 1)[1].split()[1]) != pid:
                continue
            cmd = (child / "cmdline").read_bytes().split(b"\0")
        except (OSError, ValueError):
            continue
        if b"services.jobs.worker" in cmd:
            out[int(child.name)] = (_cpu_s(int(child.name)), _holds_log(child))
    return out


def _holds_log(proc: Path) -> bool:
    try:
        return any(os.readlink(fd).endswith("job.mcap") for fd in (proc / "fd").iterdir())
    except OSError:
        return False


def _rates(
    times: dict[str, np.ndarray], windows: list, settle_s: float
) -> dict[bool, tuple[float, float, float, int]]:
    """Per condition (clients off / on): ESC experiments per s over its windows, each trimmed
    by ``settle_s`` at its start; the service's and the job workers' CPU ms per ESC experiment
    over the whole windows; the number of windows."""
    out = {}
    for on in (False, True):
        mine = [w for w in windows if w[2] == on]
        count = whole = 0
        for a, b, _, _, _, job in mine:
            t = times[job]
            count += int(np.count_nonzero((t >= a + settle_s) & (t < b)))
            whole += int(np.count_nonzero((t >= a) & (t < b)))
        dur = sum(w[1] - w[0] - settle_s for w in mine)
        cpu_ms = 1e3 * sum(w[3] for w in mine)
        worker_ms = 1e3 * sum(w[4] for w in mine)
        nan = float("nan")
        out[on] = (
            count / dur if dur > 0 else nan,
            cpu_ms / whole if whole else nan,
            worker_ms / whole if whole else nan,
            len(mine),
        )
    return out


def _share(windows: list, on: bool) -> float:
    """The job workers' CPU seconds per second of the ``on`` windows: the machine's share the
    job got. Unlike experiments/s it does not move with the tuner's cost per experiment, which
    varies by +-30 % over a PID job (the model's size), so on a slow machine with few windows
    it tells what the clients took from the job more surely."""
    mine = [w for w in windows if w[2] == on]
    return round(sum(w[4] for w in mine) / sum(w[1] - w[0] for w in mine), 3) if mine else 0.0


def measure(
    n: int = 1500, pollers: int = 16, sse: int = 4, window_s: float = 4.0, settle_s: float = 0.5,
    min_windows: int = 6, max_s: float = 900.0, workers: str = "process", family: str = "pid",
) -> dict[str, Any]:  # fmt: skip
    """See the module docstring; ``n`` ESC experiments at most per job; ``workers``: where the
    service runs jobs (``SETTLE_JOB_WORKERS``: ``process`` or ``thread``)."""
    import httpx

    from services.embedded import free_port

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(PACKAGE_ROOT), env.get("PYTHONPATH")) if p)
    env.pop("SETTLE_API_TOKEN", None)
    env["SETTLE_JOB_WORKERS"] = workers
    with tempfile.TemporaryDirectory() as runs:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "serve", "--port", str(port),
             "--embedded-axis", "wb-ref", "--runs-dir", runs, "--log-level", "warning"],
            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 120
            while True:
                try:
                    if httpx.get(f"{url}/health", timeout=1).json()["axes_alive"] >= 1:
                        break
                except httpx.HTTPError:
                    pass
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("settle serve did not come up for the clients bench")
                time.sleep(0.2)
            run = _job(url, proc.pid, n, pollers, sse, window_s, min_windows, max_s, family)
        finally:
            proc.terminate()
            proc.wait(30)
    _check_windows(run["windows"], min_windows, "at the end")
    rates = _rates(run["times"], run["windows"], settle_s)
    (alone, cpu_alone, w_alone, k_off), (loaded, cpu_loaded, w_loaded, k_on) = (
        rates[False], rates[True]
    )  # fmt: skip
    d = np.array(run["delays"]) if run["delays"] else np.array([np.nan])
    p = np.array(run["polls"]) if run["polls"] else np.array([np.nan])
    return {
        "clients": {"pollers_1hz": pollers, "sse": sse},
        "job_workers": workers,
        "family": family,
        "jobs": run["jobs"],
        "windows": {"alone": k_off, "loaded": k_on, "window_s": window_s},
        "experiments_per_s_alone": round(alone, 1),
        "experiments_per_s_loaded": round(loaded, 1),
        "throughput_loss": round(1.0 - loaded / alone, 3),
        "service_cpu_ms_per_experiment_alone": round(cpu_alone, 2),
        "service_cpu_ms_per_experiment_loaded": round(cpu_loaded, 2),
        "worker_cpu_ms_per_experiment_alone": round(w_alone, 2),
        "worker_cpu_ms_per_experiment_loaded": round(w_loaded, 2),
        "worker_cpu_s_per_s_alone": _share(run["windows"], False),
        "worker_cpu_s_per_s_loaded": _share(run["windows"], True),
        "sse_events": int(len(run["delays"])),
        "sse_delay_p50_s": round(float(np.percentile(d, 50)), 3),
        "sse_delay_p99_s": round(float(np.percentile(d, 99)), 3),
        "poll_p50_s": round(float(np.percentile(p, 50)), 3),
        "poll_p99_s": round(float(np.percentile(p, 99)), 3),
    }


if __name__ == "__main__":
    # python -m services.bench.clients [process|thread] [pid|higs]
    given = sys.argv[1:3]
    argv = given + ["process", "pid"][len(given) :]
    print(json.dumps(measure(workers=argv[0], family=argv[1]), indent=2))
