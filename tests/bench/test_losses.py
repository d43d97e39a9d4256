"""Mesh and oil-pump losses, in the energy bookkeeping (issue 13, obs. 7); the road-load correction."""

import numpy as np

from rt_worker import paramset, scenario, sim
from rt_worker.bench import losses


def test_fourth_gear_losses_are_the_models(run):
    """Locked converter, 4th, part load: input shaft power minus half-shaft power is the oil pump, the spin
    drags and the mesh share (1 - eta) of the output torque; without them only the spin drags remain."""
    gp = paramset.load().bench.gearbox
    r = run("locked-gear")
    tr = r.trace
    s = tr["time_s"] > 3.0
    w = np.mean(tr["engine_speed_rpm"][s]) * np.pi / 30
    w_c = np.mean(tr["output_speed_rad_s"][s])
    t_out = np.mean(tr["halfshaft_torque_left_nm"][s] + tr["halfshaft_torque_right_nm"][s])
    p_in = np.mean(tr["input_shaft_torque_nm"][s] * tr["engine_speed_rpm"][s] * np.pi / 30)
    p_out = t_out * w_c
    eta = gp.mesh_efficiency[4]
    t_path = (t_out + gp.carrier_drag_nm_s_rad * w_c) / eta        # the path's output torque before its loss
    expected = (losses.pump_drag(gp, w) * w + gp.turbine_drag_nm_s_rad * w * w + gp.carrier_drag_nm_s_rad * w_c**2
                + (1.0 - eta) * t_path * w_c)
    assert abs((p_in - p_out) - expected) < 0.05 * expected
    assert 0.75 < p_out / p_in < eta                                  # 35 N m in: the pump's share is large
    assert abs(r.summary["energy_balance_error"]) <= 1e-3
    sc = scenario.load("locked-gear")
    sc = sc.model_copy(update={"overrides": {"gearbox.mesh_efficiency": [1.0] * 7, "gearbox.oil_pump_drag_nm": 0.0,
                                             "gearbox.oil_pump_drag_nm_s_rad": 0.0}})
    lossless = sim.simulate(sc).trace
    p_in0 = np.mean(lossless["input_shaft_torque_nm"][s] * lossless["engine_speed_rpm"][s] * np.pi / 30)
    p_out0 = np.mean(lossless["halfshaft_torque_left_nm"][s] + lossless["halfshaft_torque_right_nm"][s]) * w_c
    spin = gp.turbine_drag_nm_s_rad * w * w + gp.carrier_drag_nm_s_rad * w_c**2
    assert abs((p_in0 - p_out0) - spin) < 0.05 * spin


def test_energy_closure_through_shifts(run):
    r = run("shift-quality", 18.0)
    assert r.summary["energy_j"]["losses"] > 0.0
    assert abs(r.summary["energy_balance_error"]) <= 1e-3


def test_loss_functions():
    gp = paramset.load().bench.gearbox
    assert losses.pump_drag(gp, 0.0) == 0.0
    w = 300.0
    assert np.isclose(losses.pump_drag(gp, w), gp.oil_pump_drag_nm * w / (w + 1.0) + gp.oil_pump_drag_nm_s_rad * w)
    assert losses.pump_drag(gp, -w) == -losses.pump_drag(gp, w)


def test_corrected_road_load_takes_out_the_spin_loss():
    p = paramset.load()
    vp, gp = p.model.vehicle, p.bench.gearbox
    c = losses.corrected_road_load(vp, gp)
    r = vp.wheel_radius_m
    assert np.isclose(c["vehicle.coastdown_b_n_per_mps"], vp.coastdown_b_n_per_mps - gp.carrier_drag_nm_s_rad / r**2)
    assert np.isclose(c["vehicle.coastdown_a_n"], vp.coastdown_a_n)
    assert np.isclose(c["vehicle.coastdown_c_n_per_mps2"], vp.coastdown_c_n_per_mps2)
    measured = losses.corrected_road_load(vp, gp, loss_n=lambda v: 10.0 + 0.5 * v)
    assert np.isclose(measured["vehicle.coastdown_a_n"], vp.coastdown_a_n - 10.0)
    paramset.load(overrides=c)   # a valid override set
