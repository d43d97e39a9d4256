"""Driver with preview (DESIGN 3.4): a force demand from the schedule a preview time ahead (feed-forward)
plus PI on the speed error, mapped to accelerator or brake with a dead band and anti-windup.

The pedal comes from the engine map inverted at the present overall ratio (engine speed / wheel speed,
which a driver learns by feel), so the feed-forward is right in every gear without the driver model
knowing the gearbox.
"""

from numba import njit

from rt_worker.model import engine, vehicle
from rt_worker.model.engine import interp
from rt_worker.params import Param, ParamSpec

SPEC = ParamSpec("driver", [
    Param("preview_s", "s", 0.1, 5.0, "look-ahead of the feed-forward"),
    Param("lead_s", "s", 0.0, 2.0, "the speed error is taken against the schedule this far ahead"),
    Param("kp_n_per_mps", "N/(m/s)", 0.0, 1e5, "speed PI proportional gain"),
    Param("ki_n_per_m", "N/m", 0.0, 1e5, "speed PI integral gain"),
    Param("integral_max_n", "N", 0.0, 1e5, "integrator limit"),
    Param("deadband_n", "N", 0.0, 2000.0, "no pedal and no brake within this band around coasting"),
    Param("hold_brake", "-", 0.0, 1.0, "brake held at standstill"),
    Param("stop_speed_mps", "m/s", 0.0, 2.0, "below this with a zero schedule the driver holds"),
    Param("launch_ratio", "-", 1.0, 50.0, "overall ratio assumed below 1 m/s (1st gear, converter)"),
], __name__)

S_INTEGRAL = 0
S_STOP_VREF = 1     # a safe stop's speed ramp [m/s]
N_STATE = 2

# A safe stop brakes at most at this share of the road's peak friction: the braked wheels then stay well
# inside the tire's peak (no lock, no saturation) on any surface; on dry roads the stop's own bound is lower.
STOP_MU_SHARE = 0.5


@njit(cache=True, inline="always")
def schedule_speed(t_s, cyc_t, cyc_v):
    if cyc_t.shape[0] == 0 or t_s > cyc_t[cyc_t.shape[0] - 1]:
        return 0.0
    return interp(t_s, cyc_t, cyc_v)


@njit(cache=True, inline="always")
def control(p, ep, vp, bp_brake, x, t_s, v, grade, w_engine, cyc_t, cyc_v, dt):
    """(pedal 0..1, brake 0..1) to follow the schedule."""
    v_now = schedule_speed(t_s, cyc_t, cyc_v)
    v_ahead = schedule_speed(t_s + p.preview_s, cyc_t, cyc_v)
    if v_now < 0.01 and v_ahead < 0.01 and abs(v) < p.stop_speed_mps:
        x[S_INTEGRAL] = 0.0
        return 0.0, p.hold_brake
    r = vp.wheel_radius_m
    m_eff = vp.mass_kg + (2.0 * vp.front_wheel_inertia_kg_m2 + vp.rear_axle_inertia_kg_m2) / (r * r)
    a_ff = (v_ahead - v_now) / p.preview_s
    theta_load = vp.mass_kg * vehicle.G * grade / (1.0 + grade * grade) ** 0.5
    f_ff = m_eff * a_ff + vehicle.road_load(vp, v_now) + theta_load
    err = schedule_speed(t_s + p.lead_s, cyc_t, cyc_v) - v
    f = f_ff + p.kp_n_per_mps * err + x[S_INTEGRAL]
    # overall ratio engine/wheel; at launch the converter multiplies, so take a fixed estimate
    ratio = p.launch_ratio if v < 1.0 else min(max(w_engine * r / v, 1.0), p.launch_ratio)
    w_est = max(w_engine, ep.idle_speed_rpm * engine.RAD_S_PER_RPM)
    t_mot = engine.map_torque(ep, w_est, 0.0) - ep.friction_nm_s_rad * w_est
    f_coast = t_mot * ratio / r
    pedal = 0.0
    brake = 0.0
    saturated = False
    if f > f_coast + p.deadband_n:
        t_need = f * r / ratio + ep.friction_nm_s_rad * w_est
        t_full = engine.map_torque(ep, w_est, 1.0)
        t_zero = engine.map_torque(ep, w_est, 0.0)
        share = (t_need - t_zero) / max(t_full - t_zero, 1.0)
        if share >= 1.0:
            saturated = True
        pedal = min(max(share, 0.0), 1.0) ** (1.0 / ep.pedal_progression)
    elif f < f_coast - p.deadband_n:
        brake_full = (2.0 * bp_brake.front_torque_max_nm + bp_brake.rear_torque_max_nm) / r
        brake = (f_coast - f) / brake_full
        if brake >= 1.0:
            saturated = True
        brake = min(brake, 1.0)
    if not saturated:
        x[S_INTEGRAL] = min(max(x[S_INTEGRAL] + p.ki_n_per_m * err * dt, -p.integral_max_n),
                            p.integral_max_n)
    return pedal, brake


@njit(cache=True, inline="always")
def stop_brake(p, vp, bp_brake, x, v, grade, drive_n, mu_road, decel_mps2, dt):
    """Brake demand 0..1 during a safe stop, pedal 0: the car follows a ramp to rest at decel_mps2 (or
    STOP_MU_SHARE of the road's friction, if lower), the output dynos follow the car. Feed-forward of the
    forces on the car (the half-shafts' drive_n included) plus P on the ramp's speed error; held at rest."""
    a = min(decel_mps2, STOP_MU_SHARE * mu_road * vehicle.G)
    vr = x[S_STOP_VREF]
    vr = vr - a * dt if vr > a * dt else (vr + a * dt if vr < -a * dt else 0.0)
    x[S_STOP_VREF] = vr
    r = vp.wheel_radius_m
    m_eff = vp.mass_kg + (2.0 * vp.front_wheel_inertia_kg_m2 + vp.rear_axle_inertia_kg_m2) / (r * r)
    theta_load = vp.mass_kg * vehicle.G * grade / (1.0 + grade * grade) ** 0.5
    sgn = 1.0 if v >= 0.0 else -1.0
    f = m_eff * a + sgn * (drive_n - vehicle.road_load(vp, v) - theta_load) + p.kp_n_per_mps * (abs(v) - abs(vr))
    brake_full = (2.0 * bp_brake.front_torque_max_nm + bp_brake.rear_torque_max_nm) / r
    brake = min(max(f / brake_full, 0.0), 1.0)
    if vr == 0.0 and abs(v) < p.stop_speed_mps:
        brake = max(brake, p.hold_brake)
    return brake
