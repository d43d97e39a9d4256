import hashlib
import os
from datetime import datetime
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import FileResponse
from sqlalchemy import select

from backend.api.deps import DB, Manager, Operator, Viewer
from backend.db import OperatorAction, RunRow
from backend.schemas import ActionOut, RunDetail, RunIn, RunOut, SetIn, StopOut
from backend.services import catalog, exports
from backend.services.runs import ACTIVE

router = APIRouter(tags=["runs"])
FILES = {"mcap": ("run.mcap", "application/octet-stream"), "rrd": ("run.rrd", "application/octet-stream"),
         "mf4": ("run.mf4", "application/octet-stream"), "csv": ("run.csv", "text/csv")}


def _downloads(row: RunRow) -> dict[str, str]:
    if row.state in ACTIVE or not (Path(row.archive_dir) / "run.mcap").exists():
        return {}
    return {k: f"/api/runs/{row.id}/{k}" for k in FILES}


def _out(row: RunRow, manager, model=RunOut):
    fields = {k: getattr(row, k) for k in model.model_fields if hasattr(row, k)}
    return model(**{**fields, "live": manager.live_info(row.id), "downloads": _downloads(row)})


def _get(db, run_id: str) -> RunRow:
    row = db.get(RunRow, run_id)
    if row is None:
        raise HTTPException(404, f"no run '{run_id}'")
    return row


@router.post("/runs", response_model=RunOut, status_code=201, summary="Start a run",
             description="Loads the scenario on the worker and starts it; answers at once with the run's id and "
                         "state 'loading'. Poll GET /api/runs/{id} (or watch WS /api/live) for its state; once it "
                         "ended, `summary` has the fields of `til sim --json`. One run at a time: 409 while "
                         "another is active.",
             responses={409: {"description": "a run is active"}, 503: {"description": "no worker"}})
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
              scenario: str | None = None, state: str | None = None, clock: Literal["realtime", "batch"] | None = None,
              started_by: str | None = None, since: datetime | None = None, until: datetime | None = None,
              limit: Annotated[int, Query(ge=1, le=1000)] = 100, offset: Annotated[int, Query(ge=0)] = 0):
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


@router.get("/runs/{run_id}/actions", response_model=list[ActionOut], summary="Who did what to the run")
def run_actions(run_id: str, db: DB, _: Viewer) -> list[OperatorAction]:
    _get(db, run_id)
    return list(db.scalars(select(OperatorAction).where(OperatorAction.run_id == run_id).order_by(OperatorAction.id)))


@router.post("/runs/{run_id}/stop", response_model=StopOut, summary="Stop a run (controlled safe stop)")
def stop_run(run_id: str, db: DB, manager: Manager, who: Operator) -> StopOut:
    _get(db, run_id)
    return StopOut(**manager.stop(run_id, who.name))


@router.post("/runs/{run_id}/values", response_model=SetIn, summary="Change grade or mu during a run",
             description="Overrides the schedule's value from now on (grade_pct -40..40, mu 0.01..1.5).")
def set_value(run_id: str, item: SetIn, db: DB, manager: Manager, who: Operator) -> SetIn:
    _get(db, run_id)
    return SetIn(**manager.set_value(run_id, item.name, item.value, who.name))


@router.post("/estop", response_model=StopOut, summary="E-stop: torque to zero at once, dynos to rest",
             description="Allowed to every role. With no run in progress the press is answered, effective false.")
def estop(manager: Manager, who: Viewer) -> StopOut:
    return StopOut(**manager.estop(who.name))


@router.get("/runs/{run_id}/{kind}", summary="Download the run's MCAP archive, rerun recording, or an MF4/CSV export",
            response_class=FileResponse,
            responses={200: {"content": {"application/octet-stream": {}, "text/csv": {}}}, 409: {}})
def download(run_id: str, kind: Literal["mcap", "rrd", "mf4", "csv"], db: DB, _: Viewer,
             rate_hz: Annotated[float, Query(gt=0, le=4000, description="CSV rows per second")] = 100.0,
             channels: Annotated[str | None, Query(description="CSV: comma-separated channel names")] = None):
    row = _get(db, run_id)
    if row.state in ACTIVE:
        raise HTTPException(409, f"run {run_id} is {row.state}: its archive is written when it ends")
    folder = Path(row.archive_dir)
    mcap = folder / "run.mcap"
    if not mcap.exists():
        raise HTTPException(404, f"run {run_id} has no archive ({row.state}: {row.reason})")
    name, media = FILES[kind]
    path = folder / name
    if kind == "csv":
        names = [c for c in channels.split(",") if c] if channels else None
        tag = f"{rate_hz:g}" + (f"-{hashlib.sha256(','.join(names).encode()).hexdigest()[:10]}" if names else "")
        path = folder / f"run-{tag}.csv"
        _export(path, lambda tmp: exports.export_csv(mcap, tmp, rate_hz=rate_hz, channels=names))
    elif kind == "mf4":
        _export(path, lambda tmp: exports.export_mf4(mcap, tmp))
    elif not path.exists():
        raise HTTPException(404, f"run {run_id} has no {kind} file")
    return FileResponse(path, media_type=media, filename=f"{run_id}.{kind}")


def _export(path: Path, write) -> None:
    """Exports are made once, on first request, under a temporary name: a failed one leaves nothing."""
    if path.exists():
        return
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")  # the suffix stays: asammdf would add its own
    try:
        write(tmp)
    except BaseException as e:
        tmp.unlink(missing_ok=True)
        if isinstance(e, ValueError):  # e.g. an unknown channel name, a rate that does not divide 4000
            raise catalog.error(["query"], str(e)) from None
        raise
    os.replace(tmp, path)
