"""The start equilibrium (issue 13, obs. 3): every run starts where the scenario's t = 0 inputs hold it.

The equilibrium is settled numerically, not solved: a pre-roll of the whole loop (model side, CAN, bench)
with the scenario's inputs frozen at their t = 0 values and the car held, run until the half-shaft torque
and the engine speed stop changing, and not recorded. It therefore comes out of the same functions the
step uses, whatever they become (engine map, idle controller, converter, pump drag and mesh losses, dyno
loop delay, lash): the idle torque balance, the shaft twist T/k (plus half the lash), the engine lag and
idle integrator at their steady values, the clutches and the output dynos' integrators, torque meters and
delay lines at the static torque.

Stage 1 holds the car with the output dynos at the start speed (the program's output-hold mode): the
driveline settles against them, at rest or rolling (a rolling start keeps the road speed; its road-load
balance is the scenario's to keep, with the dynos holding speed or the driver following the cycle). Stage 2,
for a start at rest with the brake applied at t = 0 (or a driver following a cycle, who holds the brake at
a stop), hands the car to the vehicle model with that brake: the brake's stick state, the tires and the
wheels take up the driveline's torque, so the brake is pre-loaded to hold it. Then the clock restarts at
t = 0 with the driveline, engine, ECU and driver states kept, the vehicle's position and the events reset,
and fresh recorders and safety state.
"""

from __future__ import annotations

import numpy as np

from rt_worker import safety
from rt_worker.bench import interface as bi
from rt_worker.bench import plant
from rt_worker.model import side, vehicle
from rt_worker.signals import CH, N_CHANNELS

CHUNK_S = 0.25        # convergence is judged on means over chunks of this length
MIN_S = 1.0           # each stage runs at least this long (the garage engagement takes 0.4 s)
MAX_S = 12.0          # and at most this long
TOL_NM = 0.05         # change of the chunk-mean half-shaft torque sum that counts as settled
TOL_RPM = 0.05        # and of the chunk-mean engine speed
REST_MPS = 0.01


def frozen(prog: side.Program, hold_w: float | None) -> side.Program:
    """The program with every input held at its t = 0 value and only the t = 0 events; hold_w: the output
    dynos hold the wheels at this speed instead of the vehicle model."""
    def at0(xs, ys):
        return (xs, ys) if xs.shape[0] == 0 else (np.zeros(1), np.array([np.interp(0.0, xs, ys)]))

    sel_t, sel_v = prog.selector_t, prog.selector_v
    if sel_t.shape[0]:
        first = sel_v[sel_t <= 0.0]
        sel_t, sel_v = (np.zeros(1), first[-1:].copy()) if first.shape[0] else (np.zeros(0), np.zeros(0))
    keep = prog.ev_t <= 0.0
    hold = hold_w is not None
    wheel = (np.zeros(1), np.array([hold_w])) if hold else (prog.wheel_t, prog.wheel_v)
    return prog._replace(
        hold_output=hold, cyc_t=at0(prog.cyc_t, prog.cyc_v)[0], cyc_v=at0(prog.cyc_t, prog.cyc_v)[1],
        pedal_t=at0(prog.pedal_t, prog.pedal_v)[0], pedal_v=at0(prog.pedal_t, prog.pedal_v)[1],
        brake_t=at0(prog.brake_t, prog.brake_v)[0], brake_v=at0(prog.brake_t, prog.brake_v)[1],
        selector_t=sel_t, selector_v=sel_v, wheel_t=wheel[0], wheel_v=wheel[1], schedule_by_distance=False,
        mu_l_x=at0(prog.mu_l_x, prog.mu_l_y)[0], mu_l_y=at0(prog.mu_l_x, prog.mu_l_y)[1],
        mu_r_x=at0(prog.mu_r_x, prog.mu_r_y)[0], mu_r_y=at0(prog.mu_r_x, prog.mu_r_y)[1],
        grade_x=at0(prog.grade_x, prog.grade_y)[0], grade_y=at0(prog.grade_x, prog.grade_y)[1],
        ev_t=prog.ev_t[keep], ev_kind=prog.ev_kind[keep], ev_value=prog.ev_value[keep])


def _pre_roll(s, dt, prog, tick0: int):
    """Run the loop on prog in chunks until settled; returns (the next tick, the last chunk's mean
    half-shaft torque sum)."""
    n = int(round(CHUNK_S / dt))
    trace = np.zeros((n, N_CHANNELS))
    # the scenario's limits judge the run, not the settling before it (a limit the start state already violates
    # trips in the run's first ticks, where it is shown and archived); the non-finite guards stay on
    no = s.safety.ch[:0]
    guards_only = s.safety._replace(ch=no, lo=s.safety.lo[:0], hi=s.safety.hi[:0], level=no, hold_ticks=no)
    last = None
    t = 0.0
    while True:
        ran, _ = s.ticks(tick0, n, 1, trace, 0, safety_params=guards_only, prog=prog)
        tick0 += ran
        t += ran * dt
        if s.safety_state.s[safety.S_ACTIVE]:
            raise RuntimeError(f"{s.scenario.name}: the start equilibrium's pre-roll hit a non-finite guard")
        now = (np.mean(trace[:, CH.halfshaft_torque_left_nm] + trace[:, CH.halfshaft_torque_right_nm]),
               np.mean(trace[:, CH.engine_speed_rpm]))
        if t >= MAX_S or (t >= MIN_S and last is not None and abs(now[0] - last[0]) < TOL_NM
                          and abs(now[1] - last[1]) < TOL_RPM):
            return tick0, now[0]
        last = now


def settle(s, dt: float, v0: float, w_wheel: float) -> None:
    """Bring the Simulation s (states from its first guess) to its start equilibrium (its `ticks`: whole ticks,
    unpaced), dt its tick. Sets s.start_halfshaft_nm, the static half-shaft torque sum it settled at."""
    prog = s.prog
    tick, s.start_halfshaft_nm = _pre_roll(s, dt, frozen(prog, w_wheel if not prog.hold_output else
                                          float(np.interp(0.0, prog.wheel_t, prog.wheel_v))), 0)
    braked = prog.closed_loop or (prog.brake_t.shape[0] and np.interp(0.0, prog.brake_t, prog.brake_v) > 0.0)
    vehicle_settled = abs(v0) < REST_MPS and not prog.hold_output and braked
    if vehicle_settled:
        _, s.start_halfshaft_nm = _pre_roll(s, dt, frozen(prog, None), tick)
    ms = s.ms
    keep = [a.copy() for a in (ms.engine, ms.ecu, ms.driver)]
    held = [a.copy() for a in (ms.body, ms.wheels, ms.brakes)]
    side.initial_state(s.params.model, ms, prog, v0, s.buf.meas[bi.M_IN_SPEED], 0.0)
    for a, b in zip((ms.engine, ms.ecu, ms.driver), keep, strict=True):
        a[:] = b
    if vehicle_settled:   # the car as the brake holds it, back at the start position
        for a, b in zip((ms.body, ms.wheels, ms.brakes), held, strict=True):
            a[:] = b
        ms.body[vehicle.V_DIST] = 0.0
    x = s.ps.x
    for i in (plant.X_E_AIRGAP, plant.X_E_OUT, plant.X_E_LOSS, plant.X_E_ABS_IN, plant.X_E_IN_SHAFT,
              plant.X_IN_CLIPPED_S):
        x[i] = 0.0
    s.safety_state = safety.make_state(len(s.safety_config.limits))
