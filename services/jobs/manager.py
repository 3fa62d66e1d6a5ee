"""The job manager: creates, runs and controls jobs; each executes a
:class:`~services.jobs.spec.JobSpec` against one axis.

Pipeline of one job, every step logged to ``runs/<job_id>/job.mcap``
(:class:`services.mcap_log.JobLog`): spec → FRF (measured, or read from a file) → moving mass
(acceleration feedforward) → parameter box (given, or estimated from random FRF feasibility
checks) → baselines (FBA, LS: FRF only, one validation experiment each) → cascaded ESC tuner
(:class:`optimizer.settling_tuner.SettlingTuner`) → one validation experiment of the ESC
controller → result.

``controller.family = "higs"`` (seed 001): the searched family is
:func:`~optimizer.studies.higs_comparison.higs_family` (by default with the parallel lag, in
loop-shape coordinates), the tuner's feasibility check the robust FRF circle certificate
(:func:`~optimizer.feasibility.checkers.higs_checker` with the spec's ``plant_uncertainty``;
every candidate's verdict — certified / uncertified / rejected, and why — goes to the
feasibility channel, ``details = {"certificate": status}``), the baselines are FBA-linear and
FBA-HIGS (:func:`~optimizer.studies.higs_comparison.fba_baselines`; FBA-HIGS runs only if it
passes the same certificate), and the controllers are named ``ESC-HIGS``, ``FBA-linear``,
``FBA-HIGS``.

Public API (used by ``settle run``, ``settle demo`` and the REST service)::

    mgr = JobManager(runs_dir="runs", connector=HalConnector())   # or LocalConnector({...})
    job_id = mgr.create(spec)          # JobSpec or dict; starts at once, or waits in `queued`
    mgr.get(job_id) -> dict            # id, state, spec, progress, result, error, log_path, ...
    mgr.list() -> list[dict]           # every job in the store (this process's and earlier ones)
    mgr.pause(job_id); mgr.resume(job_id); mgr.cancel(job_id)
    mgr.subscribe(job_id) -> queue.Queue[dict]   # events from now on; unsubscribe(job_id, q)
    mgr.add_listener(callback)         # callback(event) for every job (called on the job thread)
    mgr.experiments(job_id) -> list[dict]        # summaries of the logged experiments
    mgr.trace(job_id, experiment_id) -> dict     # one experiment's traces (lists of floats)
    mgr.log_path(job_id) -> Path
    mgr.wait(job_id, timeout_s) -> state         # block until the job is final (or timeout)
    mgr.resume_from_log(run_dir_or_log) -> job_id  # restart a crashed job from its log
    mgr.close()

Errors: :class:`JobNotFound` (unknown job or experiment id → 404), :class:`JobConflict`
(state conflict, e.g. resuming a finished job → 409), :class:`services.jobs.spec.SpecError`
(invalid spec → 422).

States: ``queued`` (waiting for its axis: one job per ``(machine, axis)`` at a time), ``running``,
``paused`` (between two experiments), ``waiting_for_axis`` (the axis went away: AxisLost /
AxisNotFound / AxisTimeout; the same request is retried when it is back, for at most
``spec.axis.lost_timeout_s`` s, then ``failed`` with the reason), ``done``, ``failed``,
``cancelled`` (cancel aborts the running experiment on the axis), ``interrupted`` (found live in
the store at startup: its process died; resumable).

Event (dict): ``{"job_id", "seq", "time", "kind", "data"}``; kinds ``state`` (data: state,
error), ``phase``, ``frf``, ``baseline``, ``experiment`` (index, experiment_id, status,
settling_ms, replayed), ``iteration``, ``tau_step``, ``result``.

No experiment lost or counted twice: the runner writes each experiment (request + result) to the
log, flushed, *before* the tuner sees the result and counts it. Experiment ids are deterministic
(``<job>-frf``, ``<job>-val-fba``, ``<job>-esc-e00042``, ...), so a retry after a lost axis asks the
node for the same id (answered from its cache if it ran it already).

Resume: the logged results are served from a cache keyed by experiment id to a fresh,
identically configured pipeline (FRF, box, baselines and tuner are deterministic given the
results), which therefore asks the logged experiments again in the same order and gets the
logged answers without touching the axis; the first id not in the cache goes to the axis.
Feasibility verdicts and tuner iterations are not logged again while replaying (those written
after the last flushed experiment before a crash may appear twice).
"""

from __future__ import annotations

import queue
import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.jobs.connectors import AxisLink, HalConnector, LocalConnector
from services.jobs.errors import JobCancelled, JobConflict, JobFailed, JobNotFound
from services.jobs.runner import JobRun
from services.jobs.spec import AxisSpec, JobSpec, parse_spec
from services.jobs.store import JobStore, json_safe
from services.mcap_log import JobLog, LogContents, read_log

__all__ = ["JobManager", "FINAL_STATES", "RESUMABLE_STATES", "new_job_id"]

FINAL_STATES = frozenset({"done", "failed", "cancelled"})
RESUMABLE_STATES = frozenset({"interrupted", "failed"})


def new_job_id(machine: str) -> str:
    """``<machine>-<yyyymmdd-HHMMSS>-<4 hex>``: sortable, unique enough, valid in experiment ids."""
    return f"{machine}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


class _Job:
    """A job's live state in this process; mutated only under ``cond``."""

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
        self.running_experiment: str | None = None
        self.link: AxisLink | None = None
        self.thread: threading.Thread | None = None
        self.seq = 0
        self.subscribers: list[queue.Queue] = []


class JobManager:
    """Creates, runs and controls jobs; see the module docstring."""

    def __init__(
        self,
        runs_dir: str | Path = "runs",
        connector: HalConnector | LocalConnector | None = None,
        store: JobStore | None = None,
        progress_every_s: float = 0.5,
    ) -> None:
        self.runs_dir = Path(runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.store = store or JobStore(self.runs_dir / "jobs.sqlite")
        self.connector = connector or HalConnector()
        self.progress_every_s = float(progress_every_s)
        self._jobs: dict[str, _Job] = {}
        self._axis_locks: dict[tuple[str, str], threading.Lock] = {}
        self._listeners: list[Callable[[dict], None]] = []
        self._lock = threading.Lock()
        self._read: tuple[Path, tuple[int, int], LogContents] | None = None

    def _contents(self, path: Path) -> LogContents:
        """``read_log(path)``, decoded once per version of the file: the dashboard asks for one
        trace per click, and decoding a 500-experiment log takes seconds (measured 3.6 s)."""
        st = path.stat()
        key = (st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._read
        if hit is not None and hit[0] == path and hit[1] == key:
            return hit[2]
        contents = read_log(path)
        with self._lock:
            self._read = (path, key, contents)
        return contents

    # ------------------------------------------------------------------ public API
    def create(self, spec: JobSpec | dict, job_id: str | None = None) -> str:
        """Start a job (its thread waits in ``queued`` while the axis is busy); its id."""
        if not isinstance(spec, JobSpec):
            spec = parse_spec(spec)
        job_id = job_id or new_job_id(spec.axis.machine)
        log_path = self.runs_dir / job_id / "job.mcap"
        if log_path.exists():
            raise JobConflict(f"id: {job_id!r} already has a log at {log_path}")
        self.store.add(job_id, spec.model_dump(mode="json"), str(log_path))
        job = _Job(job_id, spec, log_path)
        self._start(job, resume=False)
        return job_id

    def get(self, job_id: str) -> dict[str, Any]:
        job = self._jobs.get(job_id)
        rec = self.store.get(job_id)
        if rec is None:
            raise JobNotFound(f"job_id: no job {job_id!r}")
        out = rec.to_dict()
        if job is not None:
            with job.cond:
                out.update(state=job.state, progress=dict(job.progress), error=job.error)
                if job.result is not None:
                    out["result"] = job.result
        return out

    def list(self) -> list[dict[str, Any]]:
        return [self.get(r.id) for r in self.store.list()]

    def pause(self, job_id: str) -> None:
        job = self._live(job_id)
        with job.cond:
            if job.state in FINAL_STATES:
                raise JobConflict(f"state: job {job_id!r} is {job.state}")
            job.pause_requested = True
            job.cond.notify_all()

    def resume(self, job_id: str) -> None:
        """Un-pause a paused job, or restart an interrupted / failed one from its log."""
        job = self._jobs.get(job_id)
        if job is not None and job.thread is not None and job.thread.is_alive():
            with job.cond:
                if not job.pause_requested:
                    raise JobConflict(f"state: job {job_id!r} is {job.state}, not paused")
                job.pause_requested = False
                job.cond.notify_all()
            return
        rec = self.store.get(job_id)
        if rec is None:
            raise JobNotFound(f"job_id: no job {job_id!r}")
        if rec.state not in RESUMABLE_STATES:
            raise JobConflict(
                f"state: job {job_id!r} is {rec.state}; only interrupted/failed resume"
            )
        if not Path(rec.log_path).exists():
            raise JobConflict(f"log: {rec.log_path} is missing; cannot resume {job_id!r}")
        spec = parse_spec(read_log(rec.log_path).spec or rec.spec)
        self._start(_Job(job_id, spec, Path(rec.log_path)), resume=True)

    def cancel(self, job_id: str) -> None:
        """Stop the job; a running experiment is aborted on the axis."""
        job = self._live(job_id)
        with job.cond:
            if job.state in FINAL_STATES:
                raise JobConflict(f"state: job {job_id!r} is {job.state}")
            job.cancel_requested = True
            eid, link = job.running_experiment, job.link
            job.cond.notify_all()
        if eid is not None and link is not None and link.abort is not None:
            try:
                link.abort(eid)
            except Exception:  # the axis may be gone; cancel still wins at the next checkpoint
                pass

    def subscribe(self, job_id: str) -> queue.Queue:
        """A queue receiving this job's events from now on (thread-safe)."""
        job = self._live(job_id)
        q: queue.Queue = queue.Queue()
        with job.cond:
            job.subscribers.append(q)
        return q

    def unsubscribe(self, job_id: str, q: queue.Queue) -> None:
        job = self._jobs.get(job_id)
        if job is not None:
            with job.cond:
                if q in job.subscribers:
                    job.subscribers.remove(q)

    def add_listener(self, callback: Callable[[dict], None]) -> None:
        with self._lock:
            self._listeners.append(callback)

    def log_path(self, job_id: str) -> Path:
        rec = self.store.get(job_id)
        if rec is None:
            raise JobNotFound(f"job_id: no job {job_id!r}")
        return Path(rec.log_path)

    def experiments(self, job_id: str) -> list[dict[str, Any]]:
        """The logged experiments: index, id, status, reason, metrics, theta (no traces)."""
        path = self.log_path(job_id)
        if not path.exists():
            return []
        out = []
        for x in self._contents(path).experiments:
            out.append(
                json_safe(
                    {
                        "index": x.index, "experiment_id": x.request.experiment_id,
                        "status": x.result.status, "reason": x.result.reason,
                        "metrics": x.metrics,
                        "theta": None if x.theta is None else x.theta.tolist(),
                        "theta_names": x.theta_names, "log_time_ns": x.log_time_ns,
                    }
                )
            )  # fmt: skip
        return out

    def trace(self, job_id: str, experiment_id: str) -> dict[str, Any]:
        """One logged experiment's traces: ``t`` (s), ``r``, ``y``, ``e`` (m), ``u``, ``u_ff``
        (N), ``segments`` (sample indices: start, end of motion, end of dwell)."""
        path = self.log_path(job_id)
        if path.exists():
            for x in self._contents(path).experiments:
                if x.request.experiment_id == experiment_id:
                    res = x.result
                    return json_safe(
                        {
                            "experiment_id": experiment_id, "status": res.status,
                            "fs_hz": res.fs_hz, "t": x.t, "r": res.r, "y": res.y, "e": res.e,
                            "u": res.u, "u_ff": res.u_ff, "segments": res.segments,
                            "metrics": x.metrics,
                        }
                    )  # fmt: skip
        raise JobNotFound(f"experiment_id: no experiment {experiment_id!r} in job {job_id!r}")

    def wait(self, job_id: str, timeout_s: float | None = None) -> str:
        """Block until the job is final (or ``timeout_s`` passes); its state."""
        job = self._live(job_id)
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with job.cond:
            while job.state not in FINAL_STATES:
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    break
                job.cond.wait(0.2 if left is None else min(left, 0.2))
            return job.state

    def resume_from_log(self, path: str | Path) -> str:
        """Restart the job whose log is ``path`` (a run directory or its ``job.mcap``)."""
        p = Path(path)
        log = p / "job.mcap" if p.is_dir() else p
        if not log.exists():
            raise JobNotFound(f"log: {log} does not exist")
        contents = read_log(log)
        if contents.job_id is None or contents.spec is None:
            raise JobConflict(f"log: {log} has no job id or spec")
        if contents.result is not None:
            raise JobConflict(f"state: job {contents.job_id!r} finished (its log has a result)")
        spec = parse_spec(contents.spec)
        job_id = contents.job_id
        rec = self.store.get(job_id)
        if rec is None:
            self.store.add(job_id, spec.model_dump(mode="json"), str(log), state="interrupted")
        elif rec.state not in RESUMABLE_STATES:
            raise JobConflict(f"state: job {job_id!r} is {rec.state}")
        self._start(_Job(job_id, spec, log), resume=True)
        return job_id

    def close(self, timeout_s: float = 10.0) -> None:
        """Cancel live jobs, wait for their threads, close the connector and the store."""
        for job in list(self._jobs.values()):
            if job.thread is not None and job.thread.is_alive():
                try:
                    self.cancel(job.id)
                except JobConflict:
                    pass
                job.thread.join(timeout_s)
        self.connector.close()
        self.store.close()

    # ------------------------------------------------------------------ internals
    def _live(self, job_id: str) -> _Job:
        job = self._jobs.get(job_id)
        if job is None:
            if self.store.get(job_id) is None:
                raise JobNotFound(f"job_id: no job {job_id!r}")
            raise JobConflict(f"state: job {job_id!r} is not running in this process")
        return job

    def _start(self, job: _Job, resume: bool) -> None:
        with self._lock:
            old = self._jobs.get(job.id)
            if old is not None and old.thread is not None and old.thread.is_alive():
                raise JobConflict(f"state: job {job.id!r} is already running")
            self._jobs[job.id] = job
        job.thread = threading.Thread(
            target=self._run, args=(job, resume), name=f"job-{job.id}", daemon=True
        )
        job.thread.start()

    def emit(self, job: _Job, kind: str, data: dict[str, Any]) -> None:
        with job.cond:
            job.seq += 1
            event = {
                "job_id": job.id, "seq": job.seq, "time": time.time(), "kind": kind,
                "data": json_safe(data),
            }  # fmt: skip
            subs = list(job.subscribers)
        for q in subs:
            q.put(event)
        with self._lock:
            listeners = list(self._listeners)
        for cb in listeners:
            cb(event)

    def set_state(self, job: _Job, state: str, error: str | None = None) -> None:
        with job.cond:
            if job.state == state and error is None:
                return
            job.state = state
            if error is not None:
                job.error = error
            progress = dict(job.progress)
            job.cond.notify_all()
        self.store.update(job.id, state=state, error=error, progress=progress)
        self.emit(job, "state", {"state": state, "error": job.error})

    def _axis_lock(self, axis: AxisSpec) -> threading.Lock:
        with self._lock:
            return self._axis_locks.setdefault((axis.machine, axis.axis), threading.Lock())

    def _run(self, job: _Job, resume: bool) -> None:
        lock = self._axis_lock(job.spec.axis)
        log: JobLog | None = None
        try:
            self.set_state(job, "queued")
            while not lock.acquire(timeout=0.2):
                if job.cancel_requested:
                    raise JobCancelled()
            try:
                self.set_state(job, "running")
                if resume:
                    log = JobLog.resume(job.log_path)
                    cache: dict[str, Any] = {
                        x.result.experiment_id: x.result for x in log.previous.frfs
                    }
                    cache.update(
                        {x.request.experiment_id: (x.request, x.result)
                         for x in log.previous.experiments}
                    )  # fmt: skip
                    log.write_event("resumed", f"{len(cache)} logged experiments to replay")
                else:
                    job.log_path.parent.mkdir(parents=True, exist_ok=True)
                    log = JobLog(job.log_path, job.id)
                    log.write_spec(job.spec)
                    cache = {}
                job.link = self.connector.link(job.spec.axis)
                result = JobRun(self, job, job.link, log, cache).run()
                log.write_result(result)
                log.close()
                with job.cond:
                    job.result = result
                self.store.update(job.id, result=result)
                self.emit(job, "result", result)
                self.set_state(job, "done")
            finally:
                lock.release()
        except JobCancelled:
            self._close_log(log, "cancelled", "cancelled by request")
            self.set_state(job, "cancelled")
        except JobFailed as exc:
            self._close_log(log, "failed", str(exc))
            self.set_state(job, "failed", str(exc))
        except Exception as exc:  # a bug or an unexpected axis answer: the job fails, with why
            reason = f"{type(exc).__name__}: {exc}"
            self._close_log(log, "failed", reason)
            self.set_state(job, "failed", reason)

    @staticmethod
    def _close_log(log: JobLog | None, kind: str, message: str) -> None:
        if log is None:
            return
        try:
            log.write_event(kind, message)
            log.close()
        except RuntimeError:  # already closed
            pass
