"""The FastAPI app: routers under /api, the console at /, one RunManager and one worker link per app."""

from __future__ import annotations

import asyncio
import logging
import os
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from backend import auth
from backend.api.finite_json import FiniteJSON
from backend.api.routes import (
    calibrations,
    contract,
    cycles,
    estop,
    health,
    live,
    parameter_sets,
    runs,
    scenarios,
    schedules,
    signals,
    tokens,
)
from backend.db import Database
from backend.schemas import ERRORS
from backend.services import live as live_service
from backend.services.calibration import CalibrationManager
from backend.services.catalog import BodyError, NotFound
from backend.services.live import LiveHub
from backend.services.runs import Conflict, InsufficientStorage, RunManager, software_version
from backend.services.worker_link import WorkerLink, WorkerUnavailable
from backend.settings import Settings

FRONTEND = Path(__file__).resolve().parent.parent / "frontend"
MAX_BODY_BYTES = 20_000_000  # above any scenario or cycle upload; a bigger body is refused before it is read
log = logging.getLogger("til.backend")


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        settings.runs_dir.mkdir(parents=True, exist_ok=True)
        db = Database(settings.database)
        with db.sessions() as s:
            made = auth.bootstrap_admin(s, settings.data_dir)
        if made is not None:
            print(f"til serve: admin token written to {made.resolve()} (mode 0600)", flush=True)
        auth.ticket_key(settings.data_dir)  # the download tickets' secret, made (0600) on the first start
        # applied calibrations live in DATA, over maps/params (rt_worker/paramset.py); the spawned worker inherits it
        os.environ["TIL_PARAMS_OVERLAY"] = str((settings.data_dir / "params").resolve())
        hub = LiveHub(asyncio.get_running_loop())
        rerun_server = None
        if settings.rerun_live:
            from backend.services.rerun_sink import RerunServer

            rerun_server = RerunServer(port=settings.rerun_port)
            print(f"til serve: rerun viewer at {rerun_server.viewer_url}", flush=True)

        def link(on_trace, on_lost):
            return WorkerLink(command_address=settings.worker_command_address,
                              trace_address=settings.worker_trace_address, watchdog_s=settings.worker_watchdog_s,
                              heartbeat_s=settings.heartbeat_s, lost_after_s=settings.worker_lost_after_s,
                              log_path=settings.data_dir / "worker.log", keys_dir=settings.keys_dir,
                              on_trace=on_trace, on_lost=on_lost)

        manager = RunManager(db, settings.runs_dir, hub, link, settings.load_timeout_s, settings.archive_rates_hz,
                             rerun_server.url if rerun_server else None, settings.min_free_disk_bytes,
                             estop_db=Database(settings.database))
        app.state.settings, app.state.db, app.state.hub, app.state.manager = settings, db, hub, manager
        app.state.calibrations = CalibrationManager(db, settings.calibration_workers, settings.calibration_cluster)
        await asyncio.to_thread(manager.link.start)  # spawning and greeting the worker takes a moment
        try:
            yield
        finally:
            app.state.calibrations.close()
            await asyncio.to_thread(manager.close)
            if rerun_server is not None:
                rerun_server.close()
            db.engine.dispose()
            manager.estop_db.engine.dispose()

    # operationId = the route function's name (start_run, get_run, wait_run, list_runs, ...): what a generated
    # client calls its methods, instead of FastAPI's start_run_api_runs_post; tests/backend keep them unique
    app = FastAPI(title="TiL test cell", version=software_version(), lifespan=lifespan,
                  generate_unique_id_function=lambda route: route.name,
                  description="Transmission-in-the-loop test cell: scenarios, drive cycles, schedules, runs and "
                              "their archives. Every route needs `Authorization: Bearer <token>` except "
                              "/api/health; roles viewer < operator < admin. The live WebSocket (/api/live: "
                              "trace frames, run state, alarms) is described in `x-websocket`.")
    plain_openapi = app.openapi

    def openapi() -> dict:  # FastAPI's document, plus the WebSocket it has no place for
        doc = plain_openapi()   # (FastAPI caches it: the WebSocket part is added once)
        if "x-websocket" not in doc:
            doc["x-websocket"] = live_service.describe()
        return doc

    app.openapi = openapi

    # added first, so it runs inside limit_body: a body too long by its length is refused before it is read
    app.add_middleware(FiniteJSON, max_bytes=MAX_BODY_BYTES)

    @app.middleware("http")
    async def limit_body(request: Request, call_next):
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_BODY_BYTES):
            return JSONResponse({"detail": f"request body larger than {MAX_BODY_BYTES} bytes"}, status_code=413)
        return await call_next(request)

    @app.exception_handler(BodyError)
    async def _body_error(_: Request, e: BodyError):
        return JSONResponse({"detail": e.errors}, status_code=422)

    @app.exception_handler(NotFound)
    async def _not_found(_: Request, e: NotFound):
        return JSONResponse({"detail": str(e)}, status_code=404)

    @app.exception_handler(Conflict)
    async def _conflict(_: Request, e: Conflict):
        return JSONResponse({"detail": str(e)}, status_code=409)

    @app.exception_handler(InsufficientStorage)
    async def _no_space(_: Request, e: InsufficientStorage):
        return JSONResponse({"detail": str(e)}, status_code=507)

    @app.exception_handler(WorkerUnavailable)
    async def _no_worker(_: Request, e: WorkerUnavailable):
        return JSONResponse({"detail": f"worker unavailable: {e}"}, status_code=503)

    app.include_router(health.router, prefix="/api")
    app.include_router(contract.router, prefix="/api")
    for r in (signals, parameter_sets, cycles, scenarios, schedules, runs, estop, calibrations, tokens, live):
        app.include_router(r.router, prefix="/api", responses=ERRORS)
    app.include_router(tokens.me_router, prefix="/api", responses=ERRORS)
    vendor = FRONTEND / "node_modules"
    if vendor.is_dir():  # npm packages the console uses (uPlot), installed by `npm ci` (the Makefile does it)
        app.mount("/vendor", StaticFiles(directory=vendor), name="vendor")
    if FRONTEND.is_dir():
        app.mount("/", StaticFiles(directory=FRONTEND, html=True), name="frontend")
    return app
