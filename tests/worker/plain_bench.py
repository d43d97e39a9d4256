"""A second, independent implementation of the bench side of docs/bench-protocol.md: plain sockets, hmac and
struct, written from that page only (it imports nothing of rt_worker, so it shares no constant or bug with
`til bench-server`). Its plant is a stand-in: a rigid first-order driveline.

    python tests/worker/plain_bench.py --port P --key-file F --can '{"interface": ...}' --record OUT.npy
        [--cold-replies N --cold-delay-s S]   # a cold bench: its first N replies come S seconds late

--record: at `end`, every reply's tick and 16 values go to OUT.npy (rows: tick, values), for the test to compare
with what the worker recorded. The last line on stdout before serving is "listening".
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import math
import secrets
import socket
import struct
import sys
import time

import numpy as np

# --- the page's tables ---
HEADER = struct.Struct("<4sQIq")
SETPOINTS = struct.Struct("<11d")
REPLY = struct.Struct("<16d")
TAG = 16
TICK_BYTES = HEADER.size + SETPOINTS.size + TAG  # 128, tick and warm-up
N_REPLY = 16
DT_S = 250e-6
SP_TORQUE, SP_SPEED_L, SP_SPEED_R = 0, 4, 5

# --- the stand-in: input inertia, viscous coupling at a fixed ratio to the two speed-controlled output dynos ---
J_IN = 0.25        # input side inertia [kg m^2]
COUPLING = 1.5     # coupling [N m s/rad] between the input and RATIO times the mean output speed
RATIO = 3.0
TAU_OUT_S = 0.02   # the output dynos' speed loop, first order
IDLE_RAD_S = 80.0  # where the input side starts (an engine at idle)
GEAR = 1.0


class Driveline:
    def __init__(self):
        self.w_in, self.w_l, self.w_r, self.theta = IDLE_RAD_S, 0.0, 0.0, 0.0

    def step(self, sp) -> list[float]:
        torque = sp[SP_TORQUE]
        a = DT_S / TAU_OUT_S
        self.w_l += (sp[SP_SPEED_L] - self.w_l) * a
        self.w_r += (sp[SP_SPEED_R] - self.w_r) * a
        w_out = 0.5 * (self.w_l + self.w_r)
        t_c = COUPLING * (self.w_in - RATIO * w_out)
        self.w_in += (torque - t_c) * DT_S / J_IN
        self.theta = (self.theta + self.w_in * DT_S) % (4 * math.pi)
        half = 0.5 * RATIO * t_c
        meas = [self.w_in, t_c, self.theta, half, half, self.w_l, self.w_r]
        trace = [torque, self.theta, self.w_in * 30 / math.pi, GEAR, 0.0, 1.0, 0.0, 0.0, w_out]
        return meas + trace


class PlainBench:
    def __init__(self, port: int, key: bytes, can: dict, record_path: str | None = None, cold_replies: int = 0,
                 cold_delay_s: float = 0.0, link_timeout_s: float = 5.0):
        self.key, self.can = key, can
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.cold_replies, self.cold_delay_s, self.link_timeout_s = cold_replies, cold_delay_s, link_timeout_s
        self.replies_sent = 0
        self.challenge = None  # (session, address): the only init that may come next
        self.run = None        # {"session", "peer", "last_seq", "plant", "ticks", "warmups"}
        self.record: list[list[float]] = []
        self.record_path = record_path

    def tag(self, body: bytes) -> bytes:
        return hmac.new(self.key, body, hashlib.sha256).digest()[:TAG]

    def authentic(self, data: bytes) -> bool:
        return len(data) > TAG and hmac.compare_digest(self.tag(data[:-TAG]), data[-TAG:])

    def send_control(self, msg: dict, peer) -> None:
        body = b"TILc" + json.dumps(msg).encode()
        self.sock.sendto(body + self.tag(body), peer)

    def control(self, msg: dict, peer) -> None:
        op = msg.get("op")
        if op == "hello":
            self.challenge = (secrets.randbits(64), peer)
            self.send_control({"op": "challenge", "nonce": msg.get("nonce"), "session": self.challenge[0]}, peer)
        elif op == "init":
            if self.challenge is None or self.challenge != (msg.get("session"), peer):
                return  # not the latest challenge's: dropped
            session, self.challenge = self.challenge[0], None
            self.run = {"session": session, "peer": peer, "last_seq": 0, "plant": Driveline(), "ticks": 0,
                        "warmups": 0}
            self.record = []
            self.send_control({"op": "ready", "session": session, "n_reply": N_REPLY, "can": self.can}, peer)
        elif op == "end":
            run = self.run
            if run is None or msg.get("session") != run["session"] or peer != run["peer"]:
                return
            if self.record_path:  # before the answer: the worker's side may look at once
                np.save(self.record_path, np.array(self.record).reshape(-1, 1 + N_REPLY))
            self.send_control({"op": "ended", "session": run["session"], "ticks": run["ticks"],
                               "warmups": run["warmups"], "final_gear": int(GEAR)}, peer)
            self.run = None

    def tick(self, data: bytes, peer) -> None:
        run = self.run
        magic, session, seq, tick = HEADER.unpack_from(data)
        if run is None or peer != run["peer"] or session != run["session"] or seq <= run["last_seq"]:
            return
        run["last_seq"] = seq
        if magic == b"TILw":
            run["warmups"] += 1
            values = [0.0] * N_REPLY
        else:
            run["ticks"] += 1
            values = run["plant"].step(SETPOINTS.unpack_from(data, HEADER.size))
            self.record.append([float(tick), *values])
        if self.replies_sent < self.cold_replies:
            time.sleep(self.cold_delay_s)
        body = HEADER.pack(b"TILm", session, seq, tick) + REPLY.pack(*values)
        self.sock.sendto(body + self.tag(body), peer)
        self.replies_sent += 1

    def serve(self) -> None:
        print("listening", flush=True)
        while True:
            armed = self.run is not None and self.run["ticks"] > 0
            self.sock.settimeout(self.link_timeout_s if armed else None)
            try:
                data, peer = self.sock.recvfrom(65536)
            except TimeoutError:
                self.run = None  # link lost: the drives' safe state; the run is gone
                continue
            if not self.authentic(data):
                continue
            if len(data) == TICK_BYTES and data[:4] in (b"TILs", b"TILw"):
                self.tick(data, peer)
            elif data[:4] == b"TILc":
                try:
                    msg = json.loads(data[4:-TAG])
                except ValueError:
                    continue
                if isinstance(msg, dict):
                    self.control(msg, peer)


def main(argv=None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--key-file", required=True)
    p.add_argument("--can", required=True, help="the TCU bus the ready names, as JSON")
    p.add_argument("--record")
    p.add_argument("--cold-replies", type=int, default=0)
    p.add_argument("--cold-delay-s", type=float, default=0.0)
    a = p.parse_args(argv)
    with open(a.key_file) as f:
        key = bytes.fromhex(f.read().strip())
    PlainBench(a.port, key, json.loads(a.can), a.record, a.cold_replies, a.cold_delay_s).serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
