"""The torque pulse reaches the transmission input with its shape (DESIGN 3.2, 4)."""

import numpy as np
import pytest

from rt_worker import paramset, scenario, sim
from rt_worker.analysis.orders import order_spectrum
from rt_worker.model.torque_pulse import map_value


def steady_run(rpm: float, pedal: float, misfire: int = 0):
    p = paramset.load()
    gp = p.bench.gearbox
    w_wheel = rpm * np.pi / 30 / (gp.gear_ratios[2] * gp.final_drive)
    events = [{"t_s": 0, "force_gear": 3}] + ([{"t_s": 0.5, "misfire": misfire}] if misfire else [])
    sc = scenario.parse({
        "name": f"etp-{rpm:.0f}", "profile": {"pedal": [[0, pedal]], "selector": [[0, "D"]]},
        "output_hold": [[0, w_wheel]], "events": events, "duration_s": 3.0,
        "initial": {"speed_kmh": w_wheel * p.model.vehicle.wheel_radius_m * 3.6, "gear": 3},
        "recording": {"rate_hz": 4000}})
    return sim.simulate(sc).trace, p


@pytest.mark.parametrize("rpm", [2000.0, 6000.0])
def test_pulse_orders_at_input_match_maps(rpm):
    tr, p = steady_run(rpm, 0.6)
    sl = tr["time_s"] > 2.0
    theta = np.unwrap(tr["crank_angle_rad"][sl], period=4 * np.pi)
    w = tr["engine_speed_rpm"][sl] * np.pi / 30
    assert abs(np.mean(tr["engine_speed_rpm"][sl]) - rpm) < 0.03 * rpm
    # what the maps say the drive should add to the mean, at the recorded angle, speed and k_c
    bp = p.bench
    expected = np.array([map_value(bp.g_in, th) * wi**2 + kc * map_value(bp.g_c, th)
                         for th, wi, kc in zip(tr["crank_angle_rad"][sl], w, tr["combustion_mod_nm"][sl],
                                               strict=True)])
    got = order_spectrum(theta, tr["input_torque_airgap_nm"][sl], orders=(2, 4, 6))
    want = order_spectrum(theta, expected, orders=(2, 4, 6))
    for order in (2, 4, 6):
        assert want[order][0] > 5.0                          # a real pulse to compare
        assert abs(got[order][0] - want[order][0]) / want[order][0] < 0.05, order


def test_misfire_shows_half_order():
    normal, _ = steady_run(2000.0, 0.6)
    miss, _ = steady_run(2000.0, 0.6, misfire=3)
    sl = normal["time_s"] > 1.5

    def half(tr):
        theta = np.unwrap(tr["crank_angle_rad"][sl], period=4 * np.pi)
        spec = order_spectrum(theta, tr["input_torque_airgap_nm"][sl], orders=(0.5, 2))
        return spec[0.5][0], spec[2][0]

    h_norm, o2 = half(normal)
    h_miss, _ = half(miss)
    assert h_norm < 0.02 * o2
    assert h_miss > 10.0 * h_norm and h_miss > 20.0
