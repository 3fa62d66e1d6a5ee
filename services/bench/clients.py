"""Busy clients against a flat-out job, for ``settle bench --only clients``.

A ``settle serve --embedded-axis wb-ref`` process (the node flat out, pace 0) runs the same job
twice: alone, then with ``pollers`` clients each polling ``GET /jobs/{id}`` once a second (what a
dashboard does) and ``sse`` clients reading ``/jobs/{id}/events``. ``measure()`` returns

- ``experiments_per_s_alone`` / ``experiments_per_s_loaded``: ESC experiments per second between
  the first and the last logged ESC experiment (log times), so the FRF and the start-up do not
  count; ``throughput_loss``: ``1 - loaded / alone`` (goal <= 0.10);
- ``service_cpu_ms_per_experiment_alone`` / ``_loaded``: CPU time (user + system, from /proc)
  of the service process per ESC experiment over the whole job: what the clients cost the
  service, independent of what else the machine runs (the wall-clock rates above are not);
- ``sse_delay_p50_s`` / ``sse_delay_p99_s``: how long after the job emitted an event the SSE
  readers had it (same machine, same clock; goal p99 <= 1 s); ``sse_events`` received in total;
  ``poll_p99_s``: the pollers' response time.

The clients are threads of this process, so they share the machine's two cores with the service
and the node, as a dashboard on the line PC would.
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


def _spec(n: int) -> dict[str, Any]:
    return {
        "name": "bench clients", "axis": {"machine": "wb-ref"}, "baselines": [],
        "controller": {"search": "pid", "lower": _LOWER, "upper": _UPPER},
        "task": {"dwell_s": 0.015, "validation_dwell_s": 0.03},
        "budget": {"max_experiments": n, "max_experiments_per_tau": n},
    }  # fmt: skip


def _esc_rate(http: Any, job_id: str) -> float:
    """ESC experiments per second of log time, first to last."""
    xs = http.get(f"/jobs/{job_id}/experiments").json()
    t = np.array([x["log_time_ns"] for x in xs if "-esc-" in x["experiment_id"]], float) * 1e-9
    return float((t.size - 1) / (t[-1] - t[0])) if t.size > 2 else float("nan")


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


def _reader(url: str, job_id: str, out: list[float]) -> None:
    import httpx

    with httpx.Client(base_url=url, timeout=120) as http:
        with http.stream("GET", f"/jobs/{job_id}/events") as resp:
            for line in resp.iter_lines():
                if not line.startswith("data:"):
                    continue
                event = json.loads(line[5:])
                if "time" in event:
                    out.append(time.time() - event["time"])
                if event.get("kind") == "state" and event["data"].get("state") in (
                    "done", "failed", "cancelled",
                ):  # fmt: skip
                    return


def _one_job(url: str, n: int, pollers: int, sse: int, pid: int) -> dict[str, Any]:
    import httpx

    cpu0 = _cpu_s(pid)
    with httpx.Client(base_url=url, timeout=60) as http:
        r = http.post("/jobs", json=_spec(n))
        r.raise_for_status()
        job_id = r.json()["id"]
        stop = threading.Event()
        polls: list[float] = []
        delays: list[float] = []
        threads = [threading.Thread(target=_poller, args=(url, job_id, stop, polls), daemon=True)
                   for _ in range(pollers)]  # fmt: skip
        threads += [threading.Thread(target=_reader, args=(url, job_id, delays), daemon=True)
                    for _ in range(sse)]  # fmt: skip
        for t in threads:
            t.start()
        deadline = time.monotonic() + 600
        while http.get(f"/jobs/{job_id}").json()["state"] not in ("done", "failed", "cancelled"):
            if time.monotonic() > deadline:
                raise RuntimeError(f"bench job {job_id} did not end within 600 s")
            time.sleep(0.5)
        stop.set()
        for t in threads:
            t.join(30)
        cpu = _cpu_s(pid) - cpu0
        rate = _esc_rate(http, job_id)
        return {"rate": rate, "cpu_ms": 1e3 * cpu / n, "polls": polls, "delays": delays}


def measure(n: int = 600, pollers: int = 16, sse: int = 4) -> dict[str, Any]:
    """See the module docstring; ``n`` ESC experiments per job."""
    import httpx

    from services.embedded import free_port

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(PACKAGE_ROOT), env.get("PYTHONPATH")) if p)
    env.pop("SETTLE_API_TOKEN", None)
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
            alone = _one_job(url, n, 0, 0, proc.pid)
            loaded = _one_job(url, n, pollers, sse, proc.pid)
        finally:
            proc.terminate()
            proc.wait(30)
    d = np.array(loaded["delays"]) if loaded["delays"] else np.array([np.nan])
    p = np.array(loaded["polls"]) if loaded["polls"] else np.array([np.nan])
    return {
        "clients": {"pollers_1hz": pollers, "sse": sse},
        "experiments_per_s_alone": round(alone["rate"], 1),
        "experiments_per_s_loaded": round(loaded["rate"], 1),
        "throughput_loss": round(1.0 - loaded["rate"] / alone["rate"], 3),
        "service_cpu_ms_per_experiment_alone": round(alone["cpu_ms"], 2),
        "service_cpu_ms_per_experiment_loaded": round(loaded["cpu_ms"], 2),
        "sse_events": int(len(loaded["delays"])),
        "sse_delay_p50_s": round(float(np.percentile(d, 50)), 3),
        "sse_delay_p99_s": round(float(np.percentile(d, 99)), 3),
        "poll_p99_s": round(float(np.percentile(p, 99)), 3),
    }
