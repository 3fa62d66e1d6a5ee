"""``settle run`` as a script sees it: ``--json`` prints exactly one JSON document on stdout, also
when it fails; a node that dies at start-up and a dead endpoint are reported at once, naming
what and where, without a traceback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from services.embedded import free_port

REPO = Path(__file__).resolve().parents[1]


def _run(tmp_path: Path, spec: dict, *extra: str) -> subprocess.CompletedProcess:
    job = tmp_path / "job.json"
    job.write_text(json.dumps(spec))
    return subprocess.run(
        [sys.executable, "-m", "services.cli", "run", str(job), "--runs-dir",
         str(tmp_path / "runs"), "--json", *extra],
        cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)), capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip


def _error(proc: subprocess.CompletedProcess) -> str:
    doc = json.loads(proc.stdout)  # the whole of stdout is one JSON document
    assert set(doc) == {"error"}, doc
    assert "Traceback" not in proc.stderr, proc.stderr
    return doc["error"]


def test_bad_spec_is_one_json_error(tmp_path):
    proc = _run(tmp_path, {"task": {"e_b_m": -1}})
    assert proc.returncode == 2
    assert "task.e_b_m: Input should be greater than 0" in _error(proc)


def test_a_node_that_exits_at_start_up_is_reported_at_once_with_its_message(tmp_path):
    proc = _run(tmp_path, {"axis": {"machine": "nope-1", "endpoint": "embedded"}})
    assert proc.returncode == 2
    err = _error(proc)
    # the node's own reason as soon as it exited, not a timeout after the 60 s start-up wait
    assert err == (
        "embedded axis nope-1/x: exited with code 1: hal.node: machine_id: 'nope-1' is not in "
        "the population (wb-ref or wb-001 … wb-999)"
    ), err


def test_a_dead_endpoint_is_named(tmp_path):
    dead = f"tcp/127.0.0.1:{free_port()}"
    proc = _run(tmp_path, {"axis": {"machine": "wb-001", "endpoint": dead}})
    assert proc.returncode == 2
    err = _error(proc)
    assert err == (f"axis wb-001/x: no node answers at {dead} (no liveliness token within 10 s)"), (
        err
    )
