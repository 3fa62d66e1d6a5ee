"""The job manager: creates, runs and controls jobs, each a :class:`~services.jobs.spec.JobSpec`
run against one axis by :class:`~services.jobs.runner.JobRun` — in a thread of its own, or, with
a ``worker_session`` (``settle serve``), in a worker process of its own
(:mod:`services.jobs.worker`: the HTTP server and the job then do not share a GIL), which a
thread here follows: the job's state, progress and events are mirrored from the worker's
messages, so the API below is the same either way (:func:`services.jobs.execution.execute` is
the code both run).

Every step of a job is logged to ``runs/<job_id>/job.mcap`` (:class:`services.mcap_log.JobLog`);
what the steps are is the runner's (the same for every controller family).

Public API (used by ``settle run``, ``settle demo`` and the REST service)::

    mgr = JobManager(runs_dir="runs", connector=HalConnector())   # or LocalConnector({...})
    job_id = mgr.create(spec)          # JobSpec or dict; takes the axis and starts (AxisBusy)
    mgr.get(job_id) -> dict            # id, state, spec, progress, result, error, log_path, ...
    mgr.list() -> list[dict]           # every job in the store (this process's and earlier ones)
    mgr.pause(job_id); mgr.resume(job_id); mgr.cancel(job_id)
    mgr.subscribe(job_id) -> Subscription        # events from now on (bounded, coalescing);
                                                 # unsubscribe(job_id, sub)
    mgr.add_listener(callback)         # callback(event) for every job (on the job's thread here)
    mgr.experiments(job_id) -> list[dict]        # summaries of the logged experiments
    mgr.trace(job_id, experiment_id) -> dict     # one experiment's traces (lists of floats)
    mgr.log_path(job_id) -> Path
    mgr.wait(job_id, timeout_s) -> state         # block until the job is final (or timeout)
    mgr.resume_from_log(run_dir_or_log) -> job_id  # restart a crashed job from its log
    mgr.close()

Errors: :class:`JobNotFound` (unknown job or experiment id → 404), :class:`JobConflict`
(state conflict, e.g. resuming a finished job → 409), :class:`services.jobs.spec.SpecError`
(invalid spec → 422).

Axis ownership: :meth:`create` (and the resumes) take the axis's lease at its node
(:mod:`hal.lease`) before the job exists, so a second owner anywhere — another process, another
host — gets :class:`AxisBusy` ``axis M/A is busy: job <id> since <time>`` at once; the job's
thread renews the lease every third of ``lease_ttl_s`` and releases it when the job ends. A
crashed owner stops renewing and the axis is free after ``lease_ttl_s``. ``max_live_jobs`` caps
the jobs alive in this process (:class:`QueueFull`).

Several instances on one store (``instance_id``; PostgreSQL, :mod:`services.jobs.postgres_store`):
a job's row names the instance that runs it (``owner``) and every instance beats a heartbeat
into the store every ``heartbeat_s``; :meth:`start_stored` runs a job another instance left (it
died, or stopped) or a fleet's pending job, once :mod:`services.fleet.manager` has claimed it.

Stopping the process: :meth:`close` (SIGTERM / SIGINT of ``settle serve`` and ``settle run``)
*interrupts* live jobs: the log is shut first (nothing more is written but the ``interrupted``
event), the experiment in flight is aborted at the axis — the node does not cache an aborted
result, so a resume runs it again — and the job ends ``interrupted``, resumable.

States: ``queued`` (created, its thread not yet started), ``running``,
``paused`` (between two experiments), ``waiting_for_axis`` (the axis went away: AxisLost /
AxisNotFound / AxisTimeout; the same request is retried when it is back, for at most
``spec.axis.lost_timeout_s`` s, then ``failed`` with the reason), ``done``, ``failed``,
``cancelled`` (cancel aborts the running experiment on the axis), ``interrupted`` (stopped by
:meth:`close`, or found live in the store at startup: its process died; resumable).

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

import secrets
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hal.lease import DEFAULT_TTL_S, LeaseRequest, busy_message
from services.jobs.connectors import AxisLink, HalConnector, LocalConnector
from services.jobs.errors import (
    AxisBusy,
    AxisUnavailable,
    JobConflict,
    JobNotFound,
    QueueFull,
)
from services.jobs.execution import LiveJob, execute, request_stop
from services.jobs.spec import JobSpec, parse_logged_spec, parse_spec
from services.jobs.store import JobStore, json_safe
from services.jobs.subscription import Subscription
from services.jobs.worker import JobOrder, WorkerHandle, WorkerPool, WorkerSession
from services.mcap_log import LogContents, read_log

__all__ = ["JobManager", "FINAL_STATES", "RESUMABLE_STATES", "new_job_id"]

# final for this process: an interrupted job is over here, and resumable (by this or another)
FINAL_STATES = frozenset({"done", "failed", "cancelled", "interrupted"})
RESUMABLE_STATES = frozenset({"interrupted", "failed"})


def new_instance_id() -> str:
    """``<host>-<pid>-<4 hex>``: one service instance (process) in a shared store."""
    import os
    import socket

    return f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(2)}"


def new_job_id(machine: str) -> str:
    """``<machine>-<yyyymmdd-HHMMSS>-<4 hex>``: sortable, unique enough, valid in experiment ids."""
    return f"{machine}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


class JobManager:
    """Creates, runs and controls jobs; see the module docstring."""

    def __init__(
        self,
        runs_dir: str | Path = "runs",
        connector: HalConnector | LocalConnector | None = None,
        store: JobStore | None = None,
        progress_every_s: float = 0.5,
        lease_ttl_s: float = DEFAULT_TTL_S,
        max_live_jobs: int = 16,
        instance_id: str | None = None,
        heartbeat_s: float = 1.0,
        worker_session: WorkerSession | None = None,
    ) -> None:
        self.runs_dir = Path(runs_dir)
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.store = store or JobStore(self.runs_dir / "jobs.sqlite")
        self.connector = connector or HalConnector()
        self.progress_every_s = float(progress_every_s)
        self.lease_ttl_s = float(lease_ttl_s)
        self.max_live_jobs = int(max_live_jobs)
        self._closed = False
        self._jobs: dict[str, LiveJob] = {}
        self._listeners: list[Callable[[dict], None]] = []
        self._lock = threading.Lock()
        self._read: tuple[Path, tuple[int, int], LogContents] | None = None
        # this process in a store several instances share: it owns the jobs it runs and
        # tells the others it is alive (their jobs are picked up when it stops telling)
        self.instance = instance_id or new_instance_id()
        self.heartbeat_s = float(heartbeat_s)
        self._beating = threading.Event()
        self.store.heartbeat(self.instance)
        self._heart = threading.Thread(target=self._beat, name="store-heartbeat", daemon=True)
        self._heart.start()
        # jobs in worker processes (the service) or in threads of this one (settle run)
        self.worker_session = worker_session
        self._workers = WorkerPool(worker_session) if worker_session is not None else None

    def _beat(self) -> None:
        while not self._beating.wait(self.heartbeat_s):
            try:
                self.store.heartbeat(self.instance)
            except Exception:  # the database is away: the next beat tries again
                pass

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
        """Take the axis and start a job; its id. Raises :class:`AxisBusy` (another owner holds
        the axis), :class:`AxisUnavailable` (no node), :class:`QueueFull`."""
        if not isinstance(spec, JobSpec):
            spec = parse_spec(spec)
        job_id = job_id or new_job_id(spec.axis.machine)
        log_path = self.runs_dir / job_id / "job.mcap"
        if log_path.exists():
            raise JobConflict(f"id: {job_id!r} already has a log at {log_path}")
        job = LiveJob(job_id, spec, log_path)
        self._take_axis(job)
        try:
            self.store.add(job_id, spec.model_dump(mode="json"), str(log_path),
                           owner=self.instance)  # fmt: skip
        except BaseException:
            self._release_axis(job)
            raise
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
        self._tell(job, ("pause",))

    def resume(self, job_id: str) -> None:
        """Un-pause a paused job, or restart an interrupted / failed one from its log."""
        job = self._jobs.get(job_id)
        if job is not None and job.thread is not None and job.thread.is_alive():
            with job.cond:
                if not job.pause_requested:
                    raise JobConflict(f"state: job {job_id!r} is {job.state}, not paused")
                job.pause_requested = False
                job.cond.notify_all()
            self._tell(job, ("resume",))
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
        spec = parse_logged_spec(read_log(rec.log_path).spec or rec.spec)
        job = LiveJob(job_id, spec, Path(rec.log_path))
        self._take_axis(job)
        self.store.update(job_id, owner=self.instance)
        self._start(job, resume=True)

    def start_stored(self, job_id: str) -> None:
        """Run the stored job ``job_id`` that this instance claimed (a fleet's job, or the job of
        a dead instance): from its log when there is one (resumed, no experiment repeated),
        else from the start. Raises as :meth:`create` (AxisBusy, AxisUnavailable, ...)."""
        rec = self.store.get(job_id)
        if rec is None:
            raise JobNotFound(f"job_id: no job {job_id!r}")
        log = Path(rec.log_path)
        resume = log.exists() and read_log(log).spec is not None
        spec = parse_logged_spec(read_log(log).spec) if resume else parse_spec(rec.spec)
        job = LiveJob(job_id, spec, log)
        self._take_axis(job)
        self._start(job, resume=resume)

    def runs_here(self, job_id: str) -> bool:
        """Whether this process has run (or runs) ``job_id`` since it started."""
        with self._lock:
            return job_id in self._jobs

    def live_count(self) -> int:
        """Jobs whose thread runs in this process now."""
        with self._lock:
            return sum(1 for j in self._jobs.values() if j.thread and j.thread.is_alive())

    def cancel(self, job_id: str) -> None:
        """Stop the job; a running experiment is aborted on the axis."""
        job = self._live(job_id)
        with job.cond:
            if job.state in FINAL_STATES:
                raise JobConflict(f"state: job {job_id!r} is {job.state}")
        eid = request_stop(job, interrupt=False)
        if not self._tell(job, ("cancel",)):
            self._abort_at_axis(eid, job.link)

    @staticmethod
    def _abort_at_axis(eid: str | None, link: AxisLink | None) -> None:
        if eid is not None and link is not None and link.abort is not None:
            try:
                link.abort(eid)
            except Exception:  # the axis may be gone; the stop still wins at the next checkpoint
                pass

    def subscribe(self, job_id: str, on_ready: Callable[[], None] | None = None) -> Subscription:
        """This job's events from now on, bounded and coalescing, so a slow reader costs the
        job nothing (:mod:`services.jobs.subscription`); ``on_ready`` as there."""
        job = self._live(job_id)
        q = Subscription(on_ready=on_ready)
        with job.cond:
            job.subscribers.append(q)
        return q

    def unsubscribe(self, job_id: str, q: Subscription) -> None:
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

    def log_snapshot(self, job_id: str) -> tuple[Path, int | None]:
        """The log's path and a size to read it up to (None: no log yet). For a live job the
        size is taken between two writes of its log, so the prefix holds no half-written
        record the writer has not finished."""
        path = self.log_path(job_id)
        job = self._jobs.get(job_id)
        if job is not None and job.worker is not None and job.thread.is_alive():
            with job.cond:  # as the worker last reported it, after a write
                # a job just created: its worker opens the log within moments
                job.cond.wait_for(
                    lambda: job.log_size is not None or job.state in FINAL_STATES, 5.0
                )
                if job.log_size is not None:
                    return path, job.log_size
        gate = None if job is None or job.log is None else job.log
        if gate is not None:
            return path, gate.size(path)
        return path, path.stat().st_size if path.exists() else None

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
        spec = parse_logged_spec(contents.spec)
        job_id = contents.job_id
        rec = self.store.get(job_id)
        if rec is not None and rec.state not in RESUMABLE_STATES:
            raise JobConflict(f"state: job {job_id!r} is {rec.state}")
        job = LiveJob(job_id, spec, log)
        self._take_axis(job)
        if rec is None:
            self.store.add(job_id, spec.model_dump(mode="json"), str(log), state="interrupted",
                           owner=self.instance)  # fmt: skip
        else:
            self.store.update(job_id, owner=self.instance)
        self._start(job, resume=True)
        return job_id

    def close(self, timeout_s: float = 10.0) -> None:
        """Interrupt live jobs (resumable; see the module docstring), wait for their threads,
        close the connector (stopping embedded nodes) and the store. Idempotent."""
        if self._closed:
            return
        self._closed = True
        live = [
            j for j in list(self._jobs.values()) if j.thread is not None and j.thread.is_alive()
        ]
        for job in live:
            self._interrupt(job)
        deadline = time.monotonic() + timeout_s
        for job in live:
            job.thread.join(max(deadline - time.monotonic(), 0.1))
        if self._workers is not None:
            self._workers.close()
        self.connector.close()
        self._beating.set()
        self._heart.join()
        self.store.close()

    def _interrupt(self, job: LiveJob) -> None:
        eid = request_stop(job, interrupt=True)
        if not self._tell(job, ("interrupt",)):
            self._abort_at_axis(eid, job.link)

    @staticmethod
    def _tell(job: LiveJob, msg: tuple) -> bool:
        """Send a control to the job's worker; False when it runs in a thread here (or its
        worker is gone), where the flags set under ``job.cond`` are the control."""
        worker: WorkerHandle | None = job.worker
        return worker is not None and worker.send(msg)

    # ------------------------------------------------------------------ internals
    def _live(self, job_id: str) -> LiveJob:
        job = self._jobs.get(job_id)
        if job is None:
            if self.store.get(job_id) is None:
                raise JobNotFound(f"job_id: no job {job_id!r}")
            raise JobConflict(f"state: job {job_id!r} is not running in this process")
        return job

    def _take_axis(self, job: LiveJob) -> None:
        """Link to the job's axis and acquire its lease for ``job.id``; or raise."""
        from hal.client import HalError

        with self._lock:
            old = self._jobs.get(job.id)
            if old is not None and old.thread is not None and old.thread.is_alive():
                raise JobConflict(f"state: job {job.id!r} is already running")
        axis = job.spec.axis
        link = self.connector.link(axis)
        try:
            reply = link.lease(LeaseRequest(op="acquire", owner=job.id, ttl_s=self.lease_ttl_s))
        except HalError as exc:
            where = f"axis {axis.machine}/{axis.axis} at {link.endpoint}"
            raise AxisUnavailable(f"{where}: {exc}") from None
        if not reply.granted:
            raise AxisBusy(busy_message(axis.machine, axis.axis, reply))
        job.link = link
        with self._lock:
            live = sum(1 for j in self._jobs.values() if j.thread and j.thread.is_alive())
        if live >= self.max_live_jobs:
            self._release_axis(job)
            raise QueueFull(f"jobs: {live} jobs are live, the limit is {self.max_live_jobs}")

    def _release_axis(self, job: LiveJob) -> None:
        if job.link is None:
            return
        try:
            job.link.lease(LeaseRequest(op="release", owner=job.id))
        except Exception:  # the node is gone: its lease went with it, or lapses
            pass

    def _hold_axis(self, job: LiveJob, done: threading.Event) -> None:
        """Renew the job's lease until ``done``; a lease taken by another owner meanwhile (ours
        lapsed: this process or its link was frozen) stops the job."""
        axis = job.spec.axis
        req = LeaseRequest(op="acquire", owner=job.id, ttl_s=self.lease_ttl_s)
        while not done.wait(self.lease_ttl_s / 3):
            try:
                reply = job.link.lease(req)
            except Exception:  # the node is away (the pipeline waits for it): renew when back
                continue
            if not reply.granted:
                lost = "lease lost: " + busy_message(axis.machine, axis.axis, reply)
                eid = request_stop(job, interrupt=False, lease_lost=lost)
                if not self._tell(job, ("lease_lost", lost)):
                    self._abort_at_axis(eid, job.link)
                return

    def _start(self, job: LiveJob, resume: bool) -> None:
        with self._lock:
            self._jobs[job.id] = job
        job.thread = threading.Thread(
            target=self._run, args=(job, resume), name=f"job-{job.id}", daemon=True
        )
        job.thread.start()

    def emit(self, job: LiveJob, kind: str, data: dict[str, Any], at: float | None = None) -> None:
        """Send an event to the job's subscribers and every listener; ``at``: when it happened
        (s since the epoch; a worker's clock is ours), default now."""
        with job.cond:
            job.seq += 1
            event = {
                "job_id": job.id, "seq": job.seq, "time": time.time() if at is None else at,
                "kind": kind, "data": json_safe(data),
            }  # fmt: skip
            subs = list(job.subscribers)
        for q in subs:
            q.put(event)
        with self._lock:
            listeners = list(self._listeners)
        for cb in listeners:
            cb(event)

    def set_state(self, job: LiveJob, state: str, error: str | None = None) -> None:
        with job.cond:
            if job.state == state and error is None:
                return
            if job.state == "waiting_for_axis" and state == "running" and error is None:
                error = ""  # the axis is back: its "lost" message is history (it is in the log)
            job.state = state
            if error is not None:
                job.error = error
            progress = dict(job.progress)
            job.cond.notify_all()
        self.store.update(job.id, state=state, error=error, progress=progress)
        self.emit(job, "state", {"state": state, "error": job.error})

    def _run(self, job: LiveJob, resume: bool) -> None:
        done = threading.Event()
        holder = threading.Thread(
            target=self._hold_axis, args=(job, done), name=f"lease-{job.id}", daemon=True
        )
        holder.start()
        try:
            if self._workers is None:
                state, error = execute(self, job, resume)
            else:
                state, error = self._follow_worker(job, resume)
        finally:
            done.set()
            holder.join()
            self._release_axis(job)
        # final only once the axis is free: whoever waits for it may take the axis at once
        self.set_state(job, state, error)

    def _follow_worker(self, job: LiveJob, resume: bool) -> tuple[str, str | None]:
        """Run the job in a worker process and mirror it here until its final message; the
        final state and error (see :mod:`services.jobs.worker`)."""
        assert self._workers is not None and self.worker_session is not None
        try:
            worker = self._workers.take()
        except OSError as exc:  # no process could start (out of memory, process limit)
            return "failed", f"no worker process for the job: {exc}"
        order = JobOrder(job.id, job.spec, str(job.log_path), resume, self.progress_every_s,
                         self.lease_ttl_s)  # fmt: skip
        worker.send(order)  # first: the worker takes its first message for the order
        with job.cond:
            job.worker = worker
            stop = job.interrupt_requested, job.cancel_requested, job.pause_requested
        # a control that came before the worker was known here (twice is harmless)
        if stop[0] or stop[1]:
            worker.send(("interrupt",) if stop[0] else ("cancel",))
        elif stop[2]:
            worker.send(("pause",))
        try:
            while True:
                try:
                    msg = worker.recv()
                except EOFError:
                    return self._worker_died(job, worker)
                kind, progress, size = msg[0], msg[-2], msg[-1]
                with job.cond:
                    job.progress = progress
                    if size is not None and size != job.log_size:
                        job.log_size = size
                        job.cond.notify_all()
                if kind == "event":
                    self.emit(job, msg[1], msg[2], at=msg[3])
                elif kind == "state":
                    self.set_state(job, msg[1], msg[2])
                elif kind == "store":
                    fields = msg[1]
                    if "result" in fields:
                        with job.cond:
                            job.result = fields["result"]
                    self.store.update(job.id, **fields)
                elif kind == "final":
                    worker.close()
                    worker.wait(10)
                    return msg[1], msg[2]
        finally:
            worker.close()

    def _worker_died(self, job: LiveJob, worker: WorkerHandle) -> tuple[str, str | None]:
        """The worker ended without its final message: it was killed or crashed. Whatever ran
        at the axis is aborted (we hold the lease, so it is this job's); the log holds what
        was flushed, and a resume continues from it."""
        code = worker.wait(10)
        if job.link is not None and job.link.abort is not None:
            try:
                job.link.abort(None)
            except Exception:  # the axis may be gone too
                pass
        if job.interrupt_requested:
            return "interrupted", None
        how = f"signal {-code}" if code is not None and code < 0 else f"exit status {code}"
        return "failed", (
            f"the job's worker process (pid {worker.pid}) died ({how}); resume continues from "
            "its log"
        )
