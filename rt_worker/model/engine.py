"""Mean-torque engine (DESIGN 3.1): steady-state map over speed and pedal, a 2nd-order lag for manifold
filling and combustion delay, linear friction C_e*w, a rev limiter, and the inertia compensation of paper eq. 2.

The map is a brake-torque map (full load and motoring): what the engine delivers at its flange in steady
state, friction included, as catalogue curves are measured. The lag and eq. 2 work on the indicated torque
T_i = T_map + C_e w, from which eq. 2 takes C_e w off again, so in steady state the shaft carries T_map
(friction counted once).

The torque pulse is not computed here: the RT model sends only the mean torque and the modulation
factors; the pulse shapes live in the drive as crank-angle maps (torque_pulse.py, bench/input_dyno.py).
"""

import numpy as np

from rt_worker.jit import helper
from rt_worker.params import Param, ParamSpec, require_increasing

SPEC = ParamSpec("engine", [
    Param("inertia_kg_m2", "kg m^2", 0.01, 2.0, "J_e, crank train and flywheel of the emulated engine"),
    Param("friction_nm_s_rad", "N m s/rad", 0.0, 1.0, "C_e, linear friction"),
    Param("lag_natural_freq_hz", "Hz", 0.5, 100.0, "omega_n of the mean-torque 2nd-order lag"),
    Param("lag_damping", "-", 0.3, 2.0, "zeta of the mean-torque 2nd-order lag"),
    Param("idle_speed_rpm", "rpm", 300.0, 1500.0, "idle speed target"),
    Param("redline_rpm", "rpm", 3000.0, 9000.0, "fuel cut above this speed"),
    Param("rev_limit_hysteresis_rpm", "rpm", 10.0, 1000.0, "after a cut the fuel comes back below redline - this"),
    Param("map_speed_rpm", "rpm", 0.0, 10000.0, "breakpoints of the torque map", "n"),
    Param("full_load_torque_nm", "N m", 0.0, 2000.0, "wide-open-throttle brake torque (at the flange)",
          "same:map_speed_rpm"),
    Param("motoring_torque_nm", "N m", -500.0, 0.0, "closed-pedal (motoring) brake torque, friction included",
          "same:map_speed_rpm"),
    Param("pedal_progression", "-", 0.5, 3.0, "pedal curve exponent: torque share = pedal^k"),
    Param("displacement_l", "L", 0.5, 10.0, "swept volume, for documentation and the pulse model"),
    Param("bore_m", "m", 0.05, 0.15, "cylinder bore"),
    Param("stroke_m", "m", 0.05, 0.15, "piston stroke"),
    Param("conrod_m", "m", 0.08, 0.3, "connecting-rod length"),
    Param("reciprocating_mass_kg", "kg", 0.1, 3.0, "reciprocating mass per cylinder"),
    Param("cylinders", "-", 4.0, 4.0, "cylinder count (the pulse maps are for an inline-4)"),
], __name__)


def validate(p, source):
    require_increasing(p, "map_speed_rpm", source)


# state layout
S_TORQUE = 0        # mean indicated torque T_e after the lag [N m]
S_TORQUE_RATE = 1   # its derivative [N m/s]
S_FUEL_CUT = 2      # 1 while the rev limiter cuts the fuel
N_STATE = 3

RAD_S_PER_RPM = np.pi / 30.0


@helper
def interp(x, xp, fp):
    """Linear interpolation with clamped ends; no allocation."""
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0]
    if x >= xp[n - 1]:
        return fp[n - 1]
    lo = lower_index(x, xp)
    w = (x - xp[lo]) / (xp[lo + 1] - xp[lo])
    return fp[lo] + w * (fp[lo + 1] - fp[lo])


@helper
def lower_index(x, xp):
    """i with xp[i] <= x < xp[i + 1], for xp[0] < x < xp[-1] (binary search)."""
    lo = 0
    hi = xp.shape[0] - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xp[mid] <= x:
            lo = mid
        else:
            hi = mid
    return lo


@helper
def interp_near(x, xp, fp, hint):
    """interp, its bracket walked from `hint` (the lower index the last call returned): O(1) where x
    moves little between calls (a drive cycle's time, tick by tick), the same value as interp.
    Returns (value, lower index)."""
    n = xp.shape[0]
    if x <= xp[0]:
        return fp[0], 0
    if x >= xp[n - 1]:
        return fp[n - 1], n - 2
    lo = min(max(hint, 0), n - 2)
    while xp[lo + 1] <= x:
        lo += 1
    while xp[lo] > x:
        lo -= 1
    w = (x - xp[lo]) / (xp[lo + 1] - xp[lo])
    return fp[lo] + w * (fp[lo + 1] - fp[lo]), lo


@helper
def map_bounds(p, speed_rad_s):
    """(closed-pedal, full-pedal) brake torque of the map at this speed [N m], one grid search for both."""
    rpm = speed_rad_s / RAD_S_PER_RPM
    xp = p.map_speed_rpm
    n = xp.shape[0]
    if rpm <= xp[0]:
        return p.motoring_torque_nm[0], p.full_load_torque_nm[0]
    if rpm >= xp[n - 1]:
        return p.motoring_torque_nm[n - 1], p.full_load_torque_nm[n - 1]
    lo = lower_index(rpm, xp)
    w = (rpm - xp[lo]) / (xp[lo + 1] - xp[lo])
    t_mot = p.motoring_torque_nm[lo] + w * (p.motoring_torque_nm[lo + 1] - p.motoring_torque_nm[lo])
    t_full = p.full_load_torque_nm[lo] + w * (p.full_load_torque_nm[lo + 1] - p.full_load_torque_nm[lo])
    return t_mot, t_full


@helper
def pedal_share(p, pedal):
    """Share of the map's torque span the pedal asks for, pedal^k (no pow call at k = 1)."""
    if pedal <= 0.0:
        return 0.0
    x = min(pedal, 1.0)
    return x if p.pedal_progression == 1.0 else x ** p.pedal_progression


@helper
def share_pedal(p, share):
    """The pedal that asks for a share 0..1 of the span: share^(1/k), pedal_share's inverse."""
    return share if p.pedal_progression == 1.0 else share ** (1.0 / p.pedal_progression)


@helper
def map_torque(p, speed_rad_s, pedal):
    """Steady-state brake torque T_map(w, pedal) at the flange [N m]."""
    t_mot, t_full = map_bounds(p, speed_rad_s)
    return t_mot + pedal_share(p, pedal) * (t_full - t_mot)


@helper
def indicated_torque(p, speed_rad_s, brake_torque_nm):
    """Indicated torque T_i = T_brake + C_e w that makes brake_torque_nm at the flange in steady state."""
    return brake_torque_nm + p.friction_nm_s_rad * speed_rad_s


@helper
def fuel_cut(p, x, rpm):
    """Rev limiter with hysteresis: the fuel goes off above the redline and comes back only below
    redline - hysteresis. Without the band the cut toggled at the redline itself and the 2nd-order lag
    turned that into a 5 Hz bounce of full-load and motoring torque."""
    if rpm > p.redline_rpm:
        x[S_FUEL_CUT] = 1.0
    elif rpm < p.redline_rpm - p.rev_limit_hysteresis_rpm:
        x[S_FUEL_CUT] = 0.0
    return x[S_FUEL_CUT] > 0.5


@helper
def step(p, x, torque_request_nm, dt):
    """Advance the 2nd-order lag towards the requested torque (semi-implicit, stable at any dt used)."""
    wn = 2.0 * np.pi * p.lag_natural_freq_hz
    acc = wn * wn * (torque_request_nm - x[S_TORQUE]) - 2.0 * p.lag_damping * wn * x[S_TORQUE_RATE]
    x[S_TORQUE_RATE] += dt * acc
    x[S_TORQUE] += dt * x[S_TORQUE_RATE]
    return x[S_TORQUE]


@helper
def torque_setpoint(p, torque_mean_nm, speed_rad_s, shaft_torque_meas_nm, motor_inertia_kg_m2):
    """Input-dyno mean torque setpoint, paper eq. 2, with a model-based causal dw/dt estimate;
    torque_mean_nm is the indicated torque T_e.

    dw/dt = (T_e - C_e w - T_shaft)/J_e is the acceleration the emulated engine would have. The dyno
    rotor (J_motor) sits on the same shaft, so commanding T_e - C_e w + (J_motor - J_e) dw/dt makes
    J_motor dw/dt = T_set - T_shaft = (J_motor/J_e)(T_e - C_e w - T_shaft): the bench accelerates like
    an engine of inertia J_e. Unlike a filtered derivative of measured speed it has no lag and no
    noise gain; its only error is the one-tick age of the shaft torque.
    """
    net = torque_mean_nm - p.friction_nm_s_rad * speed_rad_s
    accel_est = (net - shaft_torque_meas_nm) / p.inertia_kg_m2
    return net + (motor_inertia_kg_m2 - p.inertia_kg_m2) * accel_est
