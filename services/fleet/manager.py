"""Fleets over a job store that several service instances may share.

``FleetManager(jobs)`` runs next to a :class:`~services.jobs.manager.JobManager` (one per
service instance). :meth:`FleetManager.create` writes the fleet record and one ``pending`` job
per machine to the store; every instance's scheduler thread (:meth:`step`, every ``poll_s``)
then

1. picks up orphans: jobs whose instance died (its heartbeat is older than ``stale_s``) or
   stopped — claimed by compare-and-set, so one instance gets each — and resumes them from the
   store and their log (no experiment repeated or lost: :meth:`JobManager.start_stored`);
2. claims ``pending`` jobs of running fleets while it runs fewer than ``capacity`` jobs and the
   fleet fewer than ``max_concurrent`` (over every instance) and starts them; a job whose axis
   is busy or unreachable goes back to ``pending`` (tried again; ``failed`` after
   ``start_timeout_s``);
3. coordinates the fleets it owns (or whose owner died): progress into the fleet record; once
   every job is final, the common design and the report (:mod:`services.fleet.finish`) in a
   thread of its own, then ``done``.

Each instance serves the axes it holds leases for: a job runs where its lease was taken.
Fleet states: ``running`` (jobs), ``finishing`` (common design, report), ``done``, ``failed``.
"""

from __future__ import annotations

import secrets
import threading
import time
from typing import Any

from services.fleet.spec import FleetSpec, parse_fleet_spec, select_machines
from services.jobs.errors import AxisUnavailable, JobConflict, JobNotFound, QueueFull
from services.jobs.store import PENDING, json_safe

__all__ = ["FleetManager", "FleetNotFound", "new_fleet_id", "FINAL_JOB_STATES"]

FINAL_JOB_STATES = frozenset({"done", "failed", "cancelled"})


class FleetNotFound(LookupError):
    """No fleet with this id."""


def new_fleet_id() -> str:
    """``fleet-<yyyymmdd-HHMMSS>-<4 hex>`` (valid in job and experiment ids)."""
    return f"fleet-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


class FleetManager:
    """See the module docstring. ``jobs``: this instance's JobManager (its store, connector,
    instance id); ``capacity``: jobs this instance runs at once; ``live_machines()``: the
    machine ids of the axes alive now (for ``select``)."""

    def __init__(
        self,
        jobs: Any,
        live_machines: Any = None,
        endpoint: str = "tcp/127.0.0.1:7447",
        capacity: int = 16,
        poll_s: float = 0.5,
        stale_s: float = 6.0,
        start_timeout_s: float = 60.0,
        start: bool = True,
    ) -> None:
        self.jobs = jobs
        self.store = jobs.store
        self.instance = jobs.instance
        self.live_machines = live_machines or (lambda: [])
        self.endpoint = endpoint
        self.capacity = int(capacity)
        self.poll_s = float(poll_s)
        self.stale_s = float(stale_s)
        self.start_timeout_s = float(start_timeout_s)
        self._failing: dict[str, float] = {}
        self._finishing: dict[str, threading.Thread] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if start:
            self._thread = threading.Thread(target=self._loop, name="fleet-scheduler", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ public API
    def create(self, spec: FleetSpec | dict, fleet_id: str | None = None) -> str:
        """Write the fleet and its pending jobs; the fleet id. SpecError for a bad spec,
        ValueError naming ``select`` when it matches no live axis."""
        if not isinstance(spec, FleetSpec):
            spec = parse_fleet_spec(spec)
        machines = spec.machines
        if machines is None:
            machines = select_machines(spec.select or "", list(self.live_machines()))
            if not machines:
                raise ValueError(f"select: {spec.select!r} matches no live axis")
        fleet_id = fleet_id or new_fleet_id()
        endpoint = spec.routers[0] if spec.routers else self.endpoint
        # the machines as resolved now (a re-read spec names them; ``selected_by`` says how)
        record = {**spec.model_dump(mode="json"), "machines": machines, "select": None,
                  "selected_by": spec.select}  # fmt: skip
        self.store.add_fleet(fleet_id, record, owner=self.instance)
        for m in machines:
            job_id = f"{fleet_id}-{m}"
            job = spec.job_spec(m, endpoint)
            log = self.jobs.runs_dir / job_id / "job.mcap"
            self.store.add(job_id, job.model_dump(mode="json"), str(log), state=PENDING,
                           fleet=fleet_id)  # fmt: skip
        self.store.update_fleet(fleet_id, progress=self._progress(fleet_id, "jobs"))
        return fleet_id

    def get(self, fleet_id: str) -> dict[str, Any]:
        rec = self.store.get_fleet(fleet_id)
        if rec is None:
            raise FleetNotFound(f"fleet_id: no fleet {fleet_id!r}")
        out = rec.to_dict()
        out["jobs"] = [
            {"id": j.id, "machine": (j.spec.get("axis") or {}).get("machine"), "state": j.state,
             "owner": j.owner, "experiments": j.progress.get("experiments", 0),
             "best_settling_ms": j.progress.get("best_settling_ms"), "error": j.error}
            for j in self.store.fleet_jobs(fleet_id)
        ]  # fmt: skip
        return json_safe(out)

    def list(self) -> list[dict[str, Any]]:
        """Every fleet, newest first, without its job rows."""
        return [r.to_dict() for r in reversed(self.store.list_fleets())]

    def wait(self, fleet_id: str, timeout_s: float | None = None) -> str:
        """Block until the fleet is ``done`` or ``failed`` (or the timeout); its state."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            state = self.get(fleet_id)["state"]
            if state in ("done", "failed"):
                return state
            if deadline is not None and time.monotonic() >= deadline:
                return state
            time.sleep(0.2)

    def close(self) -> None:
        """Stop the scheduler (the JobManager interrupts the jobs when it closes)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
        for t in list(self._finishing.values()):
            t.join(1)

    # ------------------------------------------------------------------ scheduler
    def _loop(self) -> None:
        while not self._stop.wait(self.poll_s):
            try:
                self.step()
            except Exception as exc:  # the store is away, say: the next step tries again
                print(f"settle fleet scheduler: {type(exc).__name__}: {exc}", flush=True)

    def step(self) -> None:
        """One round of the scheduler (module docstring)."""
        self._adopt_orphans()
        fleets = [f for f in self.store.list_fleets() if f.state in ("running", "finishing")]
        for f in fleets:
            if f.state == "running":
                self._claim_pending(f.id, int(f.spec.get("max_concurrent", 4)))
        alive = set(self.store.instances(self.stale_s))
        for f in fleets:
            if f.owner != self.instance and f.owner in alive:
                continue
            if f.owner != self.instance and not self.store.claim_fleet(
                f.id, self.instance, f.owner
            ):
                continue
            self._coordinate(f.id, f.state)

    def _adopt_orphans(self) -> None:
        for rec in self.store.orphans(self.stale_s):
            if rec.owner == self.instance and self.jobs.runs_here(rec.id):
                continue  # ours and known here: it ended interrupted by our own close
            if self.store.claim(rec.id, self.instance, rec.owner, rec.state):
                self._start(rec.id, back_to=("queued", ""))

    def _claim_pending(self, fleet_id: str, max_live: int) -> None:
        while self.jobs.live_count() < self.capacity and not self._stop.is_set():
            job_id = self.store.claim_pending(fleet_id, self.instance, max_live)
            if job_id is None or not self._start(job_id, back_to=(PENDING, "")):
                return

    def _start(self, job_id: str, back_to: tuple[str, str]) -> bool:
        """Start a claimed job; on a busy / unreachable axis hand it back (``back_to``: state,
        owner) and False, ``failed`` after ``start_timeout_s`` of trying."""
        try:
            self.jobs.start_stored(job_id)
            self._failing.pop(job_id, None)
            return True
        except (AxisUnavailable, JobConflict, QueueFull) as exc:
            first = self._failing.setdefault(job_id, time.monotonic())
            if time.monotonic() - first > self.start_timeout_s:
                self.store.update(job_id, state="failed", error=f"not started: {exc}", owner="")
            else:
                self.store.update(job_id, state=back_to[0], owner=back_to[1])
            return False
        except (JobNotFound, ValueError) as exc:
            self.store.update(job_id, state="failed", error=f"not started: {exc}", owner="")
            return False

    def _progress(self, fleet_id: str, phase: str) -> dict[str, Any]:
        jobs = self.store.fleet_jobs(fleet_id)
        by_state: dict[str, int] = {}
        for j in jobs:
            by_state[j.state] = by_state.get(j.state, 0) + 1
        return {
            "phase": phase, "jobs": len(jobs), "by_state": by_state,
            "done": sum(by_state.get(s, 0) for s in FINAL_JOB_STATES),
            "experiments": sum(int(j.progress.get("experiments", 0) or 0) for j in jobs),
            "max_experiments": sum(
                int((j.spec.get("budget") or {}).get("max_experiments", 0)) for j in jobs
            ),
            "instances": sorted({j.owner for j in jobs if j.owner}),
        }  # fmt: skip

    def _coordinate(self, fleet_id: str, state: str) -> None:
        t = self._finishing.get(fleet_id)
        if t is not None and t.is_alive():
            return
        progress = self._progress(fleet_id, "jobs" if state == "running" else "common")
        if state == "running" and progress["done"] < progress["jobs"]:
            self.store.update_fleet(fleet_id, progress=progress)
            return
        # every job is final (or a finishing owner died): the common design and the report
        self.store.update_fleet(fleet_id, state="finishing", progress=progress)
        t = threading.Thread(target=self._finish, args=(fleet_id,), name=f"finish-{fleet_id}",
                             daemon=True)  # fmt: skip
        self._finishing[fleet_id] = t
        t.start()

    def _finish(self, fleet_id: str) -> None:
        from services.fleet.finish import finish_fleet

        try:
            report = finish_fleet(self, fleet_id)
        except Exception as exc:
            self.store.update_fleet(fleet_id, state="failed", error=f"{type(exc).__name__}: {exc}")
            return
        progress = self._progress(fleet_id, "done")
        self.store.update_fleet(fleet_id, state="done", report=report, progress=progress)
