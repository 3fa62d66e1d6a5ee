"""A job's worker process: the pipeline of one job (tuner, certificates, experiment client, MCAP
log) in an interpreter of its own, so the service's HTTP server and the job do not share a GIL.

Why: a request costs the service ~3 ms of CPU in the HTTP stack; with the job in a thread of the
same process, every request held the GIL the job needed, and 20 busy clients cut a flat-out
job's experiments/s by 11-62 % (README, issue 13). In its own process the job pays only for the
CPU the clients take from the machine.

The manager (:class:`services.jobs.manager.JobManager` with a :class:`WorkerSession`) keeps the
API's view of the job: it takes and renews the axis lease, and follows the job through the
messages the worker sends over a socket pair — every state change, event (with its time and the
job's progress), store update and the log's size after its last write — and the final state.
It sends the controls: ``pause``, ``resume``, ``cancel``, ``interrupt`` (the process is stopping)
and ``lease_lost``; the worker flags its pipeline as the manager's thread would and aborts the
experiment in flight at the axis itself (it knows which one).

The worker dies with its parent however the parent dies: its end of the socket pair reads EOF
when the manager's process is gone (SIGKILL included), and it exits at once, as the job's thread
would have died with the process: the log keeps its flushed prefix, the experiment in flight
finishes at the node (which caches it, so the resume does not run it twice), and the store marks
the job ``interrupted`` when the service starts again. A SIGTERM / SIGINT sent to the worker
itself interrupts the job as the service's SIGTERM does (aborted at the axis, log closed). A
worker that dies without its final message (killed, out of memory) leaves the job ``failed``
with its exit status, resumable from its log (:meth:`JobManager.resume`).

To start fast, the manager keeps one spare worker that has imported the pipeline and waits
for a job (:class:`WorkerPool`).

Run as ``python -m services.jobs.worker --fd N`` (N: this process's end of the socket pair).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from services.jobs.execution import LiveJob, execute, request_stop
from services.jobs.spec import JobSpec

__all__ = ["WorkerSession", "WorkerHandle", "WorkerPool", "JobOrder"]


@dataclass(frozen=True)
class WorkerSession:
    """How a worker reaches the axes: the arguments of its own :class:`hal.client.HalClient`
    (``connect`` endpoints, Zenoh ``mode``, ``lease_ms``, ``tls`` files), the per-call
    ``timeout_s`` (s), how long to wait for the axis's node (``find_timeout_s``, s), and the
    ``endpoint`` named in messages."""

    connect: tuple[str, ...]
    mode: str = "peer"
    lease_ms: int | None = None
    tls: Any = None
    timeout_s: float = 30.0
    find_timeout_s: float = 10.0
    endpoint: str = ""


@dataclass(frozen=True)
class JobOrder:
    """What a worker runs: the job, its spec (validated by the manager), its log, whether it
    resumes, how often it reports progress to the store (s) and the lease's time to live (s)."""

    job_id: str
    spec: JobSpec
    log_path: str
    resume: bool
    progress_every_s: float
    lease_ttl_s: float


class WorkerHandle:
    """The manager's end of one worker process: ``send`` a control (thread-safe), ``recv`` its
    messages (one reader), ``close`` (EOF to the worker), ``wait`` for its exit status."""

    def __init__(self, proc: subprocess.Popen, conn: Connection) -> None:
        self.proc = proc
        self.conn = conn
        self._send = threading.Lock()
        # set once the worker said it is ready (pipeline imported, session open) or is gone
        self.ready = threading.Event()

    def await_ready(self) -> None:
        """Read the worker's ``ready`` (its first message) in a thread: until then it is not
        handed out, so that thread is the only reader."""

        def wait() -> None:
            try:
                self.recv()
            except EOFError:
                pass
            self.ready.set()

        threading.Thread(target=wait, name=f"worker-{self.pid}-ready", daemon=True).start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def send(self, msg: Any) -> bool:
        """Send ``msg``; False when the worker is gone."""
        with self._send:
            try:
                self.conn.send(msg)
                return True
            except (OSError, EOFError, ValueError):
                return False

    def recv(self) -> Any:
        """The worker's next message; :class:`EOFError` once it is gone."""
        try:
            return self.conn.recv()
        except (OSError, ValueError, TypeError):
            # TypeError: closed by another thread meanwhile (multiprocessing reads a None
            # handle; seen when the pool closes a spare that is still starting)
            raise EOFError from None

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        with self._send:
            self.conn.close()

    def wait(self, timeout_s: float) -> int | None:
        """The exit status (negative: killed by that signal), killing it after ``timeout_s``."""
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait(10)


def spawn_worker(session: WorkerSession) -> WorkerHandle:
    """Start a worker tied to this process by a socket pair (its only link to us); it opens
    ``session`` while it waits for its job."""
    from services.embedded import PACKAGE_ROOT

    ours, theirs = socket.socketpair()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(PACKAGE_ROOT), env.get("PYTHONPATH", "")) if p
    )
    try:
        # its own session: a Ctrl-C in the terminal reaches the service, which interrupts the
        # job through the pipe (the worker would otherwise stop before the manager knew)
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.jobs.worker", "--fd", str(theirs.fileno())],
            env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            start_new_session=True, pass_fds=(theirs.fileno(),),
        )  # fmt: skip
    finally:
        theirs.close()
    handle = WorkerHandle(proc, Connection(ours.detach()))
    handle.send(session)
    handle.await_ready()
    return handle


class WorkerPool:
    """One spare worker, started ahead (imports take ~1.3 s of CPU, 10 s and more on a loaded
    machine), handed out by :meth:`take` once ready and replaced in the background. The pool
    is made with its first spare ready (up to ``ready_timeout_s``), so a service that answers
    starts its first job at once, as one with jobs in threads does."""

    def __init__(self, session: WorkerSession, ready_timeout_s: float = 120.0) -> None:
        self.session = session
        self.ready_timeout_s = float(ready_timeout_s)
        self._lock = threading.Lock()
        self._spare: WorkerHandle | None = spawn_worker(session)
        self._closed = False
        self._spare.ready.wait(self.ready_timeout_s)

    def _refill(self) -> None:
        def start() -> None:
            try:
                w = spawn_worker(self.session)
            except OSError:
                return
            with self._lock:
                if self._closed or self._spare is not None:
                    w.close()
                    w.wait(5)
                    return
                self._spare = w

        threading.Thread(target=start, name="worker-spare", daemon=True).start()

    def take(self) -> WorkerHandle:
        with self._lock:
            w, self._spare = self._spare, None
        if w is None or not w.alive():
            w = spawn_worker(self.session)
        self._refill()
        w.ready.wait(self.ready_timeout_s)  # a spare still starting is nearer ready than a new one
        return w

    def close(self) -> None:
        with self._lock:
            self._closed = True
            w, self._spare = self._spare, None
        if w is not None:
            w.close()
            w.wait(5)


# ---------------------------------------------------------------------- the worker's side
class _Relay:
    """The manager as the pipeline in a worker sees it: every call becomes a message."""

    def __init__(self, conn: Connection, job: LiveJob, progress_every_s: float) -> None:
        self.conn = conn
        self.job = job
        self.progress_every_s = float(progress_every_s)
        self.store = self
        self.gone = False
        self._lock = threading.Lock()

    def send(self, job: LiveJob, msg: tuple) -> None:
        with job.cond:
            progress = dict(job.progress)
        size = None if job.log is None else job.log.last_size
        with self._lock:
            if self.gone:
                return
            try:
                self.conn.send((*msg, progress, size))
            except (OSError, ValueError):
                self.gone = True

    def emit(self, job: LiveJob, kind: str, data: dict[str, Any]) -> None:
        from services.jobs.store import json_safe

        self.send(job, ("event", kind, json_safe(data), time.time()))

    def set_state(self, job: LiveJob, state: str, error: str | None = None) -> None:
        with job.cond:
            job.state = state
        self.send(job, ("state", state, error))

    def update(self, job_id: str, **fields: Any) -> None:
        """The store's ``update``: sent for the manager to write."""
        self.send(self.job, ("store", fields))


def _control(conn: Connection, job: LiveJob) -> None:
    """The manager's controls until EOF. EOF: the manager's process is gone, killed (it closes
    the pipe only after the final message otherwise), and we go with it at once, as the job's
    thread would have: nothing more is written (the log keeps its flushed prefix), and the
    experiment in flight finishes at the node, which caches it for the resume."""
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            os._exit(1)
        kind = msg[0]
        if kind in ("pause", "resume"):
            with job.cond:
                job.pause_requested = kind == "pause"
                job.cond.notify_all()
        elif kind in ("cancel", "interrupt"):
            _stop(job, interrupt=kind == "interrupt")
        elif kind == "lease_lost":
            _stop(job, interrupt=False, lease_lost=msg[1])


def _stop(job: LiveJob, interrupt: bool, lease_lost: str | None = None) -> None:
    eid = request_stop(job, interrupt, lease_lost)
    link = job.link
    if eid is not None and link is not None and link.abort is not None:
        try:
            link.abort(eid)
        except Exception:  # the axis may be gone; the stop still wins at the next checkpoint
            pass


def _open(s: WorkerSession) -> Any:
    """The worker's own :class:`hal.client.HalClient`, as ``s`` says."""
    from hal.client import HalClient

    kwargs = {} if s.lease_ms is None else {"lease_ms": s.lease_ms}
    return HalClient(list(s.connect), [], tls=s.tls, mode=s.mode, **kwargs)


def _link(hal: Any, s: WorkerSession, order: JobOrder) -> tuple[Any, str | None]:
    """The link to the job's axis over ``hal``, holding the job's lease (taken by the manager:
    acquiring it again as its owner renews it and names it in our requests); or the reason it
    cannot."""
    from hal.client import HalError
    from hal.lease import LeaseRequest, busy_message
    from services.jobs.connectors import hal_link

    axis = order.spec.axis
    link = hal_link(hal, axis, s.timeout_s, s.endpoint or hal.where)
    if not hal.wait_for_axis(axis.machine, axis.axis, s.find_timeout_s):
        return link, (
            f"axis {axis.machine}/{axis.axis}: no node answers at {link.endpoint} (no "
            f"liveliness token within {s.find_timeout_s:g} s)"
        )  # fmt: skip
    try:
        reply = link.lease(LeaseRequest(op="acquire", owner=order.job_id, ttl_s=order.lease_ttl_s))
    except HalError as exc:
        return link, f"axis {axis.machine}/{axis.axis} at {link.endpoint}: {exc}"
    if not reply.granted:
        return link, "lease lost: " + busy_message(axis.machine, axis.axis, reply)
    return link, None


def _run_order(conn: Connection, hal: Any, session: WorkerSession, order: JobOrder) -> None:
    job = LiveJob(order.job_id, order.spec, Path(order.log_path))
    relay = _Relay(conn, job, order.progress_every_s)
    threading.Thread(target=_control, args=(conn, job), name="control", daemon=True).start()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: threading.Thread(target=_stop, args=(job, True)).start())
    try:
        if isinstance(hal, Exception):
            raise hal
        job.link, why = _link(hal, session, order)
        if why is not None:
            state, error = "failed", why
        else:
            state, error = execute(relay, job, order.resume)
    except Exception as exc:  # the session could not open: the job fails, with why
        state, error = "failed", f"{type(exc).__name__}: {exc}"
    relay.send(job, ("final", state, error))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m services.jobs.worker")
    parser.add_argument("--fd", type=int, required=True, help="our end of the socket pair")
    args = parser.parse_args(argv)
    # a spare waits here, the pipeline imported and its session open; a terminal's Ctrl-C
    # never reaches it (own session), and the manager's EOF ends it
    conn = Connection(args.fd)
    try:
        session: WorkerSession = conn.recv()
        import services.jobs.runner  # noqa: F401  (the imports, before the job comes)

        try:
            hal: Any = _open(session)
        except Exception as exc:  # reported with the job
            hal = exc
        conn.send(("ready",))
        order = conn.recv()
    except (EOFError, OSError):
        os._exit(0)  # a spare the manager did not need (an open session would hang the exit)
    _run_order(conn, hal, session, order)
    # the final message is out and the log closed: nothing left to clean up (the node sees the
    # session go; the manager releases the lease), and a Zenoh session can hang an exit
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
