"""``/fleets``: fleet jobs (:mod:`services.fleet`) — one ordinary job per axis (they are also
under ``/jobs``), a common design and a report.

``POST /fleets`` (a fleet spec; 422 with the field path), ``GET /fleets`` (newest first),
``GET /fleets/{id}`` (record, per-job states, report), ``GET /fleets/{id}/plot`` (the report's
PNG). The fleet runs on every instance sharing the store: each takes pending jobs while it has
room and picks up those of a dead instance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import FileResponse

from services.api.errors import spec_error_422
from services.api.json_body import FiniteJsonRoute
from services.fleet.manager import FleetNotFound
from services.fleet.spec import FleetSpec
from services.jobs.spec import SpecError

router = APIRouter(prefix="/fleets", tags=["fleets"], route_class=FiniteJsonRoute)

_404: dict[int | str, dict[str, Any]] = {404: {"description": "unknown fleet"}}


def _fleets(request: Request) -> Any:
    return request.app.state.fleets


@router.post("", status_code=status.HTTP_201_CREATED)
def create_fleet(spec: FleetSpec, request: Request) -> dict[str, Any]:
    """Create a fleet: its jobs start as instances take them (at most ``max_concurrent``)."""
    try:
        fleet_id = _fleets(request).create(spec)
    except SpecError as exc:
        raise spec_error_422(exc) from None
    except ValueError as exc:  # select matching no live axis
        path, _, why = str(exc).partition(": ")
        detail = [{"loc": ["body", path], "msg": why, "type": "value_error"}]
        raise HTTPException(422, detail) from None
    return {"id": fleet_id}


@router.get("")
def list_fleets(request: Request) -> list[dict[str, Any]]:
    """Every fleet, newest first: id, name, state, progress (no report)."""
    return [
        {"id": f["id"], "name": f["spec"].get("name", ""), "state": f["state"],
         "created": f["created"], "updated": f["updated"], "progress": f["progress"],
         "machines": f["spec"].get("machines") or [], "error": f["error"]}
        for f in _fleets(request).list()
    ]  # fmt: skip


@router.get("/{fleet_id}", responses=_404)
def get_fleet(fleet_id: str, request: Request) -> dict[str, Any]:
    try:
        return _fleets(request).get(fleet_id)
    except FleetNotFound as exc:
        raise HTTPException(404, str(exc)) from None


@router.get("/{fleet_id}/plot", responses={**_404, 200: {"content": {"image/png": {}}}})
def fleet_plot(fleet_id: str, request: Request) -> FileResponse:
    """The report's PNG (404 until the report exists)."""
    rec = get_fleet(fleet_id, request)
    plot = (rec.get("report") or {}).get("plot")
    if not plot or not Path(plot).exists():
        raise HTTPException(404, f"fleet_id: fleet {fleet_id!r} has no report plot yet")
    return FileResponse(plot, media_type="image/png")
