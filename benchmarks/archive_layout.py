"""Archive layouts (issue 15): size of a whole FTP-75 archive and the writer's CPU per second of run, per layout.

    PYTHONPATH=. .venv/bin/python benchmarks/archive_layout.py [--duration S]

The worker's own batch run of FTP-75 (WorkerRun, in process: its trace blocks and CAN frames, what an archive
gets) is fed block by block into one ArchiveWriter per layout; each writer's calls (write_block, write_can,
close) are timed with the thread's CPU clock. A shorter --duration is scaled up to the whole cycle (1874 s).
Prints one JSON object per layout: MB for the whole FTP-75, ms of CPU per second of run, messages per second.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from backend.services.archive import ArchiveWriter
from rt_worker import scenario
from rt_worker.worker.runner import WorkerRun

FTP75_S = 1874.0
LAYOUTS = {  # name: ArchiveWriter keywords (the default rates in every layout)
    "every topic per sample (4 kHz input_dyno too)": {"blocks_above_hz": 4000},
    "per sample, input_dyno in 4 kHz blocks + 500 Hz per sample": {"plot_hz": 500},
    "per sample, input_dyno in 4 kHz blocks + 250 Hz per sample (default)": {},
    "per sample, input_dyno in 4 kHz blocks + 100 Hz per sample": {"plot_hz": 100},
    "as the last, engine and output dynos 200 Hz": {"plot_hz": 100, "rates_hz": {"engine": 200, "output_dyno": 200}},
}


class _Fanout:
    """The worker's publisher interface, into every writer, each call timed on this thread's CPU clock."""

    def __init__(self, writers):
        self.writers = writers
        self.cpu_s = {name: 0.0 for name in writers}
        self.seq = 0

    def _each(self, call):
        for name, w in self.writers.items():
            t = time.thread_time()
            call(w)
            self.cpu_s[name] += time.thread_time() - t

    def publish_block(self, rows, wait_s: float = 0.0) -> bool:
        self._each(lambda w: w.write_block(self.seq, rows))
        self.seq += 1
        return True

    def publish_can(self, frames) -> bool:
        if len(frames):
            self._each(lambda w: w.write_can(frames))
        return True

    def publish_event(self, event: dict) -> bool:
        self._each(lambda w: w.write_event(event))
        return True

    @property
    def stats(self) -> dict:
        return {"blocks_sent": self.seq, "blocks_dropped": 0}


def measure(duration_s: float | None, layouts: dict = LAYOUTS) -> list[dict]:
    with tempfile.TemporaryDirectory() as d:
        writers = {name: ArchiveWriter(Path(d) / f"{i}.mcap", {"run_id": "bench"}, first_seq=0, **kw)
                   for i, (name, kw) in enumerate(layouts.items())}
        pub = _Fanout(writers)
        run = WorkerRun(scenario.load("ftp75"), "batch", "inprocess", duration_s, publisher=pub)
        try:
            run.run()
        finally:
            run.close()
        sim_s = run.s.tick * 250e-6
        pub._each(lambda w: w.close({}))
        out = []
        for name, w in writers.items():
            st = w.stats
            out.append({"layout": name, "sim_s": round(sim_s, 1),
                        "ftp75_mb": round(w.path.stat().st_size / 1e6 * FTP75_S / sim_s, 1),
                        "cpu_ms_per_s": round(pub.cpu_s[name] / sim_s * 1e3, 1),
                        "messages_per_s": round((sum(st["messages"].values()) + st["can_frames"]) / sim_s)})
        return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=None, help="seconds of FTP-75 (default: all of it)")
    for fig in measure(ap.parse_args().duration):
        print(json.dumps(fig))


if __name__ == "__main__":
    main()
