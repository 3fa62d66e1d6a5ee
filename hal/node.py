"""The HAL node: one process serving one axis over Zenoh.

``python -m hal.node sim --machine wb-001 --axis x --listen tcp/127.0.0.1:7447``

Keys (:mod:`hal.keys`): queryables ``info``, ``experiment``, ``frf``, ``abort``, ``lease`` and the
liveliness token ``alive`` under ``settle/v1/axis/<machine>/<axis>/``.

- Queryable callbacks only decode, answer from the result cache or enqueue: zenoh runs each
  entity's callbacks on one thread, so a long experiment there would block ``abort`` and ``info``.
  One worker thread executes experiments one at a time (the axis is one physical thing).
- Every request is answered: an unparseable one with ``reply_err`` carrying an
  :class:`~hal.messages.ErrorReply`; an unexecutable one with a ``rejected`` result naming the
  field.
- Results are kept by experiment id in a bounded LRU, and a request whose id is already running is
  attached to the running one: a retried request is answered, never executed twice.
- An aborted experiment's result is answered but not cached: it did not run to its end, so the
  same id asked again (a resumed job) runs again.
- ``lease``: one owner at a time (:mod:`hal.lease`), with expiry so a crashed owner frees it;
  while it is held, experiment and FRF requests must name the holder (``?lease=<owner>``).
- After a trip or a backend exception the axis goes to ERROR, is recovered to its safe state and
  re-activated; the node keeps serving.
- An axis whose device is unreachable (:class:`~hal.axis.AxisOffline`: the backend failed and
  could not be brought to its safe state, e.g. a dead ADS target) is withdrawn: the request in
  flight is answered ``offline`` (not a result, not cached: the client asks again), the
  liveliness token goes (clients and jobs wait for the axis as for a lost node), and the worker
  retries ``recover`` + ``activate`` with a bounded, logged backoff
  (:data:`RECONNECT_BACKOFF_S`); once the axis is ACTIVE again the token comes back.
- Zenoh shared memory is off: our frames are ~1-25 KB, where it saves well under a millisecond,
  while its /dev/shm segments outlive a SIGKILLed node and eat Docker's 64 MB /dev/shm; the
  benchmark shows no gain at this size (details in :mod:`hal.zenoh_config`; ``--shm`` enables it).
"""

from __future__ import annotations

import argparse
import collections
import queue
import sys
import threading
from dataclasses import dataclass, field

import zenoh

from hal import keys
from hal.axis import Axis, AxisOffline, LifecycleState
from hal.guard import AxisGuard, Kind
from hal.lease import LeaseRequest, LeaseTable, busy_message
from hal.messages import (
    AbortReply,
    AbortRequest,
    AxisInfo,
    ErrorReply,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    MessageError,
    decode,
    encode,
)
from hal.stop_signal import stop_requested
from hal.zenoh_config import (
    DEFAULT_LEASE_MS,
    TlsFiles,
    add_tls_arguments,
    session_config,
    tls_from_args,
)

_STOP = object()
# first wait, growth factor and cap (s) between reconnect attempts of an offline axis
RECONNECT_BACKOFF_S = (0.2, 1.5, 3.0)


@dataclass
class _Job:
    kind: Kind
    req: ExperimentRequest | FrfRequest
    waiters: list[zenoh.Query] = field(default_factory=list)


class AxisNode:
    """Serve ``axis`` on ``settle/v1/axis/<machine>/<axis_name>/...`` through ``session``."""

    def __init__(
        self,
        axis: Axis,
        machine: str,
        axis_name: str,
        session: zenoh.Session,
        cache_size: int = 64,
        queue_size: int = 16,
        watchdog_margin_s: float = 10.0,
    ) -> None:
        self.axis = axis
        self.machine = keys.check_name("machine", machine)
        self.axis_name = keys.check_name("axis", axis_name)
        self.session = session
        self.cache_size = cache_size
        self.guard = AxisGuard(axis, watchdog_margin_s)
        self._cache: collections.OrderedDict[tuple[Kind, str], bytes] = collections.OrderedDict()
        self._inflight: dict[tuple[Kind, str], _Job] = {}
        self._running: _Job | None = None
        self._lock = threading.Lock()
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        self._entities: list = []
        self._aborted: set[str] = set()
        self.leases = LeaseTable()
        self._token = None
        self._stopping = threading.Event()
        self.offline_reason = ""
        self._worker = threading.Thread(target=self._work, name="hal-node-worker", daemon=True)

    def key(self, leaf: keys.Leaf) -> str:
        return keys.axis_key(self.machine, self.axis_name, leaf)

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Bring the axis up, then declare the queryables and, last, the liveliness token."""
        if self.axis.state is LifecycleState.UNCONFIGURED:
            self.axis.configure()
        if self.axis.state is LifecycleState.INACTIVE:
            self.axis.activate()
        self._worker.start()
        s = self.session
        self._entities = [
            s.declare_queryable(self.key("info"), self._on_info),
            s.declare_queryable(
                self.key("experiment"), lambda q: self._on_request(q, "experiment")
            ),
            s.declare_queryable(self.key("frf"), lambda q: self._on_request(q, "frf")),
            s.declare_queryable(self.key("abort"), self._on_abort),
            s.declare_queryable(self.key("lease"), self._on_lease),
        ]
        # the token goes last: a client that sees it can query every key at once
        self._token = s.liveliness().declare_token(self.key("alive"))

    def stop(self) -> None:
        """Withdraw the token first (clients see the axis go), stop the worker, park the axis."""
        self._stopping.set()
        self._withdraw_token()
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except zenoh.ZError:
                pass
        self._entities = []
        self.axis.abort()
        self.guard.close()
        if self._worker.is_alive():
            self._queue.put(_STOP)
            self._worker.join(timeout=5.0)
        self.axis.shutdown()

    def _withdraw_token(self) -> None:
        token, self._token = self._token, None
        if token is not None:
            try:
                token.undeclare()
            except zenoh.ZError:
                pass

    def _reconnect(self) -> None:
        """The axis is offline: withdraw it, then retry ``recover`` + ``activate`` with a
        growing wait (:data:`RECONNECT_BACKOFF_S`), logging each failure, until it is ACTIVE
        again (token back) or the node stops."""
        self._withdraw_token()
        first, factor, cap = RECONNECT_BACKOFF_S
        delay, attempt = first, 0
        name = f"{self.machine}/{self.axis_name}"
        print(f"hal.node: axis {name} offline: {self.offline_reason}", file=sys.stderr, flush=True)
        while not self._stopping.wait(delay):
            attempt += 1
            if self.axis.state is LifecycleState.ERROR:
                self.axis.recover()
            if self.axis.state is LifecycleState.INACTIVE:
                try:
                    self.axis.activate()
                except Exception as exc:
                    self.axis.error(f"activate: {exc}")
            if self.axis.state is LifecycleState.ACTIVE:
                print(f"hal.node: axis {name} back after {attempt} reconnect attempt(s)",
                      file=sys.stderr, flush=True)  # fmt: skip
                self.offline_reason = ""
                self._token = self.session.liveliness().declare_token(self.key("alive"))
                return
            delay = min(delay * factor, cap)
            print(f"hal.node: axis {name} reconnect attempt {attempt} failed "
                  f"({self.axis.last_error}); next in {delay:g} s", file=sys.stderr,
                  flush=True)  # fmt: skip

    # ---------------------------------------------------------------- callbacks (zenoh threads)
    def _on_info(self, query: zenoh.Query) -> None:
        try:
            query.reply(self.key("info"), encode(self.info()))
        except Exception as exc:  # an answer, never a silent drop
            _reply_error(query, "internal", "info", str(exc))

    def info(self) -> AxisInfo:
        info = self.axis.info()
        meta = dict(info.meta, queued=self._queue.qsize(), cached=len(self._cache))
        return info.model_copy(
            update={"state": self.axis.state.value, "executions": self.executions, "meta": meta}
        )

    def _on_request(self, query: zenoh.Query, kind: Kind) -> None:
        held = self.leases.holder()
        if held is not None and query.parameters.get("lease") != held.owner:
            # another owner's request: the axis is one physical thing (hal.lease)
            msg = busy_message(self.machine, self.axis_name, held)
            _reply_error(query, "busy", "lease", msg)
            return
        model = ExperimentRequest if kind == "experiment" else FrfRequest
        try:
            payload = query.payload
            if payload is None:
                raise MessageError("payload", f"a {model.__name__} frame is required")
            req = decode(payload.to_bytes(), model)
        except MessageError as exc:
            _reply_error(query, "bad_request", exc.field, exc.reason)
            return
        except Exception as exc:
            _reply_error(query, "bad_request", "payload", f"undecodable: {exc}")
            return
        ident = (kind, req.experiment_id)
        with self._lock:
            cached = self._cache.get(ident)
            if cached is not None:
                self._cache.move_to_end(ident)
            elif ident in self._inflight:
                self._inflight[ident].waiters.append(query)
                return
            else:
                job = _Job(kind, req, [query])
                try:
                    self._queue.put_nowait(job)
                except queue.Full:
                    job = None
                else:
                    self._inflight[ident] = job
        if cached is not None:
            _reply(query, self.key(kind), cached)
        elif job is None:
            _reply_error(
                query, "busy", "experiment_id", "the axis queue is full", req.experiment_id
            )

    def _on_abort(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload
            raw = payload.to_bytes() if payload is not None else b""
            req = decode(raw, AbortRequest) if raw else AbortRequest()
        except MessageError as exc:
            _reply_error(query, "bad_request", exc.field, exc.reason)
            return
        with self._lock:
            running = self._running
            hit = running is not None and req.experiment_id in (None, running.req.experiment_id)
        if hit:
            self._aborted.add(running.req.experiment_id)
            self.axis.abort()
        eid = running.req.experiment_id if hit and running else req.experiment_id
        _reply(query, self.key("abort"), encode(AbortReply(aborted=hit, experiment_id=eid)))

    def _on_lease(self, query: zenoh.Query) -> None:
        try:
            payload = query.payload
            req = decode(payload.to_bytes() if payload is not None else b"", LeaseRequest)
        except MessageError as exc:
            _reply_error(query, "bad_request", exc.field, exc.reason)
            return
        _reply(query, self.key("lease"), encode(self.leases.handle(req)))

    # ---------------------------------------------------------------- worker
    def _work(self) -> None:
        while True:
            job = self._queue.get()
            if job is _STOP:
                return
            with self._lock:
                self._running = job
            code = "internal"
            try:
                result = self.execute(job.kind, job.req)
                frame = encode(result)
            except AxisOffline as exc:
                frame, code, reason = None, "offline", str(exc)
                self.offline_reason = reason
            except Exception as exc:  # execute() already maps faults; this is the last resort
                frame = None
                reason = f"{type(exc).__name__}: {exc}"
            ident = (job.kind, job.req.experiment_id)
            with self._lock:
                self._running = None
                self._inflight.pop(ident, None)
                aborted = job.req.experiment_id in self._aborted
                self._aborted.discard(job.req.experiment_id)
                if frame is not None and not aborted:
                    self._cache[ident] = frame
                    while len(self._cache) > self.cache_size:
                        self._cache.popitem(last=False)
                waiters, job.waiters = job.waiters, []
            if code == "offline" or self.axis.state is not LifecycleState.ACTIVE:
                # the token goes before the answer: a client never sees an answer from an axis
                # still announced as up, and waits for it to come back
                self.offline_reason = self.offline_reason or self.axis.last_error
                self._withdraw_token()
            for q in waiters:
                if frame is not None:
                    _reply(q, self.key(job.kind), frame)
                else:
                    _reply_error(q, code, "node", reason, job.req.experiment_id)
            if self._token is None and not self._stopping.is_set():
                self._reconnect()

    def execute(
        self, kind: Kind, req: ExperimentRequest | FrfRequest
    ) -> ExperimentResult | FrfResult:
        """Safety checks, the backend call under a watchdog, trace checks, recovery."""
        return self.guard.execute(kind, req)

    @property
    def executions(self) -> int:
        return self.guard.executions


def _reply(query: zenoh.Query, key: str, frame: bytes) -> None:
    try:
        query.reply(key, frame)
    except zenoh.ZError:
        pass  # the querier is gone (timed out or closed); nothing left to tell
    finally:
        query.drop()


def _reply_error(
    query: zenoh.Query, code: str, field_name: str, reason: str, eid: str | None = None
) -> None:
    msg = ErrorReply(code=code, field=field_name, reason=reason[:2000], experiment_id=eid)
    try:
        query.reply_err(encode(msg))
    except zenoh.ZError:
        pass
    finally:
        query.drop()


# -------------------------------------------------------------------- command line


def _make_axis(args: argparse.Namespace) -> Axis:
    if args.backend == "sim":
        from hal.backends.sim import SimAxis

        return SimAxis(args.machine, args.axis, pace=args.pace)
    if args.backend == "ads":
        from hal.backends.ads import make_axis

        return make_axis(args)
    from hal.backends.driver import DriverAxis
    from hal.backends.sim_driver import SimDriver

    return DriverAxis(SimDriver(args.machine, pace=args.pace), args.machine, args.axis)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="settle hal", description="Serve one axis over Zenoh")
    p.add_argument(
        "backend", choices=["sim", "sim-driver", "ads"],
        help="sim stage, it behind the driver adapter, or a TwinCAT target over ADS",
    )  # fmt: skip
    p.add_argument("--machine", default="wb-ref", help="machine id, e.g. wb-001")
    p.add_argument("--axis", default="x")
    p.add_argument(
        "--listen", action="append", default=[], help="endpoint, e.g. tcp/127.0.0.1:7447"
    )
    p.add_argument("--connect", action="append", default=[], help="endpoint of a peer or router")
    p.add_argument("--lease-ms", type=int, default=DEFAULT_LEASE_MS, help="link lease (ms)")
    p.add_argument("--pace", type=float, default=0.0, help="sim time scale: 1.0 = real time")
    p.add_argument("--cache", type=int, default=64, help="results kept by experiment id")
    p.add_argument("--shm", action="store_true", help="enable zenoh shared memory")
    p.add_argument(
        "--parent-fd", type=int, default=None, metavar="FD",
        help="read end of a pipe from the launching process: stop when it closes (EOF)",
    )  # fmt: skip
    add_tls_arguments(p)
    from hal.backends.ads_options import add_arguments

    add_arguments(p)
    return p


def serve(
    axis: Axis,
    machine: str,
    axis_name: str,
    listen: list[str],
    connect: list[str],
    lease_ms: int = DEFAULT_LEASE_MS,
    shm: bool = False,
    cache: int = 64,
    banner: str = "",
    parent_fd: int | None = None,
    tls: TlsFiles | None = None,
) -> int:
    """Serve ``axis`` until SIGINT/SIGTERM; returns the process exit code.

    Prints ``hal.node ready <alive key>`` (plus ``banner``) once the liveliness token is out,
    which is what launchers wait for. A bad endpoint or a port in use is exit code 1.
    ``parent_fd``: stop also when this pipe closes (:func:`hal.stop_signal.watch_parent`).
    ``tls``: the certificate files of ``tls/`` endpoints.
    """
    with stop_requested(parent_fd) as stop:
        try:
            conf = session_config(listen, connect, lease_ms, shm, tls)
            with zenoh.open(conf) as session:
                node = AxisNode(axis, machine, axis_name, session, cache_size=cache)
                try:
                    node.start()
                    print(f"hal.node ready {node.key('alive')}{banner}", flush=True)
                    while not stop.wait(0.5):
                        pass
                finally:
                    node.stop()
                    session.close()
        except (ValueError, RuntimeError) as exc:
            print(f"hal.node: {exc}", file=sys.stderr)
            return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run a node until SIGINT/SIGTERM; returns the process exit code."""
    args = build_parser().parse_args(argv)
    if not args.listen and not args.connect:
        print("hal.node: give --listen and/or --connect endpoints", file=sys.stderr)
        return 2
    try:
        tls = tls_from_args(args)
        axis = _make_axis(args)
    except (ValueError, RuntimeError) as exc:
        print(f"hal.node: {exc}", file=sys.stderr)
        return 1
    return serve(
        axis, args.machine, args.axis, args.listen, args.connect, args.lease_ms, args.shm,
        args.cache, parent_fd=args.parent_fd, tls=tls,
    )  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
