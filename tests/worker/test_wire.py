"""worker/wire.py: the compiled datagram work gives the bytes of docs/bench-protocol.md and bench_auth.Mac.

The Python references here are udp_bench's own lines (HEADER.pack_into, the f64 values at offset 24, Mac.tag of
everything before the tag), written out: importing udp_bench would compile sim for minutes."""

import errno
import hashlib
import hmac
import random
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from rt_worker.worker import wire
from rt_worker.worker.bench_auth import Mac

HEADER = struct.Struct("<4sQIq")  # udp_bench.HEADER
N_SETP, N_REPLY = 11, 16          # bench.interface.N_SETPOINTS; N_MEASUREMENTS + len(sim.BENCH_CHANNELS)
TICK_SIZE, REPLY_SIZE = 128, 168
KEY = bytes(range(1, 33))


@pytest.fixture(scope="module")
def st():
    return wire.mac_state(KEY)


@pytest.fixture
def sc():
    return wire.make_scratch()


def py_datagram(key, magic, session, seq, tick, vals) -> bytearray:
    """udp_bench's _roundtrip / _reply: header, values, Mac(key).tag of the body."""
    out = bytearray(HEADER.size + 8 * len(vals) + 16)
    HEADER.pack_into(out, 0, magic, session, seq, tick)
    np.frombuffer(out, dtype=np.float64, count=len(vals), offset=HEADER.size)[:] = vals
    out[-16:] = Mac(key).tag(memoryview(out)[:-16])
    return out


def retag(key, data) -> bytearray:
    data = bytearray(data)
    data[-16:] = Mac(key).tag(bytes(data[:-16]))
    return data


def arr(data, extra=0) -> np.ndarray:
    a = np.zeros(len(data) + extra, dtype=np.uint8)
    a[:len(data)] = np.frombuffer(bytes(data), dtype=np.uint8)
    return a


SPECIAL = [0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, -1.7976931348623157e308]


def rand_vals(rng, n):
    """Random doubles, some of them the edge cases of the bit patterns (compared as bytes, NaN included)."""
    return np.array([rng.choice(SPECIAL) if rng.random() < 0.2 else rng.uniform(-1e6, 1e6) for _ in range(n)])


def rand_header(rng):
    """session (np.uint64: see wire's docstring on Python ints above 2**63), seq, tick."""
    return np.uint64(rng.getrandbits(64)), rng.getrandbits(32), rng.randrange(-2**63, 2**63)


def test_wire_stays_light():
    code = "import sys, rt_worker.worker.wire; print(sorted(m for m in sys.modules if m.startswith('rt_worker')))"
    mods = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                          cwd=Path(__file__).resolve().parents[2]).stdout
    assert "rt_worker.sim" not in mods and "rt_worker.bench" not in mods, mods


def test_datagram_sizes():
    assert wire.datagram_size(N_SETP) == TICK_SIZE and wire.datagram_size(N_REPLY) == REPLY_SIZE
    assert wire.HEADER_BYTES == HEADER.size


@pytest.mark.parametrize("key_len", [32, 32, 32, 0, 1, 31, 63, 64, 65, 200])
def test_tags_equal_hmac_for_every_length(key_len):
    rng = random.Random(key_len * 7919 + 1)
    key = rng.randbytes(key_len)
    st, sc = wire.mac_state(key), wire.make_scratch()
    for n in range(301):  # every length: the 55/56 (one block or two) and 64-byte padding edges, several blocks
        msg = rng.randbytes(n)
        want = hmac.new(key, msg, hashlib.sha256).digest()[:16]
        if key_len == 32:
            assert Mac(key).tag(msg) == want
        buf = arr(msg, 16 + 8)
        buf[n + 16:] = 0xA5
        assert wire.tag_into(st, buf, n, n, sc) == n + 16
        assert bytes(buf[n:n + 16]) == want, (key_len, n)
        assert bytes(buf[:n]) == msg and (buf[n + 16:] == 0xA5).all()  # nothing else written
        assert wire.tag_ok(st, buf, n + 16, sc)


def test_tag_into_elsewhere_and_out_of_range(st, sc):
    msg = bytes(range(100))
    buf = arr(msg, 40)
    assert wire.tag_into(st, buf, 50, 120, sc) == 136  # the tag of buf[:50] at offset 120
    assert bytes(buf[120:136]) == Mac(KEY).tag(msg[:50])
    before = buf.copy()
    assert wire.tag_into(st, buf, 50, 125, sc) == -1  # would write past the end
    assert wire.tag_into(st, buf, 141, 0, sc) == -1   # would hash past the end
    assert (buf == before).all()
    assert not wire.tag_ok(st, buf, 15, sc) and not wire.tag_ok(st, buf, 141, sc)


@pytest.mark.parametrize("n", [0, 55, 56, 64, 112, 152])
def test_tag_ok_rejects_any_flipped_bit(st, sc, n):
    buf = arr(random.Random(n).randbytes(n), 16)
    wire.tag_into(st, buf, n, n, sc)
    assert wire.tag_ok(st, buf, n + 16, sc)
    for byte in range(n + 16):
        for bit in range(8):
            buf[byte] ^= 1 << bit
            assert not wire.tag_ok(st, buf, n + 16, sc), (byte, bit)
            buf[byte] ^= 1 << bit
    assert wire.tag_ok(st, buf, n + 16, sc)
    assert not wire.tag_ok(wire.mac_state(KEY[::-1]), buf, n + 16, sc)  # another key


@pytest.mark.parametrize("warmup", [False, True])
def test_pack_request_is_udp_bench_bytes(st, sc, warmup):
    rng = random.Random(int(warmup))
    buf = np.zeros(TICK_SIZE + 40, dtype=np.uint8)
    for _ in range(200):
        session, seq, tick = rand_header(rng)
        setp = rand_vals(rng, N_SETP)
        n = wire.pack_request(buf, warmup, session, seq, tick, setp, st, sc)
        assert n == TICK_SIZE
        want = py_datagram(KEY, b"TILw" if warmup else b"TILs", session, seq, tick, setp)
        assert bytes(buf[:n]) == bytes(want)
    assert wire.pack_request(np.zeros(TICK_SIZE - 1, np.uint8), warmup, 1, 1, 1, setp, st, sc) == -1


def test_parse_reply(st, sc):
    rng = random.Random(5)
    session, seq, tick = rand_header(rng)
    vals = rand_vals(rng, N_REPLY)
    vals[3] = -0.0
    good = py_datagram(KEY, b"TILm", session, seq, tick, vals)
    out = np.zeros(N_REPLY)
    buf = arr(good, 64)
    assert wire.parse_reply(buf, REPLY_SIZE, session, seq, out, st, sc) == wire.OK
    assert out.tobytes() == vals.tobytes()
    assert wire.parse_reply(buf, REPLY_SIZE, session, seq + 2**32, out, st, sc) == wire.OK  # seq is u32 on the wire

    other_magic = retag(KEY, b"TILs" + good[4:])
    other_session = retag(KEY, HEADER.pack(b"TILm", int(session) ^ 1, seq, tick) + good[24:])
    other_seq = retag(KEY, HEADER.pack(b"TILm", session, seq ^ 1, tick) + good[24:])
    flipped_tag = bytearray(good)
    flipped_tag[-1] ^= 0x10
    flipped_body = bytearray(good)
    flipped_body[30] ^= 0x01
    longer = retag(KEY, good[:-16] + bytes(8) + good[-16:])
    cases = [(good[:-1], wire.WRONG_SIZE), (longer, wire.WRONG_SIZE), (b"", wire.WRONG_SIZE),
             (flipped_tag, wire.BAD_TAG), (flipped_body, wire.BAD_TAG),
             (py_datagram(bytes(32), b"TILm", session, seq, tick, vals), wire.BAD_TAG),
             (other_magic, wire.BAD_MAGIC), (other_session, wire.OTHER_SESSION), (other_seq, wire.OTHER_SEQ)]
    for data, status in cases:
        out[:] = 7.0
        assert wire.parse_reply(arr(data, 64), len(data), session, seq, out, st, sc) == status, status
        assert (out == 7.0).all()  # untouched unless OK
    # n beyond the buffer is never read
    assert wire.parse_reply(arr(good)[:100], REPLY_SIZE, session, seq, out, st, sc) == wire.WRONG_SIZE


def test_parse_request_and_pack_reply(st, sc):
    rng = random.Random(9)
    setp = np.zeros(N_SETP)
    buf = np.zeros(TICK_SIZE + 64, dtype=np.uint8)
    for warm in (False, True):
        for _ in range(100):
            session, seq, tick = rand_header(rng)
            seq = max(seq, 2)
            vals = rand_vals(rng, N_SETP)
            data = py_datagram(KEY, b"TILw" if warm else b"TILs", session, seq, tick, vals)
            buf[:TICK_SIZE] = np.frombuffer(bytes(data), np.uint8)
            assert wire.parse_request(buf, TICK_SIZE, session, seq - 1, setp, st, sc) == (wire.OK, seq, tick, warm)
            assert setp.tobytes() == vals.tobytes()
            setp[:] = 7.0
            for last_seq, status in ((seq, wire.OLD_SEQ), (seq + 1, wire.OLD_SEQ), (2**32 - 1, wire.OLD_SEQ)):
                assert wire.parse_request(buf, TICK_SIZE, session, last_seq, setp, st, sc) == (status, 0, 0, False)
            other = session ^ np.uint64(2**63)
            assert wire.parse_request(buf, TICK_SIZE, other, 0, setp, st, sc)[0] == wire.OTHER_SESSION
            assert (setp == 7.0).all()
            reply_vals = rand_vals(rng, N_REPLY)
            out = np.zeros(REPLY_SIZE, np.uint8)
            assert wire.pack_reply(out, session, seq, tick, reply_vals, st, sc) == REPLY_SIZE
            assert bytes(out) == bytes(py_datagram(KEY, b"TILm", session, seq, tick, reply_vals))

    good = py_datagram(KEY, b"TILs", 77, 5, 1000, np.arange(11.0))
    flipped = bytearray(good)
    flipped[-16] ^= 0x80
    cases = [(good[:-1], wire.WRONG_SIZE), (retag(KEY, good[:-16] + bytes(1) + good[-16:]), wire.WRONG_SIZE),
             (flipped, wire.BAD_TAG), (retag(KEY, b"TILm" + good[4:]), wire.BAD_MAGIC),
             (retag(KEY, b"TILc" + good[4:]), wire.BAD_MAGIC)]
    for data, status in cases:
        assert wire.parse_request(arr(data, 8), len(data), 77, 4, setp, st, sc) == (status, 0, 0, False), status
    assert wire.parse_request(arr(good), TICK_SIZE, 77, 4, setp, st, sc) == (wire.OK, 5, 1000, False)


def test_compiled_both_ways(st, sc):
    """Worker packs, bench parses and answers, worker parses: all compiled."""
    req, rep = np.zeros(TICK_SIZE, np.uint8), np.zeros(REPLY_SIZE + 64, np.uint8)
    setp, setp_in, vals, out = np.linspace(-3, 3, N_SETP), np.zeros(N_SETP), np.arange(16.0) / 7, np.zeros(16)
    top = np.uint64(2**64 - 1)  # a session above 2**63, given as uint64 or as the int64 of its bits (an int64 slot)
    n = wire.pack_request(req, False, np.int64(-1), 41, 40, setp, st, sc)
    status, seq, tick, warm = wire.parse_request(req, n, top, 40, setp_in, st, sc)
    assert (status, seq, tick, warm) == (wire.OK, 41, 40, False) and (setp_in == setp).all()
    n = wire.pack_reply(rep, top, seq, tick, vals, st, sc)
    assert wire.parse_reply(rep, n, np.int64(-1), 41, out, st, sc) == wire.OK and (out == vals).all()
    assert wire.parse_reply(rep, n, top, 42, out, st, sc) == wire.OTHER_SEQ
    assert wire.parse_reply(rep, n, top - np.uint64(1), 41, out, st, sc) == wire.OTHER_SESSION


@pytest.fixture
def pair():
    a, b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    a.bind(("127.0.0.1", 0))
    b.bind(("127.0.0.1", 0))
    a.connect(b.getsockname())
    b.connect(a.getsockname())
    yield a, b
    a.close()
    b.close()


def test_udp_send_recv(pair):
    a, b = pair  # blocking sockets: the calls must not block anyway (MSG_DONTWAIT)
    buf = np.zeros(REPLY_SIZE, np.uint8)
    t0 = time.perf_counter()
    assert wire.udp_recv(b.fileno(), buf) == -errno.EAGAIN
    assert time.perf_counter() - t0 < 0.5
    data = arr(random.Random(1).randbytes(TICK_SIZE))
    assert wire.udp_send(a.fileno(), data, TICK_SIZE) == TICK_SIZE
    b.settimeout(2.0)
    assert b.recv(1000) == bytes(data)
    assert wire.udp_send(a.fileno(), data, 100) == 100
    deadline = time.monotonic() + 2.0
    while (n := wire.udp_recv(b.fileno(), buf)) == -errno.EAGAIN and time.monotonic() < deadline:
        pass
    assert n == 100 and bytes(buf[:100]) == bytes(data[:100])
    assert wire.udp_send(a.fileno(), data, TICK_SIZE + 1) == -errno.EINVAL  # past the array: refused
    a.send(bytes(300))  # too long for buf: its real length comes back, so the size check rejects it
    deadline = time.monotonic() + 2.0
    while (n := wire.udp_recv(b.fileno(), buf)) == -errno.EAGAIN and time.monotonic() < deadline:
        pass
    assert n == 300
    assert wire.udp_recv(b.fileno(), buf) == -errno.EAGAIN
    assert wire.udp_recv(-1, buf) == -errno.EBADF


def test_udp_connection_refused(pair):
    a, b = pair
    b.close()  # the peer's port is closed: ICMP port unreachable, seen as ECONNREFUSED by the next call
    buf = np.zeros(64, np.uint8)
    wire.udp_send(a.fileno(), buf, 10)
    deadline = time.monotonic() + 2.0
    while (r := wire.udp_recv(a.fileno(), buf)) == -errno.EAGAIN and time.monotonic() < deadline:
        time.sleep(0.001)
    assert r == -errno.ECONNREFUSED


@njit(nogil=True)
def _exchange(fd, out, inb, session, seq, setp, meas, st, sc, spins):
    """A tick's exchange as the compiled loop will do it: pack, send, spin on recv until the matching reply."""
    n = wire.pack_request(out, False, session, seq, seq - 1, setp, st, sc)
    if wire.udp_send(fd, out, n) != n:
        return -1
    for _ in range(spins):
        m = wire.udp_recv(fd, inb)
        if m >= 0 and wire.parse_reply(inb, m, session, seq, meas, st, sc) == wire.OK:
            return 1
    return 0


def test_exchange_runs_without_the_gil(pair, st):
    """The compiled exchange runs in a thread while this (Python) thread plays the bench: had it kept the GIL,
    the answer could only come after its spins ran out."""
    worker, bench = pair
    bench.settimeout(5.0)
    out, inb, meas = np.zeros(TICK_SIZE, np.uint8), np.zeros(REPLY_SIZE + 64, np.uint8), np.zeros(N_REPLY)
    setp = np.arange(11.0)
    for f in (wire.tag_into, wire.tag_ok, wire.pack_request, wire.parse_reply, wire.parse_request, wire.pack_reply,
              wire.udp_send, wire.udp_recv):
        assert f.targetoptions["nogil"] and not f.targetoptions["_nrt"], f
    _exchange(worker.fileno(), out, inb, 9, 1, setp, meas, st, wire.make_scratch(), 0)  # compile first
    bench.recv(1000)
    result = []
    th = threading.Thread(target=lambda: result.append(
        _exchange(worker.fileno(), out, inb, 9, 2, setp, meas, st, wire.make_scratch(), 5_000_000)))
    th.start()
    req = bench.recv(1000)
    magic, session, seq, tick = HEADER.unpack_from(req)
    assert (magic, session, seq, tick) == (b"TILs", 9, 2, 1) and Mac(KEY).ok(req[:-16], req[-16:])
    bench.send(py_datagram(KEY, b"TILm", session, seq - 1, tick, np.ones(N_REPLY)))  # late: skipped
    bench.send(b"junk")
    bench.send(py_datagram(KEY, b"TILm", session, seq, tick, np.arange(16.0) + 0.5))
    th.join(30.0)
    assert result == [1]
    assert (meas == np.arange(16.0) + 0.5).all()
