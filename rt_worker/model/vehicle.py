"""Vehicle body and wheels (DESIGN 3.4): two driven front wheels modelled separately, the rear axle
lumped, each wheel a hybrid automaton with the paper's two modes.

ROLL: the wheel's inertia is lumped into the vehicle (it turns at about v/r_e) and F_x follows from the
      wheel's moment balance; the band carries that force (tire.band_follow) and its kinematics give the
      slip speed, so the wheel speed r_e w = v + du/dt + (max(|v|, |r_e w|)/sigma) u is not locked to the
      body. The slip is what damps the driveline's shuffle mode (a car's ~0.05-0.15; locked, the
      half-shafts alone gave 0.034, issue 13 obs. 2): the tire acts as the band's spring C_x/sigma in
      series with the slip damper C_x/|v|. No stiff wheel-on-band dynamics (that mode, ~40 Hz, goes with
      the wheel's own inertia), so it is cheap and exact at speed.
SLIP: the wheel speed is a state, the elastic-band tire gives F_x. Used at low speed and whenever the
      force nears the friction limit (spin, lock).
Guards have hysteresis; the band state and the wheel speed carry over both ways, and SLIP->ROLL adds the
wheel's angular momentum to the body's.

Body: m dv/dt = sum F_x - (A + B|v|) sgn(v) - C v|v| - m g sin(theta), with the coastdown A/B/C as the
road load and the front axle load shifted by the longitudinal acceleration.
"""

import numpy as np
from numba import njit

from rt_worker.jit import helper
from rt_worker.model import brake, tire
from rt_worker.params import Param, ParamSpec

G = 9.80665

SPEC = ParamSpec("vehicle", [
    Param("mass_kg", "kg", 200.0, 10000.0, "test mass"),
    Param("coastdown_a_n", "N", 0.0, 2000.0, "road load A"),
    Param("coastdown_b_n_per_mps", "N/(m/s)", 0.0, 100.0, "road load B"),
    Param("coastdown_c_n_per_mps2", "N/(m/s)^2", 0.0, 10.0, "road load C"),
    Param("rolling_eps_mps", "m/s", 1e-4, 1.0, "speed over which A builds up (no chatter at v = 0)"),
    Param("wheel_radius_m", "m", 0.15, 0.6, "r_e, effective rolling radius"),
    Param("front_wheel_inertia_kg_m2", "kg m^2", 0.1, 10.0, "J_w of each front wheel"),
    Param("rear_axle_inertia_kg_m2", "kg m^2", 0.1, 20.0, "both rear wheels, lumped"),
    Param("wheelbase_m", "m", 1.5, 5.0, "L"),
    Param("cg_height_m", "m", 0.2, 2.0, "h, for load transfer"),
    Param("front_static_share", "-", 0.3, 0.8, "share of the weight on the front axle at rest"),
    Param("roll_to_slip_speed_mps", "m/s", 0.0, 10.0, "below |v| a ROLL wheel goes to SLIP"),
    Param("slip_to_roll_speed_mps", "m/s", 0.0, 20.0, "above |v| a SLIP wheel may go to ROLL"),
    Param("roll_to_slip_force_share", "-", 0.05, 1.0, "|F_x| above this share of mu F_z: to SLIP"),
    Param("slip_to_roll_force_share", "-", 0.01, 1.0, "|F_x| below this share of mu F_z: may ROLL"),
    Param("slip_to_roll_slip", "-", 0.001, 0.5, "|slip| below this: may ROLL"),
], __name__)


def validate(p, source):
    from rt_worker.params import ParamError
    if p.slip_to_roll_speed_mps <= p.roll_to_slip_speed_mps:
        raise ParamError(f"{source}: slip_to_roll_speed_mps must exceed roll_to_slip_speed_mps (hysteresis)")
    if p.slip_to_roll_force_share >= p.roll_to_slip_force_share:
        raise ParamError(f"{source}: slip_to_roll_force_share must be below roll_to_slip_force_share")


# the slip ratio's denominator floor: below walking pace the ratio says little (a wheel stopping at
# 1 km/h is "locked"), so it is taken relative to at least 0.5 m/s
SLIP_SPEED_FLOOR = 0.5
N_WHEELS = 3         # front left, front right, rear (lumped)
ROLL = 0.0
SLIP = 1.0
# per-wheel state
W_MODE = 0
W_OMEGA = 1          # [rad/s]
W_U = 2              # band deflection [m]
W_FX = 3             # longitudinal force [N]
W_SLIP = 4           # kinematic slip ratio [-]
W_FZ = 5             # normal load [N]
W_TBRAKE = 6         # brake torque [N m]
W_VS = 7             # slip speed r_e w - v [m/s]
N_WHEEL_STATE = 8
# body state
V_SPEED = 0          # [m/s]
V_DIST = 1           # [m]
V_ACCEL = 2          # [m/s^2]
N_BODY_STATE = 3


@helper
def wheel_inertia(p, i):
    return p.rear_axle_inertia_kg_m2 if i == 2 else p.front_wheel_inertia_kg_m2


@helper
def road_load(p, v):
    """Coastdown road load [N], opposing v; smooth through v = 0."""
    return (p.coastdown_a_n * v / (abs(v) + p.rolling_eps_mps) + p.coastdown_b_n_per_mps * v
            + p.coastdown_c_n_per_mps2 * v * abs(v))


@njit(cache=True)
def initial_state(p, body, wheels, brakes, v0):
    body[V_SPEED] = v0
    body[V_DIST] = 0.0
    body[V_ACCEL] = 0.0
    for i in range(N_WHEELS):
        wheels[i, W_MODE] = ROLL if abs(v0) > p.slip_to_roll_speed_mps else SLIP
        wheels[i, W_OMEGA] = v0 / p.wheel_radius_m
        wheels[i, W_U] = 0.0
        wheels[i, W_FX] = 0.0
        wheels[i, W_SLIP] = 0.0
        wheels[i, W_VS] = 0.0
        brakes[i, brake.S_STUCK] = 0.0
        brakes[i, brake.S_PHI] = 0.0
        brakes[i, brake.S_CAP] = 0.0


@helper
def step(p, tp, peaks, bp, body, wheels, brakes, shaft_l_nm, shaft_r_nm, brake_demand, mu_l, mu_r, mu_rear,
         grade, dt):
    r = p.wheel_radius_m
    v = body[V_SPEED]
    # road angle theta = arctan(grade): cos = 1/sqrt(1 + grade^2), sin = grade cos (one sqrt, no trig)
    cos_t = 1.0 / np.sqrt(1.0 + grade * grade)
    sin_t = grade * cos_t
    mg = p.mass_kg * G
    # axle loads, with last tick's acceleration (no algebraic loop)
    f_front = mg * cos_t * p.front_static_share - p.mass_kg * (body[V_ACCEL] + G * sin_t) \
        * p.cg_height_m / p.wheelbase_m
    f_front = min(max(f_front, 0.0), mg)
    wheels[0, W_FZ] = 0.5 * f_front
    wheels[1, W_FZ] = 0.5 * f_front
    wheels[2, W_FZ] = mg * cos_t - f_front

    m_eff = p.mass_kg
    force = -road_load(p, v) - mg * sin_t
    for i in range(N_WHEELS):
        t_drive = shaft_l_nm if i == 0 else (shaft_r_nm if i == 1 else 0.0)
        cap = brake_demand * (bp.rear_torque_max_nm if i == 2 else bp.front_torque_max_nm)
        mu_pk = mu_l if i == 0 else (mu_r if i == 1 else mu_rear)
        j = wheel_inertia(p, i)
        if wheels[i, W_MODE] == SLIP:
            w = wheels[i, W_OMEGA]
            t_b = brake.torque(bp, brakes[i], w, cap, dt)
            u_old = wheels[i, W_U]
            wheels[i, W_U] = tire.band_step(tp, u_old, r * w - v, v, dt)
            fx = tire.band_force(tp, peaks, wheels[i, W_U], (wheels[i, W_U] - u_old) / dt, wheels[i, W_FZ], mu_pk)
            wheels[i, W_OMEGA] = w + dt * (t_drive - fx * r - t_b) / j
            wheels[i, W_FX] = fx
            force += fx
        else:
            t_b = brake.torque(bp, brakes[i], wheels[i, W_OMEGA], cap, dt)
            m_eff += j / (r * r)
            force += (t_drive - t_b) / r
        wheels[i, W_TBRAKE] = t_b
    a = force / m_eff
    body[V_ACCEL] = a
    v_new = v + dt * a
    body[V_SPEED] = v_new
    body[V_DIST] += dt * v_new

    for i in range(N_WHEELS):
        mu_pk = mu_l if i == 0 else (mu_r if i == 1 else mu_rear)
        j = wheel_inertia(p, i)
        fz = wheels[i, W_FZ]
        if wheels[i, W_MODE] == ROLL:
            t_drive = shaft_l_nm if i == 0 else (shaft_r_nm if i == 1 else 0.0)
            # wheel moment balance J w' = T_drive - T_brake - F_x r with w' = a / r (rolls):
            # F_x = (T_drive - T_brake)/r - J a / r^2; [kg m^2][m/s^2]/[m^2] = N (issue 13, obs. 8)
            fx = (t_drive - wheels[i, W_TBRAKE]) / r - j * a / (r * r)
            wheels[i, W_FX] = fx
            # the band takes that force; its kinematics du/dt = v_s - rate u give the slip speed, the
            # rate from last tick's wheel speed (band_step's inverse)
            u_old = wheels[i, W_U]
            wheels[i, W_U] = tire.band_follow(tp, peaks, u_old, fx, fz, mu_pk, tire.initial_slope(tp, peaks, mu_pk),
                                              dt)
            rate = tire.relaxation_rate(tp, v_new, r * wheels[i, W_OMEGA] - v_new)
            wheels[i, W_VS] = (wheels[i, W_U] - u_old) / dt + rate * wheels[i, W_U]
            wheels[i, W_OMEGA] = (v_new + wheels[i, W_VS]) / r
            if abs(v_new) < p.roll_to_slip_speed_mps or abs(fx) > p.roll_to_slip_force_share * mu_pk * fz:
                wheels[i, W_MODE] = SLIP
        else:
            fx = wheels[i, W_FX]
            w = wheels[i, W_OMEGA]
            kin = (r * w - v_new) / max(abs(r * w), abs(v_new), SLIP_SPEED_FLOOR)
            if (abs(v_new) > p.slip_to_roll_speed_mps and abs(kin) < p.slip_to_roll_slip
                    and abs(fx) < p.slip_to_roll_force_share * mu_pk * fz):
                # momentum reset: the wheel's angular momentum joins the body's
                m_roll = p.mass_kg
                for k in range(N_WHEELS):
                    if wheels[k, W_MODE] == ROLL:
                        m_roll += wheel_inertia(p, k) / (r * r)
                v_new = (m_roll * v_new + j * w / r) / (m_roll + j / (r * r))
                body[V_SPEED] = v_new
                wheels[i, W_MODE] = ROLL
                # the wheel keeps its speed (the dyno setpoint stays continuous), the band its state
                wheels[i, W_VS] = r * w - v_new
    # ROLL wheels keep their slip speed on the (possibly reset) body speed
    v_new = body[V_SPEED]
    for i in range(N_WHEELS):
        if wheels[i, W_MODE] == ROLL:
            wheels[i, W_OMEGA] = (v_new + wheels[i, W_VS]) / r
        w = wheels[i, W_OMEGA]
        wheels[i, W_VS] = r * w - v_new
        wheels[i, W_SLIP] = (r * w - v_new) / max(abs(r * w), abs(v_new), SLIP_SPEED_FLOOR)
    return v_new
