"""Shift transients and the torque cut (issue 13): the inertia phase's speed-change profile, its bound and the
cut's onset and depth on a power-on upshift."""

import numpy as np
import pytest

from rt_worker import paramset
from rt_worker.analysis.damping import bandpass
from rt_worker.bench import tcu


def _tcu_params(**changes):
    return paramset.load().bench.tcu._replace(**changes)


def _entered(p, slip, t_in, up, power_on):
    x = np.zeros(tcu.N_STATE)
    tcu._enter_inertia(p, x, slip, t_in, up, power_on)
    return x


@pytest.mark.parametrize("up, power_on", [(True, True), (False, False), (False, True)])
def test_profile_starts_at_the_slip_and_lands_with_zero_rate(up, power_on):
    p = _tcu_params()
    x = _entered(p, 80.0, 150.0, up, power_on)
    big_t = x[tcu.S_T_INERTIA]
    ts = np.linspace(0.0, big_t, 2001)
    ref = np.array([tcu._profile(x, t) for t in ts])
    assert ref[0, 0] == pytest.approx(80.0) and ref[0, 1] <= 0.0
    assert ref[-1, 0] == pytest.approx(0.0, abs=1e-9) and ref[-1, 1] == pytest.approx(0.0, abs=1e-9)
    # the rate is the slip's derivative and continuous: no step in the clutch torque J |ds/dt|
    num = np.gradient(ref[:, 0], ts)
    assert np.max(np.abs(num[2:-2] - ref[2:-2, 1])) < 0.02 * np.max(np.abs(ref[:, 1]))
    assert np.max(np.abs(np.diff(ref[:, 1]))) < 0.05 * np.max(np.abs(ref[:, 1]))
    if not up:   # downshifts: a triangle, the largest rate at mid-phase
        assert abs(ts[np.argmin(ref[:, 1])] - 0.5 * big_t) < 0.01 * big_t


def test_phase_lengthens_where_the_torque_cannot_cover_the_pull():
    p = _tcu_params()
    high = _entered(p, 80.0, 300.0, True, True)
    low = _entered(p, 80.0, 40.0, True, True)
    assert high[tcu.S_T_INERTIA] == pytest.approx(p.inertia_phase_target_s)
    assert low[tcu.S_T_INERTIA] > 1.5 * p.inertia_phase_target_s
    # the plateau's torque J A is at the bound: pull_share_max of the input torque (here above the floor)
    for x, t_in in ((low, 40.0),):
        a = -tcu._profile(x, 0.5 * x[tcu.S_T_INERTIA])[1]
        assert p.pull_inertia_kg_m2 * a == pytest.approx(max(p.pull_share_max * t_in, p.pull_min_nm), rel=1e-6)


def test_power_on_upshift_cut_on_at_the_inertia_phase_and_out_over_the_landing(run):
    """1-2 at 50 % pedal: the ECU's cut comes on with the TCU's request at the inertia phase's start (the
    table's start_s ~ 0 is right: the TCU's pull rises within inertia_rise_up_s), the request drops where the
    TCU's landing starts, before synchronism, and the cut is not saturated: its depth stays under the TCU's
    bound, and it holds the half-shaft torque near its post-shift level."""
    r = run("shift-quality", 18.0)
    tr = r.trace
    t = tr["time_s"]
    first = [s for s in r.summary["shifts_detail"] if s["kind"] == "up" and s["complete"]][0]
    assert (first["from"], first["to"]) == (1, 2)
    i3 = np.flatnonzero(tr["shift_phase"] == 3)
    i3 = i3[(t[i3] >= first["t_start_s"]) & (t[i3] <= first["t_end_s"])]
    t3, t4 = t[i3[0]], t[i3[-1]]
    on = np.flatnonzero((tr["torque_cut_nm"] > 0.0) & (t >= first["t_start_s"]))
    assert t3 <= t[on[0]] <= t3 + 0.02
    req = np.flatnonzero((tr["torque_reduction_request"] > 0.5) & (t >= t3) & (t <= t4 + 0.1))
    # dropped at the landing's start: before synchronism (the slip reaches sync_rpm a little before T)
    assert t3 + 0.5 * (t4 - t3) < t[req[-1]] < t4 - 0.01
    win = (t >= t3) & (t <= t4)
    depth = np.max(tr["torque_cut_nm"][win] / np.maximum(tr["engine_torque_mean_nm"][win], 1.0))
    # the TCU's pull is at most pull_share_max of the turbine torque, which the cut (on the engine's, times the
    # converter's torque ratio, with the on-coming's margin) matches at ~pull_share_max * TR / margin ~ 0.85
    assert 0.5 < depth < 0.95
    shaft = tr["halfshaft_torque_left_nm"] + tr["halfshaft_torque_right_nm"]
    assert first["overshoot_nm"] < 0.5 * abs(first["post_torque_nm"])
    dt = t[1] - t[0]
    near = (t > first["t_start_s"] - 0.5) & (t < first["t_end_s"] + 1.5)
    assert np.max(np.abs(bandpass(shaft, dt)[near])) < 2 * 100.0
