"""Driver with preview (DESIGN 3.4): a force demand from the schedule a preview time ahead (feed-forward)
plus PI on the speed error, mapped to accelerator or brake with a dead band and anti-windup.

The pedal comes from the engine map inverted at the present overall ratio (engine speed / wheel speed,
which a driver learns by feel), so the feed-forward is right in every gear without the driver model
knowing the gearbox. Off the pedal the driver feels what the car does by itself: the coast force is the
measured half-shaft force, low-passed. At low speed in D that is the converter's creep push, which the
map estimate (engine braking through the ratio) had with the wrong sign, so the car crept at 2-3 km/h
against a light brake at every stop.

At a stop (schedule 0 now and a preview ahead) the driver brakes the car to rest on a speed ramp that
eases off near zero (a soft stop: the brake does not lock the wheels at 1 km/h and the tire does not spring
the car back), then holds it with the hold brake. Like a foot, the brake moves at a limited rate.
"""

import math

from rt_worker.jit import helper
from rt_worker.model import engine, vehicle
from rt_worker.model.engine import interp_near
from rt_worker.params import Param, ParamSpec

SPEC = ParamSpec("driver", [
    Param("preview_s", "s", 0.1, 5.0, "look-ahead of the feed-forward"),
    Param("lead_s", "s", 0.0, 2.0, "the speed error is taken against the schedule this far ahead"),
    Param("kp_n_per_mps", "N/(m/s)", 0.0, 1e5, "speed PI proportional gain"),
    Param("ki_n_per_m", "N/m", 0.0, 1e5, "speed PI integral gain"),
    Param("integral_max_n", "N", 0.0, 1e5, "integrator limit"),
    Param("deadband_n", "N", 0.0, 2000.0, "no pedal and no brake within this band around coasting"),
    Param("hold_brake", "-", 0.0, 1.0, "brake held at standstill"),
    Param("stop_speed_mps", "m/s", 0.0, 2.0, "below this, at the end of a stop ramp, the driver holds"),
    Param("launch_ratio", "-", 1.0, 50.0, "overall ratio assumed below 1 m/s (1st gear, converter)"),
    Param("stop_decel_mps2", "m/s^2", 0.2, 5.0, "deceleration of the driver's stop ramp"),
    Param("stop_ease_mps", "m/s", 0.0, 2.0, "below this the stop ramp's deceleration falls in proportion"),
    Param("brake_rate_per_s", "1/s", 0.1, 100.0, "fastest change of the brake demand"),
    Param("coast_filter_s", "s", 0.0, 2.0, "time constant of the felt coast force"),
], __name__)

S_INTEGRAL = 0
S_STOP_VREF = 1     # the speed ramp of a stop (the driver's or a safe stop's) [m/s]
S_STOPPING = 2      # at a stop of the schedule: 1 while the driver brings the car to rest, 2 once it holds it
S_BRAKE = 3         # brake demand last tick [-]
S_PEDAL = 4         # pedal last tick [-]
S_COAST_N = 5       # felt coast force [N]
S_CUR_NOW = 6       # schedule cursors (interp_near hints): the cycle's index at t, t + preview, t + lead
S_CUR_AHEAD = 7
S_CUR_LEAD = 8
N_STATE = 9

# below this share of stop_ease_mps the ramp ends at 0 (its tail is exponential)
RAMP_END_SHARE = 0.05

# A safe stop brakes at most at this share of the road's peak friction: the braked wheels then stay well
# inside the tire's peak (no lock, no saturation) on any surface; on dry roads the stop's own bound is lower.
STOP_MU_SHARE = 0.5


@helper
def schedule_speed(t_s, cyc_t, cyc_v, x, cursor):
    """The cycle's speed at t_s; x[cursor] keeps the index found, so the next tick's search is a step."""
    if cyc_t.shape[0] == 0 or t_s > cyc_t[cyc_t.shape[0] - 1]:
        return 0.0
    v, lo = interp_near(t_s, cyc_t, cyc_v, int(x[cursor]))
    x[cursor] = lo
    return v


@helper
def control(p, ep, vp, bp_brake, x, t_s, v, grade, w_engine, drive_n, cyc_t, cyc_v, dt):
    """(pedal 0..1, brake 0..1) to follow the schedule; drive_n is the half-shafts' measured force [N]."""
    v_now = schedule_speed(t_s, cyc_t, cyc_v, x, S_CUR_NOW)
    v_ahead = schedule_speed(t_s + p.preview_s, cyc_t, cyc_v, x, S_CUR_AHEAD)
    r = vp.wheel_radius_m
    # overall ratio engine/wheel; at launch the converter multiplies, so take a fixed estimate
    ratio = p.launch_ratio if v < 1.0 else min(max(w_engine * r / v, 1.0), p.launch_ratio)
    w_est = max(w_engine, ep.idle_speed_rpm * engine.RAD_S_PER_RPM)
    if x[S_PEDAL] > 0.0:   # on the pedal: engine braking through the ratio, the estimate to lift off with
        x[S_COAST_N] = engine.map_torque(ep, w_est, 0.0) * ratio / r
    else:
        x[S_COAST_N] += dt / max(p.coast_filter_s, dt) * (drive_n - x[S_COAST_N])
    f_coast = x[S_COAST_N]
    pedal = 0.0
    brake = 0.0
    if v_now < 0.01 and v_ahead < 0.01:
        if x[S_STOPPING] == 0.0:
            x[S_STOPPING] = 1.0
            x[S_STOP_VREF] = v
        x[S_INTEGRAL] = 0.0
        brake = ramp_brake(p, vp, bp_brake, x, v, grade, f_coast, p.stop_decel_mps2, p.stop_ease_mps, dt)
        if x[S_STOP_VREF] == 0.0 and abs(v) < p.stop_speed_mps:
            x[S_STOPPING] = 2.0
        if x[S_STOPPING] == 2.0:
            # held: the foot stays on the hold brake until the schedule moves (the tire's compliance lets the
            # car rock by a few mm/s, and letting go whenever it did made a 2.5 Hz brake-and-creep cycle)
            brake = max(brake, p.hold_brake)
    else:
        x[S_STOPPING] = 0.0
        m_eff = vp.mass_kg + (2.0 * vp.front_wheel_inertia_kg_m2 + vp.rear_axle_inertia_kg_m2) / (r * r)
        a_ff = (v_ahead - v_now) / p.preview_s
        theta_load = vp.mass_kg * vehicle.G * grade / math.sqrt(1.0 + grade * grade)
        f_ff = m_eff * a_ff + vehicle.road_load(vp, v_now) + theta_load
        err = schedule_speed(t_s + p.lead_s, cyc_t, cyc_v, x, S_CUR_LEAD) - v
        f = f_ff + p.kp_n_per_mps * err + x[S_INTEGRAL]
        saturated = False
        if f > f_coast + p.deadband_n:
            t_need = f * r / ratio
            t_zero, t_full = engine.map_bounds(ep, w_est)
            share = (t_need - t_zero) / max(t_full - t_zero, 1.0)
            if share >= 1.0:
                saturated = True
            pedal = engine.share_pedal(ep, min(max(share, 0.0), 1.0))
        elif f < f_coast - p.deadband_n:
            brake = (f_coast - f) / brake_full_n(vp, bp_brake)
            if brake >= 1.0:
                saturated = True
            brake = min(brake, 1.0)
        if not saturated:
            x[S_INTEGRAL] = min(max(x[S_INTEGRAL] + p.ki_n_per_m * err * dt, -p.integral_max_n),
                                p.integral_max_n)
    d_max = p.brake_rate_per_s * dt
    x[S_BRAKE] = min(max(brake, x[S_BRAKE] - d_max), x[S_BRAKE] + d_max)
    x[S_PEDAL] = pedal
    return pedal, x[S_BRAKE]


@helper
def brake_full_n(vp, bp_brake):
    """Braking force of all wheels at full demand [N]."""
    return (2.0 * bp_brake.front_torque_max_nm + bp_brake.rear_torque_max_nm) / vp.wheel_radius_m


@helper
def ramp_brake(p, vp, bp_brake, x, v, grade, drive_n, a_max, v_ease, dt):
    """Brake demand 0..1 that takes the car to rest on the speed ramp x[S_STOP_VREF], pedal 0: feed-forward
    of the forces on the car (the half-shafts' drive_n included) plus P on the ramp's speed error; the hold
    brake at the ramp's end. The ramp falls at a_max, below v_ease at a_max vr/v_ease (exponential, ends at
    RAMP_END_SHARE v_ease), so the car arrives at rest with almost no deceleration left to spring back from."""
    vr = abs(x[S_STOP_VREF])
    a = a_max * min(vr / v_ease, 1.0) if v_ease > 0.0 else a_max
    vr = vr - a * dt if vr > max(a * dt, RAMP_END_SHARE * v_ease) else 0.0
    x[S_STOP_VREF] = vr if x[S_STOP_VREF] >= 0.0 else -vr
    r = vp.wheel_radius_m
    m_eff = vp.mass_kg + (2.0 * vp.front_wheel_inertia_kg_m2 + vp.rear_axle_inertia_kg_m2) / (r * r)
    theta_load = vp.mass_kg * vehicle.G * grade / math.sqrt(1.0 + grade * grade)
    sgn = 1.0 if v >= 0.0 else -1.0
    f = m_eff * a + sgn * (drive_n - vehicle.road_load(vp, v) - theta_load) + p.kp_n_per_mps * (abs(v) - vr)
    brake = min(max(f / brake_full_n(vp, bp_brake), 0.0), 1.0)
    if vr == 0.0 and abs(v) < p.stop_speed_mps:
        brake = max(brake, p.hold_brake)
    return brake


@helper
def stop_brake(p, vp, bp_brake, x, v, grade, drive_n, mu_road, decel_mps2, dt):
    """Brake demand 0..1 during a safe stop, pedal 0: the car follows a ramp to rest at decel_mps2 (or
    STOP_MU_SHARE of the road's friction, if lower), the output dynos follow the car; held at rest."""
    return ramp_brake(p, vp, bp_brake, x, v, grade, drive_n, min(decel_mps2, STOP_MU_SHARE * mu_road * vehicle.G),
                      0.0, dt)
