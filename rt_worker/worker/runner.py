"""One run of the RT worker: the state machine, the tick loop and its I/O (DESIGN 1, 6).

States: idle -> ready -> running -> stopping -> finished | aborted | faulted. Every transition is an event
with a reason. Every way out of running goes through stopping, where the safe stop (rt_worker/safety.py,
inside the tick) ramps the input torque to zero and brings the output dynos to rest; the run's end state
says why: finished (end of scenario, operator stop), aborted (e-stop, alarm or shutdown limit, watchdog),
faulted (the bench link failed, or an error in the loop).

Clocks:
- `realtime` with the in-process plant (an adapter with in_process_plant): the compiled loop (worker/paced.py)
  on a pinned core, GIL released: pace -> commands -> watchdog -> the tick (sim.py's halves, the in-loop CAN link
  model) -> trace and CAN rings. This thread serves the rings meanwhile (worker/service.py): the backend's
  commands in, blocks, CAN frames (replayed through python-can from the ring), trips, timing and state events out.
- `realtime` with a bench that speaks the wire protocol (compiled_link: the `udp` adapter): the same compiled
  loop with the bench exchange in it (worker/wire.py) instead of the plant; the ECU's frames leave through the
  CAN ring and python-can, the remote TCU's come back decoded through an rx slot (service thread).
- `realtime` with any other bench: the loop per tick, in Python around the parts of the tick
  (sim.Simulation.tick_part): pace -> commands -> watchdog -> model half -> ECU CAN frames -> bench exchange
  (the adapter: bench/interface.py) -> finish half -> ECU CAN frames back -> trace ring, block publish, events.
- `stepped`: the same loop without pacing (the real-time path at full speed: python-can, a command poll
  every tick).
- `batch`: as fast as possible. With the in-process plant (an adapter with in_process_plant), a block of
  ticks at a time in the compiled loop unpaced (sim.Simulation.ticks), the very step `til sim` runs (the CAN
  link is its cantools-exact model, which the python-can nodes are tested bit-identical to); the loop keeps each
  tick's link signals in a CAN ring as in real time, and the frames due in a block are replayed through the
  python-can nodes after it (service.CanReplay, as the compiled loop's service thread does), so the published
  CAN trace has the frames the link model carried; commands and the watchdog are seen between blocks (25 ms of
  simulated time). With any other bench `batch` is `stepped` (the bench answers tick by tick).

The bench is an adapter chosen by name (worker/bench_adapters.py); the loop only calls its interface.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable

import numpy as np

from rt_worker import safety, sim
from rt_worker.signals import N_CHANNELS
from rt_worker.worker import bench_adapters, contract, handover, paced, service
from rt_worker.worker.can_bus import BusConfig, CanNode
from rt_worker.worker.clock import PERIOD_NS, Lateness, RealtimeSetup, busy_wait_until
from rt_worker.worker.contract import BLOCK_TICKS, TIMING_EVENT_TICKS
from rt_worker.worker.contract import TRANSITIONS as ALLOWED
from rt_worker.worker.loading import LoadProgress

END_STATE = {safety.R_END: "finished", safety.R_STOP: "finished", safety.R_ESTOP: "aborted",
             safety.R_ALARM: "aborted", safety.R_SHUTDOWN: "aborted", safety.R_WATCHDOG: "aborted",
             safety.R_FAULT: "faulted", safety.R_NONFINITE: "aborted"}
TEARDOWN_LIMIT_S = 30.0    # a safe stop not at rest this long after its bound could have got there is a fault
BATCH_SEND_WAIT_S = 5.0    # batch clock: how long a block waits for the receiver before it is dropped
RING_BLOCKS = 160          # the compiled loop's trace and CAN rings: 4 s the service thread may fall behind
SERVICE_PERIOD_S = 0.001   # how often the service thread looks at the rings
COMMAND_ACK_S = 0.01       # how long a command into the compiled loop waits for the loop to apply it


class StateMachine:
    def __init__(self, on_event: Callable[[dict], None] | None = None):
        self.state = "idle"
        self.events: list[dict] = []
        self.on_event = on_event

    def to(self, new: str, reason: str, sim_time_s: float | None = None, *, new_run: bool = False) -> dict:
        """new_run: the change that loads a run begins that run's own log (`events`, seq from 0, from "idle"):
        nothing of the run before it (its end state, its events) is part of the new run's record."""
        if new not in ALLOWED[self.state]:
            raise RuntimeError(f"cannot go from {self.state} to {new} ({reason})")
        if new_run:
            self.events = []
        ev = {"type": "state", "seq": len(self.events), "from": "idle" if new_run else self.state, "to": new,
              "reason": reason, "wall_time": time.time(), "sim_time_s": sim_time_s}
        self.state = new
        self.events.append(ev)
        if self.on_event:
            self.on_event(ev)
        return ev


class WorkerRun:
    """A loaded scenario, ready to run on a clock against a bench."""

    def __init__(self, sc, clock: str = "realtime", bench: str = "inprocess", duration_s: float | None = None,
                 can: BusConfig | None = None, bench_address=None, publisher=None, machine: StateMachine | None = None,
                 watchdog_s: float | None = None, udp_timeout_s: float | None = None, max_lost: int = 8,
                 progress: LoadProgress | None = None):
        """progress: what the load says while it waits (worker/loading.py; default: its events to the publisher)."""
        if clock not in ("realtime", "stepped", "batch"):
            raise ValueError(f"clock must be realtime, stepped or batch, got {clock!r}")
        self.bench = bench_adapters.create(bench, bench_adapters.BenchSettings(clock, bench_address, udp_timeout_s,
                                                                               max_lost))
        self.clock, self.bench_kind = clock, bench
        self.blockwise = clock == "batch" and self.bench.in_process_plant
        # the compiled loop (worker/paced.py): the in-process plant, or a bench link it runs itself
        self._paced = clock == "realtime" and (self.bench.in_process_plant or self.bench.compiled_link)
        self.sm = machine or StateMachine()
        self.publisher = publisher
        self.watchdog_s = watchdog_s
        self.ecu = None
        try:
            with progress or LoadProgress(self._emit) as p:
                self._load(sc, duration_s, can, p)
        except BaseException:
            self.close()
            raise
        self.sm.to("ready", f"scenario '{sc.name}' loaded, {clock} clock, {bench} bench", new_run=True)

    def _load(self, sc, duration_s: float | None, can: BusConfig | None, progress: LoadProgress) -> None:
        """The load in the stages of worker/loading.py STAGES (a numba compile is said as it starts, in any)."""
        progress.stage(1)
        self.s = sim.Simulation(sc, duration_s=duration_s, settle=False)
        progress.stage(2)
        self.s.settle_start()   # what settle=True does, said as its own stage
        remote_tcu = self.bench.remote_tcu
        if can is None:
            can = BusConfig("udp_multicast") if remote_tcu else BusConfig("virtual", f"til-{id(self)}")
        if remote_tcu and can.interface == "virtual":
            raise ValueError(f"the {self.bench_kind} bench's TCU is in another process: a `virtual` CAN bus cannot "
                             f"reach it (use udp_multicast, or a real bus)")
        self.can_config = can
        # room for the teardown's rows after the scenario (the published blocks carry them in any case)
        extra = int((TEARDOWN_LIMIT_S + safety.longest_ramp_s(self.s.safety)) / (self.s.decim * sim.DT)) + 1
        self.s.trace = np.zeros((self.s.trace.shape[0] + extra, N_CHANNELS))
        self.ecu = CanNode("ECU", self.can_config)
        self.bench_report: dict = {}
        self.ring = np.zeros((BLOCK_TICKS, N_CHANNELS))
        self.lateness = Lateness()
        self._ctl = self._cmds = None   # the compiled loop's control slots and command ring while it runs
        self._ring_lost_ticks = 0
        self.command_tick = 0           # the tick the last command took effect on
        progress.stage(3)
        self._warm()
        progress.stage(4)
        self.bench.connect(self.s, self.can_config)
        self._reported: set[int] = set()
        self.fault: str | None = None
        self._stop_tick = 0
        self.setup_notes: list[str] = []
        self.wall_s = 0.0
        # the summary as `til sim` gives it, taken at the scenario's end, before the closing safe stop
        self._scenario_summary: dict | None = None
        self._scenario_snapshot = None   # the compiled loop's copy of the state at the scenario's end

    def _warm(self) -> None:
        """Compile (or load from the cache) the tick functions on scratch copies, so tick 0 is on time."""
        s = self.s
        # (run_paced unpaced, whole ticks or their parts, is compiled: the Simulation's start pre-roll ran it)
        ms, ps, b, st = (copy.deepcopy(x) for x in (s.ms, s.ps, s.buf, s.safety_state))
        row = np.zeros_like(s.row)
        if self._paced:
            ctl = paced.make_ctl(1, 1)
            ctl[paced.C_QUIT] = 1
            n_can = len(b.ecu_tx) + len(b.tcu_tx)
            paced.run_paced(s.params.model, ms, s.prog, s.params.bench, ps, s.safety, st, copy.deepcopy(s.can_e),
                            copy.deepcopy(s.can_t), b, s.decim, np.zeros_like(s.trace[:1]), row,
                            np.zeros((BLOCK_TICKS, N_CHANNELS)), np.zeros((BLOCK_TICKS, n_can)), ctl,
                            np.zeros((paced.N_CMDS, 3)), self.lateness.counters(), np.zeros_like(self.lateness.bins),
                            np.zeros_like(self.lateness.work_bins), np.zeros(2, dtype=np.int64), PERIOD_NS,
                            *paced.make_link(), *handover.make(b.ecu_rx))
        safety.begin(st, safety.R_STOP)  # numba dispatchers too: their first call would stall a tick
        safety.fault(st)

    # commands from the backend (any thread-free caller between ticks)
    def request_stop(self, reason_code: int) -> None:
        self.command_tick = self.s.tick   # the tick a command takes effect on (the compiled loop's: _command)
        if self._cmds is not None:   # the compiled loop runs: through its command ring, applied at its next tick
            self._command(paced.CMD_STOP, reason_code, 0.0)
        else:
            safety.begin(self.s.safety_state, reason_code)

    def _command(self, kind: float, a: float, b: float) -> None:
        """Into the compiled loop's command ring; returns once its next tick has applied it (command_tick), at most
        COMMAND_ACK_S later (a loop that has ended applies nothing more)."""
        ctl, cmds = self._ctl, self._cmds
        n = int(ctl[paced.C_CMD_WRITE])
        if n - int(ctl[paced.C_CMD_READ]) >= len(cmds):
            raise RuntimeError("command ring full: the real-time loop is not taking commands")
        cmds[n % len(cmds)] = (kind, a, b)
        ctl[paced.C_CMD_WRITE] = n + 1   # after the row: the loop reads the row only once it sees the count
        deadline = time.monotonic() + COMMAND_ACK_S
        while ctl[paced.C_CMD_READ] <= n and time.monotonic() < deadline:
            time.sleep(20e-6)
        self.command_tick = int(ctl[paced.C_CMD_TICK] if ctl[paced.C_CMD_READ] > n else ctl[paced.C_TICK])

    @property
    def tick_now(self) -> int:
        """Ticks done so far (live while the compiled loop runs)."""
        return int(self._ctl[paced.C_TICK]) if self._ctl is not None else self.s.tick

    def set_value(self, name: str, value: float) -> None:
        from rt_worker.model import side

        slots = {"grade_pct": side.M_GRADE_SET, "mu_left": side.M_MU_L_SET, "mu_right": side.M_MU_R_SET}
        contract.check_set(name, value)
        if self.sm.state not in ("ready", "running", "stopping"):
            raise RuntimeError(f"set: the run is {self.sm.state}")
        self.command_tick = self.s.tick
        if self._cmds is not None:
            self._command(paced.CMD_SET, slots[name], value)
        else:
            self.s.ms.misc[slots[name]] = value

    def _emit(self, ev: dict) -> None:
        if self.publisher is not None:
            self.publisher.publish_event(ev)

    def _report_trips(self, clear: bool = True) -> None:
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
        if clear:   # (not while the compiled loop runs: it counts up there; `tripped` says what is new)
            st.s[safety.S_NEW_TRIPS] = 0.0

    def _link_lost_at_rest(self) -> bool:
        """With the bench link lost no measurement comes back, so rest cannot be measured: the run ends once
        the stop's own setpoints are at rest (the drives' communication-loss reaction has taken over)."""
        s = self.s
        return self.bench.link_failed and safety.setpoints_at_rest(s.safety, s.safety_state, s.buf.setp)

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
        t0 = self._t0 = time.perf_counter()
        try:
            self.bench.warm_up()  # before the first paced tick: a cold bench is no fault
        except Exception as e:  # noqa: BLE001 - the bench never moved: the run ends before it starts
            self.fault = f"bench warm-up: {e}"
            self.sm.to("faulted", self.fault, 0.0)
        else:
            self._run_loop(poll, heartbeat)
        self.wall_s = time.perf_counter() - t0
        self.bench_report = self.bench.end()
        try:
            return self.summary()
        except Exception as e:  # noqa: BLE001 - a summary that cannot be made must not take the worker down
            return {"scenario": self.s.scenario.name, "state": self.sm.state, "summary_error": str(e),
                    "events": list(self.sm.events)}

    def _run_loop(self, poll, heartbeat) -> None:
        self.sm.to("running", "start")
        rt = RealtimeSetup() if self.clock == "realtime" and not self._paced else None
        try:
            if self._paced:
                service.run(self, poll, heartbeat)
            elif rt:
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

    def _emergency_teardown(self) -> None:
        """After an error in the loop: a fast stop, ticked with the bare minimum (model half and bench, no
        commands, CAN or publishing) until the measurements are at rest, at most _teardown_ticks()."""
        s = self.s
        st = s.safety_state
        safety.fault(st)  # (a stop not yet running starts from the measured speeds)
        try:
            for _ in range(self._teardown_ticks()):
                tick = s.tick
                s.tick_part(sim.PART_MODEL, tick)
                if not self.bench.link_failed:
                    self.bench.exchange(tick, s.buf, s.row)
                s.tick_part(sim.PART_FINISH, tick, self.ring)
                s.tick = tick + 1
                if st.s[safety.S_DONE] or self._link_lost_at_rest():
                    return
        except Exception as e:  # noqa: BLE001 - nothing more can be done from here; the drives' own watchdogs act
            self.fault += f"; teardown failed: {e}"

    def _loop(self, poll, heartbeat) -> None:
        s = self.s
        st, b, row, ring = s.safety_state, s.buf, s.row, self.ring
        ecu, bench, pub, lat = self.ecu, self.bench, self.publisher, self.lateness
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
            s.tick_part(sim.PART_MODEL, tick)
            ecu.send_due(tick, b.ecu_tx)
            k = tick % BLOCK_TICKS
            # a dead link is not waited on: the drives' own communication-loss reaction takes over
            # (til bench-server drops the run), the model side finishes its safe-stop ramps
            failed = bench.link_failed
            if not failed:
                bench.exchange(tick, b, row)
                failed = bench.link_failed
            s.tick_part(sim.PART_FINISH, tick, ring)
            if failed and self.fault is None:
                self.fault = f"bench link: {bench.failure}"
                safety.fault(st)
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
            if ss[safety.S_DONE] != 0.0 or (failed and self._link_lost_at_rest()):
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
        """The batch clock with the in-process bench: the compiled loop unpaced, a block at a time, and the CAN
        frames due in the block replayed from its CAN ring (module doc)."""
        s = self.s
        ring, pub, b = self.ring, self.publisher, s.buf
        n_end, decim, ss = s.n_ticks, s.decim, s.safety_state.s
        limit_ticks = n_end + int(TEARDOWN_LIMIT_S / sim.DT)
        watchdog_ns = None if self.watchdog_s is None or heartbeat is None else int(self.watchdog_s * 1e9)
        can = service.CanReplay(self)
        nodes = [self.ecu] if can.tcu is None else [self.ecu, can.tcu]
        can_ring = np.zeros((BLOCK_TICKS, len(b.ecu_tx) + len(b.tcu_tx)))
        can_seen = tick = 0
        while True:
            self._before_step(tick, n_end, poll, heartbeat, watchdog_ns)
            n = BLOCK_TICKS if tick >= n_end else min(BLOCK_TICKS, n_end - tick)  # a block ends at the end tick
            ran, _ = s.ticks(tick, n, 1, ring, 0, can_ring=can_ring)
            keep = np.flatnonzero((np.arange(tick, tick + ran) % decim) == 0)[: s.trace.shape[0] - s.rows]
            s.trace[s.rows: s.rows + len(keep)] = ring[keep]
            s.rows += len(keep)
            if pub is not None:
                for d in np.union1d(*(node.due_ticks(tick, ran) for node in nodes)).tolist():
                    can.replay(d, can_ring[d % BLOCK_TICKS])
                pub.publish_block(ring[:ran], BATCH_SEND_WAIT_S)
                frames, can_seen = self.ecu.frames_since(can_seen)
                pub.publish_can(frames)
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
        out["state"] = self.sm.state
        out["clock"] = self.clock
        out["bench"] = self.bench_kind
        out["events"] = list(self.sm.events)
        out["timing"] = self.lateness.summary() if self.clock == "realtime" else {"ticks": s.tick}
        out["realtime_setup"] = self.setup_notes
        out["can"] = {"ecu": self.ecu.stats, "tcu": self.bench.tcu_stats, "bus": str(self.can_config)}
        out.update(self.bench.summary())
        if self.publisher is not None:
            out["ipc"] = self.publisher.stats
        return out

    def close(self) -> None:
        if self.ecu is not None:
            self.ecu.close()
        self.bench.close()
