"""Engine map and rev limiter (DESIGN 3.1; issue 13, obs. 4 and 11): the map is brake torque, so the torque
the engine delivers at its flange in steady state equals the map (friction counted once); the rev limiter
cuts the fuel above the redline and brings it back only below its hysteresis band."""

import numpy as np
import pytest

from rt_worker import paramset, scenario, sim
from rt_worker.model import engine

GEAR = 4
SPEEDS_RPM = (1500.0, 3000.0, 4900.0, 6000.0)
PEDALS = (1.0, 0.7, 0.4, 0.0)     # full load down to motoring
RAMP_S = 1.0                      # output speed ramp to the next engine speed
HOLD_S = 2.5                      # each pedal held this long; the last MEAN_S of it is averaged
MEAN_S = 1.0


def _steady_points_scenario():
    """4th gear forced, lock-up closed, output dynos held so the engine runs at each speed; the pedal steps
    through PEDALS at every speed. Torque pulses off: the mean is then the mean torque itself."""
    p = paramset.load()
    gp, vp = p.bench.gearbox, p.model.vehicle
    overall = gp.gear_ratios[GEAR - 1] * gp.final_drive
    hold, pedal, windows = [], [], []
    t = 0.0
    for rpm in SPEEDS_RPM:
        w_wheel = rpm * np.pi / 30 / overall
        hold.append([t + RAMP_S if hold else 0.0, w_wheel])   # a ramp from the last speed (at t = 0: settling)
        t += RAMP_S
        for ped in PEDALS:
            pedal += [[t, ped], [t + HOLD_S - 0.01, ped]]
            windows.append((rpm, ped, t + HOLD_S - MEAN_S, t + HOLD_S))
            t += HOLD_S
        hold.append([t, w_wheel])
    w0 = hold[0][1]
    sc = scenario.parse({
        "name": "engine-map-points",
        "profile": {"pedal": pedal, "selector": [[0, "D"]]},
        "output_hold": hold,
        "events": [{"t_s": 0, "force_gear": GEAR}, {"t_s": 0, "torque_pulse": False}],
        "initial": {"speed_kmh": w0 * vp.wheel_radius_m * 3.6, "gear": GEAR},
        "duration_s": t,
        "recording": {"rate_hz": 4000},
    })
    return sc, windows


@pytest.fixture(scope="module")
def steady_points():
    sc, windows = _steady_points_scenario()
    return sim.simulate(sc).trace, windows


def test_steady_shaft_torque_equals_brake_torque_map(steady_points):
    tr, windows = steady_points
    ep = paramset.load().model.engine
    t = tr["time_s"]
    for rpm, ped, t0, t1 in windows:
        win = (t > t0) & (t <= t1)
        measured_rpm = np.mean(tr["engine_speed_rpm"][win])
        assert abs(measured_rpm - rpm) / rpm < 0.005, (rpm, ped, measured_rpm)   # speed held
        shaft = np.mean(tr["input_shaft_torque_nm"][win])    # tick mean (the trace is recorded every tick)
        expected = engine.map_torque(ep, measured_rpm * np.pi / 30, ped)
        assert abs(shaft - expected) <= 0.01 * abs(expected), (rpm, ped, shaft, expected)


def test_rev_limiter_hysteresis():
    """Fuel off above the redline, still off inside the band on the way down, back on below it."""
    ep = paramset.load().model.engine
    x = np.zeros(engine.N_STATE)
    red, band = ep.redline_rpm, ep.rev_limit_hysteresis_rpm
    assert 100.0 <= band <= 200.0
    seq = [(red - 10, False), (red + 1, True), (red - 10, True), (red - band + 5, True), (red + 5, True),
           (red - band + 5, True), (red - band - 1, False), (red - 10, False), (red + 1, True)]
    for rpm, cut in seq:
        assert engine.fuel_cut(ep, x, rpm) == cut, rpm


def test_rev_limiter_in_neutral_swings_through_the_band():
    """Full pedal in N: the engine runs into the limiter and swings between the redline and below the band
    (fuel stays off through it, then comes back)."""
    ep = paramset.load().model.engine
    sc = scenario.parse({"name": "rev-limit", "profile": {"pedal": [[0, 0], [0.5, 1.0], [6, 1.0]],
                                                         "selector": [[0, "N"]]},
                         "duration_s": 6, "recording": {"rate_hz": 1000}})
    tr = sim.simulate(sc).trace
    late = tr["time_s"] > 3.0
    rpm = tr["engine_speed_rpm"][late]
    assert rpm.max() < ep.redline_rpm + 300
    # the speed without its firing ripple swings through the band (without hysteresis it sat at the redline:
    # 6500-6502 rpm with a 10 rpm band) at under 4 cycles a second
    smooth = np.convolve(rpm, np.ones(50) / 50, mode="valid")   # 50 ms mean at 1 kHz
    band = ep.rev_limit_hysteresis_rpm
    assert smooth.max() > ep.redline_rpm
    assert ep.redline_rpm - band - 300 < smooth.min() < ep.redline_rpm - 0.8 * band
    mid = ep.redline_rpm - 0.5 * band
    cycles = np.count_nonzero((smooth[:-1] <= mid) & (smooth[1:] > mid))
    # in 3 s: 10 measured before the pump drag (obs. 7) loaded the engine in N, 14 after (the swing's rate is set
    # by the band and how fast the engine falls through it)
    assert 1 <= cycles <= 20, cycles
