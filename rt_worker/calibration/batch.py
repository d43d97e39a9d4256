"""Batch execution of many simulation tasks (calibration cases, parameter sweeps, DoE): one function mapped
over a list of JSON-able payloads, results in payload order.

Engines:
    local  concurrent.futures.ProcessPoolExecutor with N worker processes (spawned, so a threaded caller such
           as the backend is safe); each worker loads the numba code ONCE, in the pool initializer
           (`warm_up`: one tiny simulation), not per task
    dask   a Dask distributed cluster: `cluster` is a scheduler address ("tcp://HOST:PORT"), a Cluster
           (anything with .scheduler_address, e.g. distributed.LocalCluster) or a distributed.Client; the
           workers are warmed up the same way by a worker plugin (also for workers that join later). The
           workers must import this package (same code on every worker host).

progress(done, total) is called in the caller's thread after every finished task; cancel (a threading.Event
or any callable returning True to stop) is checked after every finished task and while waiting: on cancel
the tasks not started are dropped, the running ones are left to finish in the background, and `Cancelled`
is raised (a cancelled batch never returns results, even when its last task had just finished). A
failing task cancels the rest and re-raises its exception. Functions must be importable module-level
functions (they are pickled by reference).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any

POLL_S = 0.1
_WARM = False


class Cancelled(Exception):
    """The batch was cancelled before every task had run."""


def warm_up() -> float:
    """Load (or, after a numba-file change, compile) the simulation's numba code in this process: one tiny run.
    Returns the seconds it took (0 when this process was already warm)."""
    global _WARM
    if _WARM:
        return 0.0
    t0 = time.perf_counter()
    from rt_worker import scenario, sim

    sc = scenario.parse({"name": "warm-up", "profile": {"pedal": [[0.0, 0.0], [1.0, 0.0]]}, "duration_s": 0.01,
                         "initial": {"speed_kmh": 0.0, "gear": 1}})
    sim.simulate(sc)
    _WARM = True
    return time.perf_counter() - t0


def _init_worker() -> None:
    # one numba thread per process: the pool is the parallelism
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    warm_up()


def stderr_progress(done: int, total: int) -> None:
    """A one-line progress bar on stderr, only when stderr is a terminal."""
    if not sys.stderr.isatty():
        return
    width = 30
    k = int(width * done / total) if total else width
    sys.stderr.write(f"\r  [{'#' * k}{'.' * (width - k)}] {done}/{total}")
    if done >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def _cancelled(cancel) -> bool:
    if cancel is None:
        return False
    is_set = getattr(cancel, "is_set", None)
    return bool(is_set() if is_set is not None else cancel())


def engine_name(workers: int | None = None, cluster=None) -> str:
    if cluster is not None:
        addr = cluster if isinstance(cluster, str) else getattr(cluster, "scheduler_address", None)
        if addr is None and hasattr(cluster, "scheduler"):
            addr = getattr(cluster.scheduler, "address", None)
        return f"dask:{addr or 'client'}"
    return f"local:{default_workers(workers)}"


def default_workers(workers: int | None) -> int:
    if workers is None:
        return max(1, os.cpu_count() or 1)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    return workers


def local_pool(workers: int | None = None) -> cf.ProcessPoolExecutor:
    """A warm-able local pool to reuse over several run_tasks calls (executor=...); the caller shuts it down."""
    return cf.ProcessPoolExecutor(max_workers=default_workers(workers), mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_init_worker)


def run_tasks(fn: Callable[[Any], Any], payloads: Sequence[Any], *, workers: int | None = None, cluster=None,
              executor: cf.Executor | None = None, progress: Callable[[int, int], None] | None = None,
              cancel=None) -> list:
    """fn(payload) for every payload, through a new local pool (workers, default os.cpu_count()), an
    executor the caller owns (e.g. `local_pool()`, kept warm between batches), or the Dask cluster given;
    returns the results in payload order."""
    payloads = list(payloads)
    if _cancelled(cancel):
        raise Cancelled("cancelled before the first task")
    if not payloads:
        return []
    if cluster is not None:
        return _run_dask(fn, payloads, cluster, progress, cancel)
    if executor is not None:
        return _run_local(fn, payloads, executor, False, progress, cancel)
    n = default_workers(workers)
    return _run_local(fn, payloads, local_pool(min(n, len(payloads))), True, progress, cancel)


def _run_local(fn, payloads, ex, owned, progress, cancel) -> list:
    n = len(payloads)
    results: list = [None] * n
    clean = False
    futs: dict = {}
    try:
        futs = {ex.submit(fn, p): i for i, p in enumerate(payloads)}
        pending = set(futs)
        done_count = 0
        while pending:
            if _cancelled(cancel):
                raise Cancelled(f"cancelled after {done_count} of {n} tasks")
            done, pending = cf.wait(pending, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
            for f in sorted(done, key=futs.__getitem__):
                results[futs[f]] = f.result()   # re-raises a task's exception
                done_count += 1
                if progress:
                    progress(done_count, n)
                if _cancelled(cancel):
                    raise Cancelled(f"cancelled after {done_count} of {n} tasks")
        clean = True
        return results
    finally:
        # on error or cancel: drop what has not started, do not wait for what runs
        if not clean:
            for f in futs:
                f.cancel()
        if owned:
            ex.shutdown(wait=clean, cancel_futures=not clean)


def _warm_plugin():
    from distributed.diagnostics.plugin import WorkerPlugin

    class TilWarmUp(WorkerPlugin):
        name = "til-warm-up"

        def setup(self, worker):
            from rt_worker.calibration.batch import _init_worker

            _init_worker()

    return TilWarmUp()


def dask_client(cluster):
    """(client, owned): a distributed.Client for an address, a Cluster or a Client, the warm-up plugin set."""
    from distributed import Client

    if isinstance(cluster, Client):
        client, owned = cluster, False
    else:
        client, owned = Client(cluster if isinstance(cluster, str) else cluster.scheduler_address,
                               set_as_default=False), True
    try:
        client.register_plugin(_warm_plugin())
    except Exception:
        if owned:
            client.close()
        raise
    return client, owned


def _run_dask(fn, payloads, cluster, progress, cancel) -> list:
    n = len(payloads)
    results: list = [None] * n
    client, owned = dask_client(cluster)
    tag = uuid.uuid4().hex[:8]
    futs = []
    try:
        name = getattr(fn, "__name__", "task")
        futs = [client.submit(fn, p, key=f"til-{name}-{tag}-{i}", pure=False) for i, p in enumerate(payloads)]
        pending = list(range(n))
        while pending:
            if _cancelled(cancel):
                raise Cancelled(f"cancelled after {n - len(pending)} of {n} tasks")
            done = [i for i in pending if futs[i].done()]
            if not done:
                time.sleep(POLL_S / 4)
                continue
            for i in done:
                results[i] = futs[i].result()   # re-raises a task's exception
                pending.remove(i)
                if progress:
                    progress(n - len(pending), n)
                if _cancelled(cancel):
                    raise Cancelled(f"cancelled after {n - len(pending)} of {n} tasks")
        futs = []
        return results
    finally:
        if futs:
            client.cancel(futs)
        if owned:
            client.close()
