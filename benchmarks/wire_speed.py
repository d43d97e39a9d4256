"""The compiled bench-link datagram work (rt_worker/worker/wire.py): ns per call, median over repeats.

  exchange   pack_request (11 setpoints, tagged: HMAC over 112 bytes) + parse_reply (tag check over 152 bytes,
             16 values out): what one tick's exchange costs apart from the two system calls
  tag_into   one truncated HMAC-SHA256 of a 112-byte body (a tick's)
  Mac.tag    the Python reference (bench_auth.Mac, hashlib) on the same body, for comparison

Each figure: a compiled loop of --calls calls, timed --repeats times; the median of the per-call means.

    PYTHONPATH=. .venv/bin/python benchmarks/wire_speed.py [--calls N] [--repeats R]
"""

from __future__ import annotations

import argparse
import statistics
import time
import timeit

import numpy as np
from numba import njit

from rt_worker.worker import wire
from rt_worker.worker.bench_auth import Mac


@njit(nogil=True)
def _exchange_loop(count, out, inb, n_in, setp, meas, st, sc):
    acc = 0
    for i in range(count):
        acc += wire.pack_request(out, False, np.uint64(7), 1, i, setp, st, sc)
        acc += wire.parse_reply(inb, n_in, np.uint64(7), 1, meas, st, sc)
    return acc


@njit(nogil=True)
def _tag_loop(count, buf, st, sc):
    acc = 0
    for _ in range(count):
        acc += wire.tag_into(st, buf, 112, 112, sc)
    return acc


def _median_ns(fn, calls, repeats):
    fn(1)  # compiled (or loaded from the cache) before timing
    return statistics.median(t / calls * 1e9 for t in timeit.repeat(lambda: fn(calls), number=1, repeat=repeats))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20_000)
    ap.add_argument("--repeats", type=int, default=15)
    a = ap.parse_args()
    key = bytes(range(32))
    st, sc = wire.mac_state(key), wire.make_scratch()
    out, inb = np.zeros(wire.datagram_size(11), np.uint8), np.zeros(wire.datagram_size(16) + 64, np.uint8)
    setp, meas = np.linspace(-1.0, 1.0, 11), np.zeros(16)
    n_in = wire.pack_reply(inb, np.uint64(7), 1, 0, np.arange(16.0), st, sc)
    assert wire.parse_reply(inb, n_in, np.uint64(7), 1, meas, st, sc) == wire.OK
    body = np.frombuffer(bytes(range(112)), np.uint8).copy()
    buf = np.zeros(128, np.uint8)
    buf[:112] = body
    t0 = time.perf_counter()
    ex = _median_ns(lambda c: _exchange_loop(c, out, inb, n_in, setp, meas, st, sc), a.calls, a.repeats)
    tag = _median_ns(lambda c: _tag_loop(c, buf, st, sc), a.calls, a.repeats)
    mac, mbody = Mac(key), bytes(body)
    py = statistics.median(t / a.calls * 1e9 for t in timeit.repeat(lambda: mac.tag(mbody), number=a.calls,
                                                                      repeat=a.repeats))
    print(f"pack_request+parse_reply  {ex:8.0f} ns")
    print(f"tag_into (112-byte body)  {tag:8.0f} ns")
    print(f"Mac.tag (Python, same)    {py:8.0f} ns")
    print(f"({a.repeats} repeats of {a.calls} calls, {time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
