"""`til worker-bench`: lateness of the real-time loop, FTP-75 with trace publishing and CAN active, for the
in-process and the UDP bench, against a baseline measured in the same run.

- baseline / baseline_after: the compiled loop's own pacing (worker/paced.py) on the same pinned core with no
  work at all, before and after the runs: what the VM itself does to a spinning thread (its stalls are not the
  worker's).
- inprocess / udp: `WorkerRun` on the realtime clock (both in the compiled loop, worker/paced.py), FTP-75 for
  `duration_s`, trace blocks published over ZeroMQ to a draining consumer process, CAN frames on `virtual`
  (in-process) or `udp_multicast` (UDP bench, TCU node in the bench process, which runs on the cores other
  than the loop's). The UDP run tolerates up to max_lost replies in a row (default 4000) so that a VM stall
  shows up as lost replies in the figures instead of ending the run; `--max-lost 8` is the product's rule.
- machine: CPU steal time (from /proc/stat) and load average over each part, so a reader can tell a noisy
  host from a slow loop.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np

from rt_worker import scenario
from rt_worker.benchmark import machine_info
from rt_worker.worker import paced
from rt_worker.worker.can_bus import BusConfig
from rt_worker.worker.clock import PERIOD_NS, Lateness, RealtimeSetup
from rt_worker.worker.ipc import TracePublisher
from rt_worker.worker.runner import WorkerRun

DRAIN = r"""
import sys, zmq
ctx = zmq.Context(); s = ctx.socket(zmq.PULL); s.connect(sys.argv[1]); n = 0
while True:
    s.recv_multipart(); n += 1
"""


def _steal_jiffies() -> tuple[int, int]:
    with open("/proc/stat") as f:
        parts = f.readline().split()[1:]
    vals = [int(v) for v in parts]
    return vals[7] if len(vals) > 7 else 0, sum(vals)


def _machine_part(fn):
    s0, t0 = _steal_jiffies()
    load0 = os.getloadavg()[0]
    out = fn()
    s1, t1 = _steal_jiffies()
    out["machine"] = {"steal_pct": round(100.0 * (s1 - s0) / max(t1 - t0, 1), 2), "loadavg_1min_before": load0,
                      "loadavg_1min_after": os.getloadavg()[0]}
    return out


def baseline(duration_s: float) -> dict:
    """The compiled loop's pacing and recording (worker/paced.py) with no work, on the same pinned core."""
    lat = Lateness()
    counters, ts = lat.counters(), np.zeros(2, dtype=np.int64)
    paced.empty_loop(1, counters.copy(), lat.bins.copy(), ts, PERIOD_NS)   # compiled (or loaded) before it counts
    with RealtimeSetup() as rt:
        paced.empty_loop(int(duration_s * 1e9 / PERIOD_NS), counters, lat.bins, ts, PERIOD_NS)
    lat.load(counters)
    return {"timing": lat.summary(), "setup": rt.notes}


def _port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _off_the_loop_core(pid: int) -> None:
    """A process of the benchmark onto the cores other than the loop's (it pins itself to the highest); its
    threads made later inherit that."""
    cores = os.sched_getaffinity(0)
    if len(cores) > 1:
        os.sched_setaffinity(pid, cores - {max(cores)})


def realtime_run(bench: str, duration_s: float, max_lost: int) -> dict:
    trace_addr = f"tcp://127.0.0.1:{_port()}"
    pub = TracePublisher(trace_addr)
    drain = subprocess.Popen([sys.executable, "-c", DRAIN, trace_addr])
    _off_the_loop_core(drain.pid)   # the consumer stands in for the backend: not on the loop's core either
    server = None
    try:
        kw = {}
        if bench == "udp":
            port, can_port = _port(socket.SOCK_DGRAM), _port(socket.SOCK_DGRAM)
            # the server's bus is its own option; both sides use the default key file (made by the server)
            server = subprocess.Popen([sys.executable, "-m", "rt_worker.cli", "bench-server", "--address",
                                       f"127.0.0.1:{port}", "--can-port", str(can_port)],
                                      stderr=subprocess.PIPE, text=True)
            for line in server.stderr:  # a first start logs the new key before it listens
                if "listening" in line:
                    break
            else:
                raise RuntimeError("til bench-server did not start")
            _off_the_loop_core(server.pid)   # the bench server on the other core(s)
            kw = {"can": BusConfig("udp_multicast", None, {"port": can_port}),
                  "bench_address": ("127.0.0.1", port), "max_lost": max_lost}
        run = WorkerRun(scenario.load("ftp75"), "realtime", bench, duration_s, publisher=pub, **kw)
        time.sleep(0.5)  # the consumer connects
        try:
            s = run.run()
        finally:
            run.close()
    finally:
        drain.kill()
        if server is not None:
            server.kill()
        pub.close()
    t = s["timing"]
    t["overruns_per_10k_ticks"] = round(1e4 * t["overruns"] / max(t["ticks"], 1), 2)
    return {"state": s["state"], "timing": t, "can": s["can"], "ipc": s.get("ipc"), "bench_link": s.get("bench_link"),
            "setup": s["realtime_setup"], "sim_time_s": s["sim_time_s"]}


def run_benchmark(duration_s: float = 60.0, baseline_s: float = 20.0, max_lost: int = 4000) -> dict:
    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    log(f"baseline: {baseline_s:.0f} s of pacing with no work")
    out = {"baseline": _machine_part(lambda: baseline(baseline_s))}
    for bench in ("inprocess", "udp"):
        log(f"{bench}: FTP-75, {duration_s:.0f} s real time, trace published, CAN active")
        out[bench] = _machine_part(lambda b=bench: realtime_run(b, duration_s, max_lost))
    log(f"baseline after: {baseline_s:.0f} s")
    out["baseline_after"] = _machine_part(lambda: baseline(baseline_s))
    out["machine"] = machine_info()
    out["command"] = f"til worker-bench --duration {duration_s:g} --baseline {baseline_s:g} --max-lost {max_lost}"
    return out
