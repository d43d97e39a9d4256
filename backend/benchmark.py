"""`til backend-bench`: the backend's speed and load figures (issue: archive cost, FTP-75 archive size, live
latency with 1 and 10 WebSocket clients and no archive loss, API latency under 20 concurrent clients).

Everything is measured against real parts: the worker's own rows (WorkerRun in process), a `til serve`
subprocess with its spawned worker, WebSocket and HTTP clients over loopback. It prints figures; it asserts
nothing (the tests do that)."""

from __future__ import annotations

import asyncio
import json
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

DEFAULT_CHANNELS = ["engine_speed_rpm", "turbine_speed_rpm", "vehicle_speed_kmh", "schedule_speed_kmh",
                    "input_torque_airgap_nm", "input_shaft_torque_nm", "halfshaft_torque_left_nm",
                    "halfshaft_torque_right_nm", "wheel_slip_left", "wheel_slip_right", "gear", "shift_phase"]


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else None


def archive_cost(duration_s: float) -> dict:
    """CPU seconds the backend spends per simulated second at 4 kHz: MCAP archive, rerun .rrd, live hub."""
    from backend.services.archive import ArchiveWriter
    from backend.services.live import LiveHub
    from backend.services.rerun_sink import RerunSink
    from rt_worker import scenario
    from rt_worker.worker.ipc import MemoryPublisher
    from rt_worker.worker.runner import WorkerRun

    col = MemoryPublisher()
    run = WorkerRun(scenario.load("ftp75"), "batch", "inprocess", duration_s, publisher=col)
    try:
        run.run()
    finally:
        run.close()
    sim_s = sum(len(b) for b in col.blocks) * 250e-6
    out = {"simulated_s": sim_s}
    with tempfile.TemporaryDirectory() as d:
        w = ArchiveWriter(Path(d) / "a.mcap", {"run_id": "bench"}, first_seq=0)
        t = time.process_time()
        for i, b in enumerate(col.blocks):
            w.write_block(i, b)
            if i < len(col.can):
                w.write_can(col.can[i])
        w.close({})
        out["mcap_cpu_s_per_sim_s"] = (time.process_time() - t) / sim_s
        out["mcap_bytes_per_sim_s"] = (Path(d) / "a.mcap").stat().st_size / sim_s
        sink = RerunSink("bench", Path(d) / "a.rrd")
        t = time.process_time()
        for b in col.blocks:
            sink.write_block(b)
        sink.close()
        out["rrd_cpu_s_per_sim_s"] = (time.process_time() - t) / sim_s
        out["rrd_bytes_per_sim_s"] = (Path(d) / "a.rrd").stat().st_size / sim_s
    loop = asyncio.new_event_loop()
    threading.Thread(target=loop.run_forever, daemon=True).start()
    hub = LiveHub(loop)
    subs = [hub.subscribe(DEFAULT_CHANNELS, 200.0) for _ in range(10)]
    t = time.process_time()
    for b in col.blocks:
        hub.publish_block(b, time.time())
    out["live_hub_cpu_s_per_sim_s_10_clients"] = (time.process_time() - t) / sim_s
    for s in subs:
        hub.unsubscribe(s)
    loop.call_soon_threadsafe(loop.stop)
    out["total_share_of_a_core_at_real_time"] = (out["mcap_cpu_s_per_sim_s"] + out["rrd_cpu_s_per_sim_s"]
                                                 + out["live_hub_cpu_s_per_sim_s_10_clients"])
    return out


def ftp75_size() -> dict:
    """The full FTP-75 archived at the default rates (MCAP, and the .rrd beside it)."""
    from backend.services.record import record
    from rt_worker import scenario

    with tempfile.TemporaryDirectory() as d:
        t = time.perf_counter()
        summary, _ = record(scenario.load("ftp75"), Path(d) / "ftp75.mcap", rrd_path=Path(d) / "ftp75.rrd")
        wall = time.perf_counter() - t
        return {"sim_time_s": summary["sim_time_s"], "wall_s": wall,
                "mcap_mb": (Path(d) / "ftp75.mcap").stat().st_size / 1e6,
                "rrd_mb": (Path(d) / "ftp75.rrd").stat().st_size / 1e6}


class _Serve:
    """`til serve` in a subprocess, its own data folder and port."""

    def __init__(self):
        import socket

        self.dir = tempfile.TemporaryDirectory()
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.proc = subprocess.Popen([sys.executable, "-m", "til_cli", "serve", "--data", self.dir.name,
                                      "--port", str(self.port)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        import httpx

        self.url = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 120
        while True:
            try:
                if httpx.get(self.url + "/api/health").json()["worker"]["connected"]:
                    break
            except (httpx.HTTPError, KeyError, ValueError):
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError("til serve did not come up: " + self.proc.stderr.read().decode()[-2000:])
            time.sleep(0.2)
        self.token = (Path(self.dir.name) / "admin-token").read_text().strip()
        self.headers = {"Authorization": f"Bearer {self.token}"}

    def run(self, body: dict) -> dict:
        import httpx

        r = httpx.post(self.url + "/api/runs", json=body, headers=self.headers, timeout=30)
        r.raise_for_status()
        rid = r.json()["id"]
        while (run := httpx.get(f"{self.url}/api/runs/{rid}", headers=self.headers).json())["state"] not in (
                "finished", "aborted", "faulted", "failed"):
            time.sleep(0.2)
        return run

    def close(self):
        self.proc.terminate()
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.dir.cleanup()


async def _clients(serve: _Serve, n: int, duration_s: float) -> dict:
    import struct

    import websockets

    lat: list[float] = []
    frames = [0] * n
    stop = asyncio.Event()

    async def client(k: int):
        async with websockets.connect(f"ws://127.0.0.1:{serve.port}/api/live?token={serve.token}",
                                      max_size=1 << 24) as ws:
            await ws.send(json.dumps({"type": "subscribe", "channels": DEFAULT_CHANNELS, "points_per_s": 200}))
            while not stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                if isinstance(msg, bytes):
                    (wall,) = struct.unpack_from("<d", msg, 24)
                    lat.append(time.time() - wall)
                    frames[k] += 1

    tasks = [asyncio.create_task(client(k)) for k in range(n)]
    await asyncio.sleep(1.0)
    run = await asyncio.to_thread(serve.run, {"scenario": "ftp75", "clock": "realtime", "duration_s": duration_s})
    stop.set()
    await asyncio.gather(*tasks)
    ipc = (run.get("summary") or {}).get("ipc", {})
    return {"clients": n, "latency_p50_ms": 1e3 * _pct(lat, 50), "latency_p95_ms": 1e3 * _pct(lat, 95),
            "latency_max_ms": 1e3 * max(lat), "frames_per_s_per_client": statistics.median(frames) / duration_s,
            "run_state": run["state"], "blocks_sent": ipc.get("blocks_sent"),
            "blocks_dropped": ipc.get("blocks_dropped")}


def live_latency(duration_s: float) -> list[dict]:
    from backend.services import archive

    out = []
    serve = _Serve()
    try:
        for n in (1, 10):
            fig = asyncio.run(_clients(serve, n, duration_s))
            runs = json.loads(subprocess.run(["curl", "-s", "-H", f"Authorization: Bearer {serve.token}",
                                              serve.url + "/api/runs?limit=1"], capture_output=True).stdout)
            mcap = Path(serve.dir.name) / "runs" / runs[0]["id"] / "run.mcap"
            gaps = [e for e in archive.read_events(mcap) if e.get("type") == "gap"]
            fig["archive_gaps"] = len(gaps)
            fig["archive_rows_4khz"] = len(archive.read_topics(mcap, ["input_dyno"])["input_dyno"])
            out.append(fig)
    finally:
        serve.close()
    return out


def api_latency(n_clients: int = 20, duration_s: float = 10.0) -> dict:
    import httpx

    serve = _Serve()
    lat: list[float] = []
    errors = [0]
    try:
        serve.run({"scenario": "ftp75", "clock": "batch", "duration_s": 5})
        paths = ["/api/runs?limit=20", "/api/scenarios", "/api/cycles/ftp75", "/api/signals", "/api/health"]
        end = time.monotonic() + duration_s

        def worker(k):
            with httpx.Client(base_url=serve.url, headers=serve.headers, timeout=30) as c:
                i = k
                while time.monotonic() < end:
                    t = time.perf_counter()
                    r = c.get(paths[i % len(paths)])
                    lat.append(time.perf_counter() - t)
                    errors[0] += r.status_code != 200
                    i += 1

        threads = [threading.Thread(target=worker, args=(k,)) for k in range(n_clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        serve.close()
    return {"clients": n_clients, "requests": len(lat), "requests_per_s": len(lat) / duration_s,
            "p50_ms": 1e3 * _pct(lat, 50), "p95_ms": 1e3 * _pct(lat, 95), "p99_ms": 1e3 * _pct(lat, 99),
            "errors": errors[0], "paths": paths}


def run_benchmark(live_s: float = 30.0, archive_s: float = 30.0, full_ftp75: bool = True) -> dict:
    out = {"archive_cost": archive_cost(archive_s)}
    print(json.dumps(out["archive_cost"]), file=sys.stderr, flush=True)
    if full_ftp75:
        out["ftp75_archive"] = ftp75_size()
        print(json.dumps(out["ftp75_archive"]), file=sys.stderr, flush=True)
    out["live_latency"] = live_latency(live_s)
    print(json.dumps(out["live_latency"]), file=sys.stderr, flush=True)
    out["api_latency"] = api_latency()
    return out
