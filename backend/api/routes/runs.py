import asyncio
import contextlib
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Literal
from urllib.parse import parse_qsl, quote, urlencode

from fastapi import APIRouter, Depends, HTTPException, Query
from fastapi.responses import FileResponse, HTMLResponse, Response
from sqlalchemy import select

from backend import auth
from backend.api.deps import DB, CsvQuery, Downloader, Manager, Operator, TicketKey, Viewer, ticket_query
from backend.db import OperatorAction, RunRow
from backend.schemas import (
    ActionOut,
    ErrorOut,
    RunDetail,
    RunIn,
    RunOut,
    RunState,
    RunWaited,
    SetIn,
    StopOut,
    TicketIn,
    TicketOut,
)
from backend.services import catalog, exports, report, rerun_sink
from rt_worker.worker.contract import RUN_ACTIVE as ACTIVE
from rt_worker.worker.contract import RUN_ENDED as ENDED
from rt_worker.worker.contract import SETTABLE

router = APIRouter(tags=["runs"])
MAX_WAIT_S = 600.0  # one wait request at most: below the idle timeouts of common proxies; a client asks again
FILES = {"mcap": ("run.mcap", "application/octet-stream"), "rrd": ("run.rrd", "application/octet-stream"),
         "mf4": ("run.mf4", "application/octet-stream"), "csv": ("run.csv", "text/csv")}


def _downloads(row: RunRow) -> dict[str, str]:
    if row.state in ACTIVE or not (Path(row.archive_dir) / "run.mcap").exists():
        return {}
    return {k: f"/api/runs/{row.id}/{k}" for k in FILES}


def _out(row: RunRow, manager, model=RunOut):
    fields = {k: getattr(row, k) for k in model.model_fields if hasattr(row, k)}
    return model(**{**fields, "live": manager.live_info(row.id), "loading": manager.loading_info(row.id),
                    "downloads": _downloads(row)})


def _get(db, run_id: str) -> RunRow:
    row = db.get(RunRow, run_id)
    if row is None:
        raise HTTPException(404, f"no run '{run_id}'")
    return row


@router.post("/runs", response_model=RunOut, status_code=201, summary="Start a run",
             description="Loads the scenario on the worker and starts it; answers at once with the run's id and "
                         "state 'loading'. GET /api/runs/{id}/wait answers when it ends (or watch WS /api/live); "
                         "once it ended, `summary` has the fields of `til sim --json`. One run at a time: 409 while "
                         "another is active, and while an e-stop is latched.",
             responses={409: {"description": "a run is active, or the e-stop is latched"},
                        503: {"description": "no worker"}, 507: {"description": "not enough free disk"}})
def start_run(item: RunIn, db: DB, manager: Manager, who: Operator) -> RunOut:
    loc = ["body", "scenario"]
    if isinstance(item.scenario, dict):
        name, body = str(item.scenario.get("name", "inline")), item.scenario
    else:
        try:
            name, body, _ = catalog.lookup_scenario(db, item.scenario)
        except catalog.NotFound as e:
            raise catalog.error(loc, str(e)) from None
    resolved = catalog.resolve(db, body, loc)
    sc, sha = catalog.validate(resolved, loc)
    row = manager.create(sc.name, resolved, item.clock, item.duration_s, sha, who.name)
    return _out(row, manager)


@router.get("/runs", response_model=list[RunOut], summary="The run archive, newest first")
def list_runs(db: DB, manager: Manager, _: Viewer,
              scenario: str | None = None, state: RunState | None = None,
              clock: Literal["realtime", "batch"] | None = None, started_by: str | None = None,
              since: datetime | None = None, until: datetime | None = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 100, offset: Annotated[int, Query(ge=0, le=2**62)] = 0):
    q = select(RunRow).order_by(RunRow.created_at.desc())
    for col, value in ((RunRow.scenario_name, scenario), (RunRow.state, state), (RunRow.clock, clock),
                       (RunRow.started_by, started_by)):
        if value is not None:
            q = q.where(col == value)
    if since is not None:
        q = q.where(RunRow.created_at >= since)
    if until is not None:
        q = q.where(RunRow.created_at <= until)
    return [_out(r, manager) for r in db.scalars(q.limit(limit).offset(offset))]


@router.get("/runs/{run_id}", response_model=RunDetail, summary="A run: state, and its summary once it ended")
def get_run(run_id: str, db: DB, manager: Manager, _: Viewer) -> RunDetail:
    return _out(_get(db, run_id), manager, RunDetail)


@router.get("/runs/{run_id}/wait", response_model=RunWaited, summary="Wait for a run to end",
            description="Answers when the run ends, or when `timeout_s` has passed, whichever comes first, with the "
                        "run as GET /api/runs/{id} gives it and `ended` saying which (an ended run answers at once). "
                        f"timeout_s: 0 to {MAX_WAIT_S:g} s; ask again for longer. Woken by the run's state changes, "
                        "not by polling.")
async def wait_run(run_id: str, db: DB, manager: Manager, _: Viewer,
                   timeout_s: Annotated[float, Query(ge=0, le=MAX_WAIT_S, allow_inf_nan=False,
                                                     description=f"seconds to wait at most, 0..{MAX_WAIT_S:g}")] = 30.0,
                   ) -> RunWaited:
    db.close()  # after the caller is known: a waiting request holds no catalog connection
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        change = manager.watch.next_change()  # before the read: a change filed during it still wakes us
        run = await asyncio.to_thread(_read, manager, run_id)
        left = deadline - loop.time()
        if run.state in ENDED or left <= 0:
            return RunWaited(**run.model_dump(), ended=run.state in ENDED)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(change.wait(), left)


def _read(manager, run_id: str) -> RunDetail:
    with manager.db.sessions() as s:
        return _out(_get(s, run_id), manager, RunDetail)


@router.get("/runs/{run_id}/actions", response_model=list[ActionOut], summary="Who did what to the run")
def list_run_actions(run_id: str, db: DB, _: Viewer) -> list[OperatorAction]:
    _get(db, run_id)
    return list(db.scalars(select(OperatorAction).where(OperatorAction.run_id == run_id).order_by(OperatorAction.id)))


@router.post("/runs/{run_id}/stop", response_model=StopOut, summary="Stop a run (controlled safe stop)",
             description="Before the start (loading, ready) it cancels the run: it ends aborted without moving.")
def stop_run(run_id: str, db: DB, manager: Manager, who: Operator) -> StopOut:
    _get(db, run_id)
    return StopOut(**manager.stop(run_id, who.name))


@router.post("/runs/{run_id}/values", response_model=SetIn, summary="Change grade or mu during a run",
             description="Overrides the schedule's value from now on ("
                         + ", ".join(f"{v.name} {v.low:g}..{v.high:g} [{v.unit}]" for v in SETTABLE.values())
                         + "; GET /api/contract lists them).")
def set_run_value(run_id: str, item: SetIn, db: DB, manager: Manager, who: Operator) -> SetIn:
    _get(db, run_id)
    return SetIn(**manager.set_value(run_id, item.name, item.value, who.name))


def _archive(row: RunRow) -> Path:
    """The run's MCAP archive, or the reason there is none (409 while it runs, 404)."""
    if row.state in ACTIVE:
        raise HTTPException(409, f"run {row.id} is {row.state}: its archive is written when it ends")
    mcap = Path(row.archive_dir) / "run.mcap"
    if not mcap.exists():
        raise HTTPException(404, f"run {row.id} has no archive ({row.state}: {row.reason})")
    return mcap


def _archived(run_id: str, db: DB) -> Path:
    path = _archive(_get(db, run_id))  # a dependency: the catalog is read in the thread pool, not on the loop
    # the connection goes back to the pool before the route awaits its export: 48 waiting downloads held the
    # whole pool (15) and every other request timed out after 30 s with a 500
    db.close()
    return path


# before /runs/{run_id}/{kind}, which would take "report" for a file kind (a 422)
# response_class Response (no media type of its own), the page's declared in responses: with HTMLResponse the
# OpenAPI would give the JSON error answers text/html too, and a generated client would parse them as that
@router.get("/runs/{run_id}/report", response_class=Response, summary="The run's report, to read or print",
            description="One self-contained HTML page (inline CSS and SVG plots) that prints to PDF on A4: the run, "
                        "its parameter set (sha256) and software version, summary, validity results, events and "
                        "plots of the main channels from its archive.",
            responses={200: {"content": {"text/html": {"schema": {"type": "string"}}}},
                       404: {"model": ErrorOut, "description": "no such run, or it has no archive"},
                       409: {"model": ErrorOut, "description": "the run is still active"}})
def get_run_report(run_id: str, db: DB, _: Viewer) -> HTMLResponse:
    row = _get(db, run_id)
    mcap = _archive(row)
    db.close()  # the row's fields are loaded: no catalog connection while the archive is read
    return HTMLResponse(report.build(row, mcap))


@router.post("/runs/{run_id}/tickets", response_model=TicketOut, status_code=201,
             summary="A short-lived link to one of the run's files, for a browser download or the rerun viewer",
             description="The URL carries `?ticket=` (signed by the server, good for this file and, for a CSV, "
                         "this rate and these channels, for a few minutes, while your token is valid) instead "
                         "of your token: URLs end up in browser and shell history.")
def create_ticket(run_id: str, item: TicketIn, who: Viewer, key: TicketKey,
                _: Annotated[Path, Depends(_archived)]) -> TicketOut:  # after the token: no run ids for strangers
    csv = exports.csv_request(item.rate_hz, None if item.channels is None else ",".join(item.channels), "body")
    query = ticket_query(item.kind, csv)
    text, t = auth.make_ticket(key, run_id, item.kind, query, who)
    url = f"/api/runs/{quote(run_id)}/{item.kind}?" + urlencode([*parse_qsl(query), ("ticket", text)], safe=",")
    return TicketOut(url=url, kind=item.kind, expires_at=datetime.fromtimestamp(t.expires, UTC))


@router.get("/runs/{run_id}/{kind}", summary="Download the run's MCAP archive, rerun recording, or an MF4/CSV export",
            description="With the bearer token, or a `ticket` from POST /api/runs/{id}/tickets. Exports are made "
                        "on the first request (one file per distinct CSV rate and channel set), in worker "
                        "processes of their own; the request waits for it without holding a thread. CSV: "
                        + exports.RESAMPLING,
            response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}, "text/csv": {}}}, 409: {}})
async def download_run_file(run_id: str, kind: Literal["mcap", "rrd", "mf4", "csv"], csv: CsvQuery, _: Downloader,
                   mcap: Annotated[Path, Depends(_archived)]):  # after the caller: no run ids for strangers
    name, media = FILES[kind]
    path = mcap.with_name(name)
    if kind == "csv":
        path = mcap.with_name(exports.csv_file_name(*csv))
        await _export(exports.POOL.csv(mcap, path, *csv))
    elif kind == "mf4":
        await _export(exports.POOL.mf4(mcap, path))
    elif not path.exists():
        raise HTTPException(404, f"run {run_id} has no {kind} file")
    elif kind == "rrd":   # its compaction after the run (rerun_sink): serve the final file
        await asyncio.to_thread(rerun_sink.wait_final, path)
    return FileResponse(path, media_type=media, filename=f"{run_id}.{kind}")


async def _export(job) -> None:
    """Waits for an export job (exports.ExportPool) without holding a thread; a bad request is a 422."""
    try:
        await asyncio.wrap_future(job)
    except ValueError as e:  # e.g. a channel this archive does not have
        raise catalog.error(["query", "channels"], str(e)) from None
