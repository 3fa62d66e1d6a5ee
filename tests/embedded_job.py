"""One job run to its end by a :class:`JobManager` against an embedded HAL node process (the
process tests that need a whole job and its log, not its timing)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.embedded import EmbeddedAxis
from services.jobs.connectors import HalConnector
from services.jobs.manager import JobManager
from services.mcap_log import LogContents, read_log


def run_job(
    tmp_path: Path, machine: str, spec: dict[str, Any], timeout_s: float = 180.0
) -> tuple[str, dict[str, Any], LogContents]:
    """``spec`` on a fresh embedded node of ``machine``: the job id, its result (asserting it
    ended ``done``) and its log read back."""
    with EmbeddedAxis(machine) as node:
        mgr = JobManager(tmp_path, HalConnector(endpoint=node.endpoint))
        try:
            job_id = mgr.create(spec)
            assert mgr.wait(job_id, timeout_s) == "done", mgr.get(job_id)["error"]
            return job_id, mgr.get(job_id)["result"], read_log(mgr.log_path(job_id))
        finally:
            mgr.close()
