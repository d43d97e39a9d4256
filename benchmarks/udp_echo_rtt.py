"""The machine's own UDP round trip between its cores, for the bench link's figures (issue 14).

A Python echo server pinned to core 0 (blocking recvfrom; `fifo`: SCHED_FIFO, as `til bench-server`'s tick thread
runs; `block`: a normal thread) answers a client spinning on core 1 that sends one 128-byte datagram every 250 us,
as the worker's loop does. Prints the round trip's percentiles in us. Whatever this shows, the compiled exchange of
`til worker-bench`'s UDP run cannot beat: run it in the same minutes.

    python benchmarks/udp_echo_rtt.py fifo|block|spin [--n 20000]
"""

import argparse
import os
import socket
import subprocess
import sys
import time

import numpy as np

SERVER = """
import os, socket, sys
mode = sys.argv[1]
os.sched_setaffinity(0, {0})
if mode == "fifo":
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", int(sys.argv[2])))
print("up", flush=True)
b = bytearray(256)
s.setblocking(mode != "spin")
while True:
    try:
        n, a = s.recvfrom_into(b)
    except BlockingIOError:
        continue
    s.sendto(b[:n], a)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("fifo", "block", "spin"))
    ap.add_argument("--n", type=int, default=20000)
    a = ap.parse_args()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    srv = subprocess.Popen([sys.executable, "-c", SERVER, a.mode, str(port)], stdout=subprocess.PIPE, text=True)
    try:
        srv.stdout.readline()
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
        c = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        c.connect(("127.0.0.1", port))
        c.setblocking(False)
        msg, rtt = bytes(128), np.zeros(a.n)
        nxt = time.perf_counter_ns()
        for i in range(a.n):
            while time.perf_counter_ns() < nxt:
                pass
            nxt += 250_000
            t0 = time.perf_counter_ns()
            c.send(msg)
            while True:
                try:
                    c.recv(256)
                    break
                except BlockingIOError:
                    if time.perf_counter_ns() - t0 > 5_000_000:   # counted as 5 ms: lost
                        break
            rtt[i] = (time.perf_counter_ns() - t0) / 1e3
    finally:
        srv.kill()
    p50, p90, p99, p999 = np.percentile(rtt, [50, 90, 99, 99.9])
    print(f"{a.mode}: round trip p50 {p50:.0f} us, p90 {p90:.0f}, p99 {p99:.0f}, p99.9 {p999:.0f}, "
          f"max {rtt.max():.0f}; over 200 us: {int((rtt > 200).sum())} of {a.n}")


if __name__ == "__main__":
    main()
