"""One execution of a job, wherever it runs: its live state (:class:`LiveJob`), its log as the
pipeline sees it (:class:`GatedLog`) and :func:`execute` — the log opened (fresh or resumed),
the pipeline run, the log closed, the final state.

The same code runs in a thread of the job manager (``settle run``) and in a job's worker process
(:mod:`services.jobs.worker`, ``settle serve``): what differs is the *hub* it reports to — the
manager itself, or a relay that sends every state change, event and store update to the manager
over the worker's pipe. A hub has ``emit(job, kind, data)``, ``set_state(job, state, error)``,
``store.update(job_id, **fields)`` and ``progress_every_s``.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, Protocol

from services.jobs.errors import JobCancelled, JobFailed
from services.jobs.spec import JobSpec
from services.mcap_log import JobLog

__all__ = ["LiveJob", "GatedLog", "Hub", "execute", "request_stop"]


class Hub(Protocol):
    progress_every_s: float
    store: Any

    def emit(self, job: LiveJob, kind: str, data: dict[str, Any]) -> None: ...

    def set_state(self, job: LiveJob, state: str, error: str | None = None) -> None: ...


class LiveJob:
    """A job's live state in one process; mutated only under ``cond``."""

    def __init__(self, job_id: str, spec: JobSpec, log_path: Path) -> None:
        self.id = job_id
        self.spec = spec
        self.log_path = log_path
        self.state = "queued"
        self.error = ""
        self.result: dict[str, Any] | None = None
        self.progress: dict[str, Any] = {
            "phase": "queued", "experiments": 0, "executed": 0, "replayed": 0,
            "max_experiments": spec.budget.max_experiments, "tau_lo": None, "tau_hi": None,
            "j_best_m": None, "best_settling_ms": None,
        }  # fmt: skip
        self.cond = threading.Condition()
        self.pause_requested = False
        self.cancel_requested = False
        self.interrupt_requested = False
        self.lease_lost: str | None = None
        self.log: GatedLog | None = None
        self.running_experiment: str | None = None
        self.link: Any = None  # services.jobs.connectors.AxisLink
        self.thread: threading.Thread | None = None
        self.seq = 0
        self.subscribers: list[Any] = []
        self.worker: Any = None  # services.jobs.worker.WorkerHandle when it runs in one
        self.log_size: int | None = None  # the worker's log size after its last write (bytes)


class GatedLog:
    """The job's log as the pipeline sees it: after :meth:`shut` every ``write_*`` is dropped,
    so an experiment aborted by an interrupt is not logged as if it had run (a resume must run
    it again). A write in progress finishes before :meth:`shut` returns. ``last_size``: the
    file's size (bytes) after the last write — a prefix holding no half-written record, which a
    worker reports to the manager for log downloads of a running job."""

    def __init__(self, log: JobLog, path: Path) -> None:
        self._log = log
        self._path = path
        self._open = True
        self._gate = threading.Lock()
        self.last_size = _size(path)

    def shut(self) -> None:
        with self._gate:
            self._open = False

    def size(self, path: Path) -> int | None:
        """``path``'s size now, between two writes."""
        with self._gate:
            return _size(path)

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._log, name)
        if not (name.startswith("write_") and callable(attr)):
            return attr

        measure = name not in _BUFFERED

        def gated(*args: Any, **kwargs: Any) -> Any:
            with self._gate:
                if not self._open:
                    return None
                out = attr(*args, **kwargs)
                if measure:
                    self.last_size = _size(self._path)
                return out

        return gated


# writes the log buffers until its next flush: the file grows during one only when a chunk
# fills, so the size taken after the last flushing write stays a prefix of whole records (a
# file-size call each, ~4 per experiment for the certified batches, is saved)
_BUFFERED = frozenset({"write_feasibility", "write_feasibilities", "write_event"})


def _size(path: Path) -> int | None:
    try:
        return path.stat().st_size
    except FileNotFoundError:
        return None


def request_stop(job: LiveJob, interrupt: bool, lease_lost: str | None = None) -> str | None:
    """Flag ``job`` to stop at its next checkpoint (``interrupt``: the process is stopping, the
    log is shut at once); the id of the experiment in flight, for the caller to abort."""
    with job.cond:
        job.cancel_requested = True
        if interrupt:
            job.interrupt_requested = True
        if lease_lost is not None:
            job.lease_lost = lease_lost
        eid, log = job.running_experiment, job.log
        job.cond.notify_all()
    if interrupt and log is not None:
        log.shut()
    return eid


def execute(hub: Hub, job: LiveJob, resume: bool) -> tuple[str, str | None]:
    """The pipeline with its log; the final state and error (the log closed)."""
    from services.jobs.runner import JobRun

    log: JobLog | None = None
    try:
        hub.set_state(job, "running")
        if resume:
            log = JobLog.resume(job.log_path)
            cache: dict[str, Any] = {x.result.experiment_id: x.result for x in log.previous.frfs}
            cache.update(
                {x.request.experiment_id: (x.request, x.result) for x in log.previous.experiments}
            )
            log.write_event("resumed", f"{len(cache)} logged experiments to replay")
        else:
            job.log_path.parent.mkdir(parents=True, exist_ok=True)
            log = JobLog(job.log_path, job.id)
            log.write_spec(job.spec)
            cache = {}
        gated = GatedLog(log, job.log_path)
        with job.cond:
            job.log = gated
            stopping = job.interrupt_requested
        if stopping:  # the stop came while the log was opening
            gated.shut()
            raise JobCancelled()
        result = JobRun(hub, job, job.link, gated, cache).run()
        log.write_result(result)
        log.close()
        with job.cond:
            job.result = result
        hub.store.update(job.id, result=result)
        hub.emit(job, "result", result)
        return "done", None
    except JobCancelled:
        if job.interrupt_requested:
            _close_log(log, "interrupted", "the process is stopping; resumable")
            return "interrupted", None
        if job.lease_lost is not None:
            _close_log(log, "failed", job.lease_lost)
            return "failed", job.lease_lost
        _close_log(log, "cancelled", "cancelled by request")
        return "cancelled", None
    except JobFailed as exc:
        _close_log(log, "failed", str(exc))
        return "failed", str(exc)
    except Exception as exc:  # a bug or an unexpected axis answer: the job fails, with why
        reason = f"{type(exc).__name__}: {exc}"
        _close_log(log, "failed", reason)
        return "failed", reason


def _close_log(log: JobLog | None, kind: str, message: str) -> None:
    if log is None:
        return
    try:
        log.write_event(kind, message)
        log.close()
    except RuntimeError:  # already closed
        pass
