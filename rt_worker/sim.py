"""The headless run (`til sim`): scenario -> model side + CAN link + SimulatedBench, ticked at 250 us.

The tick (model half, bench, finish half below) runs in one compiled loop for every clock, worker/paced.py's
`run_paced`: paced by the real-time worker, unpaced for batch runs (`Simulation.ticks`), one part of one tick at a
time for a bench adapter or clock that steps in Python (`Simulation.tick_part`). It allocates nothing, and the
trace row and the summary accumulators are filled inside it at the full tick rate (so nothing is aliased away by
the recording rate).

Order within a tick: model half -> ECU frames to the TCU -> bench -> TCU frames to the ECU -> the model's
trace channels, accumulators and limit check (finish half). Stepped in Python, the worker carries the frames
over python-can between the parts instead of the in-loop CAN link model; with the in-process TCU on a
`virtual` bus and the cantools-exact CAN nodes its trace is bit-identical to `til sim`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from rt_worker import equilibrium, safety
from rt_worker.analysis import driveline_validity as dv
from rt_worker.analysis.cycle_validity import check_trace
from rt_worker.analysis.shift_quality import shifts_detail
from rt_worker.bench import gearbox as gb
from rt_worker.bench import interface as bi
from rt_worker.bench import plant, tcu
from rt_worker.jit import helper
from rt_worker.model import can_link, side, vehicle
from rt_worker.model.can_link import ECU_TX, TCU_TX
from rt_worker.params import MAPS_DIR
from rt_worker.paramset import ParameterSet
from rt_worker.paramset import load as load_params
from rt_worker.scenario import Scenario, compile_program, duration, resolve_cycle
from rt_worker.signals import CH, N_CHANNELS, as_records

DT = 250e-6
DBC = MAPS_DIR / "can" / "til.dbc"

# summary accumulators
A_MAX_SLIP_L, A_MAX_SLIP_R, A_UP, A_DOWN, A_GEARS_SEEN, A_LAST_GEAR = 0, 1, 2, 3, 4, 5
A_STOP_TIME, A_IDLE_MIN_RPM, A_IDLE_MAX_RPM, A_NONFINITE, A_MAX_ACCEL, A_STOPS, A_IN_STOP = 6, 7, 8, 9, 10, 11, 12
A_DV = 13   # the driveline validity block (dv.track), dv.N_SLOTS slots from here
N_ACC = A_DV + dv.N_SLOTS
STOP_SETTLE_S = 2.0   # a stop counts for the idle check once the car has stood this long


class Buffers(NamedTuple):
    setp: np.ndarray
    meas: np.ndarray
    ecu_tx: np.ndarray
    tcu_rx: np.ndarray
    tcu_tx: np.ndarray
    ecu_rx: np.ndarray
    acc: np.ndarray


def make_buffers() -> Buffers:
    acc = np.zeros(N_ACC)
    acc[A_IDLE_MIN_RPM] = np.inf
    acc[A_IDLE_MAX_RPM] = -np.inf
    dv.init_block(acc, A_DV, DT, dv.load_limits())
    return Buffers(np.zeros(bi.N_SETPOINTS), np.zeros(bi.N_MEASUREMENTS), np.zeros(len(ECU_TX)),
                   np.zeros(len(ECU_TX)), np.zeros(len(TCU_TX)), np.zeros(len(TCU_TX)), acc)


@helper
def record_model(row, t, ms, b):
    """The trace channels the model side knows (its own state, the measurements, the setpoints)."""
    o = ms.out
    w = ms.wheels
    v = ms.body[vehicle.V_SPEED]
    row[CH.time_s] = t
    row[CH.vehicle_speed_kmh] = v * 3.6
    row[CH.schedule_speed_kmh] = o[side.O_VREF] * 3.6
    row[CH.distance_m] = ms.body[vehicle.V_DIST]
    row[CH.acceleration_mps2] = ms.body[vehicle.V_ACCEL]
    row[CH.grade_pct] = o[side.O_GRADE]
    row[CH.mu_left] = o[side.O_MU_L]
    row[CH.mu_right] = o[side.O_MU_R]
    row[CH.pedal] = o[side.O_PEDAL]
    row[CH.brake] = o[side.O_BRAKE]
    row[CH.selector] = o[side.O_SELECTOR]
    row[CH.engine_speed_rpm] = b.meas[bi.M_IN_SPEED] * 30.0 / np.pi
    row[CH.engine_torque_mean_nm] = o[side.O_TMEAN]
    row[CH.torque_cut_nm] = o[side.O_CUT]
    row[CH.input_torque_setpoint_nm] = b.setp[bi.SP_IN_TORQUE_MEAN_NM]  # as sent (a safe stop overrides)
    row[CH.input_shaft_torque_nm] = b.meas[bi.M_IN_TORQUE]
    for j in range(bi.N_KC_MAX):
        row[CH.combustion_mod_1_nm + j] = b.setp[bi.SP_IN_KC + j]
    row[CH.gear_request] = o[side.O_GEAR_REQ]
    row[CH.halfshaft_torque_left_nm] = b.meas[bi.M_OUT_TORQUE_L]
    row[CH.halfshaft_torque_right_nm] = b.meas[bi.M_OUT_TORQUE_R]
    row[CH.output_dyno_speed_left_rad_s] = b.meas[bi.M_OUT_SPEED_L]
    row[CH.output_dyno_speed_right_rad_s] = b.meas[bi.M_OUT_SPEED_R]
    row[CH.wheel_speed_left_rad_s] = w[0, vehicle.W_OMEGA]
    row[CH.wheel_speed_right_rad_s] = w[1, vehicle.W_OMEGA]
    row[CH.wheel_slip_left] = w[0, vehicle.W_SLIP]
    row[CH.wheel_slip_right] = w[1, vehicle.W_SLIP]
    row[CH.tire_force_left_n] = w[0, vehicle.W_FX]
    row[CH.tire_force_right_n] = w[1, vehicle.W_FX]
    row[CH.tire_mode_left] = w[0, vehicle.W_MODE]
    row[CH.tire_mode_right] = w[1, vehicle.W_MODE]
    row[CH.brake_torque_left_nm] = w[0, vehicle.W_TBRAKE]
    row[CH.misfire_cylinder] = ms.misc[side.M_MISFIRE]


# the trace channels only the bench knows: a remote bench sends them back with its measurements
BENCH_CHANNELS = np.array([CH.input_torque_airgap_nm, CH.crank_angle_rad, CH.turbine_speed_rpm, CH.gear,
                           CH.shift_phase, CH.lockup_state, CH.torque_reduction_request, CH.oncoming_capacity_nm,
                           CH.output_speed_rad_s], dtype=np.int64)


@helper
def record_bench(row, ps):
    """The BENCH_CHANNELS of the trace row, from the simulated plant's state."""
    row[CH.input_torque_airgap_nm] = ps.x[plant.X_T_AIRGAP]
    row[CH.crank_angle_rad] = ps.x[plant.X_THETA]
    row[CH.turbine_speed_rpm] = ps.q[gb.Q_T] * 30.0 / np.pi
    row[CH.gear] = ps.tcu[tcu.S_GEAR]
    row[CH.shift_phase] = ps.tcu[tcu.S_PHASE]
    row[CH.lockup_state] = ps.tcu[tcu.S_LOCKUP_STATE]
    row[CH.torque_reduction_request] = ps.tcu[tcu.S_REQ]
    cap = 0.0
    for e in range(gb.E_REVERSE, gb.N_ELEMENTS):
        cap += ps.cap[e]
    row[CH.oncoming_capacity_nm] = cap
    row[CH.output_speed_rad_s] = ps.q[gb.Q_C]


@helper
def accumulate(acc, row, dt):
    acc[A_MAX_SLIP_L] = max(acc[A_MAX_SLIP_L], abs(row[CH.wheel_slip_left]))
    acc[A_MAX_SLIP_R] = max(acc[A_MAX_SLIP_R], abs(row[CH.wheel_slip_right]))
    acc[A_MAX_ACCEL] = max(acc[A_MAX_ACCEL], abs(row[CH.acceleration_mps2]))
    g = row[CH.gear]
    if g != acc[A_LAST_GEAR]:
        if g > acc[A_LAST_GEAR] and acc[A_LAST_GEAR] >= 1.0:
            acc[A_UP] += 1.0
        elif g < acc[A_LAST_GEAR] and g >= 1.0:
            acc[A_DOWN] += 1.0
        acc[A_LAST_GEAR] = g
    if g >= 1.0:
        bit = float(1 << (int(g) - 1))   # 2^(g-1) without a pow call
        if (acc[A_GEARS_SEEN] // bit) % 2.0 == 0.0:
            acc[A_GEARS_SEEN] += bit
    # idle check at stops: car at rest on a zero schedule
    stopped = row[CH.schedule_speed_kmh] == 0.0 and abs(row[CH.vehicle_speed_kmh]) < 0.5
    if stopped:
        acc[A_STOP_TIME] += dt
        if acc[A_STOP_TIME] > STOP_SETTLE_S:
            if acc[A_IN_STOP] == 0.0:
                acc[A_STOPS] += 1.0
                acc[A_IN_STOP] = 1.0
            acc[A_IDLE_MIN_RPM] = min(acc[A_IDLE_MIN_RPM], row[CH.engine_speed_rpm])
            acc[A_IDLE_MAX_RPM] = max(acc[A_IDLE_MAX_RPM], row[CH.engine_speed_rpm])
    else:
        acc[A_STOP_TIME] = 0.0
        acc[A_IN_STOP] = 0.0
    for c in range(row.shape[0]):
        if c != CH.schedule_speed_kmh and not math.isfinite(row[c]):
            acc[A_NONFINITE] = 1.0
    dv.track(acc, A_DV, row, dt)  # half-shaft band, start-up, slip at mu 1: at the tick rate (no aliasing)


@helper
def model_half(mp, ms, prog, sp, st, tick, b):
    """First half of a tick: the model side reads the measurements and writes setpoints and ECU CAN
    signals (in its stop mode while a safe stop runs); a non-finite value starts the fast stop; a running
    safe stop overrides the setpoints; every setpoint is bounded before it leaves."""
    side.step(mp, ms, prog, tick * DT, b.meas, b.ecu_rx, b.setp, b.ecu_tx, DT, safety.model_decel_mps2(sp, st))
    safety.guard(st, side.finite(ms) and safety.all_finite(b.setp) and safety.all_finite(b.ecu_tx))
    safety.override(sp, st, b.setp, b.meas, DT)
    safety.bound(sp, st, b.setp, b.meas, DT)
    safety.zero_nonfinite(b.ecu_tx)


@helper
def finish_half(ms, sp, st, b, tick, row):
    """Last half of a tick, once the bench has answered (BENCH_CHANNELS of row filled): the model's trace
    channels, the summary accumulators, the non-finite guard on what came back, the limit check, and
    during a stop whether the measurements say it is at rest."""
    record_model(row, (tick + 1) * DT, ms, b)
    accumulate(b.acc, row, DT)  # it has looked at every trace channel for non-finite values (A_NONFINITE latches)
    safety.guard(st, b.acc[A_NONFINITE] == 0.0 and safety.all_finite(b.meas))
    safety.check(sp, st, row, tick)
    safety.settle(sp, st, b.setp, b.meas)


# _nrt=False: no numba runtime in the tick. Every namedtuple field or array bound to a name inside the loop
# cost an atomic incref/decref pair that numba's pruner could not remove across the tick's branches: 271 pairs
# a tick, half of its 2.2 us (issue 13, counted with gdb). The tick allocates nothing, so it needs no runtime,
# and an allocation added to it now fails to compile instead of slowing the loop. worker/paced.py likewise, and
# every helper the tick calls (`@helper`, rt_worker/jit.py: _nrt=False too): each is typed once and LLVM
# inlines it into the entry points, lowered with its own flags, so it must not bring the runtime back either.
# No entry point is called as a first-class function: no cfunc wrappers.
@helper
def bench_step(bp, ps, b, row):
    """The simulated bench's tick: the plant step and its trace channels (the bench server's loop runs it too,
    worker/bench_serve.py)."""
    plant.step(bp, ps, b.setp, b.tcu_rx, b.meas, b.tcu_tx, DT)
    record_bench(row, ps)


@helper
def inprocess_bench(bp, ps, can_e, can_t, b, tick, row, can):
    """The bench part of a tick with this process's plant, between the halves (here and in worker/paced.py): with
    `can`, the ECU's frames through the CAN link model to the TCU before the plant step and the TCU's frames back
    after it (without: a Python caller carries them over python-can)."""
    if can:
        can_link.can_link_step_spec(tick, b.ecu_tx, b.tcu_rx, can_e)
    bench_step(bp, ps, b, row)
    if can:
        can_link.can_link_step_spec(tick, b.tcu_tx, b.ecu_rx, can_t)


NO_NRT = {"cache": True, "_nrt": False, "no_cfunc_wrapper": True}

# the part of a tick worker/paced.py's run_paced runs: the whole tick (as many as asked), or one part of one tick
# for a caller that steps in Python between them (Simulation.tick_part)
PART_ALL, PART_MODEL, PART_BENCH, PART_FINISH = 0, 1, 2, 3


@dataclass
class SimResult:
    scenario: str
    trace: np.ndarray        # structured, fields from the signal schema
    summary: dict
    cycle: object | None


class _Loop(NamedTuple):
    """run_paced's arguments besides the run's state, for its unpaced and part-of-a-tick calls: a one-row ring,
    no commands, no link (worker/paced.py)."""
    ctl: np.ndarray
    ring: np.ndarray
    can_ring: np.ndarray
    cmds: np.ndarray
    lat: np.ndarray
    lat_bins: np.ndarray
    work_bins: np.ndarray
    ts: np.ndarray
    link: tuple
    rx: tuple


class Simulation:
    """One scenario, set up and ready to tick (batch here; the RT worker runs worker/paced.py's loop on it)."""

    def __init__(self, sc: Scenario, cycle_override: str | None = None, duration_s: float | None = None,
                 record_rate_hz: float | None = None, params: ParameterSet | None = None, settle: bool = True):
        """settle=False leaves the states at their first guess, unsettled: for compiling on them (worker/warm.py),
        or for a caller that calls settle_start() itself (the worker, to say it as a stage of its load)."""
        if cycle_override is not None:
            sc = sc.model_copy(update={"cycle": cycle_override, "profile": None})
        self.scenario = sc
        self.cycle = resolve_cycle(sc)
        self.params = params or load_params(sc.parameter_set, sc.overrides)
        self.duration_s = duration_s if duration_s is not None else duration(sc, self.cycle)
        self.prog = compile_program(sc, self.cycle)
        self.n_ticks = int(round(self.duration_s / DT))
        rate = record_rate_hz or sc.recording.rate_hz
        self.decim = max(1, int(round(1.0 / (rate * DT))))
        self.can_e, self.can_t = can_link.load_can_link(DBC, dt_s=DT)
        self.safety_config = safety.load_config(extra=sc.limits)
        self.safety = safety.compile_limits(self.safety_config, DT, self.params.model.vehicle.wheel_radius_m)
        self.safety_state = safety.make_state(len(self.safety_config.limits))
        self.ms = side.make_state()
        self.ps = plant.make_state()
        self.buf = make_buffers()
        self.row = np.zeros(N_CHANNELS)
        self.trace = np.zeros((self.n_ticks // self.decim + 1, N_CHANNELS))
        self.rows = 0
        self.tick = 0
        self._loop_args: _Loop | None = None
        if settle:
            self.settle_start()

    def settle_start(self) -> None:
        """From a first guess of the scenario's initial state to its start equilibrium (runs the compiled loop)."""
        mp, bp = self.params.model, self.params.bench
        init = self.scenario.initial
        v0 = init.speed_kmh / 3.6
        w_wheel = v0 / mp.vehicle.wheel_radius_m
        gear = init.gear
        gp = bp.gearbox
        idle = mp.engine.idle_speed_rpm * np.pi / 30.0
        if gear >= 1:
            w_eng = max(gp.gear_ratios[gear - 1] * gp.final_drive * w_wheel, idle)
        elif gear == -1:
            w_eng = max(-gp.reverse_ratio * gp.final_drive * w_wheel, idle)
        else:
            w_eng = idle
        sel = 3.0 if gear >= 1 else (1.0 if gear == -1 else 2.0)
        if self.prog.selector_t.shape[0]:
            sel = float(self.prog.selector_v[0])
        elif self.prog.closed_loop:
            sel = 3.0
        if gear == 0 and sel == 3.0:   # standing in D: 1st engaged, turbine at rest (no start-up jerk)
            gear = 1
        side.initial_state(mp, self.ms, self.prog, v0, w_eng, float(gear))
        plant.initial_state(bp, self.ps, w_eng, w_wheel, gear, sel)
        self.buf.meas[bi.M_IN_SPEED] = w_eng
        self.buf.meas[bi.M_OUT_SPEED_L] = w_wheel
        self.buf.meas[bi.M_OUT_SPEED_R] = w_wheel
        self.buf.ecu_rx[side.RX_GEAR] = gear
        self.buf.ecu_rx[side.RX_TARGET] = gear
        equilibrium.settle(self, DT, v0, w_wheel)   # from this first guess to the start equilibrium
        self.buf.acc[:] = make_buffers().acc
        self.buf.acc[A_LAST_GEAR] = self.ps.tcu[tcu.S_GEAR]
        self.e0 = plant.stored_energy(bp, self.ps)

    def _loop(self) -> _Loop:
        if self._loop_args is None:
            from rt_worker.worker import clock, handover, paced  # (paced compiles this module's halves)

            n_can = len(self.buf.ecu_tx) + len(self.buf.tcu_tx)
            bins = np.zeros(clock.N_BINS + 1, dtype=np.int64)
            # no end tick; a batch run's stop has no wall-clock limit
            ctl = paced.make_ctl(-1, np.iinfo(np.int64).max)
            self._loop_args = _Loop(ctl, np.zeros((1, N_CHANNELS)), np.zeros((1, n_can)),
                                    np.zeros((1, 3)), np.zeros(paced.N_LAT, dtype=np.int64), bins, bins.copy(),
                                    np.zeros(2, dtype=np.int64), paced.make_link(), handover.make(self.buf.ecu_rx))
        return self._loop_args

    def _run(self, tick0: int, n: int, decim: int, trace, row0: int, part: int, ring, safety_params, prog,
             can_ring=None) -> tuple[int, int]:
        """run_paced unpaced from tick0; (ticks run, rows written)."""
        from rt_worker.worker import paced

        lp = self._loop()
        ctl = lp.ctl
        ctl[paced.C_TICK], ctl[paced.C_ROWS], ctl[paced.C_STOP_AT], ctl[paced.C_PART] = tick0, row0, tick0 + n, part
        tick = paced.run_paced(self.params.model, self.ms, self.prog if prog is None else prog, self.params.bench,
                               self.ps, self.safety if safety_params is None else safety_params, self.safety_state,
                               self.can_e, self.can_t, self.buf, decim, trace, self.row,
                               lp.ring if ring is None else ring, lp.can_ring if can_ring is None else can_ring, ctl,
                               lp.cmds, lp.lat, lp.lat_bins,
                               lp.work_bins, lp.ts, 0, *lp.link, *lp.rx)
        return tick - tick0, int(ctl[paced.C_ROWS]) - row0

    def ticks(self, tick0: int, n: int, decim: int, trace: np.ndarray, row0: int, safety_params=None,
              prog=None, can_ring: np.ndarray | None = None) -> tuple[int, int]:
        """Up to n whole ticks from tick0, unpaced; every `decim`-th tick goes into trace[row0 + k]. Stops early
        once a safe stop has brought the bench to (measured) rest. Returns (ticks run, rows written). Its safety
        limits and program unless given (the start pre-roll's); can_ring (n rows or more): each tick's ECU then
        TCU CAN signals at row tick % len(can_ring), as the real-time loop keeps them."""
        if n <= 0:
            return 0, 0
        return self._run(tick0, n, decim, trace, row0, PART_ALL, None, safety_params, prog, can_ring)

    def tick_part(self, part: int, tick: int, ring: np.ndarray | None = None) -> None:
        """One part of tick `tick` (PART_MODEL, PART_BENCH: the plant without the CAN link model, PART_FINISH:
        the row then goes into ring[tick % len(ring)])."""
        self._run(tick, 1, 1, self.trace, 0, part, ring, None, None)

    def advance(self, n: int) -> None:
        n = min(n, self.n_ticks - self.tick)
        ran, rows = self.ticks(self.tick, n, self.decim, self.trace, self.rows)
        self.rows += rows
        self.tick += ran
        if self.safety_state.s[safety.S_DONE]:
            self.n_ticks = self.tick  # stopped safely: the run ends here

    def run(self, progress=None, chunk_s: float = 20.0) -> SimResult:
        t0 = time.perf_counter()
        chunk = int(chunk_s / DT)
        while self.tick < self.n_ticks:
            self.advance(chunk)
            if progress:
                progress(self.tick * DT, self.duration_s)
        wall = time.perf_counter() - t0
        return SimResult(self.scenario.name, as_records(self.trace[: self.rows]), self.summary(wall),
                         self.cycle)

    def summary(self, wall_s: float) -> dict:
        acc = self.buf.acc
        tr = as_records(self.trace[: self.rows])
        cyc = None
        if self.cycle is not None:
            cyc = check_trace(self.cycle.time_s, self.cycle.speed_mps, tr["time_s"], tr["vehicle_speed_kmh"] / 3.6)
            cyc = {"name": self.cycle.name, **cyc.to_dict()}
        gears_seen = [g for g in range(1, 7) if (int(acc[A_GEARS_SEEN]) >> (g - 1)) & 1]
        shifts = shifts_detail(tr, self.params.values)
        sim_t = self.tick * DT
        return {
            "scenario": self.scenario.name,
            "parameter_set": self.params.name,
            "parameter_set_sha256": self.params.sha256,
            "sim_time_s": sim_t,
            "wall_time_s": wall_s,
            "real_time_factor": sim_t / wall_s if wall_s > 0 else None,
            "steps": self.tick,
            "distance_km": float(self.ms.body[vehicle.V_DIST] / 1000.0),
            "shifts": int(acc[A_UP] + acc[A_DOWN]),
            "upshifts": int(acc[A_UP]),
            "downshifts": int(acc[A_DOWN]),
            "gears_used": gears_seen,
            "cycle": cyc,
            # half-shaft oscillation, start-up, hunting, creep, roll-back, slip: each value, unit, limit, verdict
            "driveline": dv.check(acc, A_DV, tr, shifts, self.prog.closed_loop, self.scenario.output_hold,
                                  dv.load_limits()),
            "max_slip": {"left": float(acc[A_MAX_SLIP_L]), "right": float(acc[A_MAX_SLIP_R])},
            **self.energy_report(),
            "idle": {"stops": int(acc[A_STOPS]),
                     "min_rpm": float(acc[A_IDLE_MIN_RPM]) if acc[A_STOPS] else None,
                     "max_rpm": float(acc[A_IDLE_MAX_RPM]) if acc[A_STOPS] else None},
            "max_accel_mps2": float(acc[A_MAX_ACCEL]),
            "input_drive": self.input_drive_report(),
            "nonfinite": bool(acc[A_NONFINITE]),
            "final_gear": int(self.ps.tcu[tcu.S_GEAR]),
            "safety": self.safety_report(),
            # per shift: phases, output torque dip/overshoot, jerk, flare, tie-up, clutch energy (at the trace rate)
            "shifts_detail": shifts,
        }

    def input_drive_report(self) -> dict:
        """Time the input drive's peak torque rating clipped mean + pulse (the played pulse was not the
        engine's then): a warning the summary carries, since nothing else in it would show it."""
        clipped = float(self.ps.x[plant.X_IN_CLIPPED_S])
        peak = self.params.bench.input_dyno.torque_peak_nm
        warning = (f"input drive at its {peak:.0f} N m peak rating for {clipped:.3f} s: the torque pulse was clipped"
                   if clipped > 0.0 else None)
        return {"peak_clipped_s": clipped, "warning": warning}

    def energy_report(self) -> dict:
        """The plant's energy bookkeeping (only where the plant runs: a remote bench sends its own)."""
        x = self.ps.x
        e_stored = plant.stored_energy(self.params.bench, self.ps) - self.e0
        imbalance = x[plant.X_E_AIRGAP] - x[plant.X_E_OUT] - x[plant.X_E_LOSS] - e_stored
        return {"energy_balance_error": float(imbalance / max(x[plant.X_E_ABS_IN], 1e-9)),
                "energy_j": {"input_airgap": float(x[plant.X_E_AIRGAP]), "input_shaft": float(x[plant.X_E_IN_SHAFT]),
                             "output_dynos": float(x[plant.X_E_OUT]), "losses": float(x[plant.X_E_LOSS]),
                             "stored_change": float(e_stored)}}

    def safety_report(self) -> dict:
        st = self.safety_state
        trips = [{"channel": lim.channel, "level": lim.level, "low": lim.low, "high": lim.high}
                 for lim, t in zip(self.safety_config.limits, st.tripped, strict=True) if t]
        stop = safety.REASONS[int(st.s[safety.S_REASON])] if st.s[safety.S_ACTIVE] else None
        return {"safe_stop": stop, "at_rest": bool(st.s[safety.S_DONE]), "trips": trips}


def simulate(sc: Scenario, **kw) -> SimResult:
    progress = kw.pop("progress", None)
    return Simulation(sc, **kw).run(progress)
