"""`til calibrate bench`: wall time of a full torque-cut calibration (five upshifts x the five pedal
breakpoints, the default search) on 1 and 2 local workers and through a Dask LocalCluster of 2 worker
processes, and what Dask adds per task:

    calibration_overhead_per_task_s  (Dask wall - 2-worker pool wall) / cases, the same calibration
    micro_per_task_s_*               wall per tiny task (`echo`) on a warm engine of 2 workers (pool started
                                     and numba loaded before timing), micro_overhead_per_task_s their difference

Wall times include starting the pool (spawning, loading the numba cache in every worker). Nothing is
written: the tables are compared in memory (all engines must give the same one).
"""

from __future__ import annotations

import os
import time

from rt_worker.calibration import batch


def echo(x):
    return x


def _micro(n: int, **engine) -> float:
    """Seconds per tiny task on a warm engine (executor= or cluster= a Client)."""
    batch.run_tasks(echo, list(range(4)), **engine)     # warm: workers started, numba loaded
    t0 = time.perf_counter()
    batch.run_tasks(echo, list(range(n)), **engine)
    return (time.perf_counter() - t0) / n


def run_benchmark(workers=(1, 2), dask: bool = True, micro_tasks: int = 200) -> dict:
    from rt_worker.calibration.torque_cut import calibrate

    out: dict = {"machine_cpus": os.cpu_count(), "load_average_start": [round(x, 2) for x in os.getloadavg()],
                 "note": "wall times on a machine that may be shared with other work"}
    tables = {}
    walls = {}
    for w in workers:
        t0 = time.perf_counter()
        r = calibrate(workers=w)
        walls[f"local:{w}"] = time.perf_counter() - t0
        tables[f"local:{w}"] = r["table"]
        out[f"calibration_wall_s_local_{w}"] = round(walls[f"local:{w}"], 2)
    n_cases = len(r["cases"])
    out["cases"] = n_cases
    out["evaluations"] = sum(c["evaluations"] + 3 for c in r["cases"])
    if dask:
        from distributed import LocalCluster

        t0 = time.perf_counter()
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
            out["dask_cluster_start_s"] = round(time.perf_counter() - t0, 2)
            t0 = time.perf_counter()
            rd = calibrate(cluster=cluster)
            walls["dask:2"] = time.perf_counter() - t0
            tables["dask:2"] = rd["table"]
            out["calibration_wall_s_dask_2"] = round(walls["dask:2"], 2)
            if "local:2" in walls:
                out["calibration_overhead_per_task_s"] = round((walls["dask:2"] - walls["local:2"]) / n_cases, 4)
            if micro_tasks:
                out["micro_tasks"] = micro_tasks
                from distributed import Client

                with Client(cluster, set_as_default=False) as client:
                    out["micro_per_task_s_dask_2"] = round(_micro(micro_tasks, cluster=client), 5)
    if micro_tasks:
        pool = batch.local_pool(2)
        try:
            out["micro_per_task_s_local_2"] = round(_micro(micro_tasks, executor=pool), 5)
        finally:
            pool.shutdown()
        if "micro_per_task_s_dask_2" in out:
            out["micro_overhead_per_task_s"] = round(out["micro_per_task_s_dask_2"]
                                                     - out["micro_per_task_s_local_2"], 5)
    first = next(iter(tables.values()))
    out["tables_identical"] = all(t == first for t in tables.values())
    out["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    return out
