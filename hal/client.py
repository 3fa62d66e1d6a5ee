"""``HalClient``: the optimiser's side of the HAL over Zenoh.

- Discovery through liveliness: :meth:`HalClient.axes` lists the axes whose ``alive`` token is
  present; listeners hear when one goes or comes back.
- Calls (:meth:`info`, :meth:`run_experiment`, :meth:`measure_frf`) have timeouts and retry with the
  *same* experiment id, so the node answers a retry from its cache instead of running it again.
- A call waiting on an axis whose token is deleted (node killed, or frozen past its lease) raises
  :class:`AxisLost` at once instead of waiting for its timeout.
- Thread-safe; the ``a*`` variants run the blocking call in the loop's executor, and listeners can
  be delivered into a loop with ``call_soon_threadsafe``.
"""

from __future__ import annotations

import asyncio
import functools
import queue
import threading
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

import zenoh
from pydantic import BaseModel

from hal import keys
from hal.lease import LeaseReply, LeaseRequest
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
from hal.zenoh_config import DEFAULT_LEASE_MS, TlsFiles, session_config

M = TypeVar("M", bound=BaseModel)
AxisId = tuple[str, str]
Listener = Callable[[str, str, bool], None]


class HalError(RuntimeError):
    """Any HAL failure; ``result`` holds the node's result when there was one."""

    def __init__(self, message: str, result: ExperimentResult | FrfResult | None = None) -> None:
        super().__init__(message)
        self.result = result


class AxisNotFound(HalError):
    """No node serves this axis (no liveliness token, or no queryable answered)."""


class AxisTimeout(HalError):
    """The node did not answer within the timeout (after the retries)."""


class AxisLost(HalError):
    """The node went away (liveliness token deleted) while a call was waiting on it."""


class ExperimentTripped(HalError):
    """The experiment tripped (limits, non-finite values, duration, abort); see ``result``."""


class ExperimentRejected(HalError):
    """The node refused the request; ``field`` names the offending part."""

    def __init__(self, field: str, reason: str, result=None) -> None:
        super().__init__(f"{field}: {reason}", result)
        self.field = field
        self.reason = reason


_LOST = object()
_DONE = object()


class HalClient:
    """A Zenoh session connected to HAL nodes at ``connect`` endpoints.

    ``connect`` lists the nodes' (or a router's) endpoints, e.g. ``["tcp/127.0.0.1:7447"]``;
    ``tls`` the certificate files for ``tls/`` endpoints (:class:`hal.zenoh_config.TlsFiles`).
    ``mode="client"`` for a session that connects to routers only (``settle router``): a router
    brokers between its clients and the nodes connected to it; it waits ``router_wait_s`` (s,
    None: for ever) at start-up for a router to answer, then raises ``zenoh.ZError``.
    """

    def __init__(
        self,
        connect: Sequence[str] | str,
        listen: Sequence[str] = (),
        lease_ms: int = DEFAULT_LEASE_MS,
        shm: bool = False,
        tls: TlsFiles | None = None,
        mode: str = "peer",
        router_wait_s: float | None = 0.0,
    ) -> None:
        endpoints = [connect] if isinstance(connect, str) else list(connect)
        # named in every "not found" / "went away" message: which node the caller meant
        self.where = ", ".join(endpoints) or "(no endpoint: listening only)"
        conf = session_config(listen, endpoints, lease_ms, shm, tls, mode, router_wait_s)
        self.session = zenoh.open(conf)
        self._alive: set[AxisId] = set()
        self._cond = threading.Condition()
        self._pending: dict[AxisId, set[queue.SimpleQueue]] = {}
        self._listeners: list[Listener] = []
        # the lease this client holds per axis: its experiment and FRF requests name it
        self._owners: dict[AxisId, str] = {}
        self._sub = self.session.liveliness().declare_subscriber(
            keys.ALIVE_ALL, self._on_liveliness, history=True
        )

    # ---------------------------------------------------------------- lifecycle
    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass
        self.session.close()

    def __enter__(self) -> HalClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- discovery
    def _on_liveliness(self, sample: zenoh.Sample) -> None:
        ident = keys.parse_alive(str(sample.key_expr))
        if ident is None:
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._cond:
            if alive:
                self._alive.add(ident)
            else:
                self._alive.discard(ident)
                for q in self._pending.get(ident, ()):
                    q.put(_LOST)
            self._cond.notify_all()
            listeners = list(self._listeners)
        for cb in listeners:
            try:
                cb(ident[0], ident[1], alive)
            except Exception:  # a listener's bug must not stop discovery
                pass

    def axes(self) -> set[AxisId]:
        """``(machine, axis)`` pairs whose node is up now."""
        with self._cond:
            return set(self._alive)

    def wait_for_axis(self, machine: str, axis: str, timeout: float = 5.0) -> bool:
        """Block until the axis's token is present (True) or ``timeout`` s pass (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: (machine, axis) in self._alive, timeout)

    def add_listener(
        self, callback: Listener, loop: asyncio.AbstractEventLoop | None = None
    ) -> Listener:
        """Call ``callback(machine, axis, alive)`` on every change; into ``loop`` if given.

        Without a loop it runs on a zenoh thread: keep it short. Returns the handle for
        :meth:`remove_listener`.
        """
        if loop is not None:
            user = callback

            def callback(machine: str, axis: str, alive: bool) -> None:
                loop.call_soon_threadsafe(user, machine, axis, alive)

        with self._cond:
            self._listeners.append(callback)
        return callback

    def remove_listener(self, handle: Listener) -> None:
        with self._cond:
            self._listeners.remove(handle)

    # ---------------------------------------------------------------- one query
    def _query(
        self, machine: str, axis: str, leaf: keys.Leaf, payload: bytes | None, timeout: float
    ) -> bytes:
        """One get; the reply frame, or a typed error. Error replies are decoded here."""
        ident = (machine, axis)
        key = keys.axis_key(machine, axis, leaf)
        owner = self._owners.get(ident) if leaf in ("experiment", "frf") else None
        selector = key if owner is None else f"{key}?lease={owner}"
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        with self._cond:
            if ident not in self._alive:
                raise AxisNotFound(
                    f"{machine}/{axis} at {self.where}: no node is up (no liveliness token)"
                )
            self._pending.setdefault(ident, set()).add(inbox)
        try:
            handler = zenoh.handlers.Callback(inbox.put, lambda: inbox.put(_DONE))
            self.session.get(selector, handler, payload=payload, timeout=timeout)
            # the zenoh timeout normally ends the query first; this bounds a lost finalisation
            deadline = time.monotonic() + timeout + 1.0
            while True:
                remaining = deadline - time.monotonic()
                try:
                    item = inbox.get(timeout=max(remaining, 0.0))
                except queue.Empty:
                    raise AxisTimeout(f"{key}: no answer within {timeout:.3g} s") from None
                if item is _LOST:
                    raise AxisLost(
                        f"{machine}/{axis} at {self.where}: node went away during {leaf}"
                    )
                if item is _DONE:
                    # a lost link ends the query and deletes the token, in either order
                    if self._lost_soon(ident, inbox):
                        raise AxisLost(
                            f"{machine}/{axis} at {self.where}: node went away during {leaf}"
                        )
                    raise AxisNotFound(f"{key}: no queryable answered")
                return self._reply_bytes(key, item, timeout)
        finally:
            with self._cond:
                self._pending.get(ident, set()).discard(inbox)

    def _lost_soon(self, ident: AxisId, inbox: queue.SimpleQueue, grace_s: float = 0.5) -> bool:
        """True if the axis's token is gone now or goes within ``grace_s`` s."""
        with self._cond:
            if ident not in self._alive:
                return True
        try:
            return inbox.get(timeout=grace_s) is _LOST
        except queue.Empty:
            return False

    @staticmethod
    def _reply_bytes(key: str, reply: zenoh.Reply, timeout: float) -> bytes:
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        raw = reply.err.payload.to_bytes()
        try:
            err = decode(raw, ErrorReply)
        except MessageError:
            text = raw.decode("utf-8", "replace")
            if "timeout" in text.lower():
                raise AxisTimeout(f"{key}: no answer within {timeout:.3g} s") from None
            raise HalError(f"{key}: error reply {text!r}") from None
        if err.code == "bad_request":
            raise ExperimentRejected(err.field, err.reason)
        if err.code == "offline":
            # the request did not run to its end: ask again once the axis is back
            raise AxisLost(f"{key}: axis offline: {err.reason}")
        raise HalError(f"{key}: {err.code} ({err.field}): {err.reason}")

    # ---------------------------------------------------------------- calls
    def info(self, machine: str, axis: str, timeout: float = 2.0) -> AxisInfo:
        """Capabilities of one axis."""
        self._await(machine, axis, timeout)
        return decode(self._query(machine, axis, "info", None, timeout), AxisInfo)

    def run_experiment(
        self,
        machine: str,
        axis: str,
        req: ExperimentRequest,
        timeout: float = 30.0,
        retries: int = 1,
        raise_on_trip: bool = True,
    ) -> ExperimentResult:
        """Run ``req``; retried up to ``retries`` times on timeout with the same experiment id.

        Raises :class:`ExperimentRejected`, :class:`ExperimentTripped` (unless
        ``raise_on_trip=False``), :class:`AxisTimeout`, :class:`AxisLost`, :class:`AxisNotFound`.
        """
        return self._call(machine, axis, "experiment", req, ExperimentResult, timeout, retries,
                          raise_on_trip)  # fmt: skip

    def measure_frf(
        self,
        machine: str,
        axis: str,
        req: FrfRequest,
        timeout: float = 60.0,
        retries: int = 1,
    ) -> FrfResult:
        """Measure the plant FRF; same error contract as :meth:`run_experiment`."""
        return self._call(machine, axis, "frf", req, FrfResult, timeout, retries, True)

    def abort(self, machine: str, axis: str, experiment_id: str | None = None,
              timeout: float = 2.0) -> bool:  # fmt: skip
        """Stop the running experiment (only if it is ``experiment_id``, when given)."""
        frame = encode(AbortRequest(experiment_id=experiment_id))
        return decode(self._query(machine, axis, "abort", frame, timeout), AbortReply).aborted

    def lease(self, machine: str, axis: str, req: LeaseRequest, timeout: float = 2.0) -> LeaseReply:
        """Acquire, renew or release the axis's lease (:mod:`hal.lease`); the node's answer.
        While this client holds it, its experiment and FRF requests on the axis name it."""
        keys.check_name("owner", req.owner)  # it travels in the selector
        self._await(machine, axis, timeout)
        reply = decode(self._query(machine, axis, "lease", encode(req), timeout), LeaseReply)
        with self._cond:
            if req.op == "acquire" and reply.granted:
                self._owners[(machine, axis)] = req.owner
            elif req.op == "release" and self._owners.get((machine, axis)) == req.owner:
                del self._owners[(machine, axis)]
        return reply

    def _await(self, machine: str, axis: str, timeout: float) -> None:
        if not self.wait_for_axis(machine, axis, min(timeout, 5.0)):
            raise AxisNotFound(
                f"{machine}/{axis} at {self.where}: no node is up (no liveliness token)"
            )

    def _call(
        self, machine, axis, leaf, req, result_type: type[M], timeout, retries, raise_on_trip
    ):
        if retries < 0:
            raise ValueError("retries: must be >= 0")
        self._await(machine, axis, timeout)
        frame = encode(req)
        for attempt in range(retries + 1):
            try:
                raw = self._query(machine, axis, leaf, frame, timeout)
                break
            except AxisTimeout:
                if attempt == retries:
                    self._abort_quietly(machine, axis, req.experiment_id)
                    raise
        result = decode(raw, result_type)
        if result.experiment_id != req.experiment_id:
            raise HalError(
                f"answer for {result.experiment_id!r}, asked {req.experiment_id!r}", result
            )
        if result.status == "rejected":
            raise ExperimentRejected(result.field, result.reason, result)
        if result.status == "tripped" and raise_on_trip:
            raise ExperimentTripped(f"{req.experiment_id}: tripped: {result.reason}", result)
        if result.status == "error":
            raise HalError(f"{req.experiment_id}: {result.reason}", result)
        return result

    def _abort_quietly(self, machine: str, axis: str, experiment_id: str) -> None:
        try:
            self.abort(machine, axis, experiment_id, timeout=1.0)
        except HalError:
            pass

    # ---------------------------------------------------------------- asyncio
    async def _in_executor(self, fn, *args, **kwargs):
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(None, functools.partial(fn, *args, **kwargs))

    async def ainfo(self, machine: str, axis: str, timeout: float = 2.0) -> AxisInfo:
        return await self._in_executor(self.info, machine, axis, timeout)

    async def arun_experiment(self, machine: str, axis: str, req: ExperimentRequest,
                              **kwargs) -> ExperimentResult:  # fmt: skip
        return await self._in_executor(self.run_experiment, machine, axis, req, **kwargs)

    async def ameasure_frf(self, machine: str, axis: str, req: FrfRequest,
                           **kwargs) -> FrfResult:  # fmt: skip
        return await self._in_executor(self.measure_frf, machine, axis, req, **kwargs)
