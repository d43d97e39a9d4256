from fastapi import APIRouter, HTTPException, Request
from sqlalchemy import select

from backend.api.deps import DB, Admin, Operator, Viewer
from backend.db import CalibrationRow
from backend.schemas import CalibrationIn, CalibrationOut
from backend.services import catalog
from rt_worker import paramset

router = APIRouter(prefix="/calibrations", tags=["calibrations"])


def _out(row: CalibrationRow) -> CalibrationOut:
    return CalibrationOut(id=row.id, kind=row.kind, request=row.request, state=row.state, progress=row.progress,
                          error=row.error, result=row.result, applied=row.applied_at is not None,
                          applied_at=row.applied_at, applied_by=row.applied_by, created_by=row.created_by,
                          created_at=row.created_at, ended_at=row.ended_at)


def _get(db, job_id: str) -> CalibrationRow:
    row = db.get(CalibrationRow, job_id)
    if row is None:
        raise HTTPException(404, f"no calibration '{job_id}'")
    return row


@router.post("/torque-cut", response_model=CalibrationOut, status_code=201,
             summary="Start a torque-cut calibration (upshifts x pedals, in batch simulation)",
             description="Answers at once (state queued); poll GET /api/calibrations/{id} for progress and the "
                         "result; POST .../apply (admin) makes its table the one the ECU reads. One calibration "
                         "at a time.")
def start_calibration(item: CalibrationIn, request: Request, who: Operator) -> CalibrationOut:
    if item.parameter_set not in paramset.list_sets():  # a name, never a path
        raise catalog.error(["body", "parameter_set"], f"unknown parameter set '{item.parameter_set}' "
                                                       f"(known: {', '.join(paramset.list_sets())})")
    row = request.app.state.calibrations.start(item.model_dump(), who.name)
    return _out(row)


@router.get("", response_model=list[CalibrationOut], summary="Calibrations, newest first")
def list_calibrations(db: DB, _: Viewer) -> list[CalibrationOut]:
    return [_out(r) for r in db.scalars(select(CalibrationRow).order_by(CalibrationRow.created_at.desc()))]


@router.get("/{job_id}", response_model=CalibrationOut, summary="A calibration: state, progress, result")
def get_calibration(job_id: str, db: DB, _: Viewer) -> CalibrationOut:
    return _out(_get(db, job_id))


@router.post("/{job_id}/cancel", response_model=CalibrationOut, summary="Cancel a running calibration")
def cancel_calibration(job_id: str, db: DB, request: Request, _: Operator) -> CalibrationOut:
    _get(db, job_id)
    request.app.state.calibrations.cancel(job_id)
    db.expire_all()
    return _out(_get(db, job_id))


@router.post("/{job_id}/apply", response_model=CalibrationOut,
             summary="Make a finished calibration's table the one the ECU reads (admin)",
             description="Writes it (atomically) as the overlay DATA/params/<set>/torque_cut.json, which the "
                         "worker reads over maps/params/<set>/; the source tree is never written. Refused (409) "
                         "when the job is not finished, or when the set's table changed since the job ran "
                         "(another calibration applied meanwhile): the result would be stale.",
             responses={409: {"description": "not finished, or stale (the table changed since the job ran)"}})
def apply_calibration(job_id: str, db: DB, request: Request, who: Admin) -> CalibrationOut:
    _get(db, job_id)
    row = request.app.state.calibrations.apply(job_id, who.name)
    return _out(row)
