"""`til bench`: the figures that say whether the model runs in real time, and how long start-up takes.

- step_ns_median: wall time of `Simulation.advance(n)` over a steady driving stretch of FTP-75 (UDDS
  850-910 s, 40-47 km/h, no stops), divided by the ticks; median over `repeats` consecutive slices.
  One tick is the full model side + CAN link + SimulatedBench for 250 us of simulated time, so
  `tick_budget_fraction` = step_ns / 250 000 is the share of a real-time period it uses.
- ftp75_real_time_factor_median: simulated / wall time of `Simulation(...).run()` over FTP-75 (all
  1874 s unless cycle_s is given), median over `repeats` runs, after the step is compiled.
- jit_compile_s: in a subprocess with a fresh, empty NUMBA_CACHE_DIR, the time to set the Simulation
  up (its start pre-roll compiles the whole inlined step) and run its first `advance(1)`.
- cache_hit / first_tick_cached_s (set-up + first advance): a second subprocess with that same
  NUMBA_CACHE_DIR; `cache_hit` is
  true when `run_paced.stats.cache_hits` is non-empty there.

rt_worker/__init__.py keys NUMBA_CACHE_DIR on a hash of the package's sources unless it is already set;
the subprocesses set it, so they neither use nor disturb the user's cache.
Progress goes to stderr; the figures are returned (the CLI prints them).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

SCENARIO = "ftp75"
STEADY_STRETCH_S = (850.0, 910.0)   # UDDS part of FTP-75: 11.0-13.1 m/s for a whole minute
TICK_S = 250e-6

_PROBE = r"""
import json, os, sys, time
t0 = time.perf_counter()
from rt_worker import scenario, sim
t1 = time.perf_counter()
s = sim.Simulation(scenario.load(sys.argv[1]), duration_s=1.0)
t2 = time.perf_counter()
s.advance(1)
t3 = time.perf_counter()
from rt_worker.worker import paced
st = paced.run_paced.stats
print(json.dumps({"import_s": t1 - t0, "setup_s": t2 - t1, "first_advance_s": t3 - t2,
                  "cache_hits": sum(st.cache_hits.values()), "cache_misses": sum(st.cache_misses.values()),
                  "numba_cache_dir": os.environ.get("NUMBA_CACHE_DIR")}))
"""


def _log(msg: str) -> None:
    print(f"[til bench] {msg}", file=sys.stderr, flush=True)


def _probe(cache_dir: str) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", _PROBE, SCENARIO], env=env, capture_output=True, text=True,
                         stdin=subprocess.DEVNULL, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark probe failed (exit {out.returncode}):\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict:
    import numba
    import numpy

    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu": _cpu_model(), "cores": os.cpu_count(), "cores_usable": usable,
            "platform": platform.platform(), "python": platform.python_version(),
            "numba": numba.__version__, "numpy": numpy.__version__}


def _step_cost(repeats: int) -> list[float]:
    """ns per tick over `repeats` consecutive slices of the steady stretch (one Simulation)."""
    from rt_worker import scenario, sim

    t_start, t_end = STEADY_STRETCH_S
    t0 = time.perf_counter()
    s = sim.Simulation(scenario.load(SCENARIO), duration_s=t_end)   # its start pre-roll compiles or loads the cache
    s.advance(1)
    _log(f"step ready in {time.perf_counter() - t0:.1f} s; driving to {t_start:.0f} s")
    chunk = int(round(20.0 / sim.DT))
    while s.tick < int(round(t_start / sim.DT)):
        s.advance(min(chunk, int(round(t_start / sim.DT)) - s.tick))
    n = int(round((t_end - t_start) / sim.DT)) // repeats
    costs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        s.advance(n)
        costs.append((time.perf_counter() - t0) / n * 1e9)
    return costs


def run_benchmark(cycle_s: float | None = None, repeats: int = 3) -> dict:
    from rt_worker import scenario, sim

    repeats = max(1, int(repeats))
    _log(f"step cost over FTP-75 {STEADY_STRETCH_S[0]:.0f}-{STEADY_STRETCH_S[1]:.0f} s, {repeats} slices")
    costs = _step_cost(repeats)
    step_ns = statistics.median(costs)
    _log(f"  {step_ns:.0f} ns/tick")

    rtf, sim_t = [], None
    for i in range(repeats):
        _log(f"FTP-75 run {i + 1}/{repeats}" + (f" ({cycle_s:g} s)" if cycle_s else ""))
        summary = sim.Simulation(scenario.load(SCENARIO), duration_s=cycle_s).run().summary
        rtf.append(summary["real_time_factor"])
        sim_t = summary["sim_time_s"]
        _log(f"  {sim_t:.0f} s simulated in {summary['wall_time_s']:.1f} s ({rtf[-1]:.1f}x real time)")

    with tempfile.TemporaryDirectory(prefix="til-bench-numba-") as cache_dir:
        _log("JIT compile in a subprocess with an empty numba cache (about a minute)")
        fresh = _probe(cache_dir)
        _log(f"  set-up + first advance(1): {fresh['setup_s'] + fresh['first_advance_s']:.1f} s")
        _log("second subprocess on that cache")
        cached = _probe(cache_dir)
        _log(f"  set-up + first advance(1): {cached['setup_s'] + cached['first_advance_s']:.2f} s, "
             f"cache hits {cached['cache_hits']}")

    return {
        "step_ns_median": round(step_ns, 1),
        "step_ns_runs": [round(c, 1) for c in costs],
        "tick_budget_fraction": round(step_ns / (TICK_S * 1e9), 4),
        "steady_stretch_s": list(STEADY_STRETCH_S),
        "ftp75_real_time_factor_median": round(statistics.median(rtf), 2),
        "ftp75_real_time_factor_runs": [round(r, 2) for r in rtf],
        "ftp75_sim_time_s": sim_t,
        "jit_compile_s": round(fresh["setup_s"] + fresh["first_advance_s"], 2),
        "jit_setup_s": round(fresh["setup_s"], 2),
        "cache_hit": cached["cache_hits"] > 0,
        "first_tick_cached_s": round(cached["setup_s"] + cached["first_advance_s"], 3),
        "repeats": repeats,
        **machine_info(),
    }
