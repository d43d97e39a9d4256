"""Driver and shift schedule over FTP-75 (issue 13, obs. 10): the car stops like a test driver stops it (no
creep at a stopped schedule, no roll-back, no brake step that slips the tires), and the ECU does not hunt
between gears. One FTP-75 run serves all tests: conftest's `run` caches it for the session, so it is also the
run tests/test_ftp75.py checks (a module-scoped fixture of its own would simulate the cycle a second time)."""

import numpy as np
import pytest

from rt_worker import paramset

START_S = 2.0          # the start's transient (see the roll-back test)
SHIFT_WINDOW_S = 1.5   # the ECU asks for a shift up to this long before the gear changes (the TCU's shift time)


@pytest.fixture
def ftp(run):
    return run("ftp75")


def test_no_creep_at_stops(ftp):
    tr = ftp.trace
    dt = np.median(np.diff(tr["time_s"]))
    creep_s = np.count_nonzero((tr["schedule_speed_kmh"] == 0.0) & (tr["vehicle_speed_kmh"] > 1.0)) * dt
    assert creep_s <= 10.0      # was 139 s: 2-3 km/h against a light brake at every stop


def test_no_roll_back_on_a_flat_road(ftp):
    """After the start: the run begins with no creep torque on the half-shafts, and the car rocks on its
    tires (-0.075 km/h) while it builds; an equilibrium start is the bench's initial state, not the driver."""
    tr = ftp.trace
    assert np.all(tr["grade_pct"] == 0.0)
    after_start = tr["time_s"] > START_S
    assert tr["vehicle_speed_kmh"][after_start].min() > -0.01    # was -0.30 km/h after the hold-brake step


def test_no_slip_spikes_at_mu_1(ftp):
    tr = ftp.trace
    assert np.all(tr["mu_left"] == 1.0) and np.all(tr["mu_right"] == 1.0)
    slip = max(np.abs(tr["wheel_slip_left"]).max(), np.abs(tr["wheel_slip_right"]).max())
    assert slip <= 0.15         # was 0.60: the hold brake stepped on at 1 km/h and locked the wheels


def test_acceleration_stays_near_the_cycle(ftp):
    """FTP-75's steepest acceleration is 1.48 m/s^2; a stop's jerk made 4.3 m/s^2."""
    assert ftp.summary["max_accel_mps2"] < 2.5


def test_no_shift_within_2_s_except_kickdowns(ftp):
    """A kick-down: a downshift asked for with the pedal at or above kickdown_pedal, or rising at least
    kickdown_pedal_rate_per_s (over kickdown_rate_filter_s), in the SHIFT_WINDOW_S before the gear changes."""
    tr = ftp.trace
    ep = paramset.load().model.ecu
    t, g, ped = tr["time_s"], tr["gear"], tr["pedal"]
    dt = np.median(np.diff(t))
    lag = max(int(round(ep.kickdown_rate_filter_s / dt)), 1)
    rate = np.zeros_like(ped)
    rate[lag:] = (ped[lag:] - ped[:-lag]) / (lag * dt)
    win = int(round(SHIFT_WINDOW_S / dt))
    idx = np.flatnonzero(np.diff(g) != 0) + 1
    assert idx.size > 100
    close = []
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        if t[b] - t[a] >= 2.0:
            continue
        w = slice(max(b - win, 0), b + 1)
        kickdown = g[b] < g[b - 1] and (ped[w].max() >= ep.kickdown_pedal or
                                        rate[w].max() >= ep.kickdown_pedal_rate_per_s)
        if not kickdown:
            close.append((t[b], g[b - 1], g[b]))
    assert not close    # was 63 of 236 shifts within 2 s of the last, coast-downs 4-3-2-1 and 5-6-5 hunting


def test_still_valid_per_epa(ftp):
    assert ftp.summary["cycle"]["violations"] == 0
