"""The e-stop through the API (issue 12): effective in every state, never behind other work, latched until
an audited reset; a stop before the start cancels it. A real backend with its spawned worker."""

import threading

from sqlalchemy import select

from backend.db import OperatorAction
from rt_worker.worker import contract

LONG = {"scenario": "ftp75", "clock": "realtime", "duration_s": 120.0}


def _states(backend, run_id):
    events = backend.client().get(f"/api/runs/{run_id}").json()["summary"] or {}
    return [e.get("to") for e in events.get("events", [])]


def _reset(backend):
    r = backend.client().post("/api/estop/reset")
    assert r.status_code == 200, r.text


def test_estop_while_loading_cancels_the_run_and_latches(backend):
    c = backend.client()
    r = c.post("/api/runs", json=LONG)
    assert r.status_code == 201 and r.json()["state"] == "loading"
    run_id = r.json()["id"]
    press = c.post("/api/estop")
    assert press.status_code == 200 and press.json()["latched"] is True and press.json()["run"] == run_id
    run = backend.wait_run(run_id)
    assert run["state"] == "aborted" and "e-stop" in run["reason"]
    assert run["started_at"] is None and "running" not in _states(backend, run_id)  # it never moved
    h = c.get("/api/health").json()
    assert h["estop_latched"] is True and h["estop"]["by"] == "admin" and h["active_run"] is None
    refused = c.post("/api/runs", json=LONG)
    assert refused.status_code == 409 and "e-stop latched" in refused.json()["detail"]
    _reset(backend)
    assert c.get("/api/health").json()["estop_latched"] is False
    with backend.app.state.db.sessions() as s:
        actions = [a.action for a in s.scalars(select(OperatorAction).order_by(OperatorAction.id))]
    assert actions[-2:] == ["estop", "estop_reset"]  # audited, in order


def test_stop_before_the_start_cancels_it_without_latching(backend):
    c = backend.client()
    run_id = c.post("/api/runs", json=LONG).json()["id"]
    r = c.post(f"/api/runs/{run_id}/stop")
    assert r.status_code == 200 and r.json()["effective"] is True and r.json()["latched"] is False
    run = backend.wait_run(run_id)
    assert run["state"] == "aborted" and "before the start" in run["reason"] and run["started_at"] is None
    again = c.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 1.0})
    assert again.status_code == 201
    assert backend.wait_run(again.json()["id"])["state"] == "finished"


def test_estop_reaches_the_worker_whatever_the_backend_believes(backend):
    link = backend.app.state.manager.link
    # a run the backend's run manager knows nothing of (as a lost message or a bug would leave it)
    assert link.call(contract.Load(scenario="shift-quality", clock="realtime", duration_s=60.0)).state == "ready"
    assert link.call(contract.Start()).state == "running"
    assert backend.client().get("/api/health").json()["active_run"] is None
    press = backend.client().post("/api/estop").json()
    assert press["effective"] is True and press["run"] is None
    status = link.call(contract.Status(), timeout_s=5.0)
    assert status.state in ("stopping", "aborted") and status.estop_latched is not None
    _reset_when_at_rest(backend, link)


def _reset_when_at_rest(backend, link):
    import time

    deadline = time.monotonic() + 60
    while link.call(contract.Status()).state not in ("aborted", "finished", "idle") and time.monotonic() < deadline:
        time.sleep(0.2)
    _reset(backend)


def test_estop_is_not_held_up_by_a_command_in_flight(backend):
    """A load that compiles holds the command lock for a minute; the e-stop has its own socket and lock."""
    link = backend.app.state.manager.link
    result = {}
    with link._lock:  # the command path is busy, as during a long load
        t = threading.Thread(target=lambda: result.update(r=backend.client().post("/api/estop")))
        t.start()
        t.join(timeout=20)
        assert not t.is_alive(), "the e-stop waited behind the command lock"
    assert result["r"].status_code == 200 and result["r"].json()["effective"] is True
    _reset(backend)


def test_reset_is_refused_when_nothing_is_latched(backend):
    r = backend.client().post("/api/estop/reset")
    assert r.status_code == 409 and "not latched" in r.json()["detail"]


def test_a_two_hour_cycle_inline_loads_and_an_oversized_one_is_refused_with_its_size(backend):
    """Observation 6: a legitimate 2 h cycle at 10 Hz (1.5 MB of JSON) was over the worker's 1 MiB message
    limit, zmq dropped the backend and the start waited 900 s."""
    t = [round(0.1 * k, 1) for k in range(72000)]
    v = [round(30.0 + 20.0 * ((k // 600) % 2), 1) if 10 < k < 71990 else 0.0 for k in range(72000)]
    body = {"name": "two-hours", "cycle": {"name": "long", "time_s": t, "speed_kmh": v}}
    c = backend.client()
    r = c.post("/api/runs", json={"scenario": body, "clock": "batch", "duration_s": 2.0})
    assert r.status_code == 201, r.text
    assert backend.wait_run(r.json()["id"], timeout_s=120)["state"] == "finished"
    # bigger than any request the API takes (20 MB, under the worker's 32 MB): refused at once, with the limit
    huge = {**body, "description": "x" * (21 << 20)}
    r = c.post("/api/runs", json={"scenario": huge, "clock": "batch", "duration_s": 2.0})
    assert r.status_code == 413 and "20000000 bytes" in r.text


def test_estop_and_other_requests_are_answered_while_48_exports_wait(backend):
    """Observation 6: a viewer's 48 concurrent CSV exports delayed an e-stop to 26.9 s (and, holding the
    catalog's connection pool while they waited, made other requests fail after 30 s)."""
    import random

    import httpx

    from rt_worker.signals import NAMES

    c = backend.client()
    run_id = c.post("/api/runs", json={"scenario": "ftp75", "clock": "batch", "duration_s": 60.0}).json()["id"]
    assert backend.wait_run(run_id)["state"] == "finished"
    chans = [n for n in NAMES if n != "time_s"]
    done, codes = [], []

    def export(k):
        pick = ",".join(random.Random(k).sample(chans, 5))
        with httpx.Client(base_url=backend.url, headers={"Authorization": f"Bearer {backend.admin_token}"},
                          timeout=600) as h:
            codes.append(h.get(f"/api/runs/{run_id}/csv", params={"rate_hz": 100, "channels": pick}).status_code)
        done.append(k)

    threads = [threading.Thread(target=export, args=(k,)) for k in range(48)]
    for t in threads:
        t.start()
    press = c.post("/api/estop")
    pending_at_press = 48 - len(done)
    health = c.get("/api/health")
    runs = c.get("/api/runs")
    for t in threads:
        t.join(600)
    assert press.status_code == 200 and press.json()["effective"] is True
    assert pending_at_press > 0  # answered before the exports were through, not after them
    assert health.status_code == 200 and runs.status_code == 200
    assert codes == [200] * 48
    _reset(backend)
