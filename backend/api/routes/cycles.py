import re
from typing import Annotated

from fastapi import APIRouter, File, Form, HTTPException, UploadFile
from sqlalchemy import select

from backend.api.deps import DB, AppSettings, Operator, Viewer
from backend.db import CycleRow
from backend.schemas import CycleOut, CycleSummary
from backend.services import catalog
from rt_worker import cycles

router = APIRouter(prefix="/cycles", tags=["drive cycles"])
NAME = r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$"
TEXT_TYPES = {"text/csv", "text/plain", "application/csv", "application/vnd.ms-excel", "application/octet-stream"}


def _summary(name: str, cyc: cycles.DriveCycle, source: str) -> dict:
    return {"name": name, "source": source, "duration_s": cyc.duration_s, "distance_m": cyc.distance_m,
            "n_samples": int(cyc.time_s.size)}


@router.get("", response_model=list[CycleSummary], summary="Library and imported drive cycles")
def list_cycles(db: DB, _: Viewer) -> list[dict]:
    out = []
    for name in catalog.cycle_names(db):
        cyc, source = catalog.get_cycle(db, name)
        out.append(_summary(name, cyc, source))
    return out


@router.get("/{name}", response_model=CycleOut, summary="A drive cycle with its samples (speed in km/h)")
def get_cycle(name: str, db: DB, _: Viewer) -> dict:
    try:
        cyc, source = catalog.get_cycle(db, name)
    except catalog.NotFound as e:
        raise HTTPException(404, str(e)) from None
    return {**_summary(name, cyc, source), "time_s": cyc.time_s.tolist(), "speed_kmh": (cyc.speed_mps * 3.6).tolist()}


@router.post("", response_model=CycleOut, status_code=201, summary="Import a CSV drive cycle",
             description="CSV with a header naming a time column (time_s, t_s, time) and a speed column "
                         "(speed_kmh, speed_mps, speed_mph, or 'speed' with speed_unit). Time starts at 0 and "
                         "increases; speeds are finite and >= 0. A rejected file names the line and the reason.")
async def import_cycle(db: DB, settings: AppSettings, who: Operator,
                       file: Annotated[UploadFile, File(description="the CSV file")],
                       name: Annotated[str | None, Form(min_length=1, max_length=100, pattern=NAME)] = None,
                       speed_unit: Annotated[str | None, Form(description="km/h, m/s or mph")] = None) -> dict:
    raw = await file.read(settings.max_upload_bytes + 1)
    if len(raw) > settings.max_upload_bytes:
        raise HTTPException(413, f"file: larger than {settings.max_upload_bytes} bytes")
    ctype = (file.content_type or "application/octet-stream").split(";")[0].strip().lower()
    if ctype not in TEXT_TYPES:
        raise HTTPException(415, f"file: a CSV (text/csv) is expected, not {ctype}")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise catalog.error(["body", "file"], f"not UTF-8 text (byte {e.start})") from None
    if "\x00" in text:
        raise catalog.error(["body", "file"], "binary content, not CSV text")
    stem = (file.filename or "").rsplit("/", 1)[-1].rsplit(".", 1)[0]
    cname = name or stem
    if not cname or not _valid_name(cname):
        raise catalog.error(["body", "name"], "give a name (letters, digits, _ . -) or a file name that is one")
    if speed_unit is not None and speed_unit not in cycles.UNITS:
        raise catalog.error(["body", "speed_unit"], f"unknown speed unit (use one of {', '.join(cycles.UNITS)})")
    try:
        cyc = cycles.import_csv(text if "\n" in text else text + "\n", speed_unit=speed_unit, name=cname)
    except cycles.CycleError as e:
        raise catalog.error(["body", "file"], str(e)) from None
    if cname.lower() in cycles.LIBRARY or db.scalar(select(CycleRow.id).where(CycleRow.name == cname)):
        raise HTTPException(409, f"name: a drive cycle '{cname}' exists already")
    row = CycleRow(name=cname, time_s=cyc.time_s.tolist(), speed_kmh=(cyc.speed_mps * 3.6).tolist(),
                   source=f"upload {file.filename or ''}".strip(), created_by=who.name)
    db.add(row)
    db.commit()
    return {**_summary(cname, cyc, "user"), "time_s": row.time_s, "speed_kmh": row.speed_kmh}


def _valid_name(name: str) -> bool:
    return len(name) <= 100 and re.match(NAME, name) is not None


@router.delete("/{name}", status_code=204, summary="Delete an imported cycle (library cycles are read-only)")
def delete_cycle(name: str, db: DB, _: Operator) -> None:
    if name.lower() in cycles.LIBRARY:
        raise HTTPException(403, f"'{name}' is a library cycle: read-only")
    row = db.scalar(select(CycleRow).where(CycleRow.name == name))
    if row is None:
        raise HTTPException(404, f"no imported drive cycle '{name}'")
    db.delete(row)
    db.commit()
