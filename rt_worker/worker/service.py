"""The Python side of the compiled real-time loop (worker/paced.py): one thread runs the loop on a pinned core,
this one serves its rings on the other (DESIGN 1; issue 14).

The loop thread: pinned, gc off (RealtimeSetup), it calls `paced.run_paced` and only returns to Python at the
scenario's end (where it snapshots the state for the scenario's summary, begins the closing stop and goes
straight back in) and at its exit. The service thread, every SERVICE_PERIOD_S: the backend's commands (poll ->
WorkerRun.request_stop / set_value -> the command ring), the heartbeat for the loop's watchdog, full trace blocks
published, the CAN frames of the new ticks replayed through the python-can nodes (so the bus and the published
CAN trace carry what the loop's link model carried), trips reported, the state machine moved to `stopping` when
a stop began (with the stop's time limit written for the loop), a timing event once a second. Whatever happens
on this side, the loop keeps its tick: an error here sends it a fast stop and waits for it to reach rest.
"""

from __future__ import annotations

import copy
import os
import threading
import time

import numpy as np

from rt_worker import safety, sim
from rt_worker.signals import N_CHANNELS
from rt_worker.worker import handover, paced
from rt_worker.worker.clock import PERIOD_NS, RealtimeSetup


def run(wr, poll, heartbeat) -> None:
    """Run WorkerRun `wr` on the compiled loop to its end (wr.s.tick, rows, lateness filled in)."""
    from rt_worker.worker import runner  # (runner imports this module)

    s = wr.s
    b = s.buf
    n_ring = runner.RING_BLOCKS * runner.BLOCK_TICKS
    n_ecu, n_tcu = len(b.ecu_tx), len(b.tcu_tx)
    ring = np.zeros((n_ring, N_CHANNELS))
    can_ring = np.zeros((n_ring, n_ecu + n_tcu))
    ctl = paced.make_ctl(s.n_ticks, s.n_ticks + int(runner.TEARDOWN_LIMIT_S / sim.DT))
    ctl[paced.C_TICK], ctl[paced.C_ROWS] = s.tick, s.rows
    if wr.watchdog_s is not None and heartbeat is not None:
        ctl[paced.C_WATCHDOG_NS] = int(wr.watchdog_s * 1e9)
        ctl[paced.C_HEARTBEAT_NS] = int(heartbeat() * 1e9)
    lat = wr.lateness.counters()
    wr._ctl, wr._cmds = ctl, np.zeros((paced.N_CMDS, 3))
    link = paced.make_link() if wr.bench.in_process_plant else wr.bench.link_arrays()
    rx = handover.make(b.ecu_rx)   # the remote TCU's signals, from the service thread to the loop
    errors: list[BaseException] = []
    # every page the loop will write, touched now: np.zeros maps pages on their first write, and on the VM such a
    # fault inside the run (the host backing a new page) stalled the loop ~2.3 ms, 1-2 times a minute
    for a in (ring, can_ring, s.trace[s.rows:]):
        a.fill(0)
    loop = threading.Thread(target=_loop_thread, name="til-rt-loop", daemon=True,
                            args=(wr, ring, can_ring, ctl, lat, errors, link, rx))
    svc = _Service(wr, ring, can_ring, n_ecu, lat, ctl, rx)
    loop.start()   # (it inherits this thread's cores and pins itself to the last: RealtimeSetup)
    cores = os.sched_getaffinity(0)
    moved = _off_the_loop_core(loop.native_id, cores)
    try:
        try:
            while loop.is_alive():
                if poll is not None:
                    poll()
                if heartbeat is not None:
                    ctl[paced.C_HEARTBEAT_NS] = int(heartbeat() * 1e9)
                svc.serve(int(ctl[paced.C_RING_TICK]), False)
                loop.join(runner.SERVICE_PERIOD_S)
        except BaseException:
            wr.request_stop(safety.R_FAULT)   # the loop finishes the stop on its own tick; then this side re-raises
            loop.join()
            raise
    finally:
        for tid in moved:
            try:
                os.sched_setaffinity(tid, cores)
            except OSError:   # a thread that has ended meanwhile
                pass
        if not wr.bench.in_process_plant:
            wr.bench.absorb_link(link[0])
            if wr.bench.link_failed and wr.fault is None:
                wr.fault = f"bench link: {wr.bench.failure}"
        wr.lateness.load(lat)
        wr._ctl = wr._cmds = None
        s.tick, s.rows = int(ctl[paced.C_TICK]), int(ctl[paced.C_ROWS])
    svc.serve(s.tick, True)
    if errors:
        raise errors[0]
    if ctl[paced.C_EXIT] == paced.X_LIMIT:
        raise RuntimeError(f"safe stop did not reach rest within {(s.tick - wr._stop_tick) * sim.DT:.1f} s")
    wr._end(s.tick)


def _off_the_loop_core(loop_tid: int, cores: set[int]) -> list[int]:
    """Every other thread of this process (this one, ZeroMQ's I/O threads, python-can's) onto the cores other than
    the loop's (the highest), so none of them lands on it and takes its time slice there: on the 2-core VM those
    threads were the run's stalls of 1-100 ms the empty-loop baseline beside it did not have. Returns the moved."""
    if len(cores) < 2:
        return []
    moved = []
    for name in os.listdir("/proc/self/task"):
        tid = int(name)
        if tid == loop_tid:
            continue
        try:
            os.sched_setaffinity(tid, cores - {max(cores)})
            moved.append(tid)
        except OSError:
            pass
    return moved


def _loop_thread(wr, ring, can_ring, ctl, lat, errors, link, rx) -> None:
    s = wr.s
    args = (s.params.model, s.ms, s.prog, s.params.bench, s.ps, s.safety, s.safety_state, s.can_e, s.can_t, s.buf,
            s.decim, s.trace, s.row, ring, can_ring, ctl, wr._cmds, lat, wr.lateness.bins, wr.lateness.work_bins,
            np.zeros(2, dtype=np.int64), PERIOD_NS, *link, *rx)
    try:
        with RealtimeSetup() as rt:
            wr.setup_notes = rt.notes
            while True:
                paced.run_paced(*args)
                if ctl[paced.C_EXIT] != paced.X_END:
                    return
                # the scenario's end: its summary is taken from this state (the service thread computes it), the
                # closing stop begins, and the loop goes on at once (its schedule kept: the ticks missed meanwhile
                # run back to back and count as late)
                wr._scenario_snapshot = _snapshot(s, int(ctl[paced.C_TICK]), int(ctl[paced.C_ROWS]))
                safety.begin(s.safety_state, safety.R_END)
    except BaseException as e:  # noqa: BLE001 - handed to the service thread, which ends the run with it
        errors.append(e)


def _snapshot(s, tick: int, rows: int):
    snap = copy.copy(s)
    snap.ms, snap.ps, snap.buf, snap.safety_state = (copy.deepcopy(x) for x in (s.ms, s.ps, s.buf, s.safety_state))
    snap.tick, snap.rows = tick, rows
    return snap


class _Service:
    """What the service thread does with the rings each time it looks (no allocation per tick: per block)."""

    def __init__(self, wr, ring, can_ring, n_ecu, lat, ctl, rx):
        self.wr, self.ring, self.can_ring, self.n_ecu, self.lat, self.ctl = wr, ring, can_ring, n_ecu, lat, ctl
        self.rx = rx
        self.published = self.can_done = self.can_seen = 0
        self.next_timing = 0
        self.can = CanReplay(wr)

    def serve(self, ring_tick: int, final: bool) -> None:
        from rt_worker.worker import runner

        wr, n_ring, blk = self.wr, len(self.ring), runner.BLOCK_TICKS
        pub, ss = wr.publisher, wr.s.safety_state.s
        behind = ring_tick - self.published
        if behind > n_ring - blk:   # the loop lapped the ring: those rows are gone from the live stream (the
            lost = behind - (n_ring - blk)        # run's own trace has them); counted, the stream goes on
            wr._ring_lost_ticks += lost
            self.published += lost
            self.can_done = max(self.can_done, self.published)
        while self.can_done < ring_tick:
            self._replay_can(self.can_done)
            self.can_done += 1
        while self.published + blk <= ring_tick or (final and self.published < ring_tick):
            n = min(blk, ring_tick - self.published)
            r = self.published % n_ring
            if pub is not None:
                pub.publish_block(self.ring[r: r + n], 0.0)
                frames, self.can_seen = wr.ecu.frames_since(self.can_seen)
                pub.publish_can(frames)
            self.published += n
        wr._report_trips(clear=False)
        stop_tick = int(self.ctl[paced.C_STOP_TICK])
        if stop_tick and wr.sm.state == "running":   # the stop's tick as the loop saw it, not when this side looked
            wr.sm.to("stopping", safety.REASONS[int(ss[safety.S_REASON])], stop_tick * sim.DT)
            wr._stop_tick = stop_tick
            self.ctl[paced.C_LIMIT_TICK] = stop_tick + wr._teardown_ticks()
        if wr._scenario_snapshot is not None and wr._scenario_summary is None:
            wr._scenario_summary = wr._scenario_snapshot.summary(time.perf_counter() - wr._t0)
        if pub is not None and ring_tick >= self.next_timing:
            self.next_timing = ring_tick + runner.TIMING_EVENT_TICKS
            wr.lateness.load(self.lat)   # (the loop's counters, read while it writes them: a live figure)
            pub.publish_event({"type": "timing", "sim_time_s": ring_tick * sim.DT, **wr.lateness.summary()})

    def _replay_can(self, tick: int) -> None:
        if self.can.replay(tick, self.can_ring[tick % len(self.can_ring)]) and not self.wr.bench.in_process_plant:
            handover.publish(*self.rx, self.can.ecu_rx)   # the remote TCU's frames are the loop's input


class CanReplay:
    """The frames the loop's CAN link model carried on a tick, through the python-can nodes (ECU -> TCU, then
    TCU -> ECU, as the tick's order): the bus and the ECU node's frame trace (what is published) see them. For
    the compiled real-time loop (its CAN ring) and the batch clock (the link signals at each due tick)."""

    def __init__(self, wr):
        self.wr, self.n_ecu = wr, wr.s.buf.ecu_tx.shape[0]
        self.tcu = getattr(wr.bench, "tcu", None)   # the in-process adapter's TCU node (the loop ran its TCU)
        self.tcu_rx = np.zeros(wr.s.buf.tcu_rx.shape[0])
        self.ecu_rx = wr.s.buf.ecu_rx.copy()   # what the ECU node has decoded so far (its start values first)

    def replay(self, tick: int, vals) -> int:
        """vals: the tick's ECU tx then TCU tx signals. Returns the frames the ECU node decoded."""
        self.wr.ecu.send_due(tick, vals[: self.n_ecu])
        if self.tcu is not None:
            self.tcu.receive_into(self.tcu_rx)
            self.tcu.send_due(tick, vals[self.n_ecu:])
        return self.wr.ecu.receive_into(self.ecu_rx)
