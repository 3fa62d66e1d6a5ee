"""Routes the dashboard page reads: a searchable job list, a job's live view fetched
incrementally, its loop analysis and traces with settling instants, and the default spec.

Registered before :mod:`services.api.routes_jobs`, whose ``/jobs/{job_id}`` would otherwise take
``/jobs/search``. Errors: unknown job or experiment → 404; bad query values → 422 naming them.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, HTTPException, Query, status

from optimizer import metrics
from services.api.log_tail import LogTail, TailRegistry
from services.api.loop_data import loop_data
from services.api.models import JobOut, _Out, float_list
from services.api.routes_jobs import _get, _job_out
from services.api.state import State
from services.commands.demo import demo_spec

router = APIRouter(prefix="/jobs", tags=["dashboard"])

_TAILS = TailRegistry()
_404: dict[int | str, dict[str, Any]] = {404: {"description": "unknown job or experiment"}}


class JobPage(_Out):
    """One page of the job list, newest first; ``total`` jobs match the query."""

    total: int
    offset: int
    jobs: list[JobOut]


class LiveOut(_Out):
    """What changed in a job since the caller's ``since`` experiments.

    ``rows``: those from index ``since`` on and the earlier ones changed after ``version`` (their
    ``j_m`` arrived); pass ``next`` and ``version`` back as ``since`` and ``version``.
    ``iterations``: the log's iterations from index ``iterations_start`` to ``iterations_next``
    (pass it back as ``iterations_since``) as ``[experiments, J* (m), tau (samples)]``, only the
    last of each run with the same experiments and tau: a tuner that certifies candidates on the
    FRF logs dozens of iterations per experiment (19 228 for the 800 of the HIGS demo), and J*
    only falls within a run, so its last point is its best. ``tau_steps`` every bisection
    decision so far. ``verdicts``: feasibility checks accepted / rejected, and the HIGS
    certificate's labels. Times in s, errors in m."""

    job: JobOut
    e_b_m: float | None
    version: int
    next: int
    rows: list[dict[str, Any]]
    iterations_start: int
    iterations_next: int
    iterations: list[list[float | None]]
    tau_steps: list[dict[str, Any]]
    verdicts: dict[str, Any]


class TraceView(_Out):
    """An experiment's error and command over time for the plot: ``t`` (s), ``e`` (m), ``u``
    (N); per move the end of motion ``t_m_s`` and the settling instant ``settled_at_s`` (s;
    None: still outside ``±e_b`` at the end of the window)."""

    experiment_id: str
    status: str
    reason: str
    e_b_m: float | None
    t: list[float | None]
    e: list[float | None]
    u: list[float | None]
    t_m_s: list[float]
    settled_at_s: list[float | None]
    settling_s: float | None
    theta: list[float | None] | None
    theta_names: list[str]


def last_of_runs(points: Iterable[list[float | None]]) -> list[list[float | None]]:
    """``[experiments, J*, tau]`` points with each run of equal experiments and tau reduced to
    its last point (what the J* chart draws at that abscissa)."""
    out: list[list[float | None]] = []
    for p in points:
        if out and out[-1][0] == p[0] and out[-1][2] == p[2]:
            out[-1] = p
        else:
            out.append(p)
    return out


def _tail(state: State, job_id: str) -> tuple[dict[str, Any], LogTail]:
    rec = _get(state, job_id)
    return rec, _TAILS.get(job_id, state.jobs.log_path(job_id))


@router.get("/search", response_model=JobPage, summary="the job list: newest first, search, paging")
def search_jobs(
    state: State,
    q: Annotated[str, Query(max_length=200, description="substring of id/name/machine/state")] = "",
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=200)] = 20,
) -> JobPage:  # fmt: skip
    needle = q.strip().lower()
    jobs = [
        r for r in state.jobs.list()
        if not needle or any(
            needle in str(v).lower()
            for v in (r["id"], (r.get("spec") or {}).get("name", ""), r["state"],
                      ((r.get("spec") or {}).get("axis") or {}).get("machine", ""))
        )
    ]  # fmt: skip
    jobs.sort(key=lambda r: r["created"], reverse=True)
    page = [_job_out(r) for r in jobs[offset : offset + limit]]
    for j in page:
        j.spec = {}  # the list needs no spec; the job view fetches it
        j.result = None
    return JobPage(total=len(jobs), offset=offset, jobs=page)


@router.get("/demo-spec", summary="the spec of `settle demo` (task and budget), as JSON")
def default_spec() -> dict[str, Any]:
    return demo_spec().model_dump(mode="json", exclude={"axis": {"endpoint"}})


@router.get("/{job_id}/live", response_model=LiveOut, responses=_404,
            summary="the job's state and what its log gained since `since`")  # fmt: skip
def job_live(
    job_id: str,
    state: State,
    since: Annotated[int, Query(ge=0)] = 0,
    version: Annotated[int, Query(ge=0)] = 0,
    iterations_since: Annotated[int, Query(ge=0)] = 0,
) -> LiveOut:
    rec, tail = _tail(state, job_id)
    new_version, rows = tail.rows_since(since, version)
    all_its = tail.contents.iterations
    n_its = len(all_its)
    its = all_its[iterations_since:n_its]
    steps = [ev.data for ev in tail.contents.events if ev.kind == "tau_step"]
    c = tail.counts
    return LiveOut(
        job=_job_out(rec), e_b_m=tail.e_b_m, version=new_version, next=len(tail.rows), rows=rows,
        iterations_start=iterations_since, iterations_next=max(n_its, iterations_since),
        iterations=last_of_runs(
            [it.counts.get("experiments", 0), float_list([it.best_j_m])[0], it.extra.get("tau")]
            for it in its
        ),
        tau_steps=steps,
        verdicts={"accepted": c.accepted, "rejected": c.rejected, "certificate": c.by_status},
    )  # fmt: skip


@router.get("/{job_id}/loop", responses=_404,
            summary="measured FRF, L = P C, |S| and its bound per controller")  # fmt: skip
def job_loop(job_id: str, state: State) -> dict[str, Any]:
    rec, tail = _tail(state, job_id)
    spec = rec.get("spec") or {}
    margin = float((spec.get("feasibility") or {}).get("modulus_margin_db", 6.02))
    return loop_data(tail, rec.get("result"), margin)


@router.get("/{job_id}/traces/{experiment_id}", response_model=TraceView, responses=_404,
            summary="an experiment's error with the bound and settling instants")  # fmt: skip
def job_trace(job_id: str, experiment_id: str, state: State) -> TraceView:
    _, tail = _tail(state, job_id)
    x = tail.experiment(experiment_id)
    if x is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"experiment_id: no experiment {experiment_id!r} in job {job_id!r}",
        )
    res = x.result
    seg = np.asarray(res.segments, dtype=np.int64).reshape(-1, 3)
    e_b = tail.e_b_m
    t_m = [float(s[1] / res.fs_hz) for s in seg]
    settled_at: list[float | None] = [None] * len(t_m)
    worst = None
    if res.status == "ok" and res.e.size and e_b is not None and seg.size:
        ts = metrics.settling_times(res.e, res.fs_hz, seg, e_b)
        open_moves = set(metrics.unsettled_moves(res.e, seg, e_b).tolist())
        settled_at = [None if i in open_moves else t_m[i] + float(ts[i]) for i in range(len(t_m))]
        worst = None if open_moves else float(np.max(ts))
    t = np.asarray(x.t, dtype=float) if x.t.size else np.arange(res.e.size) / res.fs_hz
    return TraceView(
        experiment_id=experiment_id, status=res.status, reason=res.reason, e_b_m=e_b,
        t=float_list(t), e=float_list(res.e), u=float_list(res.u), t_m_s=t_m,
        settled_at_s=settled_at, settling_s=worst,
        theta=None if x.theta is None else float_list(x.theta), theta_names=list(x.theta_names),
    )  # fmt: skip
