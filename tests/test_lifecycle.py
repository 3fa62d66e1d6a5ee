"""Stopping Settle with real signals on real processes: ``settle run`` with an embedded node and
``settle serve --embedded-axis``.

SIGINT / SIGTERM (sent to the process alone, as ``docker stop`` does): the running job ends
``interrupted`` (resumable), its log is closed and readable, no aborted experiment is logged,
every child process ends. SIGKILL: nothing runs in the dying process, yet its node child ends too
(it watches a pipe from its parent). A resumed interrupted job completes without repeating a
logged experiment.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from services.embedded import free_port
from services.jobs.store import JobStore
from services.mcap_log import read_log
from tests.job_specs import fast_job
from tests.process_helpers import alive, descendants, until

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "services.cli"]
MACHINE = "wb-002"


def _spec(n: int = 400) -> dict:
    return fast_job(MACHINE, n, "embedded")


def _popen(args: list[str], command: list[str] = CLI) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("SETTLE_API_TOKEN", None)
    return subprocess.Popen(
        [*command, *args], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, start_new_session=True,
    )  # fmt: skip


def _signal_when_logged(
    proc: subprocess.Popen, runs: Path, n: int, sig: int
) -> tuple[str, str, list[int]]:
    """Send ``sig`` once ``n`` experiments are logged; the process's stdout, stderr and the
    children it had then (the process group is killed if it does not end within 30 s)."""
    try:
        until(lambda: _logged(runs) >= n, 120, f"{n} logged experiments")
        kids = descendants(proc.pid)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    return out, err, kids


def _logged(runs: Path) -> int:
    logs = list(runs.glob("*/job.mcap"))
    return len(read_log(logs[0]).experiments) if logs else 0


def _no_aborted_experiment(log_path: Path) -> None:
    for x in read_log(log_path).experiments:
        assert "aborted" not in x.result.reason, x.request.experiment_id


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_settle_run_stops_cleanly_on_sigint_and_sigterm(sig, tmp_path):
    job = tmp_path / "job.json"
    job.write_text(json.dumps(_spec()))
    runs = tmp_path / "runs"
    proc = _popen(["run", str(job), "--runs-dir", str(runs), "--json"])
    out, err, kids = _signal_when_logged(proc, runs, 5, sig)
    assert kids, "the embedded node is a child of settle run"
    assert proc.returncode == 130, err
    doc = json.loads(out)  # exactly one JSON document, the error
    assert doc["error"].startswith("interrupted; resume with --resume "), doc
    until(lambda: not any(alive(p) for p in kids), 10, "no child left")
    (log_path,) = runs.glob("*/job.mcap")
    log = read_log(log_path)
    assert log.complete and log.result is None  # closed properly, and not finished
    assert any(e.kind == "interrupted" for e in log.events)
    _no_aborted_experiment(log_path)
    store = JobStore(runs / "jobs.sqlite")
    try:
        assert [r.state for r in store.list()] == ["interrupted"]
    finally:
        store.close()
    if sig == signal.SIGTERM:  # resumable: it completes, no logged experiment repeated
        resumed = _popen(["run", "--resume", str(log_path.parent), "--json"])
        out, err = resumed.communicate(timeout=240)
        assert resumed.returncode == 0, err
        assert json.loads(out)["state"] == "done"
        log = read_log(log_path)
        ids = [x.request.experiment_id for x in log.experiments]
        assert len(ids) == len(set(ids)) and log.result is not None
        _no_aborted_experiment(log_path)


# how the command is started when its parent hands it SIGINT ignored (a background job of a
# non-interactive shell) or blocked (the mask survives exec): a wrapper that sets it, then execs
_INHERITED = {
    "ignored": "signal.signal(signal.SIGINT, signal.SIG_IGN)",
    "blocked": "signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})",
}


@pytest.mark.parametrize("inherited", list(_INHERITED))
def test_settle_run_stops_on_sigint_its_parent_ignored_or_blocked(inherited, tmp_path):
    job = tmp_path / "job.json"
    job.write_text(json.dumps(_spec()))
    runs = tmp_path / "runs"
    wrapper = (f"import os, signal, sys; {_INHERITED[inherited]}; "
               "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])")  # fmt: skip
    proc = _popen(["run", str(job), "--runs-dir", str(runs), "--json"],
                  [sys.executable, "-c", wrapper, *CLI[1:]])  # fmt: skip
    out, err, _ = _signal_when_logged(proc, runs, 3, signal.SIGINT)
    assert proc.returncode == 130, err
    assert json.loads(out)["error"].startswith("interrupted; resume with --resume "), out


def test_settle_run_killed_9_takes_its_node_along(tmp_path):
    job = tmp_path / "job.json"
    job.write_text(json.dumps(_spec()))
    runs = tmp_path / "runs"
    proc = _popen(["run", str(job), "--runs-dir", str(runs)])
    try:
        until(lambda: _logged(runs) >= 3, 120, "3 logged experiments")
        kids = descendants(proc.pid)
        assert kids
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        until(lambda: not any(alive(p) for p in kids), 10, "the node ends with its parent")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def _serve(runs: Path, port: int) -> subprocess.Popen:
    return _popen(["serve", "--port", str(port), "--embedded-axis", MACHINE, "--runs-dir",
                   str(runs), "--log-level", "warning"])  # fmt: skip


def _ready(url: str, proc: subprocess.Popen) -> bool:
    if proc.poll() is not None:
        raise AssertionError(proc.stderr.read())
    try:
        return httpx.get(f"{url}/health", timeout=1).json()["axes_alive"] == 1
    except httpx.HTTPError:
        return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT, signal.SIGKILL])
def test_settle_serve_stops_cleanly_and_its_node_ends(sig, tmp_path):
    runs = tmp_path / "runs"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = _serve(runs, port)
    try:
        until(lambda: _ready(url, proc), 120, "settle serve", 0.2)
        spec = {**_spec(), "axis": {"machine": MACHINE}}
        r = httpx.post(f"{url}/jobs", json=spec, timeout=30)
        assert r.status_code == 201, r.text
        job_id = r.json()["id"]
        until(lambda: _logged(runs) >= 5, 120, "5 logged experiments")
        kids = descendants(proc.pid)
        assert kids
        proc.send_signal(sig)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    until(lambda: not any(alive(p) for p in kids), 10, "no child left")
    log_path = runs / job_id / "job.mcap"
    if sig != signal.SIGKILL:
        assert proc.returncode == 0, proc.stderr.read()
        assert read_log(log_path).complete
        _no_aborted_experiment(log_path)
    store = JobStore(runs / "jobs.sqlite")  # after SIGKILL: marked when the store reopens
    try:
        assert store.get(job_id).state == "interrupted"
    finally:
        store.close()
