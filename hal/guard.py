"""The interlocks around a backend call: what stands between a request and an axis.

Used by the Zenoh node (:mod:`hal.node`) and by in-process clients alike, so a request meets
the same checks whichever way it reaches the axis: requested limits clipped to the hard limits,
requests the axis cannot execute rejected naming the field, the backend call under a watchdog
(abort when it overruns its duration budget), the captured trace checked for trips, and the axis
brought back to its safe state and ACTIVE after a trip or a fault.
"""

from __future__ import annotations

import threading
import time
from typing import Literal

from hal import safety
from hal.axis import Axis, AxisOffline, LifecycleState
from hal.messages import ExperimentRequest, ExperimentResult, FrfRequest, FrfResult
from hal.safety import Rejected

Kind = Literal["experiment", "frf"]


class Watchdog:
    """Calls ``on_expire`` if armed longer than its deadline; one thread for the node's life
    (a ``threading.Timer`` per experiment would start a thread in every experiment's budget)."""

    def __init__(self, on_expire) -> None:
        self._on_expire = on_expire
        self._cond = threading.Condition()
        self._deadline: float | None = None
        self._closed = False
        self.fired = 0
        threading.Thread(target=self._run, name="hal-node-watchdog", daemon=True).start()

    def arm(self, seconds: float) -> None:
        with self._cond:
            self._deadline = time.monotonic() + seconds
            self._cond.notify()

    def disarm(self) -> None:
        with self._cond:
            self._deadline = None

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                if self._deadline is None:
                    self._cond.wait()
                    continue
                remaining = self._deadline - time.monotonic()
                if remaining > 0:
                    self._cond.wait(remaining)
                    continue
                self._deadline = None
                self.fired += 1
                self._on_expire()


class AxisGuard:
    """Runs requests on ``axis`` one at a time behind the interlocks; counts executions.

    watchdog_margin_s: seconds allowed beyond a request's ``max_duration_s`` before the
    watchdog aborts the backend.
    """

    def __init__(self, axis: Axis, watchdog_margin_s: float = 10.0) -> None:
        self.axis = axis
        self.watchdog_margin_s = watchdog_margin_s
        self.executions = 0
        self._watchdog = Watchdog(axis.abort)

    def close(self) -> None:
        self._watchdog.close()

    def execute(
        self, kind: Kind, req: ExperimentRequest | FrfRequest
    ) -> ExperimentResult | FrfResult:
        """Safety checks, the backend call under a watchdog, trace checks, recovery."""
        t0 = time.perf_counter()
        self._ensure_active()
        info = self.axis.info()
        limits = safety.clip_limits(req.limits, info.hard_limits)
        result_type = ExperimentResult if kind == "experiment" else FrfResult
        try:
            if kind == "experiment":
                safety.check_experiment(req, info, limits)
            else:
                safety.check_frf(req, info, limits)
        except Rejected as exc:
            return exc.as_result(
                result_type, req.experiment_id, {"node_s": time.perf_counter() - t0}
            )
        req = req.model_copy(update={"limits": limits})
        self.executions += 1
        budget_s = limits.max_duration_s + self.watchdog_margin_s
        fired_before = self._watchdog.fired
        self._watchdog.arm(budget_s)
        try:
            if kind == "experiment":
                result = safety.check_trace(self.axis.run_experiment(req), limits)
            else:
                result = self.axis.measure_frf(req)
        except Exception as exc:
            self.axis.error(f"{type(exc).__name__}: {exc}")
            self._watchdog.disarm()
            self._ensure_active()
            if self.axis.state is not LifecycleState.ACTIVE:
                # the device is gone, not the experiment wrong: no result; asked again later
                raise AxisOffline(f"{type(exc).__name__}: {exc}") from None
            result = result_type(
                experiment_id=req.experiment_id, status="error",
                reason=f"backend raised {type(exc).__name__}: {exc}",
            )  # fmt: skip
        finally:
            self._watchdog.disarm()
        if self._watchdog.fired != fired_before:
            result = result.model_copy(
                update={"status": "tripped", "reason": f"watchdog: no result within {budget_s} s"}
            )
        if result.status == "tripped":
            self.axis.error(f"tripped: {result.reason}")
        self._ensure_active()
        meta = dict(
            result.meta,
            execution=self.executions,
            node_s=time.perf_counter() - t0,
            limits_e_m=limits.max_abs_e_m,
            limits_u_n=limits.max_abs_u_n,
        )
        return result.model_copy(update={"experiment_id": req.experiment_id, "meta": meta})

    def _ensure_active(self) -> None:
        """Bring the axis back to ACTIVE through its safe state after a trip or fault."""
        if self.axis.state is LifecycleState.ERROR and not self.axis.recover():
            return
        if self.axis.state is LifecycleState.INACTIVE:
            try:
                self.axis.activate()
            except Exception as exc:
                self.axis.error(f"activate: {exc}")
