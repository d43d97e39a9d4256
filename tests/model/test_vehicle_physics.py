"""Vehicle, tire automaton, brakes: DESIGN 3.4 must-shows."""

import numpy as np
from scipy.integrate import solve_ivp

from rt_worker import paramset
from rt_worker.model.vehicle import G


def test_coastdown_follows_analytic_road_load(run):
    r = run("coastdown")
    tr = r.trace
    p = paramset.load()
    vp, gp = p.model.vehicle, p.bench.gearbox
    rad = vp.wheel_radius_m
    # everything that turns with the wheels in neutral: wheels, differential, side gears
    m_eff = vp.mass_kg + (2 * vp.front_wheel_inertia_kg_m2 + vp.rear_axle_inertia_kg_m2
                          + gp.carrier_inertia_kg_m2 + 2 * gp.side_gear_inertia_kg_m2) / rad**2

    def road(t, v):
        return [-(vp.coastdown_a_n + vp.coastdown_b_n_per_mps * v[0] + vp.coastdown_c_n_per_mps2 * v[0] ** 2)
                / m_eff]

    ref = solve_ivp(road, (0, tr["time_s"][-1]), [100 / 3.6], t_eval=tr["time_s"], rtol=1e-10).y[0]
    v = tr["vehicle_speed_kmh"] / 3.6
    assert v[-1] < 0.65 * v[0]   # it really coasted down
    assert np.max(np.abs(v - ref) / ref) < 0.01


def test_wheel_spin_on_ice(run):
    r = run("wheel-spin")
    tr = r.trace
    level = (tr["time_s"] > 2.0) & (tr["time_s"] < 5.0) & (tr["grade_pct"] == 0.0)
    assert np.all(tr["pedal"][level] == 1.0)
    assert np.min(tr["wheel_slip_left"][level]) > 0.2
    assert np.min(tr["wheel_slip_right"][level]) > 0.2
    mu = tr["mu_left"][level]
    assert np.max(tr["acceleration_mps2"][level]) <= np.max(mu) * G
    assert np.mean(tr["acceleration_mps2"][level]) > 0.0   # it still moves forward
    # on the 6 % incline the ice cannot hold the car up: it slides back (acceleration < 0)
    uphill = (tr["time_s"] > 7.0) & (tr["time_s"] < 9.0)
    assert np.mean(tr["acceleration_mps2"][uphill]) < 0.0


def test_split_mu_launch_open_differential(run):
    r = run("split-mu")
    tr = r.trace
    drive = tr["time_s"] > 2.0
    assert np.min(tr["wheel_slip_left"][drive]) > 0.2        # low-mu wheel spins
    assert np.max(np.abs(tr["wheel_slip_right"][drive])) < 0.05
    # the open differential gives both sides the same torque: the spinning side limits the grip side
    tl = tr["halfshaft_torque_left_nm"][drive]
    tr_ = tr["halfshaft_torque_right_nm"][drive]
    assert np.allclose(np.mean(tl), np.mean(tr_), rtol=0.02)
    vp = paramset.load().model.vehicle
    fz_left = 0.5 * vp.front_static_share * vp.mass_kg * G
    grip_left = tr["mu_left"][0] * fz_left * vp.wheel_radius_m
    assert np.mean(tr_) < 1.5 * grip_left
    assert np.mean(tr["tire_force_right_n"][drive]) < 0.3 * tr["mu_right"][0] * fz_left


def test_unequal_halfshafts_give_unequal_transient_torque(run):
    def diff(r):
        tr = r.trace
        return np.abs(tr["halfshaft_torque_left_nm"] - tr["halfshaft_torque_right_nm"]), tr

    d_unequal, tr = diff(run("shift-quality"))
    left_k = paramset.load().bench.output_dyno.halfshaft_stiffness_left_nm_rad
    d_equal, _ = diff(run("shift-quality", None, (("output_dyno.halfshaft_stiffness_right_nm_rad", left_k),
                                                  ("output_dyno.halfshaft_damping_right_nm_s_rad", 15.0))))
    steady = (tr["time_s"] > 16.0) & (tr["time_s"] < 17.5) & (tr["shift_phase"] == 0)
    assert np.max(d_unequal) > 10.0 * np.mean(d_unequal[steady])   # transients twist them differently
    assert np.max(d_unequal) > 1.0
    assert np.max(d_equal) < 0.2 * np.max(d_unequal)               # and it is the unequal shafts doing it


def test_reverse_launch_and_stops_through_zero(run):
    r = run("reverse")
    tr = r.trace
    assert not r.summary["nonfinite"]
    assert np.min(tr["vehicle_speed_kmh"]) < -5.0   # it really reversed
    assert np.max(tr["vehicle_speed_kmh"]) > 5.0    # and then drove forward
    for c in ("wheel_slip_left", "wheel_slip_right", "tire_force_left_n", "halfshaft_torque_left_nm"):
        assert np.all(np.isfinite(tr[c]))
    # no chatter while stopped on the brake: speed stays put once at rest
    held = (tr["time_s"] > 7.5) & (tr["time_s"] < 8.9)
    v = tr["vehicle_speed_kmh"][held]
    assert np.max(np.abs(v)) < 0.05
    late = (tr["time_s"] > 8.0) & (tr["time_s"] < 8.9)      # and any residual motion dies out
    assert np.max(np.abs(tr["vehicle_speed_kmh"][late])) < 0.005
    end = tr["time_s"] > 17.0
    assert np.max(np.abs(tr["vehicle_speed_kmh"][end])) < 0.05


def test_braked_car_holds_on_20_percent_grade(run):
    r = run("grade-hold")
    tr = r.trace
    assert tr["grade_pct"][0] == 20.0
    settled = tr["time_s"] > 3.0
    x = tr["distance_m"][settled]
    assert abs(x[-1] - x[0]) < 1e-4          # no creep over 7 s
    assert np.max(np.abs(tr["vehicle_speed_kmh"][settled])) < 1e-3
