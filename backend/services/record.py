"""`til sim --out FILE.mcap`: a batch run through the worker's own loop (WorkerRun, in process), its trace
blocks, CAN frames and events written straight into the run archive: the same file the backend writes for a
run, without a backend."""

from __future__ import annotations

import json
import time
from pathlib import Path

from backend.services.archive import ArchiveWriter
from backend.services.rerun_sink import RerunSink
from rt_worker import paramset, sim
from rt_worker.signals import as_records
from rt_worker.worker.runner import StateMachine, WorkerRun


class ArchivePublisher:
    """The worker's publisher interface (ipc.TracePublisher's methods), writing into an ArchiveWriter."""

    def __init__(self, writer: ArchiveWriter, rerun=None):
        self.writer, self.rerun = writer, rerun
        self.next_seq = 0

    def publish_block(self, rows, wait_s: float = 0.0) -> bool:
        self.writer.write_block(self.next_seq, rows)
        if self.rerun is not None:
            self.rerun.write_block(rows)
        self.next_seq += 1
        return True

    def publish_can(self, frames) -> bool:
        if len(frames):
            self.writer.write_can(frames)
        return True

    def publish_event(self, event: dict) -> bool:
        self.writer.write_event(event)
        if self.rerun is not None:
            self.rerun.write_event(event)
        return True

    @property
    def stats(self) -> dict:
        return {"blocks_sent": self.next_seq, "blocks_dropped": 0}


def record(sc, path: str | Path, duration_s: float | None = None, rates_hz: dict | None = None,
           rrd_path: str | Path | None = None):
    """Run sc in batch and archive it to path (and, given rrd_path, a rerun recording); returns (summary,
    SimResult for plotting)."""
    from backend.services.runs import software_version

    path = Path(path)
    tmp = path.with_name(path.name + ".partial")  # a run that fails half-way leaves no file under the name
    meta = {"run_id": f"sim-{time.strftime('%Y%m%d-%H%M%S')}", "scenario_name": sc.name,
            "scenario": json.dumps(sc.model_dump(mode="json")), "clock": "batch",
            "duration_s": "" if duration_s is None else repr(duration_s), "parameter_set": sc.parameter_set,
            "parameter_set_sha256": paramset.load(sc.parameter_set, sc.overrides).sha256,
            "software_version": software_version(), "started_by": "til sim"}
    rates = {**(rates_hz or {}), **sc.recording.archive_hz}
    writer = ArchiveWriter(tmp, meta, rates or None, start_time_ns=time.time_ns(), first_seq=0)
    rerun = RerunSink(meta["run_id"], Path(rrd_path)) if rrd_path is not None else None
    pub = ArchivePublisher(writer, rerun)
    run = None
    try:
        run = WorkerRun(sc, "batch", "inprocess", duration_s, publisher=pub,
                        machine=StateMachine(on_event=pub.publish_event))
        summary = run.run()
        writer.close(summary, summary.get("state"))
    except BaseException:
        writer.close(None, "failed")
        tmp.unlink(missing_ok=True)
        raise
    finally:
        if run is not None:
            run.close()
        if rerun is not None:
            rerun.close()
            rerun.wait_optimized()
    tmp.replace(path)
    s = run.s
    return summary, sim.SimResult(sc.name, as_records(s.trace[: s.rows]), summary, s.cycle)
