"""One run of the RT worker: the state machine, the tick loop and its I/O (DESIGN 1, 6).

States: idle -> ready -> running -> stopping -> finished | aborted | faulted. Every transition is an event
with a reason. Every way out of running goes through stopping, where the safe stop (rt_worker/safety.py,
inside the tick) ramps the input torque to zero and brings the output dynos to rest; the run's end state
says why: finished (end of scenario, operator stop), aborted (e-stop, alarm or shutdown limit, watchdog),
faulted (the bench link failed, or an error in the loop).

Clocks:
- `realtime`: the loop per tick, in Python around the numba halves (worker/ticks.py): pace -> commands ->
  watchdog -> model half -> ECU CAN frames -> bench (in-process plant, or UDP) -> TCU CAN frames -> finish
  half -> trace ring, block publish, events.
- `stepped`: the same loop without pacing (the real-time path at full speed: python-can, a command poll
  every tick).
- `batch`: as fast as possible. With the in-process bench, a block of ticks at a time in `sim.run_ticks`,
  the very step `til sim` runs (the CAN link is its cantools-exact model, which the python-can nodes are
  tested bit-identical to, so no frames go on a bus); commands and the watchdog are seen between blocks
  (25 ms of simulated time). With the UDP bench, `batch` is `stepped` (the bench answers tick by tick).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable

import numpy as np

from rt_worker import safety, sim
from rt_worker.signals import N_CHANNELS
from rt_worker.worker import ticks
from rt_worker.worker.can_bus import BusConfig, CanNode
from rt_worker.worker.clock import PERIOD_NS, Lateness, RealtimeSetup, busy_wait_until

STATES = ("idle", "ready", "running", "stopping", "finished", "aborted", "faulted")
ALLOWED = {
    "idle": {"ready", "faulted"},
    "ready": {"running", "idle", "ready", "faulted"},
    "running": {"stopping", "faulted"},
    "stopping": {"finished", "aborted", "faulted"},
    "finished": {"ready", "idle"},
    "aborted": {"ready", "idle"},
    "faulted": {"ready", "idle"},
}
END_STATE = {safety.R_END: "finished", safety.R_STOP: "finished", safety.R_ESTOP: "aborted",
             safety.R_ALARM: "aborted", safety.R_SHUTDOWN: "aborted", safety.R_WATCHDOG: "aborted",
             safety.R_FAULT: "faulted", safety.R_NONFINITE: "aborted"}
BLOCK_TICKS = 100          # trace rows per published block (25 ms at 4 kHz)
TIMING_EVENT_TICKS = 4000  # the lateness histogram's figures go out live once a second
TEARDOWN_LIMIT_S = 30.0    # a safe stop not at rest this long after its bound could have got there is a fault
BATCH_SEND_WAIT_S = 5.0    # batch clock: how long a block waits for the receiver before it is dropped
SET_RANGES = {"grade_pct": (-40.0, 40.0), "mu_left": (0.01, 1.5), "mu_right": (0.01, 1.5)}  # as the schedules


class StateMachine:
    def __init__(self, on_event: Callable[[dict], None] | None = None):
        self.state = "idle"
        self.events: list[dict] = []
        self.on_event = on_event

    def to(self, new: str, reason: str, sim_time_s: float | None = None) -> dict:
        if new not in ALLOWED[self.state]:
            raise RuntimeError(f"cannot go from {self.state} to {new} ({reason})")
        ev = {"type": "state", "seq": len(self.events), "from": self.state, "to": new, "reason": reason,
              "wall_time": time.time(), "sim_time_s": sim_time_s}
        self.state = new
        self.events.append(ev)
        if self.on_event:
            self.on_event(ev)
        return ev


class WorkerRun:
    """A loaded scenario, ready to run on a clock against a bench."""

    def __init__(self, sc, clock: str = "realtime", bench: str = "inprocess", duration_s: float | None = None,
                 can: BusConfig | None = None, bench_address=None, publisher=None, machine: StateMachine | None = None,
                 watchdog_s: float | None = None, udp_timeout_s: float | None = None, max_lost: int = 8):
        if clock not in ("realtime", "stepped", "batch"):
            raise ValueError(f"clock must be realtime, stepped or batch, got {clock!r}")
        if bench not in ("inprocess", "udp"):
            raise ValueError(f"bench must be inprocess or udp, got {bench!r}")
        self.clock, self.bench_kind = clock, bench
        self.blockwise = clock == "batch" and bench == "inprocess"
        self.sm = machine or StateMachine()
        self._ev0 = len(self.sm.events)
        self.publisher = publisher
        self.watchdog_s = watchdog_s
        self.s = sim.Simulation(sc, duration_s=duration_s)
        if can is None:
            can = BusConfig("virtual", f"til-{id(self)}") if bench == "inprocess" else BusConfig("udp_multicast")
        if bench == "udp" and can.interface == "virtual":
            raise ValueError("the UDP bench's TCU is in another process: a `virtual` CAN bus cannot reach it "
                             "(use udp_multicast, or a real bus)")
        self.can_config = can
        # room for the teardown's rows after the scenario (the published blocks carry them in any case)
        extra = int((TEARDOWN_LIMIT_S + safety.longest_ramp_s(self.s.safety)) / (self.s.decim * sim.DT)) + 1
        self.s.trace = np.zeros((self.s.trace.shape[0] + extra, N_CHANNELS))
        self.ecu = CanNode("ECU", self.can_config)
        self.tcu = None
        self.udp = None
        self.bench_report: dict = {}
        self.ring = np.zeros((BLOCK_TICKS, N_CHANNELS))
        self._warm()  # before the bench link starts: its server drops a run whose ticks do not come
        if bench == "inprocess":
            self.tcu = CanNode("TCU", self.can_config)
        else:
            from rt_worker.worker.udp_bench import DEFAULT_ADDRESS, UdpBench

            timeout = udp_timeout_s if udp_timeout_s is not None else (200e-6 if clock == "realtime" else 1.0)
            self.udp = UdpBench(bench_address or DEFAULT_ADDRESS, timeout, max_lost)
            self.udp.init(sc, duration_s, self.can_config)
        self.lateness = Lateness()
        self._reported: set[int] = set()
        self.fault: str | None = None
        self._stop_tick = 0
        self.setup_notes: list[str] = []
        self.wall_s = 0.0
        # the summary as `til sim` gives it, taken at the scenario's end, before the closing safe stop
        self._scenario_summary: dict | None = None
        self.sm.to("ready", f"scenario '{sc.name}' loaded, {clock} clock, {bench} bench")

    def _warm(self) -> None:
        """Compile (or load from the cache) the tick functions on scratch copies, so tick 0 is on time."""
        s = self.s
        ms, ps, b, st = (copy.deepcopy(x) for x in (s.ms, s.ps, s.buf, s.safety_state))
        row = np.zeros_like(s.row)
        ticks.tick_model(s.params.model, ms, s.prog, s.safety, st, 0, b)
        ticks.tick_bench_and_finish(s.params.bench, ps, ms, s.safety, st, b, 0, row, self.ring, 0)
        ticks.tick_finish(ms, s.safety, st, b, 0, row, self.ring, 0)
        if self.blockwise:
            can_e, can_t = copy.deepcopy(s.can_e), copy.deepcopy(s.can_t)  # the CAN link model holds state too
            sim.run_ticks(s.params.model, ms, s.prog, s.params.bench, ps, s.safety, st, can_e, can_t, b, 0, 1, 1,
                          np.zeros_like(self.ring), 0, row)
        safety.begin(st, safety.R_STOP)  # a numba dispatcher too: its first call would stall a tick

    # commands from the backend (any thread-free caller between ticks)
    def request_stop(self, reason_code: int) -> None:
        safety.begin(self.s.safety_state, reason_code)

    def set_value(self, name: str, value: float) -> None:
        from rt_worker.model import side

        slots = {"grade_pct": side.M_GRADE_SET, "mu_left": side.M_MU_L_SET, "mu_right": side.M_MU_R_SET}
        if name not in slots:
            raise ValueError(f"set: unknown schedule value '{name}' (known: {', '.join(slots)})")
        lo, hi = SET_RANGES[name]
        if not lo <= value <= hi:
            raise ValueError(f"set: {name} = {value} is outside {lo}..{hi}")
        if self.sm.state not in ("ready", "running", "stopping"):
            raise RuntimeError(f"set: the run is {self.sm.state}")
        self.s.ms.misc[slots[name]] = value

    def _emit(self, ev: dict) -> None:
        if self.publisher is not None:
            self.publisher.publish_event(ev)

    def _report_trips(self) -> None:
        """The trips since the last call, each with the tick and value the limit check kept (a batch block
        of many ticks reports what ticking one at a time does), in the order they happened."""
        st = self.s.safety_state
        limits = self.s.safety_config.limits
        new = sorted((int(st.trip_tick[k]), k) for k in range(len(limits)) if st.tripped[k] and k not in self._reported)
        for tick, k in new:
            lim = limits[k]
            self._reported.add(k)
            self._emit({"type": "alarm", "level": lim.level, "channel": lim.channel, "low": lim.low,
                        "high": lim.high, "sim_time_s": (tick + 1) * sim.DT, "value": float(st.trip_value[k])})
        st.s[safety.S_NEW_TRIPS] = 0.0

    def _link_lost_at_rest(self) -> bool:
        """With the bench link lost no measurement comes back, so rest cannot be measured: the run ends once
        the stop's own setpoints are at rest (the drives' communication-loss reaction has taken over)."""
        s = self.s
        return self.udp is not None and self.udp.link_failed and safety.setpoints_at_rest(s.safety, s.safety_state,
                                                                                           s.buf.setp)

    def _rest_text(self) -> str:
        """What the end state may say about rest: only the measurements can say "at rest"."""
        if self.s.safety_state.s[safety.S_DONE]:
            return "at rest"
        if self._link_lost_at_rest():
            return "setpoints at rest, rest not measured (bench link lost)"
        return "rest not reached"

    def _end(self, tick: int) -> None:
        reason = int(self.s.safety_state.s[safety.S_REASON])
        why = self.fault if reason == safety.R_FAULT and self.fault else safety.REASONS[reason]
        self.sm.to(END_STATE[reason], f"{why}; {self._rest_text()}", tick * sim.DT)

    def run(self, poll: Callable[[], None] | None = None, heartbeat: Callable[[], float] | None = None) -> dict:
        """Run to the end (or a stop). poll(): called every tick to handle commands; heartbeat(): monotonic
        time of the backend's last message, for the watchdog."""
        if self.sm.state != "ready":
            raise RuntimeError(f"run: state is {self.sm.state}, not ready")
        self.sm.to("running", "start")
        rt = RealtimeSetup() if self.clock == "realtime" else None
        t0 = self._t0 = time.perf_counter()
        try:
            if rt:
                with rt:
                    self.setup_notes = rt.notes
                    self._loop(poll, heartbeat)
            elif self.blockwise:
                self._loop_blocks(poll, heartbeat)
            else:
                self._loop(poll, heartbeat)
        except BaseException as e:  # noqa: BLE001 - any error (or Ctrl-C) in the loop ends with the safe stop
            interrupted = not isinstance(e, Exception)
            self.fault = "interrupted" if interrupted else f"{e.__class__.__name__}: {e}"
            if self.sm.state == "running":
                self.sm.to("stopping", f"error in the loop: {self.fault}", self.s.tick * sim.DT)
            self._emergency_teardown()
            if self.sm.state == "stopping":
                self.sm.to("aborted" if interrupted else "faulted", f"{self.fault}; torque cut, {self._rest_text()}",
                           self.s.tick * sim.DT)
        self.wall_s = time.perf_counter() - t0
        if self.udp is not None:
            self.bench_report = self.udp.end()
        try:
            return self.summary()
        except Exception as e:  # noqa: BLE001 - a summary that cannot be made must not take the worker down
            return {"scenario": self.s.scenario.name, "state": self.sm.state, "summary_error": str(e),
                    "events": self.sm.events[self._ev0:]}

    def _emergency_teardown(self) -> None:
        """After an error in the loop: a fast stop, ticked with the bare minimum (model half and bench, no
        commands, CAN or publishing) until the measurements are at rest, at most _teardown_ticks()."""
        s = self.s
        st = s.safety_state
        safety.begin(st, safety.R_FAULT)  # (a stop not yet running starts from the measured speeds)
        st.s[safety.S_REASON] = safety.R_FAULT
        try:
            for _ in range(self._teardown_ticks()):
                tick = s.tick
                ticks.tick_model(s.params.model, s.ms, s.prog, s.safety, st, tick, s.buf)
                k = tick % BLOCK_TICKS
                if self.udp is None:
                    ticks.tick_bench_and_finish(s.params.bench, s.ps, s.ms, s.safety, st, s.buf, tick, s.row,
                                                self.ring, k)
                else:
                    if not self.udp.link_failed:
                        self.udp.exchange(tick, s.buf.setp, s.buf.meas, s.row)
                    ticks.tick_finish(s.ms, s.safety, st, s.buf, tick, s.row, self.ring, k)
                s.tick = tick + 1
                if st.s[safety.S_DONE] or self._link_lost_at_rest():
                    return
        except Exception as e:  # noqa: BLE001 - nothing more can be done from here; the drives' own watchdogs act
            self.fault += f"; teardown failed: {e}"

    def _loop(self, poll, heartbeat) -> None:
        s = self.s
        mp, bp, prog, sp, st = s.params.model, s.params.bench, s.prog, s.safety, s.safety_state
        ms, ps, b, row, ring = s.ms, s.ps, s.buf, s.row, self.ring
        ecu, tcu, udp, pub, lat = self.ecu, self.tcu, self.udp, self.publisher, self.lateness
        realtime = self.clock == "realtime"
        n_end = s.n_ticks
        limit_ticks = n_end + int(TEARDOWN_LIMIT_S / sim.DT)
        decim = s.decim
        watchdog_ns = None if self.watchdog_s is None or heartbeat is None else int(self.watchdog_s * 1e9)
        ss = st.s
        wait_s = 0.0 if realtime else BATCH_SEND_WAIT_S
        can_seen = 0
        tick = 0
        next_ns = time.perf_counter_ns()
        while True:
            if realtime:
                started = busy_wait_until(next_ns)
                lat.add(started - next_ns)
                next_ns += PERIOD_NS
            self._before_step(tick, n_end, poll, heartbeat, watchdog_ns)
            ticks.tick_model(mp, ms, prog, sp, st, tick, b)
            ecu.send_due(tick, b.ecu_tx)
            k = tick % BLOCK_TICKS
            if udp is None:
                tcu.receive_into(b.tcu_rx)
                ticks.tick_bench_and_finish(bp, ps, ms, sp, st, b, tick, row, ring, k)
                tcu.send_due(tick, b.tcu_tx)
            else:
                # a dead link is not waited on: the drives' own communication-loss reaction takes over
                # (til bench-server drops the run), the model side finishes its safe-stop ramps
                if not udp.link_failed:
                    udp.exchange(tick, b.setp, b.meas, row)
                ticks.tick_finish(ms, sp, st, b, tick, row, ring, k)
                if udp.link_failed and self.fault is None:
                    self.fault = f"bench link: {udp.stats['consecutive_lost']} replies lost in a row"
                    if ss[safety.S_ACTIVE] == 0.0:
                        safety.begin(st, safety.R_FAULT)
                    ss[safety.S_REASON] = safety.R_FAULT  # overrides a stop already running, keeps its ramps
            ecu.receive_into(b.ecu_rx)
            if tick % decim == 0 and s.rows < s.trace.shape[0]:
                s.trace[s.rows] = row
                s.rows += 1
            if k == BLOCK_TICKS - 1 and pub is not None:
                pub.publish_block(ring, wait_s)
                frames, can_seen = ecu.frames_since(can_seen)
                pub.publish_can(frames)
            if ss[safety.S_NEW_TRIPS] != 0.0:
                self._report_trips()
            if realtime:
                lat.add_work(time.perf_counter_ns() - started)
                if tick % TIMING_EVENT_TICKS == 0 and pub is not None:
                    pub.publish_event({"type": "timing", "sim_time_s": tick * sim.DT, **lat.summary()})
            tick += 1
            s.tick = tick
            limit_ticks = self._after_step(tick, limit_ticks)
            if ss[safety.S_DONE] != 0.0 or (udp is not None and self._link_lost_at_rest()):
                break
        if pub is not None and (tick % BLOCK_TICKS):
            pub.publish_block(ring[: tick % BLOCK_TICKS], wait_s)
        if pub is not None:
            pub.publish_can(ecu.frames_since(can_seen)[0])
        self._end(tick)

    def _before_step(self, tick: int, n_end: int, poll, heartbeat, watchdog_ns) -> None:
        """Between steps, on every clock: the backend's commands, the watchdog, the scenario's end."""
        st = self.s.safety_state
        if poll is not None:
            poll()
        if watchdog_ns is not None and st.s[safety.S_ACTIVE] == 0.0 and \
                (time.monotonic() - heartbeat()) * 1e9 > watchdog_ns:
            safety.begin(st, safety.R_WATCHDOG)
        if tick == n_end and st.s[safety.S_ACTIVE] == 0.0:
            self._scenario_summary = self.s.summary(time.perf_counter() - self._t0)
            safety.begin(st, safety.R_END)

    def _after_step(self, tick: int, limit_ticks: int) -> int:
        """After steps, on every clock: a safe stop that began moves the run to stopping and gives the teardown
        its time limit; one that overran it is a fault. Returns the (possibly new) limit."""
        ss = self.s.safety_state.s
        if ss[safety.S_ACTIVE] != 0.0 and self.sm.state == "running":
            self.sm.to("stopping", safety.REASONS[int(ss[safety.S_REASON])], tick * sim.DT)
            self._stop_tick = tick
            limit_ticks = tick + self._teardown_ticks()
        if ss[safety.S_DONE] == 0.0 and tick >= limit_ticks:
            raise RuntimeError(f"safe stop did not reach rest within {(tick - self._stop_tick) * sim.DT:.1f} s")
        return limit_ticks

    def _teardown_ticks(self) -> int:
        """How long the stop beginning now may take: what its deceleration bound needs from the measured speeds
        (38 s from 240 rad/s in a controlled stop), plus TEARDOWN_LIMIT_S."""
        s = self.s
        return int((TEARDOWN_LIMIT_S + safety.ramp_time_s(s.safety, s.safety_state, s.buf.meas)) / sim.DT)

    def _loop_blocks(self, poll, heartbeat) -> None:
        """The batch clock with the in-process bench: sim.run_ticks a block at a time (see the docstring)."""
        s = self.s
        mp, bp, prog, sp, st = s.params.model, s.params.bench, s.prog, s.safety, s.safety_state
        ms, ps, b, row, ring, pub = s.ms, s.ps, s.buf, s.row, self.ring, self.publisher
        n_end, decim, ss = s.n_ticks, s.decim, st.s
        limit_ticks = n_end + int(TEARDOWN_LIMIT_S / sim.DT)
        watchdog_ns = None if self.watchdog_s is None or heartbeat is None else int(self.watchdog_s * 1e9)
        tick = 0
        while True:
            self._before_step(tick, n_end, poll, heartbeat, watchdog_ns)
            n = BLOCK_TICKS if tick >= n_end else min(BLOCK_TICKS, n_end - tick)  # a block ends at the end tick
            ran, _ = sim.run_ticks(mp, ms, prog, bp, ps, sp, st, s.can_e, s.can_t, b, tick, n, 1, ring, 0, row)
            keep = np.flatnonzero((np.arange(tick, tick + ran) % decim) == 0)[: s.trace.shape[0] - s.rows]
            s.trace[s.rows: s.rows + len(keep)] = ring[keep]
            s.rows += len(keep)
            if pub is not None:
                pub.publish_block(ring[:ran], BATCH_SEND_WAIT_S)
            tick += ran
            s.tick = tick
            if ss[safety.S_NEW_TRIPS] != 0.0:
                self._report_trips()
            limit_ticks = self._after_step(tick, limit_ticks)
            if ss[safety.S_DONE] != 0.0:
                break
        self._end(tick)

    def summary(self) -> dict:
        """`til sim`'s summary of the scenario (taken at its end; at the stop for a run stopped before it),
        plus the worker's own: state, events, timing, CAN, IPC, and the closing safe stop (`teardown`)."""
        s = self.s
        out = dict(self._scenario_summary) if self._scenario_summary else s.summary(self.wall_s)
        out["teardown"] = {"end_sim_time_s": s.tick * sim.DT, "steps": s.tick, "safety": s.safety_report()}
        if self.udp is not None:
            out.update({k: self.bench_report.get(k) for k in ("energy_balance_error", "energy_j", "final_gear")})
        out["state"] = self.sm.state
        out["clock"] = self.clock
        out["bench"] = self.bench_kind
        out["events"] = self.sm.events[self._ev0:]
        out["timing"] = self.lateness.summary() if self.clock == "realtime" else {"ticks": s.tick}
        out["realtime_setup"] = self.setup_notes
        can = {"ecu": self.ecu.stats, "tcu": self.tcu.stats if self.tcu else self.bench_report.get("can"),
               "bus": str(self.can_config)}
        out["can"] = can
        if self.udp is not None:
            out["bench_link"] = dict(self.udp.stats)
        if self.publisher is not None:
            out["ipc"] = self.publisher.stats
        return out

    def close(self) -> None:
        for node in (self.ecu, self.tcu):
            if node is not None:
                node.close()
        if self.udp is not None:
            self.udp.close()
