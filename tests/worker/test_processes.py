"""The worker across processes: the UDP bench server, killing it or losing its packets, the backend's
watchdog, e-stop and bad commands over ZeroMQ. Real sockets, real subprocesses."""

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from rt_worker import scenario, sim
from rt_worker.signals import as_records
from rt_worker.worker.can_bus import BusConfig
from rt_worker.worker.runner import WorkerRun
from rt_worker.worker.udp_bench import BenchAddress

SCENARIO = "shift-quality"
TIL = [sys.executable, "-m", "rt_worker.cli"]


def _port(kind=socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _bench_server(port, can_bus, key_file, *extra):
    p = subprocess.Popen([*TIL, "bench-server", "--address", f"127.0.0.1:{port}", "--key-file", str(key_file),
                          "--can-port", str(can_bus.options["port"]), "--link-timeout", "5", *extra],
                         stderr=subprocess.PIPE, text=True)  # a loaded host stalls a process past 0.2 s
    lines = [p.stderr.readline() for _ in range(2)]  # the new key (made on this first start), then listening
    assert "made a new link key" in lines[0] and "listening" in lines[1], lines
    return p


@pytest.fixture
def can_bus():
    # a port of our own, so parallel sessions on this host do not hear each other
    return BusConfig("udp_multicast", None, {"port": _port()})


def _udp_run(port, can_bus, key_file, duration, clock="batch", poll=None, **kw):
    run = WorkerRun(scenario.load(SCENARIO), clock, "udp", duration, can=can_bus,
                    bench_address=BenchAddress("127.0.0.1", port, key_file), **kw)
    try:
        return run, run.run(poll)
    finally:
        run.close()


def test_udp_bench_gives_the_in_process_trace_within_tolerance(can_bus, tmp_path):
    port, key = _port(), tmp_path / "bench.key"
    server = _bench_server(port, can_bus, key)
    try:
        run, summary = _udp_run(port, can_bus, key, 10.0)
    finally:
        server.kill()
    ref = sim.simulate(scenario.load(SCENARIO), duration_s=10.0).trace
    got = as_records(run.s.trace[: ref.size])
    assert summary["state"] == "finished" and summary["bench_link"]["lost"] == 0
    assert summary["can"]["ecu"]["received"] > 500 and summary["can"]["tcu"]["received"] > 500
    assert summary["shifts"] >= 1 and np.any(got["torque_cut_nm"] > 0.0)  # a shift with its cut, over CAN
    assert abs(summary["energy_balance_error"]) < 1e-3
    assert np.sqrt(np.mean((got["vehicle_speed_kmh"] - ref["vehicle_speed_kmh"]) ** 2)) < 0.2
    assert np.sqrt(np.mean((got["engine_speed_rpm"] - ref["engine_speed_rpm"]) ** 2)) < 20.0
    assert np.mean(got["gear"] == ref["gear"]) > 0.98


def test_udp_bench_on_the_realtime_clock_runs_in_the_compiled_loop_with_the_tcu_over_can(can_bus, tmp_path):
    # both loops compiled (worker/paced.py with worker/wire.py; worker/bench_serve.py): the exchange, and the remote
    # TCU's frames handed into the loop (a shift with its torque cut needs the TCU's request to reach the model)
    port, key = _port(), tmp_path / "bench.key"
    server = _bench_server(port, can_bus, key)
    try:   # a 500 ms deadline: this test is about the path, not the machine (the VM pauses 10-100 ms at times)
        run, summary = _udp_run(port, can_bus, key, 10.0, clock="realtime", udp_timeout_s=0.5)
    finally:
        server.kill()
    assert run._paced and summary["timing"]["ticks"] >= 40000   # the compiled loop's own lateness counters
    ref = sim.simulate(scenario.load(SCENARIO), duration_s=10.0).trace
    got = as_records(run.s.trace[: ref.size])
    link = summary["bench_link"]
    assert summary["state"] == "finished" and link["lost"] == 0 and link["received"] == link["sent"]
    assert run.bench_report["ticks"] == link["sent"] and run.bench_report["dropped"] == {
        "bad_mac": 0, "wrong_peer": 0, "stale": 0}
    assert summary["can"]["ecu"]["received"] > 500 and summary["can"]["tcu"]["received"] > 500
    assert summary["shifts"] >= 1 and np.any(got["torque_cut_nm"] > 0.0)
    assert np.sqrt(np.mean((got["vehicle_speed_kmh"] - ref["vehicle_speed_kmh"]) ** 2)) < 0.2
    assert np.sqrt(np.mean((got["engine_speed_rpm"] - ref["engine_speed_rpm"]) ** 2)) < 20.0
    assert np.mean(got["gear"] == ref["gear"]) > 0.98


def test_a_bench_server_that_stops_answering_faults_the_realtime_run_within_n_ticks(can_bus, tmp_path):
    port, key = _port(), tmp_path / "bench.key"
    server = _bench_server(port, can_bus, key, "--drop-after-ticks", "4000")
    try:
        run, summary = _udp_run(port, can_bus, key, 5.0, clock="realtime", max_lost=8, udp_timeout_s=0.05)
    finally:
        server.kill()
    stop = next(e for e in summary["events"] if e["to"] == "stopping")
    assert run._paced and summary["state"] == "faulted" and "lost in a row" in summary["events"][-1]["reason"]
    assert summary["bench_link"]["last_ok_tick"] == 3999
    assert stop["sim_time_s"] <= (4000 + 8 + 1) * sim.DT      # detected within N = 8 ticks, in the compiled loop
    tr = as_records(run.s.trace[: run.s.rows])
    assert tr["input_torque_setpoint_nm"][-1] == 0.0          # the safe stop's ramps ran to their end
    assert "rest not measured" in summary["events"][-1]["reason"]


def test_bench_server_that_stops_answering_is_a_fault_within_n_ticks(can_bus, tmp_path):
    port, key = _port(), tmp_path / "bench.key"
    server = _bench_server(port, can_bus, key, "--drop-after-ticks", "4000")
    try:
        run, summary = _udp_run(port, can_bus, key, 5.0, max_lost=8, udp_timeout_s=0.05)
    finally:
        server.kill()
    stop = next(e for e in summary["events"] if e["to"] == "stopping")
    assert summary["state"] == "faulted" and "lost in a row" in summary["events"][-1]["reason"]
    assert summary["bench_link"]["last_ok_tick"] == 3999
    assert stop["sim_time_s"] <= (4000 + 8 + 1) * sim.DT      # detected within N = 8 ticks
    tr = as_records(run.s.trace[: run.s.rows])
    assert tr["input_torque_setpoint_nm"][-1] == 0.0          # the safe stop ran to its end


def test_killing_the_bench_server_is_a_fault_within_n_ticks(can_bus, tmp_path):
    port, key = _port(), tmp_path / "bench.key"
    server = _bench_server(port, can_bus, key)
    killed = {}

    def poll():
        if run_ref and run_ref[0].s.tick == 4000 and not killed:
            os.kill(server.pid, signal.SIGKILL)
            server.wait()
            killed["tick"] = 4000

    run_ref = []
    run = WorkerRun(scenario.load(SCENARIO), "batch", "udp", 5.0, can=can_bus,
                    bench_address=BenchAddress("127.0.0.1", port, key), max_lost=8, udp_timeout_s=0.05)
    run_ref.append(run)
    try:
        summary = run.run(poll)
    finally:
        run.close()
        server.kill()
    stop = next(e for e in summary["events"] if e["to"] == "stopping")
    assert summary["state"] == "faulted"
    assert stop["sim_time_s"] <= (killed["tick"] + 8 + 1) * sim.DT


# --- the worker serving a backend over ZeroMQ ---

def test_killing_the_backend_stops_the_run_within_the_watchdog_time(served):
    cmd, keys = served.cmd, served.keys
    beat = subprocess.Popen([sys.executable, "-c", (
        "import time\nfrom rt_worker.worker.ipc import WorkerClient\nfrom rt_worker.worker import link_keys\n"
        f"c = WorkerClient({cmd!r}, keys=link_keys.load({str(keys.folder)!r}))\n"
        "while True:\n    c.call('heartbeat')\n    time.sleep(0.05)\n")])
    try:
        time.sleep(1.0)  # the backend (that process) is beating
        served.load_and_start()
        served.events_until(lambda e: e.get("to") == "running")
        time.sleep(3.0)  # under way, so the safe stop has torque to ramp off and speed to take away
        beat.kill()
        t_kill = time.time()
    finally:
        beat.kill()
    events, blocks = served.events_until(lambda e: e.get("to") == "aborted", 30.0)
    stop = next(e for e in events if e.get("to") == "stopping")
    assert stop["reason"] == "watchdog"
    assert stop["wall_time"] - t_kill <= 0.3 + 0.1
    tr = np.concatenate(blocks)
    after = tr[tr["time_s"] > stop["sim_time_s"]]
    off = after["time_s"][after["input_torque_setpoint_nm"] == 0.0]
    assert off.size and off[0] - stop["sim_time_s"] <= 0.1                    # torque off within 100 ms
    assert np.all(after["input_torque_setpoint_nm"][after["time_s"] >= off[0]] == 0.0)


def test_estop_over_zeromq_acts_within_one_tick(served):
    client = served.client
    served.load_and_start()
    served.events_until(lambda e: e.get("to") == "running")
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        client.call("heartbeat")
        time.sleep(0.05)
    assert client.call("estop", reason="test", user="pytest")["ok"]
    events, blocks = served.events_until(lambda e: e.get("to") == "aborted", 30.0)
    op = next(e for e in events if e.get("type") == "operator")
    stop = next(e for e in events if e.get("to") == "stopping")
    assert op["user"] == "pytest" and stop["reason"] == "e-stop"
    assert any(e.get("type") == "timing" and e["ticks"] > 0 for e in events)   # lateness published live
    assert stop["sim_time_s"] - op["sim_time_s"] <= sim.DT + 1e-9
    tr = np.concatenate(blocks)
    assert np.all(tr["input_torque_setpoint_nm"][tr["time_s"] > op["sim_time_s"] + 1e-9] == 0.0)


def test_unknown_or_malformed_commands_get_an_error_and_change_nothing(served):
    client = served.client
    before = client.call("status")
    for reply in (client.call("launch"), client.send_raw(b"{not json"), client.call("set", name="grade_pct"),
                  client.call("start"), client.call("stop"), client.call("load", scenario="no-such-scenario"),
                  client.call("load", scenario=SCENARIO, clock="sometimes")):
        assert reply["ok"] is False and reply["error"]
    after = client.call("status")
    assert after["state"] == before["state"] == "idle" and "summary" not in after
    # a valid set before a load is refused too, and nothing is loaded
    assert client.call("set", name="grade_pct", value=5.0)["ok"] is False
    assert client.call("status")["state"] == "idle"
    # a load that fails leaves the loaded run as it was
    assert client.call("load", scenario=SCENARIO, clock="batch", duration_s=1.0)["ok"]
    bad = client.call("load", scenario={"name": "x", "parameter_set": "nope", "duration_s": 1.0,
                                        "profile": {"pedal": [[0, 0]]}})
    assert bad["ok"] is False and "nope" in bad["error"]
    assert client.call("status")["state"] == "ready"
    assert client.call("set", name="mu_left", value=9.0)["ok"] is False          # outside the schedule range
    assert client.call("start")["ok"]
    summary = served.events_until(lambda e: e.get("type") == "summary", 60.0)[0][-1]["summary"]
    assert summary["scenario"] == SCENARIO and summary["state"] == "finished"   # the first load ran


def test_schedule_value_set_during_a_run_changes_the_road():
    run = WorkerRun(scenario.load(SCENARIO), "stepped", "inprocess", 3.0)

    def poll():
        if run.s.tick == 4000:
            run.set_value("grade_pct", 8.0)

    try:
        run.run(poll)
    finally:
        run.close()
    tr = as_records(run.s.trace[: run.s.rows])
    assert np.all(tr["grade_pct"][tr["time_s"] < 0.99] == 0.0) and np.all(tr["grade_pct"][tr["time_s"] > 1.01] == 8.0)
    with pytest.raises(ValueError, match="unknown value"):
        run.set_value("gravity", 1.0)
    with pytest.raises(ValueError, match="outside"):
        run.set_value("mu_left", 0.0)
