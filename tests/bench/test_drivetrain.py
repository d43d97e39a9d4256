"""Simulated bench drivetrain: converter, gearbox, inertia compensation (DESIGN 3.1, 4)."""

import numpy as np
from scipy.optimize import brentq

from rt_worker import paramset
from rt_worker.model import engine


def test_locked_converter_fixed_gear_ratio(run):
    r = run("locked-gear")
    tr = r.trace
    p = paramset.load()
    gp, vp = p.bench.gearbox, p.model.vehicle
    locked = (tr["lockup_state"] == 2) & (tr["time_s"] > 2.0)
    assert np.count_nonzero(locked) > 100
    v = tr["vehicle_speed_kmh"][locked] / 3.6
    expected_rpm = v / vp.wheel_radius_m * gp.gear_ratios[3] * gp.final_drive * 30 / np.pi
    assert np.allclose(tr["engine_speed_rpm"][locked], expected_rpm, rtol=0.005)


def test_converter_stall_speed_matches_k_curve(run):
    r = run("stall")
    tr = r.trace
    p = paramset.load()
    ep, cp = p.model.engine, p.bench.converter
    k0 = cp.k_factor_rpm_per_sqrt_nm[0]

    def balance(rpm):  # engine brake torque (the map: friction is in it) = pump torque at SR = 0
        return engine.map_torque(ep, rpm * np.pi / 30, 1.0) - (rpm / k0) ** 2

    predicted = brentq(balance, 1000, 5000)
    settled = tr["time_s"] > 4.0
    assert np.max(np.abs(tr["turbine_speed_rpm"][settled])) < 20
    assert abs(np.mean(tr["engine_speed_rpm"][settled]) - predicted) / predicted < 0.01


def test_inertia_compensation_matches_engine_inertia(run):
    """With J_motor != J_e the bench must accelerate like an engine of J_e: compare against the same run
    with J_motor = J_e, where eq. 2's compensation term vanishes."""
    j_e = paramset.load().model.engine.inertia_kg_m2
    comp = run("inertia-step").trace
    ref = run("inertia-step", None, (("input_dyno.rotor_inertia_kg_m2", j_e),)).trace
    assert paramset.load().bench.input_dyno.rotor_inertia_kg_m2 != j_e
    after = comp["time_s"] > 1.0
    rise_c = comp["engine_speed_rpm"][after] - comp["engine_speed_rpm"][after][0]
    rise_r = ref["engine_speed_rpm"][after] - ref["engine_speed_rpm"][after][0]
    assert rise_r[-1] > 1000           # a real step response
    # uncompensated, the extra 0.12 kg m^2 of rotor would slow the rise by ~40 %: 2 % is a real bound
    big = rise_r > 0.1 * rise_r[-1]
    assert np.max(np.abs(rise_c[big] - rise_r[big]) / rise_r[big]) < 0.02
