"""Issue 13, observation 9 (traction slip is Burckhardt's, (r w - v)/max(|v|, |r w|)) and the ROLL tire's slip
against a SLIP wheel's (observations 2 and 8)."""

import numpy as np
import pytest

from rt_worker import paramset
from rt_worker.model import tire, vehicle

DT = 250e-6


@pytest.mark.parametrize("v, rw, want", [(10.0, 20.0, 0.5), (10.0, 5.0, -0.5), (-10.0, -20.0, -0.5),
                                         (-10.0, -5.0, 0.5), (10.0, 10.5, 0.5 / 10.5)])
def test_band_steady_slip_is_burckhardts(v, rw, want):
    """du/dt = v_s - (max(|v|, |r w|)/sigma) u settles on u/sigma = (r w - v)/max(|v|, |r w|): 0.5 for a wheel
    spinning at twice the road speed (relaxed at |v| alone it read 1.0), -0.5 braking at half of it."""
    tp = paramset.load().model.tire
    u = 0.0
    for _ in range(20000):       # 5 s, many relaxation times
        u = tire.band_step(tp, u, rw - v, v, DT)
    assert u / tp.relaxation_length_m == pytest.approx(want, rel=1e-9)


def _wheels(p, v0, mode):
    body = np.zeros(vehicle.N_BODY_STATE)
    wheels = np.zeros((vehicle.N_WHEELS, vehicle.N_WHEEL_STATE))
    brakes = np.zeros((vehicle.N_WHEELS, 2))
    vehicle.initial_state(p.vehicle, body, wheels, brakes, v0)
    wheels[:, vehicle.W_MODE] = mode
    return body, wheels, brakes


def _step(p, body, wheels, brakes, t_shaft, mu=1.0):
    vehicle.step(p.vehicle, p.tire, p.tire_peaks, p.brake, body, wheels, brakes, t_shaft, t_shaft, 0.0, mu, mu, mu,
                 0.0, DT)


def test_traced_slip_and_force_of_a_wheel_spinning_at_twice_road_speed():
    """A front wheel held at r w = 2 v (as a dyno could hold it) on dry asphalt: the trace reads slip 0.5, the
    band settles there too, and the force is dry Burckhardt's mu(0.5) = 1.02 of the load (not mu(1) = 0.76)."""
    p = paramset.load().model
    r = p.vehicle.wheel_radius_m
    dry = tire.surface_peak(p.tire, 3)
    body, wheels, brakes = _wheels(p, 5.0, vehicle.SLIP)
    for _ in range(2000):        # 0.5 s, 20 relaxation times at max(|v|, |r w|)/sigma = 40 1/s
        body[vehicle.V_SPEED] = 5.0
        body[vehicle.V_ACCEL] = 0.0
        wheels[:2, vehicle.W_OMEGA] = 10.0 / r
        t_hold = wheels[0, vehicle.W_FX] * r    # the torque that holds the wheel's speed against the tire
        vehicle.step(p.vehicle, p.tire, p.tire_peaks, p.brake, body, wheels, brakes, t_hold, t_hold, 0.0, dry, dry,
                     dry, 0.0, DT)
    assert wheels[0, vehicle.W_MODE] == vehicle.SLIP
    assert wheels[0, vehicle.W_SLIP] == pytest.approx(0.5, rel=0.01)
    assert wheels[0, vehicle.W_U] / p.tire.relaxation_length_m == pytest.approx(0.5, rel=0.01)
    mu_half = tire.surface_mu(p.tire, 3, 0.5)
    assert mu_half == pytest.approx(1.02, abs=0.005)
    assert wheels[0, vehicle.W_FX] / wheels[0, vehicle.W_FZ] == pytest.approx(mu_half, rel=0.01)


def test_roll_tire_slips_and_pulls_like_a_slip_wheel():
    """Constant drive torque, 0.5 s from 10 m/s: the ROLL wheel (inertia lumped, band on the moment balance's
    force) and a SLIP wheel (inertia and band integrated) must agree on the tire force, J w' = T - F r with
    w' = a/r, F = T/r - J a/r^2 (with J a/r it would be 8 N off), and on the slip the force needs (ROLL was
    locked to the body, slip 0, before issue 13)."""
    p = paramset.load().model
    p_slip = paramset.load(overrides={"vehicle.slip_to_roll_speed_mps": 20.0,
                                      "vehicle.roll_to_slip_speed_mps": 10.0}).model
    runs = {}
    for name, pp, mode in (("roll", p, vehicle.ROLL), ("slip", p_slip, vehicle.SLIP)):
        body, wheels, brakes = _wheels(pp, 10.0, mode)
        for _ in range(2000):
            _step(pp, body, wheels, brakes, 400.0)
        assert np.all(wheels[:2, vehicle.W_MODE] == mode)
        runs[name] = (body.copy(), wheels.copy())
    (b_roll, w_roll), (b_slip, w_slip) = runs["roll"], runs["slip"]
    r = p.vehicle.wheel_radius_m
    a = b_roll[vehicle.V_ACCEL]
    assert a > 1.0
    assert w_roll[0, vehicle.W_FX] == pytest.approx(w_slip[0, vehicle.W_FX], abs=1.0)
    assert w_roll[0, vehicle.W_FX] == pytest.approx(400.0 / r - p.vehicle.front_wheel_inertia_kg_m2 * a / r**2,
                                                    abs=1e-6)
    assert w_slip[0, vehicle.W_SLIP] > 0.003                     # a real traction slip, about F / C_x
    assert w_roll[0, vehicle.W_SLIP] == pytest.approx(w_slip[0, vehicle.W_SLIP], rel=0.02)
    # the same body motion; the SLIP wheels also store the slip's spin, J v_s / r^2 of momentum (5e-4 m/s)
    assert b_roll[vehicle.V_SPEED] == pytest.approx(b_slip[vehicle.V_SPEED], abs=2e-3)
