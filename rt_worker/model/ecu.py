"""Engine controller emulation (DESIGN 3.3): idle-speed PI over the driver's pedal, shift maps that
request gears from the TCU, and torque management: the TCU's torque-reduction request becomes a cut of
the mean torque shaped by a calibration table (depth, start, ramp-out per gear pair and pedal).
"""

import numpy as np

from rt_worker.jit import helper
from rt_worker.model.engine import interp
from rt_worker.params import Param, ParamError, ParamSpec, require_increasing

N_GEARS = 6

SPEC = ParamSpec("ecu", [
    Param("idle_kp_nm_per_rpm", "N m/rpm", 0.0, 2.0, "idle PI proportional gain"),
    Param("idle_ki_nm_per_rpm_s", "N m/(rpm s)", 0.0, 5.0, "idle PI integral gain"),
    Param("idle_torque_max_nm", "N m", 0.0, 200.0, "anti-windup ceiling of the idle controller"),
    Param("idle_torque_min_nm", "N m", 0.0, 100.0, "floor of the idle integrator (kept while driving)"),
    Param("idle_active_band_rpm", "rpm", 0.0, 2000.0, "integrate only below idle + this band"),
    Param("shift_pedal", "-", 0.0, 1.0, "pedal breakpoints of the shift maps", "n"),
    Param("upshift_speed_kmh", "km/h", 0.0, 300.0, "upshift line g -> g+1 (rows g = 1..5)",
          (N_GEARS - 1, "same:shift_pedal")),
    Param("downshift_speed_kmh", "km/h", 0.0, 300.0, "downshift line g -> g-1 (rows g = 2..6)",
          (N_GEARS - 1, "same:shift_pedal")),
    Param("min_time_between_shifts_s", "s", 0.0, 10.0, "no new request sooner after a shift ended"),
    Param("shift_pedal_filter_s", "s", 0.0, 5.0, "time constant of the pedal the shift lines are read at"),
    Param("kickdown_pedal", "-", 0.0, 1.0, "a downshift at or above this pedal is a kick-down"),
    Param("kickdown_pedal_rate_per_s", "1/s", 0.0, 100.0, "or with the pedal rising at least this fast"),
    Param("kickdown_rate_filter_s", "s", 0.01, 1.0, "time constant of the pedal rate's filter"),
], __name__)

CUT_SPEC = ParamSpec("torque_cut", [
    Param("pedal", "-", 0.0, 1.0, "pedal breakpoints", "n"),
    Param("depth_frac", "-", 0.0, 1.0, "cut depth as a share of the mean torque (rows: 1-2 .. 5-6)",
          (N_GEARS - 1, "same:pedal")),
    Param("start_s", "s", 0.0, 1.0, "delay from the TCU's request to the cut",
          (N_GEARS - 1, "same:pedal")),
    Param("ramp_out_s", "s", 0.0, 2.0, "ramp back to full torque after the request ends",
          (N_GEARS - 1, "same:pedal")),
], __name__)


def validate(p, source):
    require_increasing(p, "shift_pedal", source)
    # row r of both tables is the pair (r+1, r+2): the upshift must lie above the downshift back
    if np.any(p.upshift_speed_kmh - p.downshift_speed_kmh <= 0.0):
        raise ParamError(f"{source}: upshift line g->g+1 must lie above downshift line g+1->g "
                         "at every pedal (hysteresis)")


def validate_cut(p, source):
    require_increasing(p, "pedal", source)


# state layout
S_IDLE_INT = 0       # idle integrator [N m]
S_GEAR_REQ = 1       # requested gear (-1 R, 0 N, 1..6)
S_SINCE_SHIFT = 2    # time since the last shift ended [s]
S_CUT_PHASE = 3      # 0 none, 1 waiting for start, 2 cutting, 3 ramp-out
S_CUT_TIMER = 4      # time in the cut phase [s]
S_CUT_DEPTH = 5      # depth chosen at the request [-]
S_CUT_START = 6
S_CUT_RAMP = 7
S_CUT_NM = 8         # torque cut being applied [N m]
S_PEDAL_F = 9        # pedal through the shift-map filter [-]
S_PEDAL_LAST = 10    # last tick's pedal, for its rate [-]
S_PEDAL_RATE = 11    # pedal rate, filtered like the pedal [1/s]
N_STATE = 12


@helper
def idle_torque(p, x, speed_rpm, idle_rpm, dt):
    """PI on the idle-speed error; the output is the least torque the engine is asked for."""
    err = idle_rpm - speed_rpm
    if speed_rpm < idle_rpm + p.idle_active_band_rpm:
        x[S_IDLE_INT] += p.idle_ki_nm_per_rpm_s * err * dt
    x[S_IDLE_INT] = min(max(x[S_IDLE_INT], p.idle_torque_min_nm), p.idle_torque_max_nm)
    return min(max(x[S_IDLE_INT] + p.idle_kp_nm_per_rpm * err, 0.0), p.idle_torque_max_nm)


@helper
def is_kickdown(p, pedal, pedal_rate_per_s):
    """A driver asking for more power now: pedal near the floor, or pressed fast."""
    return pedal >= p.kickdown_pedal or pedal_rate_per_s >= p.kickdown_pedal_rate_per_s


@helper
def shift_schedule(p, x, gear_now, speed_kmh, pedal, selector, shifting, dt):
    """Gear request from the shift maps (selector D), held while the TCU shifts.

    The lines are read at a filtered pedal: the driver's pedal moves with every shift (the torque hole, the
    new ratio), and the raw pedal crossed the downshift line right after an upshift (5-6-5 hunting). After
    a shift has ended no new request comes for min_time_between_shifts_s, except a kick-down (a downshift
    the driver forces with the pedal, read at the raw pedal and its rate).
    """
    x[S_PEDAL_RATE] += dt / p.kickdown_rate_filter_s * ((pedal - x[S_PEDAL_LAST]) / dt - x[S_PEDAL_RATE])
    x[S_PEDAL_LAST] = pedal
    x[S_PEDAL_F] += dt / max(p.shift_pedal_filter_s, dt) * (pedal - x[S_PEDAL_F])
    if shifting:
        x[S_SINCE_SHIFT] = 0.0
    else:
        x[S_SINCE_SHIFT] += dt
    if selector == 1:
        x[S_GEAR_REQ] = -1.0
        return x[S_GEAR_REQ]
    if selector != 3:
        x[S_GEAR_REQ] = 0.0
        return 0.0
    g = int(gear_now)
    if g < 1:
        x[S_GEAR_REQ] = 1.0
        return 1.0
    if shifting:
        return x[S_GEAR_REQ]
    settled = x[S_SINCE_SHIFT] >= p.min_time_between_shifts_s
    pf = x[S_PEDAL_F]
    req = g
    if settled and g < N_GEARS and speed_kmh > interp(pf, p.shift_pedal, p.upshift_speed_kmh[g - 1]):
        req = g + 1
    elif settled and g > 1 and speed_kmh < interp(pf, p.shift_pedal, p.downshift_speed_kmh[g - 2]):
        req = g - 1
    elif g > 1 and is_kickdown(p, pedal, x[S_PEDAL_RATE]) and \
            speed_kmh < interp(pedal, p.shift_pedal, p.downshift_speed_kmh[g - 2]):
        req = g - 1
    elif not settled:
        # hold the last request: just after a shift the gear on CAN can still be the old one for a frame,
        # and asking for "the gear we are in" then was a request to shift back
        return x[S_GEAR_REQ]
    x[S_GEAR_REQ] = float(req)
    return x[S_GEAR_REQ]


@helper
def torque_cut(c, x, request, gear_from, gear_to, pedal, torque_mean_nm, dt):
    """Torque cut [N m] from the calibration table on the TCU's request (upshifts only)."""
    phase = x[S_CUT_PHASE]
    if phase == 0.0 and request > 0.5 and gear_to == gear_from + 1 and 1 <= gear_from <= N_GEARS - 1:
        row = int(gear_from) - 1
        x[S_CUT_DEPTH] = interp(pedal, c.pedal, c.depth_frac[row])
        x[S_CUT_START] = interp(pedal, c.pedal, c.start_s[row])
        x[S_CUT_RAMP] = interp(pedal, c.pedal, c.ramp_out_s[row])
        phase = 1.0
        x[S_CUT_TIMER] = 0.0
    x[S_CUT_TIMER] += dt
    share = 0.0
    if phase == 1.0:
        if request < 0.5:
            phase = 0.0
        elif x[S_CUT_TIMER] >= x[S_CUT_START]:
            phase = 2.0
    if phase == 2.0:
        share = x[S_CUT_DEPTH]
        if request < 0.5:
            phase = 3.0
            x[S_CUT_TIMER] = 0.0
    if phase == 3.0:
        if x[S_CUT_TIMER] >= x[S_CUT_RAMP]:
            phase = 0.0
        else:
            share = x[S_CUT_DEPTH] * (1.0 - x[S_CUT_TIMER] / max(x[S_CUT_RAMP], 1e-9))
    x[S_CUT_PHASE] = phase
    x[S_CUT_NM] = share * max(torque_mean_nm, 0.0)
    return x[S_CUT_NM]
