"""TCU emulation (DESIGN 4): executes clutch-to-clutch shifts with clutch pressure profiles, asks the
ECU for torque reduction over CAN, schedules the converter lock-up. In a TiL cell the real TCU does
this; the emulation lets the whole bench run in pure simulation and is a CAN node like the real one.

A shift: fill (on-coming fills, off-going drops to a holding capacity), torque phase (torque hands
over from the off-going to the on-coming clutch), inertia phase (the on-coming clutch pulls the turbine
to the new synchronous speed; the ECU cuts torque), end (on-coming to full). A power-on downshift does
the inertia phase first: the off-going clutch slips so the engine flares the turbine up to the lower
gear's speed, then the torque hands over to the on-coming clutch at synchronism.

Inertia phase (every shift type): the slip s to the new gear (closed by the on-coming clutch, or in a
power-on downshift by the engine as the off-going clutch lets go) follows a profile from its value s0 at
the phase's start: its rate rises over t_r to a plateau A, holds, and lands over t_l at zero, so
s0 = A (T - t_r/2 - t_l/2). The clutch torque that changes the speed of the input inertia J (turbine, and
pump and engine through the converter) is J |ds/dt|: it rises and falls on ramps. The old guidance (a
constant rate to the target time) ended with a step of J s0 / T in the clutch torque at synchronism (1-2
at 40 % pedal: ~75 N m at the turbine, 320 N m per half-shaft) that rang the 4.6 Hz shuffle mode: a step's
2-8 Hz band content is ~35 % of its height, a ramp's over 0.15 s ~20 %, a triangle's over 0.6 s ~12 %.
  power-on upshift  t_r short, t_l set: the TCU asks the ECU for its cut over the plateau (the cut, on at
                    once, takes the place of the pull in the output torque) and drops the request at the
                    landing, over which the ECU ramps the cut out (ramp_out_s ~ t_l)
  downshifts        no cut to hide the pull: a triangle, t_r = t_l = T/2
The plateau J A is bounded, pull_share_max of the input torque (what a cut of that depth can take away,
or in a power-on downshift what the engine has to spare) but at least pull_min_nm: the phase is made
longer where the bound needs it, T = max(T_type, t_r/2 + t_l/2 + J s0 / pull_max) (at low pedal the
speed change takes more torque than the engine makes: a cut table that saturates there says so). The
tracking is closed on the measured slip, ds/dt = ds_ref/dt + k (s_ref - s), so a wrong torque estimate or
inertia is corrected on the way.
"""


from rt_worker.bench import gearbox as gb
from rt_worker.bench import torque_converter as tc
from rt_worker.jit import helper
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
    Param("inertia_phase_target_s", "s", 0.05, 3.0, "aimed duration of the speed change, upshifts"),
    Param("inertia_phase_power_down_s", "s", 0.05, 3.0, "aimed duration of the flare, power-on downshifts"),
    Param("inertia_phase_coast_down_s", "s", 0.05, 3.0, "aimed duration of the speed change, coast downshifts: "
          "the on-coming clutch pulls the input up against the wheels (a decel pulse at the wheels), so slower"),
    Param("sync_gain_per_s", "1/s", 0.0, 100.0, "slip tracking gain of the inertia phase's profile"),
    Param("inertia_rise_up_s", "s", 0.0, 1.0, "rise of the speed change's rate, power-on upshifts"),
    Param("inertia_landing_up_s", "s", 0.01, 1.0, "landing of the speed change's rate at synchronism, upshifts"),
    Param("pull_share_max", "-", 0.05, 2.0, "bound on the speed change's torque as a share of the input torque"),
    Param("pull_min_nm", "N m", 1.0, 500.0, "the bound's floor (coast shifts, low torque)"),
    Param("inertia_phase_timeout_s", "s", 0.2, 10.0, "speed change not done by then: close anyway"),
    Param("pull_inertia_kg_m2", "kg m^2", 0.005, 5.0, "inertia the on-coming clutch slows in an upshift's inertia "
          "phase: the turbine and, through the nearly coupled open converter, the pump and the engine"),
    Param("end_ramp_s", "s", 0.01, 2.0, "on-coming ramp to full capacity"),
    Param("hold_margin", "-", 1.0, 3.0, "off-going capacity over the torque it carries"),
    Param("oncoming_margin", "-", 0.8, 2.0, "on-coming capacity over the input torque"),
    Param("power_on_threshold_nm", "N m", 0.0, 200.0, "input torque above which a shift is power-on"),
    Param("sync_rpm", "rpm", 1.0, 300.0, "on-coming slip that counts as synchronous"),
    Param("garage_shift_s", "s", 0.05, 3.0, "N->D / N->R engagement ramp"),
    Param("park_speed_rad_s", "rad/s", 0.0, 50.0, "the pawl engages below this carrier speed"),
    Param("lockup_min_gear", "-", 1.0, 6.0, "lock-up allowed from this gear"),
    Param("lockup_min_turbine_rpm", "rpm", 500.0, 5000.0, "lock-up allowed above this turbine speed"),
    Param("lockup_ramp_s", "s", 0.01, 5.0, "lock-up apply ramp"),
    Param("lockup_pull_inertia_kg_m2", "kg m^2", 0.01, 5.0, "engine and pump inertia the lock-up clutch pulls "
          "to the turbine's speed"),
    Param("lockup_sync_s", "s", 0.05, 5.0, "time constant of the lock-up's slip closing"),
    Param("lockup_delay_s", "s", 0.0, 10.0, "the lock-up applies no sooner after a shift"),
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
S_SLIP0 = 11        # |slip| at the inertia phase's start [rad/s]
S_T_INERTIA = 12    # inertia phase duration aimed at [s]
S_RISE = 13         # its rate's rise time [s]
S_LAND = 14         # its rate's landing time [s]
S_LOCKUP_HOLD = 15  # time left before the lock-up may apply again after a shift [s]
N_STATE = 16

RPM = 30.0 / 3.141592653589793


@helper
def _elem(gear):
    return gb.E_REVERSE if gear < 0 else gb.E_GEAR1 + gear - 1


@helper
def _ratio(gp, gear):
    return -gp.reverse_ratio if gear < 0 else gp.gear_ratios[gear - 1]


@helper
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
    # converter lock-up: applied on a ramp; opened on the same ramp during a power-on shift (a dump at the
    # shift's start unloads the engine at once and leaves an output-torque hole in the torque phase that no cut
    # can fill), at once in a coast downshift (the engine carries ~no torque, so the dump costs nothing, and a
    # slipping lock-up made the on-coming clutch pull the engine up rigidly, at the speed's rate: 230 N m in
    # the half-shafts' 2-8 Hz band at 5->4 in FTP-75) and where lock-up is not allowed at all (low gear or
    # speed, not in D). After a shift it waits lockup_delay_s: a coast downshift often ends in the driver's
    # tip-in, and the open converter takes that in softly, where a lock-up applied at once locked the
    # accelerating engine onto the driveline while the half-shafts crossed their lash (+-100 N m in the band)
    x[S_LOCKUP_HOLD] = max(x[S_LOCKUP_HOLD] - dt, 0.0)
    lu = 0.0
    allowed = x[S_GEAR] >= p.lockup_min_gear and sel == 3 and w_turbine * RPM > p.lockup_min_turbine_rpm
    coast_down = x[S_PHASE] > 0.0 and x[S_TO] < x[S_FROM] and x[S_POWER_ON] < 0.5
    if coast_down:
        lu = 0.0
    elif allowed and x[S_PHASE] == 0.0 and x[S_LOCKUP_HOLD] <= 0.0:
        lu = min(x[S_LOCKUP_CMD] + dt / p.lockup_ramp_s, 1.0)
    elif allowed:
        lu = max(x[S_LOCKUP_CMD] - dt / p.lockup_ramp_s, 0.0)
    x[S_LOCKUP_CMD] = lu
    # the ramp bounds the lock-up clutch's torque, not its slip: applied at 300 rpm of slip (a coast
    # downshift leaves the engine at idle under the turbine) it snapped the engine up in ~0.1 s, 280 N m on
    # each half-shaft. Until it locks it is commanded for the engine torque it takes over and a pull that
    # closes the slip with time constant lockup_sync_s: T = |T_e| + J_e |w_p - w_t| / lockup_sync_s
    slip_lu = w_pump - w_turbine
    if lu > 0.0 and x[S_LOCKUP_STATE] < 2.0:
        t_lu = abs(engine_torque_nm) + p.lockup_pull_inertia_kg_m2 * abs(slip_lu) / p.lockup_sync_s
        lu = min(lu, t_lu / (gp.lockup_capacity_nm * gb.friction_share(gp, slip_lu)))
    cmd[gb.E_LOCKUP] = lu
    if lu <= 0.0:
        x[S_LOCKUP_STATE] = 0.0
    elif abs(slip_lu) * RPM < 10.0:
        x[S_LOCKUP_STATE] = 2.0
    elif x[S_LOCKUP_STATE] < 2.0 or abs(slip_lu) * RPM > 50.0:
        x[S_LOCKUP_STATE] = 1.0


@helper
def _profile(x, t):
    """(|slip| reference, its rate) of the inertia phase's profile (module doc) at time t in the phase."""
    s0, big_t, t_r, t_l = x[S_SLIP0], x[S_T_INERTIA], x[S_RISE], x[S_LAND]
    a = s0 / (big_t - 0.5 * (t_r + t_l))
    t = min(t, big_t)
    if t < t_r:
        return s0 - 0.5 * a * t * t / t_r, -a * t / t_r
    if t <= big_t - t_l:
        return s0 - a * (0.5 * t_r + t - t_r), -a
    rem = big_t - t
    return 0.5 * a * rem * rem / t_l, -a * rem / t_l


@helper
def _pull(p, x, slip):
    """Torque [N m, >= 0] that takes |slip| down the profile at time S_TIMER."""
    m_ref, rate_ref = _profile(x, x[S_TIMER])
    rate = rate_ref + p.sync_gain_per_s * (m_ref - abs(slip))
    return p.pull_inertia_kg_m2 * max(-rate, 0.0)


@helper
def _enter_inertia(p, x, slip, t_in, up, power_on):
    x[S_PHASE] = 3.0
    x[S_TIMER] = 0.0
    x[S_SLIP0] = abs(slip)
    pull_max = max(p.pull_share_max * abs(t_in), p.pull_min_nm)
    if up and power_on:   # rise and landing fixed (the ECU's cut ramps out over the landing)
        t_r, t_l = p.inertia_rise_up_s, p.inertia_landing_up_s
        big_t = max(p.inertia_phase_target_s, 0.5 * (t_r + t_l) + p.pull_inertia_kg_m2 * abs(slip) / pull_max)
    else:                 # a triangle: A = 2 s0 / T
        t_type = p.inertia_phase_target_s if up else (
            p.inertia_phase_power_down_s if power_on else p.inertia_phase_coast_down_s)
        big_t = max(t_type, 2.0 * p.pull_inertia_kg_m2 * abs(slip) / pull_max)
    big_t = min(big_t, 0.8 * p.inertia_phase_timeout_s)
    if not (up and power_on):
        t_r, t_l = 0.5 * big_t, 0.5 * big_t
    x[S_T_INERTIA] = big_t
    x[S_RISE] = max(t_r, 1e-3)
    x[S_LAND] = max(t_l, 1e-3)


@helper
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
    power_down = power_on and not up
    hold = min(p.hold_margin * abs(t_in) / cap_off, 1.0)
    slip_on = w_turbine - _ratio(gp, g_to) * gp.final_drive * w_carrier
    slip_off = w_turbine - _ratio(gp, g_from) * gp.final_drive * w_carrier
    phase = x[S_PHASE]
    if phase == 1.0:
        cmd[e_on] = p.fill_share
        cmd[e_off] = hold
        if x[S_TIMER] >= p.fill_time_s:
            if power_down:
                _enter_inertia(p, x, slip_on, t_in, up, power_on)
            else:
                x[S_PHASE] = 2.0
                x[S_TIMER] = 0.0
    elif phase == 2.0:
        r = min(x[S_TIMER] / p.torque_phase_s, 1.0)
        if not power_down:
            cmd[e_on] = p.fill_share + r * p.oncoming_margin * abs(t_in) / cap_on
            cmd[e_off] = (1.0 - r) * hold
            if r >= 1.0:
                _enter_inertia(p, x, slip_on, t_in, up, power_on)
        else:
            # power-on downshift at synchronism: the torque hands over, the on-coming ramps up to the input
            # torque while the off-going ramps down from carrying it (the old step release let the engine
            # flare past synchronism under its own torque until the on-coming caught it)
            cmd[e_on] = p.fill_share + r * p.oncoming_margin * abs(t_in) / cap_on
            carry = min(abs(t_in) / (cap_off * gb.friction_share(gp, slip_off)), 1.0)
            cmd[e_off] = (1.0 - r) * carry
            if r >= 1.0:
                x[S_PHASE] = 4.0
                x[S_TIMER] = 0.0
    elif phase == 3.0:
        if not power_down:
            # the on-coming clutch carries the input torque and pulls the input inertia down (upshift) or up
            # (coast downshift) the landing profile; it carries mu(slip)/mu_ref of its capacity (less near
            # synchronism): command for that
            pull = _pull(p, x, slip_on)
            share = gb.friction_share(gp, slip_on)
            cmd[e_on] = min((p.oncoming_margin * abs(t_in) + pull) / (cap_on * share), 1.0)
            if up and power_on and x[S_TIMER] < x[S_T_INERTIA] - x[S_LAND]:
                x[S_REQ] = 1.0
                x[S_LIMIT] = max(t_in, 0.0)
        else:
            # the off-going clutch lets the engine accelerate the input up the landing profile: it carries the
            # input torque less what the speed change takes, J |ds/dt|
            pull = _pull(p, x, slip_on)
            cmd[e_on] = p.fill_share
            carry = max(abs(t_in) - pull, 0.0)
            cmd[e_off] = min(carry / (cap_off * gb.friction_share(gp, slip_off)), 1.0)
        if abs(slip_on) * RPM < p.sync_rpm or x[S_TIMER] > p.inertia_phase_timeout_s:
            x[S_PHASE] = 2.0 if power_down else 4.0
            x[S_TIMER] = 0.0
    if x[S_PHASE] == 4.0:
        r = min(x[S_TIMER] / p.end_ramp_s, 1.0)
        start = min(max(cap[e_on] / cap_on, p.fill_share), 1.0)
        cmd[e_on] = start + r * (1.0 - start)
        if r >= 1.0:
            x[S_GEAR] = g_to
            x[S_PHASE] = 0.0
            x[S_LOCKUP_HOLD] = p.lockup_delay_s
            x[S_TIMER] = 0.0
            cmd[e_on] = 1.0


@helper
def outputs(x, w_turbine, tx):
    """The TCU's CAN frame contents (TCU_TX order)."""
    tx[TX_GEAR] = x[S_GEAR]
    tx[TX_TARGET] = x[S_TO] if x[S_PHASE] > 0.0 else x[S_GEAR]
    tx[TX_PHASE] = x[S_PHASE]
    tx[TX_TURBINE] = w_turbine * RPM
    tx[TX_LOCKUP] = x[S_LOCKUP_STATE]
    tx[TX_REQ] = x[S_REQ]
    tx[TX_LIMIT] = x[S_LIMIT]
