"""The FastAPI app of the tuning service: ``create_app(settings)``.

The lifespan owns the process's one Zenoh session (a :class:`~hal.client.HalClient`) and the job
manager whose worker threads run the jobs (BackgroundTasks has no status or cancellation); both
are closed when the app stops, since a process with a declared Zenoh subscriber otherwise hangs
at exit. Serve it with one uvicorn worker: each worker would get its own session and job registry.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import Depends, FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles
from swagger_ui_bundle import swagger_ui_path

from hal.client import HalClient
from services.api import routes_axes, routes_dashboard, routes_fleets, routes_health, routes_jobs
from services.api.auth import require_same_origin, require_token
from services.api.errors import validation_handler
from services.api.settings import ApiSettings
from services.api.state import ServiceState

STATIC_DIR = Path(__file__).with_name("static")


def open_job_manager(settings: ApiSettings, hal: HalClient):
    """The job manager over ``hal`` with its store and logs under ``settings.runs_dir``."""
    from services.api.connector import SharedHalConnector
    from services.jobs.manager import JobManager
    from services.jobs.store import open_store
    from services.jobs.worker import WorkerSession

    where = ", ".join(settings.connect) or "the service's Zenoh session"
    connector = SharedHalConnector(hal, timeout_s=settings.hal_timeout_s, endpoint=where)
    store = open_store(settings.store or settings.runs_dir / "jobs.sqlite")
    # each job in a worker process with a session of its own to the same endpoints, so the
    # HTTP server and the job do not share a GIL (services.jobs.worker)
    session = WorkerSession(
        connect=tuple(settings.connect), mode=settings.zenoh_mode, lease_ms=settings.lease_ms,
        tls=settings.tls, timeout_s=settings.hal_timeout_s, endpoint=where,
    )  # fmt: skip
    return JobManager(
        runs_dir=settings.runs_dir, connector=connector, max_live_jobs=settings.max_live_jobs,
        store=store, instance_id=settings.instance,
        worker_session=session if _workers_possible(settings) else None,
    )  # fmt: skip


def _workers_possible(settings: ApiSettings) -> bool:
    """Whether jobs run in worker processes: asked for, and the worker's own session can reach
    the nodes (it connects to ``connect``; nodes that connected to our ``listen`` it cannot)."""
    return settings.job_workers == "process" and bool(settings.connect) and not settings.listen


def open_fleet_manager(settings: ApiSettings, hal: HalClient, jobs):
    """The fleet scheduler of this instance (:mod:`services.fleet.manager`)."""
    from services.fleet.manager import FleetManager

    endpoint = settings.connect[0] if settings.connect else "tcp/127.0.0.1:7447"
    return FleetManager(jobs, live_machines=lambda: [m for m, _ in hal.axes()],
                        endpoint=endpoint, capacity=settings.max_live_jobs,
                        stale_s=settings.stale_s)  # fmt: skip


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: ApiSettings = app.state.settings
    hal = HalClient(list(settings.connect), list(settings.listen), settings.lease_ms,
                    tls=settings.tls, mode=settings.zenoh_mode,
                    router_wait_s=settings.router_wait_s)  # fmt: skip
    try:
        jobs = open_job_manager(settings, hal)
        fleets = open_fleet_manager(settings, hal, jobs)
        try:
            app.state.service = ServiceState(settings=settings, hal=hal, jobs=jobs)
            app.state.fleets = fleets
            yield
        finally:
            fleets.close()
            jobs.close()
    finally:
        hal.close()


def create_app(settings: ApiSettings | None = None) -> FastAPI:
    """The app for ``settings`` (defaults: no endpoints, ``runs/``, token from the environment).

    Every route except ``/health``, the dashboard's static files and the API docs needs the
    bearer token when one is configured; those carry no machine or job data.
    """
    app = FastAPI(
        title="Settle tuning service",
        summary="Machine-in-the-loop controller tuning for motion stages",
        version="1",
        lifespan=_lifespan,
        docs_url=None,  # served below from the local swagger-ui-bundle: line PCs are offline
        redoc_url=None,  # ReDoc would load from a CDN; /docs covers the same schema offline
        max_body_size=(settings or ApiSettings()).max_body_bytes,
    )
    app.state.settings = settings = settings or ApiSettings()
    app.add_exception_handler(RequestValidationError, validation_handler)
    protected = [Depends(require_token), Depends(require_same_origin)]
    app.include_router(routes_health.router)
    app.include_router(routes_axes.router, dependencies=protected)
    # before routes_jobs: its /jobs/{job_id} would take /jobs/search
    app.include_router(routes_dashboard.router, dependencies=protected)
    app.include_router(routes_jobs.router, dependencies=protected)
    app.include_router(routes_fleets.router, dependencies=protected)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    app.mount("/docs-assets", StaticFiles(directory=swagger_ui_path), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - API docs",
            swagger_js_url="/docs-assets/swagger-ui-bundle.js",
            swagger_css_url="/docs-assets/swagger-ui.css",
            swagger_favicon_url="/docs-assets/favicon-32x32.png",
        )

    @app.get("/", include_in_schema=False)
    def dashboard() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    if settings.token is None:
        app.openapi = lambda: _without_auth(FastAPI.openapi(app))  # type: ignore[method-assign]
    return app


def _without_auth(schema: dict) -> dict:
    """The schema of a service without a token: no route requires the bearer scheme."""
    for path in schema.get("paths", {}).values():
        for op in path.values():
            if isinstance(op, dict):
                op.pop("security", None)
    schemes = schema.get("components", {}).get("securitySchemes")
    if schemes is not None:
        schemes.pop("HTTPBearer", None)
        if not schemes:
            schema["components"].pop("securitySchemes")
    return schema
