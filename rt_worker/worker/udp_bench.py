"""The bench over UDP: a separate process runs the SimulatedBench plant, standing in for the drives'
real-time Ethernet link (`til bench-server`). One datagram each way per tick, sequence-numbered.

    worker -> bench   b"TILs" | seq u32 | tick i64 | setpoints f64[N_SETPOINTS]
    bench -> worker   b"TILm" | seq u32 | tick i64 | measurements f64[N_MEASUREMENTS] | BENCH_CHANNELS f64[..]
    control           JSON: {"op": "init", "scenario": {...}, "duration_s": s, "can": "iface:chan", "can_options": {}}
                      -> {"op": "ready"} | {"op": "error", "error": "..."};  {"op": "end"} -> {"op": "ended", ...}

The bench process is also the TCU's CAN node (the TCU emulation drives the simulated clutches, so it lives
with the plant): ECU frames arrive over the CAN bus named in the init (udp_multicast across processes).
A reply that misses its tick's timeout is counted lost, one that arrives later is discarded as late; the
worker faults after max_consecutive_lost in a row. The bench side has its own link watchdog: no tick for
LINK_TIMEOUT_S during a run and it drops the run (the drives' communication-loss reaction).
"""

from __future__ import annotations

import copy
import json
import socket
import struct
import sys
import time

import numpy as np

from rt_worker import scenario as scenario_mod
from rt_worker import sim
from rt_worker.bench import interface as bi
from rt_worker.bench import tcu
from rt_worker.worker.can_bus import BusConfig, CanNode
from rt_worker.worker.ticks import bench_server_step

DEFAULT_ADDRESS = ("127.0.0.1", 47600)
HEADER = struct.Struct("<4sIq")
SETP_MAGIC, MEAS_MAGIC = b"TILs", b"TILm"
N_REPLY = bi.N_MEASUREMENTS + len(sim.BENCH_CHANNELS)
LINK_TIMEOUT_S = 0.2


class UdpBench:
    """The worker's side of the link."""

    def __init__(self, address=DEFAULT_ADDRESS, reply_timeout_s: float = 200e-6, max_consecutive_lost: int = 8):
        self.address = tuple(address)
        self.reply_timeout_ns = int(reply_timeout_s * 1e9)
        self.max_consecutive_lost = max_consecutive_lost
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect(self.address)
        self.out = bytearray(HEADER.size + 8 * bi.N_SETPOINTS)
        self.inb = bytearray(HEADER.size + 8 * N_REPLY + 64)
        self.reply = np.frombuffer(self.inb, dtype=np.float64, count=N_REPLY, offset=HEADER.size)
        self.setp_view = np.frombuffer(self.out, dtype=np.float64, offset=HEADER.size)
        self.seq = 0
        self.stats = {"sent": 0, "received": 0, "lost": 0, "late": 0, "consecutive_lost": 0, "max_consecutive_lost": 0,
                      "last_ok_tick": -1}

    def _control(self, msg: dict, timeout_s: float = 10.0) -> dict:
        self.sock.settimeout(timeout_s)
        try:
            self.sock.send(json.dumps(msg).encode())
            while True:
                data = self.sock.recv(65536)
                if data[:1] == b"{":
                    return json.loads(data)
        except (TimeoutError, ConnectionRefusedError) as e:
            raise RuntimeError(f"bench server at {self.address[0]}:{self.address[1]} does not answer "
                               f"'{msg['op']}' ({e.__class__.__name__}); is `til bench-server` running?") from e
        finally:
            self.sock.setblocking(False)

    def init(self, sc, duration_s: float | None, can: BusConfig) -> dict:
        # generous: on a cold numba cache the server compiles its step before it answers
        reply = self._control({"op": "init", "scenario": sc.model_dump(mode="json"), "duration_s": duration_s,
                               "can": f"{can.interface}:{can.channel}" if can.channel else can.interface,
                               "can_options": can.options}, timeout_s=300.0)
        if reply.get("op") != "ready":
            raise RuntimeError(f"bench server refused the run: {reply.get('error', reply)}")
        return reply

    def end(self) -> dict:
        try:
            return self._control({"op": "end"}, timeout_s=2.0)
        except RuntimeError as e:
            return {"op": "error", "error": str(e)}

    def exchange(self, tick: int, setp: np.ndarray, meas: np.ndarray, row: np.ndarray) -> bool:
        """Send this tick's setpoints, wait up to the reply timeout for the matching reply; on success fill
        the measurements and the bench's trace channels. False: lost (the caller holds the last values)."""
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        HEADER.pack_into(self.out, 0, SETP_MAGIC, self.seq, tick)
        self.setp_view[:] = setp
        st = self.stats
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
            magic, seq, _ = HEADER.unpack_from(self.inb, 0)
            if magic != MEAS_MAGIC or n < HEADER.size + 8 * N_REPLY:
                continue
            if seq != self.seq:
                st["late"] += 1
                continue
            st["received"] += 1
            st["consecutive_lost"] = 0
            st["last_ok_tick"] = tick
            meas[:] = self.reply[: bi.N_MEASUREMENTS]
            row[sim.BENCH_CHANNELS] = self.reply[bi.N_MEASUREMENTS:]
            return True
        st["lost"] += 1
        st["consecutive_lost"] += 1
        st["max_consecutive_lost"] = max(st["max_consecutive_lost"], st["consecutive_lost"])
        return False

    @property
    def link_failed(self) -> bool:
        return self.stats["consecutive_lost"] >= self.max_consecutive_lost

    def close(self):
        self.sock.close()


class BenchServer:
    """`til bench-server`: the plant behind the UDP link, one run at a time."""

    def __init__(self, address=DEFAULT_ADDRESS, drop_after_ticks: int | None = None, log=print):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(tuple(address))
        self.address = self.sock.getsockname()
        self.drop_after_ticks = drop_after_ticks  # fault injection: stop answering after this many ticks
        self.log = log
        self.run = None
        self.tcu = None
        self.ticks = 0
        self.peer = None

    def _init(self, msg: dict) -> dict:
        self._drop()
        sc = scenario_mod.parse(msg["scenario"], "init")
        s = sim.Simulation(sc, duration_s=msg.get("duration_s"))
        self.tcu = CanNode("TCU", BusConfig(*(msg.get("can") or "virtual").split(":", 1),
                                            options=msg.get("can_options") or {}))
        self.run = s
        self.ticks = 0
        self.row = np.zeros_like(s.row)
        self.out = bytearray(HEADER.size + 8 * N_REPLY)
        self.out_view = np.frombuffer(self.out, dtype=np.float64, offset=HEADER.size)
        self._warm(s)
        self.log(f"bench-server: run '{sc.name}' ready, TCU on CAN {msg.get('can')}")
        return {"op": "ready", "n_reply": N_REPLY}

    def _warm(self, s) -> None:
        """Compile (or load) the step on scratch copies so that the first tick answers in time."""
        b, ps = copy.deepcopy(s.buf), copy.deepcopy(s.ps)
        bench_server_step(s.params.bench, ps, b, self.row.copy(), self.out_view.copy(), bi.N_MEASUREMENTS)

    def _drop(self):
        if self.tcu is not None:
            self.tcu.close()
        self.run, self.tcu = None, None

    def _end(self) -> dict:
        if self.run is None:
            return {"op": "ended", "error": "no run"}
        s = self.run
        report = {"op": "ended", **s.energy_report(), "final_gear": int(s.ps.tcu[tcu.S_GEAR]), "ticks": self.ticks,
                  "can": self.tcu.stats}
        self._drop()
        return report

    def _tick(self, data: bytes, peer) -> None:
        s = self.run
        _, seq, tick = HEADER.unpack_from(data, 0)
        b = s.buf
        b.setp[:] = np.frombuffer(data, dtype=np.float64, count=bi.N_SETPOINTS, offset=HEADER.size)
        self.tcu.receive_into(b.tcu_rx)
        bench_server_step(s.params.bench, s.ps, b, self.row, self.out_view, bi.N_MEASUREMENTS)
        self.tcu.send_due(tick, b.tcu_tx)
        self.ticks += 1
        if self.drop_after_ticks is not None and self.ticks > self.drop_after_ticks:
            return
        HEADER.pack_into(self.out, 0, MEAS_MAGIC, seq, tick)
        self.sock.sendto(self.out, peer)

    def serve_forever(self) -> None:
        self.log(f"bench-server: listening on udp {self.address[0]}:{self.address[1]}")
        while True:
            # the link watchdog arms with the first tick: between init and start the worker may wait
            self.sock.settimeout(LINK_TIMEOUT_S if self.run is not None and self.ticks > 0 else None)
            try:
                data, peer = self.sock.recvfrom(65536)
            except TimeoutError:
                self.log("bench-server: link lost during a run: drives to their safe state, run dropped")
                self._drop()
                continue
            if data[:4] == SETP_MAGIC:
                # ticks only from the worker that set the run up, and only whole ones
                if self.run is not None and peer == self.peer and len(data) == HEADER.size + 8 * bi.N_SETPOINTS:
                    self._tick(data, peer)
                continue
            if data[:1] != b"{":
                continue
            try:
                msg = json.loads(data)
                op = msg.get("op")
                reply = self._init(msg) if op == "init" else self._end() if op == "end" else \
                    {"op": "error", "error": f"unknown op {op!r}"}
                if op == "init" and reply.get("op") == "ready":
                    self.peer = peer
            except Exception as e:  # noqa: BLE001 - any bad init is answered, the server keeps serving
                reply = {"op": "error", "error": f"{e.__class__.__name__}: {e}"}
            self.sock.sendto(json.dumps(reply).encode(), peer)


def main(host: str, port: int, drop_after_ticks: int | None) -> int:
    server = BenchServer((host, port), drop_after_ticks, log=lambda m: print(m, file=sys.stderr, flush=True))
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0
