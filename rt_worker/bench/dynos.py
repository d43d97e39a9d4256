"""Input and output dynamometers and the half-shafts between the differential and the output dynos.

Input dyno: torque-controlled PMSM. The mean-torque setpoint from the fiber link passes a setpoint lag;
the drive adds the crank-angle maps (played back at its own high rate, at the drive's sub-steps) and the
current loop (a fast first-order lag) makes the air-gap torque. Two ratings, as ETP drives have: the
continuous torque and power limit bound the mean; the peak torque (the converter's short-time current)
bounds mean + pulse. Where the command passes the peak it is clipped and the plant counts the time (the
run summary reports it: a clipped pulse is not the engine's).

Output dynos: speed-controlled drives, PI on speed with the usual feed-forwards a drive has (the
measured shaft torque and the setpoint's rate times rotor inertia), torque-limited. The feed-forward
uses the torque meter's signal, a first-order filter on the half-shaft torque, and the loop delay (whole
ticks, a shift register) holds it at its value of that many ticks ago: the shaft-torque path is where a
real drive's loop delay acts on the driveline's modes. The half-shafts of unequal length are
torsional spring-dampers with a lash (backlash of the differential and the splines, at the wheel): inside
it they carry nothing; their torque is what the torque meters read.
"""


from rt_worker.jit import helper
from rt_worker.params import Param, ParamSpec

INPUT_SPEC = ParamSpec("input_dyno", [
    Param("rotor_inertia_kg_m2", "kg m^2", 0.01, 5.0, "J_motor (rotor and torque-meter flange)"),
    Param("setpoint_lag_s", "s", 0.0, 0.05, "lag of the mean-torque setpoint (link and drive filter)"),
    Param("current_loop_lag_s", "s", 1e-6, 0.01, "current-loop time constant (the pulse passes it)"),
    Param("torque_max_nm", "N m", 10.0, 10000.0, "continuous air-gap torque limit (bounds the mean)"),
    Param("torque_peak_nm", "N m", 10.0, 20000.0, "peak air-gap torque (bounds mean + pulse)"),
    Param("power_max_w", "W", 1e3, 2e6, "power limit (bounds the mean)"),
    Param("torque_meter_resolution_nm", "N m", 0.0, 5.0, "quantisation of the shaft torque meter"),
    Param("playback_substeps", "-", 1.0, 64.0, "input-drive sub-steps per tick (map playback, current loop)"),
    Param("map_playback_lead_s", "s", 0.0, 0.001,
          "the drive reads the crank-angle maps this far ahead of the encoder angle, cancelling its "
          "current-loop and sampling delay (else the 6th order lags ~11 deg at 6000 rpm)"),
], __name__)

OUTPUT_SPEC = ParamSpec("output_dyno", [
    Param("rotor_inertia_kg_m2", "kg m^2", 0.01, 10.0, "each output dyno's rotor"),
    Param("speed_kp_nm_s_rad", "N m s/rad", 0.0, 1e5, "speed PI proportional gain"),
    Param("speed_ki_nm_rad", "N m/rad", 0.0, 1e7, "speed PI integral gain"),
    Param("torque_max_nm", "N m", 10.0, 20000.0, "torque limit"),
    Param("halfshaft_stiffness_left_nm_rad", "N m/rad", 100.0, 1e6, "short (left) half-shaft"),
    Param("halfshaft_stiffness_right_nm_rad", "N m/rad", 100.0, 1e6, "long (right) half-shaft"),
    Param("halfshaft_damping_left_nm_s_rad", "N m s/rad", 0.0, 1e4, "left half-shaft damping"),
    Param("halfshaft_damping_right_nm_s_rad", "N m s/rad", 0.0, 1e4, "right half-shaft damping"),
    Param("halfshaft_lash_rad", "rad", 0.0, 0.05, "total lash of each half-shaft path, at the wheel"),
    Param("torque_meter_filter_s", "s", 0.0, 0.01, "time constant of the torque meter signal the drive uses"),
    Param("loop_delay_s", "s", 0.0, 0.001, "delay of the torque feed-forward (whole ticks, at most N_DELAY)"),
], __name__)

N_DELAY = 4   # ticks the loop-delay shift register holds


@helper
def input_airgap(p, torque_now, mean_cmd, pulse_cmd, speed, h):
    """Current loop: (air-gap torque after one sub-step towards mean + pulse, 1.0 if the peak rating
    clipped the command else 0.0). The continuous ratings bound the mean; the pulse, zero-mean, only
    meets the peak torque."""
    lim = p.torque_max_nm
    mean_lim = min(lim, p.power_max_w / abs(speed)) if abs(speed) > 1.0 else lim
    cmd = min(max(mean_cmd, -mean_lim), mean_lim) + pulse_cmd
    peak = p.torque_peak_nm
    clipped = 1.0 if abs(cmd) > peak else 0.0
    cmd = min(max(cmd, -peak), peak)
    return torque_now + (cmd - torque_now) * min(h / p.current_loop_lag_s, 1.0), clipped


@helper
def output_torque(p, integ, w_set, w_set_rate, w, shaft_torque, h):
    """Speed PI with feed-forward; returns (motor torque, new integrator). Anti-windup: the integrator
    is held while the torque limit clips."""
    # rotor: J dw/dt = T_shaft + T_motor, so the feed-forward cancels the shaft and adds J dw_set/dt
    err = w_set - w
    ff = p.rotor_inertia_kg_m2 * w_set_rate - shaft_torque
    t = ff + p.speed_kp_nm_s_rad * err + integ
    lim = p.torque_max_nm
    if -lim < t < lim:
        integ += p.speed_ki_nm_rad * err * h
    return min(max(t, -lim), lim), integ


@helper
def delayed(x, base, n, value):
    """Push value into the shift register x[base:base + N_DELAY]; returns the value from n ticks ago
    (n = 0: value itself)."""
    if n <= 0:
        return value
    out = x[base + n - 1]
    for i in range(n - 1, 0, -1):
        x[base + i] = x[base + i - 1]
    x[base] = value
    return out


@helper
def lash_twist(phi, lash):
    """Spring deflection of a shaft with total lash `lash`: 0 inside the gap, phi -+ lash/2 beyond it."""
    b = 0.5 * lash
    if phi > b:
        return phi - b
    if phi < -b:
        return phi + b
    return 0.0
