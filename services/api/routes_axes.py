"""``/axes``: the live axes (liveliness), one axis's capabilities, an FRF measurement."""

from __future__ import annotations

import uuid

import numpy as np
from fastapi import APIRouter, HTTPException, status

from hal.client import (
    AxisLost,
    AxisNotFound,
    AxisTimeout,
    ExperimentRejected,
    ExperimentTripped,
    HalError,
)
from hal.lease import LeaseRequest, busy_message
from hal.messages import AxisInfo, FrfRequest, FrfResult
from optimizer.identification import identification_request as job_identification_request
from services.api.json_body import FiniteJsonRoute
from services.api.models import AxisOut, FrfIn, FrfOut, float_list
from services.api.state import ServiceState, State

router = APIRouter(prefix="/axes", tags=["axes"], route_class=FiniteJsonRoute)


def require_alive(state: ServiceState, machine: str, axis: str) -> None:
    if (machine, axis) not in state.hal.axes():
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, f"axis {machine}/{axis}: no node is up (no liveliness token)"
        )


def _hal_failure(exc: HalError) -> HTTPException:
    """Map a HAL failure that is not the caller's fault to 503 (node gone) / 504 (no answer)."""
    if isinstance(exc, AxisNotFound | AxisLost):
        return HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc))
    if isinstance(exc, AxisTimeout):
        return HTTPException(status.HTTP_504_GATEWAY_TIMEOUT, str(exc))
    return HTTPException(status.HTTP_502_BAD_GATEWAY, str(exc))


@router.get("", response_model=list[AxisOut], summary="axes whose HAL node is up now")
def list_axes(state: State) -> list[AxisOut]:
    out = []
    for machine, axis in sorted(state.hal.axes()):
        job_id = state.job_on_axis(machine, axis)
        busy = job_id is not None or state.measuring(machine, axis)
        out.append(AxisOut(machine=machine, axis=axis, busy=busy, job_id=job_id))
    return out


@router.get("/{machine}/{axis}", response_model=AxisInfo, summary="capabilities of one axis")
def axis_info(machine: str, axis: str, state: State) -> AxisInfo:
    require_alive(state, machine, axis)
    try:
        return state.hal.info(machine, axis, timeout=2.0)
    except HalError as exc:
        raise _hal_failure(exc) from None


def identification_request(body: FrfIn, fs_hz: float, experiment_id: str) -> FrfRequest:
    """The HAL FRF request of ``body`` (the jobs' identification experiment, every knob open)."""
    try:
        return job_identification_request(
            experiment_id, fs_hz, body.f_min_hz, body.f_max_hz, body.n_lines, body.rms_n,
            body.seed, body.id_mass_guess_kg, body.id_crossover_hz, body.grid,
            body.period_samples, body.periods, body.transient_periods, body.max_abs_e_m,
        )  # fmt: skip
    except ValueError as exc:
        field, _, reason = str(exc).partition(": ")
        raise HTTPException(
            422, [{"loc": ["body", field], "msg": reason, "type": "value_error"}]
        ) from None


def frf_out(res: FrfResult) -> FrfOut:
    p = np.asarray(res.response, complex)
    with np.errstate(divide="ignore"):
        mag_db = 20.0 * np.log10(np.abs(p))
    return FrfOut(
        experiment_id=res.experiment_id, status=res.status, reason=res.reason,
        frequencies_hz=float_list(res.frequencies_hz), re=float_list(p.real),
        im=float_list(p.imag), magnitude_db=float_list(mag_db),
        phase_deg=float_list(np.degrees(np.unwrap(np.angle(p)))) if p.size else [],
        coherence=float_list(res.coherence), variance=float_list(res.variance),
        meta=dict(res.meta),
    )  # fmt: skip


@router.post(
    "/{machine}/{axis}/frf",
    response_model=FrfOut,
    summary="measure the plant FRF (multisine at the plant input, identification PID in the loop)",
    responses={404: {"description": "unknown axis"}, 409: {"description": "axis busy"}},
)
def measure_frf(machine: str, axis: str, state: State, body: FrfIn | None = None) -> FrfOut:
    body = body or FrfIn()
    require_alive(state, machine, axis)
    job_id = state.job_on_axis(machine, axis)
    if job_id is not None:
        raise HTTPException(status.HTTP_409_CONFLICT, f"axis {machine}/{axis} busy: job {job_id}")
    if not state.claim_axis(machine, axis):
        raise HTTPException(
            status.HTTP_409_CONFLICT, f"axis {machine}/{axis} busy: an FRF measurement is running"
        )
    eid = f"api-frf-{uuid.uuid4().hex[:12]}"
    try:
        # the axis's lease, so no job of another process or host runs on it meanwhile
        ttl = body.timeout_s + 10.0
        lease = state.hal.lease(machine, axis, LeaseRequest(op="acquire", owner=eid, ttl_s=ttl))
        if not lease.granted:
            raise HTTPException(status.HTTP_409_CONFLICT, busy_message(machine, axis, lease))
        info = state.hal.info(machine, axis, timeout=2.0)
        req = identification_request(body, info.fs_hz, eid)
        res = state.hal.measure_frf(machine, axis, req, timeout=body.timeout_s, retries=0)
    except ExperimentRejected as exc:
        raise HTTPException(
            422,
            [{"loc": ["body", *exc.field.split(".")], "msg": exc.reason, "type": "rejected"}],
        ) from None
    except ExperimentTripped as exc:
        res = exc.result
    except HalError as exc:
        raise _hal_failure(exc) from None
    finally:
        _release(state, machine, axis, eid)
        state.release_axis(machine, axis)
    return frf_out(res)


def _release(state: ServiceState, machine: str, axis: str, owner: str) -> None:
    try:
        state.hal.lease(machine, axis, LeaseRequest(op="release", owner=owner))
    except HalError:  # the node is gone: the lease went with it
        pass
