from fastapi import APIRouter, HTTPException
from sqlalchemy import select

from backend.api.deps import DB, Id, Operator, Viewer
from backend.db import ScheduleRow, now
from backend.schemas import ScheduleIn, ScheduleOut

router = APIRouter(prefix="/schedules", tags=["schedules"],
                   responses={422: {"description": "the schedule's error, located at its field"}})


def _out(row: ScheduleRow) -> ScheduleOut:
    return ScheduleOut(id=row.id, name=row.name, body=row.body, created_by=row.created_by, updated_at=row.updated_at)


@router.get("", response_model=list[ScheduleOut], summary="Stored split-mu and incline schedules")
def list_schedules(db: DB, _: Viewer) -> list[ScheduleOut]:
    return [_out(r) for r in db.scalars(select(ScheduleRow).order_by(ScheduleRow.id))]


@router.get("/{sid}", response_model=ScheduleOut)
def get_schedule(sid: Id, db: DB, _: Viewer) -> ScheduleOut:
    row = db.get(ScheduleRow, sid)
    if row is None:
        raise HTTPException(404, f"no schedule with id {sid}")
    return _out(row)


@router.post("", response_model=ScheduleOut, status_code=201,
             summary="Store a schedule; a scenario uses it with \"schedules\": \"<name>\"")
def create_schedule(item: ScheduleIn, db: DB, who: Operator) -> ScheduleOut:
    body = item.body.model_dump(mode="json")
    if db.scalar(select(ScheduleRow.id).where(ScheduleRow.name == item.name)):
        raise HTTPException(409, f"name: a schedule '{item.name}' exists already")
    row = ScheduleRow(name=item.name, body=body, created_by=who.name)
    db.add(row)
    db.commit()
    return _out(row)


@router.put("/{sid}", response_model=ScheduleOut, summary="Replace a schedule (scenarios that name it follow)")
def update_schedule(sid: Id, item: ScheduleIn, db: DB, _: Operator) -> ScheduleOut:
    row = db.get(ScheduleRow, sid)
    if row is None:
        raise HTTPException(404, f"no schedule with id {sid}")
    body = item.body.model_dump(mode="json")
    if db.scalar(select(ScheduleRow.id).where(ScheduleRow.name == item.name, ScheduleRow.id != sid)):
        raise HTTPException(409, f"name: a schedule '{item.name}' exists already")
    row.name, row.body, row.updated_at = item.name, body, now()
    db.commit()
    return _out(row)


@router.delete("/{sid}", status_code=204)
def delete_schedule(sid: Id, db: DB, _: Operator) -> None:
    row = db.get(ScheduleRow, sid)
    if row is None:
        raise HTTPException(404, f"no schedule with id {sid}")
    db.delete(row)
    db.commit()
