"""Clutch capacity at stall and the inertia phase of a power-on upshift (issue 13, obs. 6)."""

import numpy as np

from rt_worker import paramset
from rt_worker.bench import torque_converter as tc


def test_applied_clutch_holds_stall_with_margin(run):
    tr = run("stall").trace
    p = paramset.load()
    gp, cp = p.bench.gearbox, p.bench.converter
    st = tr["time_s"] > 4.0
    w_in = tr["engine_speed_rpm"][st] * np.pi / 30
    w_t = tr["turbine_speed_rpm"][st] * np.pi / 30
    t_turb = max(tc.torques(cp, a, b)[1] for a, b in zip(w_in, w_t, strict=True))
    static = gp.clutch_capacity_nm[1] * gp.mu_static / gp.mu_ref     # 1st gear's clutch at zero slip
    assert t_turb > 300.0
    assert static / t_turb >= 1.3
    # it holds: the turbine stands but for the stick regularisation's slip, eps atanh(T / T_static) (the old
    # 393 N m against 397 let it creep at 7 rpm)
    creep_rpm = gp.clutch_eps_rad_s * np.arctanh(t_turb / static) * 30 / np.pi
    assert np.mean(np.abs(tr["turbine_speed_rpm"][st])) < 1.5 * creep_rpm < 3.0


def test_power_on_upshift_inertia_phase_near_target(run):
    r = run("shift-quality", 18.0)
    target = paramset.load().bench.tcu.inertia_phase_target_s
    ups = [s for s in r.summary["shifts_detail"] if s["kind"] == "up" and s["complete"]]
    first = ups[0]
    assert (first["from"], first["to"]) == (1, 2) and abs(first["pedal"] - 0.5) < 1e-9
    for s in ups:
        # the TCU bounds the on-coming clutch's pull to a share of the input torque and lengthens the phase
        # where the engine cannot cover the speed change in the target (tcu.pull_share_max): 2-3 at pedal 0.5
        # takes 0.55 s; it was 1.4 s before the time-to-go guidance
        assert 0.6 * target < s["inertia_phase_s"] < 1.6 * target, s
