"""`til warm`: compile every numba entry point the product runs, once, before anyone waits on it.

A new user's first real-time run used to wait over a minute on the worker's compile, and the first batch run
as long again on its own, with no word on screen. `til warm` (run by `make run` before the console opens, and
by the Dockerfile at build time) goes through each entry point the way the product calls it, with a progress
line per entry point on stderr; numba's on-disk cache (rt_worker/__init__.py keys its folder on the sources)
then serves every later process: `til sim`, calibration batches, the worker the backend starts, the bench
server. A second `til warm` only loads the cache (about a second) and says so.

With two cores or more, the bench's side of the tick (the plant, the worker's wire exchange, the bench server's
loop: `_bench_side`) compiles in a second process while this one compiles the model's side: numba writes each
function's cache entry as it is done, and a compile here that reaches a function the other process has finished
loads it instead of compiling it again (on this 2-core machine the cold `til warm` drops from ~46 s to ~33 s; with
rt_worker/jit.py's single optimisation pipeline, ~28 s).

Entry points (each runs the product's own set-up code, on scratch state, nothing is kept):
- sim: `sim.Simulation` (its start pre-roll runs worker/paced.py's `run_paced` unpaced: the one compiled loop,
  the whole inlined step) and its summary,
  for the FTP-75 scenario and for a pedal profile (calibration's warm-up scenario);
- worker: `WorkerRun._warm` on the realtime clock (the compiled real-time loop, the safe stop);
- bench server: its compiled tick loop (worker/bench_serve.py `serve_ticks`), as an init sets it up.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rt_worker.worker.loading import CompileWatch

SCENARIO = "ftp75"


@dataclass(frozen=True)
class EntryPoint:
    name: str
    what: str
    run: Callable[[], None]
    dispatchers: Callable[[], list]  # the numba dispatchers it calls first-hand, for the cache statistics


def _sim() -> None:
    from rt_worker import scenario, sim
    from rt_worker.calibration import batch

    sim.Simulation(scenario.load(SCENARIO), duration_s=1.0).run()
    batch.warm_up()  # calibration's own warm-up: a pedal-profile scenario, as each pool process loads it


def _worker() -> None:
    from rt_worker import scenario
    from rt_worker.worker.runner import WorkerRun

    # the realtime clock's _warm: the compiled real-time loop (worker/paced.py); the other clocks and benches run
    # the same run_paced unpaced (whole ticks, or the parts of one), compiled by the sim entry point
    WorkerRun(scenario.load(SCENARIO), clock="realtime", bench="inprocess", duration_s=1.0).close()


def _bench_server() -> None:
    from rt_worker import scenario, sim
    from rt_worker.worker import udp_bench
    from rt_worker.worker.bench_auth import KEY_BYTES
    from rt_worker.worker.can_bus import BusConfig

    # an ephemeral port and a throw-away key: the run loop is set up (and compiled) as an init would, then dropped
    server = udp_bench.BenchServer(("127.0.0.1", 0), os.urandom(KEY_BYTES), BusConfig("udp_multicast"))
    try:
        s = sim.Simulation(scenario.load(SCENARIO), duration_s=1.0, settle=False)   # compiled on, never run
        server.tcu = udp_bench.CanNode("TCU", server.can)
        server.row = s.row.copy()
        server._loop = udp_bench._RunLoop(server, s, 0, ("127.0.0.1", 1))
    finally:
        server._drop()
        server.sock.close()


def _bench_side() -> None:
    """The bench's side of the compile, for a second process: the plant step first (sim.bench_step: run_paced and
    the bench server inline it), then the worker's UDP exchange (paced._exchange: run_paced inlines it), then the
    bench server's loop. Prints the number of numba compiles it did."""
    import numpy as np
    from numba import typeof

    from rt_worker import scenario, sim
    from rt_worker.worker import paced

    counter = CompileWatch()
    s = sim.Simulation(scenario.load(SCENARIO), duration_s=1.0, settle=False)

    def sig(*args):
        return tuple(typeof(a) for a in args)

    sim.bench_step.compile(sig(s.params.bench, s.ps, s.buf, s.row))
    paced._exchange.compile(sig(*paced.make_link(), s.buf, s.row, 0, np.zeros(2, dtype=np.int64)))
    _bench_server()
    print(json.dumps({"compiles": counter.compiles}))


class _BenchSide:
    """_bench_side in a child process (the same interpreter and numba cache folder)."""

    def __init__(self):
        root = str(Path(__file__).resolve().parents[2])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))}
        self.t0 = time.perf_counter()
        self.proc = subprocess.Popen([sys.executable, "-c", "from rt_worker.worker import warm; warm._bench_side()"],
                                     env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def wait(self) -> tuple[int | None, float, str]:
        """(its compiles, or None when it failed; its seconds; its stderr)"""
        out, err = self.proc.communicate()
        seconds = time.perf_counter() - self.t0
        if self.proc.returncode != 0:
            return None, seconds, err
        return json.loads(out.strip().splitlines()[-1])["compiles"], seconds, err


def _sim_dispatchers() -> list:
    from rt_worker.worker import paced

    return [paced.run_paced]


def _worker_dispatchers() -> list:
    from rt_worker import safety
    from rt_worker.worker import paced

    return [paced.run_paced, safety.begin]   # (run_paced: the sim entry point compiled it; _warm calls it paced)


def _bench_server_dispatchers() -> list:
    from rt_worker.worker import bench_serve

    return [bench_serve.serve_ticks]


ENTRY_POINTS = (
    EntryPoint("sim", "the compiled loop (worker/paced.py) for til sim, batch runs, calibration", _sim,
               _sim_dispatchers),
    EntryPoint("worker", "the real-time worker's compiled loop (worker/paced.py)", _worker,
               _worker_dispatchers),
    EntryPoint("bench-server", "the UDP bench server's tick loop (worker/bench_serve.py)", _bench_server,
               _bench_server_dispatchers),
)


def _cache_counts(dispatchers) -> tuple[int, int]:
    hits = sum(sum(d.stats.cache_hits.values()) for d in dispatchers)
    misses = sum(sum(d.stats.cache_misses.values()) for d in dispatchers)
    return hits, misses


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def warm(log: Callable[[str], None] | None = None, parallel: bool | None = None) -> list[dict]:
    """Run every entry point; returns one dict per entry point: name, seconds, compiles (numba functions compiled,
    0 when all came from the cache), cache_hits and cache_misses of its first-hand dispatchers in this process,
    compiled_in ("here", or "second process": this process then loads what it compiled). parallel (default:
    two cores or more): the bench side in a second process meanwhile (module doc); the bench-server entry then
    waits for it and reports its compiles and seconds."""
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    log(f"til warm: numba cache {os.environ.get('NUMBA_CACHE_DIR')}")
    if parallel is None:
        parallel = _cores() >= 2
    side = _BenchSide() if parallel else None
    if side:
        log("til warm: the bench side (plant, wire exchange, bench server) compiles beside it, in a second process")
    counter = CompileWatch()
    results = []
    try:
        for i, ep in enumerate(ENTRY_POINTS, 1):
            tag = f"til warm: [{i}/{len(ENTRY_POINTS)}] {ep.name}"
            log(f"{tag}: {ep.what} ...")
            n0, t0 = counter.compiles, time.perf_counter()
            side_compiles, where = 0, "here"
            if ep.name == "bench-server" and side:
                side_compiles, side_s, err = side.wait()
                side = None
                if side_compiles is None:   # the second process failed: compile it here, and say why
                    log(f"{tag}: the second process failed ({err.strip().splitlines()[-1:] or '?'}); compiling here")
                    side_compiles = 0
                else:
                    where = "second process"
                    log(f"til warm: the second process compiled {side_compiles} numba functions in {side_s:.1f} s")
            ep.run()
            seconds = time.perf_counter() - t0
            compiles = counter.compiles - n0 + side_compiles
            hits, misses = _cache_counts(ep.dispatchers())
            how = f"compiled {compiles} numba functions" if compiles else "loaded from the cache"
            log(f"{tag}: {how} in {seconds:.1f} s")
            results.append({"name": ep.name, "seconds": round(seconds, 2), "compiles": compiles,
                            "cache_hits": hits, "cache_misses": misses, "compiled_in": where})
    finally:
        counter.close()
        if side:   # (an entry point before it failed)
            side.proc.kill()
            side.proc.wait()
    total = sum(r["seconds"] for r in results)
    log(f"til warm: done in {total:.1f} s; later runs load the cache")
    return results


def cmd_warm(args) -> int:
    results = warm()
    if args.json:
        print(json.dumps(results, indent=2))
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("warm", help="compile every numba entry point (sim, worker, bench server) into the cache, "
                                    "with a line per entry point; `make run` does it before the console opens")
    s.add_argument("--json", action="store_true", help="print each entry point's seconds, compiles and cache hits")
    s.set_defaults(func=cmd_warm)
