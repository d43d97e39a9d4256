"""SimulatedBench: the test bed in pure simulation (DESIGN 4). Input dyno with crank-angle map
playback, torque converter with lock-up, clutch-to-clutch gearbox, open differential, unequal
half-shafts, speed-controlled output dynos, TCU emulation and the sensors, behind the Bench signals.

Each 250 us tick runs `substeps` sub-steps of the input drive, as it plays its maps at its own high
rate, so the pulse reaches the transmission input with its shape (200 Hz firing at 6000 rpm); the
driveline behind it takes one step per tick with the tick mean of the air-gap torque (step's doc).
"""

from typing import NamedTuple

import numpy as np
from numba import njit

from rt_worker.bench import dynos, losses, tcu
from rt_worker.bench import gearbox as gb
from rt_worker.bench import interface as bi
from rt_worker.bench import torque_converter as tc
from rt_worker.jit import helper
from rt_worker.model.torque_pulse import FOUR_PI, combustion_pulse, map_value


class BenchParams(NamedTuple):
    input_dyno: tuple
    output_dyno: tuple
    converter: tuple
    gearbox: tuple
    tcu: tuple
    substeps: int
    rows: np.ndarray          # element kinematics (gearbox.element_rows)
    cap_max: np.ndarray       # element capacities at full pressure
    inertia: np.ndarray       # DOF inertias
    g_in: np.ndarray          # inertia-pulse map (per omega^2)
    g_c: np.ndarray           # combustion basis maps (n_basis, n_points)
    g_c_misfire: np.ndarray   # the same with one cylinder misfiring (n_cyl, n_basis, n_points)


class PlantState(NamedTuple):
    x: np.ndarray             # scalar states (X_*)
    q: np.ndarray             # driveline speeds
    cap: np.ndarray           # element capacities now [N m]
    cmd: np.ndarray           # TCU capacity commands 0..1
    tcu: np.ndarray           # TCU state
    elem_torque: np.ndarray   # element torques [N m]
    mat: np.ndarray           # scratch
    rhs: np.ndarray
    lin: np.ndarray
    q_ext: np.ndarray


# scalar plant states
X_PHI_L = 0            # half-shaft twist [rad]
X_PHI_R = 1
X_DYNO_W_L = 2         # output dyno speeds [rad/s]
X_DYNO_W_R = 3
X_DYNO_I_L = 4         # output dyno PI integrators [N m]
X_DYNO_I_R = 5
X_THETA = 6            # crank angle [rad], 0..4 pi
X_T_AIRGAP = 7         # input dyno air-gap torque [N m]
X_T_MEAN = 8           # mean setpoint after the setpoint lag [N m]
X_SET_L = 9            # last tick's output speed setpoints (the drive ramps between them)
X_SET_R = 10
X_E_AIRGAP = 11        # energy bookkeeping [J]
X_E_OUT = 12
X_E_LOSS = 13
X_E_ABS_IN = 14        # integral of |input shaft power|, the balance's scale
X_E_IN_SHAFT = 15      # input shaft torque meter x speed
X_HS_L = 16            # half-shaft torques [N m]
X_HS_R = 17
X_T_SHAFT_IN = 18      # input torque meter, instantaneous
X_METER_L = 19         # output dynos' torque meter signals (filtered half-shaft torque) [N m]
X_METER_R = 20
X_IN_CLIPPED_S = 21    # time the input drive's peak rating clipped the command [s]
X_DELAY_L = 22         # output dynos' loop delay: shift registers of the meter signal (dynos.N_DELAY each) [N m]
X_DELAY_R = X_DELAY_L + dynos.N_DELAY
N_X = X_DELAY_R + dynos.N_DELAY


def make_state() -> PlantState:
    return PlantState(np.zeros(N_X), np.zeros(gb.N_DOF), np.zeros(gb.N_ELEMENTS), np.zeros(gb.N_ELEMENTS),
                      np.zeros(tcu.N_STATE), np.zeros(gb.N_ELEMENTS), np.zeros((gb.N_DOF, gb.N_DOF)),
                      np.zeros(gb.N_DOF), np.zeros((gb.N_ELEMENTS, 3)), np.zeros(gb.N_DOF))


@njit(cache=True)
def stored_energy(bp, s):
    """Kinetic energy of the driveline (rotor included) and half-shaft spring energy [J]."""
    e = 0.0
    for i in range(s.q.shape[0]):
        e += 0.5 * bp.inertia[i] * s.q[i] * s.q[i]
    od = bp.output_dyno
    e += 0.5 * od.halfshaft_stiffness_left_nm_rad * dynos.lash_twist(s.x[X_PHI_L], od.halfshaft_lash_rad) ** 2
    e += 0.5 * od.halfshaft_stiffness_right_nm_rad * dynos.lash_twist(s.x[X_PHI_R], od.halfshaft_lash_rad) ** 2
    return e


@njit(cache=True)
def initial_state(bp, s, w_engine, w_wheel, gear, selector):
    """Rest or steady rolling at the given speeds, the gear's clutch applied."""
    s.x[:] = 0.0
    s.q[gb.Q_IN] = w_engine
    s.q[gb.Q_C] = w_wheel
    s.q[gb.Q_D] = 0.0
    gp = bp.gearbox
    if gear >= 1:
        s.q[gb.Q_T] = gp.gear_ratios[gear - 1] * gp.final_drive * w_wheel
    elif gear == -1:
        s.q[gb.Q_T] = -gp.reverse_ratio * gp.final_drive * w_wheel
    else:
        s.q[gb.Q_T] = w_engine
    s.x[X_DYNO_W_L] = w_wheel
    s.x[X_DYNO_W_R] = w_wheel
    s.x[X_SET_L] = w_wheel
    s.x[X_SET_R] = w_wheel
    s.cap[:] = 0.0
    s.tcu[:] = 0.0
    if gear != 0:
        e = gb.E_REVERSE if gear < 0 else gb.E_GEAR1 + gear - 1
        s.cap[e] = bp.cap_max[e]
        s.tcu[tcu.S_GARAGE] = 1.0
    s.tcu[tcu.S_GEAR] = gear if selector >= 1 else 0.0


@helper
def halfshaft(k, c, lash, phi, dw):
    """(spring, damper) torque of a half-shaft [N m]: the damper acts only where the lash is closed."""
    twist = dynos.lash_twist(phi, lash)
    return k * twist, (c * dw if twist != 0.0 or lash <= 0.0 else 0.0)


@helper
def held_gain(k, n):
    """Gain over n sub-steps of a first-order lag x += (u - x) k with its input u held: 1 - (1 - k)^n.
    The lags stepped once per tick take it, so a held input moves them as the sub-stepped drive did."""
    r = 1.0
    for _ in range(n):
        r *= 1.0 - k
    return 1.0 - r


@helper
def step(bp, s, setp, tcu_rx, meas, tcu_tx, dt):
    """One tick of the bench: setpoints and the TCU's received CAN signals (ECU_TX order) in,
    measurements and the TCU's CAN signals (TCU_TX order) out.

    Multirate: only the drive's fast part (setpoint lag, map playback, current loop with its peak rating
    and clip count) runs `substeps` sub-steps of h = dt/substeps, as the drive does; the driveline
    (4x4 solve, converter, losses, half-shafts with lash, torque-meter filter and loop delay, output
    dynos) takes one step of dt with the tick mean of the air-gap torque. For the rotor (an inertia
    between air gap and shaft) that mean is exact: J dw = integral of the torque over the tick, whatever
    its shape within the tick, so the tick-end speed sees the whole pulse and the torque meter's tick
    mean is T_airgap_mean - J_m (w_end - w_start)/dt exactly. What the driveline does not see is the
    within-tick shape of its forcing (a ZOH of the mean): the tick mean of a sine of frequency f is its
    value at mid-tick times sinc(f dt), 0.4 % at 200 Hz (order 2 at 6000 rpm), 3.7 % at 600 Hz
    (order 6) - the same averaging the 4 kHz sensors apply to what they report. The implicit 4x4 solve
    is stable at any step; the explicit parts at dt = 250 us are far inside their limits: the
    half-shafts on the side gears omega dt = sqrt((k_l + k_r)/(2 J_sg)) dt ~ 0.14 (limit 2), their
    damping (c_l + c_r) dt/(2 J_sg) ~ 0.16, the dyno PI k_p dt/J_dyno ~ 0.15, the converter's
    dT/dw dt/J at most 0.1 (6500 rpm, SR 0.95). The first-order lags stepped per tick (clutch pressure,
    output torque meter filter) take held_gain, their sub-stepped gain for an input held over the tick.
    """
    ip = bp.input_dyno
    od = bp.output_dyno
    gp = bp.gearbox
    n_sub = bp.substeps
    h = dt / n_sub
    x = s.x
    q = s.q
    tcu.step(bp.tcu, gp, bp.converter, s.tcu, s.cmd, s.cap, setp[bi.SP_SELECTOR],
             tcu_rx[tcu.RX_GEAR_REQ], tcu_rx[tcu.RX_TORQUE], q[gb.Q_IN], q[gb.Q_T], q[gb.Q_C], dt)
    k_hyd = held_gain(min(h / bp.tcu.hydraulic_lag_s, 1.0), n_sub)
    for e in range(s.cap.shape[0]):
        c = s.cap[e] + (s.cmd[e] * bp.cap_max[e] - s.cap[e]) * k_hyd
        # an exponential decay ends in subnormal floats, which cost ~100x per operation: flush
        s.cap[e] = c if c > 1e-6 else 0.0
    # the drive's fast part: mean setpoint through its lag, plus the crank-angle maps played at the angle
    # the tick-start speed predicts (the speed moves < 0.1 % within a tick), through the current loop
    k_sp = min(h / ip.setpoint_lag_s, 1.0) if ip.setpoint_lag_s > 0.0 else 1.0
    pulse_on = setp[bi.SP_IN_PULSE_ON] > 0.5
    cyl = int(setp[bi.SP_IN_PULSE_MAP])
    gc = bp.g_c if cyl <= 0 else bp.g_c_misfire[cyl - 1]
    w_start = q[gb.Q_IN]
    theta_start = x[X_THETA]
    airgap_sum = 0.0
    n_clipped = 0.0
    for k in range(n_sub):
        x[X_T_MEAN] += (setp[bi.SP_IN_TORQUE_MEAN_NM] - x[X_T_MEAN]) * k_sp
        pulse = 0.0
        if pulse_on:
            # played ahead of the encoder angle by the drive's current-loop and sampling delay
            theta = theta_start + w_start * (k * h + ip.map_playback_lead_s)
            pulse = (map_value(bp.g_in, theta) * setp[bi.SP_IN_INERTIA_MOD]
                     + combustion_pulse(theta, setp, bi.SP_IN_KC, gc))
        x[X_T_AIRGAP], clipped = dynos.input_airgap(ip, x[X_T_AIRGAP], x[X_T_MEAN], pulse, w_start, h)
        n_clipped += clipped
        airgap_sum += x[X_T_AIRGAP]
    x[X_IN_CLIPPED_S] += h * n_clipped
    t_airgap = airgap_sum / n_sub
    # the driveline, one step of dt. The losses (losses.py) from the tick's first speeds and last tick's
    # element torques; the output dynos' feed-forward from the torque meter signal (with a loop delay,
    # that of n ticks ago; else this tick's)
    t_pump_drag = losses.pump_drag(gp, q[gb.Q_IN])
    t_mesh = losses.mesh_loss(gp, bp.rows, s.elem_torque, q[gb.Q_C])
    t_pump, t_turb = tc.torques(bp.converter, q[gb.Q_IN], q[gb.Q_T])
    k_l = od.halfshaft_stiffness_left_nm_rad
    k_r = od.halfshaft_stiffness_right_nm_rad
    c_l = od.halfshaft_damping_left_nm_s_rad
    c_r = od.halfshaft_damping_right_nm_s_rad
    lash = od.halfshaft_lash_rad
    ts_l, td_l = halfshaft(k_l, c_l, lash, x[X_PHI_L], q[gb.Q_C] + q[gb.Q_D] - x[X_DYNO_W_L])
    ts_r, td_r = halfshaft(k_r, c_r, lash, x[X_PHI_R], q[gb.Q_C] - q[gb.Q_D] - x[X_DYNO_W_R])
    t_l = ts_l + td_l
    t_r = ts_r + td_r
    drag_t = gp.turbine_drag_nm_s_rad * q[gb.Q_T]
    drag_c = gp.carrier_drag_nm_s_rad * q[gb.Q_C] + t_mesh
    s.q_ext[gb.Q_IN] = t_airgap - t_pump - t_pump_drag
    s.q_ext[gb.Q_T] = t_turb - drag_t
    s.q_ext[gb.Q_C] = -t_l - t_r - drag_c
    s.q_ext[gb.Q_D] = -t_l + t_r
    fric = gb.solve_step(gp, q, bp.inertia, bp.rows, s.cap, s.q_ext, dt, s.mat, s.rhs, s.lin, s.elem_torque)
    # output dynos track the setpoint (ramped from last tick's over the tick), against the half-shaft
    # torque as their torque meters read it
    n_delay = min(int(od.loop_delay_s / dt + 0.5), dynos.N_DELAY)
    ff_l = dynos.delayed(x, X_DELAY_L, n_delay, x[X_METER_L])   # pushes the tick-start signal
    ff_r = dynos.delayed(x, X_DELAY_R, n_delay, x[X_METER_R])
    k_meter = held_gain(min(h / od.torque_meter_filter_s, 1.0), n_sub) if od.torque_meter_filter_s > 0.0 else 1.0
    x[X_METER_L] += (t_l - x[X_METER_L]) * k_meter
    x[X_METER_R] += (t_r - x[X_METER_R]) * k_meter
    if n_delay == 0:
        ff_l = x[X_METER_L]
        ff_r = x[X_METER_R]
    rate_l = (setp[bi.SP_OUT_SPEED_L] - x[X_SET_L]) / dt
    rate_r = (setp[bi.SP_OUT_SPEED_R] - x[X_SET_R]) / dt
    wd_l = x[X_DYNO_W_L]
    wd_r = x[X_DYNO_W_R]
    tm_l, x[X_DYNO_I_L] = dynos.output_torque(od, x[X_DYNO_I_L], setp[bi.SP_OUT_SPEED_L], rate_l, wd_l, ff_l, dt)
    tm_r, x[X_DYNO_I_R] = dynos.output_torque(od, x[X_DYNO_I_R], setp[bi.SP_OUT_SPEED_R], rate_r, wd_r, ff_r, dt)
    x[X_DYNO_W_L] += dt * (t_l + tm_l) / od.rotor_inertia_kg_m2
    x[X_DYNO_W_R] += dt * (t_r + tm_r) / od.rotor_inertia_kg_m2
    dw_l = q[gb.Q_C] + q[gb.Q_D] - x[X_DYNO_W_L]
    dw_r = q[gb.Q_C] - q[gb.Q_D] - x[X_DYNO_W_R]
    x[X_PHI_L] += dt * dw_l
    x[X_PHI_R] += dt * dw_r
    w_in = q[gb.Q_IN]
    x[X_THETA] = (theta_start + 0.5 * dt * (w_start + w_in)) % FOUR_PI
    # torque meter between rotor and pump, its tick mean: what the rotor did not spend on its acceleration
    t_shaft = t_airgap - ip.rotor_inertia_kg_m2 * (w_in - w_start) / dt
    x[X_T_SHAFT_IN] = t_shaft
    # energy bookkeeping with the new speeds, as the implicit step applies the torques
    x[X_E_AIRGAP] += dt * t_airgap * w_in
    x[X_E_IN_SHAFT] += dt * t_shaft * w_in
    x[X_E_ABS_IN] += dt * abs(t_shaft * w_in)
    x[X_E_OUT] += dt * (t_l * x[X_DYNO_W_L] + t_r * x[X_DYNO_W_R])
    x[X_E_LOSS] += dt * (fric + t_pump * w_in - t_turb * q[gb.Q_T] + drag_t * q[gb.Q_T] + drag_c * q[gb.Q_C]
                         + t_pump_drag * w_in + td_l * dw_l + td_r * dw_r)
    x[X_SET_L] = setp[bi.SP_OUT_SPEED_L]
    x[X_SET_R] = setp[bi.SP_OUT_SPEED_R]
    # sensors: tick means (what an anti-aliased 4 kHz front end delivers), torque meter resolution; the
    # half-shaft torque and dyno speed: mean of the step's two ends
    es_l, ed_l = halfshaft(k_l, c_l, lash, x[X_PHI_L], dw_l)
    es_r, ed_r = halfshaft(k_r, c_r, lash, x[X_PHI_R], dw_r)
    x[X_HS_L] = 0.5 * (t_l + es_l + ed_l)
    x[X_HS_R] = 0.5 * (t_r + es_r + ed_r)
    res = ip.torque_meter_resolution_nm
    meas[bi.M_IN_SPEED] = 0.5 * (w_start + w_in)
    meas[bi.M_IN_TORQUE] = np.round(t_shaft / res) * res if res > 0.0 else t_shaft
    meas[bi.M_CRANK_ANGLE] = x[X_THETA]
    meas[bi.M_OUT_TORQUE_L] = x[X_HS_L]
    meas[bi.M_OUT_TORQUE_R] = x[X_HS_R]
    meas[bi.M_OUT_SPEED_L] = 0.5 * (wd_l + x[X_DYNO_W_L])
    meas[bi.M_OUT_SPEED_R] = 0.5 * (wd_r + x[X_DYNO_W_R])
    tcu.outputs(s.tcu, q[gb.Q_T], tcu_tx)
