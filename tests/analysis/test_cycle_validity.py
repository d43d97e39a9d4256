"""EPA drive-trace tolerance (40 CFR 86.115-78(b)) in rt_worker.analysis.cycle_validity."""

import time

import numpy as np
import pytest

from rt_worker.analysis.cycle_validity import check_trace
from rt_worker.cycles import load_cycle

MPH = 0.44704


@pytest.fixture(scope="module")
def ftp():
    c = load_cycle("ftp75")
    t = np.arange(0.0, c.duration_s + 1e-9, 0.01)  # 100 Hz trace, as the worker records
    return c, t


def cruise(t_end=60.0, v=20.0):
    """A schedule that holds v from 10 s to t_end - 10 s, with 10 s ramps."""
    return np.array([0.0, 10.0, t_end - 10.0, t_end]), np.array([0.0, v, v, 0.0])


def test_schedule_itself_is_valid(ftp):
    c, t = ftp
    t0 = time.perf_counter()
    r = check_trace(c.time_s, c.speed_mps, t, c.speed_at(t))
    assert time.perf_counter() - t0 < 2.0  # vectorised: 187 k samples
    assert r.violations == [] and r.violation_time_s == 0.0
    assert r.max_speed_error_kmh < 1e-9 and r.rmsse_kmh < 1e-9
    d = r.to_dict()
    assert set(d) == {"violations", "violation_time_s", "max_speed_error_kmh", "rmsse_kmh", "violation_list"}
    assert d["violations"] == 0 and isinstance(d["violations"], int)


def test_trace_shifted_0_9_s_is_valid(ftp):
    c, t = ftp
    r = check_trace(c.time_s, c.speed_mps, t, c.speed_at(np.maximum(t - 0.9, 0.0)))
    assert r.violations == []
    assert r.max_speed_error_kmh > 3.0  # it is far off pointwise, only the window makes it pass


def test_trace_lagging_2_s_is_not_valid(ftp):
    # 1 s beyond the window at the FTP's 3.3 mph/s peak acceleration is 3.3 mph: out of tolerance.
    c, t = ftp
    r = check_trace(c.time_s, c.speed_mps, t, c.speed_at(np.maximum(t - 2.0, 0.0)))
    kinds = {k for _, _, k, _ in r.violations}
    assert kinds == {"above", "below"} and r.violation_time_s > 100.0
    assert all(b - a >= 2.0 for a, b, _, _ in r.violations)


@pytest.mark.parametrize("dur_s,count", [(1.5, 0), (2.5, 1)])
def test_excursion_above(dur_s, count):
    st, sv = cruise()
    t = np.arange(0.0, 60.0, 0.01)
    v = np.interp(t, st, sv) + np.where((t >= 20.0) & (t < 20.0 + dur_s), 3 * MPH, 0.0)
    r = check_trace(st, sv, t, v)
    assert len(r.violations) == count
    if count:
        ((a, b, kind, worst),) = r.violations
        assert kind == "above" and b - a == pytest.approx(2.5, abs=0.02) and a == pytest.approx(20, abs=0.02)
        assert worst == pytest.approx(1 * MPH * 3.6, rel=1e-6)  # 3 mph over, 2 mph allowed
        assert r.violation_time_s == pytest.approx(2.5, abs=0.02)
        assert r.max_speed_error_kmh == pytest.approx(3 * MPH * 3.6)


def test_too_slow_over_a_cruise_is_below():
    st, sv = cruise()
    t = np.arange(0.0, 60.0, 0.01)
    v = np.interp(t, st, sv) - np.where((t >= 15.0) & (t < 45.0), 2.5 * MPH, 0.0)
    r = check_trace(st, sv, t, v)
    assert [k for _, _, k, _ in r.violations] == ["below"]
    a, b, _, worst = r.violations[0]
    assert a == pytest.approx(15, abs=0.02) and b == pytest.approx(45, abs=0.02)
    assert worst == pytest.approx(0.5 * MPH * 3.6, rel=1e-6)
    assert r.to_dict()["violation_list"][0]["kind"] == "below"


def test_envelope_uses_window_extremes_not_pointwise():
    # A 1 s spike in the schedule lifts the upper limit for +/-1 s around it, not further.
    st, sv = np.array([0.0, 10.0, 11.0, 12.0, 30.0]), np.array([10.0, 10.0, 20.0, 10.0, 10.0])
    t = np.arange(0.0, 30.0, 0.01)
    fast = np.where((t > 9.5) & (t < 12.5), 10.0 + 3 * MPH, np.interp(t, st, sv))
    assert check_trace(st, sv, t, fast).violations == []
    assert check_trace(st, sv, t, fast, allowed_s=0.0).violations == []  # not even a short one
    late = np.where((t > 12.5) & (t < 15.5), 10.0 + 3 * MPH, np.interp(t, st, sv))
    assert len(check_trace(st, sv, t, late).violations) == 1
    # The same for a dip and the lower limit.
    dip = np.array([10.0, 10.0, 2.0, 10.0, 10.0])
    slow = np.where((t > 10.0) & (t < 12.0), 2.0 - 1 * MPH, np.interp(t, st, dip))
    assert check_trace(st, dip, t, slow, allowed_s=0.0).violations == []
    assert check_trace(st, dip, t, slow - 1.5 * MPH, allowed_s=0.0).violations[0][2] == "below"


def test_durations_from_crossings_at_1_hz():
    # 1 Hz trace: 3 mph over at 2 or 3 samples; the band edge (2 mph) is crossed 2/3 s before the first
    # and 1/3 s after the last one, so the excursions last 1.67 s (allowed) and 2.67 s (counted).
    st, sv = cruise()
    t = np.arange(0.0, 61.0)
    for n, count in ((2, 0), (3, 1)):
        v = np.interp(t, st, sv) + np.where((t >= 20) & (t < 20 + n), 3 * MPH, 0.0)
        r = check_trace(st, sv, t, v)
        assert len(r.violations) == count
    assert r.violations[0][:2] == pytest.approx((19 + 2 / 3, 22 + 1 / 3))
