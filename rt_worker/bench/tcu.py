"""TCU emulation (DESIGN 4): executes clutch-to-clutch shifts with clutch pressure profiles, asks the
ECU for torque reduction over CAN, schedules the converter lock-up. In a TiL cell the real TCU does
this; the emulation lets the whole bench run in pure simulation and is a CAN node like the real one.

A shift: fill (on-coming fills, off-going drops to a holding capacity), torque phase (torque hands
over from the off-going to the on-coming clutch), inertia phase (the on-coming clutch pulls the turbine
to the new synchronous speed; the ECU cuts torque), end (on-coming to full). A power-on downshift does
the inertia phase first: the off-going clutch slips so the engine flares the turbine up to the lower
gear's speed, then the on-coming clutch closes at synchronism.
"""

from numba import njit

from rt_worker.bench import gearbox as gb
from rt_worker.bench import torque_converter as tc
from rt_worker.model.can_link import ECU_TX, TCU_TX
from rt_worker.params import Param, ParamSpec

RX_GEAR_REQ = ECU_TX.index("gear_request")
RX_TORQUE = ECU_TX.index("engine_torque_actual_nm")
TX_GEAR = TCU_TX.index("gear_actual")
TX_TARGET = TCU_TX.index("shift_target_gear")
TX_PHASE = TCU_TX.index("shift_phase")
TX_TURBINE = TCU_TX.index("turbine_speed_rpm")
TX_LOCKUP = TCU_TX.index("lockup_state")
TX_REQ = TCU_TX.index("torque_reduction_request")
TX_LIMIT = TCU_TX.index("torque_reduction_limit_nm")

SPEC = ParamSpec("tcu", [
    Param("fill_time_s", "s", 0.0, 1.0, "on-coming clutch fill"),
    Param("fill_share", "-", 0.0, 0.2, "capacity share while filling (kiss point)"),
    Param("torque_phase_s", "s", 0.02, 2.0, "torque hand-over ramp"),
    Param("inertia_phase_target_s", "s", 0.05, 3.0, "aimed duration of the speed change"),
    Param("inertia_phase_timeout_s", "s", 0.2, 10.0, "speed change not done by then: close anyway"),
    Param("pull_inertia_kg_m2", "kg m^2", 0.005, 5.0, "inertia the on-coming clutch slows in an upshift's inertia "
          "phase: the turbine and, through the nearly coupled open converter, the pump and the engine"),
    Param("end_ramp_s", "s", 0.01, 2.0, "on-coming ramp to full capacity"),
    Param("hold_margin", "-", 1.0, 3.0, "off-going capacity over the torque it carries"),
    Param("oncoming_margin", "-", 0.8, 2.0, "on-coming capacity over the input torque"),
    Param("release_share", "-", 0.1, 1.0, "off-going share of input torque in a power-on downshift"),
    Param("power_on_threshold_nm", "N m", 0.0, 200.0, "input torque above which a shift is power-on"),
    Param("sync_rpm", "rpm", 1.0, 300.0, "on-coming slip that counts as synchronous"),
    Param("garage_shift_s", "s", 0.05, 3.0, "N->D / N->R engagement ramp"),
    Param("park_speed_rad_s", "rad/s", 0.0, 50.0, "the pawl engages below this carrier speed"),
    Param("lockup_min_gear", "-", 1.0, 6.0, "lock-up allowed from this gear"),
    Param("lockup_min_turbine_rpm", "rpm", 500.0, 5000.0, "lock-up allowed above this turbine speed"),
    Param("lockup_ramp_s", "s", 0.01, 5.0, "lock-up apply ramp"),
    Param("hydraulic_lag_s", "s", 1e-4, 0.5, "clutch pressure response (first order)"),
], __name__)

# state layout
S_GEAR = 0          # engaged gear: -1 R, 0 N/P, 1..6
S_FROM = 1
S_TO = 2
S_PHASE = 3         # 0 none, 1 fill, 2 torque, 3 inertia, 4 end
S_TIMER = 4
S_POWER_ON = 5
S_REQ = 6           # torque reduction requested
S_LIMIT = 7         # torque ceiling asked for [N m]
S_LOCKUP_STATE = 8  # 0 open, 1 slipping, 2 locked
S_GARAGE = 9        # garage engagement progress 0..1
S_LOCKUP_CMD = 10   # lock-up apply ramp 0..1
N_STATE = 11

RPM = 30.0 / 3.141592653589793
MIN_TO_GO_SHARE = 0.2   # inertia phase: the time to go the pull assumes never falls below this share of the target


@njit(cache=True, inline="always")
def _elem(gear):
    return gb.E_REVERSE if gear < 0 else gb.E_GEAR1 + gear - 1


@njit(cache=True, inline="always")
def _ratio(gp, gear):
    return -gp.reverse_ratio if gear < 0 else gp.gear_ratios[gear - 1]


@njit(cache=True, inline="always")
def step(p, gp, cp, x, cmd, cap, selector, gear_request, engine_torque_nm, w_pump, w_turbine, w_carrier,
         dt):
    """One TCU tick: fills cmd (capacity share per element, 0..1)."""
    for k in range(cmd.shape[0]):
        cmd[k] = 0.0
    t_in = engine_torque_nm * tc.torque_ratio(cp, w_pump, w_turbine)   # turbine torque estimate
    sel = int(selector)
    x[S_REQ] = 0.0
    x[S_LIMIT] = 0.0
    if sel != 3:
        x[S_PHASE] = 0.0
        if sel == 0:
            x[S_GEAR] = 0.0
            x[S_GARAGE] = 0.0
            if abs(w_carrier) < p.park_speed_rad_s:
                cmd[gb.E_PARK] = 1.0
        elif sel == 2:
            x[S_GEAR] = 0.0
            x[S_GARAGE] = 0.0
        else:
            if x[S_GEAR] != -1.0:
                x[S_GEAR] = -1.0
                x[S_GARAGE] = 0.0
            x[S_GARAGE] = min(x[S_GARAGE] + dt / p.garage_shift_s, 1.0)
            cmd[gb.E_REVERSE] = x[S_GARAGE]
    else:
        if x[S_GEAR] < 1.0:      # garage shift into 1st
            x[S_GEAR] = 1.0
            x[S_GARAGE] = 0.0
        x[S_GARAGE] = min(x[S_GARAGE] + dt / p.garage_shift_s, 1.0)
        gear = int(x[S_GEAR])
        req = int(gear_request)
        if x[S_PHASE] == 0.0:
            cmd[_elem(gear)] = x[S_GARAGE]
            if 1 <= req <= 6 and req != gear and x[S_GARAGE] >= 1.0:
                x[S_FROM] = gear
                x[S_TO] = gear + 1 if req > gear else gear - 1
                x[S_PHASE] = 1.0
                x[S_TIMER] = 0.0
                x[S_POWER_ON] = 1.0 if t_in > p.power_on_threshold_nm else 0.0
        if x[S_PHASE] > 0.0:
            _shift(p, gp, x, cmd, cap, t_in, w_turbine, w_carrier, dt)
    # converter lock-up: applied on a ramp; opened on the same ramp during a shift (a dump at the shift's start
    # unloads the engine at once and leaves an output-torque hole in the torque phase that no cut can fill),
    # and at once where lock-up is not allowed at all (low gear or speed, not in D)
    lu = 0.0
    allowed = x[S_GEAR] >= p.lockup_min_gear and sel == 3 and w_turbine * RPM > p.lockup_min_turbine_rpm
    if allowed and x[S_PHASE] == 0.0:
        lu = min(x[S_LOCKUP_CMD] + dt / p.lockup_ramp_s, 1.0)
    elif allowed:
        lu = max(x[S_LOCKUP_CMD] - dt / p.lockup_ramp_s, 0.0)
    x[S_LOCKUP_CMD] = lu
    cmd[gb.E_LOCKUP] = lu
    if lu <= 0.0:
        x[S_LOCKUP_STATE] = 0.0
    elif lu >= 1.0 and abs(w_pump - w_turbine) * RPM < 10.0:
        x[S_LOCKUP_STATE] = 2.0
    else:
        x[S_LOCKUP_STATE] = 1.0


@njit(cache=True, inline="always")
def _shift(p, gp, x, cmd, cap, t_in, w_turbine, w_carrier, dt):
    x[S_TIMER] += dt
    g_from = int(x[S_FROM])
    g_to = int(x[S_TO])
    e_off = _elem(g_from)
    e_on = _elem(g_to)
    cap_off = gp.clutch_capacity_nm[e_off - gb.E_REVERSE]
    cap_on = gp.clutch_capacity_nm[e_on - gb.E_REVERSE]
    up = g_to > g_from
    power_on = x[S_POWER_ON] > 0.5
    hold = min(p.hold_margin * abs(t_in) / cap_off, 1.0)
    slip_on = w_turbine - _ratio(gp, g_to) * gp.final_drive * w_carrier
    phase = x[S_PHASE]
    if phase == 1.0:
        cmd[e_on] = p.fill_share
        cmd[e_off] = hold
        if x[S_TIMER] >= p.fill_time_s:
            x[S_PHASE] = 2.0 if (up or not power_on) else 3.0
            x[S_TIMER] = 0.0
    elif phase == 2.0:
        r = min(x[S_TIMER] / p.torque_phase_s, 1.0)
        if up or not power_on:
            cmd[e_on] = p.fill_share + r * p.oncoming_margin * abs(t_in) / cap_on
            cmd[e_off] = (1.0 - r) * hold
            if r >= 1.0:
                x[S_PHASE] = 3.0
                x[S_TIMER] = 0.0
        else:   # power-on downshift after synchronism: close the on-coming, open the off-going
            cmd[e_on] = p.fill_share + r * (1.0 - p.fill_share)
            if r >= 1.0:
                x[S_PHASE] = 4.0
                x[S_TIMER] = 0.0
    elif phase == 3.0:
        if up or not power_on:
            # time-to-go guidance: the decel that reaches synchronism at the target time from the slip now
            # (J_t |slip| / target, as before, decays the slip exponentially with the target as time constant,
            # 3 of them to the sync threshold, and J_t alone left out the engine and pump, which the open
            # converter drags down with the turbine at SR ~ 0.95: a 1.0 s inertia phase for 0.35 s aimed at).
            # The slip is measured, so a wrong torque estimate is corrected on the way; the floor bounds it.
            to_go = max(p.inertia_phase_target_s - x[S_TIMER], MIN_TO_GO_SHARE * p.inertia_phase_target_s)
            pull = p.pull_inertia_kg_m2 * abs(slip_on) / to_go
            # the clutch carries mu(slip)/mu_ref of its capacity (less near synchronism): command for that
            share = gb.friction_share(gp, slip_on)
            cmd[e_on] = min((p.oncoming_margin * abs(t_in) + pull) / (cap_on * share), 1.0)
            if up and power_on:
                x[S_REQ] = 1.0
                x[S_LIMIT] = max(t_in, 0.0)
        else:
            cmd[e_on] = p.fill_share
            cmd[e_off] = p.release_share * abs(t_in) / cap_off
        if abs(slip_on) * RPM < p.sync_rpm or x[S_TIMER] > p.inertia_phase_timeout_s:
            x[S_PHASE] = 2.0 if (power_on and not up) else 4.0
            x[S_TIMER] = 0.0
    if x[S_PHASE] == 4.0:
        r = min(x[S_TIMER] / p.end_ramp_s, 1.0)
        start = min(max(cap[e_on] / cap_on, p.fill_share), 1.0)
        cmd[e_on] = start + r * (1.0 - start)
        if r >= 1.0:
            x[S_GEAR] = g_to
            x[S_PHASE] = 0.0
            x[S_TIMER] = 0.0
            cmd[e_on] = 1.0


@njit(cache=True, inline="always")
def outputs(x, w_turbine, tx):
    """The TCU's CAN frame contents (TCU_TX order)."""
    tx[TX_GEAR] = x[S_GEAR]
    tx[TX_TARGET] = x[S_TO] if x[S_PHASE] > 0.0 else x[S_GEAR]
    tx[TX_PHASE] = x[S_PHASE]
    tx[TX_TURBINE] = w_turbine * RPM
    tx[TX_LOCKUP] = x[S_LOCKUP_STATE]
    tx[TX_REQ] = x[S_REQ]
    tx[TX_LIMIT] = x[S_LIMIT]
