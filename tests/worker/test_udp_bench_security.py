"""Issue 12, observation 9: the UDP bench link trusts no one. Attacks from other sockets on loopback
against a real `til bench-server` subprocess, during a real worker run or between runs."""

import json
import os
import socket
import stat
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

from rt_worker import scenario
from rt_worker.worker.bench_auth import TAG_BYTES, LinkKeyError, Mac, load_key
from rt_worker.worker.can_bus import BusConfig
from rt_worker.worker.runner import WorkerRun
from rt_worker.worker.udp_bench import HEADER, SETP_MAGIC, TICK_SIZE, BenchAddress, UdpBench, _wire_scenario

TIL = [sys.executable, "-m", "rt_worker.cli"]
SCENARIO = "shift-quality"
ATTACK_TICK = 2000


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A `til bench-server` subprocess with a key and a CAN port of its own; its log in a file."""

    def __init__(self, tmp_path, *extra):
        self.port, self.key_file, self.log = _port(), tmp_path / "bench.key", tmp_path / "server.log"
        self.can = BusConfig("udp_multicast", None, {"port": _port()})
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen([*TIL, "bench-server", "--address", f"127.0.0.1:{self.port}", "--key-file",
                                          str(self.key_file), "--can-port", str(self.can.options["port"]),
                                          "--link-timeout", "5", *extra],  # a loaded 2-core host stalls 0.2 s
                                         stderr=log)
        end = time.monotonic() + 60.0
        while "listening" not in self.log_text():
            assert self.proc.poll() is None and time.monotonic() < end, self.log_text()
            time.sleep(0.05)
        self.key = load_key(self.key_file)

    def log_text(self) -> str:
        return self.log.read_text()

    def address(self) -> BenchAddress:
        return BenchAddress("127.0.0.1", self.port, self.key_file)

    def close(self):
        self.proc.kill()
        self.proc.wait()


@pytest.fixture
def server(tmp_path):
    s = Server(tmp_path)
    yield s
    s.close()


class Raw:
    """A bare socket on the link, with the key of its choosing (None: none at all)."""

    def __init__(self, server: Server, key: bytes | None, bind_port: int = 0):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", bind_port))
        self.sock.connect(("127.0.0.1", server.port))
        self.mac = Mac(key) if key is not None else None
        self.sent: list[bytes] = []

    def send(self, datagram: bytes) -> bytes:
        self.sock.send(datagram)
        self.sent.append(datagram)
        return datagram

    def seal(self, msg: dict) -> bytes:
        return self.send(self.mac.seal(msg))

    def tick(self, session: int, seq: int, tick: int) -> bytes:
        body = bytearray(TICK_SIZE - TAG_BYTES)
        HEADER.pack_into(body, 0, SETP_MAGIC, session, seq, tick)
        return self.send(bytes(body) + self.mac.tag(body))

    def replies(self, wait_s: float = 0.0) -> list[bytes]:
        """Everything that came back (waiting up to wait_s for the first)."""
        if wait_s > 0:
            self.sock.settimeout(wait_s)
        else:
            self.sock.setblocking(False)
        got = []
        try:
            while True:
                got.append(self.sock.recv(65536))
                self.sock.setblocking(False)
        except (BlockingIOError, TimeoutError):
            return got

    def call(self, msg: dict, wait_s: float = 120.0) -> dict:
        self.seal(msg)
        data = self.replies(wait_s)
        assert len(data) == 1, data
        return json.loads(self.mac.open(data[0]))

    def init(self, sc: dict, **extra) -> tuple[int, dict]:
        session = self.call({"op": "hello", "nonce": 7})["session"]
        return session, self.call({"op": "init", "session": session, "scenario": sc, "duration_s": 1.0, **extra})

    def close(self):
        self.sock.close()


def _run_attacked(server: Server, attack):
    """A 2 s worker run over the link; attack(run) at tick ATTACK_TICK, from inside the loop."""
    run = WorkerRun(scenario.load(SCENARIO), "batch", "udp", 2.0, can=server.can, bench_address=server.address())

    def poll():
        if run.s.tick == ATTACK_TICK:
            attack(run)

    try:
        summary = run.run(poll)
    finally:
        run.close()
    return run, summary


def _went_on_normally(run, summary) -> None:
    """Finished on its own, and the server stepped exactly the worker's ticks: none injected, none lost.
    (A reply may still come late on a loaded host: the worker's own timeout is not what is tested here.)"""
    assert summary["state"] == "finished", summary["events"][-1]
    assert run.bench_report["op"] == "ended" and "error" not in run.bench_report
    assert run.bench_report["ticks"] == run.bench.stats["sent"] == run.s.tick > ATTACK_TICK


def _ftp75() -> dict:
    return scenario.load("ftp75").model_dump(mode="json")


def test_end_or_init_without_the_key_does_nothing(server):
    intruders = [Raw(server, None), Raw(server, os.urandom(32))]

    def attack(run):
        bare, wrong = intruders
        bare.send(b'{"op": "end"}')                                                       # today's protocol
        bare.send(b'{"op": "init", "scenario": {"name": "x"}, "duration_s": 1}')
        wrong.seal({"op": "end", "session": run.bench.session})                             # a key of its own
        wrong.seal({"op": "hello", "nonce": 1})
        wrong.tick(run.bench.session, run.bench.seq + 1, run.s.tick)
        forged = bytearray(run.bench.out)                                                    # the worker's tick,
        forged[HEADER.size] ^= 0x40                                                        # one bit changed
        bare.send(bytes(forged))

    try:
        run, summary = _run_attacked(server, attack)
        _went_on_normally(run, summary)
        assert run.bench_report["dropped"] == {"bad_mac": 6, "wrong_peer": 0, "stale": 0}
        assert all(i.replies() == [] for i in intruders)                                  # never answered
    finally:
        for i in intruders:
            i.close()


def test_a_valid_mac_from_a_second_address_is_refused(server):
    other = Raw(server, server.key)

    def attack(run):
        other.seal({"op": "end", "session": run.bench.session})
        other.seal({"op": "hello", "nonce": 1})
        other.tick(run.bench.session, run.bench.seq + 1, run.s.tick)   # would put the worker's next ticks out of order

    try:
        run, summary = _run_attacked(server, attack)
        _went_on_normally(run, summary)
        assert run.bench_report["dropped"] == {"bad_mac": 0, "wrong_peer": 3, "stale": 0}
        assert other.replies() == []
    finally:
        other.close()


def test_a_path_as_cycle_or_parameter_set_is_refused_and_no_file_is_read(server, tmp_path):
    secret = f"secret-{uuid.uuid4().hex}"
    csv = tmp_path / "cycle.csv"
    csv.write_text(f"{secret}\n0,0\n1,1\n")       # today's server answered with a file's first line
    cases = [("cycle", "/etc/hostname", "a path"), ("cycle", str(csv), "a path"),
             ("cycle", "../cycles/udds.csv", "a path"), ("cycle", "udds.csv", "not a library name"),
             ("cycle", "no-such-cycle", "not a library name"), ("parameter_set", "/etc", "a path"),
             ("parameter_set", "../params/reference", "a path"), ("parameter_set", ".", "a path"),
             ("parameter_set", "reference\\..", "a path"), ("parameter_set", "nope", "not a library name")]
    client = Raw(server, server.key)
    try:
        for field, value, why in cases:
            _, reply = client.init({**_ftp75(), field: value})
            assert reply["op"] == "error" and f"{field} {value!r} is {why}" in reply["error"], (value, reply)
            assert secret not in json.dumps(reply)
            if value == "/etc/hostname" and os.path.exists(value):
                line = open(value).readline().strip()
                assert len(line) < 4 or line not in reply["error"].replace(value, "")
        _, reply = client.init("/etc/hostname")                  # a path instead of a scenario
        assert reply["op"] == "error" and "not a name or a path" in reply["error"]
        assert secret not in server.log_text()
        session, reply = client.init(_ftp75())                   # a library cycle by name runs
        assert reply["op"] == "ready"
        assert client.call({"op": "end", "session": session})["op"] == "ended"
    finally:
        client.close()


def test_can_options_in_a_datagram_are_refused_and_the_server_keeps_its_own_bus(server):
    client = Raw(server, server.key)
    try:
        _, reply = client.init(_ftp75(), can="socketcan:can0", can_options={"bitrate": 500000})
        assert reply["op"] == "error" and "can, can_options" in reply["error"] and "--can" in reply["error"]
        session, reply = client.init(_ftp75())
        assert reply["op"] == "ready"
        assert reply["can"] == {"interface": "udp_multicast", "channel": server.can.channel,
                                "options": server.can.options}
        client.call({"op": "end", "session": session})
        log = server.log_text()
        assert "socketcan" not in log and f"TCU on CAN udp_multicast:{server.can.channel}" in log
    finally:
        client.close()


def test_a_replayed_datagram_is_refused(server):
    old = Raw(server, server.key)
    fresh = Raw(server, server.key)
    try:
        session, reply = old.init(_ftp75())          # an earlier run, recorded
        assert reply["op"] == "ready"
        old_init = old.sent[-1]
        old_tick = old.tick(session, 1, 0)
        assert len(old.replies(5.0)) == 1
        old_end = old.seal({"op": "end", "session": session})
        assert len(old.replies(5.0)) == 1

        def attack(run):  # from the worker's own socket (the right address): the old run's, then this run's own
            this_init = Mac(server.key).seal({"op": "init", "session": run.bench.session,
                                              "scenario": _wire_scenario(run.s.scenario), "duration_s": 2.0})
            for datagram in (old_init, old_tick, old_end, this_init, bytes(run.bench.out)):
                run.bench.sock.send(datagram)

        run, summary = _run_attacked(server, attack)
        _went_on_normally(run, summary)
        assert run.bench_report["dropped"] == {"bad_mac": 0, "wrong_peer": 0, "stale": 5}
        fresh.send(old_init)                           # between runs, from anywhere
        assert fresh.replies(0.5) == []
        session, reply = fresh.init(_ftp75())
        assert fresh.call({"op": "end", "session": session})["dropped"]["stale"] == 6
    finally:
        old.close()
        fresh.close()


def test_with_peer_only_that_address_is_heard(tmp_path):
    pinned = _port()
    server = Server(tmp_path, "--peer", f"127.0.0.1:{pinned}")
    other, client = Raw(server, server.key), Raw(server, server.key, bind_port=pinned)
    try:
        other.seal({"op": "hello", "nonce": 1})
        assert other.replies(0.5) == []
        session, reply = client.init(_ftp75())
        assert reply["op"] == "ready"
        assert client.call({"op": "end", "session": session})["dropped"]["wrong_peer"] == 1
    finally:
        other.close()
        client.close()
        server.close()


def test_the_key_file_is_made_private_and_refused_when_it_is_not(server, tmp_path):
    assert stat.S_IMODE(server.key_file.stat().st_mode) == 0o600
    assert "made a new link key" in server.log_text()
    server.key_file.chmod(0o644)
    r = subprocess.run([*TIL, "bench-server", "--address", f"127.0.0.1:{_port()}", "--key-file",
                        str(server.key_file)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "open to other users" in r.stderr
    with pytest.raises(LinkKeyError, match="open to other users"):
        UdpBench(server.address())
    with pytest.raises(LinkKeyError, match="not found"):
        UdpBench(BenchAddress("127.0.0.1", server.port, tmp_path / "missing.key"))


def test_the_tag_is_hmac_sha256_truncated():
    import hashlib
    import hmac

    key, body = os.urandom(32), np.random.default_rng(0).bytes(112)
    assert Mac(key).tag(body) == hmac.digest(key, body, hashlib.sha256)[:16]
    assert Mac(key).ok(body, hmac.digest(key, body, hashlib.sha256)[:16])
    assert not Mac(key).ok(body, bytes(16))
