"""Pacing and the lateness histogram of the real-time loop.

Busy-waiting on perf_counter_ns: on these VMs a sleep wakes tens to hundreds of microseconds late, a spin
on a pinned core keeps the tail near 30 us. The schedule is absolute (deadline k = start + k * period), so
a late tick does not shift the ones after it; ticks after a stall run back to back until caught up.
Lateness = how long after its deadline a tick started; work = how long the tick's own work took (what the
loop costs, apart from what the machine does to it). The histograms have 1 us bins up to 2 ms, 100 us
bins from there to 200 ms (small enough that a status query or the live timing event stays cheap inside
the loop) and keep the exact maximum; a stall is the start of a run of ticks more than 1 ms late (one
pause of the machine makes many late ticks while the loop catches up). Recording allocates nothing.
"""

from __future__ import annotations

import gc
import os
import time

import numpy as np

PERIOD_NS = 250_000
FINE_NS, FINE_BINS = 2_000_000, 2000      # 1 us bins below 2 ms
COARSE_NS, COARSE_BINS = 100_000, 1980   # 100 us bins from 2 ms to 200 ms
N_BINS = FINE_BINS + COARSE_BINS
STALL_NS = 1_000_000


class Lateness:
    def __init__(self, period_ns: int = PERIOD_NS):
        self.period_ns = period_ns
        self.bins = np.zeros(N_BINS + 1, dtype=np.int64)  # last bin: beyond the range
        self.work_bins = np.zeros(N_BINS + 1, dtype=np.int64)
        self.ticks = 0
        self.max_ns = 0
        self.work_max_ns = 0
        self.overruns = 0
        self.stalls = 0
        self._late_prev = 0

    @staticmethod
    def _bin(ns: int) -> int:
        if ns < FINE_NS:
            return ns // 1000
        return min(FINE_BINS + (ns - FINE_NS) // COARSE_NS, N_BINS)

    def add(self, late_ns: int) -> None:
        self.bins[self._bin(late_ns)] += 1
        self.ticks += 1
        if late_ns > self.max_ns:
            self.max_ns = late_ns
        if late_ns > self.period_ns:
            self.overruns += 1
        if late_ns > STALL_NS >= self._late_prev:
            self.stalls += 1
        self._late_prev = late_ns

    def add_work(self, work_ns: int) -> None:
        self.work_bins[self._bin(work_ns)] += 1
        if work_ns > self.work_max_ns:
            self.work_max_ns = work_ns

    def counters(self) -> np.ndarray:
        """The counters as the compiled loop keeps them (worker/paced.py L_*), bins shared: it records into this
        object's own histograms and `load` takes the counters back."""
        return np.array([self.ticks, self.max_ns, self.overruns, self.stalls, self._late_prev, self.work_max_ns],
                        dtype=np.int64)

    def load(self, lat: np.ndarray) -> None:
        self.ticks, self.max_ns, self.overruns, self.stalls, self._late_prev, self.work_max_ns = (int(x) for x in lat)

    @staticmethod
    def _quantiles_us(bins, qs) -> list[float | None]:
        cum = np.cumsum(bins)
        n = int(cum[-1])
        if n == 0:
            return [None] * len(qs)
        ks = np.searchsorted(cum, np.asarray(qs) * n, side="left")
        # the lower edge of each bin, in us
        return [float(k) if k < FINE_BINS else (FINE_NS + (int(k) - FINE_BINS) * COARSE_NS) / 1000.0 for k in ks]

    def quantile_us(self, q: float) -> float | None:
        return self._quantiles_us(self.bins, (q,))[0]

    def summary(self) -> dict:
        p50, p99, p999 = self._quantiles_us(self.bins, (0.5, 0.99, 0.999))
        w50, w99, w999 = self._quantiles_us(self.work_bins, (0.5, 0.99, 0.999))
        return {"ticks": self.ticks, "p50_us": p50, "p99_us": p99, "p999_us": p999, "max_us": self.max_ns / 1000.0,
                "overruns": self.overruns, "stalls_over_1ms": self.stalls, "period_us": self.period_ns / 1000.0,
                "work_p50_us": w50, "work_p99_us": w99, "work_p999_us": w999, "work_max_us": self.work_max_ns / 1000.0}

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
