"""The lateness histogram and the pacing helper."""

import time

import pytest

from rt_worker.worker.clock import PERIOD_NS, Lateness, busy_wait_until


def test_quantiles_overruns_and_stalls_from_known_lateness():
    lat = Lateness()
    for k in range(1000):
        lat.add(10_000 if k % 100 else 3_000_000)   # 10 us, and every 100th tick a 3 ms stall
        lat.add_work(40_000)
    s = lat.summary()
    assert s["ticks"] == 1000 and s["p50_us"] == 10.0 and s["p99_us"] == 10.0
    assert s["p999_us"] == pytest.approx(3000.0)       # coarse bins above 2 ms: 100 us resolution
    assert s["max_us"] == 3000.0 and s["overruns"] == 10 and s["stalls_over_1ms"] == 10
    assert s["work_p50_us"] == 40.0 and s["work_max_us"] == 40.0


def test_one_long_pause_is_one_stall_however_many_ticks_it_makes_late():
    lat = Lateness()
    for late_us in (5, 50_000, 49_750, 49_500, 2_000, 5, 5):
        lat.add(late_us * 1000)
    assert lat.stalls == 1 and lat.overruns == 4 and lat.max_ns == 50_000_000


def test_busy_wait_returns_at_or_after_the_deadline():
    deadline = time.perf_counter_ns() + PERIOD_NS
    assert busy_wait_until(deadline) >= deadline
