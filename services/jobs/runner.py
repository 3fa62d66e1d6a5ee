"""The job runner: executes a :class:`~services.jobs.spec.JobSpec` against one axis.

Pipeline of one job, every step logged to ``runs/<job_id>/job.mcap``
(:class:`services.mcap_log.JobLog`): spec → FRF (measured, or read from a file) → moving mass
(acceleration feedforward) → parameter box (given, or estimated from random FRF feasibility
checks) → baselines (FBA, LS: FRF only, one validation experiment each) → cascaded ESC tuner
(:class:`optimizer.settling_tuner.SettlingTuner`) → one validation experiment of the ESC
controller → result.

``controller.family = "higs"`` (seed 001): the searched family is
:func:`~optimizer.higs_comparison.higs_family` (by default with the parallel lag, in loop-shape
coordinates), the tuner's feasibility check the robust FRF circle certificate
(:func:`~optimizer.feasibility.checkers.higs_checker` with the spec's ``plant_uncertainty``;
every candidate's verdict — certified / uncertified / rejected, and why — goes to the
feasibility channel, ``details = {"certificate": status}``), the baselines are FBA-linear and
FBA-HIGS (:func:`~optimizer.higs_comparison.fba_baselines`; FBA-HIGS runs only if it passes the
same certificate), and the controllers are named ``ESC-HIGS``, ``FBA-linear``, ``FBA-HIGS``.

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

import math
import queue
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hal.messages import (
    AxisInfo,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    MoveMsg,
    SafetyLimits,
    TrajectoryMsg,
    encode,
)
from optimizer import metrics
from optimizer.baselines.fba import fba_tune
from optimizer.baselines.loop_shaping import LoopShapePidFamily, loop_shaping_tune
from optimizer.experiment_client import ExperimentClient, to_controller_msg
from optimizer.families.pid import PidFamily
from optimizer.feasibility.checkers import Checker, higs_checker
from optimizer.feasibility.circle import CircleOptions
from optimizer.feasibility.robustness import FeasibilitySpec
from optimizer.frf_data import Frd
from optimizer.headline import (
    VALIDATION_SEED_OFFSET,
    WIDE_LOWER,
    WIDE_UPPER,
    build_search_family,
    estimate_mass,
    identification_request,
    pid_of,
)
from optimizer.higs_comparison import fba_baselines, higs_family, higs_search_family
from optimizer.settling_tuner import (
    SettlingTuner,
    TunerCallbacks,
    TunerConfig,
)
from services.jobs.spec import AxisSpec, JobSpec, parse_spec
from services.jobs.store import JobStore, json_safe
from services.mcap_log import JobLog, LogContents, read_log

__all__ = [
    "AxisLink",
    "HalConnector",
    "LocalConnector",
    "JobManager",
    "JobNotFound",
    "JobConflict",
    "FINAL_STATES",
    "new_job_id",
]

FINAL_STATES = frozenset({"done", "failed", "cancelled"})
RESUMABLE_STATES = frozenset({"interrupted", "failed"})


class JobNotFound(LookupError):
    """Unknown job id or experiment id."""


class JobConflict(RuntimeError):
    """The request conflicts with the job's state."""


class _Cancelled(Exception):
    pass


class _Failed(Exception):
    pass


def new_job_id(machine: str) -> str:
    """``<machine>-<yyyymmdd-HHMMSS>-<4 hex>``: sortable, unique enough, valid in experiment ids."""
    return f"{machine}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


# ---------------------------------------------------------------------------- axis links


@dataclass
class AxisLink:
    """One axis as the runner needs it: the experiment client, how to abort the running
    experiment (``abort(experiment_id) -> bool``) and how to wait until a lost axis is back
    (``wait_for(timeout_s) -> bool``); either may be None (an in-process axis is never lost)."""

    client: ExperimentClient
    abort: Callable[[str | None], bool] | None = None
    wait_for: Callable[[float], bool] | None = None


class HalConnector:
    """Links to axes over Zenoh: one :class:`hal.client.HalClient` per endpoint, shared by jobs.

    ``endpoint`` overrides every spec's ``axis.endpoint``. ``"embedded"`` starts a simulated node
    subprocess per ``(machine, axis)`` (:class:`services.embedded.EmbeddedAxis`) on first use,
    stopped by :meth:`close`. ``timeout_s``: per experiment call (s).
    """

    def __init__(self, endpoint: str | None = None, timeout_s: float = 30.0) -> None:
        self.endpoint = endpoint
        self.timeout_s = float(timeout_s)
        self._clients: dict[str, Any] = {}
        self._embedded: dict[tuple[str, str], Any] = {}
        self._lock = threading.Lock()

    def resolve(self, axis: AxisSpec) -> str:
        """The endpoint a job on ``axis`` talks to (starting the embedded node if needed)."""
        endpoint = self.endpoint or axis.endpoint
        if endpoint != "embedded":
            return endpoint
        from services.embedded import EmbeddedAxis

        with self._lock:
            emb = self._embedded.get((axis.machine, axis.axis))
            if emb is None or not emb.alive():
                emb = EmbeddedAxis(axis.machine, axis.axis).start()
                self._embedded[(axis.machine, axis.axis)] = emb
            return emb.endpoint

    def link(self, axis: AxisSpec) -> AxisLink:
        from hal.client import HalClient
        from optimizer.experiment_client import HalAxisClient

        endpoint = self.resolve(axis)
        with self._lock:
            hal = self._clients.get(endpoint)
            if hal is None:
                hal = self._clients[endpoint] = HalClient(endpoint)
        m, a = axis.machine, axis.axis
        return AxisLink(
            client=HalAxisClient(hal, m, a, timeout_s=self.timeout_s),
            abort=lambda eid: hal.abort(m, a, eid),
            wait_for=lambda t: hal.wait_for_axis(m, a, t),
        )

    def close(self) -> None:
        with self._lock:
            clients, self._clients = list(self._clients.values()), {}
            embedded, self._embedded = list(self._embedded.values()), {}
        for c in clients:
            c.close()
        for e in embedded:
            e.stop()


class LocalConnector:
    """In-process axes (tests, benchmarks): ``{(machine, axis): AxisClient}``."""

    def __init__(self, clients: dict[tuple[str, str], Any]) -> None:
        self.clients = clients

    def link(self, axis: AxisSpec) -> AxisLink:
        try:
            client = self.clients[(axis.machine, axis.axis)]
        except KeyError:
            raise _Failed(f"axis: no local axis {axis.machine}/{axis.axis}") from None

        def abort(_eid: str | None) -> bool:
            client.axis.abort()
            return True

        return AxisLink(client=client, abort=abort)

    def close(self) -> None:
        return None


# ---------------------------------------------------------------------------- job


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
                    raise _Cancelled()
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
                result = _Execution(self, job, job.link, log, cache).run()
                log.write_result(result)
                log.close()
                with job.cond:
                    job.result = result
                self.store.update(job.id, result=result)
                self.emit(job, "result", result)
                self.set_state(job, "done")
            finally:
                lock.release()
        except _Cancelled:
            self._close_log(log, "cancelled", "cancelled by request")
            self.set_state(job, "cancelled")
        except _Failed as exc:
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


# ---------------------------------------------------------------------------- one execution


class _ThetaRecorder:
    """The family, remembering the last ``theta`` turned into a controller: the tuner builds
    the request right after ``to_description``, so the runner can log theta with it."""

    def __init__(self, family: PidFamily) -> None:
        self._family = family
        self.last: np.ndarray | None = None

    def __getattr__(self, name: str) -> Any:
        return getattr(self._family, name)

    def to_description(self, theta: np.ndarray) -> Any:
        self.last = np.array(theta, dtype=float)
        return self._family.to_description(theta)

    def take(self) -> np.ndarray | None:
        theta, self.last = self.last, None
        return theta


class _TunerClient:
    """What the tuner sees: every experiment goes through :meth:`_Execution.experiment`."""

    def __init__(self, ex: _Execution) -> None:
        self.ex = ex

    def info(self) -> AxisInfo:
        return self.ex.info()

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        return self.ex.experiment(req, self.ex.family.take())

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        return self.ex.frf(req)


class _Execution:
    """One run of a job's pipeline (fresh or resumed) on one axis link."""

    def __init__(
        self, mgr: JobManager, job: _Job, link: AxisLink, log: JobLog, cache: dict[str, Any]
    ) -> None:
        self.mgr = mgr
        self.job = job
        self.spec = job.spec
        self.link = link
        self.log = log
        self.cache = cache
        self.family: _ThetaRecorder  # set in run()
        self.certificate: Checker = higs_checker()  # run() sets the job's (HIGS jobs)
        self._last_progress = 0.0
        self._t0 = time.perf_counter()

    # ------------------------------------------------------------------ guarded axis calls
    def _checkpoint(self) -> None:
        """Between experiments: honour pause (block) and cancel (raise)."""
        job = self.job
        paused = False
        while True:
            with job.cond:
                if job.cancel_requested:
                    raise _Cancelled()
                if not job.pause_requested:
                    break
            if not paused:
                paused = True
                self.mgr.set_state(job, "paused")
            with job.cond:
                job.cond.wait(0.5)
        if paused:
            self.mgr.set_state(job, "running")

    def _with_axis(self, what: str, call: Callable[[], Any]) -> Any:
        """``call()``, retried while the axis is away, for at most ``lost_timeout_s``."""
        from hal.client import AxisLost, AxisNotFound, AxisTimeout, HalError

        axis = self.spec.axis
        deadline: float | None = None
        while True:
            try:
                out = call()
                if deadline is not None:
                    self.mgr.set_state(self.job, "running")
                return out
            except (AxisLost, AxisNotFound, AxisTimeout) as exc:
                now = time.monotonic()
                if deadline is None:
                    deadline = now + axis.lost_timeout_s
                    self.log.write_event("axis_lost", f"{what}: {exc}")
                    self.mgr.set_state(self.job, "waiting_for_axis", f"{what}: {exc}")
                if self.link.wait_for is None or now >= deadline:
                    raise _Failed(
                        f"axis {axis.machine}/{axis.axis} lost during {what} and not back within "
                        f"{axis.lost_timeout_s:g} s: {exc}"
                    ) from None
                while time.monotonic() < deadline:
                    if self.job.cancel_requested:
                        raise _Cancelled() from None
                    if self.link.wait_for(min(0.5, max(deadline - time.monotonic(), 0.0))):
                        break
            except HalError as exc:
                if exc.result is not None:
                    return exc.result
                raise _Failed(f"{what}: {exc}") from None

    def info(self) -> AxisInfo:
        return self._with_axis("info", self.link.client.info)

    def frf(self, req: FrfRequest) -> FrfResult:
        hit = self.cache.pop(req.experiment_id, None)
        if isinstance(hit, FrfResult):
            return hit
        self._checkpoint()
        res = self._run_on_axis(req, lambda: self.link.client.measure_frf(req))
        self.log.write_frf(res, req)
        return res

    def _run_on_axis(self, req: Any, call: Callable[[], Any]) -> Any:
        with self.job.cond:
            self.job.running_experiment = req.experiment_id
        try:
            return self._with_axis(req.experiment_id, call)
        finally:
            with self.job.cond:
                self.job.running_experiment = None

    def experiment(
        self, req: ExperimentRequest, theta: np.ndarray | None, names: list[str] | None = None
    ) -> ExperimentResult:
        """Replayed from the cache, or run on the axis and logged before anyone counts it;
        ``names`` of theta's entries (default the searched family's)."""
        hit = self.cache.pop(req.experiment_id, None)
        replayed = hit is not None
        if replayed:
            logged_req, result = hit
            if encode(logged_req) != encode(req):
                # the pipeline asked for something else under this id (code or spec changed):
                # a replayed result would be pinned on a controller that never ran
                raise _Failed(
                    f"resume: logged experiment {req.experiment_id} was a different request; "
                    "the log does not match this job's pipeline"
                )
        else:
            # the first request the log cannot answer ends the replay: what is left in the cache
            # was never asked for again and must not keep the job in replay mode
            self.cache.clear()
            self._checkpoint()
            result = self._run_on_axis(req, lambda: self.link.client.run_experiment(req))
        settle = self._settling_s(result)
        if not replayed:
            names = None if theta is None else list(names or self.family.names)
            self.log.write_experiment(
                req, result, theta=theta, theta_names=names, metrics=self._metrics(result, settle)
            )
        with self.job.cond:
            p = self.job.progress
            p["replayed" if replayed else "executed"] += 1
            if req.experiment_id.startswith(f"{self.job.id}-esc-"):
                p["experiments"] += 1
            if math.isfinite(settle) and (
                p["best_settling_ms"] is None or 1e3 * settle < p["best_settling_ms"]
            ):
                p["best_settling_ms"] = round(1e3 * settle, 3)
            index = p["executed"] + p["replayed"] - 1
        self.mgr.emit(
            self.job, "experiment",
            {"index": index, "experiment_id": req.experiment_id, "status": result.status,
             "settling_ms": 1e3 * settle, "replayed": replayed},
        )  # fmt: skip
        self._store_progress()
        if self.job.cancel_requested:
            raise _Cancelled()
        return result

    def _settling_s(self, res: ExperimentResult) -> float:
        if res.status != "ok" or res.e.size == 0:
            return math.inf
        return float(
            metrics.worst_settling_time(res.e, res.fs_hz, res.segments, self.spec.task.e_b_m)
        )

    def _metrics(self, res: ExperimentResult, settle: float) -> dict[str, float]:
        """The logged metrics of ``res``; ``settle`` its :meth:`_settling_s` (s)."""
        out = {"worst_settling_time_s": settle}
        if res.e.size:
            out["max_abs_e_m"] = float(np.max(np.abs(res.e)))
        return out

    def _store_progress(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_progress >= self.mgr.progress_every_s:
            self._last_progress = now
            with self.job.cond:
                progress = dict(self.job.progress)
            self.mgr.store.update(self.job.id, progress=progress)

    def _phase(self, phase: str, **data: Any) -> None:
        with self.job.cond:
            self.job.progress["phase"] = phase
        self.log.write_event("phase", phase, data)
        self.mgr.emit(self.job, "phase", {"phase": phase, **data})
        self._store_progress(force=True)

    @property
    def replaying(self) -> bool:
        return bool(self.cache)

    # ------------------------------------------------------------------ pipeline
    def trajectory(self, dwell_s: float | None = None) -> TrajectoryMsg:
        """The task's moves; ``dwell_s`` (s) overrides the dwell (the validation window)."""
        t = self.spec.task
        mv = {"move_time_s": t.move_time_s, "dwell_s": t.dwell_s if dwell_s is None else dwell_s}
        return TrajectoryMsg(
            moves=[MoveMsg(distance_m=t.distance_m, **mv), MoveMsg(distance_m=-t.distance_m, **mv)]
        )

    def limits(self) -> SafetyLimits:
        """The job's trip limits for every tuning and validation experiment."""
        return SafetyLimits(**self.spec.limits.model_dump())

    def feasibility_spec(self) -> FeasibilitySpec:
        fs = self.spec.feasibility
        bands = tuple((g.f_from_hz, g.f_to_hz, g.max_db) for g in fs.gain_limits)
        return FeasibilitySpec(modulus_margin_db=fs.modulus_margin_db, open_loop_limits=bands)

    def plant(self, fs_hz: float) -> Frd:
        f = self.spec.frf
        eid = f"{self.job.id}-frf"
        if f.file is not None:
            res = self.cache.pop(eid, None)
            if not isinstance(res, FrfResult):
                res = _frf_from_file(f.file, eid)
                self.log.write_frf(res, None)
        else:
            req = identification_request(
                eid, fs_hz, f.f_min_hz, f.f_max_hz, f.lines, f.rms_n, self.spec.seed,
                f.id_mass_guess_kg, f.id_crossover_hz,
            )  # fmt: skip
            res = self.frf(req)
        if res.status != "ok":
            raise _Failed(f"frf: measurement {res.status}: {res.field} {res.reason}".strip())
        return Frd(res.frequencies_hz, res.response, res.variance if res.variance.size else None)

    def _validate(
        self, name: str, theta: np.ndarray, ff: np.ndarray, family: Any = None
    ) -> dict[str, Any]:
        """One validation experiment of a controller (of ``family``, default the searched one)
        in the ``validation_dwell_s`` window: its worst-case settling time (ms)."""
        desc = (family or self.family).to_description(theta)
        req = ExperimentRequest(
            experiment_id=f"{self.job.id}-val-{name.lower()}",
            controller=to_controller_msg(desc, ff),
            trajectory=self.trajectory(self.spec.task.validation_dwell_s),
            repetitions=self.spec.task.repetitions, channels=["r", "e", "u"],
            seed=self.spec.seed + VALIDATION_SEED_OFFSET, limits=self.limits(),
        )  # fmt: skip
        self.family.take()  # the recorder saw this description: theta is passed explicitly
        fam = family or self.family
        res = self.experiment(req, np.asarray(theta, dtype=float), list(fam.names))
        ts = self._settling_s(res)
        # still outside the bound at the end of the window: the settling time is a lower bound
        censored = res.status != "ok" or bool(
            metrics.unsettled_moves(res.e, res.segments, self.spec.task.e_b_m).size
        )
        return {
            "theta": [float(x) for x in theta],
            "censored": censored,
            "pid": pid_of(family or self.family, theta),
            "worst_settling_ms": round(1e3 * ts, 3) if math.isfinite(ts) else None,
            "status": res.status,
            "validation_id": req.experiment_id,
        }

    def _validate_certified(
        self, name: str, theta: np.ndarray, ff: np.ndarray, family: Any, plant: Frd
    ) -> dict[str, Any]:
        """:meth:`_validate` for a baseline tuned on an approximation (FBA-HIGS on its describing
        function): a nonlinear controller reaches the axis only with the job's circle
        certificate on the measured FRF (the one every ESC-HIGS candidate passes); without it
        the baseline is reported as not run, and why."""
        if not hasattr(family, "higs_sections"):  # a linear family: its FRF check was exact
            return self._validate(name, theta, ff, family)
        verdict = self.certificate(plant, family, np.asarray(theta, float)[None, :])
        status = None if verdict.status is None else str(verdict.status[0])
        self.log.write_feasibility(
            theta, bool(verdict.feasible[0]), verdict.reasons[0], theta_names=list(family.names),
            details={"certificate": status, "baseline": name},
        )  # fmt: skip
        if verdict.feasible[0]:
            return self._validate(name, theta, ff, family)
        return {
            "theta": [float(x) for x in theta], "pid": None, "censored": True,
            "worst_settling_ms": None, "status": "not run", "validation_id": None,
            "reason": "; ".join(verdict.reasons[0]) or "not certified",
        }  # fmt: skip

    def _callbacks(self) -> TunerCallbacks:
        names = list(self.family.names)
        fs = float(self.family.fs)

        def on_feasibility(d: dict) -> None:
            if self.replaying:
                return
            status = d.get("status")
            for i, (theta, ok, why) in enumerate(
                zip(d["theta"], d["feasible"], d["reasons"], strict=False)
            ):
                reasons = [why] if isinstance(why, str) else list(why or [])
                details = None if status is None else {"certificate": str(status[i])}
                self.log.write_feasibility(theta, bool(ok), [r for r in reasons if r],
                                           theta_names=names, details=details)  # fmt: skip

        def on_iteration(d: dict) -> None:
            with self.job.cond:
                self.job.progress["j_best_m"] = d.get("j_best")
            if self.replaying:
                return
            counts = {k: int(d[k]) for k in ("evals", "experiments", "feasible_in_batch", "batch")}
            lo, hi = self.job.progress["tau_lo"], self.job.progress["tau_hi"]
            self.log.write_iteration(
                int(d["iteration"]), (lo or 0) / fs, (hi if hi is not None else d["tau"]) / fs,
                d.get("j_best"), counts, extra={"tau": int(d["tau"])},
            )  # fmt: skip
            self.mgr.emit(self.job, "iteration", d)

        def on_tau_step(d: dict) -> None:
            with self.job.cond:
                self.job.progress["tau_lo"] = d["tau_lo"]
                self.job.progress["tau_hi"] = d["tau_hi"]
            if not self.replaying:
                self.log.write_event("tau_step", "", d)
            self.mgr.emit(self.job, "tau_step", d)

        return TunerCallbacks(
            on_feasibility=on_feasibility, on_iteration=on_iteration, on_tau_step=on_tau_step
        )

    def run(self) -> dict[str, Any]:
        spec, job = self.spec, self.job
        info = self.info()
        fs = float(info.fs_hz)
        self._phase("frf")
        plant = self.plant(fs)
        mass = estimate_mass(plant, spec.frf.mass_band_hz)
        ff = np.array([0.0, 0.0, mass, 0.0, 0.0])
        fspec = self.feasibility_spec()
        self._phase("box")
        ctrl = spec.controller
        higs = ctrl.family == "higs"
        checker: Checker | None = None
        if higs:
            checker = higs_checker(
                fspec if ctrl.df_robustness else None,
                CircleOptions(plant_uncertainty=ctrl.plant_uncertainty),
            )
            self.certificate = checker
        if higs and ctrl.lower is not None and ctrl.upper is not None:
            lo, hi = np.array(ctrl.lower), np.array(ctrl.upper)
            family = higs_family(fs, mass, ctrl.search, ctrl.parallel_lag, lo, hi)
        elif higs:
            family = higs_search_family(
                plant, fs, mass, checker, spec.seed, ctrl.search, ctrl.parallel_lag
            )
            lo, hi = family.lower, family.upper
        elif spec.controller.lower is not None and spec.controller.upper is not None:
            lo, hi = np.array(spec.controller.lower), np.array(spec.controller.upper)
            family = (
                LoopShapePidFamily(fs, mass, lower=lo, upper=hi)
                if spec.controller.search == "shape"
                else PidFamily(fs, lower=lo, upper=hi)
            )
        else:
            family = build_search_family(
                plant, fs, mass, spec.controller.search, fspec, seed=spec.seed
            )
            lo, hi = family.lower, family.upper
        self.family = _ThetaRecorder(family)
        controllers: dict[str, dict[str, Any]] = {}
        self._phase("baselines", baselines=list(spec.baselines))
        if "fba" in spec.baselines and higs:
            for name, (fam, theta) in fba_baselines(plant, fs, fspec, seed=spec.seed).items():
                # theta is not a PID: "pid" stays empty so tables and loop plots skip it
                c = {**self._validate_certified(name, theta, ff, fam, plant), "experiments": 0,
                     "pid": None}  # fmt: skip
                controllers[name] = c
                self.mgr.emit(job, "baseline", {"name": name, **c})
        elif "fba" in spec.baselines:
            fba = fba_tune(self.family, plant, fspec, seed=spec.seed)
            controllers["FBA"] = {**self._validate("FBA", fba.theta, ff), "experiments": 0}
            self.mgr.emit(job, "baseline", {"name": "FBA", **controllers["FBA"]})
        if "ls" in spec.baselines:
            # the textbook rule places a crossover on the wide PID box, not the searched one
            wide = PidFamily(fs, WIDE_LOWER, WIDE_UPPER)
            ls = loop_shaping_tune(wide, plant, fspec)
            controllers["LS"] = {
                **self._validate("LS", ls.theta, ff, wide), "experiments": 0,
                "crossover_hz": ls.crossover_hz,
            }  # fmt: skip
            self.mgr.emit(job, "baseline", {"name": "LS", **controllers["LS"]})
        self._phase("esc")
        b, t = spec.budget, spec.tau
        cfg = TunerConfig(
            e_b_m=spec.task.e_b_m * spec.controller.tuner_bound_ratio,
            tau_lo=t.lo, tau_hi=t.hi, tau_tol=t.tol,
            max_experiments=b.max_experiments, max_experiments_per_tau=b.max_experiments_per_tau,
            max_wall_s=math.inf if b.max_wall_s is None else b.max_wall_s,
            ff_gains=tuple(float(x) for x in ff), repetitions=spec.task.repetitions,
            seed=spec.seed, job_id=f"{job.id}-esc", limits=self.limits(),
        )  # fmt: skip
        tuner = SettlingTuner(
            _TunerClient(self), self.family, plant, self.trajectory(), fspec, cfg,
            self._callbacks(), checker,
        )  # fmt: skip
        tres = tuner.run()
        esc_name = "ESC-HIGS" if higs else "ESC"
        self._phase("validation")
        if tres.theta is not None:
            esc = self._validate(esc_name, tres.theta, ff)
            if higs:
                esc["pid"] = None
        else:
            esc = {
                "theta": None,
                "pid": None,
                "censored": True,
                "worst_settling_ms": None,
                "status": "none",
                "validation_id": None,
            }
        controllers = {esc_name: {**esc, "experiments": tres.experiments}, **controllers}
        bases = (("fba_linear", "FBA-linear"), ("fba_higs", "FBA-HIGS")) if higs else (
            ("fba", "FBA"), ("ls", "LS"))  # fmt: skip
        reductions = {f"reduction_vs_{k}": _reduction(controllers, b, esc_name) for k, b in bases}
        self._phase("done")
        self._store_progress(force=True)
        return json_safe(
            {
                "job_id": job.id, "machine": spec.axis.machine, "axis": spec.axis.axis,
                "e_b_m": spec.task.e_b_m, "mass_kg": mass, "fs_hz": fs,
                "theta_names": list(self.family.names),
                "box": {"lower": lo.tolist(), "upper": hi.tolist()},
                "controllers": controllers,
                **reductions,
                "tuner": {
                    "e_b_m": cfg.e_b_m,  # what the tuner aimed for (controller.tuning_bound_ratio)
                    "experiments": tres.experiments, "stop_reason": tres.stop_reason,
                    "tau_samples": tres.tau_samples, "tau_interval": list(tres.tau_interval),
                    "feasibility_checks": tres.feasibility_checks, "infeasible": tres.infeasible,
                    "rejections": tres.rejections, "trips": tres.trips,
                    "cache_hits": tres.cache_hits, "history": tres.history,
                    **({"certificate": tres.status_counts} if higs else {}),
                },
                "wall_s": round(time.perf_counter() - self._t0, 3),
            }
        )  # fmt: skip


def _reduction(
    controllers: dict[str, dict[str, Any]], base: str, esc_name: str = "ESC"
) -> float | None:
    """Settling-time reduction of ``esc_name`` vs ``base`` in percent (None if either is
    missing)."""
    esc = controllers.get(esc_name, {}).get("worst_settling_ms")
    ref = controllers.get(base, {}).get("worst_settling_ms")
    if esc is None or ref is None or ref <= 0:
        return None
    return round(100.0 * (1.0 - esc / ref), 1)


def _frf_from_file(path: str, experiment_id: str) -> FrfResult:
    """The FRF of a job log (``.mcap``, its latest ``/frf``) or an ``.npz`` with
    ``frequencies_hz`` (Hz), ``response`` (complex, m/N) and optionally ``variance``."""
    p = Path(path)
    if not p.exists():
        raise _Failed(f"frf.file: {path} does not exist")
    if p.suffix == ".mcap":
        logged = read_log(p).frf
        if logged is None:
            raise _Failed(f"frf.file: {path} holds no FRF")
        return logged.result.model_copy(update={"experiment_id": experiment_id})
    if p.suffix == ".npz":
        with np.load(p) as z:
            try:
                f, resp = np.asarray(z["frequencies_hz"], float), np.asarray(z["response"], complex)
            except KeyError as exc:
                raise _Failed(f"frf.file: {path} lacks {exc}") from None
            var = np.asarray(z["variance"], float) if "variance" in z else np.zeros(0)
        return FrfResult(
            experiment_id=experiment_id, status="ok", frequencies_hz=f, response=resp,
            variance=var,
        )  # fmt: skip
    raise _Failed(f"frf.file: {path}: expected a .mcap job log or an .npz file")
