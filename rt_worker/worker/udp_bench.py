"""The bench over UDP (bench adapter `udp`): a separate process runs the SimulatedBench plant, standing in for
the drives' real-time Ethernet link (`til bench-server`). One datagram each way per tick, sequence-numbered, and
every datagram authenticated with the key both sides share (worker/bench_auth.py: who may talk, and why so).
The wire protocol, byte by byte, with its timing and fault rules, is docs/bench-protocol.md (a test checks it
against the constants here); in short:

    worker -> bench   b"TILs" | session u64 | seq u32 | tick i64 | setpoints f64[N_SETPOINTS]        | tag
    warm-up           b"TILw" | the same layout; the bench answers without stepping its plant
    bench -> worker   b"TILm" | session u64 | seq u32 | tick i64 | measurements, BENCH_CHANNELS f64 | tag
    control           b"TILc" | JSON | tag:
                      {"op": "hello", "nonce": n}             -> {"op": "challenge", "nonce": n, "session": s}
                      {"op": "init", "session": s, "scenario": {...}, "duration_s": d}
                                                              -> {"op": "ready", ...} | {"op": "error", ...}
                      {"op": "end", "session": s}             -> {"op": "ended", ...}

A cold bench is no fault: the worker resends its hello (a fresh nonce each time) until the bench answers, and
before the first tick it needs WARMUP_EXCHANGES warm-up exchanges in a row answered within the tick's reply
timeout.

Nothing from the network names a file or a bus: the init's scenario names library cycles and parameter
sets, or carries a cycle's samples inline; the TCU's CAN bus is the server's own `--can`. One peer: during
a run only the address that sent its init (and with `--peer`, only that host or host:port at all) is heard.
A datagram with a bad tag, from another address, or of another session or an old tick is dropped without
an answer and counted (`dropped` in the log and in every `ended`).

The bench process is also the TCU's CAN node (the TCU emulation drives the simulated clutches, so it lives
with the plant). A reply that misses its tick's timeout is counted lost, one that arrives later is
discarded as late; the worker faults after max_consecutive_lost in a row. The bench side has its own link
watchdog: no tick for LINK_TIMEOUT_S (--link-timeout) during a run and it drops the run (the drives'
communication-loss reaction).
"""

from __future__ import annotations

import copy
import json
import math
import os
import socket
import struct
import sys
import threading
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rt_worker import cycles, paramset, sim
from rt_worker import scenario as scenario_mod
from rt_worker.bench import interface as bi
from rt_worker.bench import tcu
from rt_worker.bench.interface import Bench
from rt_worker.worker.bench_auth import TAG_BYTES, Mac, ensure_key, load_key, nonce
from rt_worker.worker.can_bus import BusConfig, CanNode
from rt_worker.worker.clock import RealtimeSetup
from rt_worker.worker.paced import N_REPLY

DEFAULT_KEY_FILE = Path("data/bench.key")  # beside the backend's default DATA folder (git-ignored)


class BenchAddress(NamedTuple):
    """Where `til bench-server` listens, and the file of the key shared with it."""
    host: str
    port: int
    key_file: str | Path = DEFAULT_KEY_FILE


DEFAULT_ADDRESS = BenchAddress("127.0.0.1", 47600)
HEADER = struct.Struct("<4sQIq")
SETP_MAGIC, MEAS_MAGIC, WARMUP_MAGIC = b"TILs", b"TILm", b"TILw"
TICK_SIZE = HEADER.size + 8 * bi.N_SETPOINTS + TAG_BYTES
REPLY_SIZE = HEADER.size + 8 * N_REPLY + TAG_BYTES
LINK_TIMEOUT_S = 0.2  # default; a loaded test host may stall a process longer (--link-timeout)
REPLY_TIMEOUT_REALTIME_S = 200e-6  # a tick's reply deadline on the realtime clock (the tick is 250 us)
REPLY_TIMEOUT_S = 1.0  # ... on the stepped and batch clocks, which wait for the bench
MAX_CONSECUTIVE_LOST = 8  # replies lost in a row that fault the run (--max-lost)
HELLO_TIMEOUT_S = 10.0  # the handshake waits this long for a bench that is not up yet
HELLO_RESEND_S = 0.1  # ... resending its hello this often
INIT_TIMEOUT_S = 300.0  # generous: on a cold numba cache the server compiles its step before it answers
END_TIMEOUT_S = 2.0
WARMUP_EXCHANGES = 16  # warm-up replies in a row, each within the reply timeout, before the first tick
WARMUP_TIMEOUT_S = 10.0  # a bench that cannot do that in this long faults the run before it starts
DROP_LOG_S = 1.0  # the dropped-datagram counters go to the log at most this often (a flood is not a log flood)


def _bus(can: BusConfig) -> dict:
    return {"interface": can.interface, "channel": can.channel, "options": can.options}


def _wire_scenario(sc) -> dict:
    """The scenario as the init carries it: a cycle that is a local file goes as its samples, never its path."""
    data = sc.model_dump(mode="json")
    if isinstance(sc.cycle, str) and sc.cycle not in cycles.LIBRARY:
        cyc = scenario_mod.resolve_cycle(sc)
        data["cycle"] = {"name": cyc.name[:100], "time_s": cyc.time_s.tolist(),
                         "speed_kmh": (cyc.speed_mps * 3.6).tolist()}
    return data


def from_settings(settings) -> UdpBench:
    """The `udp` adapter's factory (worker/bench_adapters.py)."""
    timeout = settings.reply_timeout_s
    if timeout is None:
        timeout = REPLY_TIMEOUT_REALTIME_S if settings.clock == "realtime" else REPLY_TIMEOUT_S
    return UdpBench(settings.address or DEFAULT_ADDRESS, timeout, settings.max_lost)


class UdpBench(Bench):
    """The worker's side of the link. address: a BenchAddress, or (host, port) with the default key file. On the
    realtime clock the ticks' exchange runs in the compiled loop (worker/paced.py with worker/wire.py: the same
    datagrams, deadlines and counters as _roundtrip here, which serves the warm-up and the other clocks)."""

    compiled_link = True

    def __init__(self, address=DEFAULT_ADDRESS, reply_timeout_s: float = REPLY_TIMEOUT_REALTIME_S,
                 max_consecutive_lost: int = MAX_CONSECUTIVE_LOST):
        address = BenchAddress(*address)
        self._key = load_key(address.key_file)
        self.mac = Mac(self._key)
        self.address = (address.host, address.port)
        self.reply_timeout_ns = int(reply_timeout_s * 1e9)
        self.max_consecutive_lost = max_consecutive_lost
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect(self.address)
        # fixed-size datagrams: the buffers, their views and the MAC's slices are made once, not per tick
        self.out = bytearray(TICK_SIZE)
        self.inb = bytearray(REPLY_SIZE + 64)  # room to see that a datagram is too long
        self.reply = np.frombuffer(self.inb, dtype=np.float64, count=N_REPLY, offset=HEADER.size)
        self.setp_view = np.frombuffer(self.out, dtype=np.float64, count=bi.N_SETPOINTS, offset=HEADER.size)
        self._out_body = memoryview(self.out)[: TICK_SIZE - TAG_BYTES]
        self._in_body = memoryview(self.inb)[: REPLY_SIZE - TAG_BYTES]
        self._in_tag = memoryview(self.inb)[REPLY_SIZE - TAG_BYTES: REPLY_SIZE]
        self.session = 0
        self.seq = 0
        self.stats = {"sent": 0, "received": 0, "lost": 0, "late": 0, "rejected": 0, "consecutive_lost": 0,
                      "max_consecutive_lost": 0, "last_ok_tick": -1}
        self.warmup = {"sent": 0, "received": 0, "lost": 0, "late": 0, "rejected": 0}
        self.report: dict = {}

    def _control(self, msg: dict, expect, timeout_s: float) -> dict:
        """Send one control message, return the first authentic reply that expect(reply) accepts."""
        deadline = time.monotonic() + timeout_s
        try:
            self.sock.send(self.mac.seal(msg))
            while True:
                self.sock.settimeout(max(deadline - time.monotonic(), 1e-6))
                body = self.mac.open(self.sock.recv(65536))
                try:
                    reply = json.loads(body) if body is not None else None
                except ValueError:
                    reply = None
                if isinstance(reply, dict) and expect(reply):
                    return reply
                self.stats["rejected"] += 1
        except (TimeoutError, ConnectionRefusedError) as e:
            raise RuntimeError(f"bench server at {self.address[0]}:{self.address[1]} does not answer "
                               f"'{msg['op']}' ({e.__class__.__name__}); is `til bench-server` running, with "
                               f"the same key file, and does its --peer let this host in?") from e
        finally:
            self.sock.setblocking(False)

    def _hello(self) -> int:
        """The handshake: hello until a challenge echoes the latest nonce (a bench still starting up refuses or
        drops the first ones). Returns the session id it gives."""
        deadline = time.monotonic() + HELLO_TIMEOUT_S
        while True:
            hello = nonce()

            def is_challenge(r, hello=hello) -> bool:
                return r.get("op") == "challenge" and r.get("nonce") == hello and isinstance(r.get("session"), int)

            try:
                return self._control({"op": "hello", "nonce": hello}, is_challenge,
                                     min(HELLO_RESEND_S, max(deadline - time.monotonic(), 1e-3)))["session"]
            except RuntimeError:
                if time.monotonic() >= deadline:
                    raise
                time.sleep(max(0.0, min(HELLO_RESEND_S, deadline - time.monotonic())) / 2)

    def connect(self, s, can: BusConfig) -> None:
        self.init(s.scenario, s.duration_s, can)

    def init(self, sc, duration_s: float | None, can: BusConfig) -> dict:
        session = self._hello()
        reply = self._control({"op": "init", "session": session, "scenario": _wire_scenario(sc),
                               "duration_s": duration_s},
                              lambda r: r.get("session") == session and r.get("op") in ("ready", "error"),
                              INIT_TIMEOUT_S)
        if reply["op"] != "ready":
            raise RuntimeError(f"bench server refused the run: {reply.get('error', reply)}")
        if reply.get("n_reply") != N_REPLY:
            raise RuntimeError(f"bench server replies with {reply.get('n_reply')} values a tick, this worker takes "
                               f"{N_REPLY} (docs/bench-protocol.md)")
        if reply.get("can") != _bus(can):  # the server's bus is its own option: frames on two buses never meet
            raise RuntimeError(f"bench server's TCU is on CAN {reply.get('can')}, this worker's ECU on {_bus(can)}: "
                               f"give both the same bus (til bench-server --can, til worker --can)")
        self.session, self.seq = session, 0
        return reply

    def end(self) -> dict:
        session = self.session
        try:
            self.report = self._control({"op": "end", "session": session},
                                        lambda r: r.get("op") == "ended" and r.get("session") == session,
                                        END_TIMEOUT_S)
        except RuntimeError as e:
            self.report = {"op": "error", "error": str(e)}
        return self.report

    def summary(self) -> dict:
        # the plant is on the bench: these are its figures, not the model side's never-stepped copy
        return {**{k: self.report.get(k) for k in ("energy_balance_error", "energy_j", "final_gear")},
                "bench_link": {**self.stats, "warmup": dict(self.warmup)}}

    @property
    def tcu_stats(self) -> dict | None:
        return self.report.get("can")

    def warm_up(self) -> None:
        """WARMUP_EXCHANGES warm-up exchanges in a row answered within the reply timeout, before the first tick
        (the bench answers them without stepping its plant); up to WARMUP_TIMEOUT_S."""
        deadline = time.monotonic() + WARMUP_TIMEOUT_S
        in_row = 0
        while in_row < WARMUP_EXCHANGES:
            if time.monotonic() > deadline:
                raise RuntimeError(f"the bench at {self.address[0]}:{self.address[1]} did not answer "
                                   f"{WARMUP_EXCHANGES} warm-up exchanges in a row within "
                                   f"{self.reply_timeout_ns / 1e3:.0f} us each in {WARMUP_TIMEOUT_S:g} s "
                                   f"({self.warmup})")
            in_row = in_row + 1 if self._roundtrip(WARMUP_MAGIC, -1, self.warmup) else 0

    def exchange(self, tick: int, b, row: np.ndarray) -> bool:
        """Send this tick's setpoints, wait up to the reply timeout for the matching reply; on success fill
        the measurements and the bench's trace channels. False: lost (the caller holds the last values)."""
        self.setp_view[:] = b.setp
        st = self.stats
        if self._roundtrip(SETP_MAGIC, tick, st):
            st["consecutive_lost"] = 0
            st["last_ok_tick"] = tick
            b.meas[:] = self.reply[: bi.N_MEASUREMENTS]
            row[sim.BENCH_CHANNELS] = self.reply[bi.N_MEASUREMENTS:]
            return True
        st["consecutive_lost"] += 1
        st["max_consecutive_lost"] = max(st["max_consecutive_lost"], st["consecutive_lost"])
        return False

    def _roundtrip(self, magic: bytes, tick: int, st: dict) -> bool:
        """One datagram of setp_view out, its reply (same seq) into self.reply within the reply timeout."""
        self.seq = (self.seq + 1) & 0xFFFFFFFF  # a run (<= 10 h plus its stop) is far below 2^32 ticks
        HEADER.pack_into(self.out, 0, magic, self.session, self.seq, tick)
        self.out[TICK_SIZE - TAG_BYTES:] = self.mac.tag(self._out_body)
        try:
            self.sock.send(self.out)
            st["sent"] += 1
        except OSError:
            pass  # counted as lost below: a refused send is a dead link too
        deadline = time.perf_counter_ns() + self.reply_timeout_ns
        while True:
            try:
                n = self.sock.recv_into(self.inb)
            except BlockingIOError:
                if time.perf_counter_ns() > deadline:
                    break
                continue
            except OSError:  # ICMP port unreachable: the server is gone
                if time.perf_counter_ns() > deadline:
                    break
                continue
            if n != REPLY_SIZE or not self.mac.ok(self._in_body, self._in_tag):
                st["rejected"] += 1
                continue
            magic, session, seq, _ = HEADER.unpack_from(self.inb, 0)
            if magic != MEAS_MAGIC or session != self.session:
                st["rejected"] += 1
                continue
            if seq != self.seq:
                st["late"] += 1
                continue
            st["received"] += 1
            return True
        st["lost"] += 1
        return False

    def link_arrays(self) -> tuple:
        from rt_worker.worker import paced

        link = paced.make_link(self.sock.fileno(), self.session, self._key, self.reply_timeout_ns,
                               self.max_consecutive_lost)
        lk = link[0]
        lk[paced.LK_SEQ] = self.seq
        for k, name in enumerate(paced.LINK_STATS):
            lk[paced.LK_SENT + k] = self.stats[name]
        return link

    def absorb_link(self, lk) -> None:
        from rt_worker.worker import paced

        self.seq = int(lk[paced.LK_SEQ])
        for k, name in enumerate(paced.LINK_STATS):
            self.stats[name] = int(lk[paced.LK_SENT + k])

    @property
    def link_failed(self) -> bool:
        return self.stats["consecutive_lost"] >= self.max_consecutive_lost

    @property
    def failure(self) -> str | None:
        return f"{self.stats['consecutive_lost']} replies lost in a row" if self.link_failed else None

    def close(self):
        self.sock.close()


def _looks_like_path(name: str) -> bool:
    return "/" in name or "\\" in name or name.startswith(".")


def network_scenario(data):
    """The scenario of an init. Library names and inline data only: nothing from the network names a file."""
    if not isinstance(data, dict):
        raise ValueError("init: 'scenario' is the scenario itself (a JSON object), not a name or a path")
    sc = scenario_mod.parse(data, "init")
    for what, name, known in (("cycle", sc.cycle, sorted(cycles.LIBRARY)),
                              ("parameter_set", sc.parameter_set, paramset.list_sets())):
        if not isinstance(name, str) or name in known:
            continue
        why = "a path" if _looks_like_path(name) else "not a library name"
        raise ValueError(f"init: {what} {name!r} is {why}; the bench server takes library names "
                         f"({', '.join(known)}){' or the samples inline' if what == 'cycle' else ''}")
    return sc


class BenchServer:
    """`til bench-server`: the plant behind the UDP link, one run at a time, for the holder of the key.

    peer: (host, port or None) that alone may talk to the server; None: any key holder between runs."""

    INIT_FIELDS = {"op", "session", "scenario", "duration_s"}

    def __init__(self, address, key: bytes, can: BusConfig, peer=None, drop_after_ticks: int | None = None,
                 log=print, link_timeout_s: float = LINK_TIMEOUT_S):
        if can.interface == "virtual":
            raise ValueError("bench-server --can: a `virtual` bus stays inside this process, the worker's ECU "
                             "cannot reach it (use udp_multicast, or a real bus)")
        self.mac = Mac(key)
        self.key = key
        self.can = can
        self.pinned = peer
        self.drop_after_ticks = drop_after_ticks  # fault injection: stop answering after this many ticks
        if not link_timeout_s > 0:
            raise ValueError(f"bench-server --link-timeout must be > 0 s, not {link_timeout_s}")
        self.link_timeout_s = link_timeout_s
        self.log = log
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(tuple(address))
        self.address = self.sock.getsockname()
        self.inb = bytearray(65536)
        self._tick_body = memoryview(self.inb)[: TICK_SIZE - TAG_BYTES]
        self._tick_tag = memoryview(self.inb)[TICK_SIZE - TAG_BYTES: TICK_SIZE]
        self.run = None
        self.tcu = None
        self._loop = None         # the run's compiled tick loop (_RunLoop)
        self.ticks = 0
        self.warmups = 0
        self.peer = None          # the address whose init set the run up
        self.session = None       # the run's session id (kept after a link-loss drop, so `end` is answered)
        self.last_seq = 0
        self.challenge = None     # (session id, address): the one init that may come next
        self.dropped = {"bad_mac": 0, "wrong_peer": 0, "stale": 0}
        self._drop_logged = -math.inf

    def _count_drop(self, why: str) -> None:
        self.dropped[why] += 1
        now = time.monotonic()
        if now - self._drop_logged >= DROP_LOG_S:
            self._drop_logged = now
            self.log(f"bench-server: dropped datagrams since start: {self.dropped}")

    def _allowed(self, peer) -> bool:
        if self.pinned is not None and (peer[0] != self.pinned[0] or self.pinned[1] not in (None, peer[1])):
            return False
        return self.run is None or peer == self.peer

    def _init(self, msg: dict, session: int, peer) -> dict:
        self._drop()  # an init from the peer replaces its run, also one the server then refuses
        extra = sorted(set(msg) - self.INIT_FIELDS)
        if extra:
            raise ValueError(f"init: {', '.join(extra)} not taken from the network (the TCU's CAN bus is the "
                             f"server's own option, til bench-server --can)")
        d = msg.get("duration_s")
        if d is not None and (isinstance(d, bool) or not isinstance(d, int | float) or not 0 < d <= 36000):
            raise ValueError(f"init: duration_s must be a number of seconds in (0, 36000], not {d!r}")
        sc = network_scenario(msg.get("scenario"))
        s = sim.Simulation(sc, duration_s=d)
        self.tcu = CanNode("TCU", self.can)
        self.run, self.session, self.peer, self.last_seq, self.ticks, self.warmups = s, session, peer, 0, 0, 0
        self.row = np.zeros_like(s.row)
        self._loop = _RunLoop(self, s, session, peer)
        self.log(f"bench-server: run '{sc.name}' ready for {peer[0]}:{peer[1]}, TCU on CAN {self.can}")
        return {"op": "ready", "n_reply": N_REPLY, "can": _bus(self.can)}

    def _drop(self):
        if self._loop is not None:
            self._loop.close()
        if self.tcu is not None:
            self.tcu.close()
        self.run, self.tcu, self._loop = None, None, None

    def _end(self) -> dict:
        self.session = None
        if self.run is None:
            return {"op": "ended", "error": "no run (dropped after the link was lost)", "dropped": self.dropped}
        s = self.run
        report = {"op": "ended", **s.energy_report(), "final_gear": int(s.ps.tcu[tcu.S_GEAR]), "ticks": self.ticks,
                  "warmups": self.warmups, "can": self.tcu.stats, "dropped": self.dropped}
        self._drop()
        self.log(f"bench-server: run ended after {self.ticks} ticks; dropped datagrams since start: {self.dropped}")
        return report

    def _op(self, msg: dict, peer) -> dict | None:
        """An authentic control message from an allowed address: its reply, or None (a stale one, dropped)."""
        op = msg.get("op")
        if op == "hello":
            if not isinstance(msg.get("nonce"), int):
                return {"op": "error", "error": "hello: 'nonce' must be an integer"}
            self.challenge = (nonce(), peer)
            return {"op": "challenge", "nonce": msg["nonce"], "session": self.challenge[0]}
        if op == "init":
            if self.challenge is None or self.challenge != (msg.get("session"), peer):
                return None  # an init replayed, or without its hello
            session, self.challenge = self.challenge[0], None  # good for one init, whatever it brings
            try:
                reply = self._init(msg, session, peer)
            except Exception as e:  # noqa: BLE001 - any bad init is answered, the server keeps serving
                self.session = None
                reply = {"op": "error", "error": f"{e.__class__.__name__}: {e}"}
            return {**reply, "session": session}
        if op == "end":
            if self.session is None or msg.get("session") != self.session:
                return None
            return {**self._end(), "session": msg["session"]}
        return {"op": "error", "error": f"unknown op {op!r}"}

    def _control(self, data: bytes, peer) -> None:
        body = self.mac.open(data)
        if body is None:
            return self._count_drop("bad_mac")
        if not self._allowed(peer):
            return self._count_drop("wrong_peer")
        try:
            msg = json.loads(body)
            reply = self._op(msg, peer) if isinstance(msg, dict) else {"op": "error", "error": "not a JSON object"}
        except ValueError as e:
            reply = {"op": "error", "error": f"not JSON: {e}"}
        if reply is None:
            return self._count_drop("stale")
        self.sock.sendto(self.mac.seal(reply), peer)

    def _stray_tick(self) -> None:
        """A tick or warm-up with no run to take it (a run's own go through the compiled loop): dropped."""
        self._count_drop("stale" if self.mac.ok(self._tick_body, self._tick_tag) else "bad_mac")

    def serve_forever(self) -> None:
        self.log(f"bench-server: listening on udp {self.address[0]}:{self.address[1]}")
        while True:
            if self._loop is not None:   # a run: its ticks in compiled code, anything else comes back here
                got = self._loop.serve()
                if got is None:
                    self.log("bench-server: link lost during a run: drives to their safe state, run dropped")
                    self._drop()
                    continue
                n, peer = got
            else:
                self.sock.settimeout(None)
                n, peer = self.sock.recvfrom_into(self.inb)
            if n == TICK_SIZE and self.inb[:4] in (SETP_MAGIC, WARMUP_MAGIC):
                self._stray_tick()
            else:
                self._control(bytes(self.inb[:n]), peer)


class _RunLoop:
    """One run's compiled tick loop (worker/bench_serve.py) and the thread that serves the TCU's CAN node beside it
    (python-can: the ECU's frames handed in, the TCU's replayed from the loop's ring)."""

    def __init__(self, server: BenchServer, s, session: int, peer):
        from rt_worker.worker import bench_serve, handover, wire

        self.server, self.s, self._bs = server, s, bench_serve
        self.sv = bench_serve.make_sv(server.sock.fileno(), server.link_timeout_s, server.drop_after_ticks)
        b = s.buf
        self.rx = handover.make(b.tcu_rx)
        self.tx_ring = np.zeros((bench_serve.TX_RING, 1 + len(b.tcu_tx)))
        self.tx_ring.fill(0.0)   # its pages touched now, not by the tick loop (worker/service.py says why)
        self.args = [s.params.bench, s.ps, b, server.row, np.zeros(bi.N_SETPOINTS), np.zeros(N_REPLY), self.sv,
                     np.array([session], dtype=np.uint64), bench_serve.sockaddr(*peer),
                     np.zeros(bench_serve.ADDR_BYTES, dtype=np.uint8), wire.mac_state(server.key),
                     wire.make_scratch(), np.frombuffer(server.inb, dtype=np.uint8),
                     np.zeros(REPLY_SIZE, dtype=np.uint8), *self.rx, self.tx_ring, np.zeros(2, dtype=np.int64)]
        self._warm()
        self._notes: list[str] = []
        self._stop = threading.Event()
        self._can = threading.Thread(target=self._serve_can, name="til-bench-can", daemon=True)
        self._can.start()

    def _warm(self) -> None:
        """Compile (or load) the loop on scratch copies, so the first tick answers in time (no socket: it quits)."""
        bs = self._bs
        args = [copy.deepcopy(a) for a in self.args]
        args[6][bs.V_FD], args[6][bs.V_QUIT] = -1, 1
        bs.serve_ticks(*args)

    def serve(self):
        """Serve ticks (GIL released) until a datagram for Python: (n, sender); None: the link was lost."""
        bs, sv, srv = self._bs, self.sv, self.server
        sv[bs.V_LAST_SEQ], sv[bs.V_TICKS], sv[bs.V_WARMUPS] = srv.last_seq, srv.ticks, srv.warmups
        for k, name in enumerate(bs.DROPS):
            sv[bs.V_BAD_MAC + k] = srv.dropped[name]
        srv.sock.setblocking(True)
        srv.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO,
                            struct.pack("ll", 0, int(bs.RECV_WAIT_S * 1e6)))
        try:
            # SCHED_FIFO where allowed: the thread sleeps in recvfrom between ticks, and a datagram must wake it at
            # once, ahead of the CAN thread and anything else on its core (a normal thread's wake-up waited behind
            # them: 3.6 % of replies past the 200 us deadline on the 2-core VM). Pinned to the lowest core of its
            # set (the worker's loop pins itself to the highest).
            with RealtimeSetup(cpu=min(os.sched_getaffinity(0)), fifo=True) as rt:
                if rt.notes != self._notes:
                    self._notes = rt.notes
                    srv.log(f"bench-server: tick loop {', '.join(rt.notes)}")
                bs.serve_ticks(*self.args)
        finally:
            srv.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", 0, 0))
            srv.last_seq, srv.ticks, srv.warmups = int(sv[bs.V_LAST_SEQ]), int(sv[bs.V_TICKS]), int(sv[bs.V_WARMUPS])
            for k, name in enumerate(bs.DROPS):
                srv.dropped[name] = int(sv[bs.V_BAD_MAC + k])
        if sv[bs.V_EXIT] == bs.E_LINK_LOST:
            return None
        return int(sv[bs.V_N]), bs.address_of(self.args[9])

    def _serve_can(self) -> None:
        from rt_worker.worker import handover

        tcu, sv, ring = self.server.tcu, self.sv, self.tx_ring
        rx = self.s.buf.tcu_rx.copy()
        done = 0
        while not self._stop.wait(0.0005):
            if tcu.receive_into(rx):
                handover.publish(*self.rx, rx)
            n = int(sv[self._bs.V_TICKS])
            done = max(done, n - len(ring))   # lapped: those frames' time has passed
            while done < n:
                r = ring[done % len(ring)]
                tcu.send_due(int(r[0]), r[1:])
                done += 1

    def close(self) -> None:
        self._stop.set()
        self._can.join()


def main(address, key_file, can: BusConfig, peer=None, drop_after_ticks: int | None = None,
         link_timeout_s: float = LINK_TIMEOUT_S) -> int:
    def log(m):
        print(m, file=sys.stderr, flush=True)

    key, made = ensure_key(key_file)
    server = BenchServer(address, key, can, peer, drop_after_ticks, log, link_timeout_s)
    if made:
        log(f"bench-server: made a new link key in {key_file} (mode 0600); the worker needs a copy of it "
            f"(til worker --bench udp --bench-key-file FILE)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        log(f"bench-server: stopped; dropped datagrams since start: {server.dropped}")
    return 0
