"""Busy clients against a flat-out job, for ``settle bench --only clients``.

A ``settle serve --embedded-axis wb-ref`` process (the node flat out, pace 0) runs one long job;
while it runs the bench switches ``pollers`` clients polling ``GET /jobs/{id}`` once a second
(what a dashboard does) and ``sse`` clients reading ``/jobs/{id}/events`` on and off in
alternating windows of ``window_s``. Both conditions are measured in the same run, interleaved,
so a machine whose load drifts (other processes) moves both alike: the figures are ratios of
on-windows to off-windows. ``measure()`` returns

- ``experiments_per_s_alone`` / ``experiments_per_s_loaded``: ESC experiments per second in the
  off / on windows (log times, each window trimmed by ``settle_s`` at its start so readers
  connecting or leaving do not count); ``throughput_loss``: ``1 - loaded / alone`` (goal
  <= 0.10);
- ``service_cpu_ms_per_experiment_alone`` / ``_loaded``: CPU time (user + system, from /proc)
  of the service process per ESC experiment in those windows: what the clients cost the service;
- ``sse_delay_p50_s`` / ``sse_delay_p99_s``: how long after the job emitted an event the SSE
  readers had it (same machine, same clock; goal p99 <= 1 s); ``sse_events`` received;
  ``poll_p50_s`` / ``poll_p99_s``: the pollers' response time (goal p99 <= 1 s);
- ``windows``: how many of each.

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
_FINAL = ("done", "failed", "cancelled")


def _spec(n: int) -> dict[str, Any]:
    return {
        "name": "bench clients", "axis": {"machine": "wb-ref"}, "baselines": [],
        "controller": {"search": "pid", "lower": _LOWER, "upper": _UPPER},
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


def _job(url: str, pid: int, n: int, pollers: int, sse: int, window_s: float) -> dict[str, Any]:
    """One job with the clients switched on and off; per window (start, end, on, CPU s)."""
    import httpx

    polls: list[float] = []
    delays: list[float] = []
    windows: list[tuple[float, float, bool, float]] = []
    with httpx.Client(base_url=url, timeout=60) as http:
        r = http.post("/jobs", json=_spec(n))
        r.raise_for_status()
        job_id = r.json()["id"]
        # the FRF and the first experiments (start-up) run before the first window
        while http.get(f"/jobs/{job_id}").json()["progress"].get("experiments", 0) < 5:
            time.sleep(0.2)
        deadline, on = time.monotonic() + 900, False
        while True:
            if time.monotonic() > deadline:
                raise RuntimeError(f"bench job {job_id} did not end within 900 s")
            stop, threads = (
                _clients_on(url, job_id, pollers, sse, polls, delays) if on else (None, [])
            )
            t0, cpu0 = time.time(), _cpu_s(pid)
            time.sleep(window_s)
            t1, cpu1 = time.time(), _cpu_s(pid)
            if stop is not None:
                stop.set()
            state = http.get(f"/jobs/{job_id}").json()["state"]
            windows.append((t0, t1, on, cpu1 - cpu0))
            for t in threads:
                t.join(0.0)  # readers leave at their next event; never waited for
            if state in _FINAL:
                break
            on = not on
        xs = http.get(f"/jobs/{job_id}/experiments").json()
    t = np.array([x["log_time_ns"] for x in xs if "-esc-" in x["experiment_id"]], float) * 1e-9
    return {"t": t, "windows": windows, "polls": polls, "delays": delays}


def _rates(t: np.ndarray, windows: list, settle_s: float) -> dict[bool, tuple[float, float, int]]:
    """Per condition (clients off / on): ESC experiments per s over its windows, each trimmed
    by ``settle_s`` at its start; service CPU ms per ESC experiment over the whole windows;
    the number of windows. The last window (where the job ended) is left out."""
    out = {}
    for on in (False, True):
        mine = [(a, b, c) for a, b, o, c in windows[:-1] if o == on]
        count = sum(int(np.count_nonzero((t >= a + settle_s) & (t < b))) for a, b, _ in mine)
        dur = sum(b - a - settle_s for a, b, _ in mine)
        whole = sum(int(np.count_nonzero((t >= a) & (t < b))) for a, b, _ in mine)
        cpu_ms = 1e3 * sum(c for _, _, c in mine)
        out[on] = (
            count / dur if dur > 0 else float("nan"),
            cpu_ms / whole if whole else float("nan"),
            len(mine),
        )
    return out


def measure(
    n: int = 1500, pollers: int = 16, sse: int = 4, window_s: float = 4.0, settle_s: float = 0.5
) -> dict[str, Any]:
    """See the module docstring; ``n`` ESC experiments in the job."""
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
            run = _job(url, proc.pid, n, pollers, sse, window_s)
        finally:
            proc.terminate()
            proc.wait(30)
    rates = _rates(run["t"], run["windows"], settle_s)
    (alone, cpu_alone, k_off), (loaded, cpu_loaded, k_on) = rates[False], rates[True]
    d = np.array(run["delays"]) if run["delays"] else np.array([np.nan])
    p = np.array(run["polls"]) if run["polls"] else np.array([np.nan])
    return {
        "clients": {"pollers_1hz": pollers, "sse": sse},
        "windows": {"alone": k_off, "loaded": k_on, "window_s": window_s},
        "experiments_per_s_alone": round(alone, 1),
        "experiments_per_s_loaded": round(loaded, 1),
        "throughput_loss": round(1.0 - loaded / alone, 3),
        "service_cpu_ms_per_experiment_alone": round(cpu_alone, 2),
        "service_cpu_ms_per_experiment_loaded": round(cpu_loaded, 2),
        "sse_events": int(len(run["delays"])),
        "sse_delay_p50_s": round(float(np.percentile(d, 50)), 3),
        "sse_delay_p99_s": round(float(np.percentile(d, 99)), 3),
        "poll_p50_s": round(float(np.percentile(p, 50)), 3),
        "poll_p99_s": round(float(np.percentile(p, 99)), 3),
    }


if __name__ == "__main__":
    print(json.dumps(measure(), indent=2))
