from fastapi import APIRouter, HTTPException
from sqlalchemy import select

from backend.api.deps import DB, Id, Operator, Viewer
from backend.db import ScenarioRow, now
from backend.schemas import ScenarioIn, ScenarioOut, ValidationOut
from backend.services import catalog
from rt_worker import scenario as scenario_mod

router = APIRouter(prefix="/scenarios", tags=["scenarios"])


def _out(row: ScenarioRow) -> ScenarioOut:
    return ScenarioOut(id=row.id, name=row.name, source="user", description=str(row.body.get("description", "")),
                       body=row.body, created_by=row.created_by, updated_at=row.updated_at)


def _checked(db, item: ScenarioIn) -> dict:
    """The body as it will be stored (with its references, not their content), after validating the content;
    the scenario's own name is the resource's name."""
    body = {**item.body.model_dump(mode="json", exclude_unset=True), "name": item.name}
    catalog.validate(catalog.resolve(db, body, ["body", "body"]), ["body", "body"])
    return body


@router.get("", response_model=list[ScenarioOut], summary="The library (read-only) and the stored scenarios")
def list_scenarios(db: DB, _: Viewer) -> list[ScenarioOut]:
    out = []
    for name in scenario_mod.library():
        body = catalog.library_body(name)
        out.append(ScenarioOut(id=None, name=name, source="library", description=body.get("description", ""),
                               body=body))
    out += [_out(r) for r in db.scalars(select(ScenarioRow).order_by(ScenarioRow.id))]
    return out


@router.get("/{ref}", response_model=ScenarioOut, summary="One scenario by catalog id or name")
def get_scenario(ref: str, db: DB, _: Viewer) -> ScenarioOut:
    try:
        name, body, sid = catalog.lookup_scenario(db, ref)
    except catalog.NotFound as e:
        raise HTTPException(404, str(e)) from None
    if sid is not None:
        return _out(db.get(ScenarioRow, sid))
    return ScenarioOut(id=None, name=name, source="library", description=body.get("description", ""), body=body)


@router.post("/validate", response_model=ValidationOut, summary="Validate a scenario without saving it",
             description="Answers 200 with the resolved scenario when it would run, 422 naming the field otherwise.")
def validate_scenario(item: ScenarioIn, db: DB, _: Viewer) -> ValidationOut:
    body = {**item.body.model_dump(mode="json", exclude_unset=True), "name": item.name}
    resolved = catalog.resolve(db, body, ["body", "body"])
    sc, sha = catalog.validate(resolved, ["body", "body"])
    return ValidationOut(valid=True, name=sc.name, parameter_set_sha256=sha, duration_s=sc.duration_s,
                         resolved=resolved)


@router.post("", response_model=ScenarioOut, status_code=201, summary="Store a new scenario")
def create_scenario(item: ScenarioIn, db: DB, who: Operator) -> ScenarioOut:
    if item.name in scenario_mod.library() or db.scalar(select(ScenarioRow.id).where(ScenarioRow.name == item.name)):
        raise HTTPException(409, f"name: a scenario '{item.name}' exists already")
    row = ScenarioRow(name=item.name, body=_checked(db, item), created_by=who.name)
    db.add(row)
    db.commit()
    return _out(row)


@router.put("/{sid}", response_model=ScenarioOut, summary="Replace a stored scenario")
def update_scenario(sid: Id, item: ScenarioIn, db: DB, _: Operator) -> ScenarioOut:
    row = db.get(ScenarioRow, sid)
    if row is None:
        raise HTTPException(404, f"no stored scenario with id {sid}")
    clash = db.scalar(select(ScenarioRow.id).where(ScenarioRow.name == item.name, ScenarioRow.id != sid))
    if clash or item.name in scenario_mod.library():
        raise HTTPException(409, f"name: a scenario '{item.name}' exists already")
    body = _checked(db, item)  # validated before anything changes
    row.name, row.body, row.updated_at = item.name, body, now()
    db.commit()
    return _out(row)


@router.delete("/{sid}", status_code=204, summary="Delete a stored scenario (its runs keep their copy)")
def delete_scenario(sid: Id, db: DB, _: Operator) -> None:
    row = db.get(ScenarioRow, sid)
    if row is None:
        raise HTTPException(404, f"no stored scenario with id {sid}")
    db.delete(row)
    db.commit()
