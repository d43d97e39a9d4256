"""The model side: what runs on the real-time target every 250 us (DESIGN 3). It reads the Bench
measurements and the TCU's CAN signals, steps driver, ECU, engine and vehicle, and writes the Bench
setpoints and the ECU's CAN signals. It never sees the plant: only the Bench signals.
"""

from typing import NamedTuple

import numpy as np
from numba import njit

from rt_worker.bench import interface as bi
from rt_worker.jit import helper
from rt_worker.model import brake, driver, ecu, engine, vehicle
from rt_worker.model.can_link import ECU_TX, TCU_TX
from rt_worker.model.engine import RAD_S_PER_RPM, interp
from rt_worker.model.torque_pulse import kc_bracket, kc_value
from rt_worker.safety import all_finite

# CAN signal positions (the order is the DBC contract in can_link.py)
TX_SPEED = ECU_TX.index("engine_speed_rpm")
TX_TORQUE = ECU_TX.index("engine_torque_actual_nm")
TX_TORQUE_REQ = ECU_TX.index("engine_torque_requested_nm")
TX_PEDAL = ECU_TX.index("pedal_pct")
TX_GEAR_REQ = ECU_TX.index("gear_request")
TX_SELECTOR = ECU_TX.index("selector")
TX_ACK = ECU_TX.index("torque_reduction_ack")
TX_CUT = ECU_TX.index("torque_cut_applied_nm")
RX_GEAR = TCU_TX.index("gear_actual")
RX_TARGET = TCU_TX.index("shift_target_gear")
RX_PHASE = TCU_TX.index("shift_phase")
RX_REQ = TCU_TX.index("torque_reduction_request")

EV_MISFIRE = 1      # value: cylinder, 0 = off
EV_PULSE = 2        # value: 1 on, 0 off
EV_FORCE_GEAR = 3   # value: gear to hold, 0 = shift maps again


class ModelParams(NamedTuple):
    engine: tuple
    ecu: tuple
    cut: tuple
    tire: tuple
    tire_peaks: np.ndarray        # peak mu of the reference surfaces (tire.surface_peaks)
    brake: tuple
    vehicle: tuple
    driver: tuple
    kc_speed_rpm: np.ndarray
    kc_pedal: np.ndarray
    kc_table: np.ndarray          # (n_basis, n_speed, n_pedal)
    motor_inertia_kg_m2: float    # the input dyno's J_motor, for inertia compensation (eq. 2)


class Program(NamedTuple):
    """A scenario compiled to arrays (scenario.py builds it)."""
    closed_loop: bool             # True: the driver follows cyc_t/cyc_v; False: open-loop profiles
    hold_output: bool             # True: output dynos follow wheel_t/wheel_v, no vehicle model
    cyc_t: np.ndarray
    cyc_v: np.ndarray
    pedal_t: np.ndarray
    pedal_v: np.ndarray
    brake_t: np.ndarray
    brake_v: np.ndarray
    selector_t: np.ndarray
    selector_v: np.ndarray
    wheel_t: np.ndarray
    wheel_v: np.ndarray
    schedule_by_distance: bool
    mu_l_x: np.ndarray
    mu_l_y: np.ndarray
    mu_r_x: np.ndarray
    mu_r_y: np.ndarray
    grade_x: np.ndarray
    grade_y: np.ndarray
    ev_t: np.ndarray
    ev_kind: np.ndarray
    ev_value: np.ndarray


class ModelState(NamedTuple):
    engine: np.ndarray
    ecu: np.ndarray
    driver: np.ndarray
    body: np.ndarray
    wheels: np.ndarray
    brakes: np.ndarray
    misc: np.ndarray          # M_* below
    out: np.ndarray           # this tick's values for the recorder (O_*)


M_EV_NEXT = 0
M_MISFIRE = 1
M_PULSE_ON = 2
M_FORCED_GEAR = 3
M_MU_L_SET = 4      # live overrides of the schedules (the operator's `set` during a run); NaN = follow it
M_MU_R_SET = 5
M_GRADE_SET = 6     # [%]
M_STOPPING = 7      # 1 once the model side is in its stop mode (step's stop_mps2 > 0)
N_MISC = 8

O_PEDAL, O_BRAKE, O_SELECTOR, O_MU_L, O_MU_R, O_GRADE, O_TMEAN, O_CUT, O_TSET, O_GEAR_REQ, O_VREF = range(11)
N_OUT = 11


def make_state() -> ModelState:
    return ModelState(np.zeros(engine.N_STATE), np.zeros(ecu.N_STATE), np.zeros(driver.N_STATE),
                      np.zeros(vehicle.N_BODY_STATE), np.zeros((vehicle.N_WHEELS, vehicle.N_WHEEL_STATE)),
                      np.zeros((vehicle.N_WHEELS, brake.N_STATE)), _misc(), np.zeros(N_OUT))


def _misc() -> np.ndarray:
    m = np.zeros(N_MISC)
    m[[M_MU_L_SET, M_MU_R_SET, M_GRADE_SET]] = np.nan
    return m


@helper
def schedule_value(xs, ys, at, default):
    if xs.shape[0] == 0:
        return default
    return interp(at, xs, ys)


@helper
def step_value(xs, ys, at, default):
    """Piecewise-constant profile (selector): the last value at or before `at`."""
    v = default
    for i in range(xs.shape[0]):
        if xs[i] <= at:
            v = ys[i]
        else:
            break
    return v


@njit(cache=True)
def initial_state(mp, ms, prog, v0, w_engine, gear):
    ms.engine[:] = 0.0
    ms.ecu[:] = 0.0
    ms.ecu[ecu.S_IDLE_INT] = mp.ecu.idle_torque_min_nm
    ms.ecu[ecu.S_GEAR_REQ] = gear
    ms.ecu[ecu.S_SINCE_SHIFT] = mp.ecu.min_time_between_shifts_s   # a run starts settled in its gear
    ms.driver[:] = 0.0
    if v0 == 0.0:   # a run at rest starts with the driver's foot on the brake (it builds at a limited rate)
        ms.driver[driver.S_BRAKE] = mp.driver.hold_brake
    ms.misc[:] = 0.0
    ms.misc[M_PULSE_ON] = 1.0
    ms.misc[M_MU_L_SET] = np.nan
    ms.misc[M_MU_R_SET] = np.nan
    ms.misc[M_GRADE_SET] = np.nan
    vehicle.initial_state(mp.vehicle, ms.body, ms.wheels, ms.brakes, v0)


@helper
def finite(ms):
    """Every state the model carries from tick to tick is finite (misc's NaN slots mean "no override" and
    O_VREF is NaN without a cycle: both left out)."""
    ok = all_finite(ms.engine) and all_finite(ms.ecu) and all_finite(ms.driver) and all_finite(ms.body)
    for i in range(vehicle.N_WHEELS):
        ok = ok and all_finite(ms.wheels[i]) and all_finite(ms.brakes[i])
    for i in range(O_VREF):
        ok = ok and np.isfinite(ms.out[i])
    return ok


@helper
def step(mp, ms, prog, t, meas, rx, setp, tx, dt, stop_mps2):
    """One tick of the model side. stop_mps2 > 0: a safe stop runs (safety.py), and the model side follows
    it: pedal 0, the brake takes the car to rest at that deceleration, the ECU asks for no shift, and the
    output dyno setpoints it writes are the targets the stop's dynos follow."""
    ep = mp.engine
    vp = mp.vehicle
    out = ms.out
    misc = ms.misc
    w_e = meas[bi.M_IN_SPEED]
    rpm = w_e / RAD_S_PER_RPM
    v = ms.body[vehicle.V_SPEED]
    # scenario events and schedules
    while misc[M_EV_NEXT] < prog.ev_t.shape[0] and prog.ev_t[int(misc[M_EV_NEXT])] <= t:
        k = int(misc[M_EV_NEXT])
        if prog.ev_kind[k] == EV_MISFIRE:
            misc[M_MISFIRE] = prog.ev_value[k]
        elif prog.ev_kind[k] == EV_PULSE:
            misc[M_PULSE_ON] = prog.ev_value[k]
        elif prog.ev_kind[k] == EV_FORCE_GEAR:
            misc[M_FORCED_GEAR] = prog.ev_value[k]
        misc[M_EV_NEXT] += 1.0
    at = ms.body[vehicle.V_DIST] if prog.schedule_by_distance else t
    mu_l = schedule_value(prog.mu_l_x, prog.mu_l_y, at, 1.0)
    mu_r = schedule_value(prog.mu_r_x, prog.mu_r_y, at, 1.0)
    grade = schedule_value(prog.grade_x, prog.grade_y, at, 0.0) / 100.0
    if misc[M_MU_L_SET] == misc[M_MU_L_SET]:
        mu_l = misc[M_MU_L_SET]
    if misc[M_MU_R_SET] == misc[M_MU_R_SET]:
        mu_r = misc[M_MU_R_SET]
    if misc[M_GRADE_SET] == misc[M_GRADE_SET]:
        grade = misc[M_GRADE_SET] / 100.0
    selector = step_value(prog.selector_t, prog.selector_v, t, 3.0)
    stopping = stop_mps2 > 0.0
    # driver
    drive_n = (meas[bi.M_OUT_TORQUE_L] + meas[bi.M_OUT_TORQUE_R]) / vp.wheel_radius_m
    if stopping:
        if misc[M_STOPPING] == 0.0:
            misc[M_STOPPING] = 1.0
            ms.driver[driver.S_STOP_VREF] = v
        pedal = 0.0
        brk = driver.stop_brake(mp.driver, vp, mp.brake, ms.driver, v, grade, drive_n, min(mu_l, mu_r), stop_mps2,
                                dt)
        out[O_VREF] = driver.schedule_speed(t, prog.cyc_t, prog.cyc_v, ms.driver, driver.S_CUR_NOW) \
            if prog.closed_loop else np.nan
    elif prog.closed_loop:
        pedal, brk = driver.control(mp.driver, ep, vp, mp.brake, ms.driver, t, v, grade, w_e, drive_n,
                                    prog.cyc_t, prog.cyc_v, dt)
        out[O_VREF] = driver.schedule_speed(t, prog.cyc_t, prog.cyc_v, ms.driver, driver.S_CUR_NOW)
    else:
        pedal = schedule_value(prog.pedal_t, prog.pedal_v, t, 0.0)
        brk = schedule_value(prog.brake_t, prog.brake_v, t, 0.0)
        out[O_VREF] = np.nan
    # ECU: gear request, idle control, torque management
    shifting = rx[RX_PHASE] > 0.5
    gear_req = ecu.shift_schedule(mp.ecu, ms.ecu, rx[RX_GEAR], abs(v) * 3.6, pedal, selector, shifting, dt)
    if misc[M_FORCED_GEAR] > 0.5 and selector == 3.0:
        gear_req = misc[M_FORCED_GEAR]
        ms.ecu[ecu.S_GEAR_REQ] = gear_req
    if stopping and selector == 3.0 and rx[RX_TARGET] >= 1.0:
        # stop mode: ask for the gear the TCU is in or already shifting to, so it starts no shift during the
        # stop (gear_request is the ECU's own CAN signal: what a real cell's ECU emulation can do to a real TCU)
        gear_req = rx[RX_TARGET]
        ms.ecu[ecu.S_GEAR_REQ] = gear_req
    t_idle = ecu.idle_torque(mp.ecu, ms.ecu, rpm, ep.idle_speed_rpm, dt)
    # the map is brake torque; the lag and eq. 2 carry the indicated torque (engine.py)
    t_zero, t_full = engine.map_bounds(ep, w_e)   # the map at closed and full pedal, at this speed
    t_req_brake = max(t_zero + engine.pedal_share(ep, pedal) * (t_full - t_zero), t_zero + t_idle)
    if engine.fuel_cut(ep, ms.engine, rpm):
        t_req_brake = t_zero
    t_req = engine.indicated_torque(ep, w_e, t_req_brake)
    t_mean = engine.step(ep, ms.engine, t_req, dt)
    cut = ecu.torque_cut(mp.cut, ms.ecu, rx[RX_REQ], rx[RX_GEAR], rx[RX_TARGET], pedal, t_mean, dt)
    t_eff = t_mean - cut
    t_fired = t_eff  # what each firing cylinder makes: the combustion maps are looked up at this load
    misfire = misc[M_MISFIRE]
    if misfire > 0.5 and t_eff > 0.0:
        t_eff *= 1.0 - 1.0 / ep.cylinders   # one cylinder's combustion missing
    # eq. 2 takes this tick's shaft torque as measured, pulse and all (issue 13, obs. 1). With J_m > J_e the
    # compensation is positive acceleration feedback, so any delay in its dw/dt estimate takes damping out
    # of the shuffle mode (a 180-deg firing mean, 12 ms at 1250 rpm, took all of it): no filter here.
    t_set = engine.torque_setpoint(ep, t_eff, w_e, meas[bi.M_IN_TORQUE], mp.motor_inertia_kg_m2)
    # the pulse obeys eq. 2 too. The engine: J_e dw/dt = T_e + T_p - C_e w - T_shaft; the rotor:
    # J_m dw/dt = T_airgap - T_shaft. T_airgap = T_shaft + (J_m/J_e)(T_e + T_p - C_e w - T_shaft) gives both
    # the same dw/dt: the mean part is t_set above, whose unfiltered T_shaft also carries the shaft's pulse
    # back; the maps' part is the pulse T_p scaled by J_m/J_e. Unscaled, the rotor spent the pulse on its
    # own larger inertia and the input shaft got (J_e + J_load)/(J_m + J_load) of the engine's (75 %).
    k_pulse = mp.motor_inertia_kg_m2 / ep.inertia_kg_m2
    # combustion modulation at the load the engine now makes (the map's share between motoring and full load,
    # taken on brake torque like the map)
    t_fired_brake = t_fired - ep.friction_nm_s_rad * w_e
    load = min(max((t_fired_brake - t_zero) / max(t_full - t_zero, 1.0), 0.0), 1.0)
    i, wi, j, wj = kc_bracket(rpm, engine.share_pedal(ep, load), mp.kc_speed_rpm, mp.kc_pedal)
    for b in range(bi.N_KC_MAX):
        kc = 0.0
        if b < mp.kc_table.shape[0] and w_e > 10.0:
            kc = kc_value(mp.kc_table[b], i, wi, j, wj)
        setp[bi.SP_IN_KC + b] = k_pulse * kc
    setp[bi.SP_IN_TORQUE_MEAN_NM] = t_set
    setp[bi.SP_IN_INERTIA_MOD] = k_pulse * w_e * w_e
    setp[bi.SP_IN_PULSE_MAP] = misfire
    setp[bi.SP_IN_PULSE_ON] = misc[M_PULSE_ON]
    setp[bi.SP_SELECTOR] = selector
    # vehicle: wheel speeds become the output dyno setpoints
    if prog.hold_output:
        w_set = schedule_value(prog.wheel_t, prog.wheel_v, t, 0.0)
        w_now = w_set
        if stopping:  # no car to brake: the dynos go to rest on the stop's ramp, the model is where they were sent
            w_now = setp[bi.SP_OUT_SPEED_L]
            w_set = 0.0
        setp[bi.SP_OUT_SPEED_L] = w_set
        setp[bi.SP_OUT_SPEED_R] = w_set
        ms.body[vehicle.V_SPEED] = w_now * vp.wheel_radius_m
        ms.body[vehicle.V_DIST] += dt * ms.body[vehicle.V_SPEED]
        for i in range(vehicle.N_WHEELS):
            ms.wheels[i, vehicle.W_OMEGA] = w_now
    else:
        vehicle.step(vp, mp.tire, mp.tire_peaks, mp.brake, ms.body, ms.wheels, ms.brakes, meas[bi.M_OUT_TORQUE_L],
                     meas[bi.M_OUT_TORQUE_R], brk, mu_l, mu_r, 0.5 * (mu_l + mu_r), grade, dt)
        setp[bi.SP_OUT_SPEED_L] = ms.wheels[0, vehicle.W_OMEGA]
        setp[bi.SP_OUT_SPEED_R] = ms.wheels[1, vehicle.W_OMEGA]
    # ECU CAN frame contents
    tx[TX_SPEED] = rpm
    # the CAN torques are at the flange (brake torque), what the TCU's shift pressures are computed for; the
    # indicated t_eff carries C_e w more (12 N m at 1900 rpm: at pedal 0.2 the on-coming clutch was commanded a
    # third above the input torque and tied the 1-2 upshift up)
    friction = ep.friction_nm_s_rad * w_e
    tx[TX_TORQUE] = t_eff - friction
    tx[TX_TORQUE_REQ] = t_req - friction
    tx[TX_PEDAL] = 100.0 * pedal
    tx[TX_GEAR_REQ] = gear_req
    tx[TX_SELECTOR] = selector
    tx[TX_ACK] = 1.0 if cut > 0.0 else 0.0
    tx[TX_CUT] = cut
    out[O_PEDAL] = pedal
    out[O_BRAKE] = brk
    out[O_SELECTOR] = selector
    out[O_MU_L] = mu_l
    out[O_MU_R] = mu_r
    out[O_GRADE] = grade * 100.0
    out[O_TMEAN] = t_mean
    out[O_CUT] = cut
    out[O_TSET] = t_set
    out[O_GEAR_REQ] = gear_req
