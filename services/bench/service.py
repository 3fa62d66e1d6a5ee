"""Service numbers for ``settle bench``: whole jobs through the JobManager over Zenoh.

``measure()`` returns ``{"experiments_per_s_end_to_end": x, "logging_share": y,
"logging_share_unpaced": y0, "peak_rss_mb_5000_experiments": z}``; every job runs in a fresh
process against a simulated HAL node subprocess on loopback Zenoh (FRF, box estimate, LS
baseline, ESC, validation):

- x: experiments the node ran (tuning + validations) per second of job wall time, the node
  flat out (pace 0), the job's default 100 ms tuning window: the software's own speed;
- y: the fraction of a job's wall time spent in the MCAP log's write calls
  (:attr:`services.mcap_log.JobLog.write_s`), node in real time (pace 1) as a machine is:
  goal < 0.1. y0: the same for the flat-out job of x, where nothing hides the encoding cost;
- z: peak resident set size (MB, ``ru_maxrss``) of the process running a 5000-experiment job in
  a 15 ms window: goal < 1024 MB (traces live in the log, not in memory);
- ``peak_rss_mb_resume_5000_experiments``: the same for the process that resumes such a job
  from its log after the first one died (``os._exit``, as kill -9) with 5000 experiments
  logged: the resumed job replays them from memory, so this one holds their traces.

``python -m services.bench.service --child N DWELL_S|default PACE`` is one such process: it runs
one job and prints ``{"experiments", "tuning_experiments", "wall_s", "logging_s",
"peak_rss_mb"}`` as one JSON line. ``--die-after N KILL_AT DWELL_S RUNS_DIR`` and
``--resume RUNS_DIR`` are the two processes of the resume figure.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["measure", "run_job_once", "die_after", "resume_once"]

REPO_ROOT = Path(__file__).resolve().parents[2]


def _peak_rss_mb() -> float:
    # Linux reports ru_maxrss in KiB
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_job_once(
    max_experiments: int, dwell_s: float | None, pace: float = 0.0, machine: str = "wb-ref"
) -> dict:
    """One job on a fresh simulated node subprocess; its counts, wall time (s), logging time
    (s) and this process's peak RSS (MB). ``dwell_s`` None = the spec's default window;
    ``pace`` the node's sim time scale (1.0 = real time, as a machine; 0 = flat out)."""
    from services.embedded import EmbeddedAxis
    from services.jobs import manager
    from services.jobs.connectors import HalConnector
    from services.jobs.manager import JobManager
    from services.mcap_log import JobLog

    logs: list[JobLog] = []

    class _CountedLog(JobLog):
        # the runner opens the log itself; this sees the instance to read its write_s
        def __init__(self, *args: object, **kwargs: object) -> None:
            super().__init__(*args, **kwargs)
            logs.append(self)

    manager.JobLog = _CountedLog  # this process runs only the bench job

    spec = _bench_spec(max_experiments, dwell_s, machine)
    with tempfile.TemporaryDirectory() as runs, EmbeddedAxis(machine, pace=pace) as node:
        rec, wall = _until_done(JobManager(runs, HalConnector(endpoint=node.endpoint)), spec)
    return {
        "experiments": int(rec["progress"]["executed"]),
        "tuning_experiments": int(rec["result"]["tuner"]["experiments"]),
        "wall_s": wall,
        "logging_s": sum(log.write_s for log in logs),
        "peak_rss_mb": _peak_rss_mb(),
    }


def _until_done(mgr: Any, job: dict | Path) -> tuple[dict, float]:
    """Start ``job`` (a spec, or a log to resume) on ``mgr``, wait for it; (record, wall s).
    Closes ``mgr``; raises if the job did not finish."""
    try:
        t0 = time.perf_counter()
        job_id = mgr.resume_from_log(job) if isinstance(job, Path) else mgr.create(job)
        state = mgr.wait(job_id)
        wall = time.perf_counter() - t0
        rec = mgr.get(job_id)
        if state != "done":
            raise RuntimeError(f"bench job {state}: {rec['error']}")
    finally:
        mgr.close()
    return rec, wall


def _bench_spec(max_experiments: int, dwell_s: float | None, machine: str) -> dict:
    task = {} if dwell_s is None else {"dwell_s": dwell_s, "validation_dwell_s": 2 * dwell_s}
    return {
        "name": "bench",
        "axis": {"machine": machine},
        "task": task,
        "baselines": ["ls"],
        "budget": {"max_experiments": max_experiments, "max_experiments_per_tau": 1_000_000},
        # bisect to the last sample so a large budget is really spent
        "tau": {"tol": 1},
    }


def die_after(
    max_experiments: int, kill_at: int, dwell_s: float, runs_dir: str, machine: str = "wb-ref"
) -> None:
    """Run a job in ``runs_dir`` and end this process without any clean-up (``os._exit``, as a
    kill -9) once ``kill_at`` experiments ran; the log stays as the crash left it."""
    from services.embedded import EmbeddedAxis
    from services.jobs.connectors import HalConnector
    from services.jobs.manager import JobManager

    with EmbeddedAxis(machine) as node:
        mgr = JobManager(runs_dir, HalConnector(endpoint=node.endpoint))
        job_id = mgr.create(_bench_spec(max_experiments, dwell_s, machine))
        while mgr.get(job_id)["progress"]["executed"] < kill_at:
            if mgr.get(job_id)["state"] in ("done", "failed", "cancelled"):
                raise RuntimeError(f"bench: the job ended before {kill_at} experiments")
            time.sleep(0.05)
        node.stop()  # the node is a subprocess: do not leave it behind
        os._exit(17)


def resume_once(runs_dir: str, machine: str = "wb-ref") -> dict:
    """Resume the one job logged in ``runs_dir`` to the end; counts, wall time, peak RSS."""
    from services.embedded import EmbeddedAxis
    from services.jobs.connectors import HalConnector
    from services.jobs.manager import JobManager

    (log,) = Path(runs_dir).glob("*/job.mcap")
    with EmbeddedAxis(machine) as node:
        rec, wall = _until_done(JobManager(runs_dir, HalConnector(endpoint=node.endpoint)), log)
    p = rec["progress"]
    return {
        "replayed": int(p["replayed"]),
        "executed": int(p["executed"]),
        "wall_s": wall,
        "peak_rss_mb": _peak_rss_mb(),
    }


def _run_child(*args: str, expect_exit: int = 0) -> str:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    cmd = [sys.executable, "-m", "services.bench.service", *args]
    proc = subprocess.run(cmd, cwd=REPO_ROOT, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != expect_exit:
        raise RuntimeError(f"bench child failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return proc.stdout


def _child(max_experiments: int, dwell_s: float | None, pace: float = 0.0) -> dict:
    """Run :func:`run_job_once` in a fresh interpreter: its peak RSS is the job's alone."""
    dwell = "default" if dwell_s is None else repr(dwell_s)
    out = _run_child("--child", str(max_experiments), dwell, repr(pace))
    return json.loads(out.strip().splitlines()[-1])


def _resume_child(logged: int, dwell_s: float) -> dict:
    """Peak RSS of resuming a job that died with ``logged`` experiments in its log."""
    with tempfile.TemporaryDirectory() as runs:
        _run_child(
            "--die-after", str(logged + 500), str(logged), repr(dwell_s), runs, expect_exit=17
        )
        out = _run_child("--resume", runs)
    return json.loads(out.strip().splitlines()[-1])


def measure(
    throughput_experiments: int = 300,
    paced_experiments: int = 40,
    rss_experiments: int = 5000,
    rss_dwell_s: float = 0.015,
) -> dict[str, float]:
    """The service numbers (see the module docstring), each job in its own process."""
    speed = _child(throughput_experiments, None)
    paced = _child(paced_experiments, None, pace=1.0)
    big = _child(rss_experiments, rss_dwell_s)
    if big["tuning_experiments"] < rss_experiments:
        raise RuntimeError(
            f"bench: the RSS job stopped after {big['tuning_experiments']} experiments"
        )
    resumed = _resume_child(rss_experiments, rss_dwell_s)
    if resumed["replayed"] < rss_experiments:
        raise RuntimeError(f"bench: the resumed job replayed only {resumed['replayed']}")
    return {
        "experiments_per_s_end_to_end": speed["experiments"] / speed["wall_s"],
        "logging_share": paced["logging_s"] / paced["wall_s"],
        "logging_share_unpaced": speed["logging_s"] / speed["wall_s"],
        "peak_rss_mb_5000_experiments": big["peak_rss_mb"],
        "peak_rss_mb_resume_5000_experiments": resumed["peak_rss_mb"],
        "resume_replay_wall_s": resumed["wall_s"],
    }


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--child":
        dwell = None if sys.argv[3] == "default" else float(sys.argv[3])
        print(json.dumps(run_job_once(int(sys.argv[2]), dwell, float(sys.argv[4]))))
    elif len(sys.argv) == 6 and sys.argv[1] == "--die-after":
        die_after(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4]), sys.argv[5])
    elif len(sys.argv) == 3 and sys.argv[1] == "--resume":
        print(json.dumps(resume_once(sys.argv[2])))
    else:
        print(json.dumps(measure()))
