"""The bench server's tick loop in compiled code (`til bench-server`, worker/udp_bench.py): built as the worker's
loop is (worker/paced.py), so neither end of the link runs Python per tick (issue 14).

`serve_ticks` receives datagrams with the GIL released (a blocking recvfrom that wakes every RECV_WAIT_S: the
server does not spin, so on a 2-core machine it shares its core with the worker's service thread), takes the
run's ticks and warm-ups (docs/bench-protocol.md, bench side: tag, peer, session, a seq above the last one), steps
the plant once per accepted tick and answers. It returns to Python for anything else: a datagram that is not a
tick (a control message: its bytes stay in inb, its sender in addr), the link watchdog (no tick for the link
timeout, from the first tick), or a quit. The TCU's CAN node stays in Python, on a thread beside it: the ECU's
frames come in through a handover (worker/handover.py), the TCU's signal values go out through `tx_ring` (the
datagram's tick, then the values), which that thread replays through python-can.
"""

from __future__ import annotations

import socket
import struct

import numpy as np
from numba import njit

from rt_worker import sim
from rt_worker.jit import helper
from rt_worker.worker import handover, paced, wire

RECV_WAIT_S = 0.01      # the blocking receive wakes this often to look at the watchdog and the quit flag
TX_RING = 4096          # ticks of TCU values the CAN thread may fall behind (1 s)

# sv slots (int64)
V_FD, V_LAST_SEQ, V_TICKS, V_WARMUPS, V_BAD_MAC, V_WRONG_PEER, V_STALE = range(7)
V_DROP_AFTER = 7        # fault injection: no answers after this many ticks (-1: none)
V_LINK_TIMEOUT_NS = 8
V_LAST_TICK_NS = 9
V_EXIT = 10             # why it returned (E_*)
V_N = 11                # E_DATAGRAM: the datagram's length
V_QUIT = 12             # 1: return at the next wake-up
N_SV = 13
E_DATAGRAM, E_LINK_LOST, E_QUIT = 1, 2, 3
DROPS = ("bad_mac", "wrong_peer", "stale")   # BenchServer.dropped's keys, V_BAD_MAC.. in order

SOCKADDR_BYTES = wire.SOCKADDR_BYTES   # struct sockaddr_in
ADDR_BYTES = SOCKADDR_BYTES + 4       # then its socklen_t, for recvfrom
_PEER_BYTES = 8         # family, port, IPv4 address: what says who sent it


def sockaddr(host: str, port: int) -> np.ndarray:
    """An IPv4 (host, port) as recvfrom fills it in (the peer a run's ticks must come from)."""
    raw = struct.pack("=H", socket.AF_INET) + struct.pack(">H", port) + socket.inet_aton(host) + bytes(8)
    out = np.zeros(ADDR_BYTES, dtype=np.uint8)
    out[:SOCKADDR_BYTES] = np.frombuffer(raw, dtype=np.uint8)
    return out


def address_of(addr: np.ndarray) -> tuple[str, int]:
    raw = addr[:SOCKADDR_BYTES].tobytes()
    return socket.inet_ntoa(raw[4:8]), struct.unpack(">H", raw[2:4])[0]


def make_sv(fd: int, link_timeout_s: float, drop_after: int | None) -> np.ndarray:
    sv = np.zeros(N_SV, dtype=np.int64)
    sv[V_FD], sv[V_LINK_TIMEOUT_NS] = fd, int(link_timeout_s * 1e9)
    sv[V_DROP_AFTER] = -1 if drop_after is None else drop_after
    return sv


@helper
def _from_peer(addr, peer):
    for i in range(_PEER_BYTES):
        if addr[i] != peer[i]:
            return False
    return True


@njit(nogil=True, **sim.NO_NRT)
def serve_ticks(bp, ps, b, row, setp_in, vals, sv, session, peer, addr, mac, scratch, inb, outb, rx_seq, rx,
                tx_ring, ts):
    """Serve the run's ticks until a datagram for Python, a link loss or a quit (sv[V_EXIT])."""
    fd = sv[V_FD]
    n_meas = b.meas.shape[0]
    chans = sim.BENCH_CHANNELS
    n_req = wire.HEADER_BYTES + 8 * setp_in.shape[0] + wire.TAG_BYTES
    while True:
        m = wire.udp_recvfrom(fd, inb, addr)
        now = paced.now_ns(ts)
        if m < 0:   # nothing within RECV_WAIT_S (or a socket error: the same, the watchdog decides)
            if sv[V_TICKS] > 0 and now - sv[V_LAST_TICK_NS] > sv[V_LINK_TIMEOUT_NS]:
                sv[V_EXIT] = E_LINK_LOST
                return
            if sv[V_QUIT] != 0:
                sv[V_EXIT] = E_QUIT
                return
            continue
        if m != n_req or not wire.is_request(inb):
            sv[V_N] = m
            sv[V_EXIT] = E_DATAGRAM
            return
        status, seq, tick, warm = wire.parse_request(inb, m, session[0], sv[V_LAST_SEQ], setp_in, mac, scratch)
        if status == wire.BAD_TAG:
            sv[V_BAD_MAC] += 1
            continue
        if not _from_peer(addr, peer):
            sv[V_WRONG_PEER] += 1
            continue
        if status != wire.OK:   # an old run's tick, a tick replayed
            sv[V_STALE] += 1
            continue
        sv[V_LAST_SEQ] = seq
        if warm:   # answered like a tick, through the same path, but the plant does not move
            sv[V_WARMUPS] += 1
        else:
            sv[V_LAST_TICK_NS] = now
            handover.take(rx_seq, rx, b.tcu_rx)
            for i in range(setp_in.shape[0]):
                b.setp[i] = setp_in[i]
            sim.bench_step(bp, ps, b, row)
            for i in range(n_meas):
                vals[i] = b.meas[i]
            for k in range(chans.shape[0]):
                vals[n_meas + k] = row[chans[k]]
            r = sv[V_TICKS] % tx_ring.shape[0]
            tx_ring[r, 0] = tick
            for i in range(b.tcu_tx.shape[0]):
                tx_ring[r, 1 + i] = b.tcu_tx[i]
            sv[V_TICKS] += 1
            if sv[V_DROP_AFTER] >= 0 and sv[V_TICKS] > sv[V_DROP_AFTER]:
                continue
        n = wire.pack_reply(outb, session[0], seq, tick, vals, mac, scratch)
        wire.udp_sendto(fd, outb, n, addr)
