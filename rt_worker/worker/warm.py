"""`til warm`: compile every numba entry point the product runs, once, before anyone waits on it.

A new user's first real-time run used to wait over a minute on the worker's compile, and the first batch run
as long again on its own, with no word on screen. `til warm` (run by `make run` before the console opens, and
by the Dockerfile at build time) goes through each entry point the way the product calls it, with a progress
line per entry point on stderr; numba's on-disk cache (rt_worker/__init__.py keys its folder on the sources)
then serves every later process: `til sim`, calibration batches, the worker the backend starts, the bench
server. A second `til warm` only loads the cache (about a second) and says so.

Entry points (each runs the product's own set-up code, on scratch state, nothing is kept):
- sim: `sim.Simulation` (its start pre-roll runs `sim.run_ticks`, the whole inlined step) and its summary,
  for the FTP-75 scenario and for a pedal profile (calibration's warm-up scenario);
- worker: `WorkerRun._warm` on the realtime clock (the compiled real-time loop, the tick halves, the safe stop);
- bench server: its compiled tick loop (worker/bench_serve.py `serve_ticks`), as an init sets it up.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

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

    # the realtime clock's _warm: the compiled real-time loop (worker/paced.py) and the tick halves the other
    # clocks and benches step in Python; the batch clock's run_ticks is the sim entry point's
    WorkerRun(scenario.load(SCENARIO), clock="realtime", bench="inprocess", duration_s=1.0).close()


def _bench_server() -> None:
    from rt_worker import scenario, sim
    from rt_worker.worker import udp_bench
    from rt_worker.worker.bench_auth import KEY_BYTES
    from rt_worker.worker.can_bus import BusConfig

    # an ephemeral port and a throw-away key: the run loop is set up (and compiled) as an init would, then dropped
    server = udp_bench.BenchServer(("127.0.0.1", 0), os.urandom(KEY_BYTES), BusConfig("udp_multicast"))
    try:
        s = sim.Simulation(scenario.load(SCENARIO), duration_s=1.0)
        server.tcu = udp_bench.CanNode("TCU", server.can)
        server.row = s.row.copy()
        server._loop = udp_bench._RunLoop(server, s, 0, ("127.0.0.1", 1))
    finally:
        server._drop()
        server.sock.close()


def _sim_dispatchers() -> list:
    from rt_worker import sim

    return [sim.run_ticks]


def _worker_dispatchers() -> list:
    from rt_worker import safety
    from rt_worker.worker import paced, ticks

    return [ticks.tick_model, ticks.bench_tick, ticks.tick_finish, paced.run_paced, safety.begin]


def _bench_server_dispatchers() -> list:
    from rt_worker.worker import bench_serve

    return [bench_serve.serve_ticks]


ENTRY_POINTS = (
    EntryPoint("sim", "til sim, batch runs, calibration (sim.run_ticks)", _sim, _sim_dispatchers),
    EntryPoint("worker", "the real-time worker's loop and ticks (worker/paced.py, ticks.py)", _worker,
               _worker_dispatchers),
    EntryPoint("bench-server", "the UDP bench server's tick loop (worker/bench_serve.py)", _bench_server,
               _bench_server_dispatchers),
)


def _cache_counts(dispatchers) -> tuple[int, int]:
    hits = sum(sum(d.stats.cache_hits.values()) for d in dispatchers)
    misses = sum(sum(d.stats.cache_misses.values()) for d in dispatchers)
    return hits, misses


class _CompileCounter:
    """Counts numba's compiles (a function's compile counts the njit functions it compiles inside it too); a
    function loaded from the cache is no compile."""

    def __init__(self):
        from numba.core import event

        counter = self

        class Listener(event.Listener):
            def on_start(self, ev):
                pass

            def on_end(self, ev):
                counter.compiles += 1

        self.compiles = 0
        self._listener = Listener()
        event.register("numba:compile", self._listener)

    def close(self) -> None:
        from numba.core import event

        event.unregister("numba:compile", self._listener)


def warm(log: Callable[[str], None] | None = None) -> list[dict]:
    """Run every entry point; returns one dict per entry point: name, seconds, compiles (numba functions compiled,
    0 when all came from the cache), cache_hits and cache_misses of its first-hand dispatchers."""
    log = log or (lambda line: print(line, file=sys.stderr, flush=True))
    log(f"til warm: numba cache {os.environ.get('NUMBA_CACHE_DIR')}")
    counter = _CompileCounter()
    results = []
    try:
        for i, ep in enumerate(ENTRY_POINTS, 1):
            tag = f"til warm: [{i}/{len(ENTRY_POINTS)}] {ep.name}"
            log(f"{tag}: {ep.what} ...")
            n0, t0 = counter.compiles, time.perf_counter()
            ep.run()
            seconds = time.perf_counter() - t0
            compiles = counter.compiles - n0
            hits, misses = _cache_counts(ep.dispatchers())
            how = f"compiled {compiles} numba functions" if compiles else "loaded from the cache"
            log(f"{tag}: {how} in {seconds:.1f} s")
            results.append({"name": ep.name, "seconds": round(seconds, 2), "compiles": compiles,
                            "cache_hits": hits, "cache_misses": misses})
    finally:
        counter.close()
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
