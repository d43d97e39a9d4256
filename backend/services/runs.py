"""Runs: one at a time on the worker. The manager creates a run's record, loads and starts it on the worker,
files everything the worker sends for it (archive, rerun, live view, catalog), and closes it when the worker
says it ended, or when the worker is lost.

Every message from the worker carries the run id the backend gave at load time; anything else (a late block
of a run that was already closed, a block of another backend's run) is not filed under the current run.

Faults of our own never leave a run unaccounted for (issue 12): an exception while filing one message is
caught, the run's archive is marked failed, the run is stopped safely and ends `aborted` with the reason,
and health says `degraded`; the same when the disk runs low during a run (checked before one starts, too).
A stop or e-stop before the start cancels it; an e-stop latches (services/estop.py). At start-up, runs a
crashed backend left active are filed aborted ("backend restarted").
"""

from __future__ import annotations

import contextlib
import json
import math
import shutil
import threading
import time
import uuid
from dataclasses import dataclass, field
from importlib import metadata as importlib_metadata
from pathlib import Path

import numpy as np
from sqlalchemy import select

from backend.db import Database, OperatorAction, RunRow, now
from backend.services import catalog
from backend.services.archive import ArchiveWriter
from backend.services.estop import EstopLatch
from backend.services.rerun_sink import RerunSink
from backend.services.state_watch import StateWatch
from backend.services.worker_link import WorkerLink, WorkerUnavailable
from rt_worker.signals import N_CHANNELS
from rt_worker.worker import contract as c
from rt_worker.worker.contract import RUN_ACTIVE as ACTIVE
from rt_worker.worker.contract import RUN_ENDED as ENDED
from rt_worker.worker.ipc import MAX_MESSAGE_BYTES

DISK_CHECK_BLOCKS = 40  # during a run, free disk is looked at once per 40 blocks (1 s of simulated time)


def finite(x):
    """JSON has no NaN or infinity: the API gives null for them (the worker's summary may hold some)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite(v) for v in x]
    return x


class Conflict(RuntimeError):
    """The request is valid but cannot be done in the current state (HTTP 409)."""


class InsufficientStorage(RuntimeError):
    """Not enough free disk for a run's archive (HTTP 507)."""


def software_version() -> str:
    try:
        return importlib_metadata.version("til")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


@dataclass
class ActiveRun:
    id: str
    dir: Path
    archive: ArchiveWriter | None = None
    rerun: RerunSink | None = None
    pending: list = field(default_factory=list)  # events that came before the archive was open
    state: str = "loading"
    sim_time_s: float = 0.0
    blocks: int = 0
    alarms: list = field(default_factory=list)
    last_timing: dict | None = None
    scenario: str = ""
    clock: str = ""
    cancel: str | None = None         # a stop or e-stop came before the start: why the run must not start
    loading: dict | None = None       # while the worker loads it: its latest `loading` event (contract.LoadingProgress)
    load_t0: float = field(default_factory=time.monotonic)
    archive_error: str | None = None  # filing failed: the run is stopped and ends aborted with this


class RunManager:
    def __init__(self, db: Database, runs_dir: Path, hub, link_factory, load_timeout_s: float,
                 archive_rates_hz: dict | None = None, rerun_url: str | None = None, min_free_bytes: int = 0,
                 estop_db: Database | None = None):
        self.db, self.runs_dir, self.hub = db, runs_dir, hub
        # the e-stop's catalog access has an engine (and connection pool) of its own: requests that hold the
        # shared pool must never make a press wait for a connection
        self.estop_db = estop_db or db
        self.load_timeout_s = load_timeout_s
        self.archive_rates_hz = archive_rates_hz or None
        self.rerun_url = rerun_url
        self.min_free_bytes = min_free_bytes
        self._lock = threading.RLock()
        self.active: ActiveRun | None = None
        self.latch = EstopLatch(db)
        self.faults: list[dict] = []  # our own faults since the last run that was filed whole (health: degraded)
        self.watch = StateWatch(hub.loop)  # wakes GET /api/runs/{id}/wait on each state change (before the link:
        self.stats = {"foreign_messages": 0, "trace_errors": 0}   # its callbacks reach _update)
        self._abort_left_active()
        self.link: WorkerLink = link_factory(self.on_trace, self.on_lost)

    def _abort_left_active(self) -> None:
        with self.db.sessions() as s:
            for row in s.scalars(select(RunRow).where(RunRow.state.in_(ACTIVE))):
                row.state, row.reason, row.ended_at = "aborted", f"backend restarted (the run was {row.state})", now()
            s.commit()

    # -- requests from the API ------------------------------------------------------------------------

    def create(self, name: str, body: dict, clock: str, duration_s: float | None, param_sha: str, user: str) -> RunRow:
        size = len(json.dumps(body))
        if size > MAX_MESSAGE_BYTES - 4096:
            raise catalog.error(["body", "scenario"], f"the scenario is {size / 1e6:.1f} MB, over the worker's "
                                                      f"{MAX_MESSAGE_BYTES / 1e6:.1f} MB (a shorter or coarser cycle)")
        with self._lock:
            if self.latch.latched:
                raise Conflict(self.latch.conflict_text())
            if self.active is not None:
                raise Conflict(f"run {self.active.id} is {self.active.state}: one run at a time (stop it first)")
            if not self.link.connected:
                raise WorkerUnavailable(self.link.lost_reason or "the worker is not connected")
            self.runs_dir.mkdir(parents=True, exist_ok=True)
            free = shutil.disk_usage(self.runs_dir).free
            if free < self.min_free_bytes:
                raise InsufficientStorage(f"{free / 1e6:.0f} MB free in {self.runs_dir}, a run needs "
                                          f"{self.min_free_bytes / 1e6:.0f} MB")
            run_id = time.strftime("%Y%m%d-%H%M%S-") + uuid.uuid4().hex[:6]
            run_dir = self.runs_dir / run_id
            run_dir.mkdir(parents=True)
            row = RunRow(id=run_id, scenario_name=name, scenario=body, clock=clock, duration_s=duration_s,
                         state="loading", parameter_set_sha256=param_sha, started_by=user, archive_dir=str(run_dir))
            with self.db.sessions() as s:
                s.add(row)
                s.flush()  # the run row first: the action refers to it (no ORM relationship orders them)
                s.add(OperatorAction(run_id=run_id, user=user, action="start", detail={"clock": clock}))
                s.commit()
            self.active = ActiveRun(run_id, run_dir, scenario=name, clock=clock)
        threading.Thread(target=self._load_and_start, args=(row,), name=f"start-{run_id}", daemon=True).start()
        self.hub.publish_message({"type": "run", "id": run_id, "state": "loading", "scenario": name, "clock": clock})
        return row

    def _load_and_start(self, row: RunRow) -> None:
        try:
            try:
                loaded = self.link.call(c.Load(scenario=row.scenario, clock=row.clock, duration_s=row.duration_s,
                                               run_id=row.id), timeout_s=self.load_timeout_s)
            except c.Refused as e:
                return self._fail(row.id, f"worker refused the scenario: {e}")
            if self._cancelled(row.id):
                return
            self._open_archive(row, loaded.trace_seq)
            if self._cancelled(row.id):
                return
            try:
                self.link.call(c.Start(), timeout_s=5.0)
            except c.Refused as e:
                if self._cancelled(row.id):
                    return
                return self._fail(row.id, f"worker refused to start: {e}")
            self._update(row.id, started_at=now())
        except WorkerUnavailable as e:
            self._fail(row.id, str(e))
        except Exception as e:  # noqa: BLE001 - the run must end in a state, whatever went wrong here
            self._fail(row.id, f"internal error while starting: {type(e).__name__}: {e}")

    def _open_archive(self, row: RunRow, first_seq: int) -> None:
        start_ns = time.time_ns()
        meta = {"run_id": row.id, "scenario_name": row.scenario_name, "scenario": json.dumps(row.scenario),
                "clock": row.clock, "duration_s": "" if row.duration_s is None else repr(row.duration_s),
                "parameter_set": str(row.scenario.get("parameter_set", "reference")),
                "parameter_set_sha256": row.parameter_set_sha256, "software_version": software_version(),
                "started_by": row.started_by or ""}
        rates = {**(self.archive_rates_hz or {}), **row.scenario.get("recording", {}).get("archive_hz", {})}
        archive = ArchiveWriter(Path(row.archive_dir) / "run.mcap", meta, rates or None,
                                start_time_ns=start_ns, first_seq=first_seq)
        rerun = RerunSink(row.id, Path(row.archive_dir) / "run.rrd", self.rerun_url)
        with self._lock:
            run = self.active
            if run is None or run.id != row.id:  # lost meanwhile
                archive.close(None, "aborted")
                rerun.close()
                return
            run.archive, run.rerun = archive, rerun
            for ev in run.pending:
                archive.write_event(ev)
                rerun.write_event(ev)
            run.pending.clear()

    def _cancelled(self, run_id: str) -> bool:
        """After each step of the start: a stop or e-stop that came meanwhile ends the run unstarted."""
        with self._lock:
            run = self.active
            if run is None or run.id != run_id:
                return True  # lost meanwhile: already closed
            why = run.cancel
        if why is None:
            return False
        with contextlib.suppress(WorkerUnavailable, c.Refused):  # the worker unloads (its stop/e-stop may have)
            self.link.priority_call(c.Stop(reason=why))
        with self._lock:
            if self.active is run:
                self._close(run, None, why, state="aborted")
        return True

    def stop(self, run_id: str, user: str) -> dict:
        """A controlled stop; before the start (loading, ready) it cancels the start."""
        why = f"stop by {user}"
        with self._lock:
            run = self.active
            if run is None or run.id != run_id:
                raise Conflict(f"run {run_id} is not in progress")
            if run.state in ("loading", "ready"):
                run.cancel = run.cancel or f"{why} before the start"
        state = None
        try:
            reply = self.link.priority_call(c.Stop(reason=why, user=user))
            ok, state, detail = True, reply.state, "start cancelled" if reply.cancelled else ""
        except c.Refused as e:
            ok, detail = False, str(e)
        except WorkerUnavailable as e:
            if run.cancel is None:
                raise
            ok, detail = True, f"the run will not start (the worker is busy: {e})"
        self._action(run_id, user, "stop", {"ok": ok, "detail": detail})
        if ok:
            self._update(run_id, stopped_by=user)
        elif run.cancel is None and "no run in progress" not in detail:
            raise Conflict(detail)
        return {"run": run_id, "effective": bool(ok or run.cancel), "state": state,
                "detail": detail, "latched": self.latch.latched}

    def estop(self, user: str) -> dict:
        """E-stop: latched first (nothing starts from now on), then always sent to the worker, whatever this
        process believes runs (it may be wrong); a run still loading is cancelled."""
        why = f"e-stop by {user}"
        self.latch.latch(user, why)
        with self._lock:
            run = self.active
            if run is not None:
                run.cancel = run.cancel or why
        state = None
        try:
            reply = self.link.priority_call(c.Estop(reason=why, user=user), timeout_s=1.0)
            effective, state, detail = True, reply.state, reply.effect
        except c.Refused as e:
            effective, detail = False, str(e)
        except WorkerUnavailable as e:
            # zmq still holds the message for the worker: it acts on it as soon as it reads its socket
            effective, detail = False, f"not acknowledged: {e}; latched, no run will start"
        run_id = run.id if run is not None else None
        self._action(run_id, user, "estop", {"reason": why, "effective": effective, "detail": detail},
                     db=self.estop_db)
        if run_id is not None:
            self._update(run_id, db=self.estop_db, stopped_by=user)
        self.hub.publish_message({"type": "estop", **self.latch.view()})
        return {"run": run_id, "effective": effective, "state": state, "detail": detail, "latched": True}

    def reset_estop(self, user: str) -> dict:
        with self._lock:
            if self.active is not None:
                raise Conflict(f"run {self.active.id} is {self.active.state}: reset once the bench is at rest")
        if not self.latch.latched:
            raise Conflict("the e-stop is not latched")
        self.link.priority_call(c.Reset(user=user))  # WorkerUnavailable: 503, the latch stays
        was = self.latch.reset(user)
        self.hub.publish_message({"type": "estop", **self.latch.view()})
        return {"was": was, **self.latch.view()}

    def set_value(self, run_id: str, name: str, value: float, user: str) -> dict:
        with self._lock:
            run = self.active
            if run is None or run.id != run_id or run.state not in ("ready", "running"):
                raise Conflict(f"run {run_id} is not running: values can be changed during a run only")
        try:
            self.link.call(c.Set(name=name, value=value, user=user), timeout_s=2.0)
        except c.Refused as e:
            self._action(run_id, user, "set", {"name": name, "value": value, "ok": False})
            raise Conflict(str(e)) from None
        self._action(run_id, user, "set", {"name": name, "value": value, "ok": True})
        return {"name": name, "value": value}

    def loading_info(self, run_id: str) -> dict | None:
        """What the run's load waits on now (the worker's latest `loading` event; elapsed_s counted here, live,
        so a long compile's seconds go on between its events); None once the worker has loaded it."""
        with self._lock:
            run = self.active
            if run is None or run.id != run_id or run.loading is None:
                return None
            return {**run.loading, "elapsed_s": round(time.monotonic() - run.load_t0, 1)}

    def live_info(self, run_id: str) -> dict | None:
        with self._lock:
            run = self.active
            if run is None or run.id != run_id:
                return None
            return {"sim_time_s": run.sim_time_s, "blocks": run.blocks, "alarms": list(run.alarms),
                    "timing": run.last_timing}

    # -- from the worker (receiver thread) --------------------------------------------------------------

    def on_trace(self, kind: str, header: dict, data) -> None:
        """One message from the worker; an exception while filing it is the run's archive failing."""
        try:
            self._file(kind, header, data)
        except Exception as e:  # noqa: BLE001 - the receiver thread must outlive any one message
            self._filing_failed(f"{type(e).__name__}: {e}")

    def _filing_failed(self, why: str) -> None:
        with self._lock:
            run = self.active
            self.faults.append({"run": run.id if run else None, "fault": f"archive failed: {why}",
                                "at": now().isoformat()})
            del self.faults[:-20]
            if run is None or run.archive_error is not None:
                return
            run.archive_error = why
            with contextlib.suppress(Exception):  # whatever of the archive can still be closed
                if run.archive is not None:
                    run.archive.close(None, "aborted")
            with contextlib.suppress(Exception):
                if run.rerun is not None:
                    run.rerun.close()
            run.archive = run.rerun = None
            run.pending.clear()
        self.hub.publish_message({"type": "event", "event": {"type": "error", "error": f"archive failed: {why}"}})
        with contextlib.suppress(WorkerUnavailable):
            self.link.priority_call(c.Stop(reason=f"archive failed: {why}"))

    def _file(self, kind: str, header: dict, data) -> None:
        with self._lock:
            run = self.active
            if run is None or header.get("run") != run.id:
                if kind != "error":
                    self.stats["foreign_messages"] += 1
                else:
                    self.stats["trace_errors"] += 1
                return
            if kind == "trace":
                rows = np.asarray(data).view(np.float64).reshape(-1, N_CHANNELS)
                if run.archive is not None:
                    run.archive.write_block(header["seq"], rows)
                    run.rerun.write_block(rows)
                run.blocks += 1
                if run.blocks % DISK_CHECK_BLOCKS == 0 and run.archive_error is None:
                    free = shutil.disk_usage(run.dir).free
                    if free < self.min_free_bytes:
                        raise OSError(f"disk nearly full: {free / 1e6:.0f} MB free in {run.dir}")
                if len(rows):
                    run.sim_time_s = float(rows[-1, 0])
                self.hub.publish_block(rows, header.get("wall_time", time.time()))
            elif kind == "can":
                if run.archive is not None:
                    run.archive.write_can(data)
            else:
                self._on_event(run, header)

    def _on_event(self, run: ActiveRun, ev: dict) -> None:
        kind = ev.get("type")
        if kind == "loading":  # progress of the load, not part of the run's record: kept and shown, not archived
            if run.state == "loading":
                run.loading = c.LoadingProgress.model_validate(ev).model_dump()
                self.hub.publish_message({"type": "run", "id": run.id, "state": run.state, "scenario": run.scenario,
                                          "clock": run.clock, "loading": self.loading_info(run.id)})
            return
        if run.archive is not None:
            run.archive.write_event(ev)
            run.rerun.write_event(ev)
        elif ev.get("type") != "summary" and run.archive_error is None:
            run.pending.append(ev)
        if kind == "state":
            # an end state is filed with the summary that follows it (_close): a run is never seen ended
            # without its summary
            st = c.parse_event(ev)
            run.loading = None
            if st.to not in ENDED:
                run.state = st.to
                self._update(run.id, state=st.to, reason=st.reason)
                self.hub.publish_message({"type": "run", "id": run.id, "state": st.to, "reason": st.reason,
                                          "scenario": run.scenario, "clock": run.clock})
            else:
                self._update(run.id, reason=st.reason)
        elif kind == "alarm":
            run.alarms.append(ev)
            self.hub.publish_message(ev)
        elif kind == "timing":
            run.last_timing = ev
            self.hub.publish_message(ev)
        elif kind == "summary":
            self._close(run, ev.get("summary") or {}, None)
        else:  # operator actions, worker errors...: wrapped, so a client never takes them for a reply
            self.hub.publish_message({"type": "event", "event": ev})

    def on_lost(self, reason: str) -> None:
        with self._lock:
            run = self.active
            if run is None:
                return
            self._close(run, None, f"{reason} during the run")

    # -- ending ----------------------------------------------------------------------------------------

    def _fail(self, run_id: str, reason: str) -> None:
        with self._lock:
            run = self.active
            if run is not None and run.id == run_id:
                self._close(run, None, reason, state="failed")

    def _close(self, run: ActiveRun, summary: dict | None, lost_reason: str | None, state: str | None = None) -> None:
        """End the active run: summary from the worker, or the reason it was lost (then: aborted)."""
        if lost_reason is not None:
            state = state or "aborted"
            ev = {"type": "state", "from": run.state, "to": state, "reason": lost_reason, "wall_time": time.time()}
        else:
            state = summary.get("state", run.state)
            ev = None
        try:
            if run.archive is not None:
                if ev is not None:
                    run.archive.write_event(ev)
                run.archive.close(summary, state)
            if run.rerun is not None:
                if ev is not None:
                    run.rerun.write_event(ev)
                run.rerun.close()
        except Exception as e:  # noqa: BLE001 - the run is filed in any case, with what went wrong
            run.archive_error = run.archive_error or f"closing the archive: {type(e).__name__}: {e}"
            self.faults.append({"run": run.id, "fault": f"archive failed: {run.archive_error}",
                                "at": now().isoformat()})
        finally:
            if run.archive_error is not None:  # the archive is incomplete: never filed as a clean run
                state, lost_reason = "aborted", f"archive failed: {run.archive_error}"
                summary = {**(summary or {}), "archive_error": run.archive_error}
            elif summary is not None:
                self.faults.clear()  # a run filed whole: our earlier faults are history (they stay in the log)
            self.hub.flush()  # the last, partly filled bucket of the live view
            self.active = None
            if summary is not None:  # the alarm events with their values and times, for the archive view
                summary = {**summary, "alarms": run.alarms}
            if summary is not None and lost_reason is not None:
                summary = {**summary, "state": state}
            fields = {"state": state, "ended_at": now(), "summary": finite(summary)}
            if lost_reason is not None:
                fields["reason"] = lost_reason
            self._update(run.id, **fields)
            self.hub.publish_message({"type": "run", "id": run.id, "state": state, "scenario": run.scenario,
                                      "clock": run.clock,
                                      "reason": lost_reason or (summary or {}).get("events", [{}])[-1].get("reason")})

    def _update(self, run_id: str, db: Database | None = None, **fields) -> None:
        with (db or self.db).sessions() as s:
            row = s.get(RunRow, run_id)
            if row is None:
                return
            for k, v in fields.items():
                if k == "state" and row.state in ENDED:
                    continue  # a late state event never reopens an ended run
                setattr(row, k, v)
            s.commit()
        if "state" in fields:
            self.watch.changed()

    def _action(self, run_id: str | None, user: str, action: str, detail: dict, db: Database | None = None) -> None:
        with (db or self.db).sessions() as s:
            s.add(OperatorAction(run_id=run_id, user=user, action=action, detail=detail))
            s.commit()

    def close(self) -> None:
        self.on_lost("backend shut down")
        self.link.close()
