"""The compiled real-time loop (worker/paced.py, worker/service.py): the tick of `til sim` on a paced clock in
compiled code, commands and the watchdog through its rings, the GIL released while it runs."""

import threading
import time

import numpy as np
import pytest

from rt_worker import safety, scenario, sim
from rt_worker.model import side
from rt_worker.signals import CH
from rt_worker.worker import handover, paced
from rt_worker.worker.ipc import MemoryPublisher
from rt_worker.worker.runner import WorkerRun

SCENARIO = "shift-quality"   # shifts with torque cuts: CAN traffic both ways


def _realtime(duration_s, poll=None, heartbeat=None, watchdog_s=None, publisher=None, sc=None):
    run = WorkerRun(sc or scenario.load(SCENARIO), "realtime", "inprocess", duration_s, publisher=publisher,
                    watchdog_s=watchdog_s)
    try:
        summary = run.run(poll and (lambda: poll(run)), heartbeat)
    finally:
        run.close()
    return run, summary


@pytest.fixture(scope="module")
def realtime_run():
    pub = MemoryPublisher()
    run, summary = _realtime(3.0, publisher=pub)
    return run, summary, pub


def test_realtime_run_is_bit_identical_to_til_sim_on_every_channel(realtime_run):
    run, summary, _ = realtime_run
    ref = sim.Simulation(scenario.load(SCENARIO), duration_s=3.0)
    ref.run()
    assert run.s.rows >= ref.rows   # (the closing stop's rows follow)
    np.testing.assert_array_equal(run.s.trace[: ref.rows], ref.trace[: ref.rows])
    assert summary["state"] == "finished"
    assert [e["to"] for e in summary["events"]] == ["ready", "running", "stopping", "finished"]
    assert summary["events"][2]["sim_time_s"] == pytest.approx(3.0 + sim.DT)   # stopping from the end tick on
    # the scenario's summary is the one `til sim` gives (taken from the state at the end tick)
    ref_summary = ref.summary(1.0)
    for key in ("distance_km", "shifts", "max_slip", "energy_balance_error", "final_gear"):
        assert summary[key] == ref_summary[key], key


def test_realtime_run_publishes_every_tick_and_the_can_frames_of_its_link_model(realtime_run):
    run, summary, pub = realtime_run
    rows = np.concatenate(pub.blocks)
    assert (rows.shape[0], run._ring_lost_ticks) == (run.s.tick, 0)   # every tick, the closing stop's too, once
    np.testing.assert_allclose(np.diff(rows[:, CH.time_s]), sim.DT, rtol=1e-9)
    assert summary["can"]["ecu"]["sent"] > 500 and summary["can"]["ecu"]["received"] > 500
    assert sum(len(f) for f in pub.can) == summary["can"]["ecu"]["sent"] + summary["can"]["ecu"]["received"]
    t = summary["timing"]
    assert t["ticks"] == run.s.tick and t["p50_us"] is not None and t["work_p50_us"] is not None


def test_an_estop_through_the_command_ring_stops_the_bench_at_measured_rest():
    sent = {}

    def poll(run):
        if "written_at" not in sent and run._ctl is not None and run._ctl[paced.C_TICK] >= 4000:
            sent["written_at"] = int(run._ctl[paced.C_TICK])
            run.request_stop(safety.R_ESTOP)   # returns once the loop has applied it
            sent["applied_at"] = run.command_tick

    run, summary = _realtime(3.0, poll)
    assert summary["state"] == "aborted" and summary["events"][-1]["reason"] == "e-stop; at rest"
    # applied on the tick the loop ran next (it was at most inside one tick when the command came), and that very
    # tick was the stop's first: torque cut in it
    assert sent["applied_at"] - sent["written_at"] in (0, 1)
    assert summary["events"][-2]["sim_time_s"] == pytest.approx((sent["applied_at"] + 1) * sim.DT)
    tr = run.s.trace[: run.s.rows]
    after = tr[:, CH.time_s] > (sent["applied_at"] + 0.5) * sim.DT
    assert np.all(tr[after, CH.input_torque_setpoint_nm] == 0.0) and tr[~after][-1, CH.input_torque_setpoint_nm] > 0
    assert run.s.safety_state.s[safety.S_DONE] == 1.0 and run.s.buf.setp[0] == 0.0


def test_a_set_value_through_the_ring_reaches_the_model():
    sent = []

    def poll(run):
        if not sent and run._ctl is not None and run._ctl[paced.C_TICK] >= 2000:
            run.set_value("grade_pct", 3.5)
            sent.append(int(run._ctl[paced.C_CMD_WRITE]))

    run, _ = _realtime(1.0, poll)
    grade = run.s.trace[: run.s.rows, CH.grade_pct]
    assert grade[0] == 0.0 and grade[-1] == pytest.approx(3.5) and run.s.ms.misc[side.M_GRADE_SET] == 3.5
    assert sent == [1]
    with pytest.raises(ValueError, match="outside"):
        run.set_value("grade_pct", 99.0)


def test_a_silent_backend_trips_the_loops_watchdog():
    start = time.monotonic()
    run, summary = _realtime(5.0, heartbeat=lambda: start, watchdog_s=0.3)
    stop = [e for e in summary["events"] if e["to"] == "stopping"][0]
    assert stop["reason"] == "watchdog" and summary["state"] == "aborted"
    assert stop["sim_time_s"] < 2.0   # 0.3 s of wall time after the start (the warm-up is before it)


def test_the_loop_releases_the_gil_while_it_runs():
    counts = []
    done = threading.Event()

    def count():
        n = 0
        while not done.is_set():
            n += 1
            time.sleep(0.0005)
        counts.append(n)

    other = threading.Thread(target=count)
    other.start()
    try:
        run = WorkerRun(scenario.load(SCENARIO), "realtime", "inprocess", 1.0)
        ctl = paced.make_ctl(4000, 8000)
        s = run.s
        n_can = len(s.buf.ecu_tx) + len(s.buf.tcu_tx)
        t0 = time.perf_counter()
        paced.run_paced(s.params.model, s.ms, s.prog, s.params.bench, s.ps, s.safety, s.safety_state, s.can_e,
                        s.can_t, s.buf, s.decim, s.trace, s.row, np.zeros((100, s.row.shape[0])),
                        np.zeros((100, n_can)), ctl, np.zeros((paced.N_CMDS, 3)), run.lateness.counters(),
                        np.zeros_like(run.lateness.bins), np.zeros_like(run.lateness.work_bins),
                        np.zeros(2, dtype=np.int64), 250_000, *paced.make_link(), *handover.make(s.buf.ecu_rx))
        wall = time.perf_counter() - t0
        run.close()
    finally:
        done.set()
        other.join()
    assert ctl[paced.C_EXIT] == paced.X_END and ctl[paced.C_TICK] == 4000
    assert wall >= 0.99   # paced: 4000 ticks of 250 us
    assert counts[0] >= 0.25 * wall / 0.0005   # the other thread ran all along (with the GIL held: never)
