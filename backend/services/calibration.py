"""Calibration jobs (torque cut): one at a time, in a thread of the backend that drives the batch runner
(rt_worker/calibration: a local process pool, or a Dask cluster). Progress and result go to the catalog; the
ECU table changes only on an explicit apply of a finished job, written atomically by the calibration code,
so a failed or cancelled job never leaves a half-written table.

A result is data: apply writes the overlay DATA/params/<set>/torque_cut.json (rt_worker/paramset.py), never
maps/params/ (source, root-owned in the container): the folder TIL_PARAMS_OVERLAY names, which backend/app.py
sets to DATA/params for itself and its worker. Only when the table the job started from is still the one in
force (its sha256 is recorded when the job starts): else the result is stale, 409."""

from __future__ import annotations

import hashlib
import threading
import time
import uuid

from backend.db import CalibrationRow, Database, now
from backend.services.runs import Conflict, finite
from rt_worker import paramset

ACTIVE = ("queued", "running")
TABLE = "torque_cut"  # the component a torque-cut calibration writes (torque_cut.py's TABLE_NAME, .json)


def table_sha256(param_set: str) -> str:
    """Of the torque-cut file the set reads now: its overlay if it has one, else maps/params/<set>/."""
    return hashlib.sha256(paramset.component_files(param_set)[TABLE].read_bytes()).hexdigest()


class CalibrationManager:
    def __init__(self, db: Database, workers: int | None = None, cluster: str | None = None):
        self.db, self.workers, self.cluster = db, workers, cluster
        self._lock = threading.Lock()
        self._active: tuple[str, threading.Event] | None = None

    def start(self, request: dict, user: str) -> CalibrationRow:
        with self._lock:
            if self._active is not None:
                raise Conflict(f"calibration {self._active[0]} is still running: one at a time (cancel it first)")
            job_id = time.strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]
            row = CalibrationRow(id=job_id, request=request, state="queued", progress={"done": 0, "total": 0},
                                 created_by=user)
            with self.db.sessions() as s:
                s.add(row)
                s.commit()
            cancel = threading.Event()
            self._active = (job_id, cancel)
        threading.Thread(target=self._run, args=(job_id, request, cancel), name=f"cal-{job_id}", daemon=True).start()
        return row

    def _run(self, job_id: str, request: dict, cancel: threading.Event) -> None:
        from rt_worker.calibration.torque_cut import REDUCED_SEARCH, CalibrationCancelled, calibrate

        last = [0.0]

        def progress(done: int, total: int) -> None:
            if time.monotonic() - last[0] > 0.2 or done == total:  # the catalog is not a progress bar's ring
                last[0] = time.monotonic()
                self._update(job_id, state="running", progress={"done": done, "total": total})

        self._update(job_id, state="running")
        param_set = request.get("parameter_set", "reference")
        try:
            base_sha256 = table_sha256(param_set)  # before the cases read it: apply compares with this
            result = calibrate(pedals=request.get("pedals"), shifts=request.get("shifts"), param_set=param_set,
                               workers=self.workers, cluster=self.cluster, progress=progress, cancel=cancel,
                               search=REDUCED_SEARCH if request.get("search") == "reduced" else None)
            result["base_table_sha256"] = base_sha256  # (calibrate's own is of maps/params/, read at its end)
            self._update(job_id, state="finished", result=finite(result), ended_at=now())
        except CalibrationCancelled:
            self._update(job_id, state="cancelled", ended_at=now(), error="cancelled")
        except Exception as e:  # noqa: BLE001 - the job ends failed with the reason, the table untouched
            self._update(job_id, state="failed", ended_at=now(), error=f"{type(e).__name__}: {e}"[:2000])
        finally:
            with self._lock:
                self._active = None

    def cancel(self, job_id: str) -> None:
        with self._lock:
            if self._active is None or self._active[0] != job_id:
                raise Conflict(f"calibration {job_id} is not running")
            self._active[1].set()

    def apply(self, job_id: str, user: str) -> CalibrationRow:
        """Write a finished job's table as the overlay of its set (see the module docstring)."""
        from rt_worker.calibration.torque_cut import apply

        with self._lock, self.db.sessions() as s:  # the lock: two applies cannot both pass the check
            row = s.get(CalibrationRow, job_id)
            if row is None:
                raise LookupError(job_id)
            if row.state != "finished" or not row.result:
                raise Conflict(f"calibration {job_id} is {row.state}: only a finished one can be applied")
            param_set = row.request.get("parameter_set", "reference")
            was, now_sha = row.result.get("base_table_sha256"), table_sha256(param_set)
            if was != now_sha:
                raise Conflict(f"calibration {job_id} is stale: the torque-cut table of '{param_set}' changed since "
                               f"it ran (sha256 {str(was)[:12]}… then, {now_sha[:12]}… now); run it again")
            folder = paramset.overlay_folder(param_set)  # where the parameter loader reads overlays from
            if folder is None:
                raise RuntimeError(f"{paramset.OVERLAY_ENV} is not set: no overlay folder to apply to")
            folder.mkdir(parents=True, exist_ok=True)
            apply(row.result, out=folder / f"{TABLE}.json")
            row.applied_at, row.applied_by = now(), user
            s.commit()
            return row

    def _update(self, job_id: str, **fields) -> None:
        with self.db.sessions() as s:
            row = s.get(CalibrationRow, job_id)
            for k, v in fields.items():
                setattr(row, k, v)
            s.commit()

    def close(self) -> None:
        with self._lock:
            if self._active is not None:
                self._active[1].set()
