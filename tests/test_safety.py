"""Limits and the safe stop's pieces (issue 12): NaN and Infinity refused at parsing, the limits file validated,
limits that NaN trips, setpoints bounded, "at rest" only from the measurements."""

import numpy as np
import pytest

from rt_worker import safety, scenario, sim
from rt_worker.bench import interface as bi
from rt_worker.signals import CH, N_CHANNELS

NAN, INF = float("nan"), float("inf")
BASE = {"name": "t", "profile": {"pedal": [[0, 0.0], [1, 0.2]]}, "duration_s": 2.0}


def _with(**kw):
    return {**BASE, **kw}


@pytest.mark.parametrize("data, field", [
    (_with(output_hold=[[0, 0.0], [1, NAN]]), "output_hold.1.1"),
    (_with(output_hold=[[0, INF]]), "output_hold.0.1"),
    (_with(schedules={"grade_pct": [[0, 0.0], [20, NAN]]}), "schedules.grade_pct.1.1"),
    (_with(schedules={"mu_left": [[NAN, 0.5]]}), "schedules.mu_left.0.0"),
    (_with(profile={"pedal": [[0, 0.0], [1, NAN]]}), "profile.pedal.1.1"),
    (_with(profile={"brake": [[INF, 0.5]]}), "profile.brake.0.0"),
    (_with(limits=[{"channel": "pedal", "level": "warning", "high": NAN}]), "limits.0.high"),
    (_with(limits=[{"channel": "pedal", "level": "warning", "low": -INF}]), "limits.0.low"),
    (_with(overrides={"vehicle.mass_kg": NAN}), "overrides.vehicle.mass_kg"),
    (_with(overrides={"ecu.upshift_speed_kmh": [[10.0, INF]]}), "overrides.ecu.upshift_speed_kmh[0][1]"),
    (_with(events=[{"t_s": INF, "misfire": 1}]), "events.0.t_s"),
    (_with(initial={"speed_kmh": NAN}), "initial.speed_kmh"),
    (_with(duration_s=INF), "duration_s"),
    ({"name": "t", "cycle": {"name": "c", "time_s": [0, NAN], "speed_kmh": [0, 1]}}, "cycle"),
])
def test_nan_and_infinity_are_refused_naming_the_field(data, field):
    with pytest.raises(scenario.ScenarioError, match="finite") as e:
        scenario.parse(data)
    assert field in str(e.value)


def test_output_hold_beyond_the_limits_is_refused_at_parsing():
    with pytest.raises(scenario.ScenarioError, match=r"600.0 rad/s at t = 0.01 s is outside .* -140.0..240.0"):
        scenario.parse(_with(output_hold=[[0, 0.0], [0.01, 600.0]]))
    with pytest.raises(scenario.ScenarioError, match="exceeds dyno_accel_max_rad_s2"):
        scenario.parse(_with(output_hold=[[0, 0.0], [0.01, 100.0]]))   # 10000 rad/s^2
    # a scenario's own, tighter shutdown band narrows the range
    tight = [{"channel": "output_dyno_speed_left_rad_s", "level": "shutdown", "low": -50.0, "high": 100.0}]
    with pytest.raises(scenario.ScenarioError, match=r"outside .* -40.0..90.0"):
        scenario.parse(_with(output_hold=[[0, 0.0], [1, 95.0]], limits=tight))
    assert scenario.parse(_with(output_hold=[[0, 0.0], [1, 200.0]])).output_hold[1] == (1.0, 200.0)


def _limits_file(tmp_path, text):
    base = safety.DEFAULT_LIMITS.read_text()
    p = tmp_path / "limits.yaml"
    p.write_text(text(base))
    return p


@pytest.mark.parametrize("edit, message", [
    (lambda b: b + "decel_g: 1.0\n", "decel_g"),                                       # unknown key
    (lambda b: b.replace("estop_decel_mps2: 4.0", "estop_decel_mps2: .nan"), "finite"),
    (lambda b: b.replace("stop_decel_mps2: 2.0", "stop_decel_mps2: 6.0"), "gentler"),
    (lambda b: "\n".join(x for x in b.splitlines() if not x.startswith("rest_time_s")), "rest_time_s"),
    (lambda b: "\n".join(x for x in b.splitlines() if "output_dyno_speed_left" not in x), "output_dyno_speed_left"),
])
def test_the_limits_file_is_validated(tmp_path, edit, message):
    with pytest.raises(ValueError, match=message):
        safety.load_config(_limits_file(tmp_path, edit))


def _compiled(limits=()):
    cfg = safety.load_config(extra=list(limits))
    return cfg, safety.compile_limits(cfg, sim.DT, 0.32), safety.make_state(len(cfg.limits))


def test_nan_trips_a_limit():
    lim = safety.Limit(channel="vehicle_speed_kmh", level="shutdown", low=-10.0, high=10.0)
    cfg, sp, st = _compiled([lim])
    row = np.zeros(N_CHANNELS)
    safety.check(sp, st, row, 7)
    assert st.s[safety.S_ACTIVE] == 0.0
    row[CH.vehicle_speed_kmh] = np.nan
    safety.check(sp, st, row, 8)
    k = len(cfg.limits) - 1
    assert st.tripped[k] == 1 and st.trip_tick[k] == 8 and np.isnan(st.trip_value[k])
    assert st.s[safety.S_REASON] == safety.R_SHUTDOWN and st.s[safety.S_NEW_TRIPS] == 1.0


def test_bound_keeps_the_output_speed_setpoints_in_range_and_slew():
    cfg, sp, st = _compiled()
    setp, meas = np.zeros(bi.N_SETPOINTS), np.zeros(bi.N_MEASUREMENTS)
    sent = []
    for k in range(700):
        setp[bi.SP_OUT_SPEED_L] = 600.0 if k != 50 else np.nan
        setp[bi.SP_OUT_SPEED_R] = -600.0
        setp[bi.SP_IN_TORQUE_MEAN_NM] = np.inf if k == 60 else 10.0
        safety.bound(sp, st, setp, meas, sim.DT)
        sent.append((setp[bi.SP_OUT_SPEED_L], setp[bi.SP_OUT_SPEED_R], setp[bi.SP_IN_TORQUE_MEAN_NM]))
    sent = np.array(sent)
    assert np.all(np.isfinite(sent)) and sent[60, 2] == 0.0
    assert np.abs(np.diff(sent[:, :2], axis=0, prepend=0.0)).max() <= cfg.dyno_accel_max_rad_s2 * sim.DT + 1e-12
    assert sent[:, 0].max() == 240.0 and sent[:, 1].min() == -140.0       # inside the shutdown band, less the margin
    assert sent[50, 0] == sent[49, 0]                                      # NaN: the last setpoint held


def test_at_rest_only_when_the_measurements_say_so_for_the_rest_time():
    cfg, sp, st = _compiled()
    setp, meas = np.zeros(bi.N_SETPOINTS), np.zeros(bi.N_MEASUREMENTS)
    safety.begin(st, safety.R_ESTOP)
    meas[bi.M_OUT_SPEED_L] = 5.0           # setpoints at zero, but the left dyno still turns (or its encoder is stuck)
    for _ in range(3 * sp.rest_ticks):
        safety.settle(sp, st, setp, meas)
    assert st.s[safety.S_DONE] == 0.0
    meas[bi.M_OUT_SPEED_L] = np.nan
    for _ in range(3 * sp.rest_ticks):
        safety.settle(sp, st, setp, meas)
    assert st.s[safety.S_DONE] == 0.0
    meas[bi.M_OUT_SPEED_L] = -0.49
    for _ in range(sp.rest_ticks - 1):
        safety.settle(sp, st, setp, meas)
    assert st.s[safety.S_DONE] == 0.0 and sp.rest_ticks == round(cfg.rest_time_s / sim.DT)
    safety.settle(sp, st, setp, meas)
    assert st.s[safety.S_DONE] == 1.0


def test_a_nonfinite_measurement_starts_the_fast_stop_in_its_tick():
    s = sim.Simulation(scenario.load("shift-quality"), duration_s=1.0)
    s.advance(400)
    assert s.safety_state.s[safety.S_ACTIVE] == 0.0
    s.buf.meas[bi.M_OUT_TORQUE_L] = np.nan       # the bench's answer of this tick
    s.tick_part(sim.PART_FINISH, s.tick)
    assert s.safety_state.s[safety.S_ACTIVE] == 1.0 and s.safety_state.s[safety.S_REASON] == safety.R_NONFINITE
    assert safety.REASONS[safety.R_NONFINITE] == "nonfinite"
