"""The RT worker: same traces on every clock and bench, the state machine, limits, e-stop (in-process)."""

import numpy as np
import pytest

from rt_worker import safety, scenario, sim
from rt_worker.signals import as_records
from rt_worker.worker.contract import TRANSITIONS as ALLOWED
from rt_worker.worker.contract import WORKER_STATES as STATES
from rt_worker.worker.ipc import MemoryPublisher
from rt_worker.worker.runner import StateMachine, WorkerRun

SCENARIO = "shift-quality"   # tip-in / tip-out: shifts, torque cuts, CAN traffic both ways
DURATION_S = 10.0


def _worker(clock="stepped", duration=DURATION_S, sc=None):
    run = WorkerRun(sc or scenario.load(SCENARIO), clock, "inprocess", duration)
    try:
        summary = run.run()
    finally:
        run.close()
    return run, summary


@pytest.fixture(scope="module")
def reference():
    return sim.simulate(scenario.load(SCENARIO), duration_s=DURATION_S)


@pytest.fixture(scope="module")
def batch_run():
    return _worker("stepped")  # the real-time loop unpaced: python-can nodes, a command poll every tick


def _rows(run, n):
    return as_records(run.s.trace[:n])


def test_stepped_worker_is_bit_identical_to_til_sim(reference, batch_run):
    run, summary = batch_run
    ref = reference.trace
    got = _rows(run, ref.size)
    assert summary["can"]["ecu"]["received"] > 500     # real traffic both ways
    assert summary["shifts"] >= 1 and np.any(got["torque_cut_nm"] > 0.0)  # a shift with a cut the TCU asked for
    for name in ref.dtype.names:
        np.testing.assert_array_equal(got[name], ref[name], err_msg=name)
    assert summary["state"] == "finished"
    assert [e["to"] for e in summary["events"]] == ["ready", "running", "stopping", "finished"]


def test_realtime_clock_gives_the_same_trace_as_batch(batch_run):
    run, _ = batch_run
    rt, summary = _worker("realtime", duration=2.0)
    n = int(2.0 / (rt.s.decim * sim.DT))
    for name in ("vehicle_speed_kmh", "engine_speed_rpm", "input_torque_setpoint_nm", "gear", "crank_angle_rad"):
        np.testing.assert_array_equal(_rows(rt, n)[name], _rows(run, n)[name], err_msg=name)
    t = summary["timing"]
    assert t["ticks"] >= 8000 and t["p50_us"] is not None and t["max_us"] >= t["p50_us"]


def test_batch_clock_runs_blocks_of_the_til_sim_step_and_publishes_every_tick(reference, batch_run):
    stepped, _ = batch_run
    pub = MemoryPublisher()
    run = WorkerRun(scenario.load(SCENARIO), "batch", "inprocess", DURATION_S, publisher=pub)
    try:
        summary = run.run()
    finally:
        run.close()
    assert run.blockwise and summary["state"] == "finished"
    ref = reference.trace
    got = _rows(run, ref.size)
    for name in ref.dtype.names:
        np.testing.assert_array_equal(got[name], ref[name], err_msg=name)
    rows = pub.rows
    assert len(rows) == summary["timing"]["ticks"] == stepped.s.tick  # every tick, teardown included, once
    np.testing.assert_array_equal(rows[:, 0], np.arange(1, len(rows) + 1) * sim.DT)
    assert max(len(b) for b in pub.blocks) == 100


def test_state_machine_allows_only_the_documented_paths():
    sm = StateMachine()
    with pytest.raises(RuntimeError, match="idle to running"):
        sm.to("running", "no scenario")
    sm.to("ready", "load")
    sm.to("running", "start")
    for bad in ("finished", "aborted", "ready", "idle"):  # out of running only through stopping (or a fault)
        with pytest.raises(RuntimeError):
            sm.to(bad, "skip the teardown")
    assert set(ALLOWED) == set(STATES)
    assert all(e["reason"] for e in sm.events)


def _with_limit(**limit):
    sc = scenario.load(SCENARIO)
    return sc.model_copy(update={"limits": [safety.Limit(**limit)]})


def test_warning_is_an_event_and_the_run_goes_on():
    run, summary = _worker(sc=_with_limit(channel="vehicle_speed_kmh", level="warning", high=10.0))
    assert summary["state"] == "finished"
    assert summary["safety"]["trips"] == [{"channel": "vehicle_speed_kmh", "level": "warning", "low": None,
                                           "high": 10.0}]
    assert summary["sim_time_s"] >= DURATION_S


def test_alarm_ramps_the_torque_down_and_aborts():
    run, summary = _worker(sc=_with_limit(channel="vehicle_speed_kmh", level="alarm", high=10.0))
    assert summary["state"] == "aborted" and "alarm" in summary["events"][-2]["reason"]
    tr = as_records(run.s.trace[: run.s.rows])
    t_trip = summary["events"][-2]["sim_time_s"]
    after = tr[tr["time_s"] > t_trip]
    torque = after["input_torque_setpoint_nm"]
    assert torque[0] > 5.0                                       # a ramp, not a cut
    ramp = run.s.safety_config.ramp_nm_s
    assert np.all(np.diff(torque) >= -ramp * np.diff(after["time_s"]) * 1.001 - 1e-9)  # never faster than the ramp
    assert torque[-1] == 0.0 and after["output_dyno_speed_left_rad_s"][-1] < 0.5
    decel = -np.diff(after["output_dyno_speed_left_rad_s"]) / np.diff(after["time_s"])
    assert decel.max() < 1.2 * run.s.safety.stop_decel_rad_s2  # bounded deceleration


def test_shutdown_cuts_the_torque_at_once():
    run, summary = _worker(sc=_with_limit(channel="vehicle_speed_kmh", level="shutdown", high=10.0))
    assert summary["state"] == "aborted" and "shutdown" in summary["events"][-2]["reason"]
    tr = as_records(run.s.trace[: run.s.rows])
    after = tr[tr["time_s"] > summary["events"][-2]["sim_time_s"]]
    assert np.all(after["input_torque_setpoint_nm"] == 0.0)


def test_estop_takes_effect_on_the_tick_it_arrives():
    sc = scenario.load(SCENARIO)
    run = WorkerRun(sc, "stepped", "inprocess", DURATION_S)
    seen = {}
    rows_at = []

    def poll():
        # the command "arrives" at tick 8000 (2 s): the backend's poll sees it before that tick's step
        if run.s.tick == 8000:
            run.request_stop(safety.R_ESTOP)
            seen["tick"] = run.s.tick
        if run.s.tick in (7999, 8000, 8001):
            rows_at.append((run.s.tick, run.s.buf.setp[0]))

    try:
        summary = run.run(poll)
    finally:
        run.close()
    assert summary["state"] == "aborted" and summary["events"][-2]["reason"] == "e-stop"
    assert summary["events"][-2]["sim_time_s"] == pytest.approx((seen["tick"] + 1) * sim.DT)
    # setp seen by poll() at the start of tick k is what tick k-1 sent: 7999's (and 8000's) step was normal,
    # the tick of arrival (8000) already sent zero torque
    got = dict(rows_at)
    assert got[8000] > 5.0 and got[8001] == 0.0


def test_an_error_in_the_loop_ends_faulted_with_the_torque_cut():
    run = WorkerRun(scenario.load(SCENARIO), "stepped", "inprocess", DURATION_S)

    def poll():
        if run.s.tick == 8000:
            raise KeyError("a bug in a command handler")

    try:
        summary = run.run(poll)
    finally:
        run.close()
    assert summary["state"] == "faulted" and "KeyError" in summary["events"][-1]["reason"]
    assert [e["to"] for e in summary["events"]][-2:] == ["stopping", "faulted"]
    assert run.s.buf.setp[0] == 0.0 and run.s.safety_state.s[safety.S_DONE] == 1.0


def test_udp_bench_refuses_a_process_local_can_bus(tmp_path):
    from rt_worker.worker.bench_auth import ensure_key
    from rt_worker.worker.can_bus import BusConfig
    from rt_worker.worker.udp_bench import BenchAddress

    ensure_key(tmp_path / "bench.key")  # the adapter reads its key when it is made, before the bus is checked
    with pytest.raises(ValueError, match="virtual"):
        WorkerRun(scenario.load(SCENARIO), "batch", "udp", 1.0, can=BusConfig("virtual", "x"),
                  bench_address=BenchAddress("127.0.0.1", 9, tmp_path / "bench.key"))
