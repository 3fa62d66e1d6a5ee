"""The axis as a job uses it: :class:`JobAxis`.

Every experiment and FRF measurement of a job goes through here: answered from the resume cache
(a logged result answers only the identical request) or run on the axis between pause/cancel
checkpoints, retried while the axis is away (``waiting_for_axis``, at most
``axis.lost_timeout_s``), and logged (flushed) before anyone counts it; progress and events
follow each experiment.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from hal.messages import (
    AxisInfo,
    ExperimentRequest,
    ExperimentResult,
    FrfRequest,
    FrfResult,
    encode,
)
from optimizer import metrics
from services.jobs.errors import JobCancelled, JobFailed
from services.mcap_log import JobLog

if TYPE_CHECKING:
    from services.jobs.connectors import AxisLink
    from services.jobs.execution import LiveJob
    from services.jobs.manager import JobManager

__all__ = ["JobAxis"]


class JobAxis:
    """One job's guarded access to its axis link (fresh or resumed: ``cache`` maps experiment
    ids to logged ``(request, result)`` / FRF results)."""

    def __init__(
        self, mgr: JobManager, job: LiveJob, link: AxisLink, log: JobLog, cache: dict[str, Any]
    ) -> None:
        self.mgr = mgr
        self.job = job
        self.spec = job.spec
        self.link = link
        self.log = log
        self.cache = cache
        self._last_progress = 0.0
        self._t0 = time.perf_counter()

    def _checkpoint(self) -> None:
        """Between experiments: honour pause (block) and cancel (raise)."""
        job = self.job
        paused = False
        while True:
            with job.cond:
                if job.cancel_requested:
                    raise JobCancelled()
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
                    raise JobFailed(
                        f"axis {axis.machine}/{axis.axis} at {self.link.endpoint} lost during "
                        f"{what} and not back within "
                        f"{axis.lost_timeout_s:g} s: {exc}"
                    ) from None
                while time.monotonic() < deadline:
                    if self.job.cancel_requested:
                        raise JobCancelled() from None
                    if self.link.wait_for(min(0.5, max(deadline - time.monotonic(), 0.0))):
                        break
            except HalError as exc:
                if exc.result is not None:
                    return exc.result
                raise JobFailed(f"{what}: {exc}") from None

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
        ``theta`` the parameters of its controller (None: not a candidate) named ``names``."""
        hit = self.cache.pop(req.experiment_id, None)
        replayed = hit is not None
        if replayed:
            logged_req, result = hit
            if encode(logged_req) != encode(req):
                # the pipeline asked for something else under this id (code or spec changed):
                # a replayed result would be pinned on a controller that never ran
                raise JobFailed(
                    f"resume: logged experiment {req.experiment_id} was a different request; "
                    "the log does not match this job's pipeline"
                )
        else:
            # the first request the log cannot answer ends the replay: what is left in the cache
            # was never asked for again and must not keep the job in replay mode
            self.cache.clear()
            self._checkpoint()
            result = self._run_on_axis(req, lambda: self.link.client.run_experiment(req))
            if self.job.interrupt_requested:
                # the process is stopping: the experiment was aborted at the axis and is
                # neither logged nor counted; a resume asks for it again
                raise JobCancelled()
        settle = self._settling_s(result)
        if not replayed:
            names = None if theta is None else names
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
            raise JobCancelled()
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
