"""Pacing and the lateness histogram of the real-time loop.

Busy-waiting on perf_counter_ns: on these VMs a sleep wakes tens to hundreds of microseconds late, a spin
on a pinned core keeps the tail near 30 us. The schedule is absolute (deadline k = start + k * period), so
a late tick does not shift the ones after it; ticks after a stall run back to back until caught up.
Lateness = how long after its deadline a tick started. The histogram has 1 us bins up to 20 ms and keeps
the exact maximum; recording a tick is two integer operations and allocates nothing.
"""

from __future__ import annotations

import gc
import os
import time

import numpy as np

PERIOD_NS = 250_000
N_BINS = 20_000


class Lateness:
    def __init__(self, period_ns: int = PERIOD_NS):
        self.period_ns = period_ns
        self.bins = np.zeros(N_BINS + 1, dtype=np.int64)  # last bin: beyond 20 ms
        self.ticks = 0
        self.max_ns = 0
        self.overruns = 0

    def add(self, late_ns: int) -> None:
        self.bins[min(late_ns // 1000, N_BINS)] += 1
        self.ticks += 1
        if late_ns > self.max_ns:
            self.max_ns = late_ns
        if late_ns > self.period_ns:
            self.overruns += 1

    def quantile_us(self, q: float) -> float | None:
        if self.ticks == 0:
            return None
        k = int(np.searchsorted(np.cumsum(self.bins), q * self.ticks, side="left"))
        return float(k)  # bin k holds [k, k+1) us: report its lower edge

    def summary(self) -> dict:
        return {"ticks": self.ticks, "p50_us": self.quantile_us(0.5), "p99_us": self.quantile_us(0.99),
                "p999_us": self.quantile_us(0.999), "max_us": self.max_ns / 1000.0, "overruns": self.overruns,
                "period_us": self.period_ns / 1000.0}


def busy_wait_until(deadline_ns: int) -> int:
    """Spin until perf_counter_ns() >= deadline_ns; returns the time it did."""
    now = time.perf_counter_ns()
    while now < deadline_ns:
        now = time.perf_counter_ns()
    return now


class RealtimeSetup:
    """Pin to one core, gc off, optionally SCHED_FIFO, for the duration of a run; restores on exit.

    SCHED_FIFO: Linux throttles real-time tasks to 95 % of each second (sched_rt_runtime_us), which stalls a
    spinning loop for ~50 ms every second; so it is off by default and the pinned busy-wait does the work.
    """

    def __init__(self, cpu: int | None = None, fifo: bool = False):
        self.cpu, self.fifo = cpu, fifo
        self.notes: list[str] = []

    def __enter__(self):
        self._affinity = os.sched_getaffinity(0)
        cpu = self.cpu if self.cpu is not None else max(self._affinity)
        try:
            os.sched_setaffinity(0, {cpu})
            self.notes.append(f"pinned to cpu {cpu}")
        except OSError as e:
            self.notes.append(f"could not pin to cpu {cpu}: {e}")
        self._gc = gc.isenabled()
        gc.collect()
        gc.disable()
        self._policy = None
        if self.fifo:
            try:
                self._policy = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
                self.notes.append("SCHED_FIFO 50")
            except (OSError, AttributeError) as e:
                self._policy = None
                self.notes.append(f"SCHED_FIFO refused: {e}")
        return self

    def __exit__(self, *exc):
        if self._policy is not None:
            os.sched_setscheduler(0, self._policy[0], self._policy[1])
        if self._gc:
            gc.enable()
        os.sched_setaffinity(0, self._affinity)
        return False
