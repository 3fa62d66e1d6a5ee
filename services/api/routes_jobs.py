"""``/jobs``: create, list, control and inspect tuning jobs (the JobManager's REST face).

Errors: unknown job or experiment → 404, a state conflict (pausing a finished job, resuming one
that is neither paused nor interrupted/failed) → 409, a busy axis (another job — in this process
or any other, on any host — holds its lease) → 409 ``axis M/A is busy: job <id> since <time>``:
jobs do not queue; too many live jobs → 429; an invalid spec → 422 naming the field, also for
an ``frf.file`` outside the service's data directory.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, status
from fastapi.responses import Response, StreamingResponse
from fastapi.sse import EventSourceResponse, ServerSentEvent

from services.api.errors import spec_error_422
from services.api.json_body import FiniteJsonRoute
from services.api.models import ExperimentOut, JobCreated, JobOut, TraceOut
from services.api.routes_axes import require_alive
from services.api.state import State
from services.jobs.errors import AxisUnavailable, JobConflict, JobNotFound, QueueFull
from services.jobs.frf_file import confine_frf_file
from services.jobs.manager import FINAL_STATES
from services.jobs.spec import JobSpec, SpecError
from services.jobs.subscription import Subscription

router = APIRouter(prefix="/jobs", tags=["jobs"], route_class=FiniteJsonRoute)

_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"description": "unknown job"},
    409: {"description": "conflicts with the job's state"},
}


def _not_found(exc: Exception) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, str(exc))


def _job_out(rec: dict[str, Any]) -> JobOut:
    spec = rec.get("spec") or {}
    axis = spec.get("axis") or {}
    progress = rec.get("progress") or {}
    return JobOut(
        id=rec["id"], name=spec.get("name", ""), machine=axis.get("machine", ""),
        axis=axis.get("axis", ""), state=rec["state"], created=rec["created"],
        updated=rec["updated"],
        experiments=int(progress.get("executed", 0)) + int(progress.get("replayed", 0)),
        progress=progress, result=rec.get("result"), error=rec.get("error", ""), spec=spec,
    )  # fmt: skip


def _get(state: State, job_id: str) -> dict[str, Any]:
    try:
        return state.jobs.get(job_id)
    except JobNotFound as exc:
        raise _not_found(exc) from None


async def _known_job(job_id: str, state: State) -> str:
    """Dependency: 404 before a streaming response has sent its 200 (``async``: a store read,
    no thread-pool round trip)."""
    _get(state, job_id)
    return job_id


KnownJob = Annotated[str, Depends(_known_job)]


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=JobCreated,
    summary="start a tuning job (409 while another job holds its axis: jobs do not queue)",
    responses={
        404: {"description": "unknown axis"},
        409: {"description": "axis busy"},
        422: {"description": "invalid spec"},
        429: {"description": "too many live jobs"},
    },  # fmt: skip
)
def create_job(spec: JobSpec, state: State) -> JobCreated:
    try:
        spec = confine_frf_file(spec, state.settings.runs_dir)
    except SpecError as exc:
        raise spec_error_422(exc) from None
    require_alive(state, spec.axis.machine, spec.axis.axis)
    try:
        job_id = state.jobs.create(spec)
    except Exception as exc:
        raise _refused(exc) from None
    rec = state.jobs.get(job_id)
    return JobCreated(
        id=job_id, state=rec["state"], url=f"/jobs/{job_id}", events=f"/jobs/{job_id}/events"
    )


@router.get("", response_model=list[JobOut], summary="every job, oldest first")
def list_jobs(state: State) -> list[JobOut]:
    return [_job_out(r) for r in state.jobs.list()]


@router.get("/{job_id}", response_model=JobOut, responses=_ERRORS, summary="one job")
async def get_job(job_id: str, state: State) -> JobOut:
    # the dashboard's 1 Hz poll: on the event loop (a store read of ~0.2 ms), no thread-pool
    # round trip that would queue for the GIL behind the job thread
    return _job_out(_get(state, job_id))


def _control(state: State, job_id: str, action: str) -> JobOut:
    try:
        getattr(state.jobs, action)(job_id)
    except JobNotFound as exc:
        raise _not_found(exc) from None
    except Exception as exc:
        raise _refused(exc) from None
    return _job_out(_get(state, job_id))


def _refused(exc: Exception) -> Exception:
    """The HTTP answer to the manager refusing a job (create, resume); else ``exc`` itself."""
    if isinstance(exc, JobConflict):  # a state conflict, or AxisBusy
        return HTTPException(status.HTTP_409_CONFLICT, str(exc))
    if isinstance(exc, QueueFull):
        return HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(exc))
    if isinstance(exc, AxisUnavailable):
        return HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc))
    return exc


@router.post("/{job_id}/pause", response_model=JobOut, responses=_ERRORS,
             summary="pause between two experiments")  # fmt: skip
def pause_job(job_id: str, state: State) -> JobOut:
    return _control(state, job_id, "pause")


@router.post("/{job_id}/resume", response_model=JobOut, responses=_ERRORS,
             summary="un-pause, or restart an interrupted/failed job from its log")  # fmt: skip
def resume_job(job_id: str, state: State) -> JobOut:
    return _control(state, job_id, "resume")


@router.post("/{job_id}/cancel", response_model=JobOut, responses=_ERRORS,
             summary="stop the job (aborts the running experiment on the axis)")  # fmt: skip
def cancel_job(job_id: str, state: State) -> JobOut:
    return _control(state, job_id, "cancel")


# a reader gets at most one batch of events per this many seconds (the rest coalesces meanwhile)
SSE_BATCH_S = 0.2


def _sse(event: dict[str, Any]) -> ServerSentEvent:
    return ServerSentEvent(data=event, event=event["kind"], id=str(event.get("seq", "")))


@router.get(
    "/{job_id}/events",
    response_class=EventSourceResponse,
    responses=_ERRORS,
    summary="server-sent events of the job's progress; ends with an `end` event when it is final",
)
async def job_events(job_id: KnownJob, state: State) -> AsyncIterator[ServerSentEvent]:
    """Every ``SSE_BATCH_S`` at most one batch of what is pending: progress events coalesced
    (the latest of each kind, ``data.coalesced`` = how many it stands for), the rest in order;
    ``dropped`` if the reader fell more than a queue behind. Woken by the job thread through
    the loop, so a reader holds no worker thread while it waits."""
    jobs = state.jobs
    loop = asyncio.get_running_loop()
    ready = asyncio.Event()
    try:
        inbox: Subscription | None = jobs.subscribe(
            job_id, on_ready=lambda: loop.call_soon_threadsafe(ready.set)
        )
    except JobConflict:  # known but not running in this process (e.g. interrupted)
        inbox = None
    try:
        # subscribe first, then snapshot: no event falls between the two
        rec = jobs.get(job_id)
        yield ServerSentEvent(data=_job_out(rec).model_dump(exclude={"spec"}), event="snapshot")
        final = inbox is None or rec["state"] in FINAL_STATES
        while not final:
            try:
                await asyncio.wait_for(ready.wait(), state.settings.sse_poll_s)
            except TimeoutError:
                # the final event can only be missed by a job that ended before subscribe
                final = jobs.get(job_id)["state"] in FINAL_STATES and inbox.empty()
                continue
            ready.clear()
            for event in inbox.drain():
                yield _sse(event)
                final = event["kind"] == "state" and event["data"].get("state") in FINAL_STATES
                if final:
                    break
            if not final:
                await asyncio.sleep(SSE_BATCH_S)
        rec = jobs.get(job_id)
        yield ServerSentEvent(data={"job_id": job_id, "state": rec["state"]}, event="end")
    finally:
        if inbox is not None:
            jobs.unsubscribe(job_id, inbox)


@router.get("/{job_id}/experiments", response_model=list[ExperimentOut], responses=_ERRORS,
            summary="the job's logged experiments (no traces)")  # fmt: skip
def list_experiments(job_id: str, state: State) -> list[ExperimentOut]:
    try:
        return [ExperimentOut(**x) for x in state.jobs.experiments(job_id)]
    except JobNotFound as exc:
        raise _not_found(exc) from None


@router.get("/{job_id}/experiments/{experiment_id}", response_model=TraceOut, responses=_ERRORS,
            summary="one experiment's traces")  # fmt: skip
def experiment_trace(job_id: str, experiment_id: str, state: State) -> TraceOut:
    try:
        trace = state.jobs.trace(job_id, experiment_id)
        rec = state.jobs.get(job_id)
    except JobNotFound as exc:
        raise _not_found(exc) from None
    e_b = ((rec.get("spec") or {}).get("task") or {}).get("e_b_m")
    return TraceOut(e_b_m=e_b, **trace)


@router.get(
    "/{job_id}/log",
    response_class=Response,
    responses={**_ERRORS, 200: {"content": {"application/octet-stream": {}}}},
    summary="download the job's MCAP log (readable while the job runs)",
)
def job_log(job_id: str, state: State) -> Response:
    """A finished log as a file; a running job's as the prefix written when the request came
    (taken between two log writes): every complete chunk in it reads back, and the file's
    growth cannot break the Content-Length."""
    try:
        path, size = state.jobs.log_snapshot(job_id)
    except JobNotFound as exc:
        raise _not_found(exc) from None
    if size is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"job {job_id!r}: no log written yet")
    headers = {"Content-Disposition": f'attachment; filename="{job_id}.mcap"'}
    return StreamingResponse(
        _read_prefix(path, size), media_type="application/octet-stream",
        headers={**headers, "Content-Length": str(size)},
    )  # fmt: skip


def _read_prefix(path: Path, size: int, block: int = 1 << 20) -> Iterator[bytes]:
    with open(path, "rb") as f:
        left = size
        while left > 0:
            data = f.read(min(block, left))
            if not data:
                return
            left -= len(data)
            yield data
