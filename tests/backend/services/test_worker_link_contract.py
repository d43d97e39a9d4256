"""The backend and the worker speak the contract (rt_worker/worker/contract.py): the backend's WorkerLink spawns a real
worker (`python -m rt_worker.cli worker --serve`, CURVE keys, ZeroMQ) and every command goes out as its typed
model and comes back as its typed reply; refusals name what is allowed; events parse into their models."""

import queue
import time

import pytest

from backend.services.worker_link import WorkerLink
from rt_worker.worker import contract as c


@pytest.fixture
def link(tmp_path):
    events: queue.Queue = queue.Queue()
    lost: list[str] = []
    wl = WorkerLink(command_address=None, trace_address=None, watchdog_s=5.0, heartbeat_s=0.2, lost_after_s=30.0,
                    log_path=tmp_path / "worker.log", keys_dir=tmp_path / "keys",
                    on_trace=lambda kind, head, data: kind == "event" and events.put(head), on_lost=lost.append)
    wl.start()
    assert wl.connected, (tmp_path / "worker.log").read_text()
    wl.events = events
    yield wl
    wl.close()
    assert not lost


def _events_until(link, pred, timeout_s=60.0) -> list[dict]:
    got, end = [], time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            got.append(link.events.get(timeout=0.5))
        except queue.Empty:
            continue
        if pred(got[-1]):
            return got
    raise AssertionError(f"no such event within {timeout_s} s; got {got}")


def test_a_run_round_trip_in_typed_commands_replies_and_events(link):
    status = link.call(c.Status())
    assert isinstance(status, c.StatusReply) and status.state == "idle" and status.estop_latched is None
    loaded = link.call(c.Load(scenario="shift-quality", clock="batch", duration_s=0.5, run_id="r-contract"),
                       timeout_s=600.0)  # the first load after a change to rt_worker compiles
    assert isinstance(loaded, c.LoadReply) and loaded.state == "ready" and loaded.scenario == "shift-quality"
    assert isinstance(loaded.trace_seq, int)
    setting = link.call(c.Set(name="grade_pct", value=3.5, user="pytest"))
    assert isinstance(setting, c.SetReply) and (setting.name, setting.value) == ("grade_pct", 3.5)
    assert link.call(c.Start()).state == "running"
    events = _events_until(link, lambda e: e.get("type") == "summary")
    states = [c.parse_event(e) for e in events if e.get("type") == "state"]
    assert all(isinstance(e, c.StateEvent) and e.run == "r-contract" for e in states)
    assert [e.to for e in states][-4:] == ["ready", "running", "stopping", "finished"]
    assert all(e.to in c.TRANSITIONS[e.from_] for e in states)
    assert c.parse_event(next(e for e in events if e.get("type") == "operator")).action == "set"


def test_refusals_name_the_allowed_range_and_unit_or_the_known_names(link):
    link.call(c.Load(scenario="shift-quality", clock="batch", duration_s=0.5), timeout_s=600.0)
    mu = c.SETTABLE["mu_left"]
    with pytest.raises(c.Refused, match=rf"mu_left = 9 is outside {mu.low:g}\.\.{mu.high:g} \[{mu.unit}\]"):
        link.call(c.Set(name="mu_left", value=9.0))
    with pytest.raises(c.Refused, match=r"unknown value 'gravity' \(known: mu_left, mu_right, grade_pct\)"):
        link.call(c.Set(name="gravity", value=1.0))
    stop = link.priority_call(c.Stop(reason="changed my mind"))
    assert isinstance(stop, c.StopReply) and stop.cancelled == "start" and stop.state == "idle"
    with pytest.raises(c.Refused, match="load a scenario first"):
        link.call(c.Start())
    estop = link.priority_call(c.Estop(reason="test", user="pytest"))
    assert isinstance(estop, c.EstopReply) and estop.latched and estop.effect == "nothing was moving"
    with pytest.raises(c.Refused, match="e-stop latched"):
        link.call(c.Load(scenario="shift-quality", clock="batch"))
    assert link.priority_call(c.Reset(user="pytest")).was_latched is True


def test_an_unknown_command_is_refused_with_the_contract_s_commands(link):
    reply = link.client.call("launch")  # below the typed path: what a foreign client could send
    assert reply["ok"] is False and reply["error"] == f"unknown command 'launch' (known: {', '.join(c.COMMANDS)})"
