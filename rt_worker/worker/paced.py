"""The run's loop in compiled code (issue 14): pacing, commands, watchdog, the tick, the trace and CAN rings.

`run_paced` is the one compiled loop of the product: the tick (sim.py's halves, the in-loop CAN link model or the
bench's UDP link) inside a busy-wait on CLOCK_MONOTONIC read in compiled code, with the GIL released: nothing in it
allocates, logs, takes the GIL or waits on Python. Unpaced (period_ns <= 0) it is the batch loop of `til sim`,
the calibration and the worker's batch clock (sim.Simulation.ticks); one part of one tick at a time (C_PART) it
serves the clocks and bench adapters that step in Python (sim.Simulation.tick_part).

Paced, it talks to the Python side (worker/runner.py's service thread, on the other core) only through arrays
both can see:
- `ctl` (int64, C_*): counters and flags each side writes its own slots of (x86 keeps stores in order, and the
  loop re-reads every slot after each clock call, an opaque external call, so a write from the other thread is
  seen within a tick);
- `cmds` (float64, CMD_* rows): commands in, applied at the start of the next tick in order; C_CMD_READ is the
  acknowledgement. An e-stop is a command like any other and is seen within one tick: nothing queues ahead of it
  but the commands written before it, each applied in a few nanoseconds;
- `ring` (trace rows) and `can_ring` (the ECU's and TCU's CAN signal values) indexed by tick modulo their length:
  the service thread publishes blocks and replays the frames (python-can) behind the loop; C_RING_TICK says how
  far the loop has written;
- `lat` / `lat_bins` / `work_bins`: the lateness and work histograms (clock.Lateness reads them).
The loop returns (C_EXIT) at the scenario's end tick (the runner takes the summary there and re-enters it with
the closing stop begun), at rest after a stop, when a stop overruns its time limit, when told to quit, or at
ctl[C_STOP_AT] ticks (a batch block).
"""

from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from rt_worker import safety, sim
from rt_worker.bench import interface as bi
from rt_worker.jit import helper
from rt_worker.worker import clock, handover, wire

CLOCK_MONOTONIC = 1   # the clock time.monotonic_ns() reads on Linux


@intrinsic
def _clock_gettime(typingctx, clk, ptr):
    """libc's clock_gettime(clk, (struct timespec *) ptr), declared as an external symbol (a ctypes pointer would
    be a dynamic global, and numba does not cache a function that holds one). vDSO: ~30 ns, no system call."""
    sig = types.int32(types.int32, types.intp)

    def codegen(context, builder, signature, args):
        fnty = ir.FunctionType(ir.IntType(32), [ir.IntType(32), ir.IntType(8).as_pointer()])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "clock_gettime")
        return builder.call(fn, [args[0], builder.inttoptr(args[1], ir.IntType(8).as_pointer())])

    return sig, codegen


# ctl slots
C_TICK = 0            # loop: ticks done (the next tick to run)
C_ROWS = 1            # loop: rows recorded into the run's trace
C_RING_TICK = 2       # loop: ticks written into ring / can_ring
C_CMD_WRITE = 3       # service: commands written
C_CMD_READ = 4        # loop: commands applied (the acknowledgement)
C_HEARTBEAT_NS = 5    # service: CLOCK_MONOTONIC of the backend's last message
C_WATCHDOG_NS = 6     # service: watchdog timeout, 0 = none
C_END_TICK = 7        # service: the scenario's end tick (the loop returns there once, no stop running)
C_LIMIT_TICK = 8      # service: a running stop not at rest by this tick is a fault
C_QUIT = 9            # service: 1 = return at the next tick
C_EXIT = 10           # loop: why it returned (X_*)
C_NEXT_NS = 11        # loop: the next tick's deadline (kept across returns, so re-entry keeps the schedule)
C_END_SEEN = 12       # loop: 1 once the end tick was returned at
C_STOP_TICK = 13      # loop: ticks done when a safe stop was first seen running (0 = none yet)
C_CMD_TICK = 14       # loop: the tick that applied the last command
C_STOP_AT = 15        # caller: return once this many ticks are done (< 0: never; batch blocks)
C_PART = 16           # caller: sim.PART_ALL, or one part of tick C_TICK for a caller that steps in Python
N_CTL = 17

X_RUNNING, X_END, X_DONE, X_LIMIT, X_QUIT, X_PAUSE = 0, 1, 2, 3, 4, 5

# command rows: (kind, a, b)
CMD_STOP = 1.0        # a = safety.R_* reason
CMD_SET = 2.0         # a = side.M_* slot of the model's misc state, b = value
N_CMDS = 1024         # ring of commands (the service thread never writes more than this ahead of the loop)

# link slots (int64 `lk`): the bench's UDP link in this loop (worker/wire.py); LK_FD < 0: the in-process plant
LK_FD, LK_SEQ, LK_TIMEOUT_NS, LK_MAX_LOST, LK_FAILED = range(5)
LK_SENT, LK_RECEIVED, LK_LOST, LK_LATE, LK_REJECTED, LK_CONSECUTIVE, LK_MAX_CONSECUTIVE, LK_LAST_OK = range(5, 13)
N_LK = 13
LINK_STATS = ("sent", "received", "lost", "late", "rejected", "consecutive_lost", "max_consecutive_lost",
              "last_ok_tick")   # udp_bench's stats keys, LK_SENT.. in order

# lat slots
L_TICKS, L_MAX_NS, L_OVERRUNS, L_STALLS, L_LATE_PREV, L_WORK_MAX_NS = range(6)
N_LAT = 6


@helper
def now_ns(ts):
    _clock_gettime(np.int32(CLOCK_MONOTONIC), ts.ctypes.data)
    return ts[0] * 1_000_000_000 + ts[1]


@helper
def _bin(ns):
    if ns < clock.FINE_NS:
        return ns // 1000
    return min(clock.FINE_BINS + (ns - clock.FINE_NS) // clock.COARSE_NS, clock.N_BINS)


@helper
def _pace(deadline, ts, lat, lat_bins, period_ns):
    """Spin until the deadline; record how late it was (clock.Lateness's bins and counters). Returns the time."""
    now = now_ns(ts)
    while now < deadline:
        now = now_ns(ts)
    late = now - deadline
    lat_bins[_bin(late)] += 1
    lat[L_TICKS] += 1
    if late > lat[L_MAX_NS]:
        lat[L_MAX_NS] = late
    if late > period_ns:
        lat[L_OVERRUNS] += 1
    if late > clock.STALL_NS and lat[L_LATE_PREV] <= clock.STALL_NS:
        lat[L_STALLS] += 1
    lat[L_LATE_PREV] = late
    return now


@njit(nogil=True, **sim.NO_NRT)
def empty_loop(n, lat, lat_bins, ts, period_ns):
    """The baseline: the same pacing and recording for n ticks with no work (what the machine does to a spinning
    thread, apart from anything the worker does)."""
    nxt = now_ns(ts)
    for _ in range(n):
        _pace(nxt, ts, lat, lat_bins, period_ns)
        nxt += period_ns


@helper
def _apply_commands(ctl, cmds, st, ms, tick):
    while ctl[C_CMD_READ] < ctl[C_CMD_WRITE]:
        ctl[C_CMD_TICK] = tick
        k = ctl[C_CMD_READ] % cmds.shape[0]
        kind = cmds[k, 0]
        if kind == CMD_STOP:
            safety.begin(st, int(cmds[k, 1]))
        elif kind == CMD_SET:
            ms.misc[int(cmds[k, 1])] = cmds[k, 2]
        ctl[C_CMD_READ] += 1


@helper
def _exchange(lk, session, mac, scratch, outb, inb, reply, b, row, tick, ts):
    """One tick over the bench's UDP link (docs/bench-protocol.md, worker side): send the setpoints, spin on the
    socket until the reply with this seq or the deadline; fill b.meas and the bench's trace channels. A tick with
    no reply in time is lost (b.meas keeps the last values); MAX lost in a row and the link has failed."""
    seq = (lk[LK_SEQ] + 1) & 0xFFFFFFFF
    lk[LK_SEQ] = seq
    n = wire.pack_request(outb, False, session[0], seq, tick, b.setp, mac, scratch)
    if wire.udp_send(lk[LK_FD], outb, n) == n:
        lk[LK_SENT] += 1
    deadline = now_ns(ts) + lk[LK_TIMEOUT_NS]
    got = False
    while True:
        m = wire.udp_recv(lk[LK_FD], inb)
        if m > 0:
            status = wire.parse_reply(inb, m, session[0], seq, reply, mac, scratch)
            if status == wire.OK:
                got = True
                break
            if status == wire.OTHER_SEQ:
                lk[LK_LATE] += 1
            else:
                lk[LK_REJECTED] += 1
        elif now_ns(ts) > deadline:
            break
    if got:
        lk[LK_RECEIVED] += 1
        lk[LK_CONSECUTIVE] = 0
        lk[LK_LAST_OK] = tick
        n_meas = b.meas.shape[0]
        for i in range(n_meas):
            b.meas[i] = reply[i]
        chans = sim.BENCH_CHANNELS
        for k in range(chans.shape[0]):
            row[chans[k]] = reply[n_meas + k]
    else:
        lk[LK_LOST] += 1
        lk[LK_CONSECUTIVE] += 1
        if lk[LK_CONSECUTIVE] > lk[LK_MAX_CONSECUTIVE]:
            lk[LK_MAX_CONSECUTIVE] = lk[LK_CONSECUTIVE]
    if lk[LK_CONSECUTIVE] >= lk[LK_MAX_LOST]:
        lk[LK_FAILED] = 1


@njit(nogil=True, **sim.NO_NRT)
def run_paced(mp, ms, prog, bp, ps, sp, st, can_e, can_t, b, decim, trace, row, ring, can_ring, ctl, cmds, lat,
              lat_bins, work_bins, ts, period_ns, lk, session, mac, scratch, outb, inb, reply, rx_seq, rx):
    """The run's ticks from tick ctl[C_TICK] until an exit (C_EXIT): paced on the schedule ctl[C_NEXT_NS] +
    k * period_ns, or with period_ns <= 0 as fast as it goes (batch, `til sim`, the calibration: sim.Simulation's
    `ticks`). The bench is this process's plant (lk[LK_FD] < 0: the in-loop CAN link model carries the TCU's
    frames) or the UDP link (the TCU is on the bench's side: the service thread hands its CAN signals over
    through rx_seq/rx, worker/handover.py).

    ctl[C_PART] != sim.PART_ALL: only that part of tick ctl[C_TICK] (the model half, the in-process bench without
    the CAN link model, or the finish half with its row into ring), then return: a clock or bench adapter that
    steps in Python calls the parts around its own I/O (worker/runner.py). Every caller runs this one function,
    so the tick compiles once."""
    ss = st.s
    udp = lk[LK_FD] >= 0
    paced = period_ns > 0
    part = ctl[C_PART]
    whole = part == sim.PART_ALL
    n_ecu = b.ecu_tx.shape[0]
    n_tcu = b.tcu_tx.shape[0]
    nxt = ctl[C_NEXT_NS]
    if paced and nxt == 0:
        nxt = now_ns(ts)
    tick = ctl[C_TICK]
    ctl[C_EXIT] = X_RUNNING
    while True:
        now = 0
        if paced:
            now = _pace(nxt, ts, lat, lat_bins, period_ns)
            nxt += period_ns
        if whole:   # before the step (runner._before_step's order): commands, watchdog
            _apply_commands(ctl, cmds, st, ms, tick)
            if ctl[C_WATCHDOG_NS] > 0 and ss[safety.S_ACTIVE] == 0.0 and \
                    now - ctl[C_HEARTBEAT_NS] > ctl[C_WATCHDOG_NS]:
                safety.begin(st, safety.R_WATCHDOG)
        # the tick (sim.py's module doc gives the order)
        if whole or part == sim.PART_MODEL:
            sim.model_half(mp, ms, prog, sp, st, tick, b)
        if (whole or part == sim.PART_BENCH) and not udp:
            sim.inprocess_bench(bp, ps, can_e, can_t, b, tick, row, whole)
        elif whole and lk[LK_FAILED] == 0:   # a dead link is not waited on: the drives' communication-loss reaction
            _exchange(lk, session, mac, scratch, outb, inb, reply, b, row, tick, ts)
            if lk[LK_FAILED] != 0:
                safety.fault(st)
        if part == sim.PART_MODEL or part == sim.PART_BENCH:
            return tick
        sim.finish_half(ms, sp, st, b, tick, row)
        if udp:
            handover.take(rx_seq, rx, b.ecu_rx)
        r = tick % ring.shape[0]
        for c in range(row.shape[0]):
            ring[r, c] = row[c]
        if not whole:   # PART_FINISH: the caller records and publishes
            return tick
        for c in range(n_ecu):
            can_ring[r, c] = b.ecu_tx[c]
        for c in range(n_tcu):
            can_ring[r, n_ecu + c] = b.tcu_tx[c]
        rows = ctl[C_ROWS]
        if tick % decim == 0 and rows < trace.shape[0]:
            for c in range(row.shape[0]):
                trace[rows, c] = row[c]
            ctl[C_ROWS] = rows + 1
        tick += 1
        ctl[C_TICK] = tick
        ctl[C_RING_TICK] = tick
        if paced:
            work = now_ns(ts) - now
            work_bins[_bin(work)] += 1
            if work > lat[L_WORK_MAX_NS]:
                lat[L_WORK_MAX_NS] = work
        # after the step
        if ss[safety.S_ACTIVE] != 0.0 and ctl[C_STOP_TICK] == 0:
            ctl[C_STOP_TICK] = tick
        if ss[safety.S_DONE] != 0.0 or (lk[LK_FAILED] != 0 and safety.setpoints_at_rest(sp, st, b.setp)):
            ctl[C_EXIT] = X_DONE
        elif tick == ctl[C_END_TICK] and ss[safety.S_ACTIVE] == 0.0 and ctl[C_END_SEEN] == 0:
            ctl[C_END_SEEN] = 1
            ctl[C_EXIT] = X_END
        elif ss[safety.S_ACTIVE] != 0.0 and tick >= ctl[C_LIMIT_TICK]:
            ctl[C_EXIT] = X_LIMIT
        elif ctl[C_QUIT] != 0:
            ctl[C_EXIT] = X_QUIT
        elif tick == ctl[C_STOP_AT]:
            ctl[C_EXIT] = X_PAUSE
        if ctl[C_EXIT] != X_RUNNING:
            ctl[C_NEXT_NS] = nxt
            return tick


N_REPLY = bi.N_MEASUREMENTS + len(sim.BENCH_CHANNELS)   # values in a bench reply (docs/bench-protocol.md)


def make_link(fd: int = -1, session: int = 0, key: bytes = bytes(32), timeout_ns: int = 0, max_lost: int = 1):
    """The link arguments of run_paced (lk, session, mac, scratch, outb, inb, reply): fd < 0 for the in-process
    plant (the arrays then only keep the signature one)."""
    lk = np.zeros(N_LK, dtype=np.int64)
    lk[LK_FD], lk[LK_TIMEOUT_NS], lk[LK_MAX_LOST], lk[LK_LAST_OK] = fd, timeout_ns, max_lost, -1
    return (lk, np.array([session], dtype=np.uint64), wire.mac_state(key), wire.make_scratch(),
            np.zeros(wire.datagram_size(bi.N_SETPOINTS), dtype=np.uint8),
            np.zeros(wire.datagram_size(N_REPLY) + 64, dtype=np.uint8), np.zeros(N_REPLY))


def make_ctl(end_tick: int, limit_tick: int) -> np.ndarray:
    ctl = np.zeros(N_CTL, dtype=np.int64)
    ctl[C_END_TICK] = end_tick
    ctl[C_LIMIT_TICK] = limit_tick
    ctl[C_STOP_AT] = -1
    return ctl
