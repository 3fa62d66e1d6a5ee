"""How the optimiser reaches a machine: the :class:`ExperimentClient` protocol and its adapters.

The tuner, the baselines and the headline comparison only ever call ``info()``,
``run_experiment(req)`` and ``measure_frf(req)``; they run unchanged against

- :class:`AxisClient`: an in-process :class:`hal.axis.Axis` (e.g. the sim backend), with the same
  safety interlocks the Zenoh node applies (limits clipped to the hard limits, request checks,
  trace checks);
- :class:`HalAxisClient`: one axis behind :class:`hal.client.HalClient` (Zenoh). ``HalClient``
  itself addresses many axes (``run_experiment(machine, axis, req)``), so this binds one;
- :class:`ReplayingClient`: answers the first requests from a log of earlier results (resume).

Contract: ``run_experiment`` / ``measure_frf`` return a result for every outcome (``ok``,
``tripped``, ``rejected``, ``error``); they raise only when the machine cannot be reached.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from hal.axis import Axis
from hal.guard import AxisGuard, Kind
from hal.messages import (
    AxisInfo,
    ControllerMsg,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
)
from hal.safety import Rejected

__all__ = [
    "ExperimentClient",
    "AxisClient",
    "HalAxisClient",
    "ReplayingClient",
    "ReplayMismatch",
    "to_controller_msg",
]


@runtime_checkable
class ExperimentClient(Protocol):
    """One axis as the optimiser sees it. Called from one thread, one request at a time."""

    def info(self) -> AxisInfo:
        """Capabilities and hard limits of the axis."""

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        """Run one motion experiment; a retry with the same ``experiment_id`` is idempotent."""

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        """Measure the plant FRF ``u -> y`` (m/N)."""


def to_controller_msg(desc: ControllerMsg, ff_gains: np.ndarray | None = None) -> ControllerMsg:
    """A family's controller message, with its feedforward gains replaced when given.

    Families return :class:`ControllerMsg` themselves; what is left here is putting the job's
    feedforward ``ff_gains`` (a1..a5: N/m, N s/m, N s^2/m (= kg), N s^3/m, N s^4/m) on it,
    checked, without touching the family's message.
    """
    if not isinstance(desc, ControllerMsg):
        raise ValueError(f"desc: expected a hal.messages.ControllerMsg, got {type(desc).__name__}")
    if ff_gains is None:
        return desc
    g = np.asarray(ff_gains, float)
    if g.shape != (5,) or not np.all(np.isfinite(g)):
        raise ValueError(f"ff_gains: expected 5 finite gains a1..a5, got {g!r}")
    return desc.model_copy(update={"ff_gains": g})


class AxisClient:
    """An in-process axis behind the same interlocks as :class:`hal.node.AxisNode`
    (:class:`hal.guard.AxisGuard`).

    ``executions`` counts the requests that reached the backend (rejected ones do not).
    A retried ``experiment_id`` is answered from a small cache of the last ``cache_size`` results.
    """

    def __init__(self, axis: Axis, cache_size: int = 8) -> None:
        self.axis = axis
        self.guard = AxisGuard(axis)
        self.executed_ids: list[str] = []
        self._cache: OrderedDict[str, ExperimentResult | FrfResult] = OrderedDict()
        self._cache_size = int(cache_size)

    @property
    def executions(self) -> int:
        return self.guard.executions

    def info(self) -> AxisInfo:
        return self.axis.info()

    def _call(self, kind: Kind, req: ExperimentRequest | FrfRequest) -> Any:
        hit = self._cache.get(req.experiment_id)
        if hit is not None and isinstance(hit, ExperimentResult) == (kind == "experiment"):
            return hit
        before = self.guard.executions
        result = self.guard.execute(kind, req)
        if self.guard.executions != before:
            self.executed_ids.append(req.experiment_id)
        self._cache[result.experiment_id] = result
        while len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return result

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        return self._call("experiment", req)

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        return self._call("frf", req)


class HalAxisClient:
    """One axis ``(machine, axis)`` of a :class:`hal.client.HalClient` (Zenoh).

    Trips and rejections come back as results (``raise_on_trip=False``; a rejection's result is
    taken from the exception), so the tuner sees the same contract as with :class:`AxisClient`.
    """

    def __init__(
        self,
        client: Any,
        machine: str,
        axis: str = "x",
        timeout_s: float = 30.0,
        retries: int = 1,
    ) -> None:
        self.client = client
        self.machine = machine
        self.axis = axis
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)

    def info(self) -> AxisInfo:
        return self.client.info(self.machine, self.axis)

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        from hal.client import ExperimentRejected

        try:
            return self.client.run_experiment(
                self.machine, self.axis, req, timeout=self.timeout_s, retries=self.retries,
                raise_on_trip=False,
            )  # fmt: skip
        except ExperimentRejected as exc:
            if isinstance(exc.result, ExperimentResult):
                return exc.result
            return Rejected(exc.field, exc.reason).as_result(ExperimentResult, req.experiment_id)

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        from hal.client import ExperimentRejected, ExperimentTripped

        try:
            return self.client.measure_frf(
                self.machine, self.axis, req, timeout=self.timeout_s, retries=self.retries
            )
        except (ExperimentRejected, ExperimentTripped) as exc:
            if isinstance(exc.result, FrfResult):
                return exc.result
            return FrfResult(experiment_id=req.experiment_id, status="rejected", reason=str(exc))


class ReplayMismatch(RuntimeError):
    """A replayed log does not match the requests of the resumed run (not the same job)."""


class ReplayingClient:
    """Answers requests from logged results, in order, then hands over to ``live``.

    Resuming a tuner = running a fresh, identically configured tuner against this client: the
    tuner is deterministic, so it asks the logged experiments again in the same order and gets
    the logged answers without touching the machine. A request whose id differs from the next
    logged one raises :class:`ReplayMismatch` instead of silently diverging.
    """

    def __init__(
        self,
        logged: Iterable[ExperimentResult | FrfResult],
        live: ExperimentClient | None = None,
    ) -> None:
        self._log = list(logged)
        self._next = 0
        self.live = live

    @property
    def remaining(self) -> int:
        """Logged results not yet replayed."""
        return len(self._log) - self._next

    def info(self) -> AxisInfo:
        if self.live is None:
            raise ReplayMismatch("info: no live client to ask")
        return self.live.info()

    def _replay(self, experiment_id: str, kind: type) -> Any:
        if self._next < len(self._log):
            item = self._log[self._next]
            if item.experiment_id != experiment_id or not isinstance(item, kind):
                raise ReplayMismatch(
                    f"experiment_id: run asks {experiment_id!r} ({kind.__name__}), log has "
                    f"{item.experiment_id!r} ({type(item).__name__}) at position {self._next}"
                )
            self._next += 1
            return item
        if self.live is None:
            raise ReplayMismatch(f"experiment_id: {experiment_id!r} is past the end of the log")
        return None

    def run_experiment(self, req: ExperimentRequest) -> ExperimentResult:
        hit = self._replay(req.experiment_id, ExperimentResult)
        return hit if hit is not None else self.live.run_experiment(req)  # type: ignore[union-attr]

    def measure_frf(self, req: FrfRequest) -> FrfResult:
        hit = self._replay(req.experiment_id, FrfResult)
        return hit if hit is not None else self.live.measure_frf(req)  # type: ignore[union-attr]
