"""Issue 13, observations 1 and 8: inertia compensation (eq. 2) must not take the shuffle mode's damping
away when the pulse is on, and ROLL's wheel inertia term must be a force."""

from functools import cache

import numpy as np
import pytest

from rt_worker import paramset
from rt_worker.analysis.damping_runs import bench_scenario, measure
from rt_worker.model import vehicle


@cache
def _zeta(rpm: float, pulse: bool, j_motor_eq_je: bool) -> float:
    m = measure(bench_scenario(rpm, pulse, j_motor_eq_je))
    assert m["locked"] and m["gear"] == 3.0     # the operating point the figure is meant for
    assert m["r2"] > 0.9                         # a mode was there to fit
    return m["zeta"]


@pytest.mark.parametrize("rpm", [1150.0, 1600.0, 3000.0])
def test_pulse_keeps_the_shuffle_mode_damping(rpm):
    """Pedal step in 3rd, lock-up closed, outputs held: with the pulse on the damping ratio is that of the
    pulse off (a delay in eq. 2's shaft torque made it nil at 1150-1250 rpm) and that of a bench whose rotor
    has the engine's inertia (no compensation at all)."""
    off, on, je = _zeta(rpm, False, False), _zeta(rpm, True, False), _zeta(rpm, True, True)
    assert abs(on - off) < 0.005, (on, off)
    assert abs(on - je) < 0.10 * je, (on, je)


def test_roll_wheel_inertia_term_is_a_force():
    """ROLL: J w' = T_drive - T_brake - F_x r with w' = a/r, so F_x = (T_drive - T_brake)/r - J a/r^2. The
    wheels' forces must then add up to what accelerates the body: m a = sum F_x - road load (flat road)."""
    p = paramset.load().model
    vp = p.vehicle
    body = np.zeros(vehicle.N_BODY_STATE)
    wheels = np.zeros((vehicle.N_WHEELS, vehicle.N_WHEEL_STATE))
    brakes = np.zeros((vehicle.N_WHEELS, 2))
    v0 = 10.0
    vehicle.initial_state(vp, body, wheels, brakes, v0)
    assert np.all(wheels[:, vehicle.W_MODE] == vehicle.ROLL)
    t_shaft = 400.0
    vehicle.step(vp, p.tire, p.tire_peaks, p.brake, body, wheels, brakes, t_shaft, t_shaft, 0.0, 1.0, 1.0, 1.0,
                 0.0, 250e-6)
    assert np.all(wheels[:, vehicle.W_MODE] == vehicle.ROLL)
    a = body[vehicle.V_ACCEL]
    assert a > 1.0                                               # a real acceleration for J to act on
    r = vp.wheel_radius_m
    want = t_shaft / r - vp.front_wheel_inertia_kg_m2 * a / r**2
    assert wheels[0, vehicle.W_FX] == pytest.approx(want, rel=1e-9)
    total = wheels[:, vehicle.W_FX].sum()
    assert total == pytest.approx(vp.mass_kg * a + vehicle.road_load(vp, v0), rel=1e-6)
