"""E-stop latency through the whole command path (issue 12): HTTP request -> the worker's fast stop.

A real `til serve` (its own process, spawned worker) on loopback. For each press, a real-time run is
started and brought under way, then `POST /api/estop` is sent; the latency is the worker's `stopping` event
(wall time stamped in the worker's tick loop) minus the moment the request was sent. Measured:
  quiet       nothing else going on
  loaded      a viewer keeps 48 CSV exports of another run in flight (each a new channel subset, so none
              is served from the export cache) while the run drives a 2 h cycle sent inline (1.5 MB load)
and, separately, presses while that 2 h cycle is still loading (the worker is busy building it): the HTTP
answer time, and whether the run was cancelled without moving.

    .venv/bin/python benchmarks/estop_latency.py [--presses N] [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from rt_worker.cycles import load_cycle
from rt_worker.signals import NAMES


def _port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _two_hour_cycle() -> dict:
    ftp = load_cycle("ftp75")
    t = np.arange(0.0, 7200.0, 0.1)
    v = np.interp(t % ftp.duration_s, ftp.time_s, ftp.speed_mps) * 3.6
    return {"name": "two-hours", "cycle": {"name": "ftp75x3", "time_s": t.round(1).tolist(),
                                           "speed_kmh": v.round(3).tolist()}}


class Cell:
    def __init__(self, data: Path):
        self.port = _port()
        self.log = open(data.parent / f"{data.name}-serve.log", "wb")  # noqa: SIM115 - the server's, while it runs
        self.proc = subprocess.Popen([sys.executable, "-m", "til_cli", "serve", "--data", str(data),
                                      "--port", str(self.port)], stdout=self.log, stderr=self.log)
        self.url = f"http://127.0.0.1:{self.port}"
        for _ in range(900):
            try:
                if httpx.get(f"{self.url}/api/health", timeout=2).json()["worker"]["connected"]:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        token = (data / "admin-token").read_text().strip()
        self.headers = {"Authorization": f"Bearer {token}"}
        self.http = httpx.Client(base_url=self.url, headers=self.headers, timeout=120)

    def wait(self, run_id: str, states, timeout_s=600.0) -> dict:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            run = self.http.get(f"/api/runs/{run_id}").json()
            if run["state"] in states:
                return run
            time.sleep(0.05)
        raise TimeoutError(run_id)

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(60)
        self.log.close()


def _exports(cell: Cell, run_id: str, stop: threading.Event, counts: dict) -> None:
    """48 concurrent CSV exports, each a fresh channel subset (the cache cannot serve it)."""
    chans = [n for n in NAMES if n != "time_s"]

    def one(k: int) -> None:
        rng = random.Random(k)
        with httpx.Client(base_url=cell.url, headers=cell.headers, timeout=600) as c:
            while not stop.is_set():
                pick = ",".join(sorted(rng.sample(chans, 6)))
                try:
                    key = c.get(f"/api/runs/{run_id}/csv", params={"rate_hz": 100, "channels": pick}).status_code
                except httpx.HTTPError as e:
                    key = type(e).__name__
                counts[key] = counts.get(key, 0) + 1

    threads = [threading.Thread(target=one, args=(k,), daemon=True) for k in range(48)]
    for t in threads:
        t.start()
    stop.wait()
    for t in threads:
        t.join(600)


def _press_running(cell: Cell, scenario, presses: int) -> tuple[list[float], list[float]]:
    """(request -> the worker's stopping event, request -> HTTP answer) per press [ms]."""
    lat, http = [], []
    for _ in range(presses):
        r = cell.http.post("/api/runs", json={"scenario": scenario, "clock": "realtime", "duration_s": 600.0})
        assert r.status_code == 201, r.text
        run_id = r.json()["id"]
        cell.wait(run_id, ("running",))
        time.sleep(1.5)
        sent = time.time()
        press = cell.http.post("/api/estop")
        answered = time.time()
        assert press.status_code == 200 and press.json()["effective"], press.text
        run = cell.wait(run_id, ("aborted", "finished", "faulted", "failed"))
        stop = next(e for e in run["summary"]["events"] if e["to"] == "stopping")
        lat.append((stop["wall_time"] - sent) * 1e3)
        http.append((answered - sent) * 1e3)
        assert cell.http.post("/api/estop/reset").status_code == 200
    return lat, http


def _press_loading(cell: Cell, scenario, presses: int) -> tuple[list[float], int]:
    lat, never_moved = [], 0
    for _ in range(presses):
        run_id = cell.http.post("/api/runs", json={"scenario": scenario, "clock": "realtime",
                                                   "duration_s": 600.0}).json()["id"]
        t0 = time.perf_counter()
        cell.http.post("/api/estop")
        lat.append((time.perf_counter() - t0) * 1e3)
        run = cell.wait(run_id, ("aborted", "finished", "faulted", "failed"))
        never_moved += run["started_at"] is None
        assert cell.http.post("/api/estop/reset").status_code == 200
    return lat, never_moved


def _stats(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"p50 {np.median(a):.1f} ms, p99 {np.percentile(a, 99):.1f} ms, max {a.max():.1f} ms (n = {a.size})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presses", type=int, default=20)
    ap.add_argument("--data", type=Path, help="data folder (default: a temporary one)")
    args = ap.parse_args()
    data = args.data or Path(tempfile.mkdtemp(prefix="til-estop-"))
    cell = Cell(data)
    try:
        archive = cell.http.post("/api/runs", json={"scenario": "ftp75", "clock": "batch",
                                                    "duration_s": 300.0}).json()["id"]
        cell.wait(archive, ("finished",))
        two_h = _two_hour_cycle()
        print(f"2 h cycle: {len(json.dumps(two_h)) / 1e6:.2f} MB inline", flush=True)
        quiet, quiet_http = _press_running(cell, "ftp75", args.presses)
        print(f"quiet: worker fast stop {_stats(quiet)}; HTTP answer {_stats(quiet_http)}", flush=True)
        stop, counts = threading.Event(), {}
        load = threading.Thread(target=_exports, args=(cell, archive, stop, counts), daemon=True)
        load.start()
        time.sleep(3.0)
        try:
            loaded, loaded_http = _press_running(cell, two_h, args.presses)
            loading, never_moved = _press_loading(cell, two_h, args.presses)
        finally:
            stop.set()
            load.join(600)
        print(f"48 exports + 2 h cycle running: worker fast stop {_stats(loaded)}; HTTP answer "
              f"{_stats(loaded_http)}", flush=True)
        print(f"48 exports + 2 h cycle loading (HTTP answer): {_stats(loading)}; cancelled without moving "
              f"{never_moved} of {args.presses}", flush=True)
        print(f"exports answered: {counts}", flush=True)
    finally:
        cell.close()
        if args.data is None:
            shutil.rmtree(data, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
