"""Every run starts at equilibrium (issue 13, obs. 3): no start-up jolt in any library scenario."""

import numpy as np
import pytest

from rt_worker import scenario, sim

TOL_NM = 5.0


def first_change_s(prog) -> float:
    """When the scenario first changes an input (the start's static window ends there, at most at 2 s)."""
    xs = (prog.pedal_t, prog.brake_t, prog.selector_t, prog.wheel_t, prog.ev_t, prog.mu_l_x, prog.mu_r_x,
          prog.grade_x)
    return min([2.0] + [float(x[x > 0.0].min()) for x in xs if np.any(x > 0.0)])


@pytest.mark.parametrize("name", scenario.library())
def test_start_halfshaft_torque_static(name):
    s = sim.Simulation(scenario.load(name), duration_s=2.0, record_rate_hz=4000)
    tr = s.run().trace
    window = tr["time_s"] <= first_change_s(s.prog)
    hs = (tr["halfshaft_torque_left_nm"] + tr["halfshaft_torque_right_nm"])[window]
    assert np.count_nonzero(window) > 1500           # at least 0.4 s judged (reverse shifts to R at 0.5 s)
    assert np.max(np.abs(hs - s.start_halfshaft_nm)) < TOL_NM
    # the engine holds its start speed (the old start sagged 700 -> 614 rpm at idle in D)
    rpm = tr["engine_speed_rpm"][window]
    assert np.max(np.abs(rpm - np.mean(rpm))) < 0.05 * np.mean(rpm)   # the firing ripple at idle is ~3 %


def test_start_in_d_carries_the_stall_torque(run):
    """At rest in D the start is not a torque-free state: the converter's idle stall torque is on the
    half-shafts (held by the brake), the engine at idle with the idle controller supplying the load."""
    s = sim.Simulation(scenario.load("ftp75"), duration_s=0.5)
    r = s.run()
    assert s.start_halfshaft_nm > 300.0
    assert abs(np.mean(r.trace["engine_speed_rpm"]) - s.params.model.engine.idle_speed_rpm) < 30.0
    assert abs(r.trace["vehicle_speed_kmh"]).max() < 0.05
