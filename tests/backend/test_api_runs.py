"""Runs through the API against a real worker process: a batch FTP-75, a real-time run watched over the
WebSocket, and a worker killed mid-run. The archive is read back with the independent mcap reader and
checked by rerun's own CLI."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import websockets

from backend.services import archive, rerun_sink
from rt_worker import scenario
from rt_worker.signals import NAMES, SIGNALS
from rt_worker.worker.ipc import MemoryPublisher
from rt_worker.worker.runner import WorkerRun

RERUN = str(Path(sys.executable).parent / "rerun")
TOPICS = sorted({s.topic for s in SIGNALS} - {"clock"})


def worker_rows(name: str, duration_s: float) -> np.ndarray:
    """Every row the worker produces for this scenario (batch clock, in process: bit-identical to real time)."""
    col = MemoryPublisher()
    run = WorkerRun(scenario.load(name), "batch", "inprocess", duration_s, publisher=col)
    try:
        run.run()
    finally:
        run.close()
    return col.rows


def check_archive_equals(mcap: Path, rows: np.ndarray) -> dict:
    """The archive holds exactly the worker's rows at each topic's rate: same count, same values."""
    got = archive.read_topics(mcap)
    assert set(got) == set(TOPICS)
    ticks = np.rint(rows[:, NAMES.index("time_s")] / 250e-6).astype(np.int64)
    rates = archive.DEFAULT_RATES_HZ
    for topic in TOPICS:
        every = int(round(4000 / rates[topic]))
        want = rows[ticks % every == 0]
        arr = got[topic]
        assert len(arr) == len(want), topic
        np.testing.assert_array_equal(arr["time_s"], want[:, NAMES.index("time_s")])
        for s in SIGNALS:
            if s.topic == topic:
                np.testing.assert_array_equal(arr[s.name], want[:, NAMES.index(s.name)], err_msg=s.name)
    return got


def rerun_ok(*args: str) -> None:
    p = subprocess.run([RERUN, *args], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr


def test_batch_ftp75_gives_the_til_sim_summary_and_a_complete_archive(backend, run):
    c = backend.client()
    r = c.post("/api/runs", json={"scenario": "ftp75", "clock": "batch"})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    assert r.json()["state"] == "loading"
    done = backend.wait_run(run_id, timeout_s=900)
    assert done["state"] == "finished", done["reason"]
    assert done["started_by"] == "admin"
    ref = run("ftp75").summary  # the same scenario through `til sim` in this process
    summary = done["summary"]
    for key, value in ref.items():
        if key in ("wall_time_s", "real_time_factor"):
            continue
        assert json.loads(json.dumps(summary[key])) == json.loads(json.dumps(value)), key
    mcap = Path(backend.settings.runs_dir) / run_id / "run.mcap"
    got = archive.read_topics(mcap)
    # til sim's own recording and the archive's 4 kHz topic agree sample for sample at every recorded time
    tr = run("ftp75").trace
    fast = got["input_dyno"]
    common, i_ref, i_got = np.intersect1d(tr["time_s"], fast["time_s"], return_indices=True)
    assert len(common) == len(tr)
    for name in ("input_torque_airgap_nm", "input_shaft_torque_nm", "crank_angle_rad"):
        np.testing.assert_array_equal(fast[name][i_got], tr[name][i_ref])
    ticks = summary["timing"]["ticks"]
    assert len(got["input_dyno"]) == ticks  # 4 kHz: every tick the worker ran, teardown included
    assert summary["ipc"]["blocks_dropped"] == 0
    events = archive.read_events(mcap)
    assert [e["to"] for e in events if e.get("type") == "state"] == ["ready", "running", "stopping", "finished"]
    rerun_ok("mcap", "check", str(mcap))
    assert rerun_sink.wait_final(mcap.with_suffix(".rrd"), 120.0)   # its compaction after the run
    rerun_ok("rrd", "verify", str(mcap.with_suffix(".rrd")))


def test_each_runs_archived_events_are_its_own(backend):
    """Two runs one after the other on the same worker: the second run's archive (and summary) begins with its
    own load, from idle at seq 0, and holds nothing of the first (its end state, its run id, its seq)."""
    c = backend.client()
    ids = []
    for _ in range(2):
        r = c.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 1})
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
        assert backend.wait_run(ids[-1], timeout_s=900)["state"] == "finished"
    for run_id in ids:
        events = archive.read_events(Path(backend.settings.runs_dir) / run_id / "run.mcap")
        assert {e.get("run") for e in events if "run" in e} == {run_id}
        states = [e for e in events if e.get("type") == "state"]
        assert [(e["seq"], e["from"], e["to"]) for e in states] == [
            (0, "idle", "ready"), (1, "ready", "running"), (2, "running", "stopping"), (3, "stopping", "finished")]
        assert [e["seq"] for e in c.get(f"/api/runs/{run_id}").json()["summary"]["events"]] == [0, 1, 2, 3]


async def _watch(url: str, token: str, channels: list[str], until_state: str, timeout_s: float, run: dict):
    """Frames and messages until the run whose id lands in run["id"] reaches until_state (a new subscriber is
    first told the latest run state, which may be an earlier run's)."""
    frames, messages = [], []
    async with websockets.connect(f"{url}?token={token}", max_size=1 << 22) as ws:
        await ws.send(json.dumps({"type": "subscribe", "channels": channels, "points_per_s": 100}))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(msg, bytes):
                frames.append(msg)
            else:
                messages.append(json.loads(msg))
                m = messages[-1]
                if m.get("type") == "run" and m.get("id") == run.get("id") and m.get("state") == until_state:
                    break
    return frames, messages


def _decode(frame: bytes, n_ch: int):
    magic, _ver, nch, nb = struct.unpack_from("<4sHHI", frame, 0)
    assert magic == b"TILF" and nch == n_ch
    off = len(frame) - nb * 8 - n_ch * nb * 8
    t = np.frombuffer(frame, "<f8", nb, off)
    mm = np.frombuffer(frame, "<f4", 2 * n_ch * nb, off + 8 * nb).reshape(n_ch, 2, nb)
    return t, mm


def test_realtime_run_streams_live_and_archives_exactly_what_the_worker_produced(backend):
    c = backend.client()
    channels = ["engine_speed_rpm", "input_torque_airgap_nm", "vehicle_speed_kmh"]
    duration = 4.0

    async def go():
        started = {}
        watcher = asyncio.create_task(_watch(backend.ws_url, backend.admin_token, channels, "finished", 120,
                                             started))
        await asyncio.sleep(0.5)  # subscribed before the run starts
        r = await asyncio.to_thread(c.post, "/api/runs", json={"scenario": "ftp75", "clock": "realtime",
                                                              "duration_s": duration})
        assert r.status_code == 201, r.text
        started["id"] = r.json()["id"]
        return started["id"], await watcher

    run_id, (frames, messages) = asyncio.run(go())
    done = backend.wait_run(run_id, timeout_s=60)
    assert done["state"] == "finished", done["reason"]
    states = [m["state"] for m in messages if m.get("type") == "run" and m.get("id") == run_id]
    assert states[0] == "loading" and "running" in states and states[-1] == "finished"
    assert len(frames) >= 20  # 4 s at up to 30 frames/s
    t, mm = zip(*(_decode(f, len(channels)) for f in frames), strict=True)
    t, mm = np.concatenate(t), np.concatenate(mm, axis=2)
    assert np.all(np.diff(t) > 0) and t[-1] >= duration - 0.05
    rpm_min, rpm_max = mm[0, 0], mm[0, 1]
    assert np.all(rpm_min <= rpm_max) and 500 < np.median(rpm_max) < 1000  # idling at the start of FTP-75
    # the archive: exactly the worker's rows (the same run reproduced in process, bit-identical)
    mcap = Path(backend.settings.runs_dir) / run_id / "run.mcap"
    check_archive_equals(mcap, worker_rows("ftp75", duration))
    assert len(archive.read_can(mcap)) > 0.9 * duration * 100 * 2  # ECU and TCU frames at 10 ms, at least
    meta = archive.read_metadata(mcap)["til.run"]
    assert meta["run_id"] == run_id and meta["clock"] == "realtime" and len(meta["parameter_set_sha256"]) == 64
    rerun_ok("mcap", "check", str(mcap))
    assert rerun_sink.wait_final(mcap.with_suffix(".rrd"), 120.0)   # its compaction after the run
    rerun_ok("rrd", "verify", str(mcap.with_suffix(".rrd")))
    # downloads and exports
    for kind in ("mcap", "rrd", "mf4"):
        r = c.get(f"/api/runs/{run_id}/{kind}")
        assert r.status_code == 200 and len(r.content) > 1000, kind
    r = c.get(f"/api/runs/{run_id}/csv", params={"rate_hz": 100, "channels": "vehicle_speed_kmh,engine_speed_rpm"})
    assert r.status_code == 200, r.text
    lines = r.text.splitlines()
    assert lines[0] == "time_s,vehicle_speed_kmh,engine_speed_rpm" and len(lines) > duration * 100
    r = c.get(f"/api/runs/{run_id}/csv", params={"channels": "no_such_channel"})
    assert r.status_code == 422 and "no_such_channel" in r.text


def test_killing_the_worker_mid_run_marks_it_aborted_and_keeps_its_archive(backend):
    c = backend.client()
    r = c.post("/api/runs", json={"scenario": "ftp75", "clock": "realtime", "duration_s": 120})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    deadline = time.monotonic() + 120
    while (c.get(f"/api/runs/{run_id}").json().get("live") or {}).get("sim_time_s", 0) < 1.0:
        assert time.monotonic() < deadline, "run did not get going"
        time.sleep(0.1)
    pid = c.get("/api/health").json()["worker"]["pid"]
    os.kill(pid, signal.SIGKILL)
    done = backend.wait_run(run_id, timeout_s=30)
    assert done["state"] == "aborted"
    assert "SIGKILL" in done["reason"], done["reason"]
    mcap = Path(backend.settings.runs_dir) / run_id / "run.mcap"
    got = archive.read_topics(mcap)
    assert len(got["input_dyno"]) >= 4000  # at least the first second, readable
    assert any(e.get("to") == "aborted" and "SIGKILL" in e.get("reason", "") for e in archive.read_events(mcap))
    rerun_ok("mcap", "check", str(mcap))
    # a new worker takes the next run
    deadline = time.monotonic() + 60
    while not (h := c.get("/api/health").json())["worker"]["connected"]:
        assert time.monotonic() < deadline
        time.sleep(0.2)
    assert h["worker"]["pid"] != pid and h["worker"]["restarts"] >= 1


def test_signals_come_from_the_schema(backend):
    got = backend.client().get("/api/signals").json()
    assert [s["name"] for s in got] == list(NAMES)
    assert {s["name"]: s["unit"] for s in got}["engine_speed_rpm"] == "rpm"


def test_wait_answers_at_the_timeout_while_the_run_is_active_and_as_soon_as_it_ends(backend):
    c = backend.client()
    r = c.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 1800})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    t0 = time.monotonic()
    w = c.get(f"/api/runs/{run_id}/wait", params={"timeout_s": 0.5})
    assert w.status_code == 200, w.text
    assert w.json()["ended"] is False and w.json()["state"] in ("loading", "ready", "running")
    assert 0.5 <= time.monotonic() - t0 < 5

    def stop_soon():
        time.sleep(1.0)
        backend.client().post(f"/api/runs/{run_id}/stop")

    stopper = threading.Thread(target=stop_soon)
    t0 = time.monotonic()
    stopper.start()
    w = c.get(f"/api/runs/{run_id}/wait", params={"timeout_s": 300})
    waited = time.monotonic() - t0
    stopper.join()
    assert w.status_code == 200, w.text
    got = w.json()
    assert got.pop("ended") is True and got["state"] in ("finished", "aborted")
    assert waited < 60, waited  # woken by the end, not by the timeout
    assert got == c.get(f"/api/runs/{run_id}").json()  # the run as GET /api/runs/{id} gives it
    t0 = time.monotonic()
    again = c.get(f"/api/runs/{run_id}/wait", params={"timeout_s": 300})
    assert again.json()["ended"] is True and time.monotonic() - t0 < 5  # an ended run: at once
    assert run_id in [r["id"] for r in c.get("/api/runs", params={"state": got["state"]}).json()]
    r = c.get("/api/runs", params={"state": "done"})  # the filter takes the contract's states only
    assert r.status_code == 422 and "finished" in r.text, r.text


def test_wait_refuses_a_bad_timeout_and_an_unknown_run(backend):
    c = backend.client()
    for bad, why in (("-1", "greater than or equal to 0"), ("nan", "finite"), ("inf", "finite"),
                     ("601", "less than or equal to 600"), ("soon", "valid number")):
        r = c.get("/api/runs/no-such-run/wait", params={"timeout_s": bad})  # the query is checked first
        assert r.status_code == 422, (bad, r.text)
        assert r.json()["detail"][0]["loc"] == ["query", "timeout_s"] and why in r.text, (bad, r.text)
    assert c.get("/api/runs/no-such-run/wait", params={"timeout_s": 1}).status_code == 404
