"""The safe stop on the worker (issue 12): e-stops at 20, 50 and 100 km/h within their bounds, non-finite values
and unbounded setpoints stopped in the tick, "at rest" only at measured rest, batch reporting every alarm."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from rt_worker import safety, scenario, sim
from rt_worker.bench import interface as bi
from rt_worker.signals import CH
from rt_worker.worker import runner
from rt_worker.worker.inprocess_bench import InProcessBench
from rt_worker.worker.ipc import MemoryPublisher
from rt_worker.worker.runner import WorkerRun

_spec = importlib.util.spec_from_file_location("safe_stop", Path(__file__).parents[2] / "benchmarks" / "safe_stop.py")
safe_stop = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(safe_stop)


@pytest.fixture(scope="module")
def estops():
    return {c.name: safe_stop.measure(*safe_stop.run_case(c)) for c in safe_stop.CASES}


@pytest.mark.parametrize("case", safe_stop.CASES, ids=lambda c: c.name)
def test_estop_stays_within_its_bounds_and_ends_at_measured_rest(estops, case):
    m = estops[case.name]
    assert m["vehicle_kmh_at_press"] >= case.speed_kmh - 0.1   # the row after the one that reached it
    # from the measured speeds, 10 ms windows: the setpoints are bounded to the limit; the dyno's loop (torque-meter
    # filter, once-per-tick PI since the multirate plant) follows them with the half-shafts' ripple (4.1-4.2 m/s^2)
    assert m["decel_max_rad_s2"] <= 1.06 * m["decel_limit_rad_s2"]
    assert m["decel_max_rad_s2"] >= 0.9 * m["decel_limit_rad_s2"]          # ... and a stop, not a coast-down
    assert m["halfshaft_max_nm"] < m["halfshaft_limit_nm"]
    assert not m["tire_saturated"] and m["tire_force_use_max"] < 0.6
    # the model side follows: pedal 0, the car no faster than at the press (a hair while the brake's 30 ms
    # hydraulic lag builds: +0.014 km/h from 20 km/h), no shift begun during the stop
    assert m["pedal_max_after_press"] == 0.0 and m["vehicle_kmh_max_after_press"] <= m["vehicle_kmh_at_press"] + 0.1
    assert m["shifts_started_during_stop"] == 0
    assert m["end_state"] == "aborted" and m["end_text"] == "e-stop; at rest"
    assert m["at_rest_measured_over_rest_time"]
    assert m["stop_s"] == pytest.approx(m["time_to_measured_rest_s"] + 0.5, abs=2 * sim.DT)


def _stepped(sc, poll=None, clock="stepped", publisher=None):
    run = WorkerRun(sc, clock, "inprocess", publisher=publisher)
    try:
        summary = run.run(poll and (lambda: poll(run)))
    finally:
        run.close()
    return run, summary


def test_nan_grade_past_the_parser_is_a_fast_stop_within_its_tick():
    sc = scenario.parse({"name": "nan-grade", "cycle": "ftp75", "duration_s": 40.0,
                         "schedules": {"grade_pct": [[0, 0.0], [20, 0.0], [20.01, 0.0]]}})
    sent = []

    def poll(run):
        if run.s.tick == 1:
            run.s.prog.grade_y[2] = np.nan   # as a corrupted program or a bug in the model would
        sent.append(np.isfinite(run.s.buf.setp).all() and np.isfinite(run.s.buf.ecu_tx).all())

    run, summary = _stepped(sc, poll)
    stop = next(e for e in summary["events"] if e["to"] == "stopping")
    first_nan_tick = round(20.0 / sim.DT)                # from 20 s on the interpolation takes in the NaN
    assert stop["reason"] == "nonfinite" and stop["sim_time_s"] == pytest.approx((first_nan_tick + 1) * sim.DT)
    assert summary["state"] == "aborted" and summary["events"][-1]["reason"] == "nonfinite; at rest"
    assert all(sent)                                     # nothing non-finite went to the bench or on CAN
    tr = run.s.trace[: run.s.rows]
    after = tr[tr[:, CH.time_s] > stop["sim_time_s"]]
    assert np.all(after[:, CH.input_torque_setpoint_nm] == 0.0)
    assert np.all(np.abs(after[-20:, CH.output_dyno_speed_left_rad_s]) < 0.5)


def test_output_hold_past_the_parser_is_clamped_to_the_setpoint_range_in_the_tick():
    sc = scenario.parse({"name": "hold", "profile": {"pedal": [[0, 0.0]], "selector": [[0, "N"]]}, "duration_s": 3.0,
                         "output_hold": [[0, 0.0], [0.01, 20.0]]})
    run = WorkerRun(sc, "batch", "inprocess")
    run.s.prog.wheel_v[1] = 600.0                       # what the parser now refuses
    try:
        summary = run.run()
    finally:
        run.close()
    tr = run.s.trace[: run.s.rows]
    w = tr[:, CH.output_dyno_speed_left_rad_s]
    lo, hi = safety.setpoint_range(run.s.safety_config)
    assert hi == 240.0 and w.max() < hi + 2.0 and not summary["safety"]["trips"]   # never near the 250 shutdown
    assert summary["state"] == "finished" and summary["events"][-1]["reason"] == "end of scenario; at rest"
    accel = np.diff(w) / np.diff(tr[:, CH.time_s])
    assert accel.max() < 1.1 * run.s.safety_config.dyno_accel_max_rad_s2          # slew-limited, not a step


def test_batch_reports_the_same_alarm_events_as_stepped():
    sc = scenario.load("shift-quality")
    limits = [safety.Limit(channel="engine_speed_rpm", level="warning", high=2500.0),
              safety.Limit(channel="engine_speed_rpm", level="warning", high=2500.2),   # the same block as the first
              safety.Limit(channel="vehicle_speed_kmh", level="warning", high=20.0),
              safety.Limit(channel="engine_speed_rpm", level="shutdown", high=3000.0)]
    sc = sc.model_copy(update={"limits": limits, "duration_s": 10.0})
    got = {}
    for clock in ("stepped", "batch"):
        pub = MemoryPublisher()
        _stepped(sc, clock=clock, publisher=pub)
        got[clock] = [e for e in pub.events if e["type"] == "alarm"]
    assert [e["channel"] for e in got["stepped"]] == ["engine_speed_rpm", "engine_speed_rpm", "vehicle_speed_kmh",
                                                        "engine_speed_rpm"]
    assert got["batch"] == got["stepped"]
    blocks = {(round(e["sim_time_s"] / sim.DT) - 1) // runner.BLOCK_TICKS for e in got["batch"][:2]}
    assert len(blocks) == 1                              # two trips inside one batch block, both reported
    assert got["batch"][3]["value"] > 3000.0 and got["batch"][3]["level"] == "shutdown"


def test_a_stuck_encoder_is_never_at_rest(monkeypatch):
    """The left dyno's encoder reads 5 rad/s whatever happens: the stop cannot be confirmed, the run faults."""
    exchange = InProcessBench.exchange

    def stuck(self, tick, b, row):
        exchange(self, tick, b, row)
        b.meas[bi.M_OUT_SPEED_L] = 5.0
        return True

    monkeypatch.setattr(InProcessBench, "exchange", stuck)  # the in-process bench adapter's tick
    monkeypatch.setattr(runner, "TEARDOWN_LIMIT_S", 2.0)

    def poll(run):
        if run.s.tick == 4000:
            run.request_stop(safety.R_ESTOP)

    run, summary = _stepped(scenario.load("shift-quality").model_copy(update={"duration_s": 3.0}), poll)
    assert summary["state"] == "faulted"
    assert "did not reach rest" in summary["events"][-1]["reason"]
    assert all("at rest" not in e["reason"] for e in summary["events"])
    assert summary["teardown"]["safety"]["at_rest"] is False
