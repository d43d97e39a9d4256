"""Input and output dynamometers and the half-shafts between the differential and the output dynos.

Input dyno: torque-controlled PMSM. The mean-torque setpoint from the fiber link passes a setpoint lag;
the drive adds the crank-angle maps (played back at its own high rate, at the plant's sub-steps) and the
current loop (a fast first-order lag) makes the air-gap torque, limited in torque and power.

Output dynos: speed-controlled drives, PI on speed with the usual feed-forwards a drive has (the
measured shaft torque and the setpoint's rate times rotor inertia), torque-limited. The half-shafts
of unequal length are torsional spring-dampers; their torque is what the torque meters read.
"""

from numba import njit

from rt_worker.params import Param, ParamSpec

INPUT_SPEC = ParamSpec("input_dyno", [
    Param("rotor_inertia_kg_m2", "kg m^2", 0.01, 5.0, "J_motor (rotor and torque-meter flange)"),
    Param("setpoint_lag_s", "s", 0.0, 0.05, "lag of the mean-torque setpoint (link and drive filter)"),
    Param("current_loop_lag_s", "s", 1e-6, 0.01, "current-loop time constant (the pulse passes it)"),
    Param("torque_max_nm", "N m", 10.0, 10000.0, "air-gap torque limit"),
    Param("power_max_w", "W", 1e3, 2e6, "power limit"),
    Param("torque_meter_resolution_nm", "N m", 0.0, 5.0, "quantisation of the shaft torque meter"),
    Param("playback_substeps", "-", 1.0, 64.0, "plant sub-steps per tick (the drive's map playback)"),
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
], __name__)


@njit(cache=True, inline="always")
def input_airgap(p, torque_now, mean_cmd, pulse_cmd, speed, h):
    """Current loop: air-gap torque after one sub-step towards mean + pulse. The power limit (the
    drive's continuous rating) bounds the mean; the pulse, zero-mean, only meets the peak torque."""
    lim = p.torque_max_nm
    mean_lim = min(lim, p.power_max_w / abs(speed)) if abs(speed) > 1.0 else lim
    cmd = min(max(min(max(mean_cmd, -mean_lim), mean_lim) + pulse_cmd, -lim), lim)
    return torque_now + (cmd - torque_now) * min(h / p.current_loop_lag_s, 1.0)


@njit(cache=True, inline="always")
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
